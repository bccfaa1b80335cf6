"""Encoder robustness and accuracy against projected ground truth."""

import cv2
import numpy as np
import pytest

from continuum_bench.envs.encoder import CutShortHold, EncoderConfig, Encoding, ShapeEncoder
from continuum_bench.envs.geometry import polyline_distances
from continuum_bench.envs.projection import projected_control_points

BASE = {"view1": np.array([127.5, 67.7]), "view2": np.array([127.5, 67.7])}


def white():
    return np.full((256, 256, 3), 255, np.uint8)


@pytest.fixture(scope="module")
def encoder():
    return ShapeEncoder(BASE)


def test_empty_image_is_reported_not_zero(encoder):
    e = encoder.encode("view1", white())
    assert isinstance(e, Encoding) and not e.ok and "no robot" in e.reason
    assert e.control_points is None


def test_one_pixel_blob(encoder):
    img = white()
    img[100, 100] = 0
    e = encoder.encode("view1", img)
    assert not e.ok and e.reason


def test_two_blobs_are_reported_as_split(encoder):
    img = white()
    cv2.line(img, (127, 68), (127, 120), (20, 20, 20), 4)
    cv2.line(img, (127, 135), (127, 170), (20, 20, 20), 4)
    e = encoder.encode("view1", img)
    assert not e.ok and "split" in e.reason


def test_robot_split_by_an_obstacle_in_front_is_bridged(encoder):
    img = white()
    cv2.line(img, (127, 68), (127, 170), (20, 20, 20), 4)
    cv2.circle(img, (127, 120), 7, (215, 20, 20), -1)  # hides the robot from v = 113 to 127
    e = encoder.encode("view1", img)
    assert e.ok and e.bridged and e.occluded
    assert abs(e.control_points[-1, 1] - 170) < 2.0  # the tip is the far piece's end
    assert np.abs(e.control_points[:, 0] - 127.5).max() < 1.0


def test_a_small_tip_piece_beyond_the_obstacle_is_bridged_not_dropped(encoder):
    # The far piece (v 163-170, about 30 px) is under split_fraction of the base piece: fitting
    # the base piece alone would report a robot that ends at the obstacle as a valid encoding.
    img = white()
    cv2.line(img, (127, 68), (127, 170), (20, 20, 20), 4)
    cv2.circle(img, (127, 155), 7, (215, 20, 20), -1)  # hides the robot from v = 148 to 162
    e = encoder.encode("view1", img)
    assert e.ok and e.bridged and e.occluded
    assert abs(e.control_points[-1, 1] - 170) < 2.0


def test_a_small_dark_blob_away_from_the_obstacle_is_ignored(encoder):
    img = white()
    cv2.line(img, (127, 68), (127, 140), (20, 20, 20), 4)
    cv2.circle(img, (135, 110), 5, (215, 20, 20), -1)  # the obstacle touches the robot's side
    cv2.rectangle(img, (200, 200), (205, 205), (20, 20, 20), -1)  # 36 px of dark clutter far away
    e = encoder.encode("view1", img)
    assert e.ok and not e.bridged and e.occluded
    assert abs(e.control_points[-1, 1] - 140) < 2.0


def test_a_small_piece_under_the_threshold_or_off_the_obstacle_is_ignored():
    # a far piece of a few pixels past the obstacle: bridged by default, ignored above its size
    img = white()
    cv2.line(img, (127, 68), (127, 164), (20, 20, 20), 4)
    cv2.circle(img, (127, 155), 7, (215, 20, 20), -1)
    assert ShapeEncoder(BASE).encode("view1", img).bridged
    high = ShapeEncoder(BASE, EncoderConfig(bridge_min_piece_pixels=50)).encode("view1", img)
    assert high.ok and not high.bridged and high.control_points[-1, 1] < 150  # the base piece alone
    # a small dark piece the obstacle does not touch is not joined either (it is not an occlusion)
    img = white()
    cv2.line(img, (127, 68), (127, 140), (20, 20, 20), 4)
    cv2.circle(img, (133, 137), 5, (215, 20, 20), -1)  # touches the base piece's end only
    cv2.line(img, (127, 160), (127, 166), (20, 20, 20), 4)  # a far piece 20 px down the axis
    e = ShapeEncoder(BASE).encode("view1", img)
    assert e.ok and not e.bridged and e.control_points[-1, 1] < 145
    with pytest.raises(ValueError, match="bridge_min_piece_pixels"):
        EncoderConfig(bridge_min_piece_pixels=0)


