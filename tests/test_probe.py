"""The stall probe (control/probe.py): where the learned Jacobian misses an input's effect, the
stalled law is unstuck by the measured response, on the synthetic linear robot of test_mpc.py."""

from __future__ import annotations

import numpy as np
import pytest

from continuum_bench.contracts import N_INPUTS, SHAPE_DIM, TIP_DIM
from continuum_bench.control.hybrid import HybridConfig
from continuum_bench.control.mpc import MpcConfig
from continuum_bench.control.probe import ProbeConfig, StallProbe
from continuum_bench.envs import bezier
from tests.test_mpc import BASE_PX, DT_S, RADIUS_PX, LinearMpc, _LinearModels, _shape_map

NEVER_SEEN = np.full((2, 2), np.nan)


class BlindToInputZero(LinearMpc):
    """The learned Jacobians miss input 0 entirely (the robot bends with it all the same)."""

    def jacobians(self, obs):
        js, jp = super().jacobians(obs)
        js[:, 0] = 0.0
        jp[:, 0] = 0.0
        return js, jp


def _reference(u0: float) -> dict:
    s0, a, t0, c = _shape_map()
    u_ref = np.zeros(N_INPUTS)
    u_ref[0] = u0
    return {"shape_ref": s0 + a @ u_ref, "tip_ref": t0 + c @ u_ref}


def _run(ctl, ref: dict, steps: int, obstacle_px=NEVER_SEEN) -> tuple[np.ndarray, list[np.ndarray]]:
    s0, a, t0, c = _shape_map()
    u, commands = np.zeros(N_INPUTS), []
    for _ in range(steps):
        obs = {"shape": s0 + a @ u, "tip": t0 + c @ u, "u": u, **ref, "obstacle_px": obstacle_px}
        obs["obstacle_radius_px"] = RADIUS_PX
        action = np.asarray(ctl.predict(obs)[0], dtype=np.float64)
        assert np.abs(action - u).max() <= 0.15 + 1e-6
        u = action
        commands.append(u)
    return u, commands


def _errors(u: np.ndarray, ref: dict) -> tuple[float, float]:
    s0, a, t0, c = _shape_map()
    shape_px = float(np.linalg.norm(bezier.split_shape_vector(s0 + a @ u - ref["shape_ref"]), axis=-1).max())
    return shape_px, float(np.linalg.norm(t0 + c @ u - ref["tip_ref"]))


@pytest.mark.parametrize("enabled", [False, True])
def test_a_law_stalled_by_a_wrong_jacobian_reaches_its_reference_once_probed(enabled):
    ref = _reference(0.5)
    ctl = BlindToInputZero(
        _LinearModels(), BASE_PX, HybridConfig(), MpcConfig(), control_dt_s=DT_S, probe=ProbeConfig(enabled=enabled)
    )
    u, _ = _run(ctl, ref, 120)
    shape_px, tip_m = _errors(u, ref)
    if enabled:
        assert shape_px <= 2.0 and tip_m <= 1.5e-3  # within the bars
        assert ctl._probe.count == 1
        _, a, _, c = _shape_map()
        np.testing.assert_allclose(ctl._probe.correction[:SHAPE_DIM, 0], a[:, 0], atol=1e-6)
        np.testing.assert_allclose(ctl._probe.correction[SHAPE_DIM:, 0], c[:, 0], atol=1e-9)
    else:
        assert shape_px > 10.0  # the law never moves the input it cannot see


def test_the_probe_measures_each_column_after_its_settle_periods_and_then_ends():
    # A plant with a first-order lag (60 % of the way per period): a column read one period early
    # would be 0.6 A, after the 2 settle periods it is (1 − 0.4²) A.
    s0, a, t0, c = _shape_map()
    probe = StallProbe(ProbeConfig(probe_du=0.1, settle_periods=2))
    u0 = np.array([0.3, -0.2, 0.0, 0.0, 0.0, 0.0])
    steady = lambda u: np.concatenate([s0 + a @ u, t0 + c @ u])  # noqa: E731
    y = steady(u0)
    probe.start(u0)
    sent = []
    while True:
        command = probe.step({"shape": y[:SHAPE_DIM], "tip": y[SHAPE_DIM:], "u": u0})
        if command is None:
            break
        sent.append(command)
        y = y + 0.6 * (steady(command) - y)
    assert len(sent) == 2 * 2 * N_INPUTS  # each input: 2 periods out, 2 back
    np.testing.assert_allclose(sent[0] - u0, [-0.1, 0, 0, 0, 0, 0])  # toward the middle of the range
    np.testing.assert_allclose(sent[2], u0)
    np.testing.assert_allclose(sent[4] - u0, [0, 0.1, 0, 0, 0, 0])
    probe.finish(np.zeros((SHAPE_DIM + TIP_DIM, N_INPUTS)))
    expected = np.vstack([a, c])
    # input 0's column (the later ones also carry what of the previous input's return has not settled)
    np.testing.assert_allclose(probe.correction[:, 0], (1 - 0.4**2) * expected[:, 0], rtol=1e-6, atol=1e-9)
    assert not probe.probing


