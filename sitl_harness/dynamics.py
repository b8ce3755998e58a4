"""How a multicopter tracks a commanded horizontal velocity: two models, one shared by everybody.

- `MulticopterParams` + `step`: the paper-era model, a first-order lag (tau 0.35 s) with an
  acceleration limit. `dynamics = "paper"` keeps it, so the paper's campaign reproduces bit for
  bit.
- `GuidedParams` + `guided_step`: fitted to stock ArduPilot Copter SITL's GUIDED velocity step
  responses (`scripts/fit_dynamics.py`, recorded log in the shared reference): a dead time, a
  slow integral tail on the command, then a second-order velocity loop with jerk and acceleration
  limits. It has internal state (`GuidedState`: acceleration, a delay line of commands, the tail
  filter) and advances in fixed sub-steps, so it behaves the same whatever step its caller takes.

`Dynamics` puts either behind one interface (`start`, `advance`, `select`); the batch simulator
and the built-in MAVLink vehicle both use it, so there is one copy of the physics. Height is held
constant. Everything works on any leading batch shape `(..., 2)` (north, east).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

DynamicsName = Literal["paper", "ardupilot"]
DYNAMICS_NAMES: tuple[str, ...] = ("paper", "ardupilot")


@dataclass(frozen=True, slots=True)
class MulticopterParams:
    tau_s: float = 0.35  #: first-order velocity time constant
    max_accel_mps2: float = 3.0  #: horizontal acceleration limit
    max_speed_mps: float = 5.0  #: the vehicle never flies faster than this

    def __post_init__(self) -> None:
        if not (self.tau_s > 0 and self.max_accel_mps2 > 0 and self.max_speed_mps > 0):
            raise ValueError(f"multicopter parameters must be positive: {self}")


def step(
    pos_ne_m: ArrayLike,
    vel_ne_mps: ArrayLike,
    cmd_vel_ne_mps: ArrayLike,
    dt_s: float,
    params: MulticopterParams = MulticopterParams(),
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Advance position and velocity by `dt_s` towards the commanded velocity (paper model).

    The acceleration is (cmd - v) / tau, its norm clipped to `max_accel_mps2`; exact for a
    first-order lag when dt << tau, stable for any dt (the step never overshoots the command).
    """
    pos = np.asarray(pos_ne_m, dtype=float)
    vel = np.asarray(vel_ne_mps, dtype=float)
    cmd = np.asarray(cmd_vel_ne_mps, dtype=float)
    speed_cmd = np.linalg.norm(cmd, axis=-1, keepdims=True)
    cmd = np.where(
        speed_cmd > params.max_speed_mps,
        cmd * (params.max_speed_mps / np.maximum(speed_cmd, 1e-12)),
        cmd,
    )
    gain = 1.0 - np.exp(-dt_s / params.tau_s)
    dv = (cmd - vel) * gain
    dv_norm = np.linalg.norm(dv, axis=-1, keepdims=True)
    dv_max = params.max_accel_mps2 * dt_s
    dv = np.where(dv_norm > dv_max, dv * (dv_max / np.maximum(dv_norm, 1e-12)), dv)
    new_vel = vel + dv
    new_pos = pos + 0.5 * (vel + new_vel) * dt_s
    return new_pos, new_vel


