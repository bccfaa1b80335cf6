"""The simulated robot: MuJoCo physics, servo model, two cameras, tip tracker and obstacle."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from continuum_bench.envs.gl import ensure_gl_backend, make_renderer

ensure_gl_backend()

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from continuum_bench.assets.generate import ASSET_DIR, CABLE_NAMES, RobotParams, SceneParams  # noqa: E402
from continuum_bench.envs.backend import N_INPUTS, VIEWS, SimulationError  # noqa: E402
from continuum_bench.envs.camera import camera_matrix, project  # noqa: E402

OBSTACLE_PARKED_M = np.array([0.0, 0.0, -10.0])  # far below the scene, out of every view


@dataclass(frozen=True, kw_only=True)
class SimConfig:
    """Run-time settings of the simulated robot. Non-idealities are on by default."""

    control_dt_s: float = 0.05
    scene_path: str = str(ASSET_DIR / "scene.xml")
    cable_friction: bool = True  # tendon dry friction from robot.xml (hysteresis); False zeroes it
    image_noise_std: float = 2.0  # gray levels, Gaussian, per pixel (same on R, G, B)
    tip_noise_std_m: float = 2e-4  # tracker noise per axis (MicronTracker H3-60: ~0.25 mm RMS)
    render: bool = True  # False: no OpenGL context (projected observations only)


class MujocoBackend:
    """Backend protocol implementation on the MJCF in assets/ (see envs/backend.py)."""

    views = VIEWS

    def __init__(self, config: SimConfig = SimConfig(), robot: RobotParams = RobotParams(),
                 scene: SceneParams = SceneParams()):
        self.config = config
        self.robot = robot
        self.image_size_px = scene.image_size_px
        self.control_dt_s = config.control_dt_s
        self.model = mujoco.MjModel.from_xml_path(config.scene_path)
        self.data = mujoco.MjData(self.model)
        ts = self.model.opt.timestep
        self.n_substeps = int(round(config.control_dt_s / ts))
        if self.n_substeps < 1 or abs(self.n_substeps * ts - config.control_dt_s) > 1e-9:
            raise ValueError(
                f"control_dt_s={config.control_dt_s} must be a positive multiple of the physics "
                f"timestep {ts} s"
            )
        if not config.cable_friction:
            self.model.tendon_frictionloss[:] = 0.0
        m = self.model
        self._tip_site = m.site("tip").id
        self._obstacle_body = m.body("obstacle").id
        self._obstacle_mocap = int(m.body_mocapid[self._obstacle_body])
        self._obstacle_geom = m.geom("obstacle_geom").id
        self._link_bodies = np.array(
            [m.body(f"seg{s}_link{k}").id for s in range(1, robot.n_segments + 1)
             for k in range(1, robot.links_per_segment + 1)]
        )
        self._robot_geoms = np.array(
            [g for g in range(m.ngeom) if m.geom_bodyid[g] in set(self._link_bodies.tolist())]
        )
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
        self.reset(None)

    # -- lifecycle -------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        mujoco.mj_resetData(self.model, self.data)
        self.servo_u = np.zeros(N_INPUTS)
        self.data.mocap_pos[self._obstacle_mocap] = OBSTACLE_PARKED_M
        self._obstacle_present = False
        self._broken = False
        self._set_ctrl()
        mujoco.mj_forward(self.model, self.data)
        self._warnings_seen = self._warning_count()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # -- actuation -------------------------------------------------------------------------
    def _set_ctrl(self) -> None:
        disp = self.servo_u[self._cable_servo] * self.robot.max_cable_displacement_m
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
        return {k: v.copy() for k, v in self._cameras.items()}

    # -- obstacle --------------------------------------------------------------------------
    def set_obstacle(self, position_m: np.ndarray | None) -> None:
        if position_m is None:
            self.data.mocap_pos[self._obstacle_mocap] = OBSTACLE_PARKED_M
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
        """(n_links + 1, 3) backbone centre-line points, base to tip (joint centres and tip)."""
        pts = self.data.xpos[self._link_bodies]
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
        return float(min(
            mujoco.mj_geomDistance(self.model, self.data, int(g), self._obstacle_geom, dmax, fromto)
            for g in self._robot_geoms
        ))

    def ground_truth(self) -> dict:
        return {
            "backbone_m": self.backbone_m(),
            "camera_matrix": self.camera_matrices(),
            "tip_m": self.true_tip_m(),
            "contact": self.contact(),
            "min_clearance_m": self.min_clearance_m(),
            "obstacle_m": self.obstacle_position_m(),
            "servo_u": self.servo_u.copy(),
        }
