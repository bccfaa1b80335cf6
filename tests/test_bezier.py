import numpy as np
import pytest

from continuum_bench.envs import bezier


def test_fit_of_points_on_a_straight_line_is_the_line():
    pts = np.stack([np.full(50, 10.0), np.linspace(5, 105, 50)], axis=1)
    cp = bezier.fit(pts)
    assert cp.shape == (7, 2)
    assert cp[:, 0] == pytest.approx(np.full(7, 10.0))
    assert cp[:, 1] == pytest.approx(np.linspace(5, 105, 7))


def test_fit_follows_a_circular_arc_closely():
    th = np.linspace(0, np.pi / 2, 400)
    pts = np.stack([100 + 60 * np.cos(th), 100 + 60 * np.sin(th)], axis=1)
    curve = bezier.evaluate(bezier.fit(pts), 50)
    dist = np.abs(np.linalg.norm(curve - 100, axis=1) - 60)
    assert dist.max() < 0.05


def test_fit_does_not_depend_on_point_density():
    th = np.linspace(0, 2.0, 30)
    sparse = np.stack([50 * np.sin(th), 80 * th], axis=1)
    fine_t = np.linspace(0, 2.0, 3000)
    dense = np.stack([50 * np.sin(fine_t), 80 * fine_t], axis=1)
    assert np.abs(bezier.fit(sparse) - bezier.fit(dense)).max() < 0.3


def test_fit_rejects_degenerate_input():
    with pytest.raises(ValueError):
        bezier.fit(np.zeros((1, 2)))
    with pytest.raises(ValueError):
        bezier.fit(np.zeros((5, 2)))


def test_shape_vector_layout_is_column_major_vec_of_stacked_views():
    v1 = np.stack([np.arange(7) + 100.0, np.arange(7) + 200.0], axis=1)
    v2 = np.stack([np.arange(7) + 300.0, np.arange(7) + 400.0], axis=1)
    x = bezier.shape_vector([v1, v2])
    assert x.shape == (24,)
    assert x[:6] == pytest.approx(v1[1:, 0])  # view-1 u of p1..p6
    assert x[6:12] == pytest.approx(v2[1:, 0])  # view-2 u
    assert x[12:18] == pytest.approx(v1[1:, 1])  # view-1 v
    assert x[18:] == pytest.approx(v2[1:, 1])
    back = bezier.split_shape_vector(x)
    assert back[0] == pytest.approx(v1[1:]) and back[1] == pytest.approx(v2[1:])


def test_bernstein_weights_reproduce_curve_points():
    cp = np.random.default_rng(0).uniform(0, 200, (7, 2))
    curve = bezier.evaluate(cp, 10)
    w = bezier.bernstein_weights(3, 1, 0.3)
    assert w @ cp == pytest.approx(curve[13])