@pytest.mark.parametrize("n_px, tip_v", [(1, 148.0), (2, 166.0), (3, 166.0)])
def test_a_tip_cap_of_two_pixels_beside_the_obstacle_places_the_tip_beyond_it(n_px, tip_v):
    # The robot ends behind the disk and only n_px of its cap show past it: from two pixels on the
    # tip is where they are; a single pixel is not joined, and the robot reads cut short at the disk.
    img = white()
    cv2.line(img, (127, 68), (127, 160), (20, 20, 20), 4)
    cv2.circle(img, (127, 158), 7, (215, 20, 20), -1)
    img[166, 126 : 126 + n_px] = 20
    e = ShapeEncoder(BASE).encode("view1", img)
    assert e.ok and e.occluded and e.bridged == (n_px >= 2)
    assert abs(e.control_points[-1, 1] - tip_v) < 1.0


def test_a_gap_the_obstacle_does_not_cover_is_not_bridged(encoder):
    img = white()
    cv2.line(img, (127, 68), (127, 120), (20, 20, 20), 4)
    cv2.line(img, (127, 135), (127, 170), (20, 20, 20), 4)
    cv2.circle(img, (180, 128), 7, (215, 20, 20), -1)  # an obstacle, but away from the gap
    e = encoder.encode("view1", img)
    assert not e.ok and not e.bridged and "split" in e.reason


def test_clean_synthetic_robot_is_encoded(encoder):
    img = white()
    cv2.line(img, (127, 68), (127, 170), (20, 20, 20), 4)
    e = encoder.encode("view1", img)
    assert e.ok
    assert e.control_points[0] == pytest.approx(BASE["view1"])
    assert abs(e.control_points[-1, 1] - 170) < 2.0
    assert np.abs(e.control_points[:, 0] - 127.5).max() < 1.0


def test_obstacle_overlapping_robot_is_flagged_and_never_in_the_mask(encoder):
    img = white()
    cv2.line(img, (127, 68), (127, 170), (20, 20, 20), 4)
    cv2.circle(img, (131, 120), 6, (215, 20, 20), -1)
    robot_mask, red_mask = encoder.masks(img)
    assert not (robot_mask & red_mask).any()
    e = encoder.encode("view1", img)
    assert e.occluded
    assert e.obstacle is not None and np.abs(e.obstacle.center_px - [131, 120]).max() < 0.5


def test_heavy_noise_does_not_crash(encoder):
    rng = np.random.default_rng(0)
    img = white().astype(np.int16)
    cv2.line(img, (127, 68), (140, 170), (20, 20, 20), 4)
    img = np.clip(img + rng.normal(0, 80, img.shape), 0, 255).astype(np.uint8)
    e = encoder.encode("view1", img)
    assert isinstance(e, Encoding)
    assert e.ok or e.reason
    pure_noise = rng.integers(0, 256, (256, 256, 3), dtype=np.uint8)
    assert isinstance(encoder.encode("view1", pure_noise), Encoding)


def test_wrong_image_type_is_a_clear_error(encoder):
    with pytest.raises(ValueError, match="uint8"):
        encoder.encode("view1", np.zeros((256, 256), np.float32))


def _tube_image(line: np.ndarray, radius: float) -> np.ndarray:
    """Dark capsule chain of `radius` px around the polyline, sampled at pixel centres (no
    anti-aliasing, like the renderer): pixel (row i, col j) is robot when (u=j, v=i) is within
    `radius` of the polyline."""
    vv, uu = np.mgrid[0:256, 0:256]
    p = np.stack([uu, vv], -1).reshape(-1, 2).astype(float)
    dist = polyline_distances(p, line).reshape(256, 256)
    img = np.full((256, 256, 3), 230, np.uint8)
    img[dist <= radius] = 25
    return img


def test_tip_that_curls_in_the_image_keeps_its_hook(encoder):
    """A tip segment foreshortened along the camera axis curls in the image within the last few
    skeleton pixels. The tip must follow the hook, not extend the pre-hook direction (that
    was the 3-8 px tail; the earlier trim-4/tangent-4 reconstruction misses these by ~3 px)."""
    errs = []
    for bend_radius in (3.0, 4.0, 5.0):
        a = np.radians(np.linspace(0, 90, 24))
        arc = np.stack([127.3 + bend_radius * (1 - np.cos(a)), 150.2 + bend_radius * np.sin(a)], 1)
        end = arc[-1] + [2.0, 0.0]
        line = np.concatenate([[[127.3, 67.7]], arc, end[None]])
        for offset in ([0.0, 0.0], [0.25, 0.4], [0.5, 0.0], [0.75, 0.4]):
            e = encoder.encode("view1", _tube_image(line + offset, 1.75))
            assert e.ok, e.reason
            errs.append(np.linalg.norm(e.control_points[-1] - (end + offset)))
    assert np.mean(errs) < 1.5, errs