@dataclass(frozen=True, slots=True)
class GuidedParams:
    """ArduPilot Copter GUIDED velocity response; the defaults are the fitted numbers.

    Fitted by `scripts/fit_dynamics.py` to `ardupilot_guided_velocity_steps.csv` (stock copter
    SITL 4.7.0-dev, `--model +`, copter.parm defaults; 84 s of steps of 0.5-4 m/s): velocity RMSE
    0.032 m/s over the log (the paper's first-order lag: 0.215 m/s), at most 0.10 m/s off within
    3 s of any step (docs/figures/ardupilot_velocity_fit.png).
    """

    dead_time_s: float = 0.16  #: transport delay from setpoint to the velocity loop
    natural_freq_radps: float = 8.3296  #: second-order velocity loop
    damping: float = 1.4928  #: overdamped: poles at -3.2 and -21.7 /s
    max_accel_mps2: float = 2.6103  #: horizontal acceleration limit
    max_jerk_mps3: float = 6.8404  #: horizontal jerk limit
    tail_fraction: float = 0.1131  #: share of a step that arrives only with the slow tail
    tail_tau_s: float = 1.034  #: time constant of that tail (the velocity loop's integrator)
    max_speed_mps: float = 5.0  #: the vehicle never flies faster than this
    substep_s: float = 0.02  #: fixed internal step (50 Hz); the dead time is a whole number

    def __post_init__(self) -> None:
        positive = (
            self.natural_freq_radps,
            self.damping,
            self.max_accel_mps2,
            self.max_jerk_mps3,
            self.tail_tau_s,
            self.max_speed_mps,
            self.substep_s,
        )
        if not all(math.isfinite(v) and v > 0 for v in positive):
            raise ValueError(f"guided dynamics parameters must be positive: {self}")
        if not (0 <= self.dead_time_s < 2.0 and 0 <= self.tail_fraction < 1):
            raise ValueError(f"need 0 <= dead_time_s < 2 and 0 <= tail_fraction < 1: {self}")
        if self.natural_freq_radps * self.substep_s > 0.5:
            raise ValueError(f"substep_s too coarse for natural_freq_radps: {self}")

    @property
    def delay_substeps(self) -> int:
        return int(round(self.dead_time_s / self.substep_s))


class GuidedState(NamedTuple):
    """State of `guided_step` for a batch `(...)` of vehicles."""

    pos_ne_m: NDArray[np.float64]  #: (..., 2)
    vel_ne_mps: NDArray[np.float64]  #: (..., 2)
    accel_ne_mps2: NDArray[np.float64]  #: (..., 2)
    tail_ne_mps: NDArray[np.float64]  #: (..., 2) slow first-order filter of the command
    delay_ne_mps: NDArray[np.float64]  #: (..., D, 2) ring of commands not yet acting
    head: int  #: ring index of the oldest command (the next to act)
    leftover_s: float  #: time received but not yet stepped (less than one sub-step)

    def select(self, keep: NDArray[np.intp]) -> GuidedState:
        """The state of the vehicles `keep` (along the first batch axis)."""
        return GuidedState(*(a[keep] for a in self[:5]), self.head, self.leftover_s)


def guided_start(
    pos_ne_m: ArrayLike, vel_ne_mps: ArrayLike, params: GuidedParams = GuidedParams()
) -> GuidedState:
    """Steady flight at `vel_ne_mps` (its command held for longer than every time constant)."""
    pos = np.array(pos_ne_m, dtype=float)
    vel = np.array(np.broadcast_to(vel_ne_mps, pos.shape), dtype=float)
    delay = np.repeat(vel[..., None, :], params.delay_substeps, axis=-2)
    return GuidedState(pos, vel, np.zeros_like(vel), vel.copy(), delay, 0, 0.0)


def _clip2(v: NDArray[np.float64], limit: float) -> NDArray[np.float64]:
    """`v` (..., 2) with its norm clipped to `limit` (returned as is when nothing exceeds it)."""
    n2 = v[..., 0] * v[..., 0] + v[..., 1] * v[..., 1]
    if not (n2 > limit * limit).any():
        return v
    scale = np.minimum(1.0, limit / np.sqrt(np.maximum(n2, 1e-24)))
    return v * scale[..., None]


