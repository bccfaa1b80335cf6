"""Protocol: Python and the firmware's C core agree byte for byte; host-side limiting."""

import struct

import numpy as np
import pytest

from continuum_bench.envs.hardware import protocol
from continuum_bench.envs.hardware.ccore import CCore
from continuum_bench.envs.hardware.fake import BoardCore


def config_frame(seq=2, lo=2500, hi=15500, safe=9000, step=1750):
    return protocol.encode_frame(
        seq, protocol.Msg.CONFIG, protocol.config_payload([lo] * 6, [hi] * 6, [safe] * 6, step)
    )


def test_crc16_known_vector(core_lib):
    assert protocol.crc16(b"123456789") == 0x29B1  # CRC-16/CCITT-FALSE check value
    assert CCore(core_lib).crc16(b"123456789") == 0x29B1


def test_python_and_c_encode_identical_frames(core_lib):
    c = CCore(core_lib)
    rng = np.random.default_rng(1)
    for _ in range(300):
        n = int(rng.integers(0, protocol.MAX_PAYLOAD + 1))
        payload = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        seq, t = (int(x) for x in rng.integers(0, 256, 2))
        py = protocol.encode_frame(seq, t, payload)
        assert c.encode(seq, t, payload) == py
        f = protocol.decode_frame(py)
        assert (f.seq, f.type, f.payload) == (seq, t, payload)


def test_session_replies_identical_and_decodable(core_lib):
    """A full session (handshake, config, targets, status) through both cores, reply bytes compared."""
    c, py = CCore(core_lib, 1000), BoardCore(1000)
    frames = [
        protocol.encode_frame(1, protocol.Msg.HELLO, protocol.hello_payload()),
        config_frame(),
        protocol.encode_frame(
            3, protocol.Msg.SET_TARGETS, protocol.targets_payload([9500, 8000, 17000, 100, 9000, 9100])
        ),
        protocol.encode_frame(4, protocol.Msg.HEARTBEAT),
        protocol.encode_frame(5, protocol.Msg.GET_STATUS),
        protocol.encode_frame(6, protocol.Msg.SAFE),
        protocol.encode_frame(7, protocol.Msg.GET_STATUS),
    ]
    parser = protocol.FrameParser()
    replies = []
    for k, fr in enumerate(frames):
        c.feed(fr, 1000 + 10 * k)
        py.feed(fr, 1000 + 10 * k)
        a, b = c.take_tx(), py.take_tx()
        assert a == b, f"frame {k}: C {a.hex()} != Python {b.hex()}"
        replies += parser.feed(a, 0)
    assert [r.seq for r in replies] == [1, 2, 3, 4, 5, 6, 7]
    hello = protocol.parse_hello_reply(replies[0].payload)
    assert (hello.major, hello.n_servos, hello.watchdog_ms) == (1, 6, protocol.WATCHDOG_MS)
    ack = protocol.parse_ack(replies[2].payload)
    assert (
        ack.flags == protocol.FLAG_RANGE_CLAMPED | protocol.FLAG_STEP_LIMITED
        and ack.state == protocol.BoardState.ACTIVE
    )
    # 9500: ok; 8000: ok; 17000 -> range 15500 -> step 9000+1750; 100 -> 2500 -> step 9000-1750
    assert c.out_cdeg.tolist() == [9000, 9000, 9000, 9000, 9000, 9000]  # after SAFE
    st = protocol.parse_status(replies[4].payload)
    assert (st.state, st.rx_ok, st.rx_rejected, st.actuations) == (protocol.BoardState.ACTIVE, 5, 0, 1)


def test_targets_clamped_on_board(core_lib):
    c = CCore(core_lib)
    c.feed(protocol.encode_frame(1, protocol.Msg.HELLO, protocol.hello_payload()) + config_frame(), 0)
    c.feed(
        protocol.encode_frame(
            3, protocol.Msg.SET_TARGETS, protocol.targets_payload([9500, 8000, 17000, 100, 9000, 9100])
        ),
        0,
    )
    assert c.out_cdeg.tolist() == [9500, 8000, 10750, 7250, 9000, 9100]


