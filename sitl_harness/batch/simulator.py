"""Lock-step, vectorised Monte-Carlo runs of the room task: R runs x N drones stepped together.

Every control tick (`control_dt_s`, 0.1 s = 10 Hz by default, the daemon's rate):
  1. each drone measures its own state: true body velocity, yaw and height plus Gaussian noise
     (sec. 6.1: sigma_v = 0.2 m/s, sigma_psi = 0.2 rad, sigma_z = 0.2 m); position is exact
     (the wall rule's input, which the paper's simulator took from ground truth);
  2. drones whose turn it is transmit that measurement (5 Hz each, phases staggered: drone j
     sends on ticks k with k % P == j % P, P = message period / control period); the channel
     model (`sitl_harness.channel`) decides per link whether it is delivered, its RSSI/range and
     delay; delayed messages wait in a queue until their receive time;
  3. every drone's decision comes from the batched Brain of `companion.core.brain` (N - 1 slots
     per drone, neighbour j of drone i in slot j - (j > i)), given the own measurement and
     what arrived;
  4. the command (body frame) is turned into north-east with the same measured yaw, as the daemon
     does before sending LOCAL_NED setpoints, and the multicopter dynamics
     (`sitl_harness.dynamics`, "ardupilot" or "paper") fly it for one tick;
  5. contact (centres closer than one diameter, checked along the whole step) ends a run; so does
     its time limit. Finished runs are dropped from the batch and cost nothing afterwards.

Without avoidance, drones hear nothing: the same Brain then only applies the wall rule.
Randomness is drawn per run from its own seed in fixed blocks of ticks, so a run gives the same
result bit for bit whatever other runs share its batch (needed for resuming campaigns).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from companion.core.brain import BatchBrain, BrainParams, OwnArrays, ReceptionArrays
from companion.core.cones import ConeParams
from companion.core.methods import DEFAULT_METHOD, method_overrides, with_method
from companion.core.task import Arena, TaskParams
from ground.metrics import SquareArena, run_metrics, segment_min_distance_m
from sitl_harness import dynamics, layouts
from sitl_harness.channel import ChannelParams, LinkNoise, draw_link_noise, sample_links
from sitl_harness.errors import ParameterError

MAX_TEAM_SIZE = 32  #: largest team a cell may hold
#: who decides in a cell: "brain" (estimates from the radio) or "oracle" (the same decision on
#: true relative positions and velocities, `sitl_harness.batch.oracle`: the decision rule's limit)
DECIDERS: tuple[str, ...] = ("brain", "oracle")
NOISE_BLOCK_TICKS = 64  #: ticks of noise drawn per run at a time
PROGRESS_EVERY_TICKS = 100  #: how often `simulate` reports its simulated time


@dataclass(frozen=True)
class SimParams:
    """World settings of a batch run (paper sec. 6.1 defaults)."""

    duration_s: float = 500.0  #: a collision-free run stops here
    control_dt_s: float = 0.1  #: Brain/control period (10 Hz) and world step
    message_period_s: float = 0.2  #: each drone transmits at 5 Hz
    sigma_v_mps: float = 0.2  #: own velocity measurement noise
    sigma_psi_rad: float = 0.2  #: own heading measurement noise
    sigma_z_m: float = 0.2  #: own height measurement noise
    height_m: float = 1.0  #: every drone flies at this height
    yaw_rad: tuple[float, ...] = (0.0,)  #: heading per drone (cycled); paper: 0 for all
    yaw_rate_radps: tuple[float, ...] = (0.0,)  #: heading rate per drone (cycled)
    start_inset_m: float = 0.25  #: start this far inside the arena corners
    tau_s: float = dynamics.MulticopterParams().tau_s  #: "paper": velocity time constant
    max_accel_mps2: float = dynamics.MulticopterParams().max_accel_mps2  #: "paper": accel limit
    #: vehicle model (`sitl_harness.dynamics`): "ardupilot" = fitted to ArduPilot SITL's GUIDED
    #: velocity steps; "paper" = the first-order lag above (the paper campaign's, bit for bit)
    dynamics: str = "ardupilot"

    def __post_init__(self) -> None:
        object.__setattr__(self, "yaw_rad", tuple(float(v) for v in _as_tuple(self.yaw_rad)))
        object.__setattr__(
            self, "yaw_rate_radps", tuple(float(v) for v in _as_tuple(self.yaw_rate_radps))
        )
        positive = ("duration_s", "control_dt_s", "message_period_s", "tau_s", "max_accel_mps2")
        for name in positive:
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ParameterError(f"sim parameter {name}={v!r} must be > 0")
        for name in ("sigma_v_mps", "sigma_psi_rad", "sigma_z_m", "start_inset_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ParameterError(f"sim parameter {name}={v!r} must be >= 0")
        if self.dynamics not in dynamics.DYNAMICS_NAMES:
            raise ParameterError(
                f"sim parameter dynamics={self.dynamics!r} must be one of {dynamics.DYNAMICS_NAMES}"
            )
        if not self.yaw_rad or not self.yaw_rate_radps:
            raise ParameterError("sim parameters yaw_rad and yaw_rate_radps need >= 1 value")
        ratio = self.message_period_s / self.control_dt_s
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ParameterError(
                f"message_period_s={self.message_period_s} must be a whole multiple of "
                f"control_dt_s={self.control_dt_s}"
            )

    @property
    def ticks_per_message(self) -> int:
        return int(round(self.message_period_s / self.control_dt_s))

    @property
    def n_ticks(self) -> int:
        return int(math.ceil(self.duration_s / self.control_dt_s - 1e-9))


def _as_tuple(v: Any) -> tuple[Any, ...]:
    return tuple(v) if isinstance(v, list | tuple) else (v,)


@dataclass(frozen=True)
class Cell:
    """One campaign cell: a configuration, a team size and a variant's parameters."""

    arena_side_m: float
    diameter_m: float
    team_size: int
    avoidance: bool = True
    sim: SimParams = field(default_factory=SimParams)
    channel: ChannelParams = field(default_factory=ChannelParams)
    brain: dict[str, Any] = field(default_factory=dict)  #: method + BrainParams overrides
    decider: str = "brain"  #: one of DECIDERS

    def __post_init__(self) -> None:
        if self.decider not in DECIDERS:
            raise ParameterError(f"decider must be one of {DECIDERS}, got {self.decider!r}")
        if not 1 <= self.team_size <= MAX_TEAM_SIZE:
            raise ParameterError(f"team_size={self.team_size} must be 1..{MAX_TEAM_SIZE}")
        if not (self.diameter_m > 0 and self.arena_side_m > 2 * self.sim.start_inset_m):
            raise ParameterError(
                f"need diameter_m > 0 and arena_side_m > 2 start_inset_m, got "
                f"{self.diameter_m}, {self.arena_side_m}"
            )
        spacing = layouts.min_start_spacing_m(
            self.team_size, self.arena_side_m, self.sim.start_inset_m
        )
        if spacing <= self.diameter_m:
            raise ParameterError(
                f"{self.team_size} MAVs of {self.diameter_m} m do not fit on the border of a "
                f"{self.arena_side_m} m arena (starts {spacing:.2f} m apart): use a larger arena"
            )

    @property
    def arena(self) -> SquareArena:
        return SquareArena(self.arena_side_m)

    def start_positions_ne_m(self) -> NDArray[np.float64]:
        """`sitl_harness.layouts`: up to 4 drones at the paper's corners (drone k at corner k of
        SW, NE, SE, NW, inset), larger teams evenly along the inset border."""
        return layouts.start_positions_ne_m(
            self.team_size, self.arena_side_m, self.sim.start_inset_m
        )