def guided_step(
    state: GuidedState, cmd_vel_ne_mps: ArrayLike, dt_s: float, params: GuidedParams
) -> GuidedState:
    """Fly `cmd_vel_ne_mps` (held constant) for `dt_s`, in whole sub-steps of `substep_s`.

    Per sub-step h: the command enters the delay line; the one leaving it feeds the tail filter
    and the effective command c = (1 - b) u + b s (s: first-order lag of u, tau_tail); the loop
    asks the jerk wn^2 (c - v) - 2 zeta wn a, clipped to `max_jerk_mps3`; the acceleration is
    clipped to `max_accel_mps2`; velocity and position integrate (semi-implicit Euler). Time that
    does not fill a sub-step waits in `leftover_s` for the next call.
    """
    h = params.substep_s
    total = state.leftover_s + dt_s
    n_sub = int(math.floor(total / h + 1e-9))
    pos, vel, acc, tail, delay, head = state[:6]
    if n_sub == 0:
        return state._replace(leftover_s=total)
    cmd = _clip2(np.asarray(cmd_vel_ne_mps, dtype=float), params.max_speed_mps)
    if cmd.shape != vel.shape:
        cmd = np.broadcast_to(cmd, vel.shape)
    wn2, two_zeta_wn = params.natural_freq_radps**2, 2 * params.damping * params.natural_freq_radps
    tail_gain = 1.0 - math.exp(-h / params.tail_tau_s)
    b = params.tail_fraction
    d = delay.shape[-2]
    if d:
        delay = delay.copy()
    for _ in range(n_sub):
        if d:
            acting = delay[..., head, :].copy()
            delay[..., head, :] = cmd
            head = (head + 1) % d
        else:
            acting = cmd
        tail = tail + (acting - tail) * tail_gain
        target = (1.0 - b) * acting + b * tail
        jerk = _clip2(wn2 * (target - vel) - two_zeta_wn * acc, params.max_jerk_mps3)
        acc = _clip2(acc + jerk * h, params.max_accel_mps2)
        new_vel = vel + acc * h
        pos = pos + 0.5 * (vel + new_vel) * h
        vel = new_vel
    return GuidedState(pos, vel, acc, tail, delay, head, max(0.0, total - n_sub * h))


class Dynamics:
    """One vehicle model behind one interface, for a batch of vehicles.

    `start(pos, vel)` sets steady flight; `advance(cmd, dt)` flies a held command; `select(keep)`
    keeps some vehicles (finished batch runs are dropped); `pos_ne_m`, `vel_ne_mps` and
    `accel_ne_mps2` read the state. "paper" is `step` (its numbers unchanged bit for bit);
    "ardupilot" is `guided_step` with the fitted `GuidedParams`.
    """

    def __init__(
        self,
        name: DynamicsName = "ardupilot",
        paper: MulticopterParams = MulticopterParams(),
        guided: GuidedParams = GuidedParams(),
    ) -> None:
        if name not in DYNAMICS_NAMES:
            raise ValueError(f"dynamics must be one of {DYNAMICS_NAMES}, got {name!r}")
        self.name, self.paper, self.guided = name, paper, guided
        self._pos = np.zeros(2)
        self._vel = np.zeros(2)
        self._acc = np.zeros(2)
        self._state: GuidedState | None = None

    def start(self, pos_ne_m: ArrayLike, vel_ne_mps: ArrayLike) -> None:
        pos = np.array(pos_ne_m, dtype=float)
        vel = np.array(np.broadcast_to(vel_ne_mps, pos.shape), dtype=float)
        if self.name == "paper":
            self._pos, self._vel, self._acc = pos, vel, np.zeros_like(vel)
        else:
            self._state = guided_start(pos, vel, self.guided)

    def advance(self, cmd_vel_ne_mps: ArrayLike, dt_s: float) -> None:
        if self._state is None:
            old = self._vel
            self._pos, self._vel = step(self._pos, self._vel, cmd_vel_ne_mps, dt_s, self.paper)
            self._acc = (self._vel - old) / dt_s
        else:
            self._state = guided_step(self._state, cmd_vel_ne_mps, dt_s, self.guided)

    def select(self, keep: NDArray[np.intp]) -> None:
        if self._state is None:
            self._pos, self._vel, self._acc = self._pos[keep], self._vel[keep], self._acc[keep]
        else:
            self._state = self._state.select(keep)

    def stop(self) -> None:
        """Zero velocity and acceleration now (a vehicle resting on the ground)."""
        self.start(self.pos_ne_m, np.zeros_like(self.vel_ne_mps))

    @property
    def pos_ne_m(self) -> NDArray[np.float64]:
        return self._pos if self._state is None else self._state.pos_ne_m

    @property
    def vel_ne_mps(self) -> NDArray[np.float64]:
        return self._vel if self._state is None else self._state.vel_ne_mps

    @property
    def accel_ne_mps2(self) -> NDArray[np.float64]:
        return self._acc if self._state is None else self._state.accel_ne_mps2
