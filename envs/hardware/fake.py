"""Hardware stand-ins for tests and `continuum-bench hardware check --fake`.

- `BoardCore`: the firmware's protocol core (protocol_core.c) in Python, rule for rule; the tests
  feed the same byte streams to both and compare every reply byte, counter and output.
- `FakeBoard`: a `BoardCore` behind a pseudo-terminal pair (`os.openpty`); the host opens
  `fake.port` with pyserial exactly as it would open /dev/ttyACM0. A thread serves the link in
  real time (monotonic ms clock), so the 180 ms watchdog runs as on the board.
- `FakeCameraSource`: an OpenCV-capture look-alike (`read() -> (ok, bgr)`) serving frames from a
  callable, at a frame rate, with injectable faults (frozen content, stalls, disconnect).
"""

from __future__ import annotations

import os
import select
import struct
import threading
import time
import tty
from collections.abc import Callable

import numpy as np

from continuum_bench.envs.hardware import protocol


class BoardCore:
    """Python mirror of protocol_core.c (same states, counters and replies)."""

    def __init__(self, now_ms: int = 0):
        self.parser = protocol.FrameParser(now_ms)
        self.handshake_ok = False
        self.min_cdeg = np.full(protocol.N_SERVOS, 9000, np.int64)
        self.max_cdeg = np.full(protocol.N_SERVOS, 9000, np.int64)
        self.safe_cdeg = np.full(protocol.N_SERVOS, 9000, np.int64)
        self.max_step_cdeg = 0
        self.state = protocol.BoardState.UNCONFIGURED
        self.tripped = False
        self.outputs_enabled = False
        self.out_cdeg = np.full(protocol.N_SERVOS, 9000, np.int64)
        self.outputs_version = 0
        self.last_valid_ms = now_ms
        self.rx_ok = 0
        self._nacked = 0
        self.actuations = 0
        self.watchdog_trips = 0
        self.tx = bytearray()
        self.on_outputs: Callable[[BoardCore], None] | None = None  # called when outputs change

    @property
    def rx_rejected(self) -> int:
        return self.parser.rejected + self._nacked

    @property
    def noise_bytes(self) -> int:
        return self.parser.noise_bytes

    def _reply(self, seq: int, t: int, payload: bytes) -> None:
        frame = protocol.encode_frame(seq, t, payload)
        if len(self.tx) + len(frame) <= 128:
            self.tx += frame

    def _nack(self, seq: int, reason: protocol.Nack) -> None:
        self._nacked += 1
        self._reply(seq, protocol.Msg.NACK, bytes([reason, self.state]))

    def _ack(self, seq: int, t: int, flags: int) -> None:
        self._reply(seq, protocol.Msg.ACK, bytes([t, flags, self.state]))

    def _outputs_changed(self) -> None:
        self.outputs_version += 1
        if self.on_outputs is not None:
            self.on_outputs(self)

    def _go_safe(self) -> None:
        self.out_cdeg = self.safe_cdeg.copy()
        self.outputs_enabled = True
        self.state = protocol.BoardState.SAFE
        self._outputs_changed()

    def _handle(self, f: protocol.Frame) -> None:
        n, seq, t, p = len(f.payload), f.seq, f.type, f.payload
        if t == protocol.Msg.HELLO:
            if n != 2:
                return self._nack(seq, protocol.Nack.BAD_LENGTH)
            self.handshake_ok = p[0] == protocol.VERSION_MAJOR
            self.rx_ok += 1
            self._reply(
                seq,
                protocol.Msg.HELLO_REPLY,
                struct.pack(
                    "<BBBH", protocol.VERSION_MAJOR, protocol.VERSION_MINOR, protocol.N_SERVOS, protocol.WATCHDOG_MS
                ),
            )
        elif t == protocol.Msg.CONFIG:
            if n != protocol.CONFIG_LEN:
                return self._nack(seq, protocol.Nack.BAD_LENGTH)
            if not self.handshake_ok:
                return self._nack(seq, protocol.Nack.VERSION)
            vals = struct.unpack(f"<{3 * protocol.N_SERVOS}H", p[: 6 * protocol.N_SERVOS])
            lo, hi, safe = (np.array(vals[i::3], np.int64) for i in range(3))
            if not ((lo <= safe) & (safe <= hi) & (hi <= protocol.ABS_MAX_CDEG)).all():
                return self._nack(seq, protocol.Nack.BAD_VALUE)
            step = struct.unpack("<H", p[6 * protocol.N_SERVOS :])[0]
            if step == 0 or step > protocol.ABS_MAX_CDEG:
                return self._nack(seq, protocol.Nack.BAD_VALUE)
            self.min_cdeg, self.max_cdeg, self.safe_cdeg, self.max_step_cdeg = lo, hi, safe, step
            self.tripped = False
            self._go_safe()
            self.rx_ok += 1
            self._ack(seq, t, 0)
        elif t == protocol.Msg.SET_TARGETS:
            if n != protocol.TARGETS_LEN:
                return self._nack(seq, protocol.Nack.BAD_LENGTH)
            if self.state == protocol.BoardState.UNCONFIGURED:
                return self._nack(seq, protocol.Nack.NOT_CONFIGURED)
            if self.tripped:
                return self._nack(seq, protocol.Nack.TRIPPED)
            target = protocol.parse_targets(p)
            flags = 0
            clipped = np.clip(target, self.min_cdeg, self.max_cdeg)
            if (clipped != target).any():
                flags |= protocol.FLAG_RANGE_CLAMPED
            stepped = self.out_cdeg + np.clip(clipped - self.out_cdeg, -self.max_step_cdeg, self.max_step_cdeg)
            if (stepped != clipped).any():
                flags |= protocol.FLAG_STEP_LIMITED
            self.out_cdeg = stepped
            self.state = protocol.BoardState.ACTIVE
            self.outputs_enabled = True
            self.actuations += 1
            self.rx_ok += 1
            self._outputs_changed()
            self._ack(seq, t, flags)
        elif t == protocol.Msg.HEARTBEAT:
            if n != 0:
                return self._nack(seq, protocol.Nack.BAD_LENGTH)
            self.rx_ok += 1
            self._ack(seq, t, 0)
        elif t == protocol.Msg.SAFE:
            if n != 0:
                return self._nack(seq, protocol.Nack.BAD_LENGTH)
            if self.state != protocol.BoardState.UNCONFIGURED:
                self._go_safe()
            self.tripped = False
            self.rx_ok += 1
            self._ack(seq, t, 0)
        elif t == protocol.Msg.GET_STATUS:
            if n != 0:
                return self._nack(seq, protocol.Nack.BAD_LENGTH)
            self.rx_ok += 1
            self._reply(
                seq,
                protocol.Msg.STATUS,
                struct.pack(
                    "<BIIIIH",
                    self.state,
                    self.rx_ok,
                    self.rx_rejected,
                    self.noise_bytes,
                    self.actuations,
                    self.watchdog_trips,
                ),
            )
        else:
            return self._nack(seq, protocol.Nack.UNKNOWN_TYPE)
        self.last_valid_ms = self.parser.last_byte_ms

    def feed(self, data: bytes, now_ms: int) -> None:
        for b in data:
            frame = self.parser.feed_byte(b, now_ms)
            if frame is not None:
                self._handle(frame)

    def tick(self, now_ms: int) -> None:
        self.parser.tick(now_ms)
        if (
            self.state == protocol.BoardState.ACTIVE
            and ((now_ms - self.last_valid_ms) & 0xFFFFFFFF) >= protocol.WATCHDOG_MS
        ):
            self._go_safe()
            self.tripped = True
            self.watchdog_trips += 1

    def take_tx(self) -> bytes:
        out = bytes(self.tx)
        self.tx.clear()
        return out


