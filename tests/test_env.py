"""Gymnasium env contract: checkers, determinism, bad actions, obs-mode agreement, ground truth."""

import json
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from continuum_bench.envs import bezier
from continuum_bench.envs.backend import SimulationError
from continuum_bench.envs.env import TendonRobotEnv
from continuum_bench.envs.projection import projected_control_points

IDS = ["ContinuumBench/TendonRobot-v0", "ContinuumBench/TendonRobotGoal-v0"]


@pytest.fixture(scope="module")
def image_env():
    env = TendonRobotEnv(obs_mode="image", render_mode="rgb_array")
    yield env
    env.close()


@pytest.mark.parametrize("obs_mode", ["image", "projected"])
@pytest.mark.parametrize("env_id", IDS)
def test_gymnasium_and_sb3_checkers_pass_without_warnings(env_id, obs_mode):
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = gym.make(env_id, obs_mode=obs_mode, render_mode="rgb_array")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
        sb3_check_env(env.unwrapped, warn=True)
    env.close()
    assert [str(w.message) for w in caught] == []


def test_nan_inf_and_bad_shape_raise_before_physics_and_env_keeps_working(image_env):
    image_env.reset(seed=1)
    image_env.step(np.full(6, 0.3))
    state = image_env.backend.data.qpos.copy()
    time_before = image_env.backend.data.time
    for bad in (
        np.array([np.nan, 0, 0, 0, 0, 0]),
        np.array([0, 0, np.inf, 0, 0, 0]),
        np.zeros(5),
        np.zeros((2, 6)),
        "abc",
    ):
        with pytest.raises(ValueError):
            image_env.step(bad)
        assert image_env.backend.data.time == time_before
        assert np.array_equal(image_env.backend.data.qpos, state)
    obs, _, _, _, info = image_env.step(np.zeros(6))
    assert np.isfinite(obs["shape"]).all() and info["action_clipped"] is False


def test_out_of_range_action_is_clipped_and_reported(image_env):
    image_env.reset(seed=2)
    obs, _, _, _, info = image_env.step(np.array([3.0, -2.0, 0, 0, 0, 0]))
    assert info["action_clipped"] is True
    assert obs["u"] == pytest.approx(np.array([1.0, -1.0, 0, 0, 0, 0]))


def test_mujoco_warning_raises_clear_error_and_reset_recovers(image_env):
    image_env.reset(seed=3)
    image_env.backend.data.qvel[:] = 1e12  # blow the physics up
    with pytest.raises(SimulationError, match="reset"):
        image_env.step(np.zeros(6))
    with pytest.raises(SimulationError):
        image_env.step(np.zeros(6))
    image_env.reset(seed=3)
    obs, *_ = image_env.step(np.zeros(6))
    assert np.isfinite(obs["shape"]).all()


def test_info_carries_ground_truth_and_encoder_diagnostics(image_env):
    _, info = image_env.reset(seed=4)
    gt = info["ground_truth"]
    assert gt["backbone_m"].shape[1] == 3 and gt["backbone_m"].shape[0] >= 25
    assert set(gt["camera_matrix"]) == {"view1", "view2"}
    assert all(P.shape == (3, 4) for P in gt["camera_matrix"].values())
    assert gt["tip_m"] == pytest.approx(gt["backbone_m"][-1])
    assert gt["contact"] is False
    for view in ("view1", "view2"):
        assert info["encoder"][view]["ok"] is True


def test_image_and_projected_modes_agree_within_1px_mean(image_env):
    rng = np.random.default_rng(5)
    errs = []
    for _ in range(10):
        image_env.reset(seed=int(rng.integers(1000)))
        u = rng.uniform(-1, 1, 6)
        for _ in range(20):
            obs, _, _, _, info = image_env.step(u)
        gt = info["ground_truth"]
        projected = bezier.shape_vector(
            [projected_control_points(gt["backbone_m"], gt["camera_matrix"][v]) for v in ("view1", "view2")]
        )
        from continuum_bench.envs.goal_env import shape_errors_px

        errs.append(shape_errors_px(obs["shape"], projected))
    assert np.mean(errs) <= 1.0


