"""The robot interfaces: `Backend` (what the env needs from any robot) and `SimBackend` (simulator only).

Like lerobot's `Robot`, a backend is a typed boundary: the env calls only the members declared
here, and the task builders that place obstacles from 3D truth need a `SimBackend`. Dimensions
and the `GroundTruth` record come from continuum_bench.contracts.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from continuum_bench.contracts import GroundTruth


class SimulationError(RuntimeError):
    """The physics became invalid (a MuJoCo warning fired); reset the env before stepping again."""


@runtime_checkable
class Backend(Protocol):
    """A robot with two cameras and a tip tracker, driven by normalized commands u ∈ [-1, 1]^6.

    Attributes:
        control_dt_s: control period in seconds; `apply` holds a command this long.
        views: camera names, VIEWS order.
        image_size_px: width = height of every camera image.
    """

    control_dt_s: float
    views: tuple[str, ...]
    image_size_px: int

    def reset(self, seed: int | None = None) -> None:
        """Return to the straight, zero-command pose; reseed the backend's noise."""

    def apply(self, u: np.ndarray) -> None:
        """Hold the (already validated, in-range) command u (6,) for one control period."""

    def capture(self) -> dict[str, np.ndarray]:
        """One (H, W, 3) uint8 RGB image per view, as the controller sees it (with sensor noise)."""

    def render_clean(self) -> dict[str, np.ndarray]:
        """Images for display: noise-free where the backend can make them, else `capture()`."""

    def tip_position_m(self) -> np.ndarray | None:
        """Measured tip position (3,) in metres, or None when no tracker is present."""

    def base_pixels(self) -> dict[str, np.ndarray]:
        """Fixed image position (2,) px of the robot base (p0) per view."""

    def set_obstacle(self, position_m: np.ndarray | None) -> None:
        """Place the obstacle at a world position (3,) m, or remove it (None)."""

    def obstacle_position_m(self) -> np.ndarray | None:
        """Current obstacle position (3,) m, or None when there is none."""

    def ground_truth(self) -> GroundTruth | None:
        """Simulator-only 3D truth; None on hardware."""

    def close(self) -> None:
        """Release resources; a hardware backend also moves to its safe pose."""


@runtime_checkable
class SimBackend(Backend, Protocol):
    """A simulated robot: ground truth always available, plus what the obstacle tasks and the oracle use."""

    obstacle_radius_m: float

    def ground_truth(self) -> GroundTruth:
        """3D truth at the current instant (never None)."""

    def camera_matrices(self) -> dict[str, np.ndarray]:
        """(3, 4) projection matrix per view (pixels from world metres)."""

    def true_tip_m(self) -> np.ndarray:
        """(3,) noise-free tip position in metres."""

    def save_state(self) -> object:
        """An opaque copy of the full simulator state (physics, servos, health)."""

    def restore_state(self, state: object) -> None:
        """Return exactly to a state from `save_state` (no time passes)."""


def is_sim_backend(backend: Backend) -> bool:
    """Whether `backend` is a simulator (implements `SimBackend` and has ground truth)."""
    return isinstance(backend, SimBackend) and backend.ground_truth() is not None
