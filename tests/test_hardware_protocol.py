"""Protocol: Python and the firmware's C core agree byte for byte; host-side limiting."""

import struct

import numpy as np
import pytest

from continuum_bench.envs.hardware import protocol as P
from continuum_bench.envs.hardware.ccore import CCore
from continuum_bench.envs.hardware.fake import BoardCore



def config_frame(seq=2, lo=2500, hi=15500, safe=9000, step=1750):
    return P.encode_frame(seq, P.Msg.CONFIG, P.config_payload([lo] * 6, [hi] * 6, [safe] * 6, step))


def test_crc16_known_vector(core_lib):
    assert P.crc16(b"123456789") == 0x29B1  # CRC-16/CCITT-FALSE check value
    assert CCore(core_lib).crc16(b"123456789") == 0x29B1


def test_python_and_c_encode_identical_frames(core_lib):
    c = CCore(core_lib)
    rng = np.random.default_rng(1)
    for _ in range(300):
        n = int(rng.integers(0, P.MAX_PAYLOAD + 1))
        payload = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        seq, t = (int(x) for x in rng.integers(0, 256, 2))
        py = P.encode_frame(seq, t, payload)
        assert c.encode(seq, t, payload) == py
        f = P.decode_frame(py)
        assert (f.seq, f.type, f.payload) == (seq, t, payload)


def test_session_replies_identical_and_decodable(core_lib):
    """A full session (handshake, config, targets, status) through both cores, reply bytes compared."""
    c, py = CCore(core_lib, 1000), BoardCore(1000)
    frames = [P.encode_frame(1, P.Msg.HELLO, P.hello_payload()), config_frame(),
              P.encode_frame(3, P.Msg.SET_TARGETS, P.targets_payload([9500, 8000, 17000, 100, 9000, 9100])),
              P.encode_frame(4, P.Msg.HEARTBEAT), P.encode_frame(5, P.Msg.GET_STATUS),
              P.encode_frame(6, P.Msg.SAFE), P.encode_frame(7, P.Msg.GET_STATUS)]
    parser = P.FrameParser()
    replies = []
    for k, fr in enumerate(frames):
        c.feed(fr, 1000 + 10 * k)
        py.feed(fr, 1000 + 10 * k)
        a, b = c.take_tx(), py.take_tx()
        assert a == b, f"frame {k}: C {a.hex()} != Python {b.hex()}"
        replies += parser.feed(a, 0)
    assert [r.seq for r in replies] == [1, 2, 3, 4, 5, 6, 7]
    hello = P.parse_hello_reply(replies[0].payload)
    assert (hello.major, hello.n_servos, hello.watchdog_ms) == (1, 6, P.WATCHDOG_MS)
    ack = P.parse_ack(replies[2].payload)
    assert ack.flags == P.FLAG_RANGE_CLAMPED | P.FLAG_STEP_LIMITED and ack.state == P.BoardState.ACTIVE
    # 9500: ok; 8000: ok; 17000 -> range 15500 -> step 9000+1750; 100 -> 2500 -> step 9000-1750
    assert c.out_cdeg.tolist() == [9000, 9000, 9000, 9000, 9000, 9000]  # after SAFE
    st = P.parse_status(replies[4].payload)
    assert (st.state, st.rx_ok, st.rx_rejected, st.actuations) == (P.BoardState.ACTIVE, 5, 0, 1)


def test_targets_clamped_on_board(core_lib):
    c = CCore(core_lib)
    c.feed(P.encode_frame(1, P.Msg.HELLO, P.hello_payload()) + config_frame(), 0)
    c.feed(P.encode_frame(3, P.Msg.SET_TARGETS, P.targets_payload([9500, 8000, 17000, 100, 9000, 9100])), 0)
    assert c.out_cdeg.tolist() == [9500, 8000, 10750, 7250, 9000, 9100]


def test_nacks_agree(core_lib):
    c, py = CCore(core_lib), BoardCore()
    cases = [
        (P.encode_frame(1, P.Msg.SET_TARGETS, P.targets_payload([9000] * 6)), P.Nack.NOT_CONFIGURED),
        (config_frame(2), P.Nack.VERSION),  # CONFIG before HELLO
        (P.encode_frame(3, P.Msg.HELLO, b"\x01"), P.Nack.BAD_LENGTH),
        (P.encode_frame(4, 0x42), P.Nack.UNKNOWN_TYPE),
        (P.encode_frame(5, P.Msg.HELLO, P.hello_payload()), None),
        (P.encode_frame(6, P.Msg.CONFIG, struct.pack("<18HH", *([9000, 8000, 9500] * 6), 100)), P.Nack.BAD_VALUE),
        (P.encode_frame(7, P.Msg.HEARTBEAT, b"\x00"), P.Nack.BAD_LENGTH),
    ]
    for fr, reason in cases:
        c.feed(fr, 0)
        py.feed(fr, 0)
        a, b = c.take_tx(), py.take_tx()
        assert a == b
        reply = P.decode_frame(a)
        if reason is None:
            assert reply.type == P.Msg.HELLO_REPLY
        else:
            assert reply.type == P.Msg.NACK and P.parse_nack(reply.payload)[0] == reason
    assert c.actuations == py.actuations == 0
    assert c.rx_rejected == py.rx_rejected == 6


def test_random_streams_cores_agree(core_lib):
    """Mixed valid and corrupted traffic with a random clock: every reply byte and counter equal."""
    rng = np.random.default_rng(7)
    c, py = CCore(core_lib, 0), BoardCore(0)
    t = 0
    valid = [P.encode_frame(1, P.Msg.HELLO, P.hello_payload()), config_frame()]
    for k in range(1500):
        kind = rng.integers(0, 5)
        if kind == 0:
            fr = P.encode_frame(k & 0xFF, P.Msg.SET_TARGETS, P.targets_payload(rng.integers(0, 18001, 6)))
        elif kind == 1:
            fr = valid[int(rng.integers(0, 2))]
        elif kind == 2:
            fr = rng.integers(0, 256, int(rng.integers(1, 30)), dtype=np.uint8).tobytes()
        elif kind == 3:
            fr = bytearray(P.encode_frame(k & 0xFF, P.Msg.SET_TARGETS, P.targets_payload([9000] * 6)))
            fr[int(rng.integers(0, len(fr)))] ^= 1 << int(rng.integers(0, 8))
            fr = bytes(fr)
        else:
            fr = P.encode_frame(k & 0xFF, int(rng.choice([P.Msg.HEARTBEAT, P.Msg.GET_STATUS, P.Msg.SAFE])))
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
    lim = P.CommandLimiter([30.0] * 6, [150.0] * 6, 10.0, [90.0] * 6)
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
        P.targets_payload([9000, 9000, 9000, 9000, 9000, 19000])
    with pytest.raises(ValueError, match="integer"):
        P.targets_payload(np.full(6, 90.5))
    with pytest.raises(ValueError, match="min <= safe <= max"):
        P.config_payload([9000] * 6, [8000] * 6, [8500] * 6, 100)
    with pytest.raises(ValueError, match="CRC"):
        P.decode_frame(P.encode_frame(1, 1, b"ab")[:-1] + b"\x00")