def test_a_column_measured_on_a_held_view_is_left_to_the_model():
    s0, a, t0, c = _shape_map()
    probe = StallProbe(ProbeConfig(settle_periods=1))
    u0 = np.zeros(N_INPUTS)
    probe.start(u0)
    u, k = u0.copy(), 0
    while True:
        obs = {"shape": s0 + a @ u, "tip": t0 + c @ u, "u": u, "shape_held": np.array([k == 1, False])}
        command = probe.step(obs)  # period 1 reads input 0's response: view 1 is held then
        if command is None:
            break
        u, k = command, k + 1
    learned = np.full((SHAPE_DIM + TIP_DIM, N_INPUTS), 7.0)
    probe.finish(learned)
    assert np.all(probe.correction[:, 0] == 0.0)  # input 0: no fresh measurement, the model stays
    np.testing.assert_allclose(probe.correction[:SHAPE_DIM, 1], a[:, 1] - 7.0, atol=1e-6)


def test_a_new_or_moving_reference_forgets_the_correction():
    probe = StallProbe()
    ref = _reference(0.5)
    probe.track(ref, allowed=True)
    probe.correction = np.ones((SHAPE_DIM + TIP_DIM, N_INPUTS))
    probe.track(ref, allowed=True)
    assert probe.correction is not None  # the same static reference
    probe.track(_reference(0.4), allowed=True)
    assert probe.correction is None  # a new one
    probe.correction = np.ones((SHAPE_DIM + TIP_DIM, N_INPUTS))
    probe.track({**ref, "tip_ref_rate": np.ones(TIP_DIM)}, allowed=True)
    assert probe.correction is None  # a moving one
    probe.track(ref, allowed=True)
    probe.correction = np.ones((SHAPE_DIM + TIP_DIM, N_INPUTS))
    probe.track(ref, allowed=False)
    assert probe.correction is None  # a moving scene


def test_no_probe_is_started_with_a_probe_command_predicted_into_the_margin():
    ctl = BlindToInputZero(_LinearModels(), BASE_PX, HybridConfig(), MpcConfig(), control_dt_s=DT_S)
    s0, a, t0, c = _shape_map()
    u = np.zeros(N_INPUTS)
    obs = {"shape": s0 + a @ u, "tip": t0 + c @ u, "u": u, **_reference(0.5), "obstacle_radius_px": RADIUS_PX}
    still = np.zeros((2, 2))
    # view 1: 7 px clear of the held body's tip (margin 6 px), 5 px once input 0's probe bends it
    # 2 px toward the obstacle; view 2: 3 px clear, on the side input 1's probe bends away from
    near_tip = np.array([[128.0 + 14.5, 220.0], [128.0 - 10.5, 150.0]])
    assert not ctl._probes_clear(obs, u, (near_tip, still, RADIUS_PX))
    mirrored = near_tip.copy()
    mirrored[0, 0] = 128.0 - 14.5  # input 0's probe bends view 1 away from it: every probe stays clear
    assert ctl._probes_clear(obs, u, (mirrored, still, RADIUS_PX))
    assert ctl._probes_clear(obs, u, (NEVER_SEEN, still, np.full(2, np.nan)))


def test_a_probe_stops_when_the_reference_starts_to_move_and_a_new_reference_restarts_the_count():
    ref = _reference(0.5)
    ctl = BlindToInputZero(_LinearModels(), BASE_PX, HybridConfig(), MpcConfig(), control_dt_s=DT_S)
    s0, a, t0, c = _shape_map()
    u = np.zeros(N_INPUTS)

    def obs_at(u, ref):
        return {"shape": s0 + a @ u, "tip": t0 + c @ u, "u": u, **ref, "obstacle_px": NEVER_SEEN}

    for _ in range(60):
        if ctl._probe.probing:
            break
        u = np.asarray(ctl.predict(obs_at(u, ref))[0], dtype=np.float64)
    assert ctl._probe.probing
    moving = {**ref, "tip_ref_rate": np.full(TIP_DIM, 1e-3)}
    u = np.asarray(ctl.predict(obs_at(u, moving))[0], dtype=np.float64)
    assert not ctl._probe.probing and ctl._probe.correction is None and not ctl.last_terms.get("probe")
    ctl._balance.active = True  # as if the law had stalled: a new static reference counts afresh
    ctl.predict(obs_at(u, _reference(0.3)))
    assert not ctl._probe.probing and not ctl._balance.active


def test_probe_config_refuses_bad_values():
    for bad in ({"probe_du": 0.0}, {"probe_du": 0.6}, {"settle_periods": 0}, {"max_probes": 1.5}):
        with pytest.raises(ValueError):
            ProbeConfig(**bad)
    with pytest.raises(ValueError):
        ProbeConfig(settle_periods=True)
    with pytest.raises(ValueError, match="rate limit"):
        BlindToInputZero(_LinearModels(), BASE_PX, HybridConfig(), MpcConfig(max_du_per_step=0.04), control_dt_s=DT_S)


