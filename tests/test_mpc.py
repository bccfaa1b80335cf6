"""node_mpc: the predictive controller goes around an obstacle that the hybrid law runs into.

A synthetic linear robot makes the geometry exact: two views, each seeing a straight vertical
body; input 0 bends it sideways in view 1, input 1 in view 2, the others do nothing. The
reference is a bend in view 1 only, and the obstacle sits on the naive sweep in view 1 and on the
body in view 2, so the straight way (the hybrid law's) passes through it in both views, which is
contact. The way around bends the body out of the obstacle in view 2 first.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from continuum_bench.contracts import N_INPUTS, SHAPE_DIM, TIP_DIM
from continuum_bench.control.clearance import CONTACT_COST
from continuum_bench.control.hold import HoldConfig
from continuum_bench.control.hybrid import HybridConfig, HybridController
from continuum_bench.control.mpc import MpcConfig, PredictiveController
from continuum_bench.envs import bezier

BASE_PX = np.array([[128.0, 40.0], [128.0, 40.0]])
RADIUS_PX = np.array([5.0, 5.0])
DT_S = 0.05


def _shape_map() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """x_s = S0 + A u (px), x_p = T0 + C u (m): the linear robot, reached within one period."""
    points = np.zeros((2, 6, 2))
    for v in range(2):
        for i in range(6):
            points[v, i] = (128.0, 40.0 + 30.0 * (i + 1))
    s0 = bezier.shape_vector([bezier.with_base(points[v], BASE_PX[v]) for v in range(2)])
    a = np.zeros((SHAPE_DIM, N_INPUTS))
    for v in range(2):
        bent = points.copy()
        bent[v, :, 0] += 40.0 * (np.arange(1, 7) / 6.0)  # the body bends sideways in view v
        diff = bezier.shape_vector([bezier.with_base(bent[w], BASE_PX[w]) for w in range(2)]) - s0
        a[:, v] = diff
    t0 = np.array([0.0, 0.0, 0.2])
    c = np.zeros((TIP_DIM, N_INPUTS))
    c[0, 0] = c[1, 1] = 0.1
    return s0, a, t0, c


class _LinearModels:
    """Stands in for SelfModels: the controller only asks for pair() and control_dt_s here."""

    control_dt_s = DT_S

    def pair(self):
        return self


class _LinearMixin:
    def _rollout(self, obs, plans):
        s0, a, t0, c = _shape_map()
        return (s0 + plans @ a.T)[None], (t0 + plans @ c.T)[None]

    def jacobians(self, obs):
        _, a, _, c = _shape_map()
        return a.copy(), c.copy()


class LinearMpc(_LinearMixin, PredictiveController):
    pass


class LinearHybrid(_LinearMixin, HybridController):
    pass


def _closed_loop(controller, obstacle_px: np.ndarray, steps: int = 120):
    s0, a, t0, c = _shape_map()
    u_ref = np.zeros(N_INPUTS)
    u_ref[0] = 1.0
    ref = {"shape_ref": s0 + a @ u_ref, "tip_ref": t0 + c @ u_ref}
    u = np.zeros(N_INPUTS)
    clearance = []
    probe = PredictiveController.__new__(PredictiveController)  # only for its clearance geometry
    probe.mpc, probe.base_px = MpcConfig(robot_half_width_px=0.0), BASE_PX
    from continuum_bench.control.obstacle import curve_weights

    probe._weights = curve_weights(60)
    controller.reset()
    for _ in range(steps):
        obs = {
            "shape": s0 + a @ u,
            "tip": t0 + c @ u,
            "u": u,
            **ref,
            "obstacle_px": obstacle_px,
            "obstacle_radius_px": RADIUS_PX,
        }
        action, _ = controller.predict(obs)
        assert np.all(np.abs(action - u) <= 0.15 + 1e-6) and np.all(np.abs(action) <= 1.0)
        u = np.asarray(action, dtype=np.float64)
        shape = (s0 + a @ u)[None, None, None]
        clearance.append(float(probe._clearance(shape, obstacle_px, np.zeros((2, 2)), RADIUS_PX)[0, 0]))
    final_px = np.abs((s0 + a @ u) - ref["shape_ref"]).max()
    return np.array(clearance), final_px


@pytest.fixture
def obstacle_px():
    # on p4's sweep in view 1 (half-way), on the body in view 2
    return np.array([[128.0 + 40.0 * (4 / 6) * 0.5, 160.0], [128.0, 160.0]])


def test_hybrid_law_runs_into_the_obstacle(obstacle_px):
    clearance, final_px = _closed_loop(LinearHybrid(_LinearModels(), HybridConfig(), control_dt_s=DT_S), obstacle_px)
    assert clearance.min() < 0  # overlap in both views: contact
    assert final_px < 0.5  # it reaches the reference through the obstacle


def test_mpc_goes_around_and_reaches_the_reference(obstacle_px):
    ctl = LinearMpc(_LinearModels(), BASE_PX, HybridConfig(), MpcConfig(), control_dt_s=DT_S)
    clearance, final_px = _closed_loop(ctl, obstacle_px, steps=200)
    assert clearance.min() > 0  # one view clear at every step: no contact
    assert final_px < 2.0


def test_far_from_the_obstacle_mpc_sends_the_hybrid_law_command(obstacle_px):
    far = obstacle_px + 500.0
    mpc = LinearMpc(_LinearModels(), BASE_PX, HybridConfig(), control_dt_s=DT_S)
    hybrid = LinearHybrid(_LinearModels(), HybridConfig(), control_dt_s=DT_S)
    s0, a, t0, c = _shape_map()
    u = np.zeros(N_INPUTS)
    obs = {
        "shape": s0,
        "tip": t0,
        "u": u,
        "shape_ref": s0 + a[:, 0],
        "tip_ref": t0 + c[:, 0],
        "obstacle_px": far,
        "obstacle_radius_px": RADIUS_PX,
    }
    np.testing.assert_allclose(mpc.predict(obs)[0], hybrid.predict(obs)[0], atol=1e-6)


def test_mpc_config_refuses_bad_values():
    with pytest.raises(ValueError, match="horizon"):
        MpcConfig(horizon=0)
    with pytest.raises(ValueError, match="prediction"):
        MpcConfig(prediction="magic")
    with pytest.raises(ValueError, match="clearance_margin_px"):
        MpcConfig(clearance_margin_px=0.0)
    with pytest.raises(ValueError, match="rollout_rk4_steps"):
        MpcConfig(rollout_rk4_steps=0)
    with pytest.raises(ValueError, match="sweep_periods"):
        MpcConfig(sweep_periods=-1)


def test_simulator_rollout_predicts_the_robot_exactly_and_leaves_it_alone():
    from continuum_bench.envs.env import TendonRobotEnv
    from continuum_bench.envs.oracle import SimulatorRollout

    env = TendonRobotEnv(obs_mode="projected")
    try:
        env.reset(seed=0)
        for _ in range(3):
            env.step(np.full(N_INPUTS, 0.3))
        b = env.backend
        before = (b.data.qpos.copy(), b.data.qvel.copy(), b.servo_u.copy())
        plans = np.random.default_rng(0).uniform(-1, 1, (2, 3, N_INPUTS))
        shapes, tips = SimulatorRollout(b)(plans)
        assert shapes.shape == (1, 2, 3, SHAPE_DIM) and tips.shape == (1, 2, 3, TIP_DIM)
        for now, then in zip((b.data.qpos, b.data.qvel, b.servo_u), before):
            np.testing.assert_array_equal(now, then)
        for k in range(3):
            b.apply(plans[1, k])
        np.testing.assert_allclose(b.true_tip_m(), tips[0, 1, -1], atol=1e-6)  # solver warm start aside
        with pytest.raises(ValueError, match="plans must be finite"):
            SimulatorRollout(b)(np.full((1, 2, N_INPUTS), np.nan))
    finally:
        env.close()


def test_oracle_mpc_is_a_controller_with_its_own_name():
    from continuum_bench.contracts import Controller
    from continuum_bench.envs.env import TendonRobotEnv
    from continuum_bench.harness.contenders import make_controller

    env = TendonRobotEnv(obs_mode="projected")
    try:
        ctl = make_controller("oracle_mpc", None, env)
        assert isinstance(ctl, Controller) and ctl.name == "oracle_mpc" and ctl.mpc.prediction == "absolute"
    finally:
        env.close()


def _one_step_instance(task: str):
    """A task instance of one period with zero references: what controller_observation needs."""
    from continuum_bench.envs.tasks import TaskInstance

    z = np.zeros
    return TaskInstance(
        task=task, name="t", n_steps=1, shape_ref=z((1, 24)), shape_ref_rate=z((1, 24)),
        tip_ref=z((1, 3)), tip_ref_rate=z((1, 3)), backbone_ref=z((1, 3)), initial_u=None,
    )  # fmt: skip


def settled_robot_and_controller(u: np.ndarray):
    """(env, backbone point 14 (3,) m, node_mpc without models on the env's cameras): an image-mode
    env settled at the command u (6,). The caller closes the env."""
    from continuum_bench.envs.env import TendonRobotEnv

    env = TendonRobotEnv(obs_mode="image")
    try:
        _, info = env.reset(seed=0, options={"initial_u": u, "settle_steps": 30})
    except BaseException:
        env.close()
        raise
    base = env.backend.base_pixels()
    ctl = PredictiveController(None, np.stack([base[v] for v in env.views]), control_dt_s=DT_S)
    return env, info["ground_truth"]["backbone_m"][14], ctl


def test_three_d_clearances_match_the_simulators_static_epipolar_then_moving_3d():
    from continuum_bench.harness.runner import controller_observation

    inst = _one_step_instance("self_motion")
    u = np.array([0.6, -0.3, 0.2, 0.4, -0.5, 0.1])
    env, point, ctl = settled_robot_and_controller(u)
    try:
        kinds = []
        for offset_m in (0.045, 0.040, 0.032):  # the obstacle approaches the body from the side
            env.set_obstacle(point + np.array([offset_m, 0.0, 0.0]))
            obs, _, _, _, info = env.step(u)
            cobs = controller_observation(obs, info, inst, 0, env, needs_images=False)
            obstacle = ctl._obstacle(cobs)
            scene = ctl._scene_3d(cobs, obstacle)
            kinds.append(ctl._space(scene))
            s_mm = float(ctl._safety(np.asarray(obs["shape"], float)[None, None, None], obstacle, scene)[0, 0])
            assert s_mm == pytest.approx(info["ground_truth"]["min_clearance_m"] * 1e3, abs=3.0)
        assert kinds[0] == "epipolar" and kinds[-1] == "3d"  # static at first; then it moved (latched)
    finally:
        env.close()


def test_a_partly_hidden_static_obstacle_does_not_count_as_moving():
    ctl = PredictiveController(None, BASE_PX, control_dt_s=DT_S)
    track = ctl._track  # the obstacle's memory (control/obstacle_track.py)
    centre, r = np.array([[100.0, 80.0], [120.0, 90.0]]), np.array([5.0, 5.0])
    track.note_motion(centre, r)
    track.note_motion(centre + [[3.0, 0.0], [0.0, 0.0]], np.array([4.0, 5.0]))  # view 1 partly hidden: centroid shifts
    assert not track.moved
    track.note_motion(centre + [[0.2, 0.0], [0.0, 2.5]], np.array([5.0, 5.1]))  # fully seen, 2.5 px away in view 2
    assert track.moved
    ctl.reset()
    assert not track.moved


def _two_cameras() -> np.ndarray:
    """(2, 3, 4) pinhole cameras 1 m from the origin, along +z and along +x (500 px focal length)."""
    k = np.array([[500.0, 0.0, 128.0], [0.0, 500.0, 128.0], [0.0, 0.0, 1.0]])
    r2 = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    t = np.array([[0.0], [0.0], [1.0]])
    return np.stack([k @ np.hstack([np.eye(3), t]), k @ np.hstack([r2, t])])


def test_a_view_that_has_only_seen_the_obstacle_partly_hidden_gives_no_motion_with_cameras():
    """A 10 mm sphere at the origin is 5 px in both images. View 2 first sees it partly hidden
    (3.5 px, its visible centroid 3 px off), then less hidden (3.7 px, 0.5 px off): without cameras
    the second sighting counts as unoccluded and the centroid's shift as motion; with the cameras the
    size that view 1 shows (5 px) says view 2's sightings were both partly hidden."""
    from continuum_bench.control.obstacle_track import ObstacleTrack

    sightings = [
        (np.array([[128.0, 128.0], [131.0, 128.0]]), np.array([5.0, 3.5])),
        (np.array([[128.0, 128.0], [128.5, 128.0]]), np.array([5.0, 3.7])),
        (np.array([[128.0, 128.0], [128.0, 128.0]]), np.array([5.0, 5.0])),  # fully seen, where it always was
    ]
    blind = ObstacleTrack()
    for centre, r in sightings[:2]:
        blind.note_motion(centre, r)
    assert blind.moved  # the old reading: a partly hidden view's centroid taken for motion
    track = ObstacleTrack()
    for centre, r in sightings:
        track.note_motion(centre, r, _two_cameras())
        assert not track.moved
    track.note_motion(np.array([[128.0, 128.0], [125.0, 128.0]]), np.array([5.0, 5.0]), _two_cameras())
    assert track.moved  # it moved 3 px in view 2, fully seen


def test_a_partly_hidden_disks_centroid_lies_within_the_bias_bound():
    """Rasterized disks (R = 6 px, 0.05 px grid) cut by random straight bands as wide as the robot's
    image: the visible part's centroid is never farther from the centre than `centroid_bias_px`."""
    from continuum_bench.control.obstacle_track import centroid_bias_px

    rng = np.random.default_rng(3)
    g = np.arange(-7.0, 7.0, 0.05)
    x, y = np.meshgrid(g, g)
    disk = x**2 + y**2 <= 36.0
    ratios = []  # (centroid offset, bound) px
    for _ in range(200):
        angle, offset, width = rng.uniform(0, np.pi), rng.uniform(-8, 8), rng.uniform(2, 8)
        band = np.abs(np.cos(angle) * x + np.sin(angle) * y - offset) < width / 2
        seen = disk & ~band
        if seen.sum() < 0.05 * disk.sum():
            continue
        r = np.sqrt(seen.sum() / disk.sum()) * 6.0
        off = np.hypot(x[seen].mean(), y[seen].mean())
        ratios.append((off, float(centroid_bias_px(r, 6.0))))
    off, bound = np.array(ratios).T
    assert len(off) > 100 and (bound > 1.0).sum() > 50  # many cut deep
    assert np.all(off <= bound + 0.05)  # within the bound, up to the grid's resolution


def test_a_static_obstacle_seen_only_partly_hidden_in_one_view_is_placed_in_3d_with_its_bias():
    """A 10 mm sphere at the origin, 5 px in both views: view 1 sees it whole, view 2 only partly
    hidden (3.5 px, the centroid 2 px = 4 mm off). With `partial_sightings` the static obstacle is
    triangulated all the same, its radius grown by the centroid's bound so that it holds the sphere;
    without, there is no 3D scene (the image clearance alone)."""
    cams = _two_cameras()
    for partial in (False, True):
        ctl = PredictiveController(None, BASE_PX, mpc=MpcConfig(partial_sightings=partial), control_dt_s=DT_S)
        ctl._track.note_motion(np.array([[128.0, 128.0], [130.0, 128.0]]), np.array([5.0, 3.5]), cams)
        scene = ctl._scene_static(cams)
        if not partial:
            assert scene is None
            continue
        assert scene["kind"] == "static"
        reach_mm = np.linalg.norm(scene["centre_m"]) * 1e3 + 10.0  # the sphere's farthest point from the estimate
        assert reach_mm <= scene["radius_m"] * 1e3 <= reach_mm + 12.0


def test_overlap_in_both_views_is_not_contact_for_the_epipolar_clearance():
    """An obstacle off the body diagonally to both cameras overlaps it in both images while the
    3D gap is 4 mm: the image measure says contact, the epipolar one measures the gap."""
    from continuum_bench.envs.env import TendonRobotEnv
    from continuum_bench.harness.runner import controller_observation

    inst = _one_step_instance("obstacle")
    u = np.array([0.3, -0.2, 0.2, 0.1, -0.2, 0.1])
    env = TendonRobotEnv(obs_mode="image")
    try:
        _, info = env.reset(seed=0, options={"initial_u": u, "settle_steps": 30})
        body = info["ground_truth"]["backbone_m"]
        cams = env.backend.camera_matrices()
        axes = [cams[v][2, :3] / np.linalg.norm(cams[v][2, :3]) for v in env.views]
        tangent = body[15] - body[13]
        away = axes[0] + axes[1]  # diagonal to both viewing directions, across the body
        away -= (away @ tangent) / (tangent @ tangent) * tangent
        centre = body[14] + 0.028 * away / np.linalg.norm(away)
        env.reset(seed=0, options={"initial_u": u, "settle_steps": 30, "obstacle_m": centre})
        obs, _, _, _, info = env.step(u)
        base = env.backend.base_pixels()
        ctl = PredictiveController(None, np.stack([base[v] for v in env.views]), control_dt_s=DT_S)
        cobs = controller_observation(obs, info, inst, 0, env, needs_images=False)
        obstacle = ctl._obstacle(cobs)
        scene = ctl._scene_3d(cobs, obstacle)
        shape = np.asarray(obs["shape"], float)[None, None, None]
        truth_mm = info["ground_truth"]["min_clearance_m"] * 1e3
        assert 2.0 < truth_mm < 6.0 and not info["ground_truth"]["contact"]
        assert ctl._clearance(shape, *obstacle)[0, 0] < 0.0  # both views overlap
        assert ctl._space(scene) == "epipolar"
        assert float(ctl._safety(shape, obstacle, scene)[0, 0]) == pytest.approx(truth_mm, abs=1.5)
    finally:
        env.close()


def test_detour_candidates_are_feasible_and_end_held_at_the_goal():
    from continuum_bench.control import detour

    cfg = detour.DetourConfig()
    u = np.array([0.0, 0.0, 0.1, -0.1, 0.9, -0.9])
    goal = np.array([0.8, -0.6, 0.5, -0.7, -0.3, 0.2])
    ways = detour.waypoints(u, goal, cfg, np.random.default_rng(0))
    assert ways.shape == (6 + 6 + cfg.n_random, N_INPUTS) and np.abs(ways).max() <= 1.0
    # the segment-staged waypoints: the goal's commands on their segments, the start's elsewhere
    np.testing.assert_allclose(ways[0], np.concatenate([goal[:2], u[2:]]))
    paths = detour.candidate_paths(u, goal, ways, cfg, max_du=0.15)
    assert paths.shape == (len(ways), 2 * cfg.leg_periods + cfg.hold_periods, N_INPUTS)
    steps = np.diff(np.concatenate([np.broadcast_to(u, (len(ways), 1, N_INPUTS)), paths], axis=1), axis=1)
    assert np.abs(steps).max() <= 0.15 + 1e-12 and np.abs(paths).max() <= 1.0
    np.testing.assert_allclose(paths[:, -cfg.hold_periods :], np.broadcast_to(goal, (len(ways), cfg.hold_periods, 6)))
    with pytest.raises(ValueError, match="leg_periods"):
        detour.DetourConfig(leg_periods=0)


def test_a_planner_cycling_out_and_back_without_progress_searches_a_detour(monkeypatch):
    """The stall of a planner that holds, steps out and steps back resets the stuck count every few
    periods, so `stuck_periods` never comes; with `no_progress_periods` the search starts once it has
    planned that long without its shape error's best falling by 1 px, and the count starts again
    when the error does fall."""
    from continuum_bench.control import detour

    s0, a, t0, c = _shape_map()
    searches = []
    monkeypatch.setattr(detour, "search", lambda ctrl, *args: searches.append(ctrl._no_progress))
    scene = {"kind": "static"}
    for n in (None, 12):
        searches.clear()
        ctl = LinearMpc(_LinearModels(), BASE_PX, detours=detour.DetourConfig(no_progress_periods=n), control_dt_s=DT_S)
        for k in range(30):
            u = np.zeros(N_INPUTS)
            u[1] = 0.15 if k % 4 == 3 else 0.0  # out and back every fourth period
            obs = {"shape": s0 + a @ u, "tip": t0, "u": u, "shape_ref": s0 + 0.5 * a[:, 0], "tip_ref": t0}  # 20 px off
            ctl.last_terms, ctl._last_du = {"avoid": True}, np.full(N_INPUTS, 0.15 if k % 4 in (0, 3) else 0.0)
            ctl._note_progress(obs)
            assert ctl._stuck < 3
            detour.follow(ctl, obs, None, scene)
        assert searches == ([] if n is None else [12])  # searched once, then waits `retry_periods`
    ctl._no_progress, ctl._best_shape_px = 5, 20.0
    obs = {"shape": s0, "tip": t0, "u": np.zeros(N_INPUTS), "shape_ref": s0 + 0.3 * a[:, 0], "tip_ref": t0}
    ctl.last_terms = {"avoid": True}
    ctl._note_progress(obs)  # the error (12 px) is 8 px below the best: progress
    assert ctl._no_progress == 0 and ctl._best_shape_px == pytest.approx(12.0)
    with pytest.raises(ValueError, match="no_progress_periods"):
        detour.DetourConfig(no_progress_periods=0)


def test_the_ramp_candidate_goes_straight_to_the_goal_at_its_rate_and_stays():
    from continuum_bench.control import mpc_candidates

    u = np.array([0.0, 0.1, -0.2, 0.3, 0.0, 0.0])
    goal = u + np.array([0.09, -0.045, 0.0, 0.0, 0.03, 0.0])
    plan = mpc_candidates.ramp(u, goal, horizon=10, rate=0.03)
    steps = np.diff(np.vstack([u, plan]), axis=0)
    np.testing.assert_allclose(steps[:3], np.broadcast_to((goal - u) / 3, (3, N_INPUTS)))  # 0.03 on the largest axis
    np.testing.assert_allclose(plan[3:], np.broadcast_to(goal, (7, N_INPUTS)))  # then held at the goal
    np.testing.assert_allclose(mpc_candidates.ramp(u, u, 4, 0.03), np.broadcast_to(u, (4, N_INPUTS)))
    outside = mpc_candidates.ramp(u, u + 5.0, 100, 0.03)
    assert np.abs(outside).max() <= 1.0  # a goal beyond the bounds is clipped to them
    with pytest.raises(ValueError, match="ramp_rate"):
        MpcConfig(ramp_rate=0.5)
    with pytest.raises(ValueError, match="lambda_s"):
        LinearMpc(_LinearModels(), BASE_PX, HybridConfig(lambda_s=0.0), MpcConfig(), control_dt_s=DT_S)


def test_the_planner_offers_the_ramp_only_once_it_is_stuck():
    s0, a, t0, c = _shape_map()
    ctl = LinearMpc(_LinearModels(), BASE_PX, HybridConfig(), MpcConfig(), control_dt_s=DT_S)
    u = np.zeros(N_INPUTS)
    obs = {"shape": s0, "tip": t0, "u": u, "shape_ref": s0 + 0.5 * a[:, 0], "tip_ref": t0 + 0.5 * c[:, 0]}
    js, jp = ctl.jacobians(obs)
    du = ctl.hybrid_rate(obs, js, jp)[0]
    n_free = len(ctl._structured(obs, u, du, js, jp))
    ctl._stuck = MpcConfig().ramp_stuck_periods - 1
    assert len(ctl._structured(obs, u, du, js, jp)) == n_free  # not yet
    ctl._stuck = MpcConfig().ramp_stuck_periods
    plans = ctl._structured(obs, u, du, js, jp)
    assert len(plans) == n_free + 1
    from continuum_bench.control import mpc_candidates

    goal = u + du / HybridConfig().lambda_s  # the law's Gauss-Newton goal
    assert goal[0] == pytest.approx(0.5, abs=0.01)  # J†e: the reference's command on this linear robot
    np.testing.assert_allclose(plans[-1], mpc_candidates.ramp(u, goal, MpcConfig().horizon, MpcConfig().ramp_rate))


def test_a_planner_stuck_at_a_static_obstacle_scores_the_shape_alone():
    """With the tip on its reference and the body off, holding is the cheapest plan of a short
    horizon wherever the way to the body's reference moves the tip first; once stuck, the planner's
    tip term is scaled by `stuck_tip_factor` (0 here: the shape alone, which fixes the tip too)."""
    s0, a, t0, c = _shape_map()
    cfg = MpcConfig(stuck_tip_factor=0.0)
    ctl = LinearMpc(_LinearModels(), BASE_PX, HybridConfig(), cfg, control_dt_s=DT_S)
    obs = {"shape": s0, "tip": t0, "u": np.zeros(N_INPUTS), "shape_ref": s0, "tip_ref": t0 + [0.01, 0.0, 0.0]}
    plans = np.zeros((1, cfg.horizon, N_INPUTS))  # hold: no command change, 10 mm of tip error

    def tip_cost() -> float:
        ys, yp = ctl._rollout(obs, plans)
        return float(ctl._tracking_costs(obs, plans, ys, yp)[1][0])

    free = tip_cost()
    assert free > 0
    ctl._stuck = cfg.ramp_stuck_periods
    assert tip_cost() == 0.0
    ctl._track.moved = True  # a moving obstacle: the tip is what self-motion holds
    assert tip_cost() == pytest.approx(free)


class _LinearPredict(_LinearMixin):
    def _predict_plans(self, obs, plans):
        return self._rollout(obs, plans)


class LinearMpcPredict(_LinearPredict, PredictiveController):
    pass


def test_goal_command_finds_the_reference_command_of_a_linear_robot():
    from continuum_bench.control import detour

    s0, a, t0, c = _shape_map()
    u_ref = np.array([0.7, -0.4, 0.0, 0.0, 0.0, 0.0])
    ctl = LinearMpcPredict(_LinearModels(), BASE_PX, HybridConfig(), control_dt_s=DT_S)
    obs = {"shape": s0, "tip": t0, "u": np.zeros(N_INPUTS), "shape_ref": s0 + a @ u_ref, "tip_ref": t0 + c @ u_ref}
    goal = detour.goal_command(ctl, obs, iterations=40)
    np.testing.assert_allclose(goal[:2], u_ref[:2], atol=0.02)


def test_approach_penalty_lets_a_plan_close_at_the_rate_and_prices_a_dive():
    from continuum_bench.control.clearance import approach_penalty

    margin, hard, rate, weight = 15.0, 3.0, 0.3, 100.0
    s_now = 13.0  # 10 above the hard margin
    at_rate = hard + 10.0 * (1 - rate) ** np.arange(1, 6)  # closes 30 % of what is left per period
    dive = np.array([3.5, 3.5, 3.5, 3.5, 3.5])  # to just above the hard margin in one period
    far = np.array([40.0, 30.0, 20.0, 16.0, 15.5])  # fast, but outside the margin
    cost = approach_penalty(np.stack([at_rate, dive, far]), s_now, margin, hard, rate, weight)
    assert cost[0] == pytest.approx(0.0, abs=1e-9)
    assert cost[2] == 0.0
    # period 1 may end 7 above the hard margin (0.5 is), then 0.35 (0.5 is: no further cost)
    assert cost[1] == pytest.approx(weight * (7.0 - 0.5) ** 2)


def test_the_approach_rate_applies_to_a_static_obstacle_only():
    with pytest.raises(ValueError, match="approach_rate"):
        MpcConfig(approach_rate=0.0)
    s0, _, t0, _ = _shape_map()
    obs = {"shape": s0, "tip": t0, "u": np.zeros(N_INPUTS)}
    # 20 px beside the straight body in both views: 12.5 px clear (radius 5, half-width 2.5)
    obstacle = (np.array([[148.0, 160.0], [148.0, 160.0]]), np.zeros((2, 2)), RADIUS_PX)
    dive = np.array([2.5, 2.5])  # to just above the hard margin (2 px) in one period

    def approach(mpc: MpcConfig, plan: np.ndarray, scene):
        s = np.stack([plan, np.full(2, 12.5)])  # row HOLD: the held command, where the body is now
        delta, absolute = (  # delta reads the measured clearance from row HOLD, absolute computes it
            LinearMpc(
                _LinearModels(), BASE_PX, HybridConfig(), replace(mpc, prediction=p), control_dt_s=DT_S
            )._approach(obs, s, obstacle, scene)
            for p in ("delta", "absolute")
        )
        np.testing.assert_allclose(delta, absolute)
        return delta

    assert approach(MpcConfig(), dive, None)[0] > 0.0  # image clearance, static obstacle: priced
    assert approach(MpcConfig(), dive + 30.0, None)[0] == 0.0  # outside the margin: free
    assert approach(MpcConfig(), dive, {"kind": "3d"}) == 0.0  # the obstacle moves: the descent's business
    assert approach(MpcConfig(approach_rate=None), dive, None) == 0.0


@pytest.mark.parametrize("enabled", [True, False])
def test_node_mpc_keeps_its_command_still_at_a_reached_reference_under_measurement_noise(enabled):
    s0, a, t0, c = _shape_map()
    u_ref = np.zeros(N_INPUTS)
    u_ref[0] = 0.5
    ref = {"shape_ref": s0 + a @ u_ref, "tip_ref": t0 + c @ u_ref}
    ctl = LinearMpc(
        _LinearModels(), BASE_PX, HybridConfig(), MpcConfig(), control_dt_s=DT_S, hold=HoldConfig(enabled=enabled)
    )
    rng = np.random.default_rng(0)
    u, commands = np.zeros(N_INPUTS), []
    never_seen = np.full((2, 2), np.nan)
    for _ in range(80):
        obs = {
            "shape": s0 + a @ u + rng.normal(0.0, 0.2, SHAPE_DIM),
            "tip": t0 + c @ u + rng.normal(0.0, 2e-4, TIP_DIM),
            "u": u,
            **ref,
            "obstacle_px": never_seen,
            "obstacle_radius_px": RADIUS_PX,
        }
        u = np.asarray(ctl.predict(obs)[0], dtype=np.float64)
        commands.append(u)
    late = np.asarray(commands[40:])
    assert np.abs(late[-1] - u_ref).max() < 0.02  # at the reference either way
    moved = np.abs(np.diff(late, axis=0)).max()
    if enabled:
        assert moved == 0.0  # held still: the noise is not chased
    else:
        assert moved > 1e-4  # the law alone keeps acting on the noise


@pytest.mark.parametrize("balance", [False, True])
def test_a_stalled_law_is_rebalanced_toward_the_term_outside_its_bar(balance):
    """References no command meets at once (shape at u0 = 0.5, tip at u0 = 0.54): the stacked law's
    compromise leaves the shape 0.6 px off and the tip 2.5 mm off; the stall balance moves it until
    both are within their bars (2 px, 1.5 mm)."""
    s0, a, t0, c = _shape_map()
    u_shape, u_tip = np.zeros(N_INPUTS), np.zeros(N_INPUTS)
    u_shape[0], u_tip[0] = 0.5, 0.54
    ref = {"shape_ref": s0 + a @ u_shape, "tip_ref": t0 + c @ u_tip}
    hold = HoldConfig(balance=balance)
    ctl = LinearMpc(_LinearModels(), BASE_PX, HybridConfig(), MpcConfig(), control_dt_s=DT_S, hold=hold)
    u = np.zeros(N_INPUTS)
    for _ in range(150):
        obs = {"shape": s0 + a @ u, "tip": t0 + c @ u, "u": u, **ref, "obstacle_px": np.full((2, 2), np.nan)}
        u = np.asarray(ctl.predict(obs)[0], dtype=np.float64)
    shape_px = float(np.linalg.norm(bezier.split_shape_vector(s0 + a @ u - ref["shape_ref"]), axis=-1).max())
    tip_m = float(np.linalg.norm(t0 + c @ u - ref["tip_ref"]))
    if balance:
        assert shape_px <= 2.0 and tip_m <= 1.5e-3
        assert ctl._balance.weight > HybridConfig().tip_weight_px_per_m
    else:
        assert shape_px < 1.0 and tip_m > 2.0e-3  # the fixed weight's compromise: the tip outside its bar


def test_the_moving_obstacles_velocity_is_the_slope_over_its_last_centres():
    from continuum_bench.control.clearance import centre_velocity
    from continuum_bench.control.obstacle_track import ObstacleTrack

    rng = np.random.default_rng(0)
    v_true = np.array([0.5e-3, -0.4e-3, 0.2e-3])  # m per period
    centres = np.array([-0.06, 0.0, 0.24]) + np.arange(6)[:, None] * v_true
    assert np.allclose(centre_velocity(centres[-2:]), v_true)  # two centres: their difference
    assert np.allclose(centre_velocity(centres), v_true)  # a straight track: its own velocity, any window
    assert np.array_equal(centre_velocity(centres[:1]), np.zeros(3))  # one centre: no velocity yet
    # a 1 mm triangulation jump in the last centre: the difference takes all of it, a 4-period slope a fifth
    jumped = centres.copy()
    jumped[-1, 0] += 1e-3
    assert centre_velocity(jumped[-2:])[0] - v_true[0] == pytest.approx(1e-3)
    assert centre_velocity(jumped[-5:])[0] - v_true[0] == pytest.approx(0.2e-3)
    noisy = centres + rng.normal(0.0, 0.5e-3, centres.shape)
    track = ObstacleTrack()
    for c in noisy:
        track.note_centre_m(c, keep=4)
    assert track.centres_m.shape == (4, 3) and np.array_equal(track.centres_m, noisy[-4:])
    track.reset()
    assert track.centres_m.shape == (0, 3)
    with pytest.raises(ValueError, match="velocity_periods"):
        MpcConfig(velocity_periods=0)


def _straight_shape(x_px: float) -> np.ndarray:
    """x_s of a body from the base (128, 40) with p1..p6 on image column x_px, in both views."""
    points = np.array([(x_px, 40.0 + 30.0 * (i + 1)) for i in range(6)])
    return bezier.shape_vector([bezier.with_base(points, BASE_PX[v]) for v in range(2)])


def test_clearance_is_the_ensembles_mean_less_kappa_std_and_follows_the_moving_obstacle():
    from continuum_bench.control.clearance import image_clearance
    from continuum_bench.control.obstacle import curve_weights

    base = BASE_PX
    # two members: the body at column 128 and at 130, both horizons of 3 periods; the obstacle at
    # column 148 (20 px from the first member, 18 from the second), radius 5, half width 1
    members = np.stack([np.broadcast_to(_straight_shape(x), (1, 3, SHAPE_DIM)) for x in (128.0, 130.0)])
    centre = np.array([[148.0, 160.0], [148.0, 160.0]])
    radius = np.array([5.0, 5.0])
    still = np.zeros((2, 2))
    for kappa in (0.0, 1.0, 2.5):
        s = image_clearance(members, base, curve_weights(60), centre, still, radius, 1.0, kappa)
        # mean distance 19, population std 1
        np.testing.assert_allclose(s, np.full((1, 3), 19.0 - kappa - 5.0 - 1.0), atol=1e-9)
    # the obstacle extrapolated at its image velocity: 2 px per period toward the body
    toward = np.array([[-2.0, 0.0], [-2.0, 0.0]])
    s = image_clearance(members, base, curve_weights(60), centre, toward, radius, 1.0, 1.0)
    np.testing.assert_allclose(s[0], 19.0 - 1.0 - 6.0 - 2.0 * np.arange(1, 4), atol=1e-9)
    # one view clear proves no contact: the larger of the two views' clearances counts
    far = centre + np.array([[0.0, 0.0], [40.0, 0.0]])
    s = image_clearance(members, base, curve_weights(60), far, still, radius, 1.0, 0.0)
    np.testing.assert_allclose(s, np.full((1, 3), 59.0 - 6.0), atol=1e-9)


def test_each_planning_period_warm_starts_from_the_last_best_plan_shifted_by_one(obstacle_px, monkeypatch):
    import continuum_bench.control.mpc as mpc_module

    calls = []
    original = mpc_module.mpc_candidates.with_random_plans

    def recording(rng, u, mean, fixed, *args):
        calls.append({"hybrid": fixed[0].copy(), "warm": fixed[2].copy()})
        return original(rng, u, mean, fixed, *args)

    monkeypatch.setattr(mpc_module.mpc_candidates, "with_random_plans", recording)
    ctl = LinearMpc(_LinearModels(), BASE_PX, HybridConfig(), MpcConfig(iterations=1), control_dt_s=DT_S)
    s0, a, t0, c = _shape_map()
    u_ref = np.zeros(N_INPUTS)
    u_ref[0] = 1.0
    u = np.zeros(N_INPUTS)
    checked = 0
    for _ in range(60):
        before, best = len(calls), None if ctl._best is None else ctl._best.copy()
        obs = {
            "shape": s0 + a @ u,
            "tip": t0 + c @ u,
            "u": u,
            "shape_ref": s0 + a @ u_ref,
            "tip_ref": t0 + c @ u_ref,
            "obstacle_px": obstacle_px,
            "obstacle_radius_px": RADIUS_PX,
        }
        action, _ = ctl.predict(obs)
        if len(calls) > before and best is not None:
            np.testing.assert_array_equal(calls[-1]["warm"], np.concatenate([best[1:], best[-1:]]))
            checked += 1
        u = np.asarray(action, dtype=np.float64)
    assert checked >= 5  # the planner planned in a row around the obstacle


def test_a_large_first_step_near_a_static_obstacle_is_judged_with_its_step_error():
    """Around a static obstacle (epipolar clearance, mm) the first step's clearance is lowered by
    `step_error_mm` per unit of its largest command change: a 0.15 step predicted 10 mm clear is
    a predicted contact at 80 mm per unit (10 − 12 < 3 mm), the held command and a 0.05 step are
    not; elsewhere (image or moving-obstacle clearance) nothing changes."""
    s0, _, t0, _ = _shape_map()
    obs = {"shape": s0, "tip": t0, "u": np.zeros(N_INPUTS), "shape_ref": s0, "tip_ref": t0}
    plans = np.zeros((3, 10, N_INPUTS))  # rows HYBRID, HOLD and a small step
    plans[0, :, 0] = 0.15
    plans[2, :, 1] = 0.05
    static = {"kind": "static"}

    def judged(step_error_mm: float, scene) -> tuple[np.ndarray, np.ndarray]:
        ctl = LinearMpc(
            _LinearModels(), BASE_PX, HybridConfig(), MpcConfig(step_error_mm=step_error_mm), control_dt_s=DT_S
        )
        ctl._safety = lambda ys, obstacle, scene: np.full(ys.shape[1:3], 10.0)  # every plan predicted 10 mm clear
        ys, _ = ctl._rollout(obs, plans)
        s = ctl._plan_safety(obs, plans, ys, None, scene)
        cost, _, _ = ctl._score(obs, plans, None, scene)
        return s, cost

    s, cost = judged(80.0, static)
    np.testing.assert_allclose(s[:, 0], [10.0 - 12.0, 10.0, 10.0 - 4.0])
    np.testing.assert_allclose(s[:, 1:], 10.0)  # the later steps are judged where they are predicted
    assert cost[0] >= CONTACT_COST > cost[1] and cost[2] < CONTACT_COST
    s_off, cost_off = judged(0.0, static)
    np.testing.assert_allclose(s_off, 10.0)
    assert cost_off.max() < CONTACT_COST
    for scene in (None, {"kind": "3d"}):  # the image clearance (px); a moving obstacle
        np.testing.assert_allclose(judged(80.0, scene)[0], 10.0)
    with pytest.raises(ValueError, match="step_error_mm"):
        MpcConfig(step_error_mm=-1.0)


def test_the_swept_obstacle_is_as_near_as_its_path_over_the_sweep():
    from continuum_bench.envs.geometry import segment_distances

    sweep = np.array([0.02, 0.0, 0.0])  # the centre moves 20 mm along x over the sweep
    points = np.array(
        [
            [0.010, 0.005, 0.0],  # beside the path ahead: 5 mm off it, 11.2 mm from the centre now
            [0.030, 0.0, 0.0],  # beyond the sweep's end: 10 mm from where it ends
            [-0.004, 0.003, 0.0],  # behind the centre: its distance to the centre
        ]
    )
    np.testing.assert_allclose(segment_distances(points, np.zeros(3), sweep), [0.005, 0.010, 0.005], atol=1e-12)
    np.testing.assert_allclose(
        segment_distances(points, np.zeros(3), np.zeros(3)), np.linalg.norm(points, axis=-1), atol=1e-12
    )
