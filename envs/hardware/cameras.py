"""Both cameras: OpenCV capture in background threads that keep the latest frame and its time.

`capture(fresh_after_s)` returns, per view, the first frame whose host receive time is after
`fresh_after_s` (the end of the last control period), waiting up to `fresh_timeout_s`. It raises
`CameraError` (with the view and what went wrong) when a camera delivers nothing new in time
(stale: unplugged, stalled driver) or when its content has been byte-identical for
`frozen_after_frames` frames (frozen: a driver that repeats its buffer; real sensors always have
noise). Every event is also counted in `report()`.
"""

from __future__ import annotations

import threading
import time
import zlib
from collections.abc import Mapping
from dataclasses import dataclass

import cv2
import numpy as np


class CameraError(RuntimeError):
    """A camera view is stale, frozen or disconnected."""


@dataclass(frozen=True, kw_only=True)
class CameraConfig:
    width_px: int = 256
    height_px: int = 256
    fresh_timeout_s: float = 0.5  # capture() waits this long for a frame newer than the period end
    frozen_after_frames: int = 15  # identical consecutive frames that count as frozen (0: no check)
    failures_before_error: int = 30  # consecutive failed reads before the view counts as disconnected


class CameraReader:
    """One camera read continuously in a thread; the newest RGB frame with its receive time."""

    def __init__(self, view: str, source, config: CameraConfig):
        self.view = view
        self.source = source
        self.config = config
        self._cond = threading.Condition()
        self._frame: np.ndarray | None = None
        self._t = -np.inf
        self._seq = 0
        self._last_crc: int | None = None
        self.identical_run = 0
        self.failures_in_row = 0
        self.counts = {"frames": 0, "failed_reads": 0, "stale_events": 0, "frozen_events": 0, "resized": 0}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"camera-{view}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        c = self.config
        while not self._stop.is_set():
            t_src = None
            try:
                if hasattr(self.source, "read_timestamped"):  # sources that know their capture time
                    ok, bgr, t_src = self.source.read_timestamped()
                else:
                    ok, bgr = self.source.read()
            except Exception:  # noqa: BLE001 - a driver error counts as a failed read
                ok, bgr = False, None
            t = time.monotonic() if t_src is None else t_src
            if not ok or bgr is None:
                with self._cond:
                    self.counts["failed_reads"] += 1
                    self.failures_in_row += 1
                if self.failures_in_row > 3:
                    time.sleep(0.005)
                continue
            if bgr.shape[:2] != (c.height_px, c.width_px):
                bgr = cv2.resize(bgr, (c.width_px, c.height_px), interpolation=cv2.INTER_AREA)
                self.counts["resized"] += 1
            rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            crc = zlib.crc32(rgb.tobytes())
            with self._cond:
                self.identical_run = self.identical_run + 1 if crc == self._last_crc else 0
                self._last_crc = crc
                self._frame, self._t = rgb, t
                self._seq += 1
                self.failures_in_row = 0
                self.counts["frames"] += 1
                self._cond.notify_all()

    def latest(self) -> tuple[np.ndarray | None, float, int]:
        with self._cond:
            return self._frame, self._t, self._seq

    def wait_fresh(self, fresh_after_s: float, timeout_s: float) -> np.ndarray:
        c = self.config
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._t <= fresh_after_s:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    self.counts["stale_events"] += 1
                    age = time.monotonic() - self._t if self._frame is not None else None
                    what = "no frame at all" if age is None else f"the newest frame is {age:.2f} s old"
                    if self.failures_in_row >= c.failures_before_error:
                        what += f" and the last {self.failures_in_row} reads failed (disconnected?)"
                    raise CameraError(
                        f"{self.view}: no fresh frame within {timeout_s:.2f} s after the control "
                        f"period ended ({what}); check the camera cable and device id"
                    )
                self._cond.wait(remaining)
            if c.frozen_after_frames and self.identical_run >= c.frozen_after_frames:
                self.counts["frozen_events"] += 1
                raise CameraError(
                    f"{self.view}: the last {self.identical_run + 1} frames are byte-identical "
                    "(frozen driver buffer?); a live camera always shows sensor noise"
                )
            return self._frame.copy()

    def close(self) -> None:
        self._stop.set()
        try:
            self.source.release()
        except Exception:  # noqa: BLE001
            pass
        self._thread.join(timeout=1.0)


def open_opencv_camera(device, width_px: int, height_px: int, fps: float):
    cap = cv2.VideoCapture(device)
    if not cap.isOpened():
        raise CameraError(
            f"cannot open camera device {device!r} (OpenCV VideoCapture); check the calibration's "
            "cameras[].device and that no other program holds the camera"
        )
    cap.set(cv2.CAP_PROP_FRAME_WIDTH, width_px)
    cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height_px)
    cap.set(cv2.CAP_PROP_FPS, fps)
    cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
    return cap


def threshold_lut(view_threshold: int, encoder_threshold: int) -> np.ndarray | None:
    """Piecewise-linear gray map sending the view's threshold onto the encoder's (None: identity)."""
    if view_threshold == encoder_threshold:
        return None
    x = np.arange(256, dtype=np.float64)
    lo = x * encoder_threshold / view_threshold
    hi = encoder_threshold + (x - view_threshold) * (255 - encoder_threshold) / (255 - view_threshold)
    return np.clip(np.rint(np.where(x < view_threshold, lo, hi)), 0, 255).astype(np.uint8)


class CameraSet:
    """Readers for every view, plus the per-view gray map that applies the calibrated thresholds."""

    def __init__(
        self,
        sources: Mapping[str, object],
        config: CameraConfig = CameraConfig(),
        luts: Mapping[str, np.ndarray | None] | None = None,
    ):
        self.config = config
        self.views = tuple(sources)
        self._luts = dict(luts or {})
        self.readers: dict[str, CameraReader] = {}
        try:
            for v, src in sources.items():
                self.readers[v] = CameraReader(v, src, config)
        except Exception:
            self.close()
            raise

    def capture(self, fresh_after_s: float) -> dict[str, np.ndarray]:
        out = {}
        for v in self.views:
            img = self.readers[v].wait_fresh(fresh_after_s, self.config.fresh_timeout_s)
            lut = self._luts.get(v)
            out[v] = img if lut is None else cv2.LUT(img, lut)
        return out

    def report(self) -> dict:
        now = time.monotonic()
        rep = {}
        for v, r in self.readers.items():
            frame, t, _ = r.latest()
            rep[v] = dict(r.counts, age_s=None if frame is None else now - t, identical_run=r.identical_run)
        return rep

    def close(self) -> None:
        for r in self.readers.values():
            r.close()
