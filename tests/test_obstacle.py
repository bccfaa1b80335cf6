"""The red obstacle: placement, motion, removal, detection per view, contact."""

import numpy as np
import pytest

from continuum_bench.envs.camera import project
from continuum_bench.envs.encoder import ShapeEncoder


@pytest.fixture()
def backend(sim_backend):
    sim_backend.reset(0)
    yield sim_backend
    sim_backend.set_obstacle(None)


def test_obstacle_is_detected_where_it_projects_in_each_view(backend):
    encoder = ShapeEncoder(backend.base_pixels())
    for pos in ([0.12, -0.06, 0.24], [-0.1, 0.1, 0.3], [0.05, 0.15, 0.2]):  # a path through the workspace
        backend.set_obstacle(np.array(pos))
        images = backend.capture()
        for view, P in backend.camera_matrices().items():
            e = encoder.encode(view, images[view])
            expected = project(P, np.array([pos]))[0]
            assert e.obstacle is not None
            assert np.linalg.norm(e.obstacle.center_px - expected) < 1.0
            robot, red = encoder.masks(images[view])
            assert not (robot & red).any()
            assert e.ok


def test_removed_obstacle_is_absent_everywhere(backend):
    backend.set_obstacle(np.array([0.1, 0.0, 0.25]))
    backend.set_obstacle(None)
    assert backend.obstacle_position_m() is None
    encoder = ShapeEncoder(backend.base_pixels())
    for view, img in backend.capture().items():
        assert encoder.encode(view, img).obstacle is None
    assert backend.ground_truth()["min_clearance_m"] is None


def test_obstacle_far_from_robot_does_not_change_the_encoding(backend):
    encoder = ShapeEncoder(backend.base_pixels())
    backend.set_obstacle(None)
    before = {v: encoder.encode(v, im).control_points for v, im in backend.render_clean().items()}
    backend.set_obstacle(np.array([0.15, -0.05, 0.2]))
    after = {v: encoder.encode(v, im).control_points for v, im in backend.render_clean().items()}
    for v in before:
        assert np.abs(before[v] - after[v]).max() < 1e-9


def test_contact_and_clearance_are_reported(backend):
    backend.set_obstacle(np.array([0.0, 0.0, 0.25]))  # on the straight backbone
    backend.apply(np.zeros(6))
    gt = backend.ground_truth()
    assert gt["contact"] is True and gt["min_clearance_m"] < 0
    backend.reset(0)
    # level with the 7th spacer disk (z = 0.42 - 7 * 0.025 m), 0.1 m to the side of the axis
    backend.set_obstacle(np.array([0.1, 0.0, 0.245]))
    gt = backend.ground_truth()
    expected = 0.1 - backend.robot.disk_radius_m - backend.obstacle_radius_m
    assert gt["contact"] is False and gt["min_clearance_m"] == pytest.approx(expected, abs=1e-6)


def test_bad_obstacle_position_is_rejected(backend):
    with pytest.raises(ValueError):
        backend.set_obstacle(np.array([np.nan, 0, 0]))
    with pytest.raises(ValueError):
        backend.set_obstacle(np.array([0.0, 0.0]))
