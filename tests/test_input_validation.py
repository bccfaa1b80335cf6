"""Bad input to the env and the simulator config gets a clear error and leaves the env usable."""

import numpy as np
import pytest

from continuum_bench.envs.env import TendonRobotEnv
from continuum_bench.envs.mujoco_backend import SimConfig


@pytest.fixture(scope="module")
def env():
    e = TendonRobotEnv(obs_mode="projected")
    yield e
    e.close()


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("tip_noise_std_m", -1.0, "tip_noise_std_m must be a finite number >= 0"),
        ("image_noise_std", float("nan"), "image_noise_std must be a finite number >= 0"),
        ("control_dt_s", float("nan"), "control_dt_s must be a finite number of seconds > 0"),
        ("control_dt_s", -0.05, "control_dt_s must be a finite number of seconds > 0"),
        ("cable_friction", "yes", "cable_friction must be True or False"),
    ],
)
def test_sim_config_refuses_bad_values(field, value, message):
    with pytest.raises(ValueError, match=message):
        SimConfig(**{field: value})


@pytest.mark.parametrize(
    "action",
    [["a"] * 6, [True] * 6, np.full(6, 1 + 1j), np.array([object()] * 6, dtype=object)],
    ids=["strings", "bools", "complex", "objects"],
)
def test_actions_that_are_not_real_numbers_are_refused_and_the_env_stays_usable(env, action):
    env.reset(seed=0)
    with pytest.raises(ValueError, match="real numbers"):
        env.step(action)
    obs, *_ = env.step(np.zeros(6))  # still usable
    assert np.isfinite(obs["shape"]).all()


def test_reset_options_are_checked(env):
    with pytest.raises(ValueError, match="settle_steps needs initial_u"):
        env.reset(seed=0, options={"settle_steps": 5})
    for bad in (-1, 2.5, True):
        with pytest.raises(ValueError, match="settle_steps must be an integer >= 0"):
            env.reset(seed=0, options={"initial_u": np.zeros(6), "settle_steps": bad})
    _, info = env.reset(seed=0)
    inside = info["ground_truth"]["backbone_m"][10]
    with pytest.raises(ValueError, match="overlaps the robot at reset"):
        env.reset(seed=0, options={"obstacle_m": inside})
    _, info = env.reset(seed=0)  # the refused obstacle is gone
    assert info["ground_truth"]["obstacle_m"] is None


def test_images_in_the_observation_need_image_mode():
    with pytest.raises(ValueError, match="include_images=True needs obs_mode='image'"):
        TendonRobotEnv(obs_mode="projected", include_images=True)
