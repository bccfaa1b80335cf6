"""node_mpc's moving-obstacle command (control/null_space.py): the online tip-Jacobian correction on
a linear robot whose tip response is known, and the body step down a known cost."""

import numpy as np
import pytest

from continuum_bench.control.hold import HoldConfig
from continuum_bench.control.jacobians import damped_pinv
from continuum_bench.control.mpc import PredictiveController
from continuum_bench.control.null_space import (
    ChatterGuard,
    NullSpaceConfig,
    ReversalGate,
    TipJacobianCorrection,
    _parabola_argmin,
    descend,
    line_search,
)


def _tip_law_errors(j_true: np.ndarray, j_model: np.ndarray, correct: bool, periods: int = 40) -> np.ndarray:
    """|e| per period of the position law Δu = 0.4 pinv(J) e on the robot x_{k+1} = x_k + J_true Δu."""
    fix = TipJacobianCorrection(NullSpaceConfig(jacobian_gain=0.3 if correct else 0.0))
    x, ref = np.zeros(3), np.array([4e-3, -3e-3, 2e-3])
    errors = []
    for _ in range(periods):
        j = fix.corrected(j_model, x)
        du = np.clip(0.4 * damped_pinv(j, 1e-4) @ (ref - x), -0.15, 0.15)
        fix.sent(x, du)
        x = x + j_true @ du
        errors.append(np.linalg.norm(ref - x))
    return np.array(errors)


def test_the_corrected_jacobian_stops_a_tip_law_that_overshoots_on_a_too_small_learned_jacobian():
    rng = np.random.default_rng(0)
    j_true = rng.normal(0.0, 0.05, (3, 6))  # m per command unit
    j_model = j_true / 6.0  # learned sensitivity six times too small: the plain law overshoots 2.4x per period
    plain = _tip_law_errors(j_true, j_model, correct=False)
    fixed = _tip_law_errors(j_true, j_model, correct=True)
    assert plain[-1] > plain[0]  # the plain law's swing grows (to 13 mm here)
    # the corrected law stays near the reference (within 1.3 mm here: below `min_du` it stops learning
    # and the correction fades, so the swing regrows until a step is large enough to correct it again)
    assert fixed[10:].max() < 0.2 * fixed[0] < 0.2 * plain[-1]


def test_an_exact_jacobian_is_left_as_it_is():
    rng = np.random.default_rng(1)
    j_true = rng.normal(0.0, 0.05, (3, 6))
    errors = _tip_law_errors(j_true, j_true, correct=True, periods=20)
    assert errors[-1] < 1e-3 * errors[0]


@pytest.mark.parametrize("best", [0.0, 0.3, 0.5, 1.0])
def test_the_step_length_is_the_parabolas_minimizer_within_the_cap(best):
    cost = [(a - best) ** 2 for a in (0.0, 0.5, 1.0)]
    assert _parabola_argmin(*cost) == pytest.approx(best)
    assert _parabola_argmin(0.0, 1.0, 3.0) == 0.0  # every step costs more: none
    assert _parabola_argmin(3.0, 1.0, 0.0) == 1.0  # descending all the way: the full cap


@pytest.mark.parametrize("fraction", [None, 0.5])
def test_a_step_the_tip_did_not_follow_leaves_the_corrected_jacobian_well_conditioned(fraction):
    rng = np.random.default_rng(2)
    j = rng.normal(0.0, 0.05, (3, 6))
    fix = TipJacobianCorrection(NullSpaceConfig(jacobian_gain=1.0, decay=1.0, min_singular_fraction=fraction))
    du = np.linalg.svd(j)[2][2] * 0.05  # a step along the least-sensitive direction ...
    fix.corrected(j, np.zeros(3))
    fix.sent(np.zeros(3), du)
    corrected = fix.corrected(j, np.zeros(3))  # ... that the tip did not follow (stiction)
    least = np.linalg.svd(j, compute_uv=False)[-1]
    got = np.linalg.svd(corrected, compute_uv=False)
    if fraction is None:  # the rank-one update cancels that direction: the tip law would divide by ~0
        assert got[-1] < 1e-6 * least
    else:
        assert got[-1] == pytest.approx(fraction * least)
        assert got[:2] == pytest.approx(np.linalg.svd(j + fix.correction, compute_uv=False)[:2])
        # the same null space: what the body may move without moving the tip
        null = np.linalg.svd(j + fix.correction)[2][3:]
        np.testing.assert_allclose(corrected @ null.T, 0.0, atol=1e-12)


