"""The typed contracts between the parts of continuum_bench: dimensions, data and the Controller.

Data flows `assets -> envs (backend -> images -> encoder -> Observation) -> Controller -> action
-> envs`; `harness` drives the loop. This module declares, once, what crosses each boundary:

Dimensions
    N_INPUTS = 6 normalized commands u ∈ [-1, 1] (pairs a/c, b/d of segments 1-3);
    VIEWS = ("view1", "view2"); N_SEGMENTS = 3 quadratic Bézier segments per view;
    POINTS_PER_VIEW = 6 (p1..p6; p0, the base, is fixed and dropped); SHAPE_DIM = 24;
    TIP_DIM = 3.

Shape vector layout (DESIGN.md §4)
    x_s = vec(S̄) column-major: the 12 u-coordinates of p1..p6 of view1 then view2, then the 12
    v-coordinates, in pixels (u right, v down, origin top-left).

`Observation`
    What `TendonRobotEnv.step` returns (float32 arrays).

`GroundTruth`
    What only the simulator knows (`SimBackend.ground_truth()`, `info["ground_truth"]`).

`ControllerInput`
    What a controller is given every control period: the observation, the task's references at
    the current time and the obstacle's image centres; images only for controllers that need them.

`Controller`
    The protocol every controller and baseline implements. `predict` has stable-baselines3's
    signature, so an SB3 policy and the controllers here are called the same way.
"""

from __future__ import annotations

from typing import Any, Protocol, TypedDict, runtime_checkable

import numpy as np

N_INPUTS = 6
VIEWS: tuple[str, ...] = ("view1", "view2")
N_VIEWS = len(VIEWS)
N_SEGMENTS = 3
POINTS_PER_VIEW = 2 * N_SEGMENTS
SHAPE_DIM = 2 * POINTS_PER_VIEW * N_VIEWS
TIP_DIM = 3


class Observation(TypedDict, total=False):
    """The env observation (`TendonRobotEnv`); `images` only with `include_images=True`.

    shape:  (24,) float32, px, the shape vector x_s (layout above).
    tip:    (3,) float32, m, world frame, the tip tracker's measurement.
    u:      (6,) float32, the command held over the period that just ended, in [-1, 1].
    images: (K, H, W, 3) uint8 RGB, one per view in VIEWS order.
    """

    shape: np.ndarray
    tip: np.ndarray
    u: np.ndarray
    images: np.ndarray


class GroundTruth(TypedDict):
    """Simulator-only truth at the current instant (world frame, metres).

    backbone_m:      (N, 3) backbone centre-line points, base to tip.
    camera_matrix:   view -> (3, 4) projection matrix, [u, v, 1]^T ~ P [x, y, z, 1]^T.
    tip_m:           (3,) true tip position (no tracker noise).
    contact:         whether the robot touches the obstacle (MuJoCo contacts).
    min_clearance_m: smallest robot-obstacle surface distance (negative: overlap); None without obstacle.
    obstacle_m:      (3,) obstacle centre, or None when there is none.
    servo_u:         (6,) the servos' present (rate-limited) command.
    """

    backbone_m: np.ndarray
    camera_matrix: dict[str, np.ndarray]
    tip_m: np.ndarray
    contact: bool
    min_clearance_m: float | None
    obstacle_m: np.ndarray | None
    servo_u: np.ndarray


class ControllerInput(TypedDict, total=False):
    """What `Controller.predict` receives before each control period (harness/runner.py builds it).

    shape, u:        as in `Observation` (always present).
    tip:             (3,) m, or None when the run has no tip tracker.
    shape_ref:       (24,) px, reference shape at the current time (absent when the task gives none).
    shape_ref_rate:  (24,) px/s, its time derivative.
    tip_ref:         (3,) m, reference tip position at the current time.
    tip_ref_rate:    (3,) m/s.
    obstacle_px:     (2, 2) px, obstacle image centre per view as the encoder found it, NaN where not seen.
    obstacle_radius_px: (2,) px, the obstacle's image radius per view, NaN where not seen.
    shape_held:      (2,) bool per view: True where this period's encoding failed (or read the robot
                     cut short at the obstacle) and `shape` keeps that view's last trustworthy
                     control points (stale; `info["encoder"][view]["held"]`).
    camera_matrices: (2, 3, 4) the views' projection matrices ([u, v, 1]ᵀ ~ P [x, y, z, 1]ᵀ, m), where
                     the cameras are calibrated (the simulator); absent otherwise.
    images:          (K, H, W, 3) uint8, current camera images (only if `needs_images`).
    goal_images:     (K, H, W, 3) uint8 images of a static reference pose, or None (only if `needs_images`).
    """

    shape: np.ndarray
    tip: np.ndarray | None
    u: np.ndarray
    shape_ref: np.ndarray
    shape_ref_rate: np.ndarray
    tip_ref: np.ndarray
    tip_ref_rate: np.ndarray
    obstacle_px: np.ndarray
    obstacle_radius_px: np.ndarray
    shape_held: np.ndarray
    camera_matrices: np.ndarray
    images: np.ndarray
    goal_images: np.ndarray | None


@runtime_checkable
class Controller(Protocol):
    """A closed-loop controller: ControllerInput -> next absolute command u ∈ [-1, 1]^6.

    Attributes:
        name: unique name of the contender (the harness's registry key, e.g. "node", "dvik").
        needs_images: whether `predict` needs `images` and `goal_images` in its input (image mode,
            static goals only).
        needs_shape_reference: whether it cannot run without `shape_ref` (tasks that give the tip
            reference only are skipped for it).
        last_terms: diagnostics of the latest `predict` (may be empty); key "avoid" (bool) says
            whether an obstacle mode was active.
        checkpoint: the contender's own weights as loaded (JSON-able, e.g. path, sha256 and
            config of a DVIK or RL checkpoint), recorded in metrics.json; None for a controller
            without its own weights (the self-model controllers' models are recorded apart).
    """

    name: str
    needs_images: bool
    needs_shape_reference: bool
    last_terms: dict[str, Any]
    checkpoint: dict[str, Any] | None

    def reset(self) -> None:
        """Forget the episode's state; called before every episode."""

    def predict(
        self, observation: ControllerInput, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[np.ndarray, Any]:
        """SB3's signature: returns (action (6,) float in [-1, 1], the next recurrent state).

        Raises:
            ValueError: the input lacks what this controller needs, or holds non-finite numbers.
        """


def input_array(observation: Any, key: str, size: int, default: np.ndarray | None = None) -> np.ndarray | None:
    """`observation[key]` as a float64 vector of `size` finite numbers; `default` when absent or None.

    Raises:
        ValueError: present but of another size, or holding NaN or inf.
    """
    if key not in observation or observation[key] is None:
        return default
    a = np.asarray(observation[key], dtype=np.float64).reshape(-1)
    if a.shape != (size,) or not np.isfinite(a).all():
        raise ValueError(f"observation[{key!r}] must be {size} finite numbers, got shape {a.shape}")
    return a


class BaseController:
    """Defaults for a `Controller`: needs neither images nor a shape reference, no diagnostics, no checkpoint.

    Subclass it and implement `predict` (and set `name`); override `reset` for episode state.
    """

    name: str = "controller"
    needs_images: bool = False
    needs_shape_reference: bool = False
    checkpoint: dict[str, Any] | None = None

    def __init__(self) -> None:
        self.last_terms: dict[str, Any] = {}

    def reset(self) -> None:
        self.last_terms = {}

    def predict(
        self, observation: ControllerInput, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[np.ndarray, Any]:
        raise NotImplementedError