def test_render_shows_both_views_side_by_side(image_env):
    image_env.reset(seed=6)
    frame = image_env.render()
    assert frame.shape == (256, 512, 3) and frame.dtype == np.uint8


DETERMINISM_SCRIPT = """
import hashlib, json, numpy as np, gymnasium as gym, continuum_bench
env = gym.make("ContinuumBench/TendonRobot-v0", obs_mode="image")
obs, _ = env.reset(seed=123)
h = hashlib.sha256()
rng = np.random.default_rng(7)
for _ in range(15):
    obs, *_ = env.step(rng.uniform(-1, 1, 6))
    for k in sorted(obs):
        h.update(np.ascontiguousarray(obs[k]).tobytes())
print(json.dumps(h.hexdigest()))
"""


def test_same_seed_and_actions_are_bit_identical_across_processes():
    outs = [
        subprocess.run([sys.executable, "-c", DETERMINISM_SCRIPT], capture_output=True, text=True, check=True).stdout
        for _ in range(2)
    ]
    assert json.loads(outs[0].strip().splitlines()[-1]) == json.loads(outs[1].strip().splitlines()[-1])


def test_goal_env_reward_is_vectorized_for_her():
    env = gym.make("ContinuumBench/TendonRobotGoal-v0", obs_mode="projected").unwrapped
    obs, info = env.reset(seed=0)
    assert "reward_terms" in info and "is_success" in info
    obs2, reward, _, _, info2 = env.step(np.zeros(6))
    assert reward == pytest.approx(float(env.compute_reward(obs2["achieved_goal"], obs2["desired_goal"], info2)))
    batch_a = np.stack([obs["achieved_goal"], obs2["achieved_goal"], obs2["desired_goal"]])
    batch_d = np.stack([obs2["desired_goal"]] * 3)
    r = env.compute_reward(batch_a, batch_d, [info, info2, info2])
    assert r.shape == (3,) and r[2] == pytest.approx(0.0) and (r[:2] < 0).all()
    env.close()


def test_goal_env_goal_is_reachable_by_its_recorded_command():
    env = gym.make("ContinuumBench/TendonRobotGoal-v0", obs_mode="projected").unwrapped
    env.reset(seed=11)
    for _ in range(40):
        obs, _, _, _, info = env.step(env._goal_u)
    assert info["reward_terms"]["shape_err_px_mean"] < 2.0
    env.close()


def test_robot_split_by_the_obstacle_in_front_is_bridged_not_held(image_env):
    # in front of the straight robot as view1 sees it (between camera and backbone), clear of it
    # in 3D and off to the side in view2: view 1 sees the robot in two pieces
    obs0, _ = image_env.reset(seed=8)
    obs, info = image_env.reset(seed=8, options={"obstacle_m": [0.0, -0.08, 0.3]})
    enc = info["encoder"]["view1"]
    assert enc["ok"] is True and enc["bridged"] is True and enc["held"] is False and enc["occluded"] is True
    assert info["encoder"]["view2"]["ok"] is True and info["encoder"]["view2"]["bridged"] is False
    assert info["ground_truth"]["contact"] is False
    # the same pose as without the obstacle, to within the encoder's accuracy
    view1_u = slice(0, 6)
    assert np.abs(obs["shape"][view1_u] - obs0["shape"][view1_u]).max() < 1.0


def test_failed_view_holds_last_good_encoding_and_says_so(image_env, monkeypatch):
    from continuum_bench.envs.encoder import Encoding

    obs0, _ = image_env.reset(seed=8)
    encode = image_env.encoder.encode

    def fail_view1(view, image):
        if view != "view1":
            return encode(view, image)
        return Encoding(ok=False, reason="robot silhouette is split into pieces", control_points=None,
                        curve=None, skeleton=None, obstacle=None)  # fmt: skip

    monkeypatch.setattr(image_env.encoder, "encode", fail_view1)
    obs, _, _, _, info = image_env.step(np.full(6, 0.3))
    assert info["encoder"]["view1"]["ok"] is False and info["encoder"]["view1"]["held"] is True
    assert "split" in info["encoder"]["view1"]["reason"]
    assert info["encoder"]["view2"]["held"] is False
    # the held view-1 values are the last trustworthy ones (the start pose); view 2 has moved
    view1_u, view2_u = slice(0, 6), slice(6, 12)
    assert np.array_equal(obs["shape"][view1_u], obs0["shape"][view1_u])
    assert np.abs(obs["shape"][view2_u] - obs0["shape"][view2_u]).max() > 1.0
    monkeypatch.undo()
    image_env.reset(seed=8)


