"""Seeded perturbations of the simulated robot (domain randomization), applied to a loaded MjModel.

`Perturbation` holds one magnitude per non-ideality, with its unit in the field's name; its
defaults are the nominal robot, for which nothing here changes the model or the backend's
arithmetic (bit-identical results). `SimConfig.perturbation` carries it into `MujocoBackend`,
which calls:

- `perturb_model(model, p)` before the renderer is made: cable dry friction scaled
  (`cable_friction_scale`), backbone joint stiffness scaled (`stiffness_scale`), obstacle sphere
  radius (`obstacle_radius_mm`), light intensity scaled (`light_scale`: the headlight's ambient
  and diffuse and every light's diffuse and ambient), backdrop reflectance (`backdrop_gray`).
- `perturb_cameras(model, p, rng)` after the nominal camera matrices were taken: each camera is
  moved by `camera_shift_mm` along a random direction and turned by `camera_tilt_deg` about a
  random axis (both uniform on the sphere, drawn from `rng`, one draw per view in view order). The
  backend keeps reporting the nominal calibration (`camera_matrices()`, `base_pixels()`): the
  error is unknown to the controller; only the rendering and the ground truth use the moved
  cameras.
- `backlash_update(out_u, servo_u, half_play_u)` every physics substep when `servo_backlash_deg`
  > 0: the cable side of each servo horn follows the horn only once the horn has crossed the play
  (a dead band of `servo_backlash_deg` horn degrees, centred at reset).

The only randomness is the camera draw, from `np.random.default_rng(Perturbation.seed)`; the
same seed gives the same perturbed robot in every process.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import mujoco
import numpy as np


@dataclass(frozen=True, kw_only=True)
class Perturbation:
    """Magnitudes of the non-idealities beyond `SimConfig`'s noise levels (defaults: nominal).

    Attributes:
        cable_friction_scale: factor on the tendons' dry friction from robot.xml (0: none, 2: double).
        stiffness_scale: factor on every backbone joint's stiffness (bending and torsion; 0.8 = -20 %).
        obstacle_radius_mm: radius of the obstacle sphere in mm (None: the MJCF's).
        light_scale: factor on the light intensity (headlight ambient and diffuse, the lights' diffuse
            and ambient).
        backdrop_gray: reflectance of both backdrops, 0..1 on R, G and B (None: the MJCF's, 0.85).
        camera_shift_mm: displacement of each camera (mm, random direction) unknown to the controller.
        camera_tilt_deg: rotation of each camera (degrees, random axis) unknown to the controller.
        servo_backlash_deg: dead band between each servo horn and its cables, in horn degrees.
        seed: seed of the random camera directions.

    Raises:
        ValueError (in __post_init__): a magnitude that is not a finite number in its range.
    """

    cable_friction_scale: float = 1.0
    stiffness_scale: float = 1.0
    obstacle_radius_mm: float | None = None
    light_scale: float = 1.0
    backdrop_gray: float | None = None
    camera_shift_mm: float = 0.0
    camera_tilt_deg: float = 0.0
    servo_backlash_deg: float = 0.0
    seed: int = 0

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "seed":
                if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                    raise ValueError(f"perturbation seed must be an integer >= 0, got {v!r}")
                continue
            if v is None and f.name in ("obstacle_radius_mm", "backdrop_gray"):
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"{f.name} must be a finite number >= 0, got {v!r}")
        if self.stiffness_scale <= 0:
            raise ValueError(f"stiffness_scale must be > 0 (a robot without stiffness), got {self.stiffness_scale}")
        if self.obstacle_radius_mm is not None and not 1.0 <= self.obstacle_radius_mm <= 100.0:
            raise ValueError(f"obstacle_radius_mm must be in [1, 100] mm, got {self.obstacle_radius_mm}")
        if self.backdrop_gray is not None and self.backdrop_gray > 1:
            raise ValueError(f"backdrop_gray is a reflectance in [0, 1], got {self.backdrop_gray}")
        if self.camera_tilt_deg > 45:
            raise ValueError(f"camera_tilt_deg must be <= 45 degrees, got {self.camera_tilt_deg}")

    @property
    def is_nominal(self) -> bool:
        """True when every magnitude is its default (the seed aside)."""
        return all(getattr(self, f.name) == f.default for f in fields(self) if f.name != "seed")

    @property
    def moves_cameras(self) -> bool:
        return self.camera_shift_mm > 0 or self.camera_tilt_deg > 0


def perturb_model(model: mujoco.MjModel, p: Perturbation) -> None:
    """Apply the deterministic perturbations to `model` in place (nothing for nominal values)."""
    if p.cable_friction_scale != 1.0:
        model.tendon_frictionloss[:] *= p.cable_friction_scale
    if p.stiffness_scale != 1.0:
        model.jnt_stiffness[:] *= p.stiffness_scale
    if p.obstacle_radius_mm is not None:
        g = model.geom("obstacle_geom").id
        r = 1e-3 * p.obstacle_radius_mm
        model.geom_size[g, 0] = r
        model.geom_rbound[g] = r
        model.geom_aabb[g, 3:] = r
    if p.light_scale != 1.0:
        s = p.light_scale
        model.vis.headlight.ambient[:] = np.clip(np.asarray(model.vis.headlight.ambient) * s, 0.0, 1.0)
        model.vis.headlight.diffuse[:] = np.clip(np.asarray(model.vis.headlight.diffuse) * s, 0.0, 1.0)
        model.light_diffuse[:] = np.clip(model.light_diffuse * s, 0.0, 1.0)
        model.light_ambient[:] = np.clip(model.light_ambient * s, 0.0, 1.0)
    if p.backdrop_gray is not None:
        model.mat_rgba[model.material("backdrop").id, :3] = p.backdrop_gray


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.standard_normal(3)
    return v / np.linalg.norm(v)


def perturb_cameras(model: mujoco.MjModel, p: Perturbation, views, rng: np.random.Generator) -> dict[str, dict]:
    """Move and turn each camera of `views` in place (world-fixed cameras); return what was drawn.

    Returns:
        view -> {"shift_m": (3,) world displacement, "axis": (3,) unit rotation axis, "tilt_deg"}.
    """
    out = {}
    for view in views:
        cam = model.camera(view).id
        shift = 1e-3 * p.camera_shift_mm * _unit(rng)
        axis = _unit(rng)
        dq = np.zeros(4)
        mujoco.mju_axisAngle2Quat(dq, axis, math.radians(p.camera_tilt_deg))
        q = np.zeros(4)
        mujoco.mju_mulQuat(q, dq, model.cam_quat[cam].copy())  # turned in the world frame
        model.cam_quat[cam] = q
        model.cam_pos[cam] += shift
        out[view] = {"shift_m": shift, "axis": axis, "tilt_deg": p.camera_tilt_deg}
    return out


def backlash_update(out_u: np.ndarray, servo_u: np.ndarray, half_play_u: float) -> np.ndarray:
    """The cable-side positions after the horns moved to `servo_u` (normalized command units).

    Each output stays where it is while its horn is within `half_play_u` of it, and is dragged
    along at that distance otherwise.
    """
    return np.clip(out_u, servo_u - half_play_u, servo_u + half_play_u)