def resolved(cell: Cell) -> dict[str, Any]:
    """The cell's parameters as plain JSON-able data (stored next to every result), with the
    method its brain table flies and what that method meant (`method`, `method_overrides`): a
    run of the default method stays tied to the default it flew, and a campaign resumed after
    the default changed is refused (`ResultStore.check_params`)."""
    method = cell.brain.get("method", DEFAULT_METHOD)
    return {
        "arena_side_m": cell.arena_side_m,
        "diameter_m": cell.diameter_m,
        "team_size": cell.team_size,
        "avoidance": cell.avoidance,
        "sim": dataclasses.asdict(cell.sim),
        "channel": dataclasses.asdict(cell.channel),
        "brain": dict(cell.brain),
        "method": method,
        "method_overrides": dict(method_overrides(method)),
        # only when not the default, so the stored parameters of earlier campaigns stay the same
        **({"decider": cell.decider} if cell.decider != "brain" else {}),
    }


def cell_from_resolved(params: dict[str, Any]) -> Cell:
    """Rebuild a Cell from `resolved(cell)` (as stored with every campaign result)."""
    return Cell(
        arena_side_m=params["arena_side_m"],
        diameter_m=params["diameter_m"],
        team_size=params["team_size"],
        avoidance=params["avoidance"],
        sim=SimParams(**params["sim"]),
        channel=ChannelParams(**params["channel"]),
        brain=dict(params["brain"]),
        decider=params.get("decider", "brain"),
    )


