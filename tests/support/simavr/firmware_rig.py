"""Simulation in the loop through the firmware: the flashed binary's pulse widths drive the robot.

    host HardwareBackend --frames over the harness's pty--> continuum_servo ELF in simavr
         ^                                                  | pulses on pins 5, 2, 3, 6, 7, 8
         |                                                  v  width -> angle -> u (calibration)
         +---- RigCameraSource <--- rendered views ---- MujocoBackend (physics, servo model)
         +---- UdpTipTracker   <--- "x y z" over UDP --------+

The same rig as envs/hardware/rig.py `SimRig`, with the simulated ATmega2560 (simboard.py) in
place of the Python fake board, so nothing between the host's command and the robot's servo is
taken on trust: the servo follows what the firmware put on its pin.

Pin to servo. A hobby servo reads the width of each pulse; here the servo's target at a physics
step is the width of the last pulse on its pin that ended before the step began, mapped back
through the calibration: angle = 180° · (width − 544 µs) / (2400 − 544) µs (the firmware's
0..180° → 544..2400 µs), u = `Calibration.deg_to_u` of the angles in input order (channel map
included). The simulator's servo model (rate limit `servo_speed_deg_s`) then moves toward that
target, one physics step (`timestep`, 2.5 ms) at a time. The width is used as measured, so the
firmware's +0.5 µs (one timer tick, 0.05°) and its whole-microsecond rounding (0.1°) reach the
robot. Before the first pulse on a pin (outputs off after power-up) the servo holds where it is.
A pulse outside 500..2500 µs is not a servo command: the servo ignores it (keeps its last
target), and the rig lists it in `invalid_pulses`. simavr produces two kinds now and then, both
because it applies a new OCRnx at once, where the ATmega2560 double-buffers OCRnx in its PWM
modes and loads it at BOTTOM (so a real board produces neither): a lower value written while the
pin is high and the count has passed it misses the compare match, and the pin stays high for the
rest of the PWM period and the next pulse (width ≈ 20 ms + the new width); a higher value written
just after the match raises the pin again until the count reaches it (a runt of a few µs).

Time. Physics time is the board's simulated time: `t_phys` (AVR seconds) is where the physics
is, and every physics step [t, t + timestep) up to a period's end is driven by the pins as they
were at t. The harness runs gated (board_sim.c --gate): the AVR clock stops at a barrier and runs
on only while the link is talking (host bytes waiting, and 10 ms of simulated time after any
byte on UART0), so it stands still while the host renders, encodes and computes. A control
period is then exactly `dt` of AVR time: the host's SET_TARGETS wakes the clock where the last
period ended, `wait_period` raises the barrier to t_phys + dt, and the physics replays the pins'
record over the same interval. The latency a real rig has inside the period is kept: the frame
enters UART0 within 0.25 ms (the bridge looks at the pty every 250 µs), is received at 115200
baud, and the timers carry the new width from their next 20 ms PWM period on. What a real rig
adds, the host's computing time, is not: while the host computes, neither clock runs. The link's
heartbeat is off (`heartbeat_period_s=0`): with the clock stopped between frames the board's
180 ms watchdog cannot expire, and a heartbeat would only advance the AVR clock at a random point.

Rest. `wait_rest` (the end of `reset`) lets the board hold the zero pose for one control period
(≥ 2 PWM periods, < the 180 ms watchdog), checks that every pin carries it, then resets the
physics to the simulator's straight pose, as `SimRig` does (the ramp back through cable friction
would leave the robot slightly bent; a reset pose equal to the simulator's keeps the references
comparable).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import mujoco
import numpy as np

from continuum_bench.contracts import N_INPUTS
from continuum_bench.envs.hardware import protocol
from continuum_bench.envs.hardware.backend import HardwareBackend, HardwareConfig
from continuum_bench.envs.hardware.calibration import Calibration
from continuum_bench.envs.hardware.cameras import CameraConfig
from continuum_bench.envs.hardware.rig import RigSensors, rig_backend, rig_calibration

from .simboard import PWM_PERIOD_S, SERVO_MAX_US, SERVO_MIN_US, SimBoard, cdeg_to_us

CONTROL_DT_S = 0.05  # the benchmark's control period (s of AVR time)
BOOT_S = 0.05  # simulated time the firmware runs before the host opens the port (setup() needs ~1 ms)
REPLY_TIMEOUT_S = 0.2  # host reply deadline per try (wall s): simavr runs at 0.3..0.5x real time here
ZERO_POSE_TOL_US = 1.0  # the rest check: pins within this of the zero pose's calibrated width
FIRMWARE_TICK_US = 0.5  # a pin is high for the firmware's whole microseconds + one 0.5 us timer tick
VALID_PULSE_US = (500.0, 2500.0)  # a servo acts on pulses in this range and ignores the others


def us_to_deg(width_us):
    """The calibrated pulse -> angle mapping, inverse of the firmware's: 544..2400 us -> 0..180 deg.

    Args:
        width_us: pulse high time(s), us (scalar or array).
    Returns:
        angle(s) in degrees, same shape (not clamped: a width outside 544..2400 us maps outside 0..180).
    """
    return (np.asarray(width_us, dtype=np.float64) - SERVO_MIN_US) * 180.0 / (SERVO_MAX_US - SERVO_MIN_US)


def firmware_rig_calibration(sim, control_dt_s: float = CONTROL_DT_S) -> Calibration:
    """The sim-in-the-loop calibration (`rig_calibration`) for a control period of control_dt_s.

    `sim` steps one physics step per `apply` here, so the period and the host's rate limit (the
    simulated servo's travel in one period, 350 deg/s x 0.05 s = 17.5 deg) are set from control_dt_s.
    """
    cal = rig_calibration(sim)
    return replace(
        cal,
        control_dt_s=control_dt_s,
        max_step_deg_per_period=sim.robot.servo_speed_deg_s * control_dt_s,
        notes="simulation-in-the-loop rig through the firmware in simavr",
    )


class FirmwareRig:
    """Gated simavr board + MuJoCo robot + simulated cameras and tip. Use as a context manager.

    Attributes after construction: `board` (SimBoard), `sim` (MujocoBackend stepping one physics
    step per apply), `calibration`, `t_phys` (s of AVR time the physics has reached),
    `invalid_pulses` (the pulses outside VALID_PULSE_US, ignored by the servos), `periods`
    (one dict per control period, times in s of AVR time: start_s; frame_s, when the period's
    SET_TARGETS entered UART0 after the start (None: no frame); pins_s, when every changed channel
    had completed a pulse of its new width after the start (None: nothing changed, or the board
    clamped the target); u_frame (6,), the frame's targets in command units (None: no frame);
    u_pins (6,), the servo targets the pins gave at the period's end).
    """

    def __init__(
        self,
        harness: Path,
        elf: Path,
        log_path: Path,
        sim_config=None,
        calibration: Calibration | None = None,
        max_sim_s: float = 3600.0,
    ):
        """harness, elf: from `build_harness` / `build_firmware`; log_path: the harness's event log;
        sim_config: a SimConfig whose control_dt_s is ignored (the rig steps the physics one
        timestep at a time; default SimConfig(): the default non-idealities, image and tip noise
        included); calibration: default `firmware_rig_calibration`; max_sim_s: the simulation stops
        after this much AVR time.

        Raises:
            RuntimeError: the harness does not start (its stderr in the message).
        """
        from continuum_bench.envs.mujoco_backend import MujocoBackend, SimConfig

        cfg = sim_config if sim_config is not None else SimConfig()
        timestep = mujoco.MjModel.from_xml_path(cfg.scene_path).opt.timestep
        self.sim = MujocoBackend(replace(cfg, control_dt_s=timestep))
        self.timestep_s = timestep
        self.calibration = calibration or firmware_rig_calibration(self.sim)
        self.sensors = RigSensors("firmware rig")
        self.sources, self.tracker = self.sensors.sources, self.sensors.tracker
        self.tracker.start()  # listening before any period publishes a tip (the backend's start() is a no-op then)
        self.backend_obj: HardwareBackend | None = None
        self.periods: list[dict] = []
        self._fall_s: list[list[float]] = [[] for _ in range(protocol.N_SERVOS)]  # per channel
        self._width_us: list[list[float]] = [[] for _ in range(protocol.N_SERVOS)]
        self._n_pulses_read = 0
        self.invalid_pulses: list = []  # Pulse records outside VALID_PULSE_US, which the servos ignored
        self._rx_parser = protocol.FrameParser(0)
        self._n_rx_read = 0
        self._targets: list[tuple[float, np.ndarray]] = []  # every SET_TARGETS: (arrival AVR s, cdeg per channel)
        try:
            self.board = SimBoard(harness, elf, log_path, speed=0.0, max_s=max_sim_s, gate=True)
            self.t_phys = self.board.run_until(BOOT_S)
        except BaseException:
            self.close()
            raise

    # -- the pins ---------------------------------------------------------------------------------
    def read_board(self) -> None:
        """Take the pulses and host frames the board's log has gained since the last call."""
        log = self.board.pulses()
        for p in log[self._n_pulses_read :]:
            if not VALID_PULSE_US[0] <= p.width_us <= VALID_PULSE_US[1]:
                self.invalid_pulses.append(p)
                continue
            self._fall_s[p.channel].append(p.rise_s + p.width_us * 1e-6)
            self._width_us[p.channel].append(p.width_us)
        self._n_pulses_read = len(log)
        rx = self.board.rx
        for t, byte in rx[self._n_rx_read :]:
            f = self._rx_parser.feed_byte(byte, int(t * 1000))
            if f is not None and f.type == protocol.Msg.SET_TARGETS:
                self._targets.append((t, protocol.parse_targets(f.payload)))
        self._n_rx_read = len(rx)

    def pin_u(self, t_s: float, hold_u: np.ndarray | None = None) -> np.ndarray:
        """The servos' targets at AVR time t_s, in input order (6,) command units: the width of the
        last valid pulse on each pin that ended at or before t_s, through the calibration. A pin
        without such a pulse gives hold_u's value (default: NaN)."""
        cal = self.calibration
        deg = np.full(protocol.N_SERVOS, np.nan)
        for ch in range(protocol.N_SERVOS):
            k = int(np.searchsorted(self._fall_s[ch], t_s, side="right")) - 1
            if k >= 0:
                deg[ch] = us_to_deg(self._width_us[ch][k])
        u = cal.deg_to_u(cal.from_board_order(deg))
        if hold_u is not None:
            u = np.where(np.isnan(u), hold_u, u)
        return u

    def _step_physics(self, t0: float, t1: float) -> None:
        n = int(round((t1 - t0) / self.timestep_s))
        if n < 1 or abs(n * self.timestep_s - (t1 - t0)) > 1e-9:
            raise ValueError(
                f"a control period of {t1 - t0:.6f} s is not a whole number of physics steps of {self.timestep_s} s"
            )
        for j in range(n):
            self.sim.apply(self.pin_u(t0 + j * self.timestep_s, hold_u=self.sim.servo_u))

    # -- the rig as the backend's Timebase -------------------------------------------------------
    def _publish(self) -> float:
        return self.sensors.publish(self.sim)

    def _advance(self, dt_s: float) -> tuple[float, float]:
        """Let the board's clock run from t_phys to t_phys + dt_s; returns (start, end) AVR s.

        Raises:
            RuntimeError: the link kept the board running past the end (a request or its reply
                took longer than the period).
        """
        t0, t1 = self.t_phys, self.t_phys + dt_s
        stopped = self.board.run_until(t1)
        if stopped - t1 > 1e-5:
            raise RuntimeError(
                f"firmware rig: the board's clock ran to {stopped:.5f} s, past the period end {t1:.5f} s, "
                "because the link was still talking; the physics cannot replay a period it did not cover"
            )
        self.read_board()
        return t0, t1

    def wait_period(self, dt_s: float) -> float:
        """One control period of dt_s AVR seconds: the board runs it, the physics replays its pins."""
        t0, t1 = self._advance(dt_s)
        self._step_physics(t0, t1)
        self.t_phys = t1
        self.periods.append(self._period_record(t0, t1))
        return self._publish()

    def _period_record(self, t0: float, t1: float) -> dict:
        """What the period [t0, t1) showed: when its frame entered UART0 and when the new widths
        were complete on the pins (s after t0; None: no frame, or no channel changed), and the
        servo targets the pins gave at t1."""
        frames = [(t, cdeg) for t, cdeg in self._targets if t0 <= t < t1]
        prev = [cdeg for t, cdeg in self._targets if t < t0]
        pins_s = None
        if frames and prev:
            cdeg = frames[0][1]
            for ch in np.flatnonzero(cdeg != prev[-1]):
                want_us = cdeg_to_us(int(cdeg[ch]))
                done = [
                    f
                    for f, w in zip(self._fall_s[ch], self._width_us[ch], strict=True)
                    if t0 <= f < t1 and round(w - FIRMWARE_TICK_US) == want_us
                ]
                if done:
                    pins_s = max(pins_s or 0.0, done[0] - t0)
        cal = self.calibration
        return {
            "start_s": t0,
            "frame_s": frames[0][0] - t0 if frames else None,
            "pins_s": pins_s,
            "u_frame": cal.deg_to_u(cal.from_board_order(frames[0][1] / 100.0)) if frames else None,
            "u_pins": self.pin_u(t1, self.sim.servo_u),
        }

    def wait_rest(self, duration_s: float, seed: int | None) -> float:
        """Hold the zero pose for max(duration_s, one control period) of AVR time, check every pin
        carries it, then reset the physics to the simulator's straight pose (reseeding its noise).

        Raises:
            ValueError: the rest would be longer than the board's link watchdog allows (150 ms).
            RuntimeError: a pin does not carry the zero pose's width at the end of the rest.
        """
        rest = max(float(duration_s), self.calibration.control_dt_s)
        if rest > 0.150:
            raise ValueError(
                f"firmware rig: a rest of {rest:.3f} s without frames would trip the board's "
                f"{protocol.WATCHDOG_MS} ms link watchdog; use reset_settle_s <= 0.15"
            )
        rest = round(rest / self.timestep_s) * self.timestep_s
        _, t1 = self._advance(rest)
        cal = self.calibration
        zero_us = SERVO_MIN_US + cal.to_board_order(cal.u_to_deg(np.zeros(N_INPUTS))) * (
            (SERVO_MAX_US - SERVO_MIN_US) / 180.0
        )
        for ch in range(protocol.N_SERVOS):
            recent = [
                w for f, w in zip(self._fall_s[ch], self._width_us[ch], strict=True) if t1 - PWM_PERIOD_S <= f <= t1
            ]
            if not recent or abs(recent[-1] - zero_us[ch]) > ZERO_POSE_TOL_US:
                raise RuntimeError(
                    f"firmware rig: after the rest, pin channel {ch} carries {recent[-1:] or 'no pulse'} us, "
                    f"not the zero pose's {zero_us[ch]:.1f} us"
                )
        self.sim.reset(seed)
        self.t_phys = t1
        return self._publish()

    def set_obstacle(self, position_m) -> float:
        self.sim.set_obstacle(position_m)
        return self._publish()

    # -- construction ----------------------------------------------------------------------------
    def make_backend(self, config: HardwareConfig | None = None) -> HardwareBackend:
        """The real HardwareBackend on the board's pty (no heartbeat: see the module docstring)."""
        cfg = config or HardwareConfig(
            reply_timeout_s=REPLY_TIMEOUT_S,
            heartbeat_period_s=0.0,
            handshake_timeout_s=10.0,
            camera=CameraConfig(frozen_after_frames=0, fresh_timeout_s=5.0),
        )
        self.backend_obj = rig_backend(self, cfg)
        return self.backend_obj

    def close(self) -> None:
        if self.backend_obj is not None:
            self.backend_obj.close()
        board = getattr(self, "board", None)
        if board is not None:
            board.close()
        self.sensors.close()  # the backend closes the tracker too; a second close does nothing
        self.sim.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
