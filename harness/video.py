"""Video writing with OpenCV (mp4/mp4v); a failure to open the writer is an error, not a silent skip."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


class VideoWriter:
    def __init__(self, path: str | Path, fps: float, frame_size_wh: tuple[int, int]):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), fps, frame_size_wh)
        if not self._writer.isOpened():
            raise RuntimeError(f"OpenCV could not open a video writer for {self.path} (mp4v codec)")
        self.n_frames = 0

    def write(self, frame_rgb: np.ndarray) -> None:
        self._writer.write(cv2.cvtColor(np.ascontiguousarray(frame_rgb), cv2.COLOR_RGB2BGR))
        self.n_frames += 1

    def close(self) -> None:
        self._writer.release()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
