"""The chain's joint placement option (RobotParams.joint_placement)."""

from __future__ import annotations

import numpy as np
import pytest

from continuum_bench.assets.generate import robot_xml, write_assets
from continuum_bench.assets.params import ASSET_DIR, RobotParams
from continuum_bench.assets.statics import PointWrench, rod_params, solve_static
from continuum_bench.harness.validate_physics import RODS, hanging_rod
from continuum_bench.validation.cosserat import PointLoad, solve_statics

NODE_CENTRED = {"joint_placement": "node_centred"}
LINK_START = {"joint_placement": "link_start"}  # the chain before node_centred, an option


def test_the_benchmark_robot_is_node_centred_and_its_assets_are_what_the_generator_writes():
    assert RobotParams().joint_placement == "node_centred"
    assert robot_xml() == (ASSET_DIR / "robot.xml").read_text()


def test_node_centred_joints_sit_between_the_nodes_with_voronoi_stiffness():
    p = RobotParams(**NODE_CENTRED)
    L, c = p.link_length_m, p.disk_joint_offset_links
    s = np.array(p.joint_arc_lengths_m()) / L
    # disks every second node: each joint sits c links from the node with holes next to it
    assert s[:4] == pytest.approx([c, 2 - c, 2 + c, 4 - c])
    assert np.array(p.joint_voronoi_lengths_m()) == pytest.approx(np.full(p.n_links, L))
    assert np.array(p.joint_arc_lengths_m(plain_rod=True)) / L == pytest.approx(np.arange(p.n_links) + 0.5)
    assert [p.link_at(x * L) for x in (0.1, c + 0.01, 1.0, 2.0, 3.0 * p.n_links)] == [-1, 0, 0, 1, p.n_links - 1]
    with pytest.raises(ValueError, match="joint_placement"):
        RobotParams(joint_placement="somewhere")
    with pytest.raises(ValueError, match="disk_joint_offset_links"):
        RobotParams(**NODE_CENTRED, disk_joint_offset_links=1.0)


def _plain_rod_tip_error(chain: dict) -> float:
    """Tip error (m) of the TPU rod at 8 links per segment, gravity sideways, a tip force and a mid couple."""
    p = rod_params(**RODS["tpu"], **chain)
    gravity = (9.81, 0.0, 0.0)
    wrenches = (
        PointWrench(arc_length_m=0.2, moment_nm=(0.0, 0.0, 0.002)),
        PointWrench(arc_length_m=0.4, force_n=(0.0, 0.02, 0.0)),
    )
    sim = solve_static(p, plain_rod=True, gravity_m_s2=gravity, wrenches=wrenches)
    loads = tuple(PointLoad(arc_length_m=w.arc_length_m, force_n=w.force_n, moment_nm=w.moment_nm) for w in wrenches)
    ref = solve_statics(hanging_rod(p, p.rod_line_density_kg_m), gravity_m_s2=gravity, loads=loads)
    assert np.linalg.norm(ref.positions_m[-1] - [0.0, 0.0, -0.4]) > 0.05  # a large deflection (21 % of L)
    return float(np.linalg.norm(sim.positions_m[-1] - ref.position_at(sim.arc_length_m[-1:])[0]))


def test_a_node_centred_plain_rod_matches_the_reference_better_than_the_link_start_one():
    old, new = _plain_rod_tip_error(LINK_START), _plain_rod_tip_error(NODE_CENTRED)
    assert new < 0.1 * old and new < 0.002 * 0.4  # measured: 1.71 % and 0.022 % of L


@pytest.mark.parametrize("chain", [NODE_CENTRED, LINK_START], ids=["node_centred", "link_start"])
def test_the_env_runs_either_chain_and_its_backbone_spans_base_to_tip(tmp_path, chain):
    from continuum_bench.envs.mujoco_backend import MujocoBackend, SimConfig

    write_assets(tmp_path, RobotParams(**chain))
    backend = MujocoBackend(SimConfig(scene_path=str(tmp_path / "scene.xml"), render=False))
    backend.reset()
    backbone = backend.backbone_m()
    assert backbone.shape == (RobotParams().n_links + 1, 3)
    assert backbone[0] == pytest.approx([0.0, 0.0, RobotParams().base_height_m])
    assert backbone[-1] == pytest.approx(backend.true_tip_m())
    assert np.diff(backbone[:, 2]) == pytest.approx(np.full(RobotParams().n_links, -RobotParams().link_length_m))
    stub = "base_stub" in {backend.model.geom(int(g)).name for g in backend._robot_geoms}
    assert stub == (chain == NODE_CENTRED)  # the rod proximal of a node_centred chain's first joint


@pytest.mark.parametrize("tensions_n", [[10.0] + [0.0] * 11, [0.0] * 9 + [8.0, 0.0, 0.0]], ids=["seg1_a", "seg3_b"])
def test_the_benchmark_robot_under_one_cable_bends_as_the_cosserat_rod(tensions_n):
    from continuum_bench.harness.validate_physics import robot_case

    def tip_error_pct(chain: dict) -> float:
        case = robot_case(RobotParams(**chain), np.array(tensions_n), routings=("disks",))
        assert np.linalg.norm(case["sim"].positions_m[-1] - [0.0, 0.0, RobotParams().base_height_m - 0.3]) > 0.05
        return float(case["disks"][1][-1])

    benchmark, before = tip_error_pct({}), tip_error_pct(LINK_START)
    assert benchmark < 0.2 and benchmark < 0.5 * before  # measured: 0.088 / 0.101 % against 0.27 / 1.31 %
