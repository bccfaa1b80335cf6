"""What node_mpc remembers of the obstacle from one control period to the next (`ObstacleTrack`).

Per view, from the encoder's `obstacle_px` (2, 2) px and `obstacle_radius_px` (2,) px (NaN where
not seen):
- the centre: the last one seen; a view where the obstacle was seen and is now hidden keeps it
  (as in control/obstacle.py), a view where it was never seen stays NaN (clear);
- the velocity: the difference of the last two observations (px per period), 0 unless both exist;
- the radius: the last finite one;
- `moved`, latched for the episode once a view's unoccluded image centre is `MOVED_PX` from its
  reference centre (`note_motion`). An observation whose radius is under `UNOCCLUDED_FRACTION` of
  the full radius is partly hidden by the robot, and its centre (of the visible part) is no
  evidence of motion; the reference is the first sighting, replaced when a sighting's radius shows
  that it was itself partly hidden. The full radius of a view is the largest it has seen or, with
  calibrated cameras (`camera_matrices`), the larger of that and the radius the obstacle's size
  implies there: the obstacle is a sphere, each sighting's radius over its image scale at the
  triangulated centre bounds its size from below, and the largest bound times a view's scale is
  its full radius (so a view that has only seen the obstacle partly hidden is recognized as such).
Per view it also keeps the least hidden sighting (the largest radius; `least_hidden_px`), which places
a static obstacle that one view has never seen whole, with `centroid_bias_px` the farthest its
centroid can be off (control/mpc.py "Static obstacle"). It also holds `centres_m`, the obstacle's
triangulated centres (n, 3) m of the last periods with a 3D clearance, oldest first
(`note_centre_m`), from which the 3D velocity follows (control/clearance.py `scene_3d`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from continuum_bench.contracts import N_VIEWS
from continuum_bench.envs.reconstruction import image_scale_px_per_m, triangulate

MOVED_PX = 2.0  # the obstacle counts as moving once its unoccluded image centre has moved this far
UNOCCLUDED_FRACTION = 0.9  # an image radius under this fraction of the largest seen: partly hidden


def centroid_bias_px(radius_px: np.ndarray, full_radius_px: np.ndarray) -> np.ndarray:
    """The farthest (px) a partly hidden disk's visible centroid can lie from its centre: R (1 − f) / f,
    R the full radius, f = (r / R)² the visible share of its area (the encoder's radius r is the
    visible area's, √(area / π)). Since A·0 = A_v c_v + A_h c_h and the hidden part's centroid c_h
    lies within R of the centre, |c_v| = (A_h / A_v) |c_h| ≤ R (1 − f) / f. Shapes broadcast."""
    full = np.asarray(full_radius_px, dtype=np.float64)
    f = np.clip((np.asarray(radius_px, dtype=np.float64) / full) ** 2, 1e-3, 1.0)
    return full * (1.0 - f) / f


class ObstacleTrack:
    """The obstacle's image centre, velocity, radius and motion latch over one episode (module docstring)."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        """Forget the episode: nothing seen, not moved."""
        self._last_px = np.full((N_VIEWS, 2), np.nan)
        self._prev_px = np.full((N_VIEWS, 2), np.nan)
        self._radius_px = np.full(N_VIEWS, np.nan)
        self.centres_m = np.zeros((0, 3))  # the last periods' triangulated centres, oldest first
        self.moved = False  # latched: the obstacle's image centre has moved this episode
        self._ref_centre_px = np.full((N_VIEWS, 2), np.nan)
        self._max_radius_px = np.full(N_VIEWS, np.nan)
        self._unoccluded_px = np.full((N_VIEWS, 2), np.nan)  # the last centre seen unoccluded
        self._least_hidden_px = np.full((N_VIEWS, 2), np.nan)  # the centre of the largest-radius sighting
        self._ref_radius_px = np.full(N_VIEWS, np.nan)  # the radius of the reference sighting
        self._size_m = np.nan  # the largest lower bound on the obstacle's radius (m) a sighting has given

    def update(self, obs: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Take this period's observation; (centre (2, 2) px, velocity (2, 2) px per period, radius (2,) px)."""
        seen = obs.get("obstacle_px")
        velocity = np.zeros((N_VIEWS, 2))
        if seen is not None:
            seen = np.asarray(seen, dtype=np.float64).reshape(N_VIEWS, 2)
            ok = np.isfinite(seen).all(axis=1)
            self._prev_px = self._last_px.copy()
            self._last_px[ok] = seen[ok]
            moving = ok & np.isfinite(self._prev_px).all(axis=1)
            velocity[moving] = self._last_px[moving] - self._prev_px[moving]
        radius = obs.get("obstacle_radius_px")
        if radius is not None:
            r = np.asarray(radius, dtype=np.float64).reshape(N_VIEWS)
            self._radius_px[np.isfinite(r)] = r[np.isfinite(r)]
            if seen is not None:
                self.note_motion(seen, r, obs.get("camera_matrices"))
        return self._last_px.copy(), velocity, self._radius_px.copy()

    def note_centre_m(self, centre_m: np.ndarray, keep: int) -> None:
        """Append this period's triangulated centre (3,) m to `centres_m`, keeping the last `keep`."""
        self.centres_m = np.vstack([self.centres_m, np.asarray(centre_m, dtype=np.float64).reshape(1, 3)])[-keep:]

    def unoccluded(self) -> tuple[np.ndarray, np.ndarray]:
        """(centre (2, 2) px, radius (2,) px) per view: the last centre seen unoccluded (radius at least
        `UNOCCLUDED_FRACTION` of the full radius, `note_motion`) and the largest radius seen; NaN where
        never seen."""
        return self._unoccluded_px.copy(), self._max_radius_px.copy()

    def least_hidden_px(self) -> np.ndarray:
        """(2, 2) px per view: the centre of the sighting with the largest radius (the least hidden by
        the robot; its radius is `unoccluded`'s); NaN where never seen."""
        return self._least_hidden_px.copy()

    @property
    def size_m(self) -> float:
        """The largest lower bound on the obstacle's radius (m) a two-view sighting has given (NaN: none)."""
        return self._size_m

    def full_radius_px(self, centre: np.ndarray, radius: np.ndarray, cameras: np.ndarray | None) -> np.ndarray:
        """(2,) px: each view's full (unhidden) image radius as known after this sighting (module
        docstring); NaN where a view has no sighting yet. Updates the size bound."""
        full = self._max_radius_px.copy()
        seen = np.isfinite(centre).all(axis=1) & np.isfinite(radius)
        if cameras is None or not seen.all():
            return np.fmax(full, np.where(seen, radius, np.nan))
        cams = np.asarray(cameras, dtype=np.float64)
        x = triangulate(centre[:1], centre[1:], cams)[0]
        scale = np.array([image_scale_px_per_m(cams[v], x) for v in range(N_VIEWS)])
        self._size_m = float(np.fmax(self._size_m, np.max(radius / scale)))
        return np.fmax(np.fmax(full, radius), self._size_m * scale)

    def note_motion(self, centre: np.ndarray, radius: np.ndarray, cameras: np.ndarray | None = None) -> None:
        """Latch `moved` from one sighting: centre (2, 2) px and radius (2,) px per view (NaN: not
        seen); cameras (2, 3, 4) where calibrated (the full radius, module docstring)."""
        centre = np.asarray(centre, dtype=np.float64).reshape(N_VIEWS, 2)
        radius = np.asarray(radius, dtype=np.float64).reshape(N_VIEWS)
        full = self.full_radius_px(centre, radius, cameras)
        for v in range(N_VIEWS):
            if not (np.isfinite(centre[v]).all() and np.isfinite(radius[v])):
                continue
            unoccluded = radius[v] >= UNOCCLUDED_FRACTION * full[v]
            if not self._ref_radius_px[v] >= UNOCCLUDED_FRACTION * full[v]:  # first, or the reference was hidden
                self._ref_centre_px[v], self._ref_radius_px[v] = centre[v], radius[v]
            elif unoccluded and np.abs(centre[v] - self._ref_centre_px[v]).max() > MOVED_PX:
                self.moved = True
            if not radius[v] < self._max_radius_px[v]:
                self._least_hidden_px[v] = centre[v]
            self._max_radius_px[v] = np.fmax(self._max_radius_px[v], radius[v])
            if unoccluded:
                self._unoccluded_px[v] = centre[v]