class _RunNoise:
    """Per-run random streams, drawn in blocks of ticks and stacked over the active runs."""

    def __init__(self, seeds: Sequence[int], n: int) -> None:
        self._rngs = [np.random.default_rng(int(s)) for s in seeds]
        self._n = n
        self._block_start = -1
        self._own: NDArray[np.float64] = np.empty(0)
        self._link: LinkNoise | None = None

    def drop(self, keep: NDArray[np.intp]) -> None:
        self._rngs = [self._rngs[i] for i in keep]
        if self._link is not None:
            self._own = self._own[:, keep]
            self._link = LinkNoise(*(a[:, keep] for a in self._link))

    def at(self, tick: int) -> tuple[NDArray[np.float64], LinkNoise]:
        """Own-state noise (R, N, 4) [vx, vy, yaw, z] and link noise (R, N, N) for one tick."""
        block = tick // NOISE_BLOCK_TICKS
        if block != self._block_start:
            self._block_start = block
            b, n = NOISE_BLOCK_TICKS, self._n
            own, links = [], []
            for rng in self._rngs:
                own.append(rng.standard_normal((b, n, 4)))
                links.append(draw_link_noise(rng, (b, n, n)))
            self._own = np.stack(own, axis=1)
            self._link = LinkNoise(*(np.stack(parts, axis=1) for parts in zip(*links, strict=True)))
        k = tick % NOISE_BLOCK_TICKS
        assert self._link is not None
        return self._own[k], LinkNoise(*(a[k] for a in self._link))


#: fields of a delivered message per link (R, N_rx, N_tx, N_RX_FIELDS), as handed to deciders:
#: the sender's measured body velocity, yaw and height, then RSSI, UWB range, receive time, seq
RX_VX, RX_VY, RX_YAW, RX_Z, RX_RSSI, RX_RANGE, RX_T, RX_SEQ = range(8)
N_RX_FIELDS = 8


class Decision(NamedTuple):
    """What the deciders return per tick, for the active runs."""

    command_body_mps: NDArray[np.float64]  #: (R, N, 2)
    rule: NDArray[np.int8]  #: (R, N) Rule codes
    est_rel_body_m: NDArray[np.float64]  #: (R, N, N, 2) neighbour j in drone i's body frame
    est_valid: NDArray[np.bool_]  #: (R, N, N) slot j of drone i holds an estimate


def validate_brain_overrides(cell: Cell) -> None:
    """Build the cell's BrainParams once, so a bad `brain` key fails when a campaign loads."""
    brain_params(cell)


def brain_params(cell: Cell) -> BrainParams:
    """The Brain's parameters for a cell: paper defaults, the cell's arena and MAV radius (cones
    use r = diameter / 2), then the cell's `brain` table: its `method` (`companion.core.methods`,
    default "swarmlink"; "paper" flies the paper's method bit for bit) and its other keys as
    explicit overrides on top (nested tables for nested groups, e.g.
    `{"method": "paper", "task": {"policy": "combined"}, "cones": {"kappa_alpha": 2.0}}`). A
    cell without avoidance also sets `task.avoidance = False` (no cones, no start weave)."""
    base = BrainParams(
        cones=ConeParams(radius_m=cell.diameter_m / 2),
        task=TaskParams(arena=Arena.square(cell.arena_side_m)),
        n_slots=cell.team_size,
    )
    if not isinstance(cell.brain, dict):
        raise ParameterError(f"brain must be a table of parameters, got {cell.brain!r}")
    values = dict(cell.brain)
    method = values.pop("method", DEFAULT_METHOD)
    try:
        params = with_method(base, method, values, "brain")
        if not cell.avoidance:  # hears nothing: the wall rule alone, no manoeuvre for estimates
            params = dataclasses.replace(
                params, task=dataclasses.replace(params.task, avoidance=False)
            )
        return params
    except ValueError as exc:
        raise ParameterError(str(exc)) from exc


