"""The RL training env: the goal env with its observation scaled to order one.

`make_goal_env` builds `TendonRobotGoalEnv` (registered as `GOAL_ENV_ID`) with
`obs_mode="projected"` (no rendering), episodes of `RlConfig.episode_steps` control periods from
the straight pose to a random reachable (shape, tip) goal, wrapped in `NormalizedGoalObs`.

Observation scaling (`ObsScale`)
    Pixels (~60-200) and metres (~0.1) differ by three orders of magnitude, so every goal-env key
    goes through one fixed affine map taken from the geometry, not running statistics (running
    statistics would drift under HER's relabelling and would have to be saved and frozen):
    shape px -> (px - image_size/2) / (image_size/4); tip m -> (tip - c) / (L/3) with
    c = base - (0, 0, 2L/3) (the middle of the hanging workspace), L = `ROBOT_LENGTH_M`;
    u is already in [-1, 1]. The map is stored in the checkpoint's sidecar and `RlController`
    applies exactly the same map at inference.

Reward
    The env's own, r = -(mean control-point error / 10 px + tip error / 0.01 m)
    (`GoalRewardConfig`), with its terms in `info["reward_terms"]` and `info["is_success"]`.
    `NormalizedGoalObs.compute_reward` maps the scaled goals back to px/m first, so the step
    reward and HER's relabelled rewards agree to the bit.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from continuum_bench.baselines.rl.config import GOAL_ENV_ID, RlConfig
from continuum_bench.contracts import N_INPUTS, SHAPE_DIM, TIP_DIM

ROBOT_LENGTH_M = 0.30


@dataclass(frozen=True, kw_only=True)
class ObsScale:
    """Fixed affine map of the goal-env observation: x_n = (x - center) / scale per key.

    Goals are concat(shape (SHAPE_DIM,) px, tip (TIP_DIM,) m); the observation is
    concat(shape, tip, u (N_INPUTS,)), u unscaled. Scaled arrays are float32.

    Attributes:
        shape_center_px: centre of every shape coordinate, px.
        shape_scale_px: scale of every shape coordinate, px.
        tip_center_m: (3,) centre of the tip position, m, world frame.
        tip_scale_m: scale of every tip coordinate, m.
    """

    shape_center_px: float = 128.0
    shape_scale_px: float = 64.0
    tip_center_m: tuple[float, float, float] = (0.0, 0.0, 0.22)
    tip_scale_m: float = 0.10

    @classmethod
    def from_env(cls, env) -> ObsScale:
        """The map for this env's camera image size and robot base (see the module docstring)."""
        base = env.unwrapped
        size = float(base.backend.image_size_px)
        gt = base.backend.ground_truth()
        base_m = np.asarray(gt["backbone_m"][0], float) if gt is not None else np.array([0.0, 0.0, 0.42])
        center = base_m - np.array([0.0, 0.0, 2.0 * ROBOT_LENGTH_M / 3.0])
        return cls(
            shape_center_px=size / 2,
            shape_scale_px=size / 4,
            tip_center_m=tuple(float(x) for x in center),
            tip_scale_m=ROBOT_LENGTH_M / 3.0,
        )

    def _goal_affine(self) -> tuple[np.ndarray, np.ndarray]:
        c = np.concatenate([np.full(SHAPE_DIM, self.shape_center_px), np.asarray(self.tip_center_m)])
        s = np.concatenate([np.full(SHAPE_DIM, self.shape_scale_px), np.full(TIP_DIM, self.tip_scale_m)])
        return c, s

    def _obs_affine(self) -> tuple[np.ndarray, np.ndarray]:
        c, s = self._goal_affine()
        return np.concatenate([c, np.zeros(N_INPUTS)]), np.concatenate([s, np.ones(N_INPUTS)])

    def goal(self, g) -> np.ndarray:
        """Scale goals (..., SHAPE_DIM + TIP_DIM) in px/m; float32."""
        c, s = self._goal_affine()
        return ((np.asarray(g, np.float64) - c) / s).astype(np.float32)

    def goal_inv(self, g_n) -> np.ndarray:
        """Inverse of `goal`: scaled goals back to px/m; float64."""
        c, s = self._goal_affine()
        return np.asarray(g_n, np.float64) * s + c

    def observation(self, o) -> np.ndarray:
        """Scale observations (..., SHAPE_DIM + TIP_DIM + N_INPUTS); float32."""
        c, s = self._obs_affine()
        return ((np.asarray(o, np.float64) - c) / s).astype(np.float32)

    def apply(self, gobs: dict) -> dict:
        """Scale a goal-env observation dict (observation, achieved_goal, desired_goal)."""
        return {
            "observation": self.observation(gobs["observation"]),
            "achieved_goal": self.goal(gobs["achieved_goal"]),
            "desired_goal": self.goal(gobs["desired_goal"]),
        }

    def box(self, space: spaces.Box, key: str) -> spaces.Box:
        """The scaled float32 Box of one goal-env key."""
        f = self.observation if key == "observation" else self.goal
        return spaces.Box(f(space.low), f(space.high), dtype=np.float32)


class NormalizedGoalObs(gym.Wrapper):
    """Applies `ObsScale` to a goal env; reward = compute_reward on the scaled goals (px/m inside).

    Args:
        env: a goal env (Dict observation with observation, achieved_goal, desired_goal, and a
            vectorized `compute_reward` in px/m).
        scale: the map; None: `ObsScale.from_env(env)`.
    """

    def __init__(self, env: gym.Env, scale: ObsScale | None = None):
        super().__init__(env)
        self.scale = scale if scale is not None else ObsScale.from_env(env)
        inner = env.observation_space
        self.observation_space = spaces.Dict(
            {k: self.scale.box(inner[k], k) for k in ("observation", "achieved_goal", "desired_goal")}
        )

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return self.scale.apply(obs), info

    def step(self, action):
        obs, _, terminated, truncated, info = self.env.step(action)
        nobs = self.scale.apply(obs)
        # Recomputed from the scaled goals so that step and HER's relabelling agree to the bit.
        reward = float(self.compute_reward(nobs["achieved_goal"], nobs["desired_goal"], info))
        return nobs, reward, terminated, truncated, info

    def compute_reward(self, achieved_goal, desired_goal, info):
        """The env's reward for scaled goals (..., SHAPE_DIM + TIP_DIM); vectorized like the env's."""
        return self.env.unwrapped.compute_reward(
            self.scale.goal_inv(achieved_goal), self.scale.goal_inv(desired_goal), info
        )


def make_goal_env(cfg: RlConfig = RlConfig(), scale: ObsScale | None = None, **env_kwargs) -> NormalizedGoalObs:
    """The training env as used: registered goal env, projected observations, time limit, scaling.

    Args:
        cfg: gives the episode length (`episode_steps` control periods).
        scale: the observation map; None: taken from the env (`ObsScale.from_env`).
        **env_kwargs: passed to `gym.make` (e.g. `reward_config`, backend options).
    """
    import continuum_bench.envs  # noqa: F401  (registers the ids)

    env = gym.make(GOAL_ENV_ID, max_episode_steps=cfg.episode_steps, obs_mode="projected", **env_kwargs)
    return NormalizedGoalObs(env, scale)
