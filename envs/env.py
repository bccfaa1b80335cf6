"""Gymnasium environments over a Backend (DESIGN.md §3).

`TendonRobotEnv`: action u ∈ [-1, 1]^6 (normalized absolute servo command), observation Dict
{shape (24,) px, tip (3,) m, u (6,)} (+ images when asked). `obs_mode="image"` renders both views
and encodes them; `obs_mode="projected"` projects the simulated backbone through the same camera
matrices and fits the same curve, with no rendering.

`TendonRobotGoalEnv` (envs/goal_env.py): the goal-conditioned variant (observation / achieved_goal / desired_goal,
`compute_reward`) that SB3's HER uses. Goals are reachable by construction: at reset the robot is
driven to a random command and its own shape and tip are recorded, then it returns to the start.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from continuum_bench.contracts import N_INPUTS, SHAPE_DIM, TIP_DIM, Observation
from continuum_bench.envs import bezier
from continuum_bench.envs.backend import Backend, is_sim_backend
from continuum_bench.envs.encoder import CutShortHold, EncoderConfig, Encoding, ShapeEncoder
from continuum_bench.envs.projection import projected_control_points
from continuum_bench.envs.reconstruction import TwoViewGeometry, reconstruct

OBS_MODES = ("image", "projected")  # render and encode | project the simulated backbone (no rendering)
SHAPE_LOW_PX, SHAPE_HIGH_PX = -1024.0, 1280.0
TIP_LIMIT_M = 1.0


class EncodingError(RuntimeError):
    """No trustworthy shape could be encoded and there is no earlier one to hold."""


@dataclass(frozen=True, kw_only=True)
class EnvConfig:
    obs_mode: str = "image"  # one of OBS_MODES
    include_images: bool = False  # add "images" (K, H, W, 3) uint8 to the observation
    reconstruct_3d: bool = False  # add the two-view 3D backbone to info["encoder"]["backbone_3d"]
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
    """A three-segment tendon-driven continuum robot seen by two cameras (`ContinuumBench/TendonRobot-v0`).

    ## Description

    The robot (0.30 m, three segments, hanging from a fixed base) is bent by six coupled cable
    pairs and seen by two fixed 256×256 cameras. Each view is encoded into the control points
    p1..p6 of a three-segment quadratic Bézier curve (envs/encoder.py); both views together form
    the paper's 24-number shape vector. A tip tracker measures the tip position. The env has no
    task: rewards are 0 and episodes do not terminate (tasks: envs/tasks.py; goal-conditioned
    variant: `TendonRobotGoalEnv`).

    ## Action Space

    `Box(-1, 1, (6,), float32)`: the normalized absolute servo command u. u[2(s-1)] drives the a/c
    cable pair and u[2(s-1)+1] the b/d pair of segment s = 1, 2, 3 (u > 0 pulls cable a, resp. b,
    and releases its opposite). The command is held for one control period (`SimConfig.control_dt_s`,
    0.05 s by default); in the simulator the servos follow it at their speed limit.
    Values outside [-1, 1] are clipped and `info["action_clipped"]` is True; NaN, inf or a shape
    other than (6,) raise `ValueError` before the physics is touched.

    ## Observation Space

    `Dict`:

    - `shape`: Box(-1024, 1280, (24,), float32), px. x_s = vec(S̄), column-major: u of p1..p6
      (view1), u of p1..p6 (view2), then the v's in the same order (u right, v down, origin
      top-left).
    - `tip`: Box(-1, 1, (3,), float32), m. Tip position, world frame, as the tracker measures it
      (with its noise); zeros when there is no tracker (`info["tip_available"]`).
    - `u`: Box(-1, 1, (6,), float32). The command being held (after clipping).
    - `images`: Box(0, 255, (K, 256, 256, 3), uint8). Only with `include_images=True`: the K = 2
      camera images the encoder saw (image mode only).

    `obs_mode="image"` renders and encodes both views; `obs_mode="projected"` projects the
    simulated backbone through the same camera matrices and fits the same curve, without
    rendering. The two modes agree within 1 px mean (tested).

    ## Info

    - `encoder` (always): per view (`"view1"`, `"view2"`). Image mode: `ok` (bool), `reason`
      (str, "" when ok), `occluded` (bool: obstacle pixels touch the robot), `n_robot_pixels`
      (int), `skeleton_length_px` (float), `obstacle_px` ([u, v] px or None),
      `obstacle_radius_px` (px or None), `cut_short` (bool: a valid encoding that reads the robot
      cut short at the obstacle, `encoder.CutShortHold`; never with the default `EncoderConfig`),
      `held` (bool: this view's encoding failed or is cut short, and the observation keeps its
      last good control points). Projected mode: `ok` True, `reason` "", `held` False,
      `projected` True. With `reconstruct_3d=True` also `backbone_3d`: the backbone
      triangulated from both views' curves and the camera matrices (envs/reconstruction.py):
      `points_m` (61, 3) m base to tip, world frame; `sin_angle` (61,), the sine of the epipolar
      crossing angle of each point (below ~0.15 the point is ill-conditioned: the curve runs along
      the epipolar line there).
    - `tip_available` (always): bool, False when the backend has no tip tracker.
    - `action_clipped` (`step`): bool, the action had values outside [-1, 1].
    - `ground_truth` (simulation only, `contracts.GroundTruth`): `backbone_m` (N, 3) m, backbone
      points base to tip; `camera_matrix` view -> (3, 4), [u, v, 1]^T ~ P [x, y, z, 1]^T;
      `tip_m` (3,) m, true tip; `contact` bool, robot touches the obstacle; `min_clearance_m`
      float m (negative: overlap) or None without obstacle; `obstacle_m` (3,) m or None;
      `servo_u` (6,), the servos' present (rate-limited) command.
    - `reward_terms` (`TendonRobotGoalEnv`): `shape`, `tip` (the two reward terms),
      `shape_err_px_mean` (px), `shape_err_px_max` (per view, px), `tip_err_m` (m).
    - `is_success` (`TendonRobotGoalEnv`): bool (see there).

    ## Rewards

    0.0 at every step (the goal env's reward: `TendonRobotGoalEnv`).

    ## Starting State

    `reset` returns the robot to the straight, zero-command pose with no obstacle, reseeds the
    backend's noise from the env's seed and forgets earlier encodings. `options` (others raise
    `ValueError`):

    - `initial_u`: (6,) command, validated like an action, held for `settle_steps` control periods
      (default 30) before the first observation; `obs["u"]` is then this command.
    - `settle_steps`: int, see `initial_u`.
    - `obstacle_m`: (3,) m, world position of the obstacle's centre, placed after settling (None:
      no obstacle). The unobstructed pose is encoded first, so a view the obstacle occludes has
      control points to hold.

    ## Episode End

    `terminated` and `truncated` are always False. The registered ids (envs/__init__.py) truncate
    after `max_episode_steps = 200` control periods (10 s at 0.05 s). `step` and `reset` raise
    `SimulationError` when a MuJoCo warning fires (call `reset` to go on) and `EncodingError` when
    a view cannot be encoded and there is no earlier encoding to hold.

    ## Arguments

    - `backend`: "mujoco" (default), "hardware" (needs `obs_mode="image"`; docs/hardware.md) or a
      `Backend` instance.
    - `obs_mode`: "image" (default) or "projected" (simulator only).
    - `render_mode`: None or "rgb_array": `render()` returns (H, K·W, 3) uint8 ((256, 512, 3) by
      default), both views side by side with the fitted curves (blue, dashed) and the curves of
      `set_reference_curves` (red); None without "rgb_array".
    - `include_images`: add `images` to the observation.
    - `reconstruct_3d`: add `info["encoder"]["backbone_3d"]` (simulator backend only: it needs the
      camera matrices; about 1-2 ms per step).
    - `encoder_config`: `EncoderConfig` of the shape encoder.
    - `**backend_kwargs`: for "mujoco", `SimConfig` fields (`control_dt_s`, `cable_friction`,
      `image_noise_std`, `tip_noise_std_m`, ...) or `sim_config=SimConfig(...)`; for "hardware",
      `make_hardware_backend`'s (`calibration=PATH`, `port`, `rig`).

    ## Version History

    - v0: initial version.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self,
        backend: str | Backend = "mujoco",
        obs_mode: str = "image",
        render_mode: str | None = None,
        include_images: bool = False,
        encoder_config: EncoderConfig = EncoderConfig(),
        reconstruct_3d: bool = False,
        **backend_kwargs,
    ):
        if obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode must be one of {OBS_MODES}, got {obs_mode!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if include_images and obs_mode != "image":
            raise ValueError("include_images=True needs obs_mode='image' (the projected mode renders no images)")
        self.config = EnvConfig(
            obs_mode=obs_mode, include_images=include_images, encoder=encoder_config, reconstruct_3d=reconstruct_3d
        )
        self.obs_mode = obs_mode
        self.render_mode = render_mode
        self.backend = make_backend(backend, obs_mode, **backend_kwargs)
        if obs_mode == "projected" and not is_sim_backend(self.backend):
            raise ValueError("obs_mode='projected' needs a simulator backend (ground truth)")
        self.views = tuple(self.backend.views)
        self.encoder = ShapeEncoder(self.backend.base_pixels(), encoder_config)
        self._cut_short = CutShortHold(encoder_config)
        self._geometry: TwoViewGeometry | None = None
        if reconstruct_3d:
            if not is_sim_backend(self.backend):
                raise ValueError(
                    "reconstruct_3d=True needs the cameras' projection matrices, which only the simulator backend "
                    "has (a hardware calibration carries no camera matrices)"
                )
            cams, base = self.backend.camera_matrices(), self.backend.base_pixels()
            self._geometry = TwoViewGeometry(
                np.stack([cams[v] for v in self.views]), np.stack([base[v] for v in self.views])
            )
        size = self.backend.image_size_px
        obs = {
            "shape": spaces.Box(SHAPE_LOW_PX, SHAPE_HIGH_PX, (SHAPE_DIM,), np.float32),
            "tip": spaces.Box(-TIP_LIMIT_M, TIP_LIMIT_M, (TIP_DIM,), np.float32),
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
        self._last_tip = np.zeros(TIP_DIM)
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
        self._cut_short.reset()

    def _apply_options(self, options: dict) -> None:
        unknown = set(options) - {"obstacle_m", "initial_u", "settle_steps"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; known: obstacle_m, initial_u, settle_steps")
        if options.get("obstacle_m") is not None:
            # Encode the unobstructed pose first, so a view the obstacle occludes has values to hold.
            self._observe()
        settle = options.get("settle_steps", 30)
        if "settle_steps" in options:
            if options.get("initial_u") is None:
                raise ValueError("settle_steps needs initial_u (the command to settle at)")
            if isinstance(settle, bool) or not isinstance(settle, (int, np.integer)) or settle < 0:
                raise ValueError(f"settle_steps must be an integer >= 0, got {settle!r}")
        if options.get("initial_u") is not None:
            u0 = self._validate_action(options["initial_u"])[0]
            for _ in range(int(settle)):
                self.backend.apply(u0)
            self._u = u0
            self._cut_short.reset()  # it moved unobserved: no earlier length to compare with
        if "obstacle_m" in options:
            self.backend.set_obstacle(options["obstacle_m"])
            clearance = self.backend.ground_truth().get("min_clearance_m") if is_sim_backend(self.backend) else None
            if clearance is not None and clearance < 0:
                self.backend.set_obstacle(None)
                raise ValueError(
                    f"obstacle_m={list(options['obstacle_m'])} overlaps the robot at reset (clearance "
                    f"{1e3 * clearance:.1f} mm); place it clear of the body"
                )

    def _validate_action(self, action) -> tuple[np.ndarray, bool]:
        raw = np.asarray(action)
        if raw.dtype.kind not in "iuf":  # bool, complex, strings and objects are not commands
            raise ValueError(
                f"action must be {N_INPUTS} real numbers (int or float), got dtype {raw.dtype}: {action!r}"
            )
        u = raw.astype(np.float64)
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
    def _observe(self) -> tuple[Observation, dict]:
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
                diag["cut_short"] = self._cut_short.hold(view, enc, self._u)
                if enc.ok and not diag["cut_short"]:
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
        self._last_tip = np.asarray(tip) if tip_ok else np.zeros(TIP_DIM)
        shape = bezier.shape_vector([self._last_cp[v] for v in self.views])
        obs = {
            "shape": np.clip(shape, SHAPE_LOW_PX, SHAPE_HIGH_PX).astype(np.float32),
            "tip": np.clip(self._last_tip, -TIP_LIMIT_M, TIP_LIMIT_M).astype(np.float32),
            "u": self._u.astype(np.float32),
        }
        if self.config.include_images:
            imgs = self._last_images if self._last_images is not None else self.backend.capture()
            obs["images"] = np.stack([imgs[v] for v in self.views])
        if self._geometry is not None:
            rec = reconstruct(obs["shape"].astype(np.float64), self._geometry)
            encoder_info["backbone_3d"] = {"points_m": rec.points_m, "sin_angle": rec.sin_angle}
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

        images = self._last_images if self._last_images is not None else self.backend.render_clean()
        return draw_views(images, self._last_cp, self._goal_cp, self.views)

    def close(self):
        self.backend.close()