def test_null_space_config_refuses_bad_values():
    for bad in (
        {"jacobian_gain": 1.5},
        {"decay": 1.5},
        {"min_du": 0.0},
        {"direction_memory": -1.0},
        {"min_singular_fraction": 0.0},
        {"tip_headroom_m": 0.0},
        {"min_step_fraction": 1.5},
        {"min_reversal": -0.01},
        {"headroom_periods": 0},
        {"headroom_periods": 1.5},
        {"max_reversal_run": 0},
        {"max_reversal_run": 2.5},
        {"max_reversal_run": True},
        {"repel_target_mm": 0.0},
        {"repel_push_mm": 0.0},
        {"repel_max_du": 0.0},
    ):
        with pytest.raises(ValueError):
            NullSpaceConfig(**bad)


class _Models:
    control_dt_s = 0.05

    def pair(self):
        return self


class _QuadraticCost(PredictiveController):
    """J(plan) = Σ_k ‖u_k − goal‖²: the predicted cost of a robot whose best pose is `goal`."""

    goal = np.zeros(6)

    def _score(self, obs, plans, obstacle, scene):
        j = ((plans - self.goal) ** 2).sum((-1, -2))
        return j, np.zeros((1, *plans.shape[:2], 24)), np.full(plans.shape[:2], 30.0)


def _descend_once(ctrl, jp: np.ndarray, u: np.ndarray, tip_error_m: float = 0.0) -> np.ndarray:
    """One moving-obstacle command with the measured tip `tip_error_m` off its reference (along x)."""
    obs = {"shape": np.zeros(24), "tip": np.array([tip_error_m, 0.0, 0.0]), "tip_ref": np.zeros(3), "u": u}
    hold = np.repeat(u[None], ctrl.mpc.horizon, axis=0)
    return descend(ctrl, obs, u, hold, jp, None, {"kind": "moving"})


def test_the_body_steps_down_the_cost_in_the_tips_null_space_within_the_cap():
    rng = np.random.default_rng(2)
    jp = rng.normal(0.0, 0.05, (3, 6))
    null = np.eye(6) - np.linalg.pinv(jp) @ jp
    ctrl = _QuadraticCost(_Models(), np.zeros((2, 2)), null_space_config=NullSpaceConfig(jacobian_gain=0.0))
    cap = ctrl.mpc.body_step_cap
    u = np.zeros(6)
    ctrl.goal = null @ rng.normal(0.0, 1.0, 6)  # far: the full cap
    step = _descend_once(ctrl, jp, u) - u
    assert np.abs(jp @ step).max() < 1e-9  # the tip does not move (to first order)
    cosine = step @ ctrl.goal / (np.linalg.norm(step) * np.linalg.norm(ctrl.goal))
    assert cosine > 0.999  # straight down the cost
    assert np.abs(step).max() == pytest.approx(cap)
    ctrl.reset()
    ctrl.goal = 0.2 * cap * ctrl.goal / np.abs(ctrl.goal).max()  # near: a shorter step, toward it
    step = _descend_once(ctrl, jp, u) - u
    assert 0.0 < np.abs(step).max() < 0.5 * cap
    assert step @ ctrl.goal > 0


@pytest.mark.parametrize(
    "headroom_m,tip_error_m,fraction", [(None, 2e-3, 1.0), (3e-3, 0.0, 1.0), (3e-3, 0.6e-3, 0.8), (3e-3, 2.9e-3, 0.5)]
)
def test_the_body_step_shrinks_with_the_tips_error_by_the_headroom(headroom_m, tip_error_m, fraction):
    rng = np.random.default_rng(3)
    jp = rng.normal(0.0, 0.05, (3, 6))
    null = np.eye(6) - np.linalg.pinv(jp) @ jp
    ns = NullSpaceConfig(jacobian_gain=0.0, tip_headroom_m=headroom_m)
    ctrl = _QuadraticCost(_Models(), np.zeros((2, 2)), null_space_config=ns)
    ctrl.goal = null @ rng.normal(0.0, 1.0, 6)  # far: the full cap where the tip is on its reference
    u = np.zeros(6)
    obs = {"shape": np.zeros(24), "tip": np.array([tip_error_m, 0.0, 0.0]), "tip_ref": np.zeros(3), "u": u}
    step = descend(ctrl, obs, u, np.repeat(u[None], ctrl.mpc.horizon, axis=0), jp, None, {"kind": "moving"}) - u
    body = null @ step  # the tip law's part lies in the row space of the tip Jacobian
    assert np.abs(body).max() == pytest.approx(fraction * ctrl.mpc.body_step_cap)


