"""The Backend protocol: what the env needs from a robot, simulated or real (DESIGN.md §3)."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

VIEWS = ("view1", "view2")
N_INPUTS = 6


class SimulationError(RuntimeError):
    """The physics became invalid (a MuJoCo warning fired); reset the env before stepping again."""


@runtime_checkable
class Backend(Protocol):
    """A robot with two cameras and a tip tracker, driven by normalized commands u ∈ [-1, 1]^6."""

    control_dt_s: float
    views: tuple[str, ...]
    image_size_px: int

    def reset(self, seed: int | None = None) -> None:
        """Return to the straight, zero-command pose; reseed the backend's noise."""

    def apply(self, u: np.ndarray) -> None:
        """Hold the (already validated, in-range) command u for one control period."""

    def capture(self) -> dict[str, np.ndarray]:
        """One (H, W, 3) uint8 RGB image per view."""

    def tip_position_m(self) -> np.ndarray | None:
        """Measured tip position (3,) in metres, or None when no tracker is present."""

    def base_pixels(self) -> dict[str, np.ndarray]:
        """Fixed image position of the robot base (p0) per view."""

    def set_obstacle(self, position_m: np.ndarray | None) -> None:
        """Place the obstacle at a world position, or remove it (None)."""

    def obstacle_position_m(self) -> np.ndarray | None:
        """Current obstacle position, or None when there is none."""

    def ground_truth(self) -> dict | None:
        """Simulator-only 3D truth (backbone, camera matrices, contact); None on hardware."""

    def close(self) -> None:
        """Release resources; a hardware backend also moves to its safe pose."""
