"""Single source of truth for the simulated robot's geometry and material, and the MJCF writer.

`RobotParams` holds every physical parameter (SI units, names carry the unit). `robot_xml()` and
`scene_xml()` turn it into the MJCF files committed next to this module (`robot.xml`, `scene.xml`),
which are what the env loads and what a user opens in the MuJoCo viewer. Regenerate them with

    python -m continuum_bench.assets.generate

and a test checks that the committed XML equals what this module writes, so the two cannot drift.
Derived quantities (joint stiffness from beam theory, masses) are computed here, in one place.

At run time the loaded MJCF is the only source: the constants the backend needs beyond the
physics (servo range and speed, cable travel and pretension, chain size, image size) are written
into it as `<custom><numeric>` elements (`robot_numerics`, `scene_numerics`), and scene.xml holds
a `home` keyframe for the straight, zero-command pose.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, fields
from pathlib import Path

ASSET_DIR = Path(__file__).resolve().parent

# The four cables of every segment sit at these angles around the backbone (degrees, about the
# backbone axis, 0 = world +x). Cables a/c (0°/180°) form the coupled pair bending about world y,
# b/d (90°/270°) the pair bending about world x.
CABLE_NAMES = ("a", "b", "c", "d")
CABLE_ANGLES_DEG = (0.0, 90.0, 180.0, 270.0)


@dataclass(frozen=True, kw_only=True)
class RobotParams:
    """Physical parameters of the three-segment tendon-driven robot (see assets/README.md)."""

    n_segments: int = 3
    segment_length_m: float = 0.10
    links_per_segment: int = 8
    disks_per_segment: int = 4  # evenly spaced; the last one sits at the segment's end
    # A torsion joint at every n-th link (stiffness G·J / (n·l)); bending joints at every link.
    torsion_every_n_links: int = 2
    base_height_m: float = 0.42  # world z of the backbone's fixed base (robot hangs down, -z)

    # Backbone: superelastic NiTi rod (the elastic element) inside a dark silicone sleeve.
    rod_diameter_m: float = 1.5e-3
    rod_youngs_modulus_pa: float = 60e9  # NiTi austenite, ~40-75 GPa
    rod_poisson_ratio: float = 0.33
    rod_density_kg_m3: float = 6450.0
    sleeve_outer_diameter_m: float = 10e-3  # what the cameras see and what collides
    sleeve_inner_diameter_m: float = 9e-3
    sleeve_density_kg_m3: float = 1200.0  # thin braided PET sleeve; its bending stiffness is neglected
    # Internal (material + sleeve + cable friction) damping per joint, N·m·s/rad. Chosen so that a
    # command step settles within about two control periods instead of ringing at ~10 Hz: the
    # one-period response the self-models learn is then a function of (shape, command), not of
    # hidden velocities (measured: residual after 2 periods 4 % of the step, 37 % at 0.004).
    joint_damping_nms_rad: float = 0.04
    # Rotor-like inertia added to every backbone joint (kg·m²) so the 2.5 ms explicit spring
    # integration is stable; small against the chain's own inertia about the base.
    joint_armature_kgm2: float = 5e-5

    # Spacer disks (PLA) with four cable holes.
    disk_radius_m: float = 9e-3
    disk_thickness_m: float = 2e-3
    disk_mass_kg: float = 0.8e-3
    cable_radius_m: float = 7e-3  # cable-hole offset from the backbone axis

    # Cables (braided Dyneema) + servo horn compliance lumped into one tension-only spring.
    cable_stiffness_n_m: float = 20000.0
    cable_max_tension_n: float = 60.0
    cable_friction_n: float = 0.25  # dry friction along each cable path (tendon frictionloss)
    cable_pretension_m: float = 0.5e-3  # stretch of every cable in the straight, zero-input pose

    # Servos: one per coupled cable pair (6), position controlled, speed limited (MG996R-class).
    servo_horn_radius_m: float = 10e-3
    servo_range_deg: float = 60.0  # input u = ±1 turns the horn by ±servo_range_deg
    servo_speed_deg_s: float = 350.0  # about 0.17 s / 60° at 4.8 V

    physics_timestep_s: float = 2.5e-3

    def __post_init__(self) -> None:
        self.validate()

    # ---- derived quantities -------------------------------------------------------------
    @property
    def n_links(self) -> int:
        return self.n_segments * self.links_per_segment

    @property
    def link_length_m(self) -> float:
        return self.segment_length_m / self.links_per_segment

    @property
    def total_length_m(self) -> float:
        return self.n_segments * self.segment_length_m

    @property
    def rod_area_moment_m4(self) -> float:
        return math.pi * self.rod_diameter_m**4 / 64.0

    @property
    def bending_stiffness_nm2(self) -> float:
        """E·I of the rod, N·m²."""
        return self.rod_youngs_modulus_pa * self.rod_area_moment_m4

    @property
    def torsional_stiffness_nm2(self) -> float:
        """G·J of the rod, N·m² (J = 2I for a round rod, G = E / 2(1+ν))."""
        shear_modulus = self.rod_youngs_modulus_pa / (2.0 * (1.0 + self.rod_poisson_ratio))
        return shear_modulus * 2.0 * self.rod_area_moment_m4

    @property
    def joint_bending_stiffness_nm_rad(self) -> float:
        """Discrete-rod joint stiffness E·I / l for a joint every link length l."""
        return self.bending_stiffness_nm2 / self.link_length_m

    @property
    def joint_torsion_stiffness_nm_rad(self) -> float:
        return self.torsional_stiffness_nm2 / (self.torsion_every_n_links * self.link_length_m)

    @property
    def link_mass_kg(self) -> float:
        """Rod plus sleeve mass of one link (disks are separate geoms with their own mass)."""
        rod = self.rod_density_kg_m3 * math.pi * (self.rod_diameter_m / 2) ** 2
        sleeve = (
            self.sleeve_density_kg_m3
            * math.pi
            * ((self.sleeve_outer_diameter_m / 2) ** 2 - (self.sleeve_inner_diameter_m / 2) ** 2)
        )
        return (rod + sleeve) * self.link_length_m

    @property
    def max_cable_displacement_m(self) -> float:
        return self.servo_horn_radius_m * math.radians(self.servo_range_deg)

    @property
    def max_cable_speed_m_s(self) -> float:
        return self.servo_horn_radius_m * math.radians(self.servo_speed_deg_s)

    def disk_link_indices(self) -> list[int]:
        """0-based link indices whose distal end carries a spacer disk."""
        step = self.links_per_segment // self.disks_per_segment
        out = []
        for seg in range(self.n_segments):
            for k in range(1, self.disks_per_segment + 1):
                out.append(seg * self.links_per_segment + k * step - 1)
        return out

    def validate(self) -> None:
        """Check the parameters; called on construction.

        Raises:
            ValueError: naming the first parameter that is not a positive integer count, not a
                finite float of the right sign, or inconsistent with another one.
        """
        for f in fields(self):
            v, zero_ok = getattr(self, f.name), f.name in _MAY_BE_ZERO
            if f.type == "int" and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
                raise ValueError(f"{f.name} must be a positive integer, got {v!r}")
            if f.type == "float" and (
                isinstance(v, bool)
                or not isinstance(v, (int, float))
                or not math.isfinite(v)
                or v < 0
                or (v == 0 and not zero_ok)
            ):
                raise ValueError(f"{f.name} must be a finite number {'>= 0' if zero_ok else '> 0'}, got {v!r}")
        if self.rod_poisson_ratio >= 0.5:
            raise ValueError(f"rod_poisson_ratio must be < 0.5, got {self.rod_poisson_ratio!r}")
        if self.sleeve_inner_diameter_m >= self.sleeve_outer_diameter_m:
            raise ValueError("sleeve_inner_diameter_m must be smaller than sleeve_outer_diameter_m")
        if self.links_per_segment < 8:
            raise ValueError("links_per_segment must be at least 8")
        if self.links_per_segment % self.disks_per_segment:
            raise ValueError("links_per_segment must be a multiple of disks_per_segment")
        if self.cable_radius_m >= self.disk_radius_m:
            raise ValueError("cable holes must lie inside the disk")


# Float parameters that may be 0 (ideal, undamped, slack); every other float must be > 0.
_MAY_BE_ZERO = frozenset(
    {"joint_damping_nms_rad", "joint_armature_kgm2", "cable_friction_n", "cable_pretension_m", "base_height_m"}
)


def _f(x: float) -> str:
    return f"{x:.6g}"


def _exact(x: float) -> str:
    """Shortest text that parses back to the same float64 (MuJoCo reads numerics as double)."""
    return repr(float(x)) if isinstance(x, float) else str(x)


def robot_numerics(p: RobotParams) -> dict[str, float]:
    """Constants written into robot.xml as `<custom><numeric>`, read back by the backend.

    Returns name → value; the unit is part of the name (counts have none)."""
    return {
        "n_segments": p.n_segments,
        "links_per_segment": p.links_per_segment,
        "servo_range_deg": p.servo_range_deg,  # u = ±1 turns the horn by ±servo_range_deg
        "servo_speed_deg_s": p.servo_speed_deg_s,  # horn speed limit
        "servo_horn_radius_m": p.servo_horn_radius_m,
        "max_cable_displacement_m": p.max_cable_displacement_m,  # horn radius × range in rad
        "cable_pretension_m": p.cable_pretension_m,  # cable stretch at u = 0
    }


def _custom(numerics: dict[str, float]) -> list[str]:
    rows = [f"    <numeric name='{k}' data='{_exact(v)}'/>" for k, v in numerics.items()]
    return ["  <custom>", *rows, "  </custom>"]


def robot_xml(p: RobotParams = RobotParams()) -> str:
    """MJCF of the robot alone (a <mujoco> fragment meant to be included by scene.xml)."""
    p.validate()
    L = p.link_length_m
    r_sleeve = p.sleeve_outer_diameter_m / 2
    disk_links = set(p.disk_link_indices())
    lines: list[str] = []
    add = lines.append
    add("<mujoco model='continuum_robot'>")
    add("  <!-- Generated by continuum_bench/assets/generate.py from RobotParams. Do not edit. -->")
    lines.extend(_custom(robot_numerics(p)))
    add("  <default>")
    add("    <default class='backbone'>")
    add(
        f"      <joint type='hinge' stiffness='{_f(p.joint_bending_stiffness_nm_rad)}'"
        f" damping='{_f(p.joint_damping_nms_rad)}' armature='{_f(p.joint_armature_kgm2)}'/>"
    )
    add("      <default class='torsion'>")
    add(f"        <joint axis='0 0 1' stiffness='{_f(p.joint_torsion_stiffness_nm_rad)}'/>")
    add("      </default>")
    add(
        f"      <geom type='capsule' size='{_f(r_sleeve)}' fromto='0 0 0 0 0 {_f(-L)}'"
        f" mass='{_f(p.link_mass_kg)}' material='robot' contype='1' conaffinity='0' group='0'/>"
    )
    add("      <site type='sphere' size='0.001' group='4'/>")
    add("    </default>")
    add("    <default class='disk'>")
    add(
        f"      <geom type='cylinder' size='{_f(p.disk_radius_m)} {_f(p.disk_thickness_m / 2)}'"
        f" mass='{_f(p.disk_mass_kg)}' material='robot' contype='1' conaffinity='0'/>"
    )
    add("    </default>")
    add("    <default class='cable'>")
    add(f"      <tendon frictionloss='{_f(p.cable_friction_n)}' width='0.0006' rgba='0.9 0.9 0.2 1' group='4'/>")
    add(
        f"      <general dyntype='none' gaintype='fixed' biastype='affine'"
        f" gainprm='{_f(p.cable_stiffness_n_m)}' biasprm='0 {_f(-p.cable_stiffness_n_m)} 0'"
        f" forcelimited='true' forcerange='{_f(-p.cable_max_tension_n)} 0' ctrllimited='false'/>"
    )
    add("    </default>")
    add("  </default>")
    add("  <asset>")
    add("    <material name='robot' rgba='0.09 0.09 0.10 1' specular='0.05' shininess='0.1'/>")
    add("    <material name='mount' rgba='0.78 0.78 0.80 1' specular='0.1'/>")
    add("  </asset>")
    add("  <worldbody>")
    z0 = p.base_height_m
    add(f"    <body name='base' pos='0 0 {_f(z0)}'>")
    add(
        "      <geom name='base_mount' type='cylinder' size='0.022 0.012' pos='0 0 0.012'"
        " material='mount' contype='0' conaffinity='0'/>"
    )
    add("      <site name='base_center' class='backbone' pos='0 0 0'/>")
    for name, ang in zip(CABLE_NAMES, CABLE_ANGLES_DEG):
        for seg in range(p.n_segments):
            x = p.cable_radius_m * math.cos(math.radians(ang))
            y = p.cable_radius_m * math.sin(math.radians(ang))
            add(f"      <site name='base_seg{seg + 1}_{name}' class='backbone' pos='{_f(x)} {_f(y)} 0'/>")
    indent = "      "
    for i in range(p.n_links):
        seg = i // p.links_per_segment + 1
        k = i % p.links_per_segment + 1
        pos = "0 0 0" if i == 0 else f"0 0 {_f(-L)}"
        add(f"{indent}<body name='seg{seg}_link{k}' pos='{pos}' childclass='backbone'>")
        add(f"{indent}  <joint name='seg{seg}_link{k}_bx' axis='1 0 0'/>")
        add(f"{indent}  <joint name='seg{seg}_link{k}_by' axis='0 1 0'/>")
        if i % p.torsion_every_n_links == 0:
            add(f"{indent}  <joint name='seg{seg}_link{k}_tz' class='torsion'/>")
        add(f"{indent}  <geom name='seg{seg}_link{k}_geom'/>")
        if i in disk_links:
            d = (k * p.disks_per_segment) // p.links_per_segment
            add(f"{indent}  <geom name='seg{seg}_disk{d}' class='disk' pos='0 0 {_f(-L)}'/>")
            for name, ang in zip(CABLE_NAMES, CABLE_ANGLES_DEG):
                x = p.cable_radius_m * math.cos(math.radians(ang))
                y = p.cable_radius_m * math.sin(math.radians(ang))
                add(f"{indent}  <site name='seg{seg}_disk{d}_{name}' pos='{_f(x)} {_f(y)} {_f(-L)}'/>")
        if i == p.n_links - 1:
            add(f"{indent}  <site name='tip' pos='0 0 {_f(-L)}'/>")
        indent += "  "
    for _ in range(p.n_links):
        indent = indent[:-2]
        add(f"{indent}</body>")
    add("    </body>")
    add("  </worldbody>")
    # Tendons: every cable of segment s runs from the base through all disks up to s's last disk.
    add("  <tendon>")
    for seg in range(1, p.n_segments + 1):
        for name in CABLE_NAMES:
            add(f"    <spatial name='seg{seg}_cable_{name}' class='cable'>")
            add(f"      <site site='base_seg{seg}_{name}'/>")
            for s in range(1, seg + 1):
                for d in range(1, p.disks_per_segment + 1):
                    add(f"      <site site='seg{s}_disk{d}_{name}'/>")
            add("    </spatial>")
    add("  </tendon>")
    # One tension-only spring actuator per cable; ctrl is the cable's rest length (m), set by the
    # backend from the servo angles (coupled pairs a/c and b/d share one servo).
    add("  <actuator>")
    for seg in range(1, p.n_segments + 1):
        for name in CABLE_NAMES:
            add(f"    <general name='seg{seg}_cable_{name}_servo' class='cable' tendon='seg{seg}_cable_{name}'/>")
    add("  </actuator>")
    add("</mujoco>")
    return "\n".join(lines) + "\n"


@dataclass(frozen=True, kw_only=True)
class SceneParams:
    """Cameras, backdrop and obstacle of the benchmark scene."""

    image_size_px: int = 256
    camera_distance_m: float = 1.0  # from the workspace centre
    camera_fovy_deg: float = 40.0
    workspace_center_m: tuple[float, float, float] = (0.0, 0.0, 0.25)
    obstacle_radius_m: float = 0.015

    def __post_init__(self) -> None:
        """Raises ValueError naming the first invalid parameter."""
        if isinstance(self.image_size_px, bool) or not isinstance(self.image_size_px, int) or self.image_size_px < 1:
            raise ValueError(f"image_size_px must be a positive integer, got {self.image_size_px!r}")
        for name in ("camera_distance_m", "camera_fovy_deg", "obstacle_radius_m"):
            if not 0 < getattr(self, name) < math.inf:
                raise ValueError(f"{name} must be a finite number > 0, got {getattr(self, name)!r}")


def scene_numerics(s: SceneParams) -> dict[str, float]:
    """Constants written into scene.xml as `<custom><numeric>` (name → value, unit in the name)."""
    return {"image_size_px": s.image_size_px}  # width = height of every camera image


OBSTACLE_PARKED = "0 0 -10"  # mocap position of the absent obstacle (m): below the scene, out of view


def home_keyframe(p: RobotParams, scene_without_key: str) -> list[str]:
    """`<keyframe>` lines with key `home`, the straight zero-command pose the backend resets to.

    qpos all zero, mpos parks the obstacle, ctrl (m, one per cable actuator) is what the backend sets
    at u = 0: straight-pose cable length (from compiling `scene_without_key` in MuJoCo) − pretension.
    """
    import mujoco

    model = mujoco.MjModel.from_xml_string(scene_without_key, {"robot.xml": robot_xml(p).encode()})
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    ctrl = data.ten_length[model.actuator_trnid[:, 0]] - p.cable_pretension_m
    return [
        "  <keyframe>",
        "    <!-- home: straight pose at zero command (qpos 0; ctrl = straight cable length - pretension, m). -->",
        f"    <key name='home' qpos='{' '.join(['0'] * model.nq)}' mpos='{OBSTACLE_PARKED}'",
        f"         ctrl='{' '.join(_exact(float(c)) for c in ctrl)}'/>",
        "  </keyframe>",
    ]


def scene_xml(p: RobotParams = RobotParams(), s: SceneParams = SceneParams()) -> str:
    """MJCF of the benchmark scene (includes robot.xml), with its numerics and the home keyframe."""
    cx, cy, cz = s.workspace_center_m
    D = s.camera_distance_m
    custom = "\n".join(_custom(scene_numerics(s)))
    text = f"""<mujoco model='continuum_bench_scene'>
  <!-- Generated by continuum_bench/assets/generate.py. Do not edit. -->
  <compiler angle='radian'/>
  <option timestep='{_f(p.physics_timestep_s)}' integrator='implicitfast' solver='PGS' gravity='0 0 -9.81'/>
  <visual>
    <global offwidth='{s.image_size_px * 2}' offheight='{s.image_size_px}'/>
    <quality shadowsize='0' offsamples='0' numslices='12' numstacks='6' numquads='1'/>
    <headlight ambient='0.35 0.35 0.35' diffuse='0.5 0.5 0.5' specular='0 0 0'/>
    <rgba haze='1 1 1 1'/>
  </visual>
{custom}
  <include file='robot.xml'/>
  <asset>
    <material name='backdrop' rgba='0.85 0.85 0.85 1' emission='0.6' specular='0'/>
    <material name='obstacle' rgba='0.85 0.08 0.08 1' emission='0.5' specular='0'/>
  </asset>
  <worldbody>
    <light name='key' directional='true' pos='0 0 2' dir='0 0.3 -1' diffuse='0.4 0.4 0.4'
           castshadow='false'/>
    <!-- view1 looks along +y (sees the x-z plane); view2 looks along -x (sees the y-z plane). -->
    <camera name='view1' pos='{_f(cx)} {_f(cy - D)} {_f(cz)}' xyaxes='1 0 0 0 0 1'
            fovy='{_f(s.camera_fovy_deg)}'/>
    <camera name='view2' pos='{_f(cx + D)} {_f(cy)} {_f(cz)}' xyaxes='0 1 0 0 0 1'
            fovy='{_f(s.camera_fovy_deg)}'/>
    <geom name='backdrop1' type='box' size='1.5 0.01 1.5' pos='{_f(cx)} {_f(cy + 0.6)} {_f(cz)}'
          material='backdrop' contype='0' conaffinity='0'/>
    <geom name='backdrop2' type='box' size='0.01 1.5 1.5' pos='{_f(cx - 0.6)} {_f(cy)} {_f(cz)}'
          material='backdrop' contype='0' conaffinity='0'/>
    <body name='obstacle' mocap='true' pos='{OBSTACLE_PARKED}'>
      <geom name='obstacle_geom' type='sphere' size='{_f(s.obstacle_radius_m)}'
            material='obstacle' contype='0' conaffinity='1'/>
    </body>
  </worldbody>
</mujoco>
"""
    end = text.rindex("</mujoco>")
    return text[:end] + "\n".join(home_keyframe(p, text)) + "\n" + text[end:]


def write_assets(out_dir: Path = ASSET_DIR) -> list[Path]:
    """Write robot.xml and scene.xml from the default parameters into out_dir; returns their paths."""
    paths = [out_dir / "robot.xml", out_dir / "scene.xml"]
    paths[0].write_text(robot_xml())
    paths[1].write_text(scene_xml())
    return paths


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Regenerate robot.xml and scene.xml from RobotParams.")
    parser.add_argument("--out", type=Path, default=ASSET_DIR, help="output folder")
    args = parser.parse_args(argv)
    for path in write_assets(args.out):
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
