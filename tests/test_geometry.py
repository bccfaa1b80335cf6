import numpy as np
import pytest

from continuum_bench.envs.geometry import closest_on_segment, polyline_distances, segment_distances


def test_segment_distance_is_to_the_nearest_point_not_the_line():
    a, b = np.array([0.0, 0.0]), np.array([2.0, 0.0])
    points = np.array([[1.0, 1.0], [3.0, 0.0], [-1.0, -1.0]])  # beside, beyond the end, before the start
    np.testing.assert_allclose(segment_distances(points, a, b), [1.0, 1.0, np.sqrt(2.0)])
    np.testing.assert_allclose(closest_on_segment(points, a, b), [[1.0, 0.0], [2.0, 0.0], [0.0, 0.0]])


def test_a_segment_of_zero_length_is_its_end_point():
    a = np.array([1.0, 2.0, 3.0])
    points = np.array([[1.0, 2.0, 4.0], [0.0, 2.0, 3.0]])
    np.testing.assert_allclose(segment_distances(points, a, a), [1.0, 1.0])


def test_polyline_distance_matches_dense_sampling_of_the_polyline():
    rng = np.random.default_rng(0)
    line = rng.normal(size=(6, 3))
    line[3] = line[2]  # a repeated vertex (a zero-length piece) must not break it
    points = rng.normal(size=(50, 3))
    s = np.linspace(0.0, 1.0, 20001)[:, None]
    dense = np.concatenate([a + s * (b - a) for a, b in zip(line[:-1], line[1:])])
    brute = np.linalg.norm(points[:, None] - dense[None], axis=-1).min(1)
    got = polyline_distances(points, line)
    assert np.all(got <= brute + 1e-12)
    np.testing.assert_allclose(got, brute, atol=1e-3)


def test_polyline_needs_two_points_and_matching_dimensions():
    with pytest.raises(ValueError, match="at least two points"):
        polyline_distances(np.zeros((1, 2)), np.zeros((1, 2)))
    with pytest.raises(ValueError, match=r"points must be \(N, 3\)"):
        polyline_distances(np.zeros((4, 2)), np.zeros((3, 3)))
