"""The simulated robot behaves like a cable-driven three-segment continuum robot (the benchmark's robot bars)."""

import math

import numpy as np
import pytest
from conftest import settle

from continuum_bench.assets.generate import robot_xml, scene_xml
from continuum_bench.assets.params import ASSET_DIR, RobotParams, SceneParams

P = RobotParams()


def segment_tangents(backend):
    """Unit backbone tangent at the base and at the end of each segment (world frame)."""
    bb = backend.backbone_m()
    n = P.links_per_segment
    tangents = [np.array([0.0, 0.0, -1.0])]
    for s in range(1, P.n_segments + 1):
        d = bb[s * n] - bb[s * n - 1]
        tangents.append(d / np.linalg.norm(d))
    return tangents


def relative_bend_deg(tangents, seg):
    c = np.clip(tangents[seg - 1] @ tangents[seg], -1.0, 1.0)
    return math.degrees(math.acos(c))


def test_committed_xml_matches_generator():
    assert (ASSET_DIR / "robot.xml").read_text() == robot_xml()
    assert (ASSET_DIR / "scene.xml").read_text() == scene_xml()


def test_backend_reads_every_constant_from_the_model(physics_backend):
    r = physics_backend.robot
    for name in (
        "n_segments",
        "links_per_segment",
        "servo_range_deg",
        "servo_speed_deg_s",
        "servo_horn_radius_m",
        "max_cable_displacement_m",
        "cable_pretension_m",
        "disk_radius_m",
    ):
        assert getattr(r, name) == getattr(P, name), name
    assert physics_backend.image_size_px == SceneParams().image_size_px


def test_home_keyframe_is_the_reset_state(physics_backend):
    physics_backend.reset(0)
    key = physics_backend.model.key("home")
    assert np.array_equal(physics_backend.data.qpos, key.qpos)
    assert np.array_equal(physics_backend.data.ctrl, key.ctrl)  # bit-exact, as the backend sets it
    assert np.array_equal(physics_backend.data.mocap_pos.ravel(), key.mpos)


def test_mjcf_without_a_numeric_is_rejected_with_its_name(tmp_path):
    from continuum_bench.envs.mujoco_backend import MujocoBackend, SimConfig

    line = "    <numeric name='servo_speed_deg_s' data='350.0'/>\n"
    assert line in robot_xml()
    (tmp_path / "robot.xml").write_text(robot_xml().replace(line, ""))
    (tmp_path / "scene.xml").write_text(scene_xml())
    with pytest.raises(ValueError, match=r"servo_speed_deg_s.*continuum_bench\.assets\.generate"):
        MujocoBackend(SimConfig(render=False, scene_path=str(tmp_path / "scene.xml")))


@pytest.mark.parametrize(
    "bad",
    [
        dict(links_per_segment=6),
        dict(disks_per_segment=3),
        dict(n_segments=0),
        dict(disk_radius_m=5e-3),
        dict(cable_stiffness_n_m=-1.0),
        dict(servo_speed_deg_s=float("nan")),
        dict(rod_poisson_ratio=0.5),
    ],
)
def test_invalid_robot_params_are_rejected_when_made(bad):
    with pytest.raises(ValueError, match=next(iter(bad)).split("_")[0]):
        RobotParams(**bad)


@pytest.mark.parametrize("seg", [1, 2, 3])
@pytest.mark.parametrize("pair,sign", [(0, 1.0), (0, -1.0), (1, 1.0), (1, -1.0)])
def test_full_actuation_bends_one_segment_at_least_60_degrees(physics_backend, seg, pair, sign):
    u = np.zeros(6)
    u[2 * (seg - 1) + pair] = sign
    settle(physics_backend, u)
    bend = relative_bend_deg(segment_tangents(physics_backend), seg)
    assert bend >= 60.0, f"segment {seg} bent only {bend:.1f} deg"


def test_opposite_actuation_of_two_segments_gives_s_shape(physics_backend):
    settle(physics_backend, [1.0, 0, -1.0, 0, 0, 0])
    t = segment_tangents(physics_backend)
    # signed turning in the x-z plane (the plane of the a/c cables)
    ang = [math.atan2(v[0], -v[2]) for v in t]
    turn1, turn2 = ang[1] - ang[0], ang[2] - ang[1]
    assert turn1 > math.radians(30) and turn2 < -math.radians(30), (turn1, turn2)
    assert abs(physics_backend.backbone_m()[:, 1]).max() < 1e-3  # stays planar


def test_tip_lateral_reach_at_least_12_cm(physics_backend):
    reach = 0.0
    for u in ([1, 0, 0, 0, 0, 0], [1, 0, 1, 0, 1, 0], [0, -1, 0, -1, 0, -1], [1, 1, 1, 1, 1, 1]):
        settle(physics_backend, u)
        reach = max(reach, float(np.linalg.norm(physics_backend.true_tip_m()[:2])))
    assert reach >= 0.12, reach


def test_cables_only_pull(physics_backend):
    settle(physics_backend, [1, -1, 0.5, -0.5, 1, 1])
    assert (physics_backend.data.actuator_force <= 1e-9).all()


def test_backbone_length_is_fixed(physics_backend):
    """The rigid links keep the arc length: the polyline base, joint, node, joint, ..., tip is L long bent."""
    settle(physics_backend, [1, 0, -1, 1, 0, -1])
    nodes = physics_backend.backbone_m()
    m, d = physics_backend.model, physics_backend.data
    joints = [d.xanchor[j] for j in range(m.njnt) if m.joint(j).name.endswith("_bx")]  # base to tip
    assert len(joints) == len(nodes) - 1
    path = np.empty((len(nodes) + len(joints), 3))
    path[0::2], path[1::2] = nodes, joints  # node, joint, node, ..., tip
    assert np.linalg.norm(np.diff(path, axis=0), axis=1).sum() == pytest.approx(P.total_length_m, abs=1e-9)
    assert np.linalg.norm(nodes[-1] - nodes[0]) < 0.9 * P.total_length_m  # and it is bent


def test_servo_speed_limit_spreads_a_step_over_several_periods(physics_backend):
    physics_backend.reset(0)
    physics_backend.apply(np.ones(6))
    per_period = P.servo_speed_deg_s / P.servo_range_deg * physics_backend.control_dt_s
    assert physics_backend.servo_u == pytest.approx(np.full(6, per_period))


def test_ten_thousand_random_steps_raise_no_warning_and_no_nan(physics_backend):
    """5 seeds x 2000 control steps, random commands with extremes: no MuJoCo warning, no NaN."""
    for seed in range(5):
        rng = np.random.default_rng(seed)
        physics_backend.reset(seed)
        for _ in range(2000):
            r = rng.random()
            if r < 0.3:
                u = rng.choice([-1.0, 1.0], 6)
            elif r < 0.4:
                u = np.zeros(6)
            else:
                u = rng.uniform(-1, 1, 6)
            physics_backend.apply(u)  # raises SimulationError on any MuJoCo warning
        assert np.isfinite(physics_backend.data.qpos).all()
        assert np.isfinite(physics_backend.data.qvel).all()
        assert physics_backend._warning_count() == 0