class BrainDecider:
    """The batched Brain of companion.core.brain for R runs x N drones.

    Each drone has N - 1 slots: neighbour j of drone i sits in slot j - (j > i), so no filter is
    spent on a drone's own (never heard) slot; arrays are mapped to and from (R, N, N) here.
    """

    def __init__(self, cell: Cell, n_runs: int) -> None:
        n = cell.team_size
        self.n_slots = max(1, n - 1)
        self.params = brain_params(cell)
        if self.params.n_slots < self.n_slots:
            raise ParameterError(f"brain.n_slots must be >= {self.n_slots} for {n} MAVs")
        self.brain = BatchBrain(self.params, (n_runs, n), self.n_slots)
        self.v_nominal_mps = self.params.task.v_nominal_mps
        #: others[i] = the neighbours of drone i, in slot order
        self._others = np.array([[j for j in range(n) if j != i] for i in range(n)], dtype=np.intp)
        if n == 1:
            self._others = np.zeros((1, 1), dtype=np.intp)
        self._rows = np.arange(n)[:, None]
        #: the autopilots' yaw rates (exact, as a gyro's to ~0.01 rad/s), for `yaw_rate_model`
        self._yaw_rate = np.resize(np.asarray(cell.sim.yaw_rate_radps), n)

    def drop(self, keep: NDArray[np.intp]) -> None:
        self.brain.select(keep)

    def step(
        self,
        t_s: float,
        vx_body_mps: NDArray[np.float64],
        vy_body_mps: NDArray[np.float64],
        yaw_rad: NDArray[np.float64],
        height_m: NDArray[np.float64],
        pos_ne_m: NDArray[np.float64],
        received: NDArray[np.bool_],
        rx: NDArray[np.float64],
    ) -> Decision:
        own = OwnArrays(
            vx_body_mps, vy_body_mps, yaw_rad, height_m, pos_ne_m[..., 0], pos_ne_m[..., 1],
            self._yaw_rate if self.params.yaw_rate_model else None,
        )  # fmt: skip
        rows, others = self._rows, self._others
        got = received[:, rows, others]  # (R, N, S)
        if received.shape[-1] == 1:
            got = np.zeros_like(got)
        f = rx[:, rows, others]  # (R, N, S, fields)
        rec = ReceptionArrays(
            received=got,
            seq=f[..., RX_SEQ].astype(np.int64),
            vx_body_mps=f[..., RX_VX],
            vy_body_mps=f[..., RX_VY],
            yaw_rad=f[..., RX_YAW],
            height_m=f[..., RX_Z],
            rx_time_s=f[..., RX_T],
            rssi_dbm=f[..., RX_RSSI],
            range_m=f[..., RX_RANGE],
        )
        out = self.brain.step(t_s, own, rec)
        diag = out.diagnostics
        r, n = received.shape[:2]
        est = np.zeros((r, n, n, 2))
        valid = np.zeros((r, n, n), dtype=bool)
        if n > 1:
            est[:, rows, others] = diag.rel_pos_body_m
            valid[:, rows, others] = diag.active
        return Decision(out.command_body_mps, out.rule, est, valid)


RunDone = Callable[[int, dict[str, Any]], None]


