"""Serial link to the servo board (pyserial): request/reply with retries, heartbeat, safe pose.

Every call is bounded in time: writes have a write timeout, every reply has a deadline and a
fixed number of retries, and a lost port (USB cable pulled, board reset, pty closed) raises
`LinkLostError` after trying to send the safe pose once. The board's own watchdog then puts the
servos in their safe pose within 200 ms of the last valid frame whatever the host does.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

from continuum_bench.envs.hardware import protocol


class LinkError(RuntimeError):
    """Base class of servo-link failures."""


class LinkLostError(LinkError):
    """The serial port went away mid-session."""


class LinkTimeoutError(LinkError):
    """The board did not answer within the deadline and retries."""


class BoardRejectedError(LinkError):
    """The board answered NACK."""

    def __init__(self, msg: str, reason):
        super().__init__(msg)
        self.reason = reason


class WatchdogTrippedError(BoardRejectedError):
    """The board's watchdog moved the servos to the safe pose (no valid frame for 200 ms)."""


@dataclass(frozen=True, kw_only=True)
class LinkConfig:
    port: str
    baud_rate: int = 115200
    reply_timeout_s: float = 0.03  # per attempt; a request + reply takes ~2 ms at 115200 baud
    retries: int = 2  # extra attempts after a timeout
    write_timeout_s: float = 0.1
    heartbeat_period_s: float = 0.05  # send HEARTBEAT when nothing was sent for this long (0: off)
    handshake_timeout_s: float = 3.0  # the Mega reboots when the port opens (~1.5 s bootloader)


def _serial_module():
    try:
        import serial  # pyserial
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise ImportError("the hardware backend needs pyserial: pip install 'continuum-bench[hardware]'") from exc
    return serial


