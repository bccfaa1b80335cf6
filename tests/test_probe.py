"""The stall probe (control/probe.py): where the learned Jacobian misses an input's effect, the
stalled law is unstuck by the measured response, on the synthetic linear robot of test_mpc.py."""

from __future__ import annotations

import numpy as np
import pytest

from continuum_bench.contracts import N_INPUTS, SHAPE_DIM, TIP_DIM
from continuum_bench.control.hold import HoldConfig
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


def test_the_probe_measures_each_column_and_then_ends():
    s0, a, t0, c = _shape_map()
    probe = StallProbe(ProbeConfig(probe_du=0.1, settle_periods=1))
    u0 = np.array([0.3, -0.2, 0.0, 0.0, 0.0, 0.0])
    probe.start(u0)
    u, sent = u0.copy(), []
    while True:
        command = probe.step({"shape": s0 + a @ u, "tip": t0 + c @ u, "u": u})
        if command is None:
            break
        sent.append(command)
        u = command
    assert len(sent) == 2 * N_INPUTS  # a probe and a return per input
    np.testing.assert_allclose(sent[0] - u0, [-0.1, 0, 0, 0, 0, 0])  # toward the middle of the range
    np.testing.assert_allclose(sent[2] - u0, [0, 0.1, 0, 0, 0, 0])
    learned = np.zeros((SHAPE_DIM + TIP_DIM, N_INPUTS))
    probe.finish(learned)
    np.testing.assert_allclose(probe.correction, np.vstack([a, c]), atol=1e-9)
    assert not probe.probing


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
    on_body = np.array([[128.0, 160.0], [128.0, 160.0]])  # on the straight body in both views
    far = np.array([[20.0, 20.0], [20.0, 20.0]])
    assert not ctl._probes_clear(obs, u, (on_body, np.zeros((2, 2)), RADIUS_PX))
    assert ctl._probes_clear(obs, u, (far, np.zeros((2, 2)), RADIUS_PX))
    assert ctl._probes_clear(obs, u, (NEVER_SEEN, np.zeros((2, 2)), np.full(2, np.nan)))


def test_probe_config_refuses_bad_values():
    for bad in ({"probe_du": 0.0}, {"probe_du": 0.6}, {"settle_periods": 0}, {"max_probes": 1.5}):
        with pytest.raises(ValueError):
            ProbeConfig(**bad)
    with pytest.raises(ValueError):
        ProbeConfig(settle_periods=True)
    assert HoldConfig().balance  # the probe's trigger is the balance's stall detector
