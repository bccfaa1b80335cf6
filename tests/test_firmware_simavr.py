"""Firmware in the loop: the continuum_servo binary that build_firmware.sh produces, run on a
simulated ATmega2560 at 16 MHz (simavr, tests/support/simavr/board_sim.c), driven by the real host
link and backend over the simulator's UART0 pty.

What is measured comes from the simulated pins: the high time of every pulse on Mega pins
5, 2, 3, 6, 7, 8 (channels 0..5) with its simulated rising-edge time, and the simulated time each
byte reached UART0. All times below are simulated time.

Needs the Arduino toolchain (build_firmware.sh) and simavr (apt-get install simavr libsimavr-dev
libsimavrparts1) and gcc. Without them these tests skip with the reason, unless
CONTINUUM_BENCH_REQUIRE_FIRMWARE=1 (set by .ci/run when it installed them), where they fail.
"""

from __future__ import annotations

import os
import struct
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from continuum_bench.envs.hardware import protocol
from continuum_bench.envs.hardware.backend import HardwareBackend, HardwareConfig
from continuum_bench.envs.hardware.calibration import template
from continuum_bench.envs.hardware.cameras import CameraConfig
from continuum_bench.envs.hardware.ccore import CCore
from continuum_bench.envs.hardware.fake import FakeCameraSource
from continuum_bench.envs.hardware.link import LinkConfig, SerialLink, WatchdogTrippedError
from continuum_bench.envs.hardware.tip import NoTipTracker

sys.path.insert(0, str(Path(__file__).resolve().parent))
from support.simavr.simboard import (  # noqa: E402
    FIRMWARE_PKGS,
    PWM_PERIOD_S,
    SIMAVR_PKGS,
    SimBoard,
    build_firmware,
    build_harness,
    cdeg_to_us,
    deg_to_us_exact,
    missing_tools,
)

N_FUZZ = 10_000
MAPPING_TOL_US = 1.0  # measured pulse width vs the calibrated angle -> pulse mapping
# The firmware sets whole microseconds: OCR = 2 x us ticks of 0.5 us, and a fast-PWM pin is high
# for OCR + 1 ticks, so a pulse lasts us + 0.5 us. The simulator moves a timer's output pin at the
# instruction boundary after the compare match (later while an interrupt is entered), so edges
# jitter by a few CPU cycles of 62.5 ns; `firmware_us` recovers the whole microseconds.
TICK_US = 0.5
# The host's reply deadline per attempt: the simulator runs at most at real speed, on a loaded CI
# machine slower, so a request takes longer in wall time than on a board (2.5 ms at 115200 baud).
REPLY_TIMEOUT_S = 0.15
LIMITS_CDEG = ([2500] * 6, [15500] * 6, [9000] * 6, 1750)  # min, max, safe, max step per frame


@pytest.fixture(scope="module")
def sim_build(tmp_path_factory):
    """The harness, the default firmware and the test build that hangs (skips or fails without tools)."""
    missing = missing_tools()
    if missing:
        if os.environ.get("CONTINUUM_BENCH_REQUIRE_FIRMWARE") == "1":
            pytest.fail(
                f"CONTINUUM_BENCH_REQUIRE_FIRMWARE=1 but the firmware simulator toolchain is missing: {missing}"
            )
        pytest.skip(
            f"firmware simulator toolchain not installed ({', '.join(missing)}); apt-get install gcc "
            f"{FIRMWARE_PKGS} {SIMAVR_PKGS} (CI sets CONTINUUM_BENCH_REQUIRE_FIRMWARE=1)"
        )
    root = tmp_path_factory.mktemp("simavr")
    (root / "fw").mkdir()
    (root / "fw_hang").mkdir()
    return {
        "harness": build_harness(root),
        "elf": build_firmware(root / "fw"),
        "elf_hang": build_firmware(root / "fw_hang", "-DCONTINUUM_SERVO_TEST_HANG"),
    }


@pytest.fixture
def board(sim_build, tmp_path):
    """The default firmware on a freshly powered simulated board; asserts it never reset."""
    with SimBoard(sim_build["harness"], sim_build["elf"], tmp_path / "board.log") as b:
        yield b
        assert b.resets == [], f"the default firmware reset unexpectedly at {b.resets}"
        assert b.errors == [], b.errors


