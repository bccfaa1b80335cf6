"""Calibration files, cameras (stale / frozen), tip trackers."""

import json
import socket
import time
from dataclasses import replace

import numpy as np
import pytest

from continuum_bench.envs.hardware.calibration import CalibrationError, from_dict, load, template
from continuum_bench.envs.hardware.cameras import CameraConfig, CameraError, CameraSet, threshold_lut
from continuum_bench.envs.hardware.fake import FakeCameraSource
from continuum_bench.envs.hardware.tip import NoTipTracker, UdpTipTracker, send_tip


def test_template_roundtrip_and_mapping(tmp_path):
    cal = template()
    path = cal.save(tmp_path / "rig.json")
    back = load(path)
    assert back == cal
    u = np.linspace(-1, 1, 6)
    deg = cal.u_to_deg(u)
    assert np.allclose(cal.deg_to_u(deg), u)
    assert np.allclose(deg[[0, -1]], [30.0, 150.0], atol=1e-3)  # ±60° for |u| = 1
    perm = replace(cal, servos=tuple(replace(s, channel=c) for s, c in zip(cal.servos, [3, 1, 0, 5, 4, 2])))
    board = perm.to_board_order(np.arange(6))
    assert board.tolist() == [2, 1, 5, 0, 4, 3] and perm.from_board_order(board).tolist() == list(range(6))


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda d: d["servos"][0].update(bogus=1), r"servos\[0\]: unknown field"),
        (lambda d: d["servos"][1].update(channel=0), "channel must use each of 0..5"),
        (lambda d: d["servos"][2].update(min_deg=100.0), "zero_offset_deg 90.0 lies outside"),
        (lambda d: d["servos"][3].update(direction=2), "direction must be"),
        (lambda d: d["cameras"][0].update(threshold=300), r"cameras\[view1\].threshold"),
        (lambda d: d["cameras"].pop(), "one entry per view"),
        (lambda d: d.update(max_step_deg_per_period=0), "max_step_deg_per_period"),
        (lambda d: d["tip_tracker"].update(kind="laser"), "tip_tracker.kind"),
        (lambda d: d.pop("servos"), "missing field 'servos'"),
        (lambda d: d["cameras"][0].update(base_point_px=5), r"base_point_px must be two finite numbers"),
        (lambda d: d["cameras"][1].update(base_point_px=[1, "x"]), r"base_point_px must be two finite numbers"),
        (lambda d: d["servos"][0].update(channel=True), "channel must be an integer"),
        (lambda d: d["servos"][4].update(direction=True), "direction must be"),
        (lambda d: d["cameras"][0].update(fps=float("inf")), r"fps must be a finite number"),
        (lambda d: d["tip_tracker"].update(stale_after_s=float("inf")), "stale_after_s must be a finite number"),
        (lambda d: d["cameras"][1].update(device=None), "device must be an OpenCV device index"),
        (lambda d: d.update(control_dt_s="fast"), "control_dt_s must be a finite number"),
        (lambda d: d.update(baud_rate=True), "baud_rate must be a positive integer"),
        (lambda d: d["cameras"][0].pop("threshold"), r"cameras\[0\]: missing field\(s\) \['threshold'\]"),
    ],
)
def test_calibration_errors_are_clear(edit, match):
    d = json.loads(json.dumps(template().to_dict()))
    edit(d)
    with pytest.raises(CalibrationError, match=match):
        from_dict(d)


def test_load_missing_and_bad_json(tmp_path):
    with pytest.raises(CalibrationError, match="does not exist.*calibrate"):
        load(tmp_path / "nope.json")
    (tmp_path / "bad.json").write_text("{ not json")
    with pytest.raises(CalibrationError, match="not valid JSON"):
        load(tmp_path / "bad.json")


def test_threshold_lut_maps_view_threshold_to_encoder_threshold():
    assert threshold_lut(100, 100) is None
    lut = threshold_lut(140, 100)
    assert lut[140] == 100 and lut[0] == 0 and lut[255] == 255
    assert (np.diff(lut.astype(int)) >= 0).all()
    assert lut[139] < 100 <= lut[141]


def test_camera_fresh_stale_and_frozen():
    src1 = FakeCameraSource.noise(np.random.default_rng(0), fps=100)
    src2 = FakeCameraSource.noise(np.random.default_rng(1), fps=100)
    cams = CameraSet({"view1": src1, "view2": src2}, CameraConfig(fresh_timeout_s=0.3, frozen_after_frames=5))
    try:
        t = time.monotonic()
        imgs = cams.capture(t)
        assert imgs["view1"].shape == (256, 256, 3) and imgs["view1"].dtype == np.uint8
        assert not np.array_equal(imgs["view1"], cams.capture(time.monotonic())["view1"])  # fresh frames
        src2.stall(2.0)
        time.sleep(0.05)
        with pytest.raises(CameraError, match="view2: no fresh frame"):
            cams.capture(time.monotonic())
        src2.stall(0.0)
        src1.freeze()
        time.sleep(0.2)
        with pytest.raises(CameraError, match="view1: the last .* frames are byte-identical"):
            cams.capture(time.monotonic())
        rep = cams.report()
        assert rep["view2"]["stale_events"] == 1 and rep["view1"]["frozen_events"] == 1
    finally:
        cams.close()


def test_udp_tip_tracker_lines_units_and_staleness():
    trk = UdpTipTracker(host="127.0.0.1", port=0, units="mm", stale_after_s=0.2)
    trk.start()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        t0 = time.monotonic()
        sock.sendto(b"garbage line\n1 2\n", ("127.0.0.1", trk.port))
        send_tip(sock, ("127.0.0.1", trk.port), [10.0, -20.0, 150.0])  # units: the tracker's (mm)
        tip = trk.tip_position_m(t0)
        assert tip is not None and np.allclose(tip, [0.010, -0.020, 0.150])
        assert trk.counts["malformed"] == 2
        time.sleep(0.3)
        assert trk.tip_position_m() is None  # stale: older than stale_after_s
    finally:
        sock.close()
        trk.close()


def test_no_tip_tracker_makes_position_control_say_so():
    from continuum_bench.harness.runner import controller_observation

    assert NoTipTracker().tip_position_m() is None
    assert "position control needs a tracker" in NoTipTracker.reason

    class Inst:
        def observation_at(self, k):
            return {}

    class Env:
        views = ("view1", "view2")

    cobs = controller_observation(
        {"shape": np.zeros(24), "tip": np.zeros(3), "u": np.zeros(6)}, {"tip_available": False}, Inst(), 0, Env(), False
    )
    assert cobs["tip"] is None  # the hybrid controller then raises "position control needs a tip ..."
