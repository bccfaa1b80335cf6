"""Simulation in the loop: the hardware backend's whole stack driving the MuJoCo robot.

    host HardwareBackend --serial frames over a pty--> FakeBoard (the firmware's protocol core)
         ^                                                  | servo outputs (cdeg) -> u
         |  camera frames (reader threads)                  v
         +---- RigCameraSource <--- rendered views ---- MujocoBackend (physics)
         +---- UdpTipTracker   <--- "x y z" over UDP --------+

Time is simulated: the rig is the backend's `Timebase`. `wait_period` steps the simulation one
control period with the targets the fake board actually holds, then renders both views and
sends the tip over UDP; `wait_rest` (the end of `reset`) resets the simulation to its straight
pose. Images and tip are noise-free (SimConfig image_noise_std=0, tip_noise_std_m=0): the
simulator's noise stream is consumed in a different order when frames come through reader
threads, so the comparison with `backend="mujoco"` is made without noise on both sides.
"""

from __future__ import annotations

import socket
import threading
import time
from dataclasses import replace

import numpy as np

from continuum_bench.contracts import VIEWS
from continuum_bench.envs.hardware import protocol
from continuum_bench.envs.hardware.backend import HardwareBackend, HardwareConfig
from continuum_bench.envs.hardware.calibration import Calibration, CameraCalibration, template
from continuum_bench.envs.hardware.cameras import CameraConfig
from continuum_bench.envs.hardware.fake import FakeBoard
from continuum_bench.envs.hardware.tip import UdpTipTracker, send_tip

NOISE_FREE = dict(image_noise_std=0.0, tip_noise_std_m=0.0)