@pytest.mark.parametrize("periods,fractions", [(1, [0.5, 1.0, 0.5, 1.0, 1.0]), (3, [0.5, 0.5, 0.5, 0.5, 0.5])])
def test_the_headroom_reads_the_largest_tip_error_of_its_window(periods, fractions):
    """A tip error that swings from period to period (2.9 mm, 0, 2.9 mm, 0, 0) shortens the body step in
    the periods where it is small too while it is inside the window: the step does not swing with it."""
    rng = np.random.default_rng(3)
    jp = rng.normal(0.0, 0.05, (3, 6))
    null = np.eye(6) - np.linalg.pinv(jp) @ jp
    ns = NullSpaceConfig(jacobian_gain=0.0, tip_headroom_m=3e-3, headroom_periods=periods)
    ctrl = _QuadraticCost(_Models(), np.zeros((2, 2)), null_space_config=ns)
    ctrl.goal = null @ rng.normal(0.0, 1.0, 6)  # far: the full cap where the tip is on its reference
    u = np.zeros(6)
    cap = ctrl.mpc.body_step_cap
    got = [np.abs(null @ (_descend_once(ctrl, jp, u, e) - u)).max() / cap for e in (2.9e-3, 0.0, 2.9e-3, 0.0, 0.0)]
    assert got == pytest.approx(fractions)
    ctrl.reset()  # a new episode forgets the window
    assert np.abs(null @ (_descend_once(ctrl, jp, u) - u)).max() == pytest.approx(cap)


def test_the_tip_step_and_the_body_step_together_stay_within_the_rate_limit():
    rng = np.random.default_rng(4)
    jp = rng.normal(0.0, 0.05, (3, 6))
    ctrl = _QuadraticCost(_Models(), np.zeros((2, 2)), null_space_config=NullSpaceConfig(jacobian_gain=0.0))
    null = np.eye(6) - np.linalg.pinv(jp) @ jp
    ctrl.goal = null @ rng.normal(0.0, 1.0, 6)  # far: a full body step
    u = np.zeros(6)
    # the tip 200 mm off: the tip law's step alone reaches the rate limit on some inputs
    obs = {"shape": np.zeros(24), "tip": np.array([0.2, 0.0, 0.0]), "tip_ref": np.zeros(3), "u": u}
    tip_step = ctrl.integrate(u, np.linalg.pinv(jp) @ (ctrl.config.lambda_p * -obs["tip"])) - u
    assert np.abs(tip_step).max() == pytest.approx(ctrl.mpc.max_du_per_step)
    step = descend(ctrl, obs, u, np.repeat(u[None], ctrl.mpc.horizon, axis=0), jp, None, {"kind": "moving"}) - u
    assert np.abs(step).max() <= ctrl.mpc.max_du_per_step + 1e-12
    assert np.abs(null @ step).max() > 1e-3  # the body still moves


def _quadratic_costs(best_step: float):
    """`costs` for line_search: rows [tip plan, hold, ramps]; J of a ramp a·d is (a − best_step)²."""

    def costs(directions: np.ndarray):
        scale = directions[:, 0]  # d = e_0 below: the ramp's signed length along it
        j = np.concatenate([[best_step**2, 99.0], (scale - best_step) ** 2])
        return j, np.zeros((len(j), 1, 1)), np.zeros((len(j), 1))

    return costs


