"""HardwareBackend: the Backend protocol (envs/backend.py) on a real rig.

Servo board over serial (link.py, protocol.py), two cameras (cameras.py), a tip tracker (tip.py)
and the calibration that ties them to the simulator's conventions (calibration.py).

    with HardwareBackend.from_calibration("rig.json") as hw:   # connect, handshake, CONFIG
        env = TendonRobotEnv(backend=hw)

Safety: every command is clamped on the host (calibrated limits, maximum change per control
period, NaN refused) and again on the board; `close()` (also on leaving the `with` block, at
interpreter exit, and after any link failure) sends the safe pose; the board goes to the safe
pose by itself within 200 ms without valid frames.
"""

from __future__ import annotations

import atexit
import time
import warnings
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from continuum_bench.contracts import N_INPUTS, VIEWS
from continuum_bench.envs.hardware import protocol
from continuum_bench.envs.hardware.calibration import Calibration, load
from continuum_bench.envs.hardware.cameras import CameraConfig, CameraSet, open_opencv_camera, threshold_lut
from continuum_bench.envs.hardware.link import LinkConfig, LinkError, SerialLink
from continuum_bench.envs.hardware.tip import NoTipTracker, TipTracker, make_tracker


class Timebase(Protocol):
    """How time passes for the robot: real time on a rig, simulated time in the sim-in-the-loop rig."""

    def wait_period(self, dt_s: float) -> float:
        """Hold the command just sent for one control period; return the time (time.monotonic)
        after which camera frames and tip samples show the state at the end of the period."""

    def wait_rest(self, duration_s: float, seed: int | None) -> float:
        """Let the robot come to rest at the reset pose; return the freshness time as above."""


class RealTime:
    """Fixed-rate pacing on the wall clock: each period ends dt after the previous one ended."""

    def __init__(self):
        self._next = None
        self.overruns = 0

    def wait_period(self, dt_s: float) -> float:
        now = time.monotonic()
        if self._next is None or now > self._next + dt_s:  # first period, or the caller fell behind
            if self._next is not None:
                self.overruns += 1
            self._next = now
        self._next += dt_s
        time.sleep(max(0.0, self._next - time.monotonic()))
        return self._next

    def wait_rest(self, duration_s: float, seed: int | None) -> float:
        time.sleep(duration_s)
        self._next = None
        return time.monotonic()


@dataclass(frozen=True, kw_only=True)
class HardwareConfig:
    encoder_value_threshold: int = 100  # EncoderConfig.value_threshold the env's encoder uses
    camera: CameraConfig = CameraConfig()
    reply_timeout_s: float = 0.03
    heartbeat_period_s: float = 0.05
    handshake_timeout_s: float = 3.0


_OPEN: weakref.WeakSet = weakref.WeakSet()


@atexit.register
def _close_all_at_exit() -> None:  # the interpreter is going away: leave every robot safe
    for b in list(_OPEN):
        try:
            b.close()
        except Exception:  # noqa: BLE001
            pass


