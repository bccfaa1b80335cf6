"""Calibration of a real rig: servos, cameras and tip tracker, as frozen dataclasses from JSON.

Servo angles follow the command like this, per input i (u_i ∈ [-1, 1], input order
seg1_ac, seg1_bd, seg2_ac, seg2_bd, seg3_ac, seg3_bd as in the simulator):

    cable_mm  = u_i * max_cable_displacement_mm
    angle_deg = zero_offset_deg + direction * cable_mm / cable_mm_per_deg

then clamped to [min_deg, max_deg] and to max_step_deg_per_period from the previous period.
`u_i > 0` must shorten cable a (or b) of the pair, as in the simulator. Unknown keys are errors,
and so is anything out of range: every message names the field.
"""

from __future__ import annotations

import json
from dataclasses import MISSING, asdict, dataclass, fields
from pathlib import Path

import numpy as np

from continuum_bench.contracts import N_INPUTS, VIEWS

SCHEMA = "continuum_bench.hardware_calibration"
SCHEMA_VERSION = 1
INPUT_NAMES = ("seg1_ac", "seg1_bd", "seg2_ac", "seg2_bd", "seg3_ac", "seg3_bd")


class CalibrationError(ValueError):
    """The calibration file is missing a field, has an unknown one or a value out of range."""


@dataclass(frozen=True, kw_only=True)
class ServoCalibration:
    input_name: str  # which input this servo drives (one of INPUT_NAMES)
    channel: int  # board output channel 0..5 (pins 5, 2, 3, 6, 7, 8)
    zero_offset_deg: float  # horn angle at which both cables of the pair are at the straight-pose length
    direction: int  # +1: a larger angle shortens cable a/b (u > 0); -1: the other way round
    cable_mm_per_deg: float  # cable travel per horn degree (horn radius × π/180)
    min_deg: float  # never command below this angle
    max_deg: float  # never command above this angle
    safe_deg: float | None = None  # safe-pose angle (default: zero_offset_deg, the straight robot)

    @property
    def safe_angle_deg(self) -> float:
        return self.zero_offset_deg if self.safe_deg is None else float(self.safe_deg)


@dataclass(frozen=True, kw_only=True)
class CameraCalibration:
    view: str  # "view1" or "view2" (the simulator's names)
    device: int | str  # OpenCV device index (/dev/videoN) or a path/URL
    base_point_px: tuple[float, float]  # image position (u, v) of the robot base p0
    threshold: int  # gray level separating the dark robot from the backdrop in this view
    width_px: int = 256
    height_px: int = 256
    fps: float = 30.0


@dataclass(frozen=True, kw_only=True)
class TipTrackerCalibration:
    kind: str = "none"  # "none" | "udp"
    host: str = "0.0.0.0"  # udp: address to listen on
    port: int = 5005  # udp: port of the tracker bridge's "x y z" lines
    units: str = "m"  # units of the incoming lines: "m" or "mm"
    stale_after_s: float = 0.5  # a tip older than this counts as missing