class TooWeakOnInputZero(LinearMpc):
    """The learned Jacobians see a fifth of input 0's effect: the law overshoots on it every period."""

    def jacobians(self, obs):
        js, jp = super().jacobians(obs)
        js, jp = js.copy(), jp.copy()
        js[:, 0] *= 0.2
        jp[:, 0] *= 0.2
        return js, jp


@pytest.mark.parametrize("unsettled_periods", [None, 40])
def test_a_law_that_hunts_near_its_reference_is_probed_after_the_unsettled_periods(unsettled_periods):
    from continuum_bench.harness.metrics import chatter_periods

    ref = _reference(0.5)
    probe = ProbeConfig(unsettled_periods=unsettled_periods)
    ctl = TooWeakOnInputZero(_LinearModels(), BASE_PX, HybridConfig(), MpcConfig(), control_dt_s=DT_S, probe=probe)
    u, commands = _run(ctl, ref, 160)
    tail = np.asarray(commands[-40:])
    if unsettled_periods is None:
        assert ctl._probe.count == 0  # it never stalls: the stall trigger alone does not fire
        assert chatter_periods(tail) >= 30  # input 0 alternates to the end
    else:
        assert ctl._probe.count == 1
        assert chatter_periods(tail) == 0
        shape_px, tip_m = _errors(u, ref)
        assert shape_px <= 1.0 and tip_m <= 1.0e-3  # settled in the hold band


def test_the_unsettled_count_needs_the_law_sent_near_a_static_reference():
    probe = StallProbe(ProbeConfig(unsettled_periods=3))
    ref = _reference(0.5)
    s0, a, t0, c = _shape_map()
    u = np.zeros(N_INPUTS)
    u[0] = 0.49  # 0.01 short of the reference: near
    near = {"shape": s0 + a @ u, "tip": t0 + c @ u, "u": u, **ref}
    for _ in range(2):
        probe.note(near, law_sent=True)
    probe.note(near, law_sent=False)  # the planner's or the hold's period: the count restarts
    for _ in range(2):
        probe.note(near, law_sent=True)
    assert not probe.unsettled
    probe.note(near, law_sent=True)
    assert probe.unsettled
    far = {**near, "tip": near["tip"] + 0.01}  # 10 mm off: not near
    probe.note(far, law_sent=True)
    assert not probe.unsettled
    with pytest.raises(ValueError, match="unsettled_periods"):
        ProbeConfig(unsettled_periods=0)


@pytest.mark.parametrize("after_failed_detour", [False, True])
def test_a_detour_search_that_found_no_path_starts_a_probe(after_failed_detour):
    ctl = BlindToInputZero(
        _LinearModels(),
        BASE_PX,
        HybridConfig(),
        MpcConfig(),
        control_dt_s=DT_S,
        probe=ProbeConfig(after_failed_detour=after_failed_detour),
    )
    s0, a, t0, c = _shape_map()
    u = np.zeros(N_INPUTS)
    obs = {"shape": s0, "tip": t0, "u": u, **_reference(0.5), "obstacle_px": BASE_PX + 500.0}
    obs["obstacle_radius_px"] = RADIUS_PX
    ctl.predict(obs)
    assert not ctl.last_terms.get("probe")  # nothing stalled, no search failed: no probe
    ctl._detour_failed = True  # what control/detour.py's `follow` records when its search finds no path
    ctl.predict(obs)
    assert bool(ctl.last_terms.get("probe")) is after_failed_detour
    assert ctl._detour_failed is not after_failed_detour  # a probe that starts consumes the trigger


@pytest.mark.parametrize("local", [False, True])
def test_a_local_correction_applies_only_near_the_command_it_was_measured_at(local):
    s0, a, t0, c = _shape_map()
    probe = StallProbe(ProbeConfig(local_radius_u=0.5))
    u0 = np.array([0.3, -0.2, 0.0, 0.0, 0.0, 0.0])
    y = np.concatenate([s0 + a @ u0, t0 + c @ u0])
    probe.start(u0, local=local)
    while (command := probe.step({"shape": y[:SHAPE_DIM], "tip": y[SHAPE_DIM:], "u": u0})) is not None:
        y = np.concatenate([s0 + a @ command, t0 + c @ command])  # a plant that settles within a period
    js, jp = np.zeros((SHAPE_DIM, N_INPUTS)), np.zeros((TIP_DIM, N_INPUTS))
    probe.finish(np.vstack([js, jp]))  # a learned Jacobian of zeros: the correction is the measured one
    near, far = u0 + 0.4, u0 - np.array([0.0, 0.0, 0.6, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(probe.corrected(js, jp, near)[0], a, atol=1e-9)
    np.testing.assert_allclose(probe.corrected(js, jp)[1], c, atol=1e-9)  # no command given: everywhere
    far_js, far_jp = probe.corrected(js, jp, far)
    if local:
        assert not far_js.any() and not far_jp.any()
    else:
        np.testing.assert_allclose(far_js, a, atol=1e-9)