class HardwareBackend:
    """Backend on a real robot. See the module docstring; `make_backend('hardware', ...)` builds one."""

    views = VIEWS

    def __init__(
        self,
        calibration: Calibration,
        *,
        port: str | None = None,
        camera_sources: dict | None = None,
        tip_tracker: TipTracker | None = None,
        timebase: Timebase | None = None,
        config: HardwareConfig = HardwareConfig(),
        world=None,
        ground_truth_source: Callable[[], dict] | None = None,
    ):
        """`camera_sources` (view -> object with read()/release()) replaces the OpenCV devices,
        `world` (with set_obstacle) and `ground_truth_source` exist for the simulation-in-the-loop
        rig only (rig.py); on a real robot they are None and ground_truth() is None."""
        self.calibration = cal = calibration
        self.config = config
        self.control_dt_s = cal.control_dt_s
        self.image_size_px = cal.cameras[0].width_px
        self._timebase = timebase or RealTime()
        self._world = world
        self._truth = ground_truth_source
        self._closed = False
        self._obstacle: np.ndarray | None = None
        self._warned_obstacle = False
        self.link: SerialLink | None = None
        self.cameras: CameraSet | None = None
        self.tip_tracker: TipTracker = tip_tracker if tip_tracker is not None else make_tracker(cal.tip_tracker)
        self.limiter = protocol.CommandLimiter(cal.min_deg, cal.max_deg, cal.max_step_deg_per_period, cal.safe_pose_deg)
        self.stats = {"applies": 0, "host_clamped": 0}
        self._fresh_after = -np.inf
        self.seed: int | None = None
        try:
            self.link = SerialLink(
                LinkConfig(
                    port=port or cal.serial_port,
                    baud_rate=cal.baud_rate,
                    reply_timeout_s=config.reply_timeout_s,
                    heartbeat_period_s=config.heartbeat_period_s,
                    handshake_timeout_s=config.handshake_timeout_s,
                )
            )
            self.link.open()
            self.link.configure(
                self._board_cdeg(cal.min_deg),
                self._board_cdeg(cal.max_deg),
                self._board_cdeg(cal.safe_pose_deg),
                int(round(cal.max_step_deg_per_period * 100)),
            )
            if camera_sources is None:
                camera_sources = {
                    c.view: open_opencv_camera(c.device, c.width_px, c.height_px, c.fps)
                    for c in sorted(cal.cameras, key=lambda c: VIEWS.index(c.view))
                }
            cam_cfg = config.camera
            luts = {c.view: threshold_lut(c.threshold, config.encoder_value_threshold) for c in cal.cameras}
            self.cameras = CameraSet({v: camera_sources[v] for v in VIEWS}, cam_cfg, luts)
            self.tip_tracker.start()
        except BaseException:
            self.close()
            raise
        _OPEN.add(self)
        self.reset(None)

    @classmethod
    def from_calibration(cls, path, **kwargs) -> HardwareBackend:
        return cls(load(path), **kwargs)

    def _board_cdeg(self, deg_inputs) -> np.ndarray:
        return protocol.deg_to_cdeg(self.calibration.to_board_order(np.asarray(deg_inputs, dtype=np.float64)))

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("this HardwareBackend is closed; create a new one to drive the robot")

    def _send(self, deg_inputs: np.ndarray) -> None:
        try:
            self.link.set_targets(self._board_cdeg(deg_inputs))
        except LinkError:
            self.close()  # safe pose where the link still allows it; then re-raise the clear error
            raise

    # -- Backend protocol ----------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> None:
        """Ramp (rate-limited) back to u = 0, then let the robot come to rest."""
        self._check_open()
        self.seed = seed
        try:
            if self.link.board_state != protocol.BoardState.ACTIVE:
                self.link.safe()  # clears a watchdog latch; the board now holds the safe pose
                self.limiter.reset(self.calibration.safe_pose_deg)
        except LinkError:
            self.close()
            raise
        zero = self.calibration.u_to_deg(np.zeros(N_INPUTS))
        for _ in range(int(np.ceil(180.0 / self.calibration.max_step_deg_per_period)) + 1):
            deg, _ = self.limiter.limit(zero)
            self._send(deg)
            if np.allclose(deg, zero, atol=1e-9):
                break
            self._timebase.wait_period(self.control_dt_s)
        self._fresh_after = self._timebase.wait_rest(self.calibration.reset_settle_s, seed)
        self.servo_u = np.zeros(N_INPUTS)

    def apply(self, u: np.ndarray) -> None:
        self._check_open()
        u = np.asarray(u, dtype=np.float64)
        if u.shape != (N_INPUTS,):
            raise ValueError(f"u must have shape ({N_INPUTS},), got {u.shape}")
        if not np.isfinite(u).all():
            raise ValueError(f"u contains NaN or inf: {u.tolist()}; nothing was sent to the robot")
        deg, clamped = self.limiter.limit(self.calibration.u_to_deg(np.clip(u, -1.0, 1.0)))
        self.stats["host_clamped"] += int(clamped)
        self._send(deg)
        self.stats["applies"] += 1
        self.servo_u = self.calibration.deg_to_u(deg)
        self._fresh_after = self._timebase.wait_period(self.control_dt_s)

    def capture(self) -> dict[str, np.ndarray]:
        self._check_open()
        return self.cameras.capture(self._fresh_after)

    def render_clean(self) -> dict[str, np.ndarray]:
        """Images for display: a real camera has no noise-free view, so the latest capture."""
        return self.capture()

    def tip_position_m(self) -> np.ndarray | None:
        self._check_open()
        if isinstance(self.tip_tracker, NoTipTracker):
            return None
        return self.tip_tracker.tip_position_m(self._fresh_after)

    @property
    def tip_unavailable_reason(self) -> str | None:
        return NoTipTracker.reason if isinstance(self.tip_tracker, NoTipTracker) else None

    def base_pixels(self) -> dict[str, np.ndarray]:
        return {c.view: np.array(c.base_point_px, dtype=np.float64) for c in self.calibration.cameras}

    def set_obstacle(self, position_m: np.ndarray | None) -> None:
        if position_m is not None:
            pos = np.asarray(position_m, dtype=np.float64)
            if pos.shape != (3,) or not np.isfinite(pos).all():
                raise ValueError(f"obstacle position must be 3 finite numbers in metres, got {position_m!r}")
            position_m = pos
        self._obstacle = position_m
        if self._world is not None:
            fresh = self._world.set_obstacle(position_m)  # the rig re-renders: newer frames show it
            if fresh is not None:
                self._fresh_after = fresh
        elif position_m is not None and not self._warned_obstacle:
            self._warned_obstacle = True
            warnings.warn(
                "hardware backend: the obstacle is a physical object; place it by hand at "
                f"{np.round(position_m, 4).tolist()} m (the backend only records the position)",
                stacklevel=2,
            )

    def obstacle_position_m(self) -> np.ndarray | None:
        return None if self._obstacle is None else self._obstacle.copy()

    def ground_truth(self) -> dict | None:
        """None on a real robot. The sim-in-the-loop rig passes the simulation's truth through,
        marked with source='simulation-in-the-loop', so the harness can score rig episodes."""
        if self._truth is None:
            return None
        gt = dict(self._truth())
        gt["source"] = "simulation-in-the-loop"
        return gt

    def report(self) -> dict:
        return {
            "link": None if self.link is None else dict(self.link.stats),
            "cameras": None if self.cameras is None else self.cameras.report(),
            "host": dict(self.stats),
        }

    def close(self) -> None:
        """Safe pose (if the link still works), then release the port, cameras and tracker."""
        if self._closed:
            return
        self._closed = True
        _OPEN.discard(self)
        if self.link is not None:
            self.link.send_safe_and_close()
        if self.cameras is not None:
            self.cameras.close()
        try:
            self.tip_tracker.close()
        except Exception:  # noqa: BLE001
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