@pytest.mark.parametrize("two_sided", [False, True])
def test_the_line_search_turns_round_only_when_two_sided_and_the_other_way_is_downhill(two_sided):
    d = np.eye(6)[0]
    direction, alpha, _ = line_search(_quadratic_costs(0.8), d, two_sided)
    assert np.array_equal(direction, d) and alpha == pytest.approx(0.8)  # downhill ahead: as before
    direction, alpha, (j, _, _) = line_search(_quadratic_costs(-0.6), d, two_sided)
    if two_sided:  # the central differences pointed uphill: the step goes the other way
        assert np.array_equal(direction, -d) and alpha == pytest.approx(0.6)
        assert j[2] == pytest.approx((-0.5 + 0.6) ** 2)  # the costs of the ramps taken
    else:
        assert np.array_equal(direction, d) and alpha == 0.0


def test_the_reversal_gate_drops_small_reversals_and_remembers_across_held_periods():
    gate = ReversalGate(0.005)
    u = np.zeros(6)
    sent = [gate(u, u + du) - u for du in ([0.01, -0.002, 0, 0, 0, 0], [0, 0.003, 0, 0, 0, 0], [-0.004, 0, 0, 0, 0, 0])]
    assert sent[0].tolist() == [0.01, -0.002, 0, 0, 0, 0]  # no direction yet: everything passes
    assert sent[1][1] == 0.0  # input 1 reverses by 0.003 < 0.005: held
    assert sent[2][0] == 0.0  # input 0 reverses by 0.004 after a held period: still a reversal, held
    assert (gate(u, u + np.array([-0.006, 0.006, 0, 0, 0, 0])) - u).tolist() == [-0.006, 0.006, 0, 0, 0, 0]
    gate.reset()
    assert gate(u, u - 0.001)[0] == -0.001
    off = ReversalGate(0.0)
    assert off(u, u + 0.001)[0] == 0.001 and off(u, u - 0.001)[0] == -0.001


@pytest.mark.parametrize("max_run", [1, 3, 4])
def test_the_chatter_guard_bounds_the_runs_of_reversals_that_the_metric_counts(max_run):
    from continuum_bench.harness.metrics import chatter_periods

    rng = np.random.default_rng(3)
    guard = ChatterGuard(max_run)
    u, commands = np.zeros(6), [np.zeros(6)]
    for k in range(60):  # input 0 alternates every period, the others wander at random
        wanted = np.concatenate([[0.02 * (-1) ** k], rng.normal(0.0, 0.01, 5)])
        sent = guard(u, u + wanted, active=True) - u
        kept = sent != 0.0
        # an input is sent as planned or held, never scaled
        assert np.allclose(sent[kept], wanted[kept], rtol=0, atol=1e-12)
        u = u + sent
        commands.append(u)
    assert chatter_periods(np.asarray(commands)) == max_run
    assert 0 < guard.held <= 60 // (max_run + 1) + 1  # one held period ends each run


def test_the_chatter_guard_counts_but_does_not_act_while_inactive():
    guard = ChatterGuard(2)
    u = np.zeros(6)
    step = np.array([0.02, 0, 0, 0, 0, 0])
    for k in range(4):  # four reversing periods, none changed
        assert np.array_equal(guard(u, u + (-1) ** k * step, active=False), u + (-1) ** k * step)
    assert guard.run == 3
    assert np.array_equal(guard(u, u + step, active=True), u)  # the run already counted: held at once
    assert np.array_equal(ChatterGuard(None)(u, u + step, active=True), u + step)
    guard.reset()
    assert guard.run == 0 and guard.held == 0


def _noisy_hold_commands(ns: NullSpaceConfig, hold: HoldConfig, periods: int = 120) -> np.ndarray:
    """Commands of `descend` holding the tip of a linear robot (tip = J u) measured with 0.35 mm noise,
    its body already at the cost's minimum (goal = u0)."""
    rng = np.random.default_rng(7)
    jp = rng.normal(0.0, 0.05, (3, 6))
    ctrl = _QuadraticCost(_Models(), np.zeros((2, 2)), null_space_config=ns, hold=hold)
    u = np.zeros(6)
    ctrl.goal = u.copy()
    commands = [u]
    for _ in range(periods):
        tip = jp @ u + rng.normal(0.0, 0.35e-3, 3)
        obs = {"shape": np.zeros(24), "tip": tip, "tip_ref": np.zeros(3), "tip_ref_rate": np.zeros(3), "u": u}
        u = descend(ctrl, obs, u, np.repeat(u[None], ctrl.mpc.horizon, axis=0), jp, None, {"kind": "moving"})
        commands.append(u)
    return np.asarray(commands)


