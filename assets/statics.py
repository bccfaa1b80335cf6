"""Static equilibria of the simulated backbone in MuJoCo: a plain elastic rod or the tendon robot.

`rod_params` turns a rod's material and size into `RobotParams`; `build_model` compiles the chain
from `robot_xml` (the generator of the benchmark's robot.xml: one code path for the robot and the
rod) in a bare world; `solve_static` applies gravity, point wrenches at arc lengths and constant
cable tensions, and integrates with the chain's joint damping until it is at rest.

Loads in MuJoCo:
    gravity       `model.opt.gravity`;
    point wrench  force F (N) at the backbone point at arc length s and couple C (N·m), world frame,
                  as `xfrc_applied` on the link holding s: torque C + (x(s) − com) × F, updated
                  every step (the point moves with the link);
    cable tension T_i (N) through the cable's own actuator, made a pure force source: its
                  length term is removed (bias 0) and ctrl = −T_i / k gives k · ctrl = −T_i along
                  the cable (the servo spring of the robot is not part of the static load case).

At rest means: the largest joint speed below `rest_speed_rad_s` and the tip moved less than
`rest_motion_m` over the last `rest_window_s`; otherwise `StaticsError`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from continuum_bench.assets.generate import option_xml, robot_xml
from continuum_bench.assets.params import CABLE_NAMES, RobotParams


class StaticsError(RuntimeError):
    """The chain did not come to rest (raise the settling time or damping)."""


def rod_params(
    *,
    length_m: float,
    outer_radius_m: float,
    inner_radius_m: float = 0.0,
    youngs_modulus_pa: float,
    poisson_ratio: float,
    density_kg_m3: float,
    links_per_segment: int = RobotParams().links_per_segment,
    n_segments: int = RobotParams().n_segments,
    **overrides,
) -> RobotParams:
    """`RobotParams` of a plain rod (tube if inner_radius_m > 0), for `build_model(plain_rod=True)`.

    `overrides`: other RobotParams fields (e.g. joint_damping_nms_rad, physics_timestep_s).

    Raises:
        ValueError: from RobotParams, naming the bad parameter.
    """
    return RobotParams(
        n_segments=n_segments,
        segment_length_m=length_m / n_segments,
        links_per_segment=links_per_segment,
        disks_per_segment=1,
        rod_diameter_m=2 * outer_radius_m,
        rod_inner_diameter_m=2 * inner_radius_m,
        rod_youngs_modulus_pa=youngs_modulus_pa,
        rod_poisson_ratio=poisson_ratio,
        rod_density_kg_m3=density_kg_m3,
        base_height_m=0.0,
        **overrides,
    )


def build_model(
    params: RobotParams, *, plain_rod: bool, gravity_m_s2: tuple[float, float, float] = (0.0, 0.0, -9.81)
) -> mujoco.MjModel:
    """Compile the robot (or plain rod) of `params`, hanging along −z from its base, in a bare world."""
    scene = f"<mujoco model='statics'>{option_xml(params, gravity_m_s2)}<include file='robot.xml'/></mujoco>"
    return mujoco.MjModel.from_xml_string(scene, {"robot.xml": robot_xml(params, plain_rod=plain_rod).encode()})


@dataclass(frozen=True, kw_only=True)
class PointWrench:
    """Force (N) at the backbone point at `arc_length_m` and a couple (N·m), world frame."""

    arc_length_m: float
    force_n: tuple[float, float, float] = (0.0, 0.0, 0.0)
    moment_nm: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class StaticResult:
    """Equilibrium backbone at the nodes of the chain (arc lengths k·l).

    arc_length_m (n+1,): the nodes 0, l, 2l, ..., L; positions_m (n+1, 3) world; rotations (n+1,
    3, 3): the MuJoCo frame of the link starting there (the tip: the last link's) for joint
    placement "link_start", of the link centred there (0: the base) for "node_centred", columns = body axes, whose
    z points back toward the base (the Cosserat frame [d1 d2 d3] of validation/ is this times
    diag(1, −1, −1)); settle_time_s: simulated time to rest; max_speed_rad_s: largest joint speed
    at the end.
    """

    arc_length_m: np.ndarray
    positions_m: np.ndarray
    rotations: np.ndarray
    settle_time_s: float
    max_speed_rad_s: float


def cable_names(params: RobotParams) -> list[str]:
    """Cable tendon names in the order `solve_static` takes tensions: seg1 a..d, seg2 a..d, ..."""
    return [f"seg{s}_cable_{c}" for s in range(1, params.n_segments + 1) for c in CABLE_NAMES]


def solve_static(
    params: RobotParams,
    *,
    plain_rod: bool,
    gravity_m_s2: tuple[float, float, float] = (0.0, 0.0, -9.81),
    wrenches: tuple[PointWrench, ...] = (),
    cable_tensions_n: np.ndarray | None = None,
    max_time_s: float = 60.0,
    rest_speed_rad_s: float = 1e-5,
    rest_motion_m: float = 1e-8,
    rest_window_s: float = 0.1,
) -> StaticResult:
    """Settle the chain from straight under the loads and return the equilibrium.

    Args:
        params: robot (or `rod_params`) parameters; damping `params.joint_damping_nms_rad`.
        plain_rod: build the plain rod (no cables) instead of the robot.
        gravity_m_s2: world gravity.
        wrenches: point wrenches along the backbone (0 < s ≤ L).
        cable_tensions_n: robot only, (3·n_segments,) tensions ≥ 0 in `cable_names` order (N);
            None = cables slack.
        max_time_s, rest_speed_rad_s, rest_motion_m, rest_window_s: the rest test (module docstring).

    Raises:
        ValueError: a wrench outside the backbone, tensions on a plain rod, wrong shape, negative
            or above the cables' force limit.
        StaticsError: not at rest after max_time_s.
    """
    model = build_model(params, plain_rod=plain_rod, gravity_m_s2=gravity_m_s2)
    data = mujoco.MjData(model)
    n, l_m = params.n_links, params.link_length_m
    links = [
        mujoco.mj_name2id(
            model,
            mujoco.mjtObj.mjOBJ_BODY,
            params.link_body_name(i),
        )
        for i in range(n)
    ]
    tip = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "tip")
    # link index (-1: the base) -> (body id, arc length of its frame origin)
    holder = {i: (links[i], params.link_origin_arc_length_m(i)) for i in range(n)}
    holder[-1] = (mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "base"), 0.0)
    for w in wrenches:
        if not 0 < w.arc_length_m <= params.total_length_m + 1e-12:
            raise ValueError(f"wrench at s = {w.arc_length_m} m is outside (0, {params.total_length_m}] m")
    tension = None
    if cable_tensions_n is not None:
        if plain_rod:
            raise ValueError("a plain rod has no cables; pass cable_tensions_n=None")
        tension = np.asarray(cable_tensions_n, dtype=float)
        if tension.shape != (len(cable_names(params)),) or not np.all(np.isfinite(tension)):
            raise ValueError(f"cable_tensions_n must be {len(cable_names(params))} finite values, got {tension.shape}")
        if np.any(tension < 0) or np.any(tension > params.cable_max_tension_n):
            raise ValueError(f"cable tensions must lie in [0, {params.cable_max_tension_n}] N")
        actuators = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, f"{c}_servo") for c in cable_names(params)]
        # the cable's actuator as a pure force source: force = gain · ctrl without the length term
        model.actuator_biasprm[actuators, :] = 0.0
        data.ctrl[actuators] = -tension / model.actuator_gainprm[actuators, 0]
    dt = model.opt.timestep
    window = max(1, round(rest_window_s / dt))
    mujoco.mj_forward(model, data)
    tip_before = data.site_xpos[tip].copy()
    speed = moved = math.inf
    for step in range(1, math.ceil(max_time_s / dt) + 1):
        data.xfrc_applied[:] = 0.0
        for w in wrenches:
            body, origin_m = holder[params.link_at(w.arc_length_m, plain_rod)]
            point = data.xpos[body] + data.xmat[body].reshape(3, 3) @ np.array([0.0, 0.0, -(w.arc_length_m - origin_m)])
            force = np.asarray(w.force_n, dtype=float)
            data.xfrc_applied[body, :3] += force
            data.xfrc_applied[body, 3:] += np.asarray(w.moment_nm) + np.cross(point - data.xipos[body], force)
        mujoco.mj_step(model, data)
        if step % window == 0:
            moved = np.linalg.norm(data.site_xpos[tip] - tip_before)
            tip_before = data.site_xpos[tip].copy()
            speed = float(np.max(np.abs(data.qvel)))
            if speed < rest_speed_rad_s and moved < rest_motion_m:
                break
    else:
        raise StaticsError(
            f"not at rest after {max_time_s} s (joint speed {speed:.2e} rad/s, tip moved {moved:.2e} m"
            f" in {rest_window_s} s); raise max_time_s or the joint damping"
        )
    mujoco.mj_forward(model, data)
    if params.node_centred:  # link frames at the nodes l, 2l, ..., L
        stations = [holder[-1][0], *links]
    else:  # link frames at the joints 0, l, ..., L - l; the tip at the last link's end
        stations = links
    positions = data.xpos[stations]
    rotations = data.xmat[stations].reshape(-1, 3, 3)
    if not params.node_centred:
        positions = np.vstack([positions, data.site_xpos[tip][None]])
        rotations = np.concatenate([rotations, data.xmat[links[-1]].reshape(1, 3, 3)])
    return StaticResult(
        arc_length_m=np.arange(n + 1) * l_m,
        positions_m=positions,
        rotations=rotations,
        settle_time_s=step * dt,
        max_speed_rad_s=float(np.max(np.abs(data.qvel))),
    )
