"""The goal-conditioned variant of the env (Gymnasium-Robotics convention), which SB3's HER uses.

`TendonRobotGoalEnv` observes {observation, achieved_goal, desired_goal}: observation =
concat(shape (24,) px, tip (3,) m, u (6,)); goals = concat(shape, tip) (27,). Goals are reachable
by construction: at reset the robot is driven to a random command, its own shape and tip are
recorded, and it returns to the straight pose. `compute_reward` is vectorized over leading axes.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from continuum_bench.contracts import N_INPUTS, SHAPE_DIM, TIP_DIM
from continuum_bench.envs import bezier
from continuum_bench.envs.env import SHAPE_HIGH_PX, SHAPE_LOW_PX, TIP_LIMIT_M, TendonRobotEnv


def goal_vector(shape: np.ndarray, tip: np.ndarray) -> np.ndarray:
    return np.concatenate([shape, tip]).astype(np.float32)


@dataclass(frozen=True, kw_only=True)
class GoalRewardConfig:
    shape_scale_px: float = 10.0  # mean control-point error that costs 1
    tip_scale_m: float = 0.01  # tip error that costs 1
    success_shape_px: float = 2.0  # max control-point error per view for success
    success_tip_m: float = 1.5e-3
    goal_settle_steps: int = 30  # control periods the robot holds the goal command before recording


def shape_errors_px(achieved: np.ndarray, desired: np.ndarray) -> np.ndarray:
    """Per-point Euclidean errors (..., 12) between two shape vectors (..., 24)."""
    a = bezier.split_shape_vector(achieved)
    d = bezier.split_shape_vector(desired)
    return np.linalg.norm(a - d, axis=-1).reshape(*np.shape(achieved)[:-1], -1)


class TendonRobotGoalEnv(TendonRobotEnv):
    """Goal-conditioned reaching of a reachable (shape, tip) goal (`ContinuumBench/TendonRobotGoal-v0`).

    ## Description

    `TendonRobotEnv` with the Gymnasium-Robotics goal convention (`observation`, `achieved_goal`,
    `desired_goal`, vectorized `compute_reward`), so SB3's HER works unchanged. Goals are
    reachable by construction: at reset the robot is driven to a goal command and its own observed
    shape and tip become the desired goal.

    ## Action Space

    As `TendonRobotEnv`: `Box(-1, 1, (6,), float32)`, the normalized absolute servo command.

    ## Observation Space

    `Dict`: `observation` `Box((33,), float32)` = concat(shape (24,) px, tip (3,) m, u (6,));
    `achieved_goal` and `desired_goal` `Box((27,), float32)` = concat(shape, tip). Bounds as in
    `TendonRobotEnv`.

    ## Info

    `TendonRobotEnv`'s keys plus, at reset and every step, `reward_terms` (`shape`, `tip`: the two
    reward terms; `shape_err_px_mean` px; `shape_err_px_max` per view, px; `tip_err_m` m) and
    `is_success`.

    ## Rewards

    r = −(ē_s / `shape_scale_px` + e_p / `tip_scale_m`), with ē_s the mean over the 12 control points
    of ‖p_k − p_k^d‖ (px) and e_p = ‖x_p − x_p^d‖ (m); `GoalRewardConfig` defaults 10 px and
    0.01 m. `is_success`: the largest control-point error of every view ≤ `success_shape_px`
    (2 px) and e_p ≤ `success_tip_m` (1.5 mm).

    ## Starting State

    From the straight pose, the goal command (`options["goal_u"]`, default uniform in [-1, 1]^6
    from the env's seed) is held for `goal_settle_steps` (30) control periods and the observation
    recorded as the desired goal; then the robot is reset to the straight pose and
    `TendonRobotEnv`'s options (`initial_u`, `settle_steps`, `obstacle_m`) apply.

    ## Episode End

    As `TendonRobotEnv`: never terminated (not even on success); the registered id truncates after
    200 control periods.

    ## Arguments

    `reward_config`: `GoalRewardConfig`; every other argument as `TendonRobotEnv`.

    ## Version History

    - v0: initial version.
    """

    def __init__(self, *args, reward_config: GoalRewardConfig = GoalRewardConfig(), **kwargs):
        super().__init__(*args, **kwargs)
        self.reward_config = reward_config
        inner = self.observation_space
        goal_low = np.concatenate([np.full(SHAPE_DIM, SHAPE_LOW_PX), np.full(TIP_DIM, -TIP_LIMIT_M)])
        goal_high = np.concatenate([np.full(SHAPE_DIM, SHAPE_HIGH_PX), np.full(TIP_DIM, TIP_LIMIT_M)])
        goal_space = spaces.Box(goal_low.astype(np.float32), goal_high.astype(np.float32), dtype=np.float32)
        obs_low = np.concatenate([inner["shape"].low, inner["tip"].low, inner["u"].low])
        obs_high = np.concatenate([inner["shape"].high, inner["tip"].high, inner["u"].high])
        self.observation_space = spaces.Dict(
            {
                "observation": spaces.Box(obs_low, obs_high, dtype=np.float32),
                "achieved_goal": goal_space,
                "desired_goal": goal_space,
            }
        )
        self._desired = np.zeros(SHAPE_DIM + TIP_DIM, dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        gym.Env.reset(self, seed=seed)
        options = dict(options or {})
        goal_u = options.pop("goal_u", None)
        backend_seed = int(self.np_random.integers(2**31 - 1))
        self._reset_backend(backend_seed)
        if goal_u is None:
            goal_u = self.np_random.uniform(-1.0, 1.0, N_INPUTS)
        goal_u = self._validate_action(goal_u)[0]
        for _ in range(self.reward_config.goal_settle_steps):
            self.backend.apply(goal_u)
        self._u = goal_u
        goal_obs, _ = self._observe()
        self._desired = goal_vector(goal_obs["shape"], goal_obs["tip"])
        self._goal_cp = self.control_points()
        self._goal_u = goal_u
        self._reset_backend(backend_seed + 1)
        self._apply_options(options)
        obs, info = self._observe()
        return self._goal_obs(obs), self._goal_info(obs, info)

    def _goal_obs(self, obs: dict) -> dict:
        return {
            "observation": np.concatenate([obs["shape"], obs["tip"], obs["u"]]).astype(np.float32),
            "achieved_goal": goal_vector(obs["shape"], obs["tip"]),
            "desired_goal": self._desired.copy(),
        }

    def _terms(self, achieved: np.ndarray, desired: np.ndarray) -> dict:
        a, d = np.asarray(achieved, np.float64), np.asarray(desired, np.float64)
        pt = shape_errors_px(a[..., :SHAPE_DIM], d[..., :SHAPE_DIM])
        per_view = pt.reshape(*pt.shape[:-1], len(self.views), -1)
        tip = np.linalg.norm(a[..., SHAPE_DIM:] - d[..., SHAPE_DIM:], axis=-1)
        return {"shape_err_px_mean": pt.mean(-1), "shape_err_px_max_per_view": per_view.max(-1), "tip_err_m": tip}

    def compute_reward(self, achieved_goal, desired_goal, info):
        t = self._terms(achieved_goal, desired_goal)
        c = self.reward_config
        return -(t["shape_err_px_mean"] / c.shape_scale_px + t["tip_err_m"] / c.tip_scale_m)

    def _goal_info(self, obs: dict, info: dict) -> dict:
        t = self._terms(goal_vector(obs["shape"], obs["tip"]), self._desired)
        c = self.reward_config
        info["reward_terms"] = {
            "shape": float(-t["shape_err_px_mean"] / c.shape_scale_px),
            "tip": float(-t["tip_err_m"] / c.tip_scale_m),
            "shape_err_px_mean": float(t["shape_err_px_mean"]),
            "shape_err_px_max": [float(x) for x in t["shape_err_px_max_per_view"]],
            "tip_err_m": float(t["tip_err_m"]),
        }
        info["is_success"] = bool(
            (t["shape_err_px_max_per_view"] <= c.success_shape_px).all() and t["tip_err_m"] <= c.success_tip_m
        )
        return info

    def step(self, action):
        obs, _, terminated, truncated, info = super().step(action)
        gobs = self._goal_obs(obs)
        info = self._goal_info(obs, info)
        reward = float(self.compute_reward(gobs["achieved_goal"], gobs["desired_goal"], info))
        return gobs, reward, terminated, truncated, info