def firmware_us(p) -> int:
    """The whole microseconds the firmware set for this pulse (its width less one 0.5 us tick)."""
    return round(p.width_us - TICK_US)


def _link(port: str, heartbeat_s: float = 0.0) -> SerialLink:
    link = SerialLink(
        LinkConfig(port=port, reply_timeout_s=REPLY_TIMEOUT_S, heartbeat_period_s=heartbeat_s, handshake_timeout_s=5.0)
    )
    link.open()
    return link


class SimTimebase:
    """The backend's Timebase on the simulated board: a control period is dt of simulated time."""

    def __init__(self, board: SimBoard):
        self.board = board

    def wait_period(self, dt_s: float) -> float:
        self.board.wait_sim_s(self.board.now_s() + dt_s)
        return time.monotonic()

    def wait_rest(self, duration_s: float, seed) -> float:
        return self.wait_period(duration_s)


def _backend(board: SimBoard, cal) -> HardwareBackend:
    gray = np.full((cal.cameras[0].height_px, cal.cameras[0].width_px, 3), 200, np.uint8)
    cams = {c.view: FakeCameraSource(lambda k: gray, fps=5.0) for c in cal.cameras}
    return HardwareBackend(
        cal,
        port=board.port,
        camera_sources=cams,
        tip_tracker=NoTipTracker(),
        timebase=SimTimebase(board),
        config=HardwareConfig(reply_timeout_s=REPLY_TIMEOUT_S, camera=CameraConfig(frozen_after_frames=0)),
    )


def _frame_time(board: SimBoard, msg: int, payload: bytes | None = None, after_s: float = 0.0) -> float:
    """Simulated time the last matching request reached the board (its last byte entered UART0)."""
    hits = [
        t for t, f in board.rx_frames() if f.type == msg and t >= after_s and (payload is None or f.payload == payload)
    ]
    assert hits, f"the board never received {protocol.Msg(msg).name} after {after_s:.3f} s"
    return hits[-1]


def _widths_after(board: SimBoard, t_s: float, n_periods: int = 3) -> dict[int, list]:
    """Per channel, the pulses rising in the n_periods PWM periods after t_s (waits for them)."""
    board.wait_sim_s(t_s + (n_periods + 0.2) * PWM_PERIOD_S)
    return {ch: board.pulses(ch, t_s, t_s + n_periods * PWM_PERIOD_S) for ch in range(6)}