class RigCameraSource:
    """A triggered camera: `read_timestamped()` blocks until the rig publishes a new frame."""

    def __init__(self):
        self._cond = threading.Condition()
        self._bgr: np.ndarray | None = None
        self._t = -np.inf
        self._version = 0
        self._served = 0
        self._closed = False

    def publish(self, rgb: np.ndarray, t: float) -> None:
        with self._cond:
            self._bgr = np.ascontiguousarray(rgb[..., ::-1])
            self._t = t
            self._version += 1
            self._cond.notify_all()

    def read_timestamped(self):
        with self._cond:
            while self._version == self._served and not self._closed:
                self._cond.wait(0.05)
            if self._closed:
                return False, None, None
            self._served = self._version
            return True, self._bgr, self._t

    def read(self):
        ok, bgr, _ = self.read_timestamped()
        return ok, bgr

    def release(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()


def rig_calibration(sim, **overrides) -> Calibration:
    """The template calibration with the simulated cameras' base points (threshold 100 = identity map)."""
    base = sim.base_pixels()
    cams = tuple(
        CameraCalibration(
            view=v,
            device=f"rig:{v}",
            base_point_px=tuple(float(x) for x in base[v]),
            threshold=100,
            width_px=sim.image_size_px,
            height_px=sim.image_size_px,
        )
        for v in VIEWS
    )
    cal = template(
        cameras=cams,
        serial_port="rig",
        control_dt_s=sim.control_dt_s,
        reset_settle_s=0.0,
        notes="simulation-in-the-loop rig",
    )
    mm_per_deg = sim.robot.servo_horn_radius_m * 1e3 * np.pi / 180.0
    servos = tuple(replace(s, cable_mm_per_deg=mm_per_deg) for s in cal.servos)
    step = sim.robot.servo_speed_deg_s * sim.control_dt_s  # the simulated servo's travel per period
    return replace(
        cal,
        servos=servos,
        max_cable_displacement_mm=sim.robot.max_cable_displacement_m * 1e3,
        max_step_deg_per_period=step,
        **overrides,
    )


class RigSensors:
    """What a rig's backend reads, published from the simulator: one `RigCameraSource` per view
    (`sources`) and the tip over UDP to a `UdpTipTracker` on localhost (`tracker`)."""

    def __init__(self, who: str = "rig"):
        self.who = who  # names the rig in errors
        self.sources = {v: RigCameraSource() for v in VIEWS}
        self.tracker = UdpTipTracker(host="127.0.0.1", port=0, units="m", stale_after_s=3600.0, fresh_timeout_s=1.0)
        self._udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._tips_sent = 0

    def publish(self, sim) -> float:
        """Render both views of `sim` (a MujocoBackend) and send its tip; returns the wall time
        (time.monotonic, s) the frame was taken at.

        Raises:
            RuntimeError: the tracker has not received the previous tip within 1 s.
        """
        # a tip datagram still in flight would look fresh: wait until the tracker has read them all
        deadline = time.monotonic() + 1.0
        while self.tracker.counts["samples"] + self.tracker.counts["malformed"] < self._tips_sent:
            if time.monotonic() > deadline:
                raise RuntimeError(f"{self.who}: the UDP tip tracker did not receive the previous sample")
            time.sleep(0.0005)
        t0 = time.monotonic()
        images = sim.capture()
        t_frame = time.monotonic()
        for v in VIEWS:
            self.sources[v].publish(images[v], t_frame)
        send_tip(self._udp, ("127.0.0.1", self.tracker.port), sim.tip_position_m())
        self._tips_sent += 1
        return t0

    def close(self) -> None:
        """Close the tip socket and the tracker (a second close does nothing)."""
        self.tracker.close()
        self._udp.close()


def rig_backend(rig, config: HardwareConfig) -> HardwareBackend:
    """The real HardwareBackend on a rig: its calibration, its board's port, its sensors' cameras
    and tip tracker, the rig as timebase and world, the simulator's ground truth."""
    return HardwareBackend(
        rig.calibration,
        port=rig.board.port,
        camera_sources=rig.sensors.sources,
        tip_tracker=rig.sensors.tracker,
        timebase=rig,
        config=config,
        world=rig,
        ground_truth_source=rig.sim.ground_truth,
    )


class SimRig:
    """Fake board + fake cameras + UDP tip bridge around one MujocoBackend. Use as a context manager."""

    def __init__(self, sim_config=None, calibration: Calibration | None = None):
        from continuum_bench.envs.mujoco_backend import MujocoBackend, SimConfig

        cfg = sim_config if sim_config is not None else SimConfig(**NOISE_FREE)
        self.sim = MujocoBackend(cfg)
        self.calibration = calibration or rig_calibration(self.sim)
        self.board = FakeBoard()
        self.sensors = RigSensors("rig")
        self.sources, self.tracker = self.sensors.sources, self.sensors.tracker
        self.backend_obj: HardwareBackend | None = None

    # -- the rig as the backend's Timebase -------------------------------------------------------
    def board_u(self) -> np.ndarray:
        snap = self.board.snapshot()
        deg = self.calibration.from_board_order(snap["out_cdeg"]) / 100.0
        return self.calibration.deg_to_u(deg)

    def _publish(self) -> float:
        return self.sensors.publish(self.sim)

    def wait_period(self, dt_s: float) -> float:
        self.sim.apply(self.board_u())
        return self._publish()

    def wait_rest(self, duration_s: float, seed: int | None) -> float:
        self.sim.reset(seed)  # a long enough rest: the straight pose of the simulator's reset
        return self._publish()

    def set_obstacle(self, position_m) -> float:
        self.sim.set_obstacle(position_m)
        return self._publish()

    # -- construction ----------------------------------------------------------------------------
    def make_backend(self, config: HardwareConfig | None = None) -> HardwareBackend:
        cfg = config or HardwareConfig(camera=CameraConfig(frozen_after_frames=0, fresh_timeout_s=2.0))
        self.backend_obj = rig_backend(self, cfg)
        return self.backend_obj

    def close(self) -> None:
        if self.backend_obj is not None:
            self.backend_obj.close()
        self.board.close()
        self.sensors.close()
        self.sim.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def board_state(rig: SimRig) -> protocol.BoardState:
    return rig.board.snapshot()["state"]