def _now_ms() -> int:
    return int(time.monotonic() * 1000.0) & 0xFFFFFFFF


class FakeBoard:
    """A `BoardCore` served over a pty pair in a thread; `port` is the device path for pyserial.

    `vanish()` closes the board's end of the pty, as if the USB cable were pulled: the host's
    next read or write fails. `events` records (time_s, state, out_cdeg) at every output change.
    """

    def __init__(self, on_outputs: Callable[[BoardCore], None] | None = None):
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo or line editing before pyserial configures the port
        self.port = os.ttyname(self._slave)
        self.core = BoardCore(_now_ms())
        self._lock = threading.Lock()
        self.events: list[tuple[float, protocol.BoardState, np.ndarray]] = []
        self._user_cb = on_outputs
        self.core.on_outputs = self._record
        self.rx_log = bytearray()
        self._stop = threading.Event()
        self._vanished = False
        self._thread = threading.Thread(target=self._serve, name="fake-servo-board", daemon=True)
        self._thread.start()

    def _record(self, core: BoardCore) -> None:
        self.events.append((time.monotonic(), core.state, core.out_cdeg.copy()))
        if self._user_cb is not None:
            self._user_cb(core)

    def _serve(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                core = self.core
                # wake exactly at the next deadline (watchdog or inter-byte timeout), at most 10 ms
                wait_ms = 10.0
                now = _now_ms()
                if core.state == protocol.BoardState.ACTIVE:
                    wait_ms = min(wait_ms, protocol.WATCHDOG_MS - ((now - core.last_valid_ms) & 0xFFFFFFFF))
                if core.parser.state != core.parser.HUNT:
                    wait_ms = min(
                        wait_ms, protocol.INTERBYTE_TIMEOUT_MS + 1 - ((now - core.parser.last_byte_ms) & 0xFFFFFFFF)
                    )
            if self._vanished:  # no link any more, but the board is powered: keep its watchdog running
                time.sleep(max(wait_ms, 0.5) / 1000.0)
                with self._lock:
                    self.core.tick(_now_ms())
                    self.core.take_tx()
                continue
            try:
                r, _, _ = select.select([self._master], [], [], max(wait_ms, 0.0) / 1000.0)
            except (OSError, ValueError):
                continue
            data = b""
            if r:
                try:
                    data = os.read(self._master, 4096)
                except OSError:
                    data = b""
            with self._lock:
                now = _now_ms()
                if data:
                    self.rx_log += data
                    self.core.feed(data, now)
                self.core.tick(now)
                out = self.core.take_tx()
            if out:
                try:
                    os.write(self._master, out)
                except OSError:
                    continue

    # -- inspection helpers ------------------------------------------------------------------
    def snapshot(self) -> dict:
        with self._lock:
            c = self.core
            return {
                "state": c.state,
                "out_cdeg": c.out_cdeg.copy(),
                "outputs_enabled": c.outputs_enabled,
                "rx_ok": c.rx_ok,
                "rx_rejected": c.rx_rejected,
                "actuations": c.actuations,
                "watchdog_trips": c.watchdog_trips,
                "tripped": c.tripped,
            }

    def inject(self, data: bytes) -> None:
        """Bytes as if they came from the host (for fault tests)."""
        with self._lock:
            self.core.feed(data, _now_ms())

    def vanish(self) -> None:
        """Pull the USB cable: the host's end of the pty fails with EIO from now on, while the board
        (still powered) keeps running its protocol core and watchdog."""
        with self._lock:
            self._vanished = True
            try:
                os.close(self._master)
            except OSError:
                pass

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        for fd in (self._slave,) if self._vanished else (self._master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class FakeCameraSource:
    """Looks like `cv2.VideoCapture` to `cameras.CameraReader`: `read() -> (ok, BGR image)`.

    `frame_fn(k)` returns the k-th RGB frame. Faults: `freeze()` repeats the last content,
    `stall(seconds)` blocks reads, `disconnect()` makes reads fail.
    """

    def __init__(self, frame_fn: Callable[[int], np.ndarray], fps: float = 30.0):
        self.frame_fn = frame_fn
        self.period_s = 1.0 / fps
        self._k = 0
        self._frozen: np.ndarray | None = None
        self._stall_until = 0.0
        self._connected = True
        self._next_t = time.monotonic()

    @classmethod
    def noise(cls, rng: np.random.Generator, size_px: int = 256, fps: float = 30.0) -> FakeCameraSource:
        """A camera that sees a bright backdrop with sensor noise and a dark vertical bar."""

        def frame(k: int) -> np.ndarray:
            img = np.full((size_px, size_px, 3), 200, np.float32)
            img[size_px // 8 :, size_px // 2 - 3 : size_px // 2 + 3] = 30
            img += rng.normal(0.0, 2.0, (size_px, size_px, 1)).astype(np.float32)
            return np.clip(img, 0, 255).astype(np.uint8)

        return cls(frame, fps)

    def isOpened(self) -> bool:  # noqa: N802 (OpenCV's spelling)
        return self._connected

    def freeze(self) -> None:
        self._frozen = self.frame_fn(self._k)

    def unfreeze(self) -> None:
        self._frozen = None

    def stall(self, seconds: float) -> None:
        self._stall_until = time.monotonic() + seconds

    def disconnect(self) -> None:
        self._connected = False

    def read(self):
        now = time.monotonic()
        if now < self._stall_until:
            time.sleep(min(self._stall_until - now, 0.05))
            return False, None
        if not self._connected:
            time.sleep(0.01)
            return False, None
        self._next_t = max(self._next_t + self.period_s, now)
        time.sleep(max(0.0, self._next_t - now))
        if self._frozen is not None:
            rgb = self._frozen
        else:
            rgb = self.frame_fn(self._k)
            self._k += 1
        return True, np.ascontiguousarray(rgb[..., ::-1])

    def release(self) -> None:
        self._connected = False