def test_backend_drives_the_pins_through_the_real_protocol(board):
    """HardwareBackend over the pty: handshake (protocol 1.0, 6 servos, 180 ms watchdog), CONFIG,
    SET_TARGETS, heartbeats. Each input's angle appears on the pin of its calibrated channel
    (a permuted channel map) within one control period (50 ms) of the frame reaching the board,
    as a pulse width within 1 us of the calibrated mapping 0..180 deg -> 544..2400 us; heartbeats
    alone hold it for 400 ms (past the 180 ms link watchdog); close() sends the safe pose."""
    channels = (2, 0, 1, 5, 3, 4)
    cal0 = template(reset_settle_s=0.0)
    cal = replace(cal0, servos=tuple(replace(s, channel=c) for s, c in zip(cal0.servos, channels, strict=True)))
    hw = _backend(board, cal)
    try:
        hello = hw.link.hello
        assert (hello.major, hello.minor, hello.n_servos, hello.watchdog_ms) == (1, 0, 6, 180)
        safe = _widths_after(board, _frame_time(board, protocol.Msg.CONFIG))
        for ch, ps in safe.items():  # after CONFIG: the safe pose (90 deg) on every pin
            assert ps and all(abs(p.width_us - deg_to_us_exact(90.0)) <= MAPPING_TOL_US for p in ps), (ch, ps)
        latencies, errors = [], []
        for u in ([0.2, -0.1, 0.25, -0.25, 0.05, 0.15], [0.4, -0.3, 0.1, -0.05, 0.3, -0.1]):
            hw.apply(np.array(u))
            deg = cal.u_to_deg(hw.servo_u)
            board_deg = cal.to_board_order(deg)
            payload = protocol.targets_payload(protocol.deg_to_cdeg(board_deg))
            t_cmd = _frame_time(board, protocol.Msg.SET_TARGETS, payload)
            got = _widths_after(board, t_cmd)
            for i, ch in enumerate(channels):
                want = deg_to_us_exact(deg[i])
                first = next((p for p in got[ch] if abs(p.width_us - want) <= MAPPING_TOL_US), None)
                assert first is not None, f"input {i} (channel {ch}): {want:.2f} us never appeared: {got[ch]}"
                later = [p for p in got[ch] if p.rise_s >= first.rise_s]
                assert all(abs(p.width_us - want) <= MAPPING_TOL_US for p in later), (i, want, later)
                latencies.append(first.rise_s - t_cmd)
                errors += [p.width_us - want for p in later]
        assert max(latencies) <= cal.control_dt_s
        # silence from the host's side except for the link's heartbeats: the targets hold
        t_hold = board.now_s()
        board.wait_sim_s(t_hold + 0.4)
        held = board.pulses(channels[0], t_hold, t_hold + 0.38)
        assert len(held) >= 18 and all(abs(p.width_us - deg_to_us_exact(deg[0])) <= MAPPING_TOL_US for p in held)
        heartbeats = [t for t, f in board.rx_frames() if f.type == protocol.Msg.HEARTBEAT and t > t_hold]
        assert len(heartbeats) >= 2 and hw.link.stats["heartbeats"] >= 2
        assert np.diff([t_hold, *heartbeats]).max() < protocol.WATCHDOG_MS / 1000
        assert hw.link.board_state == protocol.BoardState.ACTIVE
    finally:
        hw.close()
    t_safe = _frame_time(board, protocol.Msg.SAFE)
    back = _widths_after(board, t_safe + PWM_PERIOD_S)
    assert all(ps and abs(p.width_us - deg_to_us_exact(90.0)) <= MAPPING_TOL_US for ps in back.values() for p in ps)
    print(
        f"simavr: new targets on the pins {1e3 * min(latencies):.1f}..{1e3 * max(latencies):.1f} ms after the "
        f"frame; width - calibrated mapping {min(errors):+.3f}..{max(errors):+.3f} us over {len(errors)} pulses"
    )


def test_silence_reaches_the_safe_pose_between_150_and_200_ms(board):
    """No frame after SET_TARGETS: the first pulse at the safe width rises no earlier than 150 ms and
    no later than 200 ms after the last valid frame reached the board, on every pin, for several
    phases of the 20 ms PWM period; the board then refuses targets until SAFE."""
    link = _link(board.port)
    try:
        link.configure(*LIMITS_CDEG)
        safe_us = cdeg_to_us(9000)
        delays = []
        for k, target in enumerate((10000, 8200, 10600, 7900)):
            if k:
                link.safe()
                board.wait_sim_s(board.now_s() + 0.0037 * k)  # another phase of the PWM period
            link.set_targets([target] * 6)
            t_last = _frame_time(board, protocol.Msg.SET_TARGETS, protocol.targets_payload([target] * 6))
            board.wait_sim_s(t_last + 0.25)
            for ch in range(6):
                ps = board.pulses(ch, t_last, t_last + 0.25)
                target_us = cdeg_to_us(target)
                k0 = next(i for i, p in enumerate(ps) if firmware_us(p) == target_us)
                k1 = next(i for i, p in enumerate(ps) if i > k0 and firmware_us(p) == safe_us)
                assert all(firmware_us(p) == target_us for p in ps[k0:k1])
                assert all(firmware_us(p) == safe_us for p in ps[k1:])
                delays.append(ps[k1].rise_s - t_last)
            with pytest.raises(WatchdogTrippedError):
                link.set_targets([target] * 6)
        assert 0.150 <= min(delays) and max(delays) <= 0.200, delays
        print(f"simavr: safe pose on the pins {1e3 * min(delays):.2f}..{1e3 * max(delays):.2f} ms after the last frame")
    finally:
        link.close_port()


