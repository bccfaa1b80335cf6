"""The simulated robot: MuJoCo physics, servo model, two cameras, tip tracker and obstacle.

The loaded MJCF is the single source of truth at run time: besides the physics, every robot and
scene constant the backend needs (servo range and speed, cable travel and pretension, chain size,
image size) is read from the model's `<custom><numeric>` elements, which assets/generate.py writes
(see assets/README.md). An MJCF that lacks one is rejected with the element's name. `reset`
returns to the MJCF's `home` keyframe (straight pose, zero command, obstacle parked out of view),
which the same generator writes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from continuum_bench.envs.gl import ensure_gl_backend, make_renderer

ensure_gl_backend()

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from continuum_bench.assets.generate import HOME_KEY
from continuum_bench.assets.params import ASSET_DIR, CABLE_NAMES
from continuum_bench.contracts import N_INPUTS, VIEWS, GroundTruth  # noqa: E402
from continuum_bench.envs.backend import SimulationError  # noqa: E402
from continuum_bench.envs.camera import camera_matrix, project  # noqa: E402
from continuum_bench.envs.perturb import Perturbation, backlash_update, perturb_cameras, perturb_model  # noqa: E402


@dataclass(frozen=True)
class SimState:
    """Opaque snapshot of a MujocoBackend (`save_state` / `restore_state`)."""

    data: mujoco.MjData
    servo_u: np.ndarray
    broken: bool
    out_u: np.ndarray | None = None  # cable-side servo positions (with backlash only)


REGENERATE_COMMAND = "python -m continuum_bench.assets.generate"

# What each `<custom><numeric>` the backend reads means (the unit is part of the name).
NUMERICS = {
    "n_segments": "number of robot segments (count)",
    "links_per_segment": "rigid links per segment (count)",
    "servo_range_deg": "servo horn angle at |u| = 1 (deg)",
    "servo_speed_deg_s": "servo horn speed limit (deg/s)",
    "servo_horn_radius_m": "servo horn radius (m)",
    "max_cable_displacement_m": "cable travel at |u| = 1 (m)",
    "cable_pretension_m": "stretch of every cable at u = 0 (m)",
    "image_size_px": "width = height of every camera image (px)",
}


def model_numeric(model: mujoco.MjModel, name: str, source: str = "the MJCF") -> float:
    """The scalar `<custom><numeric name=name>` of a compiled model.

    Args:
        model: the compiled model.
        name: the numeric's name (unit in the name, e.g. `servo_speed_deg_s`).
        source: the file it came from, for messages.
    Returns:
        its value (Python float, bit-exact from the model).
    Raises:
        ValueError: the element is missing (the message says how to regenerate the assets) or
            does not hold exactly one number.
    """
    i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_NUMERIC, name)
    what = NUMERICS.get(name, "a robot constant")
    if i < 0:
        raise ValueError(
            f"{source} (or a file it includes) has no <custom><numeric name='{name}' .../> element "
            f"({what}); MujocoBackend reads every robot constant from the MJCF. Regenerate "
            f"robot.xml and scene.xml with `{REGENERATE_COMMAND}`, or add the element by hand."
        )
    if model.numeric_size[i] != 1:
        raise ValueError(
            f"{source}: <numeric name='{name}'> ({what}) must hold one number, has {model.numeric_size[i]}"
        )
    return float(model.numeric_data[model.numeric_adr[i]])


def home_key_id(model: mujoco.MjModel, source: str = "the MJCF") -> int:
    """The id of the keyframe named `HOME_KEY` (the reset state: pose, command and parked obstacle).

    Raises:
        ValueError: the model has no such keyframe (the message says how to regenerate the assets).
    """
    key = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, HOME_KEY)
    if key < 0:
        raise ValueError(
            f"{source} has no <keyframe><key name='{HOME_KEY}' .../> (the straight, zero-command pose "
            f"with the obstacle parked out of view); MujocoBackend resets to it. Regenerate robot.xml and "
            f"scene.xml with `{REGENERATE_COMMAND}`."
        )
    return key


def _model_count(model: mujoco.MjModel, name: str, source: str) -> int:
    v = model_numeric(model, name, source)
    if not math.isfinite(v) or v != int(v) or v < 1:
        raise ValueError(f"{source}: <numeric name='{name}'> ({NUMERICS[name]}) must be a positive integer, got {v}")
    return int(v)


@dataclass(frozen=True)
class RobotConstants:
    """Robot constants as the loaded model states them (units in the names).

    All come from `<custom><numeric>` elements of the same name except `disk_radius_m`, which is
    the radius of the spacer-disk geom `seg1_disk1` (what collides).
    """

    n_segments: int
    links_per_segment: int
    servo_range_deg: float
    servo_speed_deg_s: float
    servo_horn_radius_m: float
    max_cable_displacement_m: float
    cable_pretension_m: float
    disk_radius_m: float

    @property
    def n_links(self) -> int:
        return self.n_segments * self.links_per_segment

    @classmethod
    def from_model(cls, model: mujoco.MjModel, source: str = "the MJCF") -> RobotConstants:
        """Read and check the constants.

        Raises:
            ValueError: a numeric is missing or malformed, the segment count does not match the
                N_INPUTS = 6 servo inputs, or the numerics contradict each other.
            KeyError: the model has no geom `seg1_disk1`.
        """
        kw = {
            f.name: (_model_count if f.type == "int" else model_numeric)(model, f.name, source)
            for f in fields(cls)
            if f.name != "disk_radius_m"
        }
        c = cls(**kw, disk_radius_m=float(model.geom("seg1_disk1").size[0]))
        if 2 * c.n_segments != N_INPUTS:
            raise ValueError(
                f"{source}: n_segments = {c.n_segments}, but the backend drives {N_INPUTS} servos (two per segment)"
            )
        if not (c.servo_range_deg > 0 and c.servo_speed_deg_s > 0 and c.cable_pretension_m >= 0):
            raise ValueError(
                f"{source}: need servo_range_deg > 0, servo_speed_deg_s > 0 and cable_pretension_m >= 0, got {c}"
            )
        if not math.isclose(
            c.max_cable_displacement_m, c.servo_horn_radius_m * math.radians(c.servo_range_deg), rel_tol=1e-9
        ):
            raise ValueError(
                f"{source}: max_cable_displacement_m = {c.max_cable_displacement_m} is not "
                "servo_horn_radius_m × servo_range_deg (in rad); regenerate with "
                f"`{REGENERATE_COMMAND}`"
            )
        return c


@dataclass(frozen=True, kw_only=True)
class SimConfig:
    """Run-time settings of the simulated robot. Non-idealities are on by default."""

    control_dt_s: float = 0.05
    scene_path: str = str(ASSET_DIR / "scene.xml")
    cable_friction: bool = True  # tendon dry friction from robot.xml (hysteresis); False zeroes it
    image_noise_std: float = 2.0  # gray levels, Gaussian, per pixel (same on R, G, B)
    tip_noise_std_m: float = 2e-4  # tracker noise per axis (MicronTracker H3-60: ~0.25 mm RMS)
    render: bool = True  # False: no OpenGL context (projected observations only)
    perturbation: Perturbation = Perturbation()  # seeded non-idealities beyond these (envs/perturb.py)

    def __post_init__(self):
        """Raises ValueError naming the field: control_dt_s must be finite and > 0, the noise levels
        finite and >= 0 (0 turns a noise off), the booleans booleans."""
        if not (
            isinstance(self.control_dt_s, (int, float)) and math.isfinite(self.control_dt_s) and self.control_dt_s > 0
        ):
            raise ValueError(f"control_dt_s must be a finite number of seconds > 0, got {self.control_dt_s!r}")
        for name in ("image_noise_std", "tip_noise_std_m"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"{name} must be a finite number >= 0 (0: no noise), got {v!r}")
        for name in ("cable_friction", "render"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")
        if not isinstance(self.perturbation, Perturbation):
            raise ValueError(f"perturbation must be an envs.perturb.Perturbation, got {self.perturbation!r}")


class MujocoBackend:
    """Backend protocol implementation on the MJCF in assets/ (see envs/backend.py).

    Attributes read from the loaded model: `robot` (RobotConstants), `image_size_px` (int, px),
    `n_substeps` (physics steps per control period, from the model's timestep).
    """

    views = VIEWS

    def __init__(self, config: SimConfig = SimConfig()):
        """Load `config.scene_path` and take every constant from it.

        Raises:
            ValueError: the MJCF lacks a required `<custom><numeric>` (the message names it and the
                regeneration command) or holds inconsistent ones, or control_dt_s is not a
                multiple of the model's timestep.
            RenderingUnavailableError: render=True but no offscreen OpenGL context can be made.
        """
        self.config = config
        self.control_dt_s = config.control_dt_s
        self.model = mujoco.MjModel.from_xml_path(config.scene_path)
        self.data = mujoco.MjData(self.model)
        self.robot = robot = RobotConstants.from_model(self.model, config.scene_path)
        self.image_size_px = _model_count(self.model, "image_size_px", config.scene_path)
        ts = self.model.opt.timestep
        self.n_substeps = int(round(config.control_dt_s / ts))
        if self.n_substeps < 1 or abs(self.n_substeps * ts - config.control_dt_s) > 1e-9:
            raise ValueError(
                f"control_dt_s={config.control_dt_s} must be a positive multiple of the physics timestep {ts} s"
            )
        if not config.cable_friction:
            self.model.tendon_frictionloss[:] = 0.0
        perturb_model(self.model, config.perturbation)  # nothing for the nominal robot
        m = self.model
        self._tip_site = m.site("tip").id
        self._obstacle_body = m.body("obstacle").id
        self._obstacle_mocap = int(m.body_mocapid[self._obstacle_body])
        self._home_key = home_key_id(m, config.scene_path)
        # where the absent obstacle waits (out of every view): its position in the home keyframe
        self._obstacle_parked_m = m.key_mpos[self._home_key].reshape(m.nmocap, 3)[self._obstacle_mocap].copy()
        self._obstacle_geom = m.geom("obstacle_geom").id
        self._link_bodies = np.array(
            [
                m.body(f"seg{s}_link{k}").id
                for s in range(1, robot.n_segments + 1)
                for k in range(1, robot.links_per_segment + 1)
            ]
        )
        self._robot_geoms = np.array([g for g in range(m.ngeom) if m.geom_bodyid[g] in set(self._link_bodies.tolist())])
        # A chain with its links centred on the nodes (RobotParams.joint_placement "node_centred")
        # has its tip at the last link's frame origin and the rod's first piece rigid with the base
        # (geom base_stub): its backbone points are the base and the link origins.
        self._base_body = m.body("base").id
        self._nodes_from_base = not np.any(m.site_pos[self._tip_site])
        if self._nodes_from_base and mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "base_stub") >= 0:
            self._robot_geoms = np.append(self._robot_geoms, m.geom("base_stub").id)
        # Actuator k drives cable (segment s, name n); servo j = 2*(s-1) + (0 for a/c, 1 for b/d).
        self._cable_servo = np.zeros(m.nu, dtype=int)
        self._cable_sign = np.zeros(m.nu)
        for s in range(1, robot.n_segments + 1):
            for name in CABLE_NAMES:
                k = m.actuator(f"seg{s}_cable_{name}_servo").id
                self._cable_servo[k] = 2 * (s - 1) + (0 if name in "ac" else 1)
                self._cable_sign[k] = 1.0 if name in "ab" else -1.0  # a/b shorten for u > 0
        self._renderer = make_renderer(m, self.image_size_px, self.image_size_px) if config.render else None
        self._rng = np.random.default_rng()
        mujoco.mj_forward(m, self.data)  # straight pose: cable lengths and camera poses
        self._straight_lengths = self.data.ten_length[m.actuator_trnid[:, 0]].copy()
        self._cameras = {v: camera_matrix(m, self.data, v, self.image_size_px, self.image_size_px) for v in self.views}
        self._base_px = {v: project(P, m.body("base").pos[None, :])[0] for v, P in self._cameras.items()}
        # The cameras as they are: moved by a perturbation the calibration above does not know.
        self._true_cameras, self.camera_errors = self._cameras, None
        if config.perturbation.moves_cameras:
            rng = np.random.default_rng(config.perturbation.seed)
            self.camera_errors = perturb_cameras(m, config.perturbation, self.views, rng)
            mujoco.mj_forward(m, self.data)
            self._true_cameras = {
                v: camera_matrix(m, self.data, v, self.image_size_px, self.image_size_px) for v in self.views
            }
        self._half_play_u = 0.5 * config.perturbation.servo_backlash_deg / robot.servo_range_deg
        self.reset(None)

    # -- lifecycle -------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> None:
        """Return to the `home` keyframe (straight pose, zero command, obstacle parked); reseed the noise."""
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        mujoco.mj_resetDataKeyframe(self.model, self.data, self._home_key)  # the obstacle parked, as in the key
        self.servo_u = np.zeros(N_INPUTS)
        self._out_u = np.zeros(N_INPUTS)
        self._obstacle_present = False
        self._broken = False
        self._set_ctrl()
        mujoco.mj_forward(self.model, self.data)
        self._warnings_seen = self._warning_count()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def save_state(self) -> SimState:
        """A copy of the full simulator state: MuJoCo data, servo positions and health (no noise stream)."""
        data = mujoco.MjData(self.model)
        mujoco.mj_copyData(data, self.model, self.data)
        return SimState(data=data, servo_u=self.servo_u.copy(), broken=self._broken, out_u=self._out_u.copy())

    def restore_state(self, state: SimState, recompute: bool = True) -> None:
        """Return exactly to `state` (from `save_state`; it stays reusable).

        With `recompute` the derived quantities are recomputed (mj_forward), as after any
        change of the state from outside; `False` leaves MuJoCo's data exactly as saved (the next
        `apply` recomputes them anyway), which look-ahead loops use between trial steps.
        """
        mujoco.mj_copyData(self.data, self.model, state.data)
        self.servo_u = state.servo_u.copy()
        self._broken = state.broken
        if state.out_u is not None:
            self._out_u = state.out_u.copy()
        if recompute:
            mujoco.mj_forward(self.model, self.data)

    # -- actuation -------------------------------------------------------------------------
    def _set_ctrl(self) -> None:
        u = self.servo_u
        if self._half_play_u > 0:  # backlash: the cables follow the horns across the play
            self._out_u = u = backlash_update(self._out_u, u, self._half_play_u)
        disp = u[self._cable_servo] * self.robot.max_cable_displacement_m
        self.data.ctrl[:] = self._straight_lengths - self._cable_sign * disp - self.robot.cable_pretension_m

    def _warning_count(self) -> int:
        return int(sum(w.number for w in self.data.warning))

    def apply(self, u: np.ndarray) -> None:
        if self._broken:
            raise SimulationError("the simulation became invalid earlier; call reset() before apply()")
        target = np.asarray(u, dtype=np.float64)
        step_u = self.robot.servo_speed_deg_s / self.robot.servo_range_deg * self.model.opt.timestep
        for _ in range(self.n_substeps):
            self.servo_u += np.clip(target - self.servo_u, -step_u, step_u)
            self._set_ctrl()
            mujoco.mj_step(self.model, self.data)
        count = self._warning_count()
        if count != self._warnings_seen or not np.isfinite(self.data.qpos).all():
            self._broken = True
            names = [mujoco.mjtWarning(i).name for i, w in enumerate(self.data.warning) if w.number]
            raise SimulationError(
                f"MuJoCo warning during the step ({', '.join(names) or 'non-finite state'}); the "
                "physics is invalid and MuJoCo would have reset it silently. Call reset() to go on."
            )

    # -- sensing ---------------------------------------------------------------------------
    def capture(self) -> dict[str, np.ndarray]:
        if self._renderer is None:
            raise RuntimeError("this MujocoBackend was made with render=False; it cannot capture images")
        images = {}
        for view in self.views:
            self._renderer.update_scene(self.data, camera=view)
            img = self._renderer.render()
            if self.config.image_noise_std > 0:
                noise = self._rng.standard_normal(img.shape[:2] + (1,), dtype=np.float32)
                img = np.clip(img + noise * self.config.image_noise_std, 0, 255).astype(np.uint8)
            images[view] = img
        return images

    def render_clean(self) -> dict[str, np.ndarray]:
        """Noise-free images for display (does not consume the noise stream)."""
        if self._renderer is None:
            self._renderer = make_renderer(self.model, self.image_size_px, self.image_size_px)
        out = {}
        for view in self.views:
            self._renderer.update_scene(self.data, camera=view)
            out[view] = self._renderer.render().copy()
        return out

    def true_tip_m(self) -> np.ndarray:
        return self.data.site_xpos[self._tip_site].copy()

    def tip_position_m(self) -> np.ndarray:
        tip = self.true_tip_m()
        if self.config.tip_noise_std_m > 0:
            tip = tip + self._rng.normal(0.0, self.config.tip_noise_std_m, 3)
        return tip

    def base_pixels(self) -> dict[str, np.ndarray]:
        return {k: v.copy() for k, v in self._base_px.items()}

    def camera_matrices(self) -> dict[str, np.ndarray]:
        """The calibration: nominal cameras (a perturbation's camera error is only in `ground_truth`)."""
        return {k: v.copy() for k, v in self._cameras.items()}

    # -- obstacle --------------------------------------------------------------------------
    def set_obstacle(self, position_m: np.ndarray | None) -> None:
        if position_m is None:
            self.data.mocap_pos[self._obstacle_mocap] = self._obstacle_parked_m
            self._obstacle_present = False
        else:
            pos = np.asarray(position_m, dtype=np.float64)
            if pos.shape != (3,) or not np.isfinite(pos).all():
                raise ValueError(f"obstacle position must be 3 finite numbers in metres, got {position_m!r}")
            self.data.mocap_pos[self._obstacle_mocap] = pos
            self._obstacle_present = True
        mujoco.mj_forward(self.model, self.data)

    def obstacle_position_m(self) -> np.ndarray | None:
        return self.data.mocap_pos[self._obstacle_mocap].copy() if self._obstacle_present else None

    @property
    def obstacle_radius_m(self) -> float:
        return float(self.model.geom_size[self._obstacle_geom, 0])

    # -- ground truth ----------------------------------------------------------------------
    def backbone_m(self) -> np.ndarray:
        """(n_links + 1, 3) backbone centre-line points at the nodes, base to tip (the joint centres
        and the tip; for a "node_centred" chain the base and the link centres, the last one the tip)."""
        pts = self.data.xpos[self._link_bodies]
        if self._nodes_from_base:
            return np.concatenate([self.data.xpos[self._base_body][None], pts], axis=0)
        return np.concatenate([pts, self.data.site_xpos[self._tip_site][None]], axis=0)

    def contact(self) -> bool:
        ncon = self.data.ncon
        if ncon == 0:
            return False
        geoms = self.data.contact.geom[:ncon]
        return bool((geoms == self._obstacle_geom).any())

    def min_clearance_m(self) -> float | None:
        """Smallest surface distance between the obstacle and any robot geom (negative: overlap)."""
        if not self._obstacle_present:
            return None
        fromto = np.zeros(6)
        dmax = 1.0
        return float(
            min(
                mujoco.mj_geomDistance(self.model, self.data, int(g), self._obstacle_geom, dmax, fromto)
                for g in self._robot_geoms
            )
        )

    def ground_truth(self) -> GroundTruth:
        return {
            "backbone_m": self.backbone_m(),
            "camera_matrix": {k: v.copy() for k, v in self._true_cameras.items()},
            "tip_m": self.true_tip_m(),
            "contact": self.contact(),
            "min_clearance_m": self.min_clearance_m(),
            "obstacle_m": self.obstacle_position_m(),
            "servo_u": self.servo_u.copy(),
        }
