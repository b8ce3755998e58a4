"""Lock-step, vectorised Monte-Carlo runs of the room task: R runs x N drones stepped together.

Every control tick (`control_dt_s`, 0.1 s = 10 Hz by default, the daemon's rate):
  1. each drone measures its own state: true body velocity, yaw and height plus Gaussian noise
     (sec. 6.1: sigma_v = 0.2 m/s, sigma_psi = 0.2 rad, sigma_z = 0.2 m); position is exact
     (the wall rule's input, which the paper's simulator took from ground truth);
  2. drones whose turn it is transmit that measurement (5 Hz each, phases staggered: drone j
     sends on ticks k with k % P == j % P, P = message period / control period); the channel
     model (`sitl_harness.channel`) decides per link whether it is delivered, its RSSI/range and
     delay; delayed messages wait in a queue until their receive time;
  3. every drone's decision comes from the cell's decider (`deciders.DECIDERS`: by default the
     batched Brain of `companion.core.brain`, N - 1 slots per drone, `decision.SlotMap`), given
     the own measurement and what arrived;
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

from companion.core.methods import DEFAULT_METHOD, method_overrides
from companion.core.task import Arena
from companion.warmup import prepare as prepare_compiled
from ground.metrics import run_metrics, segment_min_distance_m, square_arena
from sitl_harness import dynamics, layouts
from sitl_harness.batch.deciders import DECIDERS, BrainDecider, decider_for  # noqa: F401 (re-export)
from sitl_harness.batch.decision import (
    N_RX_FIELDS,
    RX_RANGE,
    RX_RSSI,
    RX_SEQ,
    RX_T,
    RX_VX,
    RX_VY,
    RX_YAW,
    RX_Z,
    Decider,
    Decision,
    Tick,
    brain_params,
)
from sitl_harness.channel import ChannelParams, LinkNoise, draw_link_noise, sample_links
from sitl_harness.errors import ParameterError

MAX_TEAM_SIZE = 32  #: largest team a cell may hold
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
    decider: str = "brain"  #: a name in `deciders.DECIDERS`

    def __post_init__(self) -> None:
        if self.decider not in DECIDERS:
            raise ParameterError(f"decider must be one of {tuple(DECIDERS)}, got {self.decider!r}")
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
    def arena(self) -> Arena:
        return square_arena(self.arena_side_m)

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


def validate_brain_overrides(cell: Cell) -> None:
    """Build the cell's BrainParams once, so a bad `brain` key fails when a campaign loads."""
    brain_params(cell)


RunDone = Callable[[int, dict[str, Any]], None]


class _Recording:
    """Every run's trajectory, estimates and rules, full size; a finished run is no longer
    written, and its metrics are computed from what was."""

    def __init__(self, cell: Cell, seeds: Sequence[int], with_series: bool) -> None:
        sim, n, r = cell.sim, cell.team_size, len(seeds)
        n_ticks, dt = sim.n_ticks, sim.control_dt_s
        self.cell, self.seeds, self.with_series = cell, seeds, with_series
        self.t = np.arange(n_ticks + 1) * dt
        yaw0 = np.resize(np.asarray(sim.yaw_rad), n)
        yaw_rate = np.resize(np.asarray(sim.yaw_rate_radps), n)
        self.yaw = yaw0[None, :] + yaw_rate[None, :] * self.t[:, None]  # (T, N), every run's
        self.pos = np.full((n_ticks + 1, r, n, 2), np.nan)
        self.est = np.zeros((n_ticks + 1, r, n, n, 2), dtype=np.float32)
        self.valid = np.zeros((n_ticks + 1, r, n, n), dtype=bool)
        self.rule = np.zeros((n_ticks + 1, r, n), dtype=np.int8)
        self.results: list[dict[str, Any] | None] = [None] * r

    def decision(self, tick: int, runs: NDArray[np.intp] | slice, out: Decision) -> None:
        self.est[tick, runs] = out.est_rel_body_m
        self.valid[tick, runs] = out.est_valid
        self.rule[tick, runs] = out.rule

    def finish(
        self, runs: Iterable[int], last_tick: int, decided: int, on_run_done: RunDone | None
    ) -> None:
        """Metrics of runs ending at `last_tick`; the Brain decided on ticks [0, decided)."""
        cell, sl = self.cell, slice(0, last_tick + 1)
        for run in runs:
            m = run_metrics(
                self.t[sl],
                self.pos[sl, run],
                self.yaw[sl],
                cell.diameter_m,
                cell.arena,
                self.est[sl, run] if cell.avoidance else None,
                self.valid[sl, run] if cell.avoidance else None,
                self.rule[:decided, run],
                with_series=self.with_series,
            )
            m["seed"] = int(self.seeds[run])
            m["sim_time_s"] = float(self.t[last_tick])
            if self.with_series:
                m["t_s"] = self.t[sl].tolist()
                m["pos_ne_m"] = self.pos[sl, run].tolist()
                m["yaw_rad"] = self.yaw[sl].tolist()
            self.results[run] = m
            if on_run_done is not None:
                on_run_done(run, m)