def test_watchdog_resets_a_hung_main_loop(sim_build, tmp_path):
    """The test build (-DCONTINUUM_SERVO_TEST_HANG) hangs once ACTIVE: the AVR watchdog (WDTO_250MS)
    resets the MCU 200..300 ms later (MCUSR has WDRF); until then the hardware PWM holds the last
    target, afterwards the pins carry no pulses (limp servos) and the board answers HELLO again,
    unconfigured."""
    with SimBoard(sim_build["harness"], sim_build["elf_hang"], tmp_path / "hang.log") as board:
        link = _link(board.port)
        try:
            link.configure(*LIMITS_CDEG)
            link.set_targets([10000] * 6)
            t_hang = _frame_time(board, protocol.Msg.SET_TARGETS)
            board.wait_sim_s(t_hang + 0.45)
            assert len(board.resets) == 1, board.resets
            t_reset, mcusr = board.resets[0]
            assert mcusr & 0x08, f"MCUSR 0x{mcusr:02x} after the reset: not a watchdog reset (WDRF)"
            assert 0.200 <= t_reset - t_hang <= 0.300
            held = board.pulses(None, t_hang + PWM_PERIOD_S, t_reset)
            assert len(held) >= 6 * 9 and all(firmware_us(p) == cdeg_to_us(10000) for p in held)
            assert board.pulses(None, t_reset) == []
            hello = link.request(protocol.Msg.HELLO, protocol.hello_payload(), expect=protocol.Msg.HELLO_REPLY)
            assert protocol.parse_hello_reply(hello.payload).n_servos == 6
            assert link.status().state == protocol.BoardState.UNCONFIGURED
            board.wait_sim_s(board.now_s() + 0.05)
            assert board.pulses(None, t_reset) == [] and len(board.resets) == 1
        finally:
            link.close_port()
    print(f"simavr: hung loop reset by the AVR watchdog {1e3 * (t_reset - t_hang):.1f} ms after the last frame")