@dataclass(frozen=True, kw_only=True)
class Calibration:
    servos: tuple[ServoCalibration, ...]
    cameras: tuple[CameraCalibration, ...]
    tip_tracker: TipTrackerCalibration = TipTrackerCalibration()
    max_cable_displacement_mm: float = 10.47  # cable travel at |u| = 1 (simulator: 10 mm horn × 60°)
    max_step_deg_per_period: float = 17.5  # host-side rate limit (simulated servo: 350 °/s × 0.05 s)
    control_dt_s: float = 0.05
    serial_port: str = "/dev/ttyACM0"
    baud_rate: int = 115200
    reset_settle_s: float = 1.0  # time the robot is given to come to rest in reset()
    schema: str = SCHEMA
    schema_version: int = SCHEMA_VERSION
    notes: str = ""

    def __post_init__(self):
        validate(self)

    # -- derived arrays in input order ------------------------------------------------------
    def _arr(self, name: str) -> np.ndarray:
        return np.array([getattr(s, name) for s in self.servos], dtype=np.float64)

    @property
    def min_deg(self) -> np.ndarray:
        return self._arr("min_deg")

    @property
    def max_deg(self) -> np.ndarray:
        return self._arr("max_deg")

    @property
    def safe_pose_deg(self) -> np.ndarray:
        return np.array([s.safe_angle_deg for s in self.servos])

    @property
    def channels(self) -> np.ndarray:
        return np.array([s.channel for s in self.servos], dtype=int)

    def u_to_deg(self, u) -> np.ndarray:
        u = np.asarray(u, dtype=np.float64)
        cable_mm = u * self.max_cable_displacement_mm
        return self._arr("zero_offset_deg") + self._arr("direction") * cable_mm / self._arr("cable_mm_per_deg")

    def deg_to_u(self, deg) -> np.ndarray:
        deg = np.asarray(deg, dtype=np.float64)
        cable_mm = (deg - self._arr("zero_offset_deg")) * self._arr("cable_mm_per_deg") / self._arr("direction")
        return cable_mm / self.max_cable_displacement_mm

    def to_board_order(self, values) -> np.ndarray:
        """Per-input values -> per-channel values (the order of SET_TARGETS)."""
        v = np.asarray(values)
        out = np.empty_like(v)
        out[self.channels] = v
        return out

    def from_board_order(self, values) -> np.ndarray:
        return np.asarray(values)[self.channels]

    def camera(self, view: str) -> CameraCalibration:
        for c in self.cameras:
            if c.view == view:
                return c
        raise KeyError(view)

    # -- files ------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        d = asdict(self)
        d["servos"] = [asdict(s) for s in self.servos]
        d["cameras"] = [dict(asdict(c), base_point_px=list(c.base_point_px)) for c in self.cameras]
        return d

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_dict(), indent=2) + "\n")
        return path


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise CalibrationError(msg)


def _is_int(v) -> bool:
    """An integer that is not a bool (JSON true/false must not pass as 1/0)."""
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def _is_number(v) -> bool:
    """A finite real number that is not a bool (JSON Infinity and NaN are refused)."""
    return (
        isinstance(v, (int, float, np.integer, np.floating))
        and not isinstance(v, (bool, np.bool_))
        and bool(np.isfinite(v))
    )


