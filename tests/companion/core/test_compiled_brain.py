"""The Brain on the compiled kernels equals the Brain on the numpy reference, step by step.

Seeded random encounters of one drone with several neighbours (RSSI, UWB, both, neither; new
neighbours, duplicates, older and wrapped sequence numbers, silences long enough to free a
slot, gated outliers, a neighbour on top of the drone, walls nearby) are flown on the compiled
path; at every step the numpy Brain takes the same step from the same state, and the command, rule,
rejections, filter states and slot bookkeeping must agree (1e-9 on floats, 1e-9 relative on the
hypotheses' accumulated log-likelihoods, exactly on the rest), for one filter per neighbour and
for K hypotheses, for the "paper" and the "combined" policy, with the turning prediction
(own yaw rate, `yaw_rate_model`) and without, and for the batched kernel as the simulator
drives it. Flown independently the two paths drift apart by rounding only (checked at 1e-6
over a whole paper encounter).

With K hypotheses the scores of a new slot tie (a range does not tell the turned guesses
apart; nor, later, mirror images), so which of the tied hypotheses is the estimate is decided
by rounding on either path: there the test checks that both picks are tied maxima (within 1e-9
relative) and that every hypothesis' filter and score agree, and skips the command of that step.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from companion.core import compiled
from companion.core.brain import BatchBrain, Brain, BrainParams, OwnArrays, ReceptionArrays
from companion.core.methods import with_method
from companion.core.task import Arena, TaskParams
from companion.core.types import NeighbourMessage, OwnState, Reception

pytestmark = pytest.mark.skipif(
    not compiled.available(),
    reason=f"compiled kernels unavailable: {compiled.unavailable_reason()}",
)
BASE = BrainParams(task=TaskParams(arena=Arena.square(4.0)))
VARIANTS = {
    "paper": BASE,
    "hypotheses": replace(BASE, hypotheses=8),
    "gate_uwb_init": replace(BASE, gate_chi2=6.6, init_distance_m=1.5, hypotheses=3),
    "one_metre": replace(BASE, init_guess="one_metre", hypotheses=4),
    "combined": replace(BASE, task=replace(BASE.task, policy="combined")),
    "turning": replace(BASE, yaw_rate_model=True),
    "k8_combined_turning": replace(
        BASE, hypotheses=8, yaw_rate_model=True, task=replace(BASE.task, policy="combined")
    ),
    # the default method: the above + fading memory, uncertainty margins, the start weave
    "default": with_method(BASE, "swarmlink"),
}


def _encounter(seed: int, steps: int = 120, n_nb: int = 5):
    """Per step: time, own state and receptions (a mix of every case the Brain handles)."""
    rng = np.random.default_rng(seed)
    seq = {j: int(rng.integers(0, 2**32)) for j in range(1, n_nb + 1)}
    out = []
    for k in range(steps):
        t = 0.2 * k
        pos = rng.uniform(-0.2, 4.2, 2)  # sometimes outside the arena, often near a wall
        own = OwnState(t, *rng.normal(0, 0.4, 2), rng.uniform(-4, 4), 1.0, *pos)
        recs = []
        for j in seq:
            if 40 <= k < 55 and j == 1:  # a silence: slot 1 is freed and later reused
                continue
            if rng.random() < 0.15:
                continue
            seq[j] = (seq[j] + int(rng.integers(1, 3))) % 2**32
            s = seq[j] if rng.random() > 0.1 else (seq[j] - 3) % 2**32  # some older ones
            d = rng.uniform(0.05, 3.0)
            rssi = -63 - 20 * np.log10(d) + rng.normal(0, 5)
            if rng.random() < 0.05:
                rssi += 40.0  # an outlier for the gate
            kind = rng.integers(0, 4)
            msg = NeighbourMessage(j, s, *rng.normal(0, 0.5, 2), rng.uniform(-4, 4), 1.0)
            t_rx = t - rng.uniform(0, 0.05)
            recs.append(
                Reception(
                    msg,
                    t_rx,
                    rssi_dbm=float(rssi) if kind in (0, 2) else None,
                    range_m=float(d + rng.normal(0, 0.1)) if kind in (1, 2) else None,
                )
            )
            if rng.random() < 0.1:
                recs.append(recs[-1])  # a duplicate
        out.append((t, own, recs))
    return out


def _own_arrays(own: OwnState, yaw_rate_radps: float) -> OwnArrays:
    return OwnArrays(
        own.vx_body_mps, own.vy_body_mps, own.yaw_rad, own.height_m, own.north_m, own.east_m,
        yaw_rate_radps,
    )  # fmt: skip


def _copy(state):
    return type(state)(*(None if a is None else a.copy() for a in state))


def _compare_states(a, b):
    for name, x, y in zip(a._fields, a, b, strict=True):
        if x is None:
            assert y is None or name in ("x", "P", "direction_ne"), name
        elif x.dtype.kind == "f":
            # the hypotheses' scores add log-likelihoods that reach -1e3: compared relatively
            rtol = 1e-9 if name == "hll" else 0.0
            np.testing.assert_allclose(x, y, rtol=rtol, atol=1e-9, err_msg=name)
        else:
            np.testing.assert_array_equal(x, y, err_msg=name)


@pytest.mark.parametrize("variant", list(VARIANTS))
@pytest.mark.parametrize("seed", [1, 2])
def test_single_brain_compiled_equals_numpy(variant, seed):
    params = VARIANTS[variant]
    fast = Brain(params, 0)
    with compiled.use_numpy():
        ref = Brain(params, 0)
    assert (fast.backend.name, ref.backend.name) == ("numba", "numpy")
    rules = set()
    n_ties = n_compared = 0
    rates = np.random.default_rng(seed).normal(0.0, 0.6, 1000)
    for k, (t, own, recs) in enumerate(_encounter(seed)):
        # the same step from the same state (a copy: a Brain updates its arrays in place)
        ref.state, ref._slot_of = _copy(fast.state), dict(fast._slot_of)
        if params.yaw_rate_model:  # the own yaw rate as the daemon will pass it
            own_a = _own_arrays(own, float(rates[k]))
            cmd, diag = fast._step(t, own_a, recs)
            with compiled.use_numpy():
                cmd_ref, diag_ref = ref._step(t, own_a, recs)
        else:
            cmd, diag = fast.step(t, own, recs)
            with compiled.use_numpy():
                cmd_ref, diag_ref = ref.step(t, own, recs)
        if params.hypotheses > 1:  # the command (and so its direction) follows the pick
            untied = {"x": None, "P": None, "direction_ne": None}
            _compare_states(fast.state._replace(**untied), ref.state._replace(**untied))
            if _tied_picks(fast.state, ref.state):
                n_ties += 1
                continue
        n_compared += 1
        assert cmd.rule == cmd_ref.rule
        np.testing.assert_allclose(
            [cmd.vx_body_mps, cmd.vy_body_mps],
            [cmd_ref.vx_body_mps, cmd_ref.vy_body_mps],
            rtol=0,
            atol=1e-9,
        )
        for f in ("n_rejected", "n_accepted", "n_ignored", "n_gated", "n_reset", "created"):
            assert getattr(diag, f) == getattr(diag_ref, f), f
        assert diag.freed == diag_ref.freed
        assert diag.velocity_in_cones == diag_ref.velocity_in_cones
        assert diag.wall_distance_m == pytest.approx(diag_ref.wall_distance_m, abs=1e-12)
        for nb, nb_ref in zip(diag.neighbours, diag_ref.neighbours, strict=True):
            assert (nb.sender_id, nb.slot) == (nb_ref.sender_id, nb_ref.slot)
            for f in ("range_m", "bearing_rad", "cone_alpha_rad", "last_rx_s"):
                assert getattr(nb, f) == pytest.approx(getattr(nb_ref, f), abs=1e-9), f
        _compare_states(fast.state, ref.state)
        rules.add(cmd.rule)
    assert len(rules) >= 3  # the encounter exercised several rules, not one
    assert n_compared > 3 * n_ties


def _pick(state, s: int) -> int:
    """Which hypothesis of slot `s` is the estimate."""
    return int(np.flatnonzero((state.hx[s] == state.x[s]).all(-1))[0])


def _tied_picks(fast, ref) -> bool:
    """Did the two paths pick different hypotheses anywhere? Only allowed between tied maxima."""
    differ = False
    for s in np.flatnonzero(fast.active):
        a, b = _pick(fast, s), _pick(ref, s)
        if a != b:
            top = ref.hll[s].max()
            assert ref.hll[s, a] == pytest.approx(top, rel=1e-9, abs=1e-9)
            assert ref.hll[s, b] == pytest.approx(top, rel=1e-9, abs=1e-9)
            differ = True
    return differ


def test_independent_paper_runs_agree_to_rounding():
    fast = Brain(BASE, 0)
    with compiled.use_numpy():
        ref = Brain(BASE, 0)
    worst = 0.0
    for t, own, recs in _encounter(11):
        cmd, _ = fast.step(t, own, recs)
        with compiled.use_numpy():
            cmd_ref, _ = ref.step(t, own, recs)
        assert cmd.rule == cmd_ref.rule
        worst = max(worst, abs(cmd.vx_body_mps - cmd_ref.vx_body_mps))
        worst = max(worst, float(np.abs(fast.state.x - ref.state.x).max()))
    assert worst < 1e-6


BATCH_VARIANTS = {  # one filter per neighbour: no ties to break
    "paper": BASE,
    "gate": replace(BASE, gate_chi2=6.6),
    "combined": VARIANTS["combined"],
    "combined_turning": replace(VARIANTS["combined"], yaw_rate_model=True, gate_chi2=6.6),
    "margins_weave": replace(  # the default's decision pieces, on one filter per neighbour
        VARIANTS["combined"],
        cones=replace(BASE.cones, uncertainty_sigmas=2.0),
        task=replace(BASE.task, policy="combined", start_weave_s=4.0, start_weave_radps=0.4),
    ),
}


@pytest.mark.parametrize("variant", list(BATCH_VARIANTS))
def test_batched_brain_compiled_equals_numpy(variant):
    params = BATCH_VARIANTS[variant]
    rng = np.random.default_rng(8)
    r, n = 6, 4
    fast = BatchBrain(params, (r, n), n)
    with compiled.use_numpy():
        ref = BatchBrain(params, (r, n), n)
    assert (fast.backend.name, ref.backend.name) == ("numba", "numpy")
    rules = set()
    for k in range(60):
        pos = rng.uniform(0.0, 4.0, (r, n, 2))
        own = OwnArrays(
            *rng.normal(0, 0.4, (2, r, n)), rng.uniform(-3, 3, (r, n)), np.ones((r, n)),
            pos[..., 0], pos[..., 1], rng.normal(0, 0.6, (r, n)),
        )  # fmt: skip
        d = np.maximum(np.linalg.norm(pos[:, None] - pos[:, :, None], axis=-1), 0.05)
        heard = ~np.eye(n, dtype=bool) & (rng.random((r, n, n)) < 0.8)
        rx = ReceptionArrays(
            heard, np.full((r, n, n), k + 1), *rng.normal(0, 0.4, (2, r, n, n)),
            rng.uniform(-3, 3, (r, n, n)), np.ones((r, n, n)), np.full((r, n, n), 0.2 * k),
            -63.0 - 20 * np.log10(d) + rng.normal(0, 5, (r, n, n)),
            np.where(rng.random((r, n, n)) < 0.3, d, np.nan),
        )  # fmt: skip
        ref.state = fast.state
        out = fast.step(0.2 * k, own, rx)
        with compiled.use_numpy():
            out_ref = ref.step(0.2 * k, own, rx)
        np.testing.assert_array_equal(out.rule, out_ref.rule)
        rules.update(out.rule.ravel().tolist())
        np.testing.assert_allclose(out.command_body_mps, out_ref.command_body_mps, atol=1e-9)
        for name, a, b in zip(
            *(out.diagnostics._fields, out.diagnostics, out_ref.diagnostics), strict=True
        ):
            a, b = np.asarray(a), np.asarray(b)
            if a.dtype.kind == "f":
                np.testing.assert_allclose(a, b, rtol=0, atol=1e-9, err_msg=name)
            else:
                np.testing.assert_array_equal(a, b, err_msg=name)
        _compare_states(fast.state, ref.state)
        if k == 30:  # drop finished runs, as the simulator does
            fast.select([0, 2, 3, 5])
            ref.select([0, 2, 3, 5])
            r = 4
    assert len(rules) >= 3  # several rules were compared, not one


def test_turning_prediction_is_used_and_differs_from_eq_4():
    """The compiled turning prediction is the turning one (not eq. 4 under another name)."""
    params = VARIANTS["turning"]
    turning, plain = Brain(params, 0), Brain(replace(params, yaw_rate_model=False), 0)
    for t, own, recs in _encounter(5, steps=20):
        turning._step(t, _own_arrays(own, 0.8), recs)
        plain._step(t, _own_arrays(own, 0.8), recs)
    assert np.abs(turning.state.x - plain.state.x).max() > 1e-3


@pytest.mark.parametrize("policy", ["paper", "combined"])
def test_cone_margin_widens_each_cone_as_a_larger_radius(policy):
    """The compiled decision's per-neighbour margin is added to 2r in eq. 12: a margin m is
    the numpy reference with the radius r + m / 2 (epsilon given, so it does not move)."""
    from companion.core.brain import decide_step, initial_state, select_backend
    from companion.core.cones import ConeParams, expansion_angle_rad

    cones = ConeParams(radius_m=0.1, epsilon_alpha_m=0.4)
    params = replace(BASE, cones=cones, task=replace(BASE.task, policy=policy))
    rng = np.random.default_rng(3)
    r, s = 50, 4
    state = initial_state((r,), s)._replace(
        x=rng.normal(0, 0.8, (r, s, 10)), active=rng.random((r, s)) < 0.8,
        last_rx_s=np.zeros((r, s)),
    )  # fmt: skip
    pos = rng.uniform(0.0, 4.0, (r, 2))
    own = OwnArrays(*rng.normal(0, 0.4, (2, r)), rng.uniform(-3, 3, r), np.ones(r), *pos.T)
    per_slot = rng.uniform(0.0, 0.6, (r, s))
    kernels = select_backend(params)
    _, _, _, info = kernels.kernel_decide(state, 0.1, own, cone_margin_m=per_slot)
    for m in (0.0, 0.3):
        wide = replace(params, cones=replace(cones, radius_m=0.1 + m / 2))
        with compiled.use_numpy():
            st_ref, cmd_ref, rule_ref, info_ref = decide_step(wide, state, 0.1, own)
        st, cmd, rule, info_m = kernels.kernel_decide(
            state, 0.1, own, cone_margin_m=np.full((r, s), m)
        )
        np.testing.assert_array_equal(rule, rule_ref)
        np.testing.assert_allclose(cmd, cmd_ref, rtol=0, atol=1e-9)
        np.testing.assert_allclose(st.direction_ne, st_ref.direction_ne, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(info_m["n_rejected"], info_ref["n_rejected"])
        np.testing.assert_allclose(info_m["cone_alpha_rad"], info_ref["cone_alpha_rad"], atol=1e-12)
        # each slot's own margin: its cone is that of the radius r + margin / 2
        want = expansion_angle_rad(info["range_m"], 0.1 + per_slot / 2, 0.4, cones.kappa_alpha)
        np.testing.assert_allclose(info["cone_alpha_rad"], want, rtol=0, atol=1e-12)
        assert len(set(rule_ref.tolist())) >= 2


def test_models_the_kernels_do_not_know_take_the_numpy_path():
    from companion.core.compiled import brain_glue
    from companion.core.models import Models, RssiModel

    class Louder(RssiModel):
        def linearise(self, x):
            lin = super().linearise(x)
            return lin._replace(h=lin.h + 6.0)

    params = replace(BASE, models=Models(rssi=Louder()))
    assert brain_glue.support(BASE).ingest and not brain_glue.support(params).ingest
    fast = Brain(params, 0)
    with compiled.use_numpy():
        ref = Brain(params, 0)
    for t, own, recs in _encounter(4, steps=30):
        ref.state, ref._slot_of = fast.state, dict(fast._slot_of)
        cmd, _ = fast.step(t, own, recs)
        with compiled.use_numpy():
            cmd_ref, _ = ref.step(t, own, recs)
        assert cmd.rule == cmd_ref.rule
        np.testing.assert_allclose(cmd.vx_body_mps, cmd_ref.vx_body_mps, rtol=0, atol=1e-9)
        # the Louder model's 6 dB would show far above 1e-9 had a kernel run it as RssiModel
        np.testing.assert_allclose(fast.state.x, ref.state.x, rtol=0, atol=1e-9)


def test_a_batch_state_someone_took_is_not_changed_by_later_steps():
    """A BatchBrain updates its filters in place only while no one else holds its state."""
    rng = np.random.default_rng(2)
    r, n = 3, 3
    brain = BatchBrain(replace(BASE, hypotheses=2), (r, n), n)

    def step(k: int):
        pos = rng.uniform(0.0, 4.0, (r, n, 2))
        own = OwnArrays(*rng.normal(0, 0.4, (2, r, n)), np.zeros((r, n)), np.ones((r, n)),
                        pos[..., 0], pos[..., 1])  # fmt: skip
        rx = ReceptionArrays.empty((r, n), n)._replace(
            received=~np.eye(n, dtype=bool)[None].repeat(r, 0),
            seq=np.full((r, n, n), k + 1), rx_time_s=np.full((r, n, n), 0.2 * k),
            rssi_dbm=rng.normal(-65.0, 5.0, (r, n, n)),
        )  # fmt: skip
        return brain.step(0.2 * k, own, rx)

    for k in range(3):
        step(k)
    taken = brain.state
    kept = _copy(taken)
    for k in range(3, 6):
        step(k)
    for name, a, b in zip(taken._fields, taken, kept, strict=True):
        np.testing.assert_array_equal(a, b, err_msg=name)
    assert not np.array_equal(brain.state.x, kept.x)  # the brain itself moved on