def test_nacks_agree(core_lib):
    c, py = CCore(core_lib), BoardCore()
    cases = [
        (
            protocol.encode_frame(1, protocol.Msg.SET_TARGETS, protocol.targets_payload([9000] * 6)),
            protocol.Nack.NOT_CONFIGURED,
        ),
        (config_frame(2), protocol.Nack.VERSION),  # CONFIG before HELLO
        (protocol.encode_frame(3, protocol.Msg.HELLO, b"\x01"), protocol.Nack.BAD_LENGTH),
        (protocol.encode_frame(4, 0x42), protocol.Nack.UNKNOWN_TYPE),
        (protocol.encode_frame(5, protocol.Msg.HELLO, protocol.hello_payload()), None),
        (
            protocol.encode_frame(6, protocol.Msg.CONFIG, struct.pack("<18HH", *([9000, 8000, 9500] * 6), 100)),
            protocol.Nack.BAD_VALUE,
        ),
        (protocol.encode_frame(7, protocol.Msg.HEARTBEAT, b"\x00"), protocol.Nack.BAD_LENGTH),
    ]
    for fr, reason in cases:
        c.feed(fr, 0)
        py.feed(fr, 0)
        a, b = c.take_tx(), py.take_tx()
        assert a == b
        reply = protocol.decode_frame(a)
        if reason is None:
            assert reply.type == protocol.Msg.HELLO_REPLY
        else:
            assert reply.type == protocol.Msg.NACK and protocol.parse_nack(reply.payload)[0] == reason
    assert c.actuations == py.actuations == 0
    assert c.rx_rejected == py.rx_rejected == 6


def test_random_streams_cores_agree(core_lib):
    """Mixed valid and corrupted traffic with a random clock: every reply byte and counter equal."""
    rng = np.random.default_rng(7)
    c, py = CCore(core_lib, 0), BoardCore(0)
    t = 0
    valid = [protocol.encode_frame(1, protocol.Msg.HELLO, protocol.hello_payload()), config_frame()]
    for k in range(1500):
        kind = rng.integers(0, 5)
        if kind == 0:
            fr = protocol.encode_frame(
                k & 0xFF, protocol.Msg.SET_TARGETS, protocol.targets_payload(rng.integers(0, 18001, 6))
            )
        elif kind == 1:
            fr = valid[int(rng.integers(0, 2))]
        elif kind == 2:
            fr = rng.integers(0, 256, int(rng.integers(1, 30)), dtype=np.uint8).tobytes()
        elif kind == 3:
            fr = bytearray(
                protocol.encode_frame(k & 0xFF, protocol.Msg.SET_TARGETS, protocol.targets_payload([9000] * 6))
            )
            fr[int(rng.integers(0, len(fr)))] ^= 1 << int(rng.integers(0, 8))
            fr = bytes(fr)
        else:
            fr = protocol.encode_frame(
                k & 0xFF, int(rng.choice([protocol.Msg.HEARTBEAT, protocol.Msg.GET_STATUS, protocol.Msg.SAFE]))
            )
        t += int(rng.integers(0, 60))
        c.feed(fr, t)
        py.feed(fr, t)
        t += int(rng.integers(0, 300))
        c.tick(t)
        py.tick(t)
        assert c.take_tx() == py.take_tx(), f"step {k}"
        assert c.out_cdeg.tolist() == py.out_cdeg.tolist()
        assert c.state == py.state
    for name in ("rx_ok", "rx_rejected", "noise_bytes", "actuations", "watchdog_trips"):
        assert getattr(c, name) == getattr(py, name), name
    assert c.actuations > 100 and c.watchdog_trips > 10 and c.rx_rejected > 100  # all paths exercised


def test_limiter_clamps_and_rejects_nan():
    lim = protocol.CommandLimiter([30.0] * 6, [150.0] * 6, 10.0, [90.0] * 6)
    out, changed = lim.limit([95.0, 200.0, 0.0, 90.0, 91.0, 89.0])
    assert changed and np.allclose(out, [95.0, 100.0, 80.0, 90.0, 91.0, 89.0])
    out, _ = lim.limit([95.0, 200.0, 0.0, 90.0, 91.0, 89.0])
    assert np.allclose(out, [95.0, 110.0, 70.0, 90.0, 91.0, 89.0])
    before = lim.last_deg.copy()
    with pytest.raises(ValueError, match="NaN"):
        lim.limit([np.nan, 90, 90, 90, 90, 90])
    assert np.array_equal(lim.last_deg, before)  # a refused command changes nothing
    with pytest.raises(ValueError, match="shape"):
        lim.limit([90.0] * 5)


def test_payload_validation_messages():
    with pytest.raises(ValueError, match="0..18000"):
        protocol.targets_payload([9000, 9000, 9000, 9000, 9000, 19000])
    with pytest.raises(ValueError, match="integer"):
        protocol.targets_payload(np.full(6, 90.5))
    with pytest.raises(ValueError, match="min <= safe <= max"):
        protocol.config_payload([9000] * 6, [8000] * 6, [8500] * 6, 100)
    with pytest.raises(ValueError, match="CRC"):
        protocol.decode_frame(protocol.encode_frame(1, 1, b"ab")[:-1] + b"\x00")