def validate(c: Calibration) -> None:
    _check(c.schema == SCHEMA, f"schema must be {SCHEMA!r}, got {c.schema!r}")
    _check(
        c.schema_version == SCHEMA_VERSION,
        f"schema_version {c.schema_version} is not supported (expected {SCHEMA_VERSION})",
    )
    _check(
        len(c.servos) == N_INPUTS, f"servos: need exactly {N_INPUTS} entries (one per cable pair), got {len(c.servos)}"
    )
    names = [s.input_name for s in c.servos]
    _check(tuple(names) == INPUT_NAMES, f"servos: input_name must be {list(INPUT_NAMES)} in this order, got {names}")
    bad = [s.channel for s in c.servos if not _is_int(s.channel)]
    _check(not bad, f"servos: channel must be an integer 0..5, got {bad}")
    chans = sorted(s.channel for s in c.servos)
    _check(
        chans == list(range(N_INPUTS)),
        f"servos: channel must use each of 0..5 exactly once, got {[s.channel for s in c.servos]}",
    )
    for s in c.servos:
        where = f"servos[{s.input_name}]"
        for name in ("zero_offset_deg", "cable_mm_per_deg", "min_deg", "max_deg"):
            v = getattr(s, name)
            _check(_is_number(v), f"{where}.{name} must be a finite number, got {v!r}")
        _check(
            s.safe_deg is None or _is_number(s.safe_deg),
            f"{where}.safe_deg must be null or a number, got {s.safe_deg!r}",
        )
        _check(
            _is_int(s.direction) and s.direction in (1, -1), f"{where}.direction must be +1 or -1, got {s.direction!r}"
        )
        _check(s.cable_mm_per_deg > 0, f"{where}.cable_mm_per_deg must be > 0, got {s.cable_mm_per_deg}")
        _check(
            0.0 <= s.min_deg < s.max_deg <= 180.0,
            f"{where}: need 0 <= min_deg < max_deg <= 180, got {s.min_deg}..{s.max_deg}",
        )
        _check(
            s.min_deg <= s.zero_offset_deg <= s.max_deg,
            f"{where}.zero_offset_deg {s.zero_offset_deg} lies outside [min_deg, max_deg]",
        )
        _check(
            s.min_deg <= s.safe_angle_deg <= s.max_deg,
            f"{where}.safe_deg {s.safe_angle_deg} lies outside [min_deg, max_deg]",
        )
    for name in ("max_cable_displacement_mm", "max_step_deg_per_period", "control_dt_s", "reset_settle_s"):
        _check(_is_number(getattr(c, name)), f"{name} must be a finite number, got {getattr(c, name)!r}")
    _check(
        c.max_cable_displacement_mm > 0,
        f"max_cable_displacement_mm must be > 0, got {c.max_cable_displacement_mm}",
    )
    _check(
        0 < c.max_step_deg_per_period <= 180,
        f"max_step_deg_per_period must be in (0, 180], got {c.max_step_deg_per_period}",
    )
    _check(0 < c.control_dt_s <= 1.0, f"control_dt_s must be in (0, 1] s, got {c.control_dt_s}")
    _check(c.reset_settle_s >= 0, f"reset_settle_s must be >= 0, got {c.reset_settle_s}")
    _check(_is_int(c.baud_rate) and c.baud_rate > 0, f"baud_rate must be a positive integer, got {c.baud_rate!r}")
    _check(
        isinstance(c.serial_port, str) and c.serial_port != "",
        f"serial_port must be a device path such as /dev/ttyACM0, got {c.serial_port!r}",
    )
    views = [cam.view for cam in c.cameras]
    _check(sorted(views) == sorted(VIEWS), f"cameras: need one entry per view {list(VIEWS)}, got {views}")
    for cam in c.cameras:
        where = f"cameras[{cam.view}]"
        _check(
            (_is_int(cam.device) and cam.device >= 0) or (isinstance(cam.device, str) and cam.device != ""),
            f"{where}.device must be an OpenCV device index >= 0 or a path/URL, got {cam.device!r}",
        )
        _check(
            isinstance(cam.base_point_px, (tuple, list))
            and len(cam.base_point_px) == 2
            and all(_is_number(v) for v in cam.base_point_px),
            f"{where}.base_point_px must be two finite numbers (u, v), got {cam.base_point_px!r}",
        )
        _check(
            _is_int(cam.threshold) and 1 <= cam.threshold <= 254,
            f"{where}.threshold must be an integer 1..254, got {cam.threshold!r}",
        )
        _check(
            _is_int(cam.width_px) and _is_int(cam.height_px) and cam.width_px > 0 and cam.height_px > 0,
            f"{where}: width_px and height_px must be positive integers, got {cam.width_px!r} x {cam.height_px!r}",
        )
        _check(_is_number(cam.fps) and cam.fps > 0, f"{where}.fps must be a finite number > 0, got {cam.fps!r}")
    t = c.tip_tracker
    _check(t.kind in ("none", "udp"), f"tip_tracker.kind must be 'none' or 'udp', got {t.kind!r}")
    _check(t.units in ("m", "mm"), f"tip_tracker.units must be 'm' or 'mm', got {t.units!r}")
    _check(_is_int(t.port) and 0 < t.port < 65536, f"tip_tracker.port must be an integer 1..65535, got {t.port!r}")
    _check(isinstance(t.host, str), f"tip_tracker.host must be an address string, got {t.host!r}")
    _check(
        _is_number(t.stale_after_s) and t.stale_after_s > 0,
        f"tip_tracker.stale_after_s must be a finite number > 0, got {t.stale_after_s!r}",
    )


def _build(cls, d: dict, where: str):
    if not isinstance(d, dict):
        raise CalibrationError(f"{where} must be a JSON object, got {type(d).__name__}")
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(d) - known - {"_comment"})
    if unknown:
        raise CalibrationError(f"{where}: unknown field(s) {unknown}; known: {sorted(known)}")
    required = {f.name for f in fields(cls) if f.default is MISSING and f.default_factory is MISSING}
    missing = sorted(required - set(d))
    if missing:
        raise CalibrationError(f"{where}: missing field(s) {missing}")
    try:
        return cls(**{k: v for k, v in d.items() if k != "_comment"})
    except TypeError as exc:
        raise CalibrationError(f"{where}: {exc}") from exc


