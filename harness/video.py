"""Video writing: H.264 MP4 (libx264, yuv420p, the format browsers play) through imageio-ffmpeg.

imageio-ffmpeg ships its own ffmpeg binary, so nothing needs to be installed on the system. A
writer that cannot start, or a frame of the wrong size, is an error, not a silent skip.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

CODEC = "libx264"
CRF = 23  # libx264's default quality


class VideoWriter:
    """Write RGB frames to an H.264 MP4 file.

    Args:
        path: the .mp4 file (its folder is created).
        fps: frames per second.
        frame_size_wh: (width, height) px of every frame; both must be even (yuv420p).

    Raises:
        ValueError: odd or non-positive frame size, non-positive fps.
        RuntimeError: ffmpeg could not start or failed while writing.
    """

    def __init__(self, path: str | Path, fps: float, frame_size_wh: tuple[int, int]):
        import imageio_ffmpeg

        w, h = (int(v) for v in frame_size_wh)
        if w <= 0 or h <= 0 or w % 2 or h % 2:
            raise ValueError(f"H.264 (yuv420p) needs a positive, even frame size, got {w}x{h}")
        if not fps > 0:
            raise ValueError(f"fps must be > 0, got {fps}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.size_wh = (w, h)
        self.n_frames = 0
        self._writer = imageio_ffmpeg.write_frames(
            str(self.path),
            self.size_wh,
            fps=float(fps),
            codec=CODEC,
            pix_fmt_in="rgb24",
            pix_fmt_out="yuv420p",
            macro_block_size=1,  # the size is kept as given (even, checked above)
            quality=None,
            output_params=["-crf", str(CRF), "-preset", "veryfast", "-movflags", "+faststart"],
            ffmpeg_log_level="error",
        )
        try:
            self._writer.send(None)  # starts ffmpeg
        except Exception as exc:  # noqa: BLE001  (ffmpeg start-up fails in many ways)
            raise RuntimeError(f"could not start ffmpeg ({CODEC}) for {self.path}: {exc}") from exc

    def write(self, frame_rgb: np.ndarray) -> None:
        """Append one (height, width, 3) uint8 RGB frame."""
        frame = np.ascontiguousarray(frame_rgb)
        w, h = self.size_wh
        if frame.shape != (h, w, 3) or frame.dtype != np.uint8:
            raise ValueError(f"expected a ({h}, {w}, 3) uint8 frame, got {frame.shape} {frame.dtype}")
        try:
            self._writer.send(frame)
        except Exception as exc:  # noqa: BLE001
            raise RuntimeError(f"ffmpeg failed while writing {self.path}: {exc}") from exc
        self.n_frames += 1

    def close(self) -> None:
        """Finish the file (idempotent)."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