def fuzz_frames(rng: np.random.Generator, n: int) -> list[bytes]:
    """n frames that the board must refuse without acting: CRC-broken (bit flips, truncation,
    random bytes after a start byte, an oversize length byte) or CRC-valid but invalid (wrong
    payload length for the type, unknown type, CONFIG with out-of-range values)."""
    out: list[bytes] = []
    kinds = ("bitflip", "truncated", "random", "oversize", "bad_length", "unknown_type", "bad_config")
    while len(out) < n:
        kind = kinds[len(out) % len(kinds)]
        seq = int(rng.integers(0, 256))
        short = protocol.Msg(int(rng.choice([protocol.Msg.HEARTBEAT, protocol.Msg.SAFE, protocol.Msg.GET_STATUS])))
        good = (
            protocol.encode_frame(seq, protocol.Msg.SET_TARGETS, protocol.targets_payload(rng.integers(2500, 15500, 6)))
            if rng.random() < 0.5
            else protocol.encode_frame(seq, short)
        )
        if kind == "bitflip":
            b = bytearray(good)
            for pos in rng.choice(len(b) * 8, int(rng.integers(1, 4)), replace=False):
                b[pos // 8] ^= 1 << (pos % 8)
            fr = bytes(b)
        elif kind == "truncated":
            fr = good[: int(rng.integers(1, len(good)))]
        elif kind == "random":
            fr = bytes([protocol.START_BYTE]) + rng.integers(0, 256, int(rng.integers(1, 12)), dtype=np.uint8).tobytes()
        elif kind == "oversize":
            fr = bytes([protocol.START_BYTE, int(rng.integers(protocol.MAX_PAYLOAD + 1, 256))]) + good[2:]
        elif kind == "bad_length":
            msg = int(rng.choice([protocol.Msg.SET_TARGETS, protocol.Msg.HEARTBEAT, protocol.Msg.SAFE]))
            ln = int(rng.integers(1, 11)) if msg != protocol.Msg.SET_TARGETS else int(rng.integers(0, 11))
            fr = protocol.encode_frame(seq, msg, rng.integers(0, 256, ln, dtype=np.uint8).tobytes())
        elif kind == "unknown_type":
            t = int(rng.integers(0x07, 0x100))
            fr = protocol.encode_frame(seq, t, rng.integers(0, 256, int(rng.integers(0, 5)), dtype=np.uint8).tobytes())
        else:  # CONFIG with one value out of range: min > safe, max > 180 deg or a zero step
            vals = [[2500, 15500, 9000] for _ in range(6)]
            step, servo, fault = 1750, int(rng.integers(0, 6)), int(rng.integers(0, 3))
            if fault == 0:
                vals[servo][0] = 9500
            elif fault == 1:
                vals[servo][1] = int(rng.integers(18001, 65536))
            else:
                step = 0
            payload = b"".join(struct.pack("<HHH", *v) for v in vals) + struct.pack("<H", step)
            fr = protocol.encode_frame(seq, protocol.Msg.CONFIG, payload)
        if kind in ("bitflip", "truncated", "random", "oversize"):
            try:  # the rare corruption that is still a valid frame is not a fault: draw again
                protocol.decode_frame(fr)
                continue
            except ValueError:
                pass
        out.append(fr)
    return out


def fuzz_stream(rng: np.random.Generator, n: int, per_group: int = 50) -> tuple[bytes, int]:
    """The fuzzed frames in groups, each group followed by 46 zero bytes (which end any frame a
    truncated one left open) and a HEARTBEAT (which keeps the link watchdog fed: a group lasts
    about 50 ms at 115200 baud). Returns the stream and the number of heartbeats in it."""
    frames = fuzz_frames(rng, n)
    parts, hb = [], 0
    for g in range(0, n, per_group):
        parts += frames[g : g + per_group]
        parts.append(bytes(protocol.MAX_PAYLOAD + protocol.OVERHEAD))
        parts.append(protocol.encode_frame(hb & 0xFF, protocol.Msg.HEARTBEAT))
        hb += 1
    return b"".join(parts), hb


def test_10000_fuzzed_frames_change_no_pulse_width(board, core_lib):
    """10,000 fuzzed frames (with heartbeats between groups of 50) reach the ACTIVE board; the host
    build of the protocol core first confirms the stream holds no acceptable command. On the pins no
    pulse changes its whole-microsecond width during the stream or after it, the board stays ACTIVE and
    its counters show only the heartbeats accepted, no actuation beyond the first, and exactly the
    rejections and noise bytes the host build counted."""
    import serial

    stream, n_hb = fuzz_stream(np.random.default_rng(16), N_FUZZ)
    setup = [
        protocol.encode_frame(1, protocol.Msg.HELLO, protocol.hello_payload()),
        protocol.encode_frame(2, protocol.Msg.CONFIG, protocol.config_payload(*LIMITS_CDEG)),
        protocol.encode_frame(
            3, protocol.Msg.SET_TARGETS, protocol.targets_payload([9500, 8800, 10100, 9000, 9300, 8700])
        ),
    ]
    core = CCore(core_lib)
    for fr in setup:
        core.feed(fr, 0)
    out0 = core.out_cdeg.tolist()
    core.feed(stream, 0)
    assert core.rx_ok == 3 + n_hb and core.actuations == 1 and core.out_cdeg.tolist() == out0
    host_rejected, host_noise = core.rx_rejected, core.noise_bytes

    ser = serial.Serial(board.port, 115200, timeout=0.05)
    replies = bytearray()
    done = threading.Event()

    def reader():
        while not done.is_set():
            replies.extend(ser.read(4096))

    th = threading.Thread(target=reader, daemon=True)
    th.start()
    try:
        for fr in setup:
            ser.write(fr)
            board.wait_sim_s(board.now_s() + 0.01)
        t0 = board.last_rx_s()
        before = _widths_after(board, t0 + PWM_PERIOD_S)
        us0 = {ch: {firmware_us(p) for p in ps} for ch, ps in before.items()}
        assert all(len(v) == 1 for v in us0.values()), us0
        ser.write(protocol.encode_frame(4, protocol.Msg.HEARTBEAT))
        t_start = board.now_s()
        ser.write(stream)  # blocks while the pty is full: the board reads at 115200 baud
        ser.flush()
        board.wait_sim_s(board.now_s() + 0.01, timeout_s=120)
        n_rx = len(stream) + sum(len(f) for f in setup) + 6
        deadline = time.monotonic() + 120
        while len(board.rx) < n_rx and time.monotonic() < deadline:
            time.sleep(0.01)
            board.poll()
        t_end = board.last_rx_s()
        ser.write(protocol.encode_frame(5, protocol.Msg.GET_STATUS))
        board.wait_sim_s(t_end + 0.03)
        after = board.pulses(None, t_start, t_end + 0.02)
        n_ch = {ch: len([p for p in after if p.channel == ch]) for ch in range(6)}
        changed = [p for p in after if firmware_us(p) not in us0[p.channel]]
        jitter_us = max(abs(p.width_us - TICK_US - firmware_us(p)) for p in after)
        assert not changed, f"{len(changed)} pulses changed width during the fuzz, e.g. {changed[:3]}"
        assert min(n_ch.values()) >= int((t_end - t_start) / PWM_PERIOD_S) - 1, n_ch
        deadline = time.monotonic() + 5
        status = None
        while status is None and time.monotonic() < deadline:
            frames = protocol.FrameParser(0).feed(bytes(replies), 0)
            status = next((f for f in frames if f.type == protocol.Msg.STATUS), None)
            time.sleep(0.01)
    finally:
        done.set()
        th.join(1)
        ser.close()
    assert status is not None, "no STATUS reply after the fuzz"
    st = protocol.parse_status(status.payload)
    acks = [f for f in frames if f.type == protocol.Msg.ACK]
    assert st.state == protocol.BoardState.ACTIVE and st.actuations == 1 and st.watchdog_trips == 0
    assert st.rx_ok == 3 + n_hb + 2 and len(acks) == 2 + n_hb + 1
    # the binary parses the stream exactly as the host build of its protocol core
    assert (st.rx_rejected, st.noise_bytes) == (host_rejected, host_noise)
    print(
        f"simavr: {N_FUZZ} fuzzed frames ({len(stream)} bytes, {t_end - t_start:.2f} s simulated): "
        f"pulse widths unchanged over {len(after)} pulses (edge jitter {jitter_us:.3f} us); board rejected "
        f"{st.rx_rejected} frames and {st.noise_bytes} noise bytes (host core: the same), actuations {st.actuations}"
    )


def test_host_and_firmware_clamps_hold_on_the_pins(board):
    """Firmware clamp: raw SET_TARGETS outside the configured limits (25..155 deg) are acknowledged
    as clamped and the pins settle at the limit, moving at most max_step (17.5 deg) per frame.
    Host clamp: HardwareBackend.apply(u = +-1) with limits of 70..110 deg sends the limits (the
    board sees nothing to clamp) and the pins carry the limit widths within 1 us."""
    link = _link(board.port)
    try:
        link.configure(*LIMITS_CDEG)
        for target, limit in ((18000, 15500), (0, 2500)):
            flags = [link.set_targets([target] * 6).flags for _ in range(9)]
            assert all(f & 0x01 for f in flags)  # RANGE_CLAMPED on every frame
            assert flags[0] & 0x02  # STEP_LIMITED: the first frame moves max_step only
            t = _frame_time(board, protocol.Msg.SET_TARGETS)
            got = _widths_after(board, t + PWM_PERIOD_S, 2)
            want = deg_to_us_exact(limit / 100)
            assert all(ps and abs(p.width_us - want) <= MAPPING_TOL_US for ps in got.values() for p in ps), got
            assert all(p.width_us < deg_to_us_exact(155.0) + MAPPING_TOL_US for p in board.pulses())
            assert all(p.width_us > deg_to_us_exact(25.0) - MAPPING_TOL_US for p in board.pulses(after_s=t - 0.5))
        link.safe()
    finally:
        link.close_port()
    cal0 = template(reset_settle_s=0.0)
    cal = replace(cal0, servos=tuple(replace(s, min_deg=70.0, max_deg=110.0) for s in cal0.servos))
    hw = _backend(board, cal)
    try:
        for sign, limit in ((1.0, 110.0), (-1.0, 70.0)):
            for _ in range(4):
                hw.apply(np.full(6, sign))
            got = _widths_after(board, _frame_time(board, protocol.Msg.SET_TARGETS) + PWM_PERIOD_S, 2)
            want = deg_to_us_exact(limit)
            assert all(ps and abs(p.width_us - want) <= MAPPING_TOL_US for ps in got.values() for p in ps), got
        assert hw.stats["host_clamped"] >= 8 and hw.link.stats["board_clamped"] == 0
    finally:
        hw.close()