def test_accuracy_against_projected_ground_truth(sim_backend):
    """>= 100 random reachable configurations, both views, default noise.

    The bar: mean <= 0.75 px and 99th percentile <= 2 px per view (measured: docs/decisions.md §15).
    """
    encoder = ShapeEncoder(sim_backend.base_pixels())
    rng = np.random.default_rng(0)
    errors = {v: [] for v in sim_backend.views}
    for _ in range(100):
        sim_backend.reset(int(rng.integers(1 << 30)))
        u = rng.uniform(-1, 1, 6)
        for _ in range(30):
            sim_backend.apply(u)
        images = sim_backend.capture()
        gt = sim_backend.ground_truth()
        for v in sim_backend.views:
            e = encoder.encode(v, images[v])
            assert e.ok, e.reason
            ref = projected_control_points(gt["backbone_m"], gt["camera_matrix"][v])
            errors[v].append(np.linalg.norm(e.control_points[1:] - ref[1:], axis=1))
    for v, errs in errors.items():
        errs = np.concatenate(errs)
        assert errs.mean() <= 0.75, (v, errs.mean())
        assert np.percentile(errs, 99) <= 2.0, (v, np.percentile(errs, 99))


def _robot_with_disk(tip_v: int, disk_v: int | None, radius: int = 7):
    img = white()
    cv2.line(img, (127, 68), (127, tip_v), (20, 20, 20), 4)
    if disk_v is not None:
        cv2.circle(img, (127, disk_v), radius, (215, 20, 20), -1)
    return img


ON = EncoderConfig(cut_short_fraction=0.5)  # CutShortHold is off by default
U0 = np.zeros(6)


def test_a_robot_read_cut_short_at_the_obstacle_is_held_until_it_has_been_so_for_the_limit():
    cfg = EncoderConfig(cut_short_fraction=0.5, cut_short_max_periods=3)
    enc, hold = ShapeEncoder(BASE, cfg), CutShortHold(cfg)
    whole = enc.encode("view1", _robot_with_disk(165, 210))  # the disk far below the tip
    assert whole.ok and not whole.occluded and not hold.hold("view1", whole, U0)
    hidden = enc.encode("view1", _robot_with_disk(160, 158))  # the tip wholly behind the disk
    assert hidden.ok and hidden.occluded and not hidden.bridged  # a valid curve, ending at the disk
    assert whole.skeleton_length_px - hidden.skeleton_length_px > 7.0  # over half the disk's width
    assert [hold.hold("view1", hidden, U0 + 0.01) for _ in range(4)] == [True, True, True, False]
    assert not hold.hold("view1", hidden, U0)  # trusted since the limit: a robot that really got shorter
    # the other view has its own history; a failed encoding neither holds nor changes it
    assert not hold.hold("view2", hidden, U0)
    assert not hold.hold("view1", enc.encode("view1", white()), U0)
    hold.reset()
    assert not hold.hold("view1", hidden, U0)


def test_a_shorter_reading_is_not_held_where_the_robot_moved_or_is_bridged_or_clear_or_the_hold_is_off():
    enc, hold = ShapeEncoder(BASE), CutShortHold(ON)
    whole, hidden = (enc.encode("view1", _robot_with_disk(*a)) for a in ((175, 215), (160, 158)))
    assert not hold.hold("view1", whole, U0)
    assert not hold.hold("view1", hidden, U0 + 0.06)  # the command moved: the robot may have moved
    hold.reset()
    assert not hold.hold("view1", whole, U0)
    shorter_clear = enc.encode("view1", _robot_with_disk(150, 215))  # shorter, obstacle not touching
    assert shorter_clear.ok and not shorter_clear.occluded and not hold.hold("view1", shorter_clear, U0)
    hold.reset()
    assert not hold.hold("view1", whole, U0)
    img = _robot_with_disk(160, 158)
    img[166, 126:129] = 20  # three pixels of the cap show past the disk: bridged, the tip beyond it
    bridged = enc.encode("view1", img)
    assert bridged.bridged and not hold.hold("view1", bridged, U0)
    off = CutShortHold()  # the default config
    off.hold("view1", whole, U0)
    assert not off.hold("view1", hidden, U0)
    for bad in ({"cut_short_fraction": 0.0}, {"cut_short_max_periods": 0}, {"cut_short_max_du": 0.0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            EncoderConfig(**bad)