def simulate(
    cell: Cell,
    seeds: Sequence[int],
    on_run_done: RunDone | None = None,
    with_series: bool = False,
    decider_factory: Callable[[Cell, int], Any] | None = None,
    on_tick: Callable[[float], None] | None = None,
) -> list[dict[str, Any]]:
    """Run `len(seeds)` independent runs of `cell` together; return their metrics in seed order.

    `on_run_done(index, metrics)` is called as soon as each run ends (collision or time limit),
    so a caller can store results while the rest of the batch is still flying. With
    `with_series`, metrics also carry the trajectories (`t_s`, `pos_ne_m`, `yaw_rad`) and per-pair
    error series, for plots. `decider_factory(cell, n_runs)` replaces the Brain (for tools that
    compare deciders); by default the cell's `decider` says who decides (`BrainDecider`, or
    `OracleDecider` for "oracle"); a decider with an
    `observe_truth(pos_ne_m, vel_ne_mps)` method is given the true state before every step
    (`sitl_harness.batch.oracle`). `on_tick(t_s)` is called
    every `PROGRESS_EVERY_TICKS` ticks, for progress displays.
    """
    r_total, n, sim = len(seeds), cell.team_size, cell.sim
    if r_total == 0:
        return []
    dt, p_msg, n_ticks = sim.control_dt_s, sim.ticks_per_message, sim.n_ticks
    arena = cell.arena
    mc = dynamics.MulticopterParams(tau_s=sim.tau_s, max_accel_mps2=sim.max_accel_mps2)
    dyn = dynamics.Dynamics(sim.dynamics, paper=mc)  # type: ignore[arg-type]
    if decider_factory is None and cell.decider == "oracle":
        from sitl_harness.batch.oracle import OracleDecider  # imports this module

        decider_factory = OracleDecider
    decider = (decider_factory or BrainDecider)(cell, r_total)
    observe_truth = getattr(decider, "observe_truth", None)

    # state of the active runs; `active` maps batch rows to run indices
    active = np.arange(r_total)
    rows: NDArray[np.intp] | slice = slice(None)  # index of the active runs in the recordings
    pos = np.broadcast_to(cell.start_positions_ne_m(), (r_total, n, 2)).copy()
    centre_dir = arena.centre_ne_m - pos
    centre_dir /= np.linalg.norm(centre_dir, axis=-1, keepdims=True)
    vel = float(decider.v_nominal_mps) * centre_dir  # already flying towards the centre
    dyn.start(pos, vel)
    yaw0 = np.resize(np.asarray(sim.yaw_rad), n)
    yaw_rate = np.resize(np.asarray(sim.yaw_rate_radps), n)
    height = np.full(n, sim.height_m)
    phase = np.arange(n) % p_msg
    seq = np.zeros((r_total, n))
    noise = _RunNoise(seeds, n)
    iu, ju = np.triu_indices(n, 1)

    max_delay = cell.channel.delay_s + cell.channel.delay_jitter_s
    n_queue = int(math.ceil(max_delay / dt - 1e-9)) + 1 if max_delay > 0 else 0
    q_valid = np.zeros((max(n_queue, 1), r_total, n, n), dtype=bool)
    q_fields = np.zeros((max(n_queue, 1), r_total, n, n, N_RX_FIELDS))

    # recordings, full size; finished runs are simply no longer written
    t_rec = np.arange(n_ticks + 1) * dt
    yaw_rec = yaw0[None, :] + yaw_rate[None, :] * t_rec[:, None]  # (T, N), same in every run
    rec_pos = np.full((n_ticks + 1, r_total, n, 2), np.nan)
    rec_est = np.zeros((n_ticks + 1, r_total, n, n, 2), dtype=np.float32)
    rec_valid = np.zeros((n_ticks + 1, r_total, n, n), dtype=bool)
    rec_rule = np.zeros((n_ticks + 1, r_total, n), dtype=np.int8)
    results: list[dict[str, Any] | None] = [None] * r_total

    def finish(batch_rows: Iterable[int], last_tick: int, decided: int) -> None:
        """Metrics of runs ending at `last_tick`; the Brain decided on ticks [0, decided)."""
        sl = slice(0, last_tick + 1)
        for row in batch_rows:
            run = int(active[row])
            m = run_metrics(
                t_rec[sl],
                rec_pos[sl, run],
                yaw_rec[sl],
                cell.diameter_m,
                arena,
                rec_est[sl, run] if cell.avoidance else None,
                rec_valid[sl, run] if cell.avoidance else None,
                rec_rule[:decided, run],
                with_series=with_series,
            )
            m["seed"] = int(seeds[run])
            m["sim_time_s"] = float(t_rec[last_tick])
            if with_series:
                m["t_s"] = t_rec[sl].tolist()
                m["pos_ne_m"] = rec_pos[sl, run].tolist()
                m["yaw_rad"] = yaw_rec[sl].tolist()
            results[run] = m
            if on_run_done is not None:
                on_run_done(run, m)

    for tick in range(n_ticks + 1):
        t = tick * dt
        if on_tick is not None and tick % PROGRESS_EVERY_TICKS == 0:
            on_tick(t)
        yaw = yaw_rec[tick]  # (N,)
        own_noise, link_noise = noise.at(tick)
        rec_pos[tick, rows] = pos

        # 1. own-state measurement (what each drone knows and broadcasts)
        c, s = np.cos(yaw), np.sin(yaw)
        vb_x = c * vel[..., 0] + s * vel[..., 1] + sim.sigma_v_mps * own_noise[..., 0]
        vb_y = -s * vel[..., 0] + c * vel[..., 1] + sim.sigma_v_mps * own_noise[..., 1]
        yaw_meas = yaw + sim.sigma_psi_rad * own_noise[..., 2]
        h_meas = height + sim.sigma_z_m * own_noise[..., 3]

        # 2. this tick's transmissions through the channel (and the delay line)
        if cell.avoidance:
            sending = phase == tick % p_msg  # (N_tx,)
            seq[:, sending] += 1
            link = sample_links(cell.channel, None, pos, height, yaw, noise=link_noise)
            ok = link.delivered & sending
            fields = np.empty((*ok.shape, N_RX_FIELDS))
            fields[..., RX_VX] = vb_x[:, None, :]
            fields[..., RX_VY] = vb_y[:, None, :]
            fields[..., RX_YAW] = yaw_meas[:, None, :]
            fields[..., RX_Z] = h_meas[:, None, :]
            fields[..., RX_RSSI] = link.rssi_dbm
            fields[..., RX_RANGE] = link.range_m
            fields[..., RX_T] = t + link.delay_s
            fields[..., RX_SEQ] = seq[:, None, :]
            if n_queue == 0:
                received, rx = ok, fields
            else:
                due_tick = np.ceil(fields[..., RX_T] / dt - 1e-9).astype(np.int64)
                slot = due_tick % n_queue
                for q in np.unique(slot[ok]):
                    put = ok & (slot == q)
                    q_valid[q] |= put
                    q_fields[q] = np.where(put[..., None], fields, q_fields[q])
                due = tick % n_queue
                received, rx = q_valid[due].copy(), q_fields[due].copy()
                q_valid[due] = False
        else:
            received = np.zeros((active.size, n, n), dtype=bool)
            rx = np.zeros((active.size, n, n, N_RX_FIELDS))

        # 3. the Brain of every drone (a decider that wants the truth, e.g. the oracle, gets it)
        if observe_truth is not None:
            observe_truth(pos, vel)
        out = decider.step(t, vb_x, vb_y, yaw_meas, h_meas, pos, received, rx)
        rec_est[tick, rows] = out.est_rel_body_m
        rec_valid[tick, rows] = out.est_valid
        rec_rule[tick, rows] = out.rule
        if tick == n_ticks:
            finish(range(active.size), tick, tick + 1)
            break

        # 4. fly the command for one tick, converted with the measured yaw like the daemon does
        c_m, s_m = np.cos(yaw_meas), np.sin(yaw_meas)
        cmd = out.command_body_mps
        cmd_ne = np.stack(
            [c_m * cmd[..., 0] - s_m * cmd[..., 1], s_m * cmd[..., 0] + c_m * cmd[..., 1]], axis=-1
        )
        dyn.advance(cmd_ne, dt)
        new_pos, vel = dyn.pos_ne_m, dyn.vel_ne_mps

        # 5. contact anywhere along the step ends a run
        rel0, rel1 = pos[:, ju] - pos[:, iu], new_pos[:, ju] - new_pos[:, iu]
        hit = (segment_min_distance_m(rel0, rel1) < cell.diameter_m).any(axis=-1)
        pos = new_pos
        if hit.any():
            done = np.nonzero(hit)[0]
            rec_pos[tick + 1, active[done]] = pos[done]
            finish(done, tick + 1, tick + 1)
            keep = np.nonzero(~hit)[0]
            if keep.size == 0:
                break
            active, pos, vel, seq = active[keep], pos[keep], vel[keep], seq[keep]
            q_valid, q_fields = q_valid[:, keep], q_fields[:, keep]
            rows = active
            noise.drop(keep)
            decider.drop(keep)
            dyn.select(keep)
    return [r for r in results if r is not None]
