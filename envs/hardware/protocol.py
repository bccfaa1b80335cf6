"""The servo-board protocol, host side: framing, CRC-16, messages and command limiting.

Byte-for-byte the protocol of assets/firmware/continuum_servo/protocol_core.h (the tests compile
that C core on the host and hold the two together). All multi-byte fields are little-endian.

    frame  = 0xA5 | len | seq | type | payload[len] | crc lo | crc hi
    crc    = CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF) over len, seq, type, payload
    len    ≤ 40

Requests (host -> board), each answered with a reply carrying the same seq:
    HELLO       [major, minor]                                   -> HELLO_REPLY
    CONFIG      6 × [min u16, max u16, safe u16] cdeg, step u16  -> ACK   (enters SAFE)
    SET_TARGETS 6 × u16 cdeg (board channel order)               -> ACK   (enters ACTIVE)
    HEARTBEAT   []                                               -> ACK   (feeds the watchdog)
    SAFE        []                                               -> ACK   (safe pose, clears latch)
    GET_STATUS  []                                               -> STATUS
Replies: HELLO_REPLY [major, minor, n_servos, watchdog_ms u16], ACK [type, flags, state],
NACK [reason, state], STATUS [state, rx_ok u32, rx_rejected u32, noise_bytes u32,
actuations u32, watchdog_trips u16]. Angles are centi-degrees (0..18000) of the servo horn.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

START_BYTE = 0xA5
VERSION_MAJOR = 1
VERSION_MINOR = 0
MAX_PAYLOAD = 40
OVERHEAD = 6
N_SERVOS = 6
WATCHDOG_MS = 180  # the board's silence timeout; with its loop latency inside the 200 ms bound
SAFE_BOUND_MS = 200  # the guarantee: safe pose commanded within this long after the last frame
INTERBYTE_TIMEOUT_MS = 20
ABS_MAX_CDEG = 18000
CONFIG_LEN = N_SERVOS * 6 + 2
TARGETS_LEN = N_SERVOS * 2
STATUS_LEN = 19


class Msg(IntEnum):
    HELLO = 0x01
    CONFIG = 0x02
    SET_TARGETS = 0x03
    HEARTBEAT = 0x04
    SAFE = 0x05
    GET_STATUS = 0x06
    HELLO_REPLY = 0x81
    ACK = 0x82
    NACK = 0x83
    STATUS = 0x84


class Nack(IntEnum):
    UNKNOWN_TYPE = 1
    BAD_LENGTH = 2
    BAD_VALUE = 3
    NOT_CONFIGURED = 4
    TRIPPED = 5
    VERSION = 6


NACK_TEXT = {
    Nack.UNKNOWN_TYPE: "unknown message type",
    Nack.BAD_LENGTH: "wrong payload length for the message type",
    Nack.BAD_VALUE: "configuration values out of range (need min <= safe <= max <= 180 deg, step > 0)",
    Nack.NOT_CONFIGURED: "the board has no configuration yet (send CONFIG after the handshake)",
    Nack.TRIPPED: "the board's link watchdog moved the servos to the safe pose; send SAFE (reset()) first",
    Nack.VERSION: "no successful version handshake",
}


class BoardState(IntEnum):
    UNCONFIGURED = 0
    SAFE = 1
    ACTIVE = 2


class Reject(IntEnum):
    """Why the parser dropped a candidate frame (never answered, only counted)."""

    CRC = 1
    OVERSIZE = 2
    TRUNCATED = 3


FLAG_RANGE_CLAMPED = 0x01
FLAG_STEP_LIMITED = 0x02


class ProtocolError(RuntimeError):
    """A reply that does not fit the protocol (wrong length, version, unexpected type)."""


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no final xor."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def encode_frame(seq: int, msg_type: int, payload: bytes = b"") -> bytes:
    if not 0 <= seq <= 255:
        raise ValueError(f"seq must be 0..255, got {seq}")
    if not 0 <= msg_type <= 255:
        raise ValueError(f"message type must be 0..255, got {msg_type}")
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"payload of {len(payload)} bytes exceeds the maximum of {MAX_PAYLOAD}")
    body = bytes([len(payload), seq, msg_type]) + bytes(payload)
    return bytes([START_BYTE]) + body + struct.pack("<H", crc16(body))


@dataclass(frozen=True)
class Frame:
    seq: int
    type: int
    payload: bytes


def decode_frame(data: bytes) -> Frame:
    """Decode exactly one complete frame; ValueError says what is wrong."""
    if len(data) < OVERHEAD:
        raise ValueError(f"frame too short: {len(data)} bytes, need at least {OVERHEAD}")
    if data[0] != START_BYTE:
        raise ValueError(f"bad start byte 0x{data[0]:02x}")
    n = data[1]
    if n > MAX_PAYLOAD:
        raise ValueError(f"payload length {n} exceeds {MAX_PAYLOAD}")
    if len(data) != n + OVERHEAD:
        raise ValueError(f"frame length {len(data)} does not match its length byte ({n + OVERHEAD})")
    crc = struct.unpack("<H", data[-2:])[0]
    if crc != crc16(data[1:-2]):
        raise ValueError("CRC mismatch")
    return Frame(seq=data[2], type=data[3], payload=bytes(data[4:-2]))


class FrameParser:
    """Incremental parser with the board's rules (resync on start byte, inter-byte timeout).

    The host uses it on the reply stream; `fake.BoardCore` uses it on the request stream.
    """

    HUNT, LEN, SEQ, TYPE, PAYLOAD, CRC_LO, CRC_HI = range(7)

    def __init__(self, now_ms: int = 0):
        self.state = self.HUNT
        self.buf = bytearray()
        self.last_byte_ms = now_ms
        self.rejected = 0
        self.noise_bytes = 0
        self.last_reject: Reject | None = None

    def _reject(self, reason: Reject) -> None:
        self.rejected += 1
        self.last_reject = reason
        self.state = self.HUNT
        self.buf = bytearray()

    def _timed_out(self, now_ms: int) -> bool:
        return self.state != self.HUNT and ((now_ms - self.last_byte_ms) & 0xFFFFFFFF) > INTERBYTE_TIMEOUT_MS

    def tick(self, now_ms: int) -> None:
        if self._timed_out(now_ms):
            self._reject(Reject.TRUNCATED)

    def feed_byte(self, byte: int, now_ms: int) -> Frame | None:
        if self._timed_out(now_ms):
            self._reject(Reject.TRUNCATED)
        self.last_byte_ms = now_ms
        s = self.state
        if s == self.HUNT:
            if byte == START_BYTE:
                self.buf = bytearray([byte])
                self.state = self.LEN
            else:
                self.noise_bytes += 1
        elif s == self.LEN:
            if byte > MAX_PAYLOAD:
                self._reject(Reject.OVERSIZE)
                if byte == START_BYTE:
                    self.buf = bytearray([byte])
                    self.state = self.LEN
            else:
                self.buf.append(byte)
                self.state = self.SEQ
        elif s == self.SEQ:
            self.buf.append(byte)
            self.state = self.TYPE
        elif s == self.TYPE:
            self.buf.append(byte)
            self.state = self.PAYLOAD if self.buf[1] else self.CRC_LO
        elif s == self.PAYLOAD:
            self.buf.append(byte)
            if len(self.buf) == 4 + self.buf[1]:
                self.state = self.CRC_LO
        elif s == self.CRC_LO:
            self.buf.append(byte)
            self.state = self.CRC_HI
        else:
            self.buf.append(byte)
            n = self.buf[1]
            if crc16(bytes(self.buf[1 : 4 + n])) != (self.buf[4 + n] | (self.buf[5 + n] << 8)):
                self._reject(Reject.CRC)
                return None
            frame = Frame(seq=self.buf[2], type=self.buf[3], payload=bytes(self.buf[4 : 4 + n]))
            self.state = self.HUNT
            self.buf = bytearray()
            return frame
        return None

    def feed(self, data: bytes, now_ms: int) -> list[Frame]:
        out = []
        for b in data:
            f = self.feed_byte(b, now_ms)
            if f is not None:
                out.append(f)
        return out


# -- payloads ------------------------------------------------------------------------------
def hello_payload(major: int = VERSION_MAJOR, minor: int = VERSION_MINOR) -> bytes:
    return bytes([major, minor])


@dataclass(frozen=True)
class HelloReply:
    major: int
    minor: int
    n_servos: int
    watchdog_ms: int


def parse_hello_reply(payload: bytes) -> HelloReply:
    if len(payload) != 5:
        raise ProtocolError(f"HELLO_REPLY must carry 5 bytes, got {len(payload)}")
    major, minor, n, wd = struct.unpack("<BBBH", payload)
    return HelloReply(major=major, minor=minor, n_servos=n, watchdog_ms=wd)


def _cdeg_array(values, name: str) -> np.ndarray:
    a = np.asarray(values)
    if a.shape != (N_SERVOS,):
        raise ValueError(f"{name} must have {N_SERVOS} entries, got shape {a.shape}")
    if not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"{name} must be integer centi-degrees, got dtype {a.dtype}")
    if (a < 0).any() or (a > ABS_MAX_CDEG).any():
        raise ValueError(f"{name} must lie in 0..{ABS_MAX_CDEG} cdeg, got {a.tolist()}")
    return a.astype(np.int64)


def config_payload(min_cdeg, max_cdeg, safe_cdeg, max_step_cdeg: int) -> bytes:
    lo, hi, safe = (
        _cdeg_array(v, n) for v, n in ((min_cdeg, "min_cdeg"), (max_cdeg, "max_cdeg"), (safe_cdeg, "safe_cdeg"))
    )
    if not ((lo <= safe) & (safe <= hi)).all():
        raise ValueError(
            f"need min <= safe <= max per servo, got min={lo.tolist()} safe={safe.tolist()} max={hi.tolist()}"
        )
    if not 0 < int(max_step_cdeg) <= ABS_MAX_CDEG:
        raise ValueError(f"max_step_cdeg must be 1..{ABS_MAX_CDEG}, got {max_step_cdeg}")
    out = b"".join(struct.pack("<HHH", int(a), int(b), int(c)) for a, b, c in zip(lo, hi, safe))
    return out + struct.pack("<H", int(max_step_cdeg))


def targets_payload(targets_cdeg) -> bytes:
    t = _cdeg_array(targets_cdeg, "targets_cdeg")
    return struct.pack(f"<{N_SERVOS}H", *(int(x) for x in t))


def parse_targets(payload: bytes) -> np.ndarray:
    if len(payload) != TARGETS_LEN:
        raise ProtocolError(f"SET_TARGETS must carry {TARGETS_LEN} bytes, got {len(payload)}")
    return np.array(struct.unpack(f"<{N_SERVOS}H", payload), dtype=np.int64)


@dataclass(frozen=True)
class Ack:
    acked_type: int
    flags: int
    state: BoardState

    @property
    def clamped(self) -> bool:
        return bool(self.flags & (FLAG_RANGE_CLAMPED | FLAG_STEP_LIMITED))


def parse_ack(payload: bytes) -> Ack:
    if len(payload) != 3:
        raise ProtocolError(f"ACK must carry 3 bytes, got {len(payload)}")
    return Ack(acked_type=payload[0], flags=payload[1], state=BoardState(payload[2]))


def parse_nack(payload: bytes) -> tuple[Nack | int, BoardState]:
    if len(payload) != 2:
        raise ProtocolError(f"NACK must carry 2 bytes, got {len(payload)}")
    try:
        reason: Nack | int = Nack(payload[0])
    except ValueError:
        reason = payload[0]
    return reason, BoardState(payload[1])


@dataclass(frozen=True)
class BoardStatus:
    state: BoardState
    rx_ok: int
    rx_rejected: int
    noise_bytes: int
    actuations: int
    watchdog_trips: int


def parse_status(payload: bytes) -> BoardStatus:
    if len(payload) != STATUS_LEN:
        raise ProtocolError(f"STATUS must carry {STATUS_LEN} bytes, got {len(payload)}")
    st, ok, rej, noise, act, trips = struct.unpack("<BIIIIH", payload)
    return BoardStatus(
        state=BoardState(st), rx_ok=ok, rx_rejected=rej, noise_bytes=noise, actuations=act, watchdog_trips=trips
    )


# -- host-side command limiting ------------------------------------------------------------
class CommandLimiter:
    """Host-side clamp of servo angles: calibrated limits and a maximum change per period.

    Works in degrees per servo (input order); `limit(deg)` returns the clamped angles and
    remembers them as the reference for the next period's change limit.
    """

    def __init__(self, min_deg, max_deg, max_step_deg: float, start_deg):
        self.min_deg = np.asarray(min_deg, dtype=np.float64)
        self.max_deg = np.asarray(max_deg, dtype=np.float64)
        self.max_step_deg = float(max_step_deg)
        if self.min_deg.shape != (N_SERVOS,) or self.max_deg.shape != (N_SERVOS,):
            raise ValueError(f"limits must have {N_SERVOS} entries")
        if not (self.min_deg <= self.max_deg).all():
            raise ValueError(f"min_deg must not exceed max_deg: {self.min_deg.tolist()} / {self.max_deg.tolist()}")
        if not self.max_step_deg > 0:
            raise ValueError(f"max_step_deg must be > 0, got {max_step_deg}")
        self.reset(start_deg)

    def reset(self, current_deg) -> None:
        cur = np.asarray(current_deg, dtype=np.float64)
        if cur.shape != (N_SERVOS,) or not np.isfinite(cur).all():
            raise ValueError(f"current angles must be {N_SERVOS} finite numbers, got {current_deg!r}")
        self.last_deg = np.clip(cur, self.min_deg, self.max_deg)

    def limit(self, target_deg) -> tuple[np.ndarray, bool]:
        t = np.asarray(target_deg, dtype=np.float64)
        if t.shape != (N_SERVOS,):
            raise ValueError(f"servo targets must have shape ({N_SERVOS},), got {t.shape}")
        if not np.isfinite(t).all():
            raise ValueError(f"servo targets contain NaN or inf: {t.tolist()}; nothing was sent to the board")
        clipped = np.clip(t, self.min_deg, self.max_deg)
        stepped = self.last_deg + np.clip(clipped - self.last_deg, -self.max_step_deg, self.max_step_deg)
        self.last_deg = stepped
        changed = bool(np.any(np.abs(stepped - t) > 1e-12))
        return stepped.copy(), changed


def deg_to_cdeg(deg: np.ndarray) -> np.ndarray:
    d = np.asarray(deg, dtype=np.float64)
    if not np.isfinite(d).all():
        raise ValueError(f"angles contain NaN or inf: {d.tolist()}")
    return np.clip(np.rint(d * 100.0), 0, ABS_MAX_CDEG).astype(np.int64)
