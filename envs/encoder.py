"""Image -> Bézier control points, one view at a time (the paper's "Shape Encoding", DESIGN.md §4).

Pipeline per view (pixels (u, v), u right, v down):
1. Binarize: robot pixels have max(R, G, B) < `value_threshold` and are not red; obstacle pixels
   have R − max(G, B) > `red_excess_threshold`. (The paper thresholds grayscale, in which the red
   obstacle is dark too.)
2. Keep the largest 8-connected dark component (the robot); close it morphologically
   (`closing_kernel_px`).
3. Thin it to a one-pixel skeleton (scikit-image's skeletonize).
4. Order the skeleton from the base: start at the skeleton pixel nearest the fixed base point p0,
   follow the geodesically farthest path (this drops the short spurs thinning leaves at disks).
5. Centre line: every skeleton pixel moves to the silhouette's centroid in a
   (2r+1)² window (r = `centroid_window_radius_px`), the path is Gaussian-smoothed
   (`smoothing_sigma_px`), and its last `tip_trim_px` points are replaced by the cap centre,
   reconstructed along the tangent over `tip_tangent_points` points.
6. Prepend p0 and fit the three-segment quadratic Bézier curve with `bezier.fit` (equal arc-length
   split, closed-form least squares of p1, p3, p5).
Readings and departures from the paper's pipeline: docs/decisions.md §15.

Occlusion bridging: where the obstacle is in front of the robot, the silhouette is split in two.
When both pieces come within `bridge_contact_px` of obstacle pixels, no third blob is large, the
gap between the end of the base piece's centre line and the nearest skeleton point of the other
piece is at most the obstacle's diameter plus `bridge_slack_px`, and at least
`bridge_cover_fraction` of the gap's chord lies on (or next to) the obstacle, the two centre lines
are joined (base piece first, its far end not treated as a tip) and fitted as one curve: the
hidden stretch is the chord across the obstacle. `Encoding.bridged` says so. A second piece too
small to count as a split (under `split_fraction`) is bridged the same way when the obstacle
touches the robot and the piece has at least `bridge_min_piece_pixels` pixels: near the tip the far
piece can be that small (a few pixels of the tip's cap beside the disk), and fitting the base piece
alone would report a robot cut short at the obstacle as a valid encoding. Where such a piece fails
the bridge's tests it is ignored as before. A tip wholly behind the obstacle leaves nothing to
bridge: the encoding is a valid curve that ends at the disk. One frame cannot tell that from a tip
that ends there; `CutShortHold` tells it over frames (a view that suddenly reads half a disk
shorter at the obstacle with the command hardly changed), and the env then keeps the view's last
trusted encoding; off by default (`cut_short_fraction`; docs/decisions.md §15).

The encoder never raises on bad images. It returns an `Encoding` whose `ok` is False with a
`reason`: no robot pixels, a largest blob under `min_robot_pixels`, a silhouette split into pieces
(a second blob over `split_fraction` of the largest) that is not bridged, a skeleton under two
pixels or shorter than `min_skeleton_length_px`. The obstacle (largest red blob of at least
`min_obstacle_pixels`: centre and equal-area radius, px) is detected in the same pass; `occluded`
says its pixels touch the robot's silhouette.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np
from skimage.morphology import skeletonize

from continuum_bench.envs import bezier


@dataclass(frozen=True, kw_only=True)
class EncoderConfig:
    value_threshold: int = 100  # robot pixels: max(R,G,B) below this
    red_excess_threshold: int = 60  # obstacle pixels: R - max(G, B) above this
    closing_kernel_px: int = 3
    min_robot_pixels: int = 20
    min_skeleton_length_px: float = 8.0
    # A second dark blob larger than this fraction of the largest means the robot is broken up.
    split_fraction: float = 0.15
    smoothing_sigma_px: float = 1.0
    # Centre line: skeleton pixels move to the silhouette centroid in a (2r+1)² window.
    centroid_window_radius_px: int = 3
    # The last skeleton points are replaced by the reconstructed cap centre (see _centre_line).
    # Few, and a short tangent: a tip that curls in the image (a tip segment foreshortened along
    # the camera axis) turns within the last 4-8 skeleton points, and a longer trim or tangent
    # cuts that hook off and extends in the pre-hook direction (docs/decisions.md §15).
    tip_trim_px: int = 2
    tip_tangent_points: int = 3  # tangent at the tip: from this many points back to the last kept one
    min_obstacle_pixels: int = 4
    # Occlusion bridging (a robot split in two by the obstacle in front of it, module docstring):
    bridge_contact_px: int = 2  # both pieces come this close to obstacle pixels
    bridge_slack_px: float = 6.0  # the gap is at most the obstacle's diameter plus this
    bridge_cover_fraction: float = 0.5  # this fraction of the gap's chord lies on (or next to) the obstacle
    bridge_min_piece_pixels: int = 2  # a second piece under `split_fraction` is bridged from this size on
    # `CutShortHold` (off by default: docs/decisions.md §15): an occluded, unbridged encoding this
    # fraction of the obstacle's image diameter shorter than the view's last trusted one, with the
    # command within `cut_short_max_du` of the trusted frame's, is held, at most this many periods in a row
    cut_short_fraction: float | None = None
    cut_short_max_du: float = 0.05
    cut_short_max_periods: int = 10

    def __post_init__(self):
        v = self.bridge_min_piece_pixels
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"bridge_min_piece_pixels must be an integer >= 1, got {v!r}")
        f = self.cut_short_fraction
        if f is not None and not (isinstance(f, (int, float)) and not isinstance(f, bool) and f > 0):
            raise ValueError(f"cut_short_fraction must be a number > 0 or None, got {f!r}")
        if not self.cut_short_max_du > 0:
            raise ValueError(f"cut_short_max_du must be > 0, got {self.cut_short_max_du!r}")
        n = self.cut_short_max_periods
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"cut_short_max_periods must be an integer >= 1, got {n!r}")


@dataclass(frozen=True)
class ObstacleDetection:
    center_px: np.ndarray  # (2,) u, v
    radius_px: float
    n_pixels: int


@dataclass(frozen=True)
class Encoding:
    """Result of encoding one view."""

    ok: bool
    reason: str  # "" when ok
    control_points: np.ndarray | None  # (7, 2) p0..p6 in pixels, None when no curve could be fitted
    curve: np.ndarray | None  # (K, 2) points of the fitted curve
    skeleton: np.ndarray | None  # (N, 2) ordered skeleton (u, v), base to tip
    obstacle: ObstacleDetection | None
    occluded: bool = False  # obstacle pixels touch the robot's silhouette
    n_robot_pixels: int = 0
    bridged: bool = False  # the robot was split by the obstacle and its two pieces joined

    @property
    def skeleton_length_px(self) -> float:
        """Arc length (px) of the ordered skeleton, base to tip; 0.0 without one."""
        if self.skeleton is None or len(self.skeleton) < 2:
            return 0.0
        return float(bezier.arc_length(self.skeleton)[-1])

    def diagnostics(self) -> dict:
        """JSON-friendly summary for env info: ok, reason, occluded, bridged, n_robot_pixels,
        skeleton_length_px (0.0 without a skeleton), obstacle_px ([u, v] or None) and
        obstacle_radius_px (px or None)."""
        return {
            "ok": self.ok,
            "reason": self.reason,
            "occluded": self.occluded,
            "bridged": self.bridged,
            "n_robot_pixels": self.n_robot_pixels,
            "skeleton_length_px": self.skeleton_length_px,
            "obstacle_px": None if self.obstacle is None else self.obstacle.center_px.tolist(),
            "obstacle_radius_px": None if self.obstacle is None else self.obstacle.radius_px,
        }


_NEIGHBOURS = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]


def _ordered_path(skel: np.ndarray, start_rc: tuple[int, int]) -> np.ndarray:
    """Longest geodesic path on an 8-connected skeleton from start; (N, 2) rows/cols."""
    h, w = skel.shape
    dist = np.full(skel.shape, -1, dtype=np.int32)
    parent = {}
    queue = deque([start_rc])
    dist[start_rc] = 0
    far = start_rc
    while queue:
        r, c = queue.popleft()
        d = dist[r, c]
        if d > dist[far]:
            far = (r, c)
        for dr, dc in _NEIGHBOURS:
            rr, cc = r + dr, c + dc
            if 0 <= rr < h and 0 <= cc < w and skel[rr, cc] and dist[rr, cc] < 0:
                dist[rr, cc] = d + 1
                parent[(rr, cc)] = (r, c)
                queue.append((rr, cc))
    path = [far]
    while path[-1] != start_rc:
        path.append(parent[path[-1]])
    return np.array(path[::-1], dtype=np.float64)


def _smooth(points: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian smoothing along an ordered path, odd reflection at both ends (keeps end points)."""
    if sigma <= 0 or len(points) < 3:
        return points
    radius = int(np.ceil(3 * sigma))
    k = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
    k /= k.sum()
    pad = min(radius, len(points) - 1)
    head = 2 * points[0] - points[pad:0:-1]
    tail = 2 * points[-1] - points[-2 : -pad - 2 : -1]
    ext = np.concatenate([head, points, tail], axis=0)
    out = np.stack([np.convolve(ext[:, i], k, mode="same") for i in range(2)], axis=1)
    return out[pad : pad + len(points)]


