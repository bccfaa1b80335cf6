"""Task instances hand the controller the reference at the current time; self-motion has no shape goal."""

import numpy as np
import pytest

from continuum_bench.envs.tasks import TaskInstance


def _instance(**kw):
    n = 5
    ref = np.arange(n, dtype=float)[:, None]
    return TaskInstance(
        task="tracking",
        name="t",
        n_steps=n,
        shape_ref=np.repeat(ref, 24, 1),
        shape_ref_rate=np.ones((n, 24)),
        tip_ref=np.repeat(ref, 3, 1),
        tip_ref_rate=np.ones((n, 3)),
        backbone_ref=np.zeros((4, 3)),
        initial_u=None,
        **kw,
    )


def test_controller_gets_the_reference_for_the_instant_of_its_observation():
    inst = _instance()
    # step k observes the state at the end of period k-1, so it is compared with *_ref[k-1]
    assert inst.observation_at(0)["shape_ref"][0] == 0.0
    assert inst.observation_at(1)["shape_ref"][0] == 0.0
    assert inst.observation_at(3)["shape_ref"][0] == 2.0
    assert inst.observation_at(3)["tip_ref"][0] == 2.0


def test_without_a_shape_objective_only_the_tip_reference_is_given():
    obs = _instance(shape_objective=False).observation_at(2)
    assert "shape_ref" not in obs and "shape_ref_rate" not in obs
    assert obs["tip_ref"][0] == 1.0


def test_certified_instances_replay_their_witness_without_contact(tiny_tasks):
    """The witness stored with an instance, played through the harness in image mode, solves it."""
    from continuum_bench.contracts import BaseController
    from continuum_bench.envs.env import TendonRobotEnv
    from continuum_bench.envs.tasks import build_tasks
    from continuum_bench.envs.witness import WITNESS_BARS, reference_pose
    from continuum_bench.harness.metrics import BARS, episode_metrics
    from continuum_bench.harness.runner import run_episode

    class Replay(BaseController):
        def __init__(self, u_seq):
            super().__init__()
            self.u_seq, self.k = u_seq, 0

        def predict(self, obs, state=None, episode_start=None, deterministic=True):
            self.k += 1
            return self.u_seq[self.k - 1].astype(np.float32), state

    env, planner = TendonRobotEnv(obs_mode="image"), TendonRobotEnv(obs_mode="projected")
    try:
        episodes = {"obstacle": 1, "self_motion": 1}
        insts = build_tasks(env, planner, tuple(episodes), np.random.default_rng(4), episodes, tiny_tasks)
        assert [i.task for i in insts] == ["obstacle", "self_motion"]
        for inst in insts:
            w = inst.witness
            assert w is not None and w.u.shape == (inst.n_steps, 6)
            assert WITNESS_BARS[inst.task](w.metrics, tiny_tasks.witness)
            assert inst.info["draws"] >= 1 + inst.info["no_witness"]
            rec = run_episode(env, Replay(w.u), inst, seed=0, progress=False)
            assert not rec.contact.any()
            # the physics is deterministic: the image-mode episode is the witness's own replay (to the
            # float32 rounding of the actions)
            assert np.nanmin(rec.min_clearance_m) == pytest.approx(w.metrics.min_clearance_m, abs=1e-6)
            if inst.task == "obstacle":
                assert w.metrics.min_clearance_m >= tiny_tasks.witness.min_clearance_m
                # judged as every controller is, in image mode against the reference recorded in the
                # episode's scene, the witness ends within the shape bar too
                final_px = episode_metrics(rec)["shape_err_px"]["final_max"]
                assert max(final_px) <= BARS["obstacle"]["final_shape_px"]
                _, tip_ref = reference_pose(planner, inst.reference_u, inst.settle_steps)
                assert np.linalg.norm(rec.tip_true[-1] - tip_ref) <= tiny_tasks.witness.tip_tol_m
            else:
                drift = np.linalg.norm(rec.tip_true - rec.tip_true[0], axis=1).max()
                assert drift <= tiny_tasks.witness.drift_tol_m
    finally:
        env.close()
        planner.close()


def test_draws_without_a_witness_are_rejected_and_counted(tiny_tasks):
    from dataclasses import replace

    from continuum_bench.envs.env import TendonRobotEnv
    from continuum_bench.envs.tasks import obstacle_tasks

    impossible = replace(tiny_tasks, max_draws=40, witness=replace(tiny_tasks.witness, min_clearance_m=1.0))
    env = TendonRobotEnv(obs_mode="projected")
    try:
        with pytest.raises(RuntimeError, match=r"had no witness") as err:
            obstacle_tasks(env, env, np.random.default_rng(0), 1, impossible)
        assert "(0 had no witness)" not in str(err.value)  # placements were found, none certified
        with pytest.raises(ValueError, match="too short"):
            obstacle_tasks(env, env, np.random.default_rng(0), 1, replace(tiny_tasks, obstacle_duration_s=0.3))
    finally:
        env.close()


def test_witness_shape_error_is_the_benchmarks_per_view_error():
    from continuum_bench.envs.witness import shape_error_px
    from continuum_bench.harness.metrics import shape_error_per_view_px

    rng = np.random.default_rng(0)
    a, b = rng.normal(100, 30, 24), rng.normal(100, 30, 24)
    assert np.allclose(shape_error_px(a, b), shape_error_per_view_px(a, b))
    moved = a.copy()
    moved[0] += 1.5  # u of p1 in view 1 ...
    moved[12] += 1.5  # ... and its v: one point moved by 1.5·√2 px in view 1, none in view 2
    assert np.allclose(shape_error_px(moved, a), (1.5 * np.sqrt(2), 0.0))


def test_a_static_reference_is_what_the_encoder_reports_in_the_episodes_scene(tiny_tasks):
    """An obstacle in front of the robot in one view changes that view's encoding: the reference
    recorded with it in place is what the robot settled at the reference command then measures."""
    from continuum_bench.envs.env import TendonRobotEnv
    from continuum_bench.envs.reconstruction import camera_centre
    from continuum_bench.envs.task_instance import static_reference
    from continuum_bench.envs.witness import shape_error_px

    env = TendonRobotEnv(obs_mode="image")
    try:
        u = np.array([0.5, 0.0, 0.3, 0.0, 0.4, 0.0])
        free = static_reference(env, u, 3, tiny_tasks)
        tip = env.backend.true_tip_m()
        cam = camera_centre(env.backend.camera_matrices()["view1"])[:3]
        towards_camera = (cam - tip) / np.linalg.norm(cam - tip)
        obstacle_m = tip + towards_camera * (env.backend.obstacle_radius_m + 0.025)  # hides the tip in view 1
        scene = static_reference(env, u, 3, tiny_tasks, obstacle_m=obstacle_m)
        per_view = shape_error_px(scene["shape"], free["shape"])
        assert per_view[0] > 2.0 and per_view[1] < 0.5  # only the occluded view reads differently
        np.testing.assert_allclose(scene["tip"], free["tip"], atol=1e-3)  # the same pose
        obs, _ = env.reset(
            seed=5, options={"initial_u": u, "settle_steps": tiny_tasks.settle_steps, "obstacle_m": obstacle_m}
        )
        settled = shape_error_px(obs["shape"], scene["shape"])
        assert max(settled) < 0.5  # the scene's reference is what the settled robot measures
    finally:
        env.close()