def test_no_gl_backend_gives_an_error_that_names_the_fix(monkeypatch):
    import mujoco

    from continuum_bench.envs import gl

    def broken(*args, **kwargs):
        raise RuntimeError("no EGL display")

    monkeypatch.setattr(mujoco, "Renderer", broken)
    with pytest.raises(gl.RenderingUnavailableError, match="MUJOCO_GL") as exc:
        gl.make_renderer(None, 256, 256)
    assert "projected" in str(exc.value)


def _read_20_px_short(e):
    """`e` (view 1's encoding) as if the robot ended 20 px earlier, at an obstacle's disk."""
    from dataclasses import replace

    from continuum_bench.envs.encoder import ObstacleDetection

    disk = ObstacleDetection(center_px=e.skeleton[-21] + [0.0, 7.0], radius_px=7.0, n_pixels=154)
    return replace(e, skeleton=e.skeleton[:-20], obstacle=disk, occluded=True, bridged=False)


@pytest.fixture(scope="module")
def cut_short_env():
    from continuum_bench.envs.encoder import EncoderConfig

    env = TendonRobotEnv(obs_mode="image", encoder_config=EncoderConfig(cut_short_fraction=0.5))
    yield env
    env.close()


def test_a_view_read_cut_short_at_the_obstacle_keeps_its_last_good_encoding(cut_short_env, monkeypatch):
    from dataclasses import replace

    image_env = cut_short_env
    obs0, _ = image_env.reset(seed=8)
    encode = image_env.encoder.encode

    def cut_view1(view, image):  # view 1 reads the robot 20 px short, ending at an obstacle's disk
        e = encode(view, image)
        if view != "view1":
            return e
        return replace(_read_20_px_short(e), control_points=e.control_points + 9.0)

    monkeypatch.setattr(image_env.encoder, "encode", cut_view1)
    obs, _, _, _, info = image_env.step(np.zeros(6))
    assert info["encoder"]["view1"]["ok"] is True and info["encoder"]["view1"]["cut_short"] is True
    assert info["encoder"]["view1"]["held"] is True and info["encoder"]["view2"]["held"] is False
    view1_u = slice(0, 6)
    assert np.array_equal(obs["shape"][view1_u], obs0["shape"][view1_u])
    # after a reset there is nothing to compare with: the first reading is taken as it is
    obs, info = image_env.reset(seed=8)
    assert info["encoder"]["view1"]["cut_short"] is False and info["encoder"]["view1"]["held"] is False
    assert np.abs(obs["shape"][view1_u] - obs0["shape"][view1_u]).max() > 8.0


def test_a_reset_that_settles_at_a_command_compares_no_length_with_the_pose_before(cut_short_env, monkeypatch):
    # reset with an obstacle encodes the straight pose first; the settled pose is another one, so a
    # shorter reading there is not a robot cut short (it would be held at the straight pose's values)
    image_env = cut_short_env
    encode, calls = image_env.encoder.encode, []

    def shorter_after_the_first(view, image):
        e = encode(view, image)
        calls.append(view)
        return e if view != "view1" or calls.count("view1") == 1 else _read_20_px_short(e)

    monkeypatch.setattr(image_env.encoder, "encode", shorter_after_the_first)
    options = {"initial_u": np.full(6, 0.02), "settle_steps": 5, "obstacle_m": [0.0, -0.08, 0.3]}  # within max_du
    _, info = image_env.reset(seed=8, options=options)
    assert calls.count("view1") == 2  # the straight pose, then the settled one
    assert info["encoder"]["view1"]["cut_short"] is False and info["encoder"]["view1"]["held"] is False