def test_holding_the_tip_on_a_noisy_tracker_does_not_chatter():
    from continuum_bench.harness.metrics import chatter_periods

    plain = _noisy_hold_commands(NullSpaceConfig(jacobian_gain=0.0, min_reversal=0.0), HoldConfig(tip_deadband_m=0.0))
    assert chatter_periods(plain) > 10  # the tip law answers the noise every period
    quiet = _noisy_hold_commands(NullSpaceConfig(jacobian_gain=0.0), HoldConfig())
    assert chatter_periods(quiet) <= 4  # the self-motion bar
    assert np.abs(quiet[-1]).max() < 0.05  # and it has not wandered off


def _sweep_clearance_mm(ctrl, shape: np.ndarray, scene: dict) -> float:
    """The measured shape's clearance to the obstacle's sweep, as repel_step measures it."""
    from continuum_bench.control.clearance import backbone_points_3d
    from continuum_bench.envs.geometry import segment_distances

    pts = backbone_points_3d(shape[None, None, None], ctrl.base_px, scene)[0, 0, 0]
    sweep = ctrl.mpc.sweep_periods * np.asarray(scene["velocity_m"])
    dist = segment_distances(pts - scene["centre_m"], np.zeros(3), sweep).min()
    return (dist - scene["radius_m"] - ctrl.mpc.robot_radius_m) * 1e3


def test_the_repel_step_pushes_the_nearest_point_off_the_sweep_in_the_tips_null_space():
    """On the simulator's cameras and a measured shape, with the obstacle moving at the body: the
    step moves no tip (to first order), opens the clearance to the sweep by the push, and is zero
    once the body is as clear as the target."""
    from continuum_bench.control.null_space import repel_step
    from continuum_bench.harness.runner import controller_observation
    from tests.test_mpc import _one_step_instance, settled_robot_and_controller

    u = np.array([0.6, -0.3, 0.2, 0.4, -0.5, 0.1])
    env, point, ctl = settled_robot_and_controller(u)
    try:
        inst = _one_step_instance("self_motion")
        for offset_m in (0.060, 0.056, 0.052, 0.048):  # the obstacle approaches along x, 4 mm per period
            env.set_obstacle(point + np.array([offset_m, 0.004, 0.0]))
            obs, _, _, _, info = env.step(u)
            cobs = controller_observation(obs, info, inst, 0, env, needs_images=False)
            scene = ctl._scene_3d(cobs, ctl._obstacle(cobs))
    finally:
        env.close()
    assert scene is not None and "velocity_m" in scene and np.linalg.norm(scene["velocity_m"]) > 2e-3
    shape = np.asarray(obs["shape"], dtype=np.float64)
    rng = np.random.default_rng(3)
    js = rng.normal(0.0, 30.0, (24, 6))  # px per command unit
    jp = rng.normal(0.0, 0.05, (3, 6))
    null = np.eye(6) - np.linalg.pinv(jp) @ jp
    clear = _sweep_clearance_mm(ctl, shape, scene)
    assert clear < 30.0  # the 30-period sweep reaches the body
    step, measured = repel_step(ctl, shape, js, null, scene, target_mm=clear + 5.0, push_mm=1.0)
    assert measured == pytest.approx(clear, abs=1e-9)
    np.testing.assert_allclose(jp @ step, 0.0, atol=1e-9)  # the tip does not move, to first order
    after = _sweep_clearance_mm(ctl, shape + js @ step, scene)
    assert after - clear == pytest.approx(1.0, abs=0.25)
    near, _ = repel_step(ctl, shape, js, null, scene, target_mm=clear + 0.4, push_mm=1.0)
    assert _sweep_clearance_mm(ctl, shape + js @ near, scene) - clear == pytest.approx(0.4, abs=0.1)  # up to the target
    none, _ = repel_step(ctl, shape, js, null, scene, target_mm=clear - 0.1, push_mm=1.0)
    np.testing.assert_array_equal(none, 0.0)