class _Own(NamedTuple):
    """Each drone's measurement of itself at one tick (R, N)."""

    vx_body_mps: NDArray[np.float64]
    vy_body_mps: NDArray[np.float64]
    yaw_rad: NDArray[np.float64]
    height_m: NDArray[np.float64]


class _Radio:
    """Who sends when, sequence numbers, the channel and the delay line of the active runs."""

    def __init__(self, cell: Cell, n_runs: int) -> None:
        sim, n = cell.sim, cell.team_size
        self.cell, self.dt, self.p_msg = cell, sim.control_dt_s, sim.ticks_per_message
        self.phase = np.arange(n) % self.p_msg
        self.height = np.full(n, sim.height_m)
        self.seq = np.zeros((n_runs, n))
        max_delay = cell.channel.delay_s + cell.channel.delay_jitter_s
        self.n_queue = int(math.ceil(max_delay / self.dt - 1e-9)) + 1 if max_delay > 0 else 0
        self.q_valid = np.zeros((max(self.n_queue, 1), n_runs, n, n), dtype=bool)
        self.q_fields = np.zeros((max(self.n_queue, 1), n_runs, n, n, N_RX_FIELDS))

    def drop(self, keep: NDArray[np.intp]) -> None:
        self.seq = self.seq[keep]
        self.q_valid, self.q_fields = self.q_valid[:, keep], self.q_fields[:, keep]

    def transmit(
        self, tick: int, t: float, own: _Own, pos: NDArray[np.float64], yaw: NDArray[np.float64],
        link_noise: LinkNoise,
    ) -> tuple[NDArray[np.bool_], NDArray[np.float64]]:  # fmt: skip
        """This tick's transmissions through the channel and the delay line: what arrives."""
        n_runs, n = pos.shape[:2]
        if not self.cell.avoidance:
            return np.zeros((n_runs, n, n), dtype=bool), np.zeros((n_runs, n, n, N_RX_FIELDS))
        sending = self.phase == tick % self.p_msg  # (N_tx,)
        self.seq[:, sending] += 1
        link = sample_links(self.cell.channel, None, pos, self.height, yaw, noise=link_noise)
        ok = link.delivered & sending
        fields = np.empty((*ok.shape, N_RX_FIELDS))
        fields[..., RX_VX] = own.vx_body_mps[:, None, :]
        fields[..., RX_VY] = own.vy_body_mps[:, None, :]
        fields[..., RX_YAW] = own.yaw_rad[:, None, :]
        fields[..., RX_Z] = own.height_m[:, None, :]
        fields[..., RX_RSSI] = link.rssi_dbm
        fields[..., RX_RANGE] = link.range_m
        fields[..., RX_T] = t + link.delay_s
        fields[..., RX_SEQ] = self.seq[:, None, :]
        if self.n_queue == 0:
            return ok, fields
        q_valid, q_fields, n_queue = self.q_valid, self.q_fields, self.n_queue
        due_tick = np.ceil(fields[..., RX_T] / self.dt - 1e-9).astype(np.int64)
        slot = due_tick % n_queue
        for q in np.unique(slot[ok]):
            put = ok & (slot == q)
            q_valid[q] |= put
            q_fields[q] = np.where(put[..., None], fields, q_fields[q])
        due = tick % n_queue
        received, rx = q_valid[due].copy(), q_fields[due].copy()
        q_valid[due] = False
        return received, rx


def _measure(
    sim: SimParams, vel: NDArray[np.float64], yaw: NDArray[np.float64], noise: NDArray[np.float64]
) -> _Own:
    """Own-state measurement (what each drone knows and broadcasts): the true body velocity,
    yaw and height plus Gaussian noise."""
    c, s = np.cos(yaw), np.sin(yaw)
    vb_x = c * vel[..., 0] + s * vel[..., 1] + sim.sigma_v_mps * noise[..., 0]
    vb_y = -s * vel[..., 0] + c * vel[..., 1] + sim.sigma_v_mps * noise[..., 1]
    yaw_meas = yaw + sim.sigma_psi_rad * noise[..., 2]
    h_meas = sim.height_m + sim.sigma_z_m * noise[..., 3]
    return _Own(vb_x, vb_y, yaw_meas, h_meas)