class SerialLink:
    def __init__(self, config: LinkConfig):
        self.config = config
        self._serial = _serial_module()
        self._ser = None
        self._lock = threading.Lock()
        self._seq = 0
        self._parser = protocol.FrameParser(self._now_ms())
        self._last_tx = 0.0
        self._fault: LinkError | None = None
        self._hb_stop = threading.Event()
        self._hb_thread: threading.Thread | None = None
        self.board_state: protocol.BoardState | None = None
        self.hello: protocol.HelloReply | None = None
        self.stats = {"requests": 0, "retries": 0, "heartbeats": 0, "board_clamped": 0, "nacks": 0}

    @staticmethod
    def _now_ms() -> int:
        return int(time.monotonic() * 1000.0) & 0xFFFFFFFF

    # -- lifecycle ---------------------------------------------------------------------------
    def open(self) -> protocol.HelloReply:
        c = self.config
        try:
            self._ser = self._serial.Serial(c.port, c.baud_rate, timeout=0.005, write_timeout=c.write_timeout_s)
        except (self._serial.SerialException, OSError) as exc:
            raise LinkError(
                f"cannot open the servo board's serial port {c.port!r}: {exc}. Is the board "
                "plugged in and the port right (calibration serial_port, or --port)?"
            ) from exc
        deadline = time.monotonic() + c.handshake_timeout_s
        last_exc: Exception | None = None
        while time.monotonic() < deadline:
            try:
                frame = self.request(
                    protocol.Msg.HELLO, protocol.hello_payload(), expect=protocol.Msg.HELLO_REPLY, retries=0
                )
                break
            except LinkTimeoutError as exc:
                last_exc = exc
        else:
            self.close_port()
            raise LinkTimeoutError(
                f"no HELLO reply from {c.port!r} within {c.handshake_timeout_s} s ({last_exc}); "
                "is the continuum_servo sketch flashed (docs/hardware.md, 'Flashing')?"
            )
        hello = protocol.parse_hello_reply(frame.payload)
        if hello.major != protocol.VERSION_MAJOR:
            self.close_port()
            raise protocol.ProtocolError(
                f"board speaks protocol {hello.major}.{hello.minor}, host speaks "
                f"{protocol.VERSION_MAJOR}.{protocol.VERSION_MINOR}; flash the sketch from this version"
            )
        if hello.n_servos != protocol.N_SERVOS:
            self.close_port()
            raise protocol.ProtocolError(f"board drives {hello.n_servos} servos, the robot needs {protocol.N_SERVOS}")
        self.hello = hello
        if c.heartbeat_period_s > 0:
            self._hb_thread = threading.Thread(target=self._heartbeat, name="servo-heartbeat", daemon=True)
            self._hb_thread.start()
        return hello

    def close_port(self) -> None:
        self._hb_stop.set()
        if self._hb_thread is not None and self._hb_thread is not threading.current_thread():
            self._hb_thread.join(timeout=1.0)
        if self._ser is not None:
            try:
                self._ser.close()
            except Exception:  # noqa: BLE001 - closing a dead port may fail; nothing left to do
                pass
            self._ser = None

    @property
    def is_open(self) -> bool:
        return self._ser is not None and self._fault is None

    # -- requests ----------------------------------------------------------------------------
    def _next_seq(self) -> int:
        self._seq = (self._seq + 1) & 0xFF
        return self._seq

    def _lost(self, exc: BaseException) -> LinkLostError:
        """The port failed: try the safe pose once, close, and describe what happened."""
        safe_sent = False
        try:
            if self._ser is not None:
                self._ser.write(protocol.encode_frame(self._next_seq(), protocol.Msg.SAFE))
                self._ser.flush()
                safe_sent = True
        except Exception:  # noqa: BLE001 - the port is already broken
            pass
        ser, self._ser = self._ser, None
        try:
            if ser is not None:
                ser.close()
        except Exception:  # noqa: BLE001
            pass
        err = LinkLostError(
            f"the serial link to the servo board on {self.config.port!r} was lost ({exc}). "
            + ("A safe-pose frame was written. " if safe_sent else "The safe-pose frame could not be sent. ")
            + f"The board moves the servos to its safe pose by itself within {protocol.SAFE_BOUND_MS} ms of the last "
            "valid frame. Reconnect the board and create a new backend."
        )
        self._fault = err
        return err

    def request(
        self, msg: int, payload: bytes = b"", expect: int = protocol.Msg.ACK, retries: int | None = None
    ) -> protocol.Frame:
        """Send one request and return the matching reply (same seq); bounded in time."""
        if self._fault is not None:
            raise self._fault
        if self._ser is None:
            raise LinkError("the servo link is closed")
        retries = self.config.retries if retries is None else retries
        with self._lock:
            return self._request_locked(msg, payload, expect, retries)

    def _request_locked(self, msg: int, payload: bytes, expect: int, retries: int) -> protocol.Frame:
        ser = self._ser
        if ser is None:
            raise self._fault or LinkError("the servo link is closed")
        seq = self._next_seq()
        frame = protocol.encode_frame(seq, msg, payload)
        self.stats["requests"] += 1
        for attempt in range(retries + 1):
            if attempt:
                self.stats["retries"] += 1
            try:
                ser.write(frame)
                self._last_tx = time.monotonic()
                reply = self._read_reply(ser, seq, self._last_tx + self.config.reply_timeout_s)
            except (self._serial.SerialException, OSError) as exc:
                raise self._lost(exc) from exc
            if reply is None:
                continue
            if reply.type == protocol.Msg.NACK:
                reason, state = protocol.parse_nack(reply.payload)
                self.board_state = state
                self.stats["nacks"] += 1
                text = protocol.NACK_TEXT.get(reason, f"reason {reason}")
                cls = WatchdogTrippedError if reason == protocol.Nack.TRIPPED else BoardRejectedError
                raise cls(f"the board rejected {protocol.Msg(msg).name}: {text}", reason)
            if reply.type != expect:
                raise protocol.ProtocolError(
                    f"expected {protocol.Msg(expect).name} for {protocol.Msg(msg).name}, got type 0x{reply.type:02x}"
                )
            if reply.type == protocol.Msg.ACK:
                ack = protocol.parse_ack(reply.payload)
                self.board_state = ack.state
                if ack.clamped:
                    self.stats["board_clamped"] += 1
            return reply
        raise LinkTimeoutError(
            f"no reply to {protocol.Msg(msg).name} from the board on {self.config.port!r} after "
            f"{retries + 1} tries of {self.config.reply_timeout_s * 1000:.0f} ms"
        )

    def _read_reply(self, ser, seq: int, deadline: float) -> protocol.Frame | None:
        while True:
            data = ser.read(max(1, ser.in_waiting))
            if data:
                for f in self._parser.feed(data, self._now_ms()):
                    if f.seq == seq:
                        return f  # replies with other seq numbers are stale (an earlier timeout)
            if time.monotonic() >= deadline:
                return None

    # -- messages ----------------------------------------------------------------------------
    def configure(self, min_cdeg, max_cdeg, safe_cdeg, max_step_cdeg: int) -> None:
        self.request(protocol.Msg.CONFIG, protocol.config_payload(min_cdeg, max_cdeg, safe_cdeg, max_step_cdeg))

    def set_targets(self, targets_cdeg) -> protocol.Ack:
        reply = self.request(protocol.Msg.SET_TARGETS, protocol.targets_payload(targets_cdeg))
        return protocol.parse_ack(reply.payload)

    def safe(self) -> protocol.Ack:
        return protocol.parse_ack(self.request(protocol.Msg.SAFE).payload)

    def status(self) -> protocol.BoardStatus:
        return protocol.parse_status(self.request(protocol.Msg.GET_STATUS, expect=protocol.Msg.STATUS).payload)

    def _heartbeat(self) -> None:
        period = self.config.heartbeat_period_s
        while not self._hb_stop.wait(period / 4):
            if self._fault is not None or self._ser is None:
                return
            if time.monotonic() - self._last_tx < period:
                continue
            if not self._lock.acquire(timeout=period):
                continue
            try:
                if self._ser is None or time.monotonic() - self._last_tx < period:
                    continue
                self._request_locked(protocol.Msg.HEARTBEAT, b"", protocol.Msg.ACK, 0)
                self.stats["heartbeats"] += 1
            except LinkLostError:
                return  # recorded in self._fault; the next request raises it
            except LinkError:
                continue  # a missed heartbeat is not fatal; the board's watchdog has 180 ms
            finally:
                self._lock.release()

    def send_safe_and_close(self) -> bool:
        """Best effort: safe pose, then close. True if the board acknowledged the safe pose."""
        ok = False
        if self._ser is not None and self._fault is None:
            try:
                self.safe()
                ok = True
            except LinkError:
                ok = False
        self.close_port()
        return ok
