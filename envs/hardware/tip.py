"""Tip trackers: where the robot's tip is, in metres in the robot frame, or None.

- `NoTipTracker`: no tracker; `tip_position_m()` is None, the env reports `tip_available=False`
  and a position controller stops with "position control needs a tip measurement".
- `UdpTipTracker`: listens for UDP datagrams of text lines "x y z" (one sample per line, in
  metres or millimetres) from a tracker bridge (MicronTracker, OptiTrack, …) and keeps the newest.
  Malformed lines are counted and dropped, never guessed at.
"""

from __future__ import annotations

import socket
import threading
import time
from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class TipTracker(Protocol):
    def start(self) -> None: ...

    def tip_position_m(self, fresh_after_s: float | None = None) -> np.ndarray | None:
        """Newest tip (3,) m; with fresh_after_s, wait briefly for a sample received after it."""

    def close(self) -> None: ...


class NoTipTracker:
    """No tracker connected: tip observations are absent."""

    reason = (
        "no tip tracker is configured (calibration tip_tracker.kind = 'none'); position control "
        "needs a tracker: set tip_tracker.kind = 'udp' and run a tracker bridge"
    )

    def start(self) -> None:
        pass

    def tip_position_m(self, fresh_after_s: float | None = None) -> None:
        return None

    def close(self) -> None:
        pass


def parse_tip_line(line: str, scale_to_m: float) -> np.ndarray:
    parts = line.replace(",", " ").split()
    if len(parts) != 3:
        raise ValueError(f"expected 'x y z', got {line!r}")
    xyz = np.array([float(p) for p in parts]) * scale_to_m
    if not np.isfinite(xyz).all():
        raise ValueError(f"non-finite tip {line!r}")
    return xyz


class UdpTipTracker:
    def __init__(
        self,
        host: str = "0.0.0.0",
        port: int = 5005,
        units: str = "m",
        stale_after_s: float = 0.5,
        fresh_timeout_s: float = 0.1,
    ):
        if units not in ("m", "mm"):
            raise ValueError(f"units must be 'm' or 'mm', got {units!r}")
        self.host, self.port = host, port
        self.scale_to_m = 1.0 if units == "m" else 1e-3
        self.stale_after_s = stale_after_s
        self.fresh_timeout_s = fresh_timeout_s
        self._cond = threading.Condition()
        self._tip: np.ndarray | None = None
        self._t = -np.inf
        self.counts = {"samples": 0, "malformed": 0, "stale": 0}
        self._sock: socket.socket | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        if self._sock is not None:
            return
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((self.host, self.port))
        except OSError as exc:
            sock.close()
            raise OSError(f"cannot listen for tip samples on udp {self.host}:{self.port}: {exc}") from exc
        sock.settimeout(0.05)
        self._sock = sock
        self.port = sock.getsockname()[1]  # port 0 picks a free one
        self._thread = threading.Thread(target=self._run, name="tip-tracker-udp", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, _ = self._sock.recvfrom(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            for line in data.decode("ascii", errors="replace").splitlines():
                if not line.strip():
                    continue
                try:
                    xyz = parse_tip_line(line, self.scale_to_m)
                except ValueError:
                    with self._cond:
                        self.counts["malformed"] += 1
                    continue
                with self._cond:
                    self._tip, self._t = xyz, time.monotonic()
                    self.counts["samples"] += 1
                    self._cond.notify_all()

    def tip_position_m(self, fresh_after_s: float | None = None) -> np.ndarray | None:
        with self._cond:
            if fresh_after_s is not None:
                deadline = time.monotonic() + self.fresh_timeout_s
                while self._t <= fresh_after_s and time.monotonic() < deadline:
                    self._cond.wait(max(0.0, deadline - time.monotonic()))
            if self._tip is None or time.monotonic() - self._t > self.stale_after_s:
                self.counts["stale"] += 1
                return None
            return self._tip.copy()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def send_tip(sock: socket.socket, address: tuple[str, int], tip_m, units: str = "m") -> None:
    """What a tracker bridge does: one "x y z" line per sample."""
    scale = 1.0 if units == "m" else 1e3
    x, y, z = (float(v) * scale for v in tip_m)
    sock.sendto(f"{x:.9f} {y:.9f} {z:.9f}\n".encode("ascii"), address)


def make_tracker(cal) -> TipTracker:
    if cal.kind == "none":
        return NoTipTracker()
    if cal.kind == "udp":
        return UdpTipTracker(cal.host, cal.port, cal.units, cal.stale_after_s)
    raise ValueError(f"unknown tip tracker kind {cal.kind!r}; use 'none' or 'udp'")
