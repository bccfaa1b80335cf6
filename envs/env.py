"""Gymnasium environments over a Backend (DESIGN.md §3).

`TendonRobotEnv`: action u ∈ [-1, 1]^6 (normalized absolute servo command), observation Dict
{shape (24,) px, tip (3,) m, u (6,)} (+ images when asked). `obs_mode="image"` renders both views
and encodes them; `obs_mode="projected"` projects the simulated backbone through the same camera
matrices and fits the same curve, with no rendering.

`TendonRobotGoalEnv`: the goal-conditioned variant (observation / achieved_goal / desired_goal,
`compute_reward`) that SB3's HER uses. Goals are reachable by construction: at reset the robot is
driven to a random command and its own shape and tip are recorded, then it returns to the start.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from continuum_bench.envs.backend import N_INPUTS, Backend
from continuum_bench.envs.projection import projected_control_points
from continuum_bench.selfmodel import bezier
from continuum_bench.selfmodel.encoder import EncoderConfig, Encoding, ShapeEncoder

SHAPE_LOW_PX, SHAPE_HIGH_PX = -1024.0, 1280.0
TIP_LIMIT_M = 1.0


class EncodingError(RuntimeError):
    """No trustworthy shape could be encoded and there is no earlier one to hold."""


@dataclass(frozen=True, kw_only=True)
class EnvConfig:
    obs_mode: str = "image"  # "image" | "projected"
    include_images: bool = False  # add "images" (K, H, W, 3) uint8 to the observation
    encoder: EncoderConfig = EncoderConfig()


def make_backend(backend: str | Backend, obs_mode: str, **backend_kwargs) -> Backend:
    if not isinstance(backend, str):
        return backend
    if backend == "mujoco":
        from continuum_bench.envs.mujoco_backend import MujocoBackend, SimConfig

        sim = backend_kwargs.pop("sim_config", None) or SimConfig(**backend_kwargs)
        if obs_mode == "projected" and sim.render:
            from dataclasses import replace

            sim = replace(sim, render=False)
        return MujocoBackend(sim)
    if backend == "hardware":
        if obs_mode != "image":
            raise ValueError("backend='hardware' needs obs_mode='image': there is no simulator to project")
        from continuum_bench.envs.hardware import make_hardware_backend

        return make_hardware_backend(**backend_kwargs)
    raise ValueError(f"unknown backend {backend!r}; use 'mujoco', 'hardware' or a Backend instance")


class TendonRobotEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, backend: str | Backend = "mujoco", obs_mode: str = "image",
                 render_mode: str | None = None, include_images: bool = False,
                 encoder_config: EncoderConfig = EncoderConfig(), **backend_kwargs):
        if obs_mode not in ("image", "projected"):
            raise ValueError(f"obs_mode must be 'image' or 'projected', got {obs_mode!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.config = EnvConfig(obs_mode=obs_mode, include_images=include_images, encoder=encoder_config)
        self.obs_mode = obs_mode
        self.render_mode = render_mode
        self.backend = make_backend(backend, obs_mode, **backend_kwargs)
        if obs_mode == "projected" and self.backend.ground_truth() is None:
            raise ValueError("obs_mode='projected' needs a simulator backend (ground truth)")
        self.views = tuple(self.backend.views)
        self.encoder = ShapeEncoder(self.backend.base_pixels(), encoder_config)
        size = self.backend.image_size_px
        obs = {
            "shape": spaces.Box(SHAPE_LOW_PX, SHAPE_HIGH_PX, (bezier.SHAPE_DIM,), np.float32),
            "tip": spaces.Box(-TIP_LIMIT_M, TIP_LIMIT_M, (3,), np.float32),
            "u": spaces.Box(-1.0, 1.0, (N_INPUTS,), np.float32),
        }
        if include_images:
            obs["images"] = spaces.Box(0, 255, (len(self.views), size, size, 3), np.uint8)
        self.observation_space = spaces.Dict(obs)
        self.action_space = spaces.Box(-1.0, 1.0, (N_INPUTS,), np.float32)
        self._u = np.zeros(N_INPUTS)
        self._last_cp: dict[str, np.ndarray] = {}
        self._last_images: dict[str, np.ndarray] | None = None
        self._last_encodings: dict[str, Encoding] = {}
        self._last_tip = np.zeros(3)
        self._goal_cp: dict[str, np.ndarray] | None = None

    # -- core loop ---------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        backend_seed = int(self.np_random.integers(2**31 - 1))
        self._reset_backend(backend_seed)
        self._apply_options(options)
        obs, info = self._observe()
        return obs, info

    def _reset_backend(self, seed: int) -> None:
        """Straight, zero-command pose; forget earlier encodings."""
        self.backend.reset(seed)
        self._u = np.zeros(N_INPUTS)
        self._last_cp = {}

    def _apply_options(self, options: dict) -> None:
        unknown = set(options) - {"obstacle_m", "initial_u", "settle_steps"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; known: obstacle_m, initial_u, settle_steps")
        if options.get("obstacle_m") is not None:
            # Encode the unobstructed pose first, so a view the obstacle occludes has values to hold.
            self._observe()
        if options.get("initial_u") is not None:
            u0 = self._validate_action(options["initial_u"])[0]
            for _ in range(int(options.get("settle_steps", 30))):
                self.backend.apply(u0)
            self._u = u0
        if "obstacle_m" in options:
            self.backend.set_obstacle(options["obstacle_m"])

    def _validate_action(self, action) -> tuple[np.ndarray, bool]:
        try:
            u = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"action must be {N_INPUTS} numbers, got {action!r}") from exc
        if u.shape != (N_INPUTS,):
            raise ValueError(f"action must have shape ({N_INPUTS},), got {u.shape}")
        if not np.isfinite(u).all():
            raise ValueError(f"action contains NaN or inf: {u.tolist()}; nothing was applied")
        clipped = np.clip(u, -1.0, 1.0)
        return clipped, bool((clipped != u).any())

    def step(self, action):
        u, was_clipped = self._validate_action(action)
        self.backend.apply(u)
        self._u = u
        obs, info = self._observe()
        info["action_clipped"] = was_clipped
        reward, terminated = self._reward(obs, info)
        return obs, reward, terminated, False, info

    def _reward(self, obs: dict, info: dict) -> tuple[float, bool]:
        return 0.0, False  # the free-running env has no task; see TendonRobotGoalEnv and tasks

    # -- observation -------------------------------------------------------------------------
    def _observe(self) -> tuple[dict, dict]:
        info: dict = {}
        gt = self.backend.ground_truth()
        encoder_info = {}
        if self.obs_mode == "image":
            images = self.backend.capture()
            self._last_images = images
            encodings = self.encoder.encode_views(images)
            self._last_encodings = encodings
            for view in self.views:
                enc = encodings[view]
                diag = enc.diagnostics()
                if enc.ok:
                    self._last_cp[view] = enc.control_points
                    diag["held"] = False
                elif view in self._last_cp:
                    diag["held"] = True  # observation keeps the last trustworthy encoding
                else:
                    raise EncodingError(
                        f"{view}: {enc.reason}; there is no earlier encoding to hold. Check the "
                        "camera view and lighting (continuum-bench demo writes what the cameras see)."
                    )
                encoder_info[view] = diag
        else:
            self._last_images = None
            for view in self.views:
                self._last_cp[view] = projected_control_points(gt["backbone_m"], gt["camera_matrix"][view])
                encoder_info[view] = {"ok": True, "reason": "", "held": False, "projected": True}
        tip = self.backend.tip_position_m()
        tip_ok = tip is not None
        self._last_tip = np.asarray(tip) if tip_ok else np.zeros(3)
        shape = bezier.shape_vector([self._last_cp[v] for v in self.views])
        obs = {
            "shape": np.clip(shape, SHAPE_LOW_PX, SHAPE_HIGH_PX).astype(np.float32),
            "tip": np.clip(self._last_tip, -TIP_LIMIT_M, TIP_LIMIT_M).astype(np.float32),
            "u": self._u.astype(np.float32),
        }
        if self.config.include_images:
            imgs = self._last_images if self._last_images is not None else self.backend.capture()
            obs["images"] = np.stack([imgs[v] for v in self.views])
        info["encoder"] = encoder_info
        info["tip_available"] = tip_ok
        if gt is not None:
            info["ground_truth"] = gt
        return obs, info

    def set_obstacle(self, position_m) -> None:
        """Move the obstacle to a world position (m), or remove it with None (takes effect at once)."""
        self.backend.set_obstacle(None if position_m is None else np.asarray(position_m, dtype=np.float64))

    def set_reference_curves(self, control_points: dict[str, np.ndarray] | None) -> None:
        """Reference (7, 2) control points per view that render() draws in red (None: none)."""
        self._goal_cp = None if control_points is None else {k: np.asarray(v) for k, v in control_points.items()}

    def last_images(self) -> dict[str, np.ndarray] | None:
        """The camera images of the latest observation (image mode), else None."""
        return self._last_images

    def control_points(self) -> dict[str, np.ndarray]:
        """Current (7, 2) control points per view, p0 included."""
        return {k: v.copy() for k, v in self._last_cp.items()}

    # -- rendering ---------------------------------------------------------------------------
    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from continuum_bench.envs.drawing import draw_views

        if self._last_images is not None:
            images = self._last_images
        elif hasattr(self.backend, "render_clean"):
            images = self.backend.render_clean()
        else:
            images = self.backend.capture()
        return draw_views(images, self._last_cp, self._goal_cp, self.views)

    def close(self):
        self.backend.close()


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
    """Goal-conditioned reaching of a reachable (shape, tip) reference."""

    def __init__(self, *args, reward_config: GoalRewardConfig = GoalRewardConfig(), **kwargs):
        super().__init__(*args, **kwargs)
        self.reward_config = reward_config
        inner = self.observation_space
        goal_low = np.concatenate([np.full(bezier.SHAPE_DIM, SHAPE_LOW_PX), np.full(3, -TIP_LIMIT_M)])
        goal_high = np.concatenate([np.full(bezier.SHAPE_DIM, SHAPE_HIGH_PX), np.full(3, TIP_LIMIT_M)])
        goal_space = spaces.Box(goal_low.astype(np.float32), goal_high.astype(np.float32), dtype=np.float32)
        obs_low = np.concatenate([inner["shape"].low, inner["tip"].low, inner["u"].low])
        obs_high = np.concatenate([inner["shape"].high, inner["tip"].high, inner["u"].high])
        self.observation_space = spaces.Dict({
            "observation": spaces.Box(obs_low, obs_high, dtype=np.float32),
            "achieved_goal": goal_space,
            "desired_goal": goal_space,
        })
        self._desired = np.zeros(bezier.SHAPE_DIM + 3, dtype=np.float32)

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
        pt = shape_errors_px(a[..., : bezier.SHAPE_DIM], d[..., : bezier.SHAPE_DIM])
        per_view = pt.reshape(*pt.shape[:-1], len(self.views), -1)
        tip = np.linalg.norm(a[..., bezier.SHAPE_DIM :] - d[..., bezier.SHAPE_DIM :], axis=-1)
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