def from_dict(d: dict) -> Calibration:
    if not isinstance(d, dict):
        raise CalibrationError("the calibration must be a JSON object")
    d = dict(d)
    for key in ("servos", "cameras"):
        if key not in d:
            raise CalibrationError(f"missing field {key!r}")
        if not isinstance(d[key], list):
            raise CalibrationError(f"{key} must be a list")
    d["servos"] = tuple(_build(ServoCalibration, s, f"servos[{i}]") for i, s in enumerate(d["servos"]))
    cams = []
    for i, cam in enumerate(d["cameras"]):
        cam = dict(cam) if isinstance(cam, dict) else cam
        if isinstance(cam, dict) and isinstance(cam.get("base_point_px"), list):
            cam["base_point_px"] = tuple(cam["base_point_px"])  # validated (two finite numbers) by `validate`
        cams.append(_build(CameraCalibration, cam, f"cameras[{i}]"))
    d["cameras"] = tuple(cams)
    if "tip_tracker" in d:
        d["tip_tracker"] = _build(TipTrackerCalibration, d["tip_tracker"], "tip_tracker")
    return _build(Calibration, d, "calibration")


def load(path: str | Path) -> Calibration:
    path = Path(path)
    if not path.exists():
        raise CalibrationError(
            f"calibration file {path} does not exist; write a template with "
            "`continuum-bench hardware calibrate --out PATH`"
        )
    try:
        d = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise CalibrationError(f"{path} is not valid JSON: {exc}") from exc
    try:
        return from_dict(d)
    except CalibrationError as exc:
        raise CalibrationError(f"{path}: {exc}") from exc


def template(**overrides) -> Calibration:
    """A calibration for the paper's rig with simulator-like values: edit before first use.

    Servo horns of 10 mm radius (0.1745 mm/deg), centred at 90°, ±60° of travel for |u| = 1,
    limits at 90 ± 65°, cameras 0 and 1, base points and thresholds from the simulated scene.
    """
    mm_per_deg = 10.0 * np.pi / 180.0
    servos = tuple(
        ServoCalibration(
            input_name=n,
            channel=i,
            zero_offset_deg=90.0,
            direction=1,
            cable_mm_per_deg=round(mm_per_deg, 6),
            min_deg=25.0,
            max_deg=155.0,
        )
        for i, n in enumerate(INPUT_NAMES)
    )
    cameras = (
        CameraCalibration(view="view1", device=0, base_point_px=(127.5, 67.7), threshold=100),
        CameraCalibration(view="view2", device=1, base_point_px=(127.5, 67.7), threshold=100),
    )
    kw = dict(
        servos=servos,
        cameras=cameras,
        max_cable_displacement_mm=round(60.0 * mm_per_deg, 6),
        notes="template: measure zero offsets, limits, base points and thresholds on your rig "
        "(docs/hardware.md, 'Calibration') before driving the robot",
    )
    kw.update(overrides)
    return Calibration(**kw)


FIELD_DOCS = {
    "servos[].input_name": "which cable pair: seg1_ac, seg1_bd, seg2_ac, seg2_bd, seg3_ac, seg3_bd (this order)",
    "servos[].channel": "board output 0..5 = Mega pins 5, 2, 3, 6, 7, 8",
    "servos[].zero_offset_deg": "horn angle with both cables of the pair at straight-pose length (robot straight)",
    "servos[].direction": "+1 if a larger angle shortens cable a/b (u > 0 in the simulator), else -1",
    "servos[].cable_mm_per_deg": "cable travel per degree = horn radius [mm] × π/180",
    "servos[].min_deg / max_deg": "hard limits; the host and the board both clamp to them",
    "servos[].safe_deg": "safe-pose angle (null: zero_offset_deg)",
    "cameras[].view": "view1 / view2, as in the simulator",
    "cameras[].device": "OpenCV device index or path (e.g. 0 or /dev/video2)",
    "cameras[].base_point_px": "[u, v] pixel of the robot base p0 in this view",
    "cameras[].threshold": "gray level: robot pixels are darker (max of R, G, B below it)",
    "tip_tracker": "kind none|udp; udp listens on host:port for 'x y z' lines in units m|mm",
    "max_cable_displacement_mm": "cable travel at |u| = 1",
    "max_step_deg_per_period": "host rate limit per control period (the board clamps the same value again)",
    "control_dt_s": "control period; each apply() holds its command this long",
    "serial_port / baud_rate": "the board's serial device (115200 baud in the sketch)",
    "reset_settle_s": "time given to come to rest in reset()",
}
