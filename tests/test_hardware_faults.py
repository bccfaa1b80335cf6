"""Fault tests: corrupted frames, link silence, the port vanishing mid-episode."""

import time

import numpy as np
import pytest

from continuum_bench.envs.hardware import protocol
from continuum_bench.envs.hardware.ccore import CCore
from continuum_bench.envs.hardware.fake import BoardCore, FakeBoard, FakeCameraSource
from continuum_bench.envs.hardware.link import LinkConfig, LinkLostError, SerialLink

N_FRAMES = 10_000


def corrupted_frames(rng: np.random.Generator, n: int) -> list[tuple[str, bytes]]:
    """n frames that must all be rejected: random content, truncated, bit-flipped (1-3 bits)."""
    out = []
    while len(out) < n:
        kind = ("random", "truncated", "bitflip")[len(out) % 3]
        good = protocol.encode_frame(
            int(rng.integers(0, 256)), protocol.Msg.SET_TARGETS, protocol.targets_payload(rng.integers(2500, 15500, 6))
        )
        if kind == "random":  # a start byte, then random bytes (length byte included)
            fr = bytes([protocol.START_BYTE]) + rng.integers(0, 256, int(rng.integers(1, 50)), dtype=np.uint8).tobytes()
        elif kind == "truncated":
            fr = good[: int(rng.integers(1, len(good)))]
        else:
            b = bytearray(good)
            for pos in rng.choice(len(b) * 8, int(rng.integers(1, 4)), replace=False):
                b[pos // 8] ^= 1 << (pos % 8)
            fr = bytes(b)
        try:  # the rare corruption that is still a valid frame is not a fault: draw again
            protocol.decode_frame(fr)
            continue
        except ValueError:
            pass
        out.append((kind, fr))
    return out


def _configured(core, t=0):
    core.feed(protocol.encode_frame(1, protocol.Msg.HELLO, protocol.hello_payload()), t)
    core.feed(
        protocol.encode_frame(
            2, protocol.Msg.CONFIG, protocol.config_payload([2500] * 6, [15500] * 6, [9000] * 6, 1750)
        ),
        t,
    )
    core.take_tx()
    return core


@pytest.mark.parametrize("impl", ["c", "python"])
def test_10000_corrupted_frames_zero_actuations_all_rejected(core_lib, impl):
    rng = np.random.default_rng(2024)
    frames = corrupted_frames(rng, N_FRAMES)
    core = _configured(CCore(core_lib) if impl == "c" else BoardCore())
    base_rej, base_act = core.rx_rejected, core.actuations
    outputs0 = core.out_cdeg.tolist()
    t = 0
    per_kind = {"random": 0, "truncated": 0, "bitflip": 0}
    noise_only = 0
    for kind, fr in frames:
        before, noise_before = core.rx_rejected, core.noise_bytes
        core.feed(fr, t)
        t += protocol.INTERBYTE_TIMEOUT_MS + 1  # the gap before the next frame ends any partial one
        core.tick(t)
        if core.rx_rejected > before:
            per_kind[kind] += 1
        else:  # the start byte itself was destroyed: every byte was discarded (and counted) as noise
            assert fr[0] != protocol.START_BYTE and core.noise_bytes - noise_before == len(fr), (
                f"{kind} frame {fr.hex()} was neither rejected nor discarded as noise"
            )
            noise_only += 1
    assert core.actuations == base_act == 0
    assert core.out_cdeg.tolist() == outputs0
    assert core.state == protocol.BoardState.SAFE
    rejected = core.rx_rejected - base_rej
    assert sum(per_kind.values()) + noise_only == N_FRAMES
    assert rejected >= sum(per_kind.values())
    replies = protocol.FrameParser().feed(core.take_tx(), 0)
    assert all(r.type == protocol.Msg.NACK for r in replies)  # only CRC-valid junk is answered, with NACK
    print(
        f"[{impl}] {N_FRAMES} corrupted frames: rejected as frames {per_kind}, start byte destroyed so "
        f"discarded as noise {noise_only}; actuations {core.actuations}; rejections counted {rejected}"
    )


def test_valid_frames_between_corrupted_ones_still_accepted(core_lib):
    rng = np.random.default_rng(5)
    core = _configured(CCore(core_lib))
    t = 0
    frames = corrupted_frames(rng, 2000)
    for k, (_, fr) in enumerate(frames):
        core.feed(fr, t)
        t += protocol.INTERBYTE_TIMEOUT_MS + 1
        target = [9000 + (k % 10)] * 6
        core.feed(protocol.encode_frame(k & 0xFF, protocol.Msg.SET_TARGETS, protocol.targets_payload(target)), t)
        assert core.out_cdeg.tolist() == target
        t += 1
    assert core.actuations == len(frames)


@pytest.mark.parametrize("impl", ["c", "python"])
def test_silence_reaches_safe_pose_within_200ms_injected_clock(core_lib, impl):
    core = _configured(CCore(core_lib, 5000) if impl == "c" else BoardCore(5000), 5000)
    core.feed(protocol.encode_frame(3, protocol.Msg.SET_TARGETS, protocol.targets_payload([10000] * 6)), 5000)
    assert core.state == protocol.BoardState.ACTIVE and core.out_cdeg.tolist() == [10000] * 6
    core.take_tx()
    latency = None
    for ms in range(1, 400):
        core.tick(5000 + ms)
        if core.state == protocol.BoardState.SAFE:
            latency = ms
            break
    assert latency is not None and latency <= protocol.SAFE_BOUND_MS
    assert latency == protocol.WATCHDOG_MS
    assert core.out_cdeg.tolist() == [9000] * 6 and core.watchdog_trips == 1
    print(f"[{impl}] safe pose {latency} ms after the last valid frame (injected clock)")
    # latched: targets are refused until SAFE, then accepted again
    core.feed(protocol.encode_frame(4, protocol.Msg.SET_TARGETS, protocol.targets_payload([10000] * 6)), 5400)
    assert protocol.parse_nack(protocol.decode_frame(core.take_tx()).payload)[0] == protocol.Nack.TRIPPED
    core.feed(protocol.encode_frame(5, protocol.Msg.SAFE), 5401)
    core.feed(protocol.encode_frame(6, protocol.Msg.SET_TARGETS, protocol.targets_payload([10000] * 6)), 5402)
    assert core.state == protocol.BoardState.ACTIVE


def test_clock_wraparound_watchdog(core_lib):
    t0 = 2**32 - 50
    core = _configured(CCore(core_lib, t0), t0)
    core.feed(protocol.encode_frame(3, protocol.Msg.SET_TARGETS, protocol.targets_payload([9100] * 6)), t0)
    core.tick((t0 + 179) & 0xFFFFFFFF)
    assert core.state == protocol.BoardState.ACTIVE
    core.tick((t0 + 180) & 0xFFFFFFFF)
    assert core.state == protocol.BoardState.SAFE


def _open_link(board, heartbeat=0.0):
    link = SerialLink(LinkConfig(port=board.port, heartbeat_period_s=heartbeat, handshake_timeout_s=2.0))
    link.open()
    link.configure([2500] * 6, [15500] * 6, [9000] * 6, 1750)
    return link


def test_silence_on_real_link_fake_board_safe_within_200ms():
    with FakeBoard() as board:
        link = _open_link(board)
        link.set_targets([9500] * 6)
        t_last = time.monotonic()  # the ACK is back: the board has the frame
        deadline = t_last + 1.0
        while board.snapshot()["state"] != protocol.BoardState.SAFE and time.monotonic() < deadline:
            time.sleep(0.001)
        events = list(board.events)
        i_active = max(i for i, e in enumerate(events) if e[1] == protocol.BoardState.ACTIVE)
        t_frame = events[i_active][0]  # when the board accepted the last valid frame
        safe_events = [e for e in events[i_active + 1 :] if e[1] == protocol.BoardState.SAFE]
        assert safe_events, "the fake board never went to its safe pose"
        latency_ms = (safe_events[0][0] - t_frame) * 1000.0
        print(
            f"fake board over pty: safe pose {latency_ms:.1f} ms after the last valid frame "
            f"({(safe_events[0][0] - t_last) * 1000:.1f} ms after the host got its ACK)"
        )
        assert protocol.WATCHDOG_MS - 1 <= latency_ms <= protocol.SAFE_BOUND_MS
        assert (board.snapshot()["out_cdeg"] == 9000).all()
        link.close_port()


def test_heartbeat_keeps_board_active():
    with FakeBoard() as board:
        link = _open_link(board, heartbeat=0.05)
        link.set_targets([9500] * 6)
        time.sleep(0.5)
        snap = board.snapshot()
        assert snap["state"] == protocol.BoardState.ACTIVE and snap["watchdog_trips"] == 0
        assert link.stats["heartbeats"] >= 3
        link.send_safe_and_close()
        assert board.snapshot()["state"] == protocol.BoardState.SAFE


def test_port_vanishing_mid_episode_clear_error_safe_no_hang():
    from continuum_bench.envs.hardware.backend import HardwareBackend, HardwareConfig
    from continuum_bench.envs.hardware.calibration import template
    from continuum_bench.envs.hardware.cameras import CameraConfig
    from continuum_bench.envs.hardware.tip import NoTipTracker

    rng = np.random.default_rng(0)
    with FakeBoard() as board:
        cams = {v: FakeCameraSource.noise(np.random.default_rng(k), fps=60) for k, v in enumerate(("view1", "view2"))}
        cal = template(reset_settle_s=0.0, serial_port=board.port)
        hw = HardwareBackend(
            cal,
            camera_sources=cams,
            tip_tracker=NoTipTracker(),
            config=HardwareConfig(camera=CameraConfig(fresh_timeout_s=1.0)),
        )
        for _ in range(5):
            hw.apply(rng.uniform(-0.3, 0.3, 6))
        assert board.snapshot()["state"] == protocol.BoardState.ACTIVE
        imgs = hw.capture()
        assert imgs["view1"].shape == (256, 256, 3)
        board.vanish()
        t0 = time.monotonic()
        with pytest.raises(LinkLostError, match="was lost.*safe pose"):
            for _ in range(10):
                hw.apply(rng.uniform(-0.3, 0.3, 6))
        elapsed = time.monotonic() - t0
        assert elapsed < 1.0, f"took {elapsed:.2f} s to notice the lost port"
        with pytest.raises(RuntimeError, match="closed"):
            hw.apply(np.zeros(6))  # the backend closed itself
        time.sleep(0.25)
        snap = board.snapshot()
        assert snap["state"] == protocol.BoardState.SAFE and (snap["out_cdeg"] == 9000).all()
        t_close = time.monotonic()
        hw.close()  # idempotent, no hang
        assert time.monotonic() - t_close < 0.5
        print(f"port vanished: LinkLostError after {elapsed * 1000:.0f} ms; board in safe pose")


def test_nan_command_refused_nothing_sent():
    from continuum_bench.envs.hardware.backend import HardwareBackend
    from continuum_bench.envs.hardware.calibration import template
    from continuum_bench.envs.hardware.tip import NoTipTracker

    with FakeBoard() as board:
        cams = {v: FakeCameraSource.noise(np.random.default_rng(k)) for k, v in enumerate(("view1", "view2"))}
        with HardwareBackend(
            template(reset_settle_s=0.0), port=board.port, camera_sources=cams, tip_tracker=NoTipTracker()
        ) as hw:
            before = board.snapshot()["actuations"]
            with pytest.raises(ValueError, match="NaN"):
                hw.apply(np.array([0.1, np.nan, 0, 0, 0, 0]))
            assert board.snapshot()["actuations"] == before
        assert board.snapshot()["state"] == protocol.BoardState.SAFE  # close() sent the safe pose
