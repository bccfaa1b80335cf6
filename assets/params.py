"""Single source of truth for the simulated robot's geometry and material (SI units in every name).

`RobotParams` and `SceneParams` are frozen, validated on construction (ValueError naming the
parameter), and derive the quantities the MJCF needs (joint stiffness from beam theory, masses)
in one place. assets/generate.py writes them into robot.xml and scene.xml.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, fields
from pathlib import Path

ASSET_DIR = Path(__file__).resolve().parent

# The four cables of every segment sit at these angles around the backbone (degrees, about the
# backbone axis, 0 = world +x). Cables a/c (0°/180°) form the coupled pair bending about world y,
# b/d (90°/270°) the pair bending about world x.
CABLE_NAMES = ("a", "b", "c", "d")
CABLE_ANGLES_DEG = (0.0, 90.0, 180.0, 270.0)

# Where the backbone chain's joints sit (RobotParams.joint_placement); the nodes are the arc
# lengths 0, l, 2l, ..., L (l = link length), the spacer disks sit at nodes:
#   "link_start"    a joint at the start of every link (arc lengths 0, l, ..., L - l, the first one
#                   at the clamp), each with stiffness E·I/l; a spacer disk on the link ending at
#                   it, so the disk turns with the link proximal of it (the benchmark's chain until
#                   its statics were validated, docs/decisions.md §20);
#   "node_centred"  the benchmark's chain: links centred on the nodes l, 2l, ..., L with a joint
#                   between every two nodes: at the midpoint (the midpoint rule of the rod's
#                   curvature), except next to a node with cable holes (the base, a disk), where
#                   it sits `disk_joint_offset_links` links from that node; each joint has
#                   stiffness E·I over its Voronoi length (half the distance between its
#                   neighbours; at the clamp from 0, at the tip up to L). The part from the base
#                   to the first joint is rigid with the clamp, the last link ends at the tip,
#                   every disk sits at the centre of a link (it turns with the mean of the rod's
#                   tangent around it). A plain rod has no holes: every joint at a midpoint.
JOINT_PLACEMENTS = ("link_start", "node_centred")


@dataclass(frozen=True, kw_only=True)
class RobotParams:
    """Physical parameters of the three-segment tendon-driven robot (see assets/README.md)."""

    n_segments: int = 3
    segment_length_m: float = 0.10
    links_per_segment: int = 8
    disks_per_segment: int = 4  # evenly spaced; the last one sits at the segment's end
    # A torsion joint at every n-th link (stiffness G·J / (n·l)); bending joints at every link.
    torsion_every_n_links: int = 2
    joint_placement: str = "node_centred"  # JOINT_PLACEMENTS; "node_centred" is the benchmark's robot
    # "node_centred" only: distance (links) from a node with cable holes to each joint next to it;
    # 0.5 puts every joint at a midpoint (docs/decisions.md §20: how it was chosen).
    disk_joint_offset_links: float = 0.3625
    base_height_m: float = 0.42  # world z of the backbone's fixed base (robot hangs down, -z)

    # Backbone: superelastic NiTi rod (the elastic element) inside a dark silicone sleeve.
    rod_diameter_m: float = 1.5e-3  # outer diameter
    rod_inner_diameter_m: float = 0.0  # a tube's bore; 0 = solid rod
    rod_youngs_modulus_pa: float = 60e9  # NiTi austenite, ~40-75 GPa
    rod_poisson_ratio: float = 0.33
    rod_density_kg_m3: float = 6450.0
    sleeve_outer_diameter_m: float = 10e-3  # what the cameras see and what collides
    sleeve_inner_diameter_m: float = 9e-3
    sleeve_density_kg_m3: float = 1200.0  # thin braided PET sleeve; its bending stiffness is neglected
    # Internal (material + sleeve + cable friction) damping per joint, N·m·s/rad, chosen so that a
    # command step settles within about two control periods (assets/README.md, Parameters).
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
    def rod_area_m2(self) -> float:
        """Cross-section area of the rod (tube), m²."""
        return math.pi * (self.rod_diameter_m**2 - self.rod_inner_diameter_m**2) / 4.0

    @property
    def rod_line_density_kg_m(self) -> float:
        return self.rod_density_kg_m3 * self.rod_area_m2

    @property
    def rod_area_moment_m4(self) -> float:
        return math.pi * (self.rod_diameter_m**4 - self.rod_inner_diameter_m**4) / 64.0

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
        rod = self.rod_density_kg_m3 * self.rod_area_m2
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

    @property
    def node_centred(self) -> bool:
        return self.joint_placement == "node_centred"

    def hole_nodes(self, plain_rod: bool = False) -> frozenset[int]:
        """Node indices k (arc length k·l) with cable holes: the base and every disk (none on a plain rod)."""
        if plain_rod:
            return frozenset()
        return frozenset({0, *(i + 1 for i in self.disk_link_indices())})

    def joint_arc_lengths_m(self, plain_rod: bool = False) -> list[float]:
        """Arc length (m) of the joints of every link, base to tip (JOINT_PLACEMENTS)."""
        L = self.link_length_m
        if not self.node_centred:
            return [i * L for i in range(self.n_links)]
        holes, c = self.hole_nodes(plain_rod), self.disk_joint_offset_links
        out = []
        for j in range(self.n_links):  # the joint between nodes j and j + 1
            if j in holes and j + 1 not in holes:
                out.append((j + c) * L)
            elif j + 1 in holes and j not in holes:
                out.append((j + 1 - c) * L)
            else:
                out.append((j + 0.5) * L)
        return out

    def joint_voronoi_lengths_m(self, plain_rod: bool = False) -> list[float]:
        """Length of rod (m) each joint stands for: from the midpoint to its proximal neighbour
        (the clamp for the first) to the midpoint to its distal one (the tip for the last)."""
        s = self.joint_arc_lengths_m(plain_rod)
        bounds = [0.0, *((a + b) / 2 for a, b in zip(s[:-1], s[1:])), self.total_length_m]
        return [b - a for a, b in zip(bounds[:-1], bounds[1:])]

    def link_origin_arc_length_m(self, index: int) -> float:
        """Arc length (m) of the body frame origin of link `index`: its joints ("link_start") or
        the node at its centre ("node_centred"; the tip for the last link)."""
        return (index + (1 if self.node_centred else 0)) * self.link_length_m

    def link_at(self, arc_length_m: float, plain_rod: bool = False) -> int:
        """0-based index of the link that holds the backbone point at `arc_length_m` (-1: the part
        rigid with the base, proximal of a "node_centred" chain's first joint)."""
        return min(bisect.bisect_right(self.joint_arc_lengths_m(plain_rod), arc_length_m), self.n_links) - 1

    def link_body_name(self, index: int) -> str:
        """MJCF body name of the link with 0-based chain index `index` (`segS_linkK`)."""
        return f"seg{index // self.links_per_segment + 1}_link{index % self.links_per_segment + 1}"

    def cable_offset_m(self, angle_deg: float) -> tuple[float, float]:
        """(x, y) m of a cable hole at `angle_deg` about the backbone (0 = +x) in the straight pose."""
        return (
            self.cable_radius_m * math.cos(math.radians(angle_deg)),
            self.cable_radius_m * math.sin(math.radians(angle_deg)),
        )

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
        if self.joint_placement not in JOINT_PLACEMENTS:
            raise ValueError(f"joint_placement must be one of {JOINT_PLACEMENTS}, got {self.joint_placement!r}")
        if not 0 < self.disk_joint_offset_links < 1:
            raise ValueError(f"disk_joint_offset_links must lie in (0, 1), got {self.disk_joint_offset_links!r}")
        if self.rod_poisson_ratio >= 0.5:
            raise ValueError(f"rod_poisson_ratio must be < 0.5, got {self.rod_poisson_ratio!r}")
        if self.sleeve_inner_diameter_m >= self.sleeve_outer_diameter_m:
            raise ValueError("sleeve_inner_diameter_m must be smaller than sleeve_outer_diameter_m")
        if self.rod_inner_diameter_m >= self.rod_diameter_m:
            raise ValueError("rod_inner_diameter_m must be smaller than rod_diameter_m")
        if self.links_per_segment % self.disks_per_segment:
            raise ValueError("links_per_segment must be a multiple of disks_per_segment")
        if self.cable_radius_m >= self.disk_radius_m:
            raise ValueError("cable holes must lie inside the disk")


# Float parameters that may be 0 (ideal, undamped, slack); every other float must be > 0.
_MAY_BE_ZERO = frozenset(
    {
        "joint_damping_nms_rad",
        "joint_armature_kgm2",
        "cable_friction_n",
        "cable_pretension_m",
        "base_height_m",
        "rod_inner_diameter_m",
    }
)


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
