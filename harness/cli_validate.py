"""The `validate` subcommands of the CLI (parsers; handlers in harness/commands.py)."""

from __future__ import annotations

from continuum_bench.assets.params import JOINT_PLACEMENTS, RobotParams
from continuum_bench.envs.env import OBS_MODES
from continuum_bench.harness import commands
from continuum_bench.harness.cli_types import COUNT, NON_NEGATIVE

STRICT_HELP = "exit with status 1 when a bar is missed (after writing the results), naming the bars"


def add_validate_parser(sub) -> None:
    """`continuum-bench validate shape|physics`."""
    p = sub.add_parser(
        "validate", help="scientific checks against ground truth", description="Checks against ground truth."
    )
    vsub = p.add_subparsers(dest="target", required=True, metavar="TARGET")
    v = vsub.add_parser(
        "shape",
        help="two-view 3D reconstruction of the backbone vs the simulator's 3D truth",
        description="Does the 24-number shape vector (both views' Bezier control points) determine the 3D "
        "backbone? Triangulates it (epipolar matching, envs/reconstruction.py) over random, planar "
        "(edge-on in one view) and S-shaped poses and compares it with the simulator's backbone: error per "
        "backbone point (mm: mean, percentiles, max), the worst poses, a histogram and the worst pose. Exits 0 "
        "whether or not the bars are met unless --strict.",
    )
    v.add_argument("--poses", type=COUNT, default=200, help="poses, drawn in turn from the 4 families (default 200)")
    v.add_argument("--seed", type=NON_NEGATIVE, default=0)
    v.add_argument(
        "--obs-mode",
        choices=OBS_MODES,
        default="image",
        help="image: the encoder's control points (default); projected: fitted to the projected true backbone",
    )
    v.add_argument("--out", default="results/validate/shape", help="results folder (default results/validate/shape)")
    v.add_argument("--json", action="store_true", help="print the results as JSON instead of the table")
    v.add_argument("--strict", action="store_true", help=STRICT_HELP)
    v.set_defaults(func=commands.cmd_validate_shape)
    v = vsub.add_parser(
        "physics",
        help="the simulated backbone vs Cosserat-rod theory (statics, closed forms, frequency, convergence)",
        description="Validates the physics: the Cosserat-rod reference (validation/cosserat.py) against closed "
        "forms; MuJoCo's first bending frequency of clamped plain rods against Euler-Bernoulli; the default robot "
        "under the cable tensions it works with (one case per random command) and plain steel and TPU rods under "
        "gravity and mid/tip wrenches against the reference; a convergence study over links per segment with the "
        "physics real-time factor of each. Errors in % of the backbone length. Takes about 13 minutes with the "
        "defaults on 2 cores. Exits 0 whether or not the bars are met (the tables and results.json say which) "
        "unless --strict.",
    )
    v.add_argument("--robot-cases", type=COUNT, default=50, help="load cases on the default robot (default 50)")
    v.add_argument("--rod-cases", type=COUNT, default=50, help="load cases on the plain rods (default 50)")
    v.add_argument(
        "--links",
        type=COUNT,
        nargs="+",
        default=[4, 8, 16, 32],
        help="links per segment of the study (default 4 8 16 32)",
    )
    v.add_argument(
        "--study-cases", type=COUNT, default=8, help="robot and rod cases per link count of the study (default 8)"
    )
    v.add_argument("--seed", type=NON_NEGATIVE, default=0)
    v.add_argument(
        "--joint-placement",
        choices=JOINT_PLACEMENTS,
        default=RobotParams().joint_placement,
        help="where the chain's joints sit (assets/params.py JOINT_PLACEMENTS): node_centred, the benchmark's "
        "robot (default: links centred on the nodes, disks at link centres), or link_start (a joint at the start "
        "of every link, the chain before it); the load cases stay those of the benchmark's robot",
    )
    v.add_argument(
        "--disk-joint-offset",
        type=float,
        default=RobotParams().disk_joint_offset_links,
        help="node_centred only: distance of the joints next to a disk from it, in links "
        f"(default {RobotParams().disk_joint_offset_links}; 0.5: every joint at its element's midpoint)",
    )
    v.add_argument(
        "--out", default="results/validate/physics", help="results folder (default results/validate/physics)"
    )
    v.add_argument("--json", action="store_true", help="print the results as JSON instead of the tables")
    v.add_argument("--strict", action="store_true", help=STRICT_HELP)
    v.set_defaults(func=commands.cmd_validate_physics)