class ShapeEncoder:
    """Encodes the images of K views, each with its fixed base pixel p0."""

    def __init__(self, base_px: dict[str, np.ndarray], config: EncoderConfig = EncoderConfig()):
        self.base_px = {k: np.asarray(v, dtype=np.float64) for k, v in base_px.items()}
        self.config = config
        self._kernel = cv2.getStructuringElement(
            cv2.MORPH_ELLIPSE, (config.closing_kernel_px, config.closing_kernel_px)
        )

    # -- masks ------------------------------------------------------------------------------
    def masks(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(robot candidate mask, obstacle mask), both uint8 0/1."""
        img = np.asarray(image)
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise ValueError(f"expected an (H, W, 3) uint8 RGB image, got {img.shape} {img.dtype}")
        r = img[..., 0].astype(np.int16)
        gb = np.maximum(img[..., 1], img[..., 2]).astype(np.int16)
        value = np.maximum(r, gb)
        red = (r - gb) > self.config.red_excess_threshold
        robot = (value < self.config.value_threshold) & ~red
        return robot.astype(np.uint8), red.astype(np.uint8)

    def detect_obstacle(self, red_mask: np.ndarray) -> ObstacleDetection | None:
        n, labels, stats, centroids = cv2.connectedComponentsWithStats(red_mask, connectivity=8)
        if n <= 1:
            return None
        best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        area = int(stats[best, cv2.CC_STAT_AREA])
        if area < self.config.min_obstacle_pixels:
            return None
        return ObstacleDetection(
            center_px=np.asarray(centroids[best], dtype=np.float64),
            radius_px=float(np.sqrt(area / np.pi)),
            n_pixels=area,
        )

    def _centre_line(self, comp: np.ndarray, path_rc: np.ndarray, cap: bool = True) -> np.ndarray:
        """Sub-pixel centre line (u, v) in crop coordinates from the ordered skeleton pixels.

        Each skeleton pixel moves to the centroid of the silhouette inside a small window around
        it (on a straight tube this is exactly the axis, whatever the tube's pixel parity); then the
        last `tip_trim_px` points, where the window is cut by the rounded end and thinning bends
        sideways, are replaced by the cap centre: the silhouette's end along the local tangent (over
        the last `tip_tangent_points` kept points), less half its width there. Trim and tangent are
        kept short so that a tip which curls in the image (foreshortened tip segment) keeps its hook.
        """
        cfg = self.config
        r = cfg.centroid_window_radius_px
        k = 2 * r + 1
        maskf = comp.astype(np.float32)
        hh, ww = comp.shape
        xs = np.arange(ww, dtype=np.float32)[None, :] * maskf
        ys = np.arange(hh, dtype=np.float32)[:, None] * maskf

        def box(a):
            return cv2.boxFilter(a, -1, (k, k), normalize=False, borderType=cv2.BORDER_CONSTANT)

        s0, sx, sy = box(maskf), box(xs), box(ys)
        rr, cc = path_rc[:, 0].astype(int), path_rc[:, 1].astype(int)
        n0 = np.maximum(s0[rr, cc], 1e-6)
        pts = np.stack([sx[rr, cc] / n0, sy[rr, cc] / n0], axis=1).astype(np.float64)
        pts = _smooth(pts, cfg.smoothing_sigma_px)
        trim, n_tan = cfg.tip_trim_px, cfg.tip_tangent_points
        if not cap or len(pts) <= trim + n_tan + 1:
            return pts
        body = pts[: len(pts) - trim]
        tangent = body[-1] - body[-1 - n_tan]
        norm = np.linalg.norm(tangent)
        if norm == 0:
            return pts
        tangent /= norm
        normal = np.array([-tangent[1], tangent[0]])
        start = body[-1]
        step = 0.25
        steps = np.arange(0.0, 4.0 * (trim + n_tan + 1), step)

        def extent(direction: np.ndarray) -> float:
            q = start[None, :] + steps[:, None] * direction[None, :]
            val = cv2.remap(
                maskf,
                q[:, 0:1].astype(np.float32),
                q[:, 1:2].astype(np.float32),
                cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=0,
            )[:, 0]
            outside = np.nonzero(val < 0.5)[0]
            if len(outside) == 0:
                return float(steps[-1])
            i = int(outside[0])
            if i == 0:
                return 0.0
            # linear interpolation of the 0.5 crossing between samples i-1 and i
            v0, v1 = val[i - 1], val[i]
            return float(steps[i - 1] + step * (v0 - 0.5) / max(v0 - v1, 1e-6))

        half_width = 0.5 * (extent(normal) + extent(-normal))
        reach = extent(tangent) - half_width
        if reach <= 0:
            return body
        tip = start + tangent * reach
        return np.concatenate([body, tip[None, :]], axis=0)

    # -- encoding ---------------------------------------------------------------------------
    def encode(self, view: str, image: np.ndarray) -> Encoding:
        cfg = self.config
        base = self.base_px[view]
        robot, red = self.masks(image)
        obstacle = self.detect_obstacle(red)

        def fail(reason: str, n_pix: int = 0, occluded: bool = False) -> Encoding:
            return Encoding(
                ok=False,
                reason=reason,
                control_points=None,
                curve=None,
                skeleton=None,
                obstacle=obstacle,
                occluded=occluded,
                n_robot_pixels=n_pix,
            )

        n, labels, stats, _ = cv2.connectedComponentsWithStats(robot, connectivity=8)
        if n <= 1:
            return fail("no robot pixels in the image")
        areas = stats[1:, cv2.CC_STAT_AREA]
        order = np.argsort(areas)[::-1]
        best = 1 + int(order[0])
        area = int(areas[order[0]])
        if area < cfg.min_robot_pixels:
            return fail(f"largest dark blob has only {area} px (< {cfg.min_robot_pixels})", area)
        occluded = False
        if obstacle is not None:
            near = cv2.dilate(red, np.ones((3, 3), np.uint8))
            occluded = bool((near & (labels == best)).any())
        bridged = False
        second = int(areas[order[1]]) if len(order) > 1 else 0
        path = None
        if second > cfg.split_fraction * area:
            path = self._bridge(labels, order, areas, red, obstacle, base)
            if path is None:
                return fail(
                    f"robot silhouette is split into pieces ({area} px and {second} px); "
                    + (
                        "the obstacle occludes it, but the gap is not bridged (module docstring)"
                        if obstacle is not None
                        else "occlusion or a foreign dark object"
                    ),
                    area,
                    occluded,
                )
        elif occluded and second >= cfg.bridge_min_piece_pixels:  # a small far piece beyond the obstacle
            path = self._bridge(labels, order, areas, red, obstacle, base)
        if path is not None:
            bridged, area = True, area + second
        else:
            path = self._piece_path(labels, best, base, cap=True)
            if path is None:
                return fail("skeleton has fewer than two pixels", area, occluded)
        if np.linalg.norm(path[0] - base) > 0.5:
            path = np.concatenate([base[None], path], axis=0)
        else:
            path = np.concatenate([base[None], path[1:]], axis=0)
        length = bezier.arc_length(path)[-1]
        if length < cfg.min_skeleton_length_px:
            return fail(f"skeleton is only {length:.1f} px long", area, occluded)
        cp = bezier.fit(path)
        return Encoding(
            ok=True,
            reason="",
            control_points=cp,
            curve=bezier.evaluate(cp),
            skeleton=path,
            obstacle=obstacle,
            occluded=occluded,
            n_robot_pixels=area,
            bridged=bridged,
        )

    def _piece_path(self, labels: np.ndarray, label: int, start_px: np.ndarray, cap: bool) -> np.ndarray | None:
        """Centre line (N, 2) px (u, v) of one robot blob, ordered from its skeleton pixel nearest
        `start_px` (2,) px; `cap`: reconstruct the rounded end (a tip) at the far end. None when the
        skeleton has fewer than two pixels."""
        ys, xs = np.nonzero(labels == label)
        m = 2  # margin so closing and thinning see a border
        y0, x0 = max(int(ys.min()) - m, 0), max(int(xs.min()) - m, 0)
        y1, x1 = min(int(ys.max()) + 1 + m, labels.shape[0]), min(int(xs.max()) + 1 + m, labels.shape[1])
        comp = (labels[y0:y1, x0:x1] == label).astype(np.uint8)
        comp = cv2.morphologyEx(comp, cv2.MORPH_CLOSE, self._kernel)
        skel = skeletonize(comp.astype(bool))
        rows, cols = np.nonzero(skel)
        if len(rows) < 2:
            return None
        start = int(np.argmin((cols + x0 - start_px[0]) ** 2 + (rows + y0 - start_px[1]) ** 2))
        path_rc = _ordered_path(skel, (int(rows[start]), int(cols[start])))
        path = self._centre_line(comp, path_rc, cap=cap)
        path[:, 0] += x0
        path[:, 1] += y0
        return path

    def _bridge(
        self,
        labels: np.ndarray,
        order: np.ndarray,
        areas: np.ndarray,
        red: np.ndarray,
        obstacle: ObstacleDetection | None,
        base: np.ndarray,
    ) -> np.ndarray | None:
        """The centre line of a robot that the obstacle hides in one place: the two largest blobs
        joined across the gap, base piece first (module docstring); None where that is not what the
        image shows (no obstacle, a third large blob, a gap the obstacle does not cover)."""
        cfg = self.config
        if obstacle is None or (len(order) > 2 and areas[order[2]] > cfg.split_fraction * areas[order[0]]):
            return None
        pieces = [1 + int(order[0]), 1 + int(order[1])]
        near_red = cv2.dilate(red, np.ones((2 * cfg.bridge_contact_px + 1,) * 2, np.uint8)).astype(bool)
        if not all((near_red & (labels == p)).any() for p in pieces):
            return None  # a piece that does not touch the obstacle: not an occlusion
        dist = []
        for p in pieces:
            ys, xs = np.nonzero(labels == p)
            dist.append(float(((xs - base[0]) ** 2 + (ys - base[1]) ** 2).min()))
        first, second = (pieces[0], pieces[1]) if dist[0] <= dist[1] else (pieces[1], pieces[0])
        proximal = self._piece_path(labels, first, base, cap=False)
        if proximal is None:
            return None
        distal = self._piece_path(labels, second, proximal[-1], cap=True)
        if distal is None:
            return None
        a, b = proximal[-1], distal[0]
        gap = float(np.linalg.norm(b - a))
        if gap > 2.0 * obstacle.radius_px + cfg.bridge_slack_px:
            return None  # the pieces are farther apart than the obstacle is wide
        t = np.linspace(0.0, 1.0, max(2, int(np.ceil(gap)) + 1))[1:-1, None]
        q = np.rint(a + t * (b - a)).astype(int)
        if len(q):
            inside = (q[:, 0] >= 0) & (q[:, 0] < red.shape[1]) & (q[:, 1] >= 0) & (q[:, 1] < red.shape[0])
            covered = np.zeros(len(q), dtype=bool)
            covered[inside] = near_red[q[inside, 1], q[inside, 0]]
            if covered.mean() < cfg.bridge_cover_fraction:
                return None  # the gap is not behind the obstacle
        return np.concatenate([proximal, distal], axis=0)

    def encode_views(self, images: dict[str, np.ndarray]) -> dict[str, Encoding]:
        return {view: self.encode(view, img) for view, img in images.items()}


class CutShortHold:
    """Which valid encodings read the robot cut short at the obstacle, view by view over an episode.

    One frame cannot tell a tip that runs into the obstacle's disk from one that ends there: where
    the tip goes behind the obstacle and nothing of it shows past the disk, the encoding is a valid
    curve that ends at the disk, up to the disk's width short (module docstring). Over frames it
    can: a robot whose command has hardly changed does not get shorter in the image by half the
    obstacle's width. `hold(view, enc, u)` is True for an encoding that is occluded, not bridged and
    shorter (`Encoding.skeleton_length_px`) than the view's last trusted one by more than
    `cut_short_fraction` × the obstacle's image diameter, with the command u within
    `cut_short_max_du` (largest input) of the command at that trusted frame; the caller then keeps
    the view's last trusted control points, as for a failed encoding. After
    `cut_short_max_periods` holds in a row the encoding is trusted again (a robot that really got
    shorter is not held for ever). `cut_short_fraction=None` (the default) never holds.
    Measurements: docs/decisions.md §15.
    """

    def __init__(self, config: EncoderConfig = EncoderConfig()):
        self.config = config
        self.reset()

    def reset(self) -> None:
        """Forget the trusted lengths (a new episode)."""
        self._trusted_px: dict[str, float] = {}
        self._trusted_u: dict[str, np.ndarray] = {}
        self._run: dict[str, int] = {}

    def hold(self, view: str, enc: Encoding, u: np.ndarray) -> bool:
        """True: keep `view`'s last trusted encoding instead of `enc`, seen with command u (6,).
        Otherwise a valid `enc` becomes the trusted one. A failed encoding, or the hold off
        (`cut_short_fraction=None`), returns False and changes nothing."""
        cfg = self.config
        if not enc.ok or cfg.cut_short_fraction is None:
            return False
        length, u = enc.skeleton_length_px, np.asarray(u, dtype=np.float64)
        trusted = self._trusted_px.get(view)
        short = (
            trusted is not None
            and float(np.abs(u - self._trusted_u[view]).max()) <= cfg.cut_short_max_du
            and enc.occluded
            and not enc.bridged
            and enc.obstacle is not None
            and length < trusted - cfg.cut_short_fraction * 2.0 * enc.obstacle.radius_px
            and self._run.get(view, 0) < cfg.cut_short_max_periods
        )
        if short:
            self._run[view] = self._run.get(view, 0) + 1
            return True
        self._run[view] = 0
        self._trusted_px[view], self._trusted_u[view] = length, u
        return False