def _to_ne(cmd: NDArray[np.float64], yaw_meas: NDArray[np.float64]) -> NDArray[np.float64]:
    """Body-frame commands turned to north-east with the measured yaw, as the daemon does."""
    c_m, s_m = np.cos(yaw_meas), np.sin(yaw_meas)
    return np.stack(
        [c_m * cmd[..., 0] - s_m * cmd[..., 1], s_m * cmd[..., 0] + c_m * cmd[..., 1]], axis=-1
    )


def simulate(
    cell: Cell,
    seeds: Sequence[int],
    on_run_done: RunDone | None = None,
    with_series: bool = False,
    decider_factory: Callable[[Cell, int], Decider] | None = None,
    on_tick: Callable[[float], None] | None = None,
) -> list[dict[str, Any]]:
    """Run `len(seeds)` independent runs of `cell` together; return their metrics in seed order.

    Each tick is the module docstring's five steps: measure, transmit, decide, fly, contact.
    `on_run_done(index, metrics)` is called as soon as each run ends (collision or time limit),
    so a caller can store results while the rest of the batch is still flying. With
    `with_series`, metrics also carry the trajectories (`t_s`, `pos_ne_m`, `yaw_rad`) and per-pair
    error series, for plots. `decider_factory(cell, n_runs)` replaces the cell's decider (by
    default the one its `decider` names in `deciders.DECIDERS`), for tools that compare
    deciders. `on_tick(t_s)` is called every `PROGRESS_EVERY_TICKS` ticks, for progress displays.
    """
    r_total, n, sim = len(seeds), cell.team_size, cell.sim
    if r_total == 0:
        return []
    prepare_compiled()
    dt, n_ticks = sim.control_dt_s, sim.n_ticks
    mc = dynamics.MulticopterParams(tau_s=sim.tau_s, max_accel_mps2=sim.max_accel_mps2)
    dyn = dynamics.Dynamics(sim.dynamics, paper=mc)  # type: ignore[arg-type]
    decider = decider_factory(cell, r_total) if decider_factory else decider_for(cell, r_total)
    rec = _Recording(cell, seeds, with_series)
    radio = _Radio(cell, r_total)
    noise = _RunNoise(seeds, n)
    iu, ju = np.triu_indices(n, 1)

    # state of the active runs; `active` maps batch rows to run indices
    active = np.arange(r_total)
    runs: NDArray[np.intp] | slice = slice(None)  # index of the active runs in the recordings
    pos = np.broadcast_to(cell.start_positions_ne_m(), (r_total, n, 2)).copy()
    centre_dir = cell.arena.centre_ne_m - pos
    centre_dir /= np.linalg.norm(centre_dir, axis=-1, keepdims=True)
    vel = float(decider.v_nominal_mps) * centre_dir  # already flying towards the centre
    dyn.start(pos, vel)

    for tick in range(n_ticks + 1):
        t = tick * dt
        if on_tick is not None and tick % PROGRESS_EVERY_TICKS == 0:
            on_tick(t)
        yaw = rec.yaw[tick]  # (N,)
        own_noise, link_noise = noise.at(tick)
        rec.pos[tick, runs] = pos
        # 1. own-state measurement, 2. this tick's transmissions
        own = _measure(sim, vel, yaw, own_noise)
        received, rx = radio.transmit(tick, t, own, pos, yaw, link_noise)
        # 3. every drone's decision
        out = decider.step(Tick(t, *own, pos, vel, received, rx))
        rec.decision(tick, runs, out)
        if tick == n_ticks:
            rec.finish(active.tolist(), tick, tick + 1, on_run_done)
            break
        # 4. fly the command for one tick
        dyn.advance(_to_ne(out.command_body_mps, own.yaw_rad), dt)
        new_pos, vel = dyn.pos_ne_m, dyn.vel_ne_mps
        # 5. contact anywhere along the step ends a run
        rel0, rel1 = pos[:, ju] - pos[:, iu], new_pos[:, ju] - new_pos[:, iu]
        hit = (segment_min_distance_m(rel0, rel1) < cell.diameter_m).any(axis=-1)
        pos = new_pos
        if hit.any():
            done = np.nonzero(hit)[0]
            rec.pos[tick + 1, active[done]] = pos[done]
            rec.finish(active[done].tolist(), tick + 1, tick + 1, on_run_done)
            keep = np.nonzero(~hit)[0]
            if keep.size == 0:
                break
            active, pos, vel = active[keep], pos[keep], vel[keep]
            runs = active
            radio.drop(keep)
            noise.drop(keep)
            decider.drop(keep)
            dyn.select(keep)
    return [r for r in rec.results if r is not None]
