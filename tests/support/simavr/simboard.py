"""The continuum_servo firmware running in simavr (board_sim.c), seen from Python.

`SimBoard` starts the harness on a firmware ELF, exposes the board's pty (`port`, for
`SerialLink` / `HardwareBackend`) and parses the harness's event log: servo pulses with their
simulated rise time and width, bytes in and out of UART0, MCU resets. Times are simulated
seconds since power-up (the harness counts CPU cycles at `freq_hz`).

    elf = build_firmware(tmp_dir)                  # build_firmware.sh, the .elf it keeps
    with SimBoard(build_harness(tmp_dir), elf, tmp_dir / "log.txt") as board:
        link = SerialLink(LinkConfig(port=board.port))
        ...
        board.wait_sim_s(board.now_s() + 0.1)      # let 100 ms of simulated time pass
        board.pulses(channel=0, after_s=t)         # [(rise_s, width_us), ...]

With `gate=True` the harness runs in lock step (board_sim.c --gate): simulated time stands still
except up to the barrier that `run_until(t_s)` raises and while the link is talking, so a host-side
simulation (firmware_rig.py) decides how far the board's clock may run.
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

from continuum_bench.envs.hardware import protocol
from continuum_bench.envs.hardware.protocol import Frame

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[2]
HARNESS_SRC = HERE / "board_sim.c"
BUILD_SCRIPT = REPO / "assets" / "firmware" / "build_firmware.sh"
SIMAVR_INCLUDE = Path("/usr/include/simavr")

# Debian packages that provide what these tests need.
FIRMWARE_PKGS = "arduino-core-avr gcc-avr avr-libc arduino-builder arduino-ctags"
SIMAVR_PKGS = "simavr libsimavr-dev libsimavrparts1"

SERVO_MIN_US = 544  # continuum_servo.ino: 0 cdeg
SERVO_MAX_US = 2400  # continuum_servo.ino: 18000 cdeg
PWM_PERIOD_S = 0.020  # timers 3 and 4: ICR = 39999 at 0.5 us per tick


def missing_tools() -> list[str]:
    """What is missing to build the firmware and the harness and run them (empty: all present)."""
    missing = [t for t in ("arduino-builder", "avr-gcc", "arduino-ctags", "gcc") if shutil.which(t) is None]
    if not Path("/usr/share/arduino/hardware/arduino/avr").is_dir():
        missing.append("arduino-core-avr")
    if not (SIMAVR_INCLUDE / "sim_avr.h").is_file() or not (SIMAVR_INCLUDE / "parts" / "uart_pty.h").is_file():
        missing.append("libsimavr-dev")
    libdirs = [Path("/usr/lib/x86_64-linux-gnu"), Path("/usr/lib/aarch64-linux-gnu"), Path("/usr/lib")]
    if not any((d / "libsimavrparts.so").exists() for d in libdirs):
        missing.append("libsimavrparts1 (libsimavrparts.so)")
    return missing


def require_toolchain() -> None:
    """For a test fixture: skip (with what to install) when `missing_tools()` is not empty, unless
    CONTINUUM_BENCH_REQUIRE_FIRMWARE=1 (set by .ci/run once it installed the packages): then fail."""
    import pytest

    missing = missing_tools()
    if not missing:
        return
    if os.environ.get("CONTINUUM_BENCH_REQUIRE_FIRMWARE") == "1":
        pytest.fail(f"CONTINUUM_BENCH_REQUIRE_FIRMWARE=1 but the firmware simulator toolchain is missing: {missing}")
    pytest.skip(
        f"firmware simulator toolchain not installed ({', '.join(missing)}); apt-get install gcc "
        f"{FIRMWARE_PKGS} {SIMAVR_PKGS} (CI sets CONTINUUM_BENCH_REQUIRE_FIRMWARE=1)"
    )


def cdeg_to_us(cdeg: int) -> int:
    """The firmware's angle -> pulse mapping (integer arithmetic, as continuum_servo.ino)."""
    cdeg = min(int(cdeg), 18000)
    return SERVO_MIN_US + (cdeg * (SERVO_MAX_US - SERVO_MIN_US)) // 18000


def deg_to_us_exact(deg: float) -> float:
    """The calibrated mapping without the firmware's integer rounding: 0..180 deg -> 544..2400 us."""
    return SERVO_MIN_US + deg / 180.0 * (SERVO_MAX_US - SERVO_MIN_US)


def build_harness(out_dir: Path) -> Path:
    """Compile board_sim.c against libsimavr with strict warnings; returns the executable."""
    out = Path(out_dir) / "board_sim"
    cmd = [
        shutil.which("gcc") or "gcc",
        "-std=c99",
        "-O2",
        "-Wall",
        "-Wextra",
        "-Werror",
        f"-I{SIMAVR_INCLUDE}",
        str(HARNESS_SRC),
        "-o",
        str(out),
        "-lsimavr",
        "-lsimavrparts",
        "-lpthread",
        "-lutil",
    ]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    if res.returncode != 0:
        raise RuntimeError(f"building the simavr harness failed:\n{' '.join(cmd)}\n{res.stdout}{res.stderr}")
    return out


def build_firmware(out_dir: Path, test_flags: str = "") -> Path:
    """Run build_firmware.sh into out_dir (test_flags: CONTINUUM_SERVO_TEST_FLAGS); returns the .elf."""
    env = dict(os.environ, CONTINUUM_SERVO_TEST_FLAGS=test_flags)
    res = subprocess.run(
        ["bash", str(BUILD_SCRIPT), str(out_dir)], capture_output=True, text=True, timeout=300, env=env
    )
    if res.returncode != 0:
        raise RuntimeError(f"build_firmware.sh failed ({test_flags or 'default build'}):\n{res.stdout}{res.stderr}")
    elf = Path(out_dir) / "continuum_servo.ino.elf"
    if not elf.is_file():
        raise RuntimeError(f"build_firmware.sh succeeded but left no ELF at {elf}")
    return elf


def _frames(stream: list[tuple[float, int]]) -> list[tuple[float, Frame]]:
    parser = protocol.FrameParser(0)
    out = []
    for t, byte in stream:
        f = parser.feed_byte(byte, int(t * 1000))
        if f is not None:
            out.append((t, f))
    return out


@dataclass(frozen=True)
class Pulse:
    channel: int
    rise_s: float  # simulated time of the rising edge
    width_us: float  # high time


class SimBoard:
    """One simulated board: the harness process, its pty and its parsed event log."""

    def __init__(
        self,
        harness: Path,
        elf: Path,
        log_path: Path,
        speed: float = 1.0,
        max_s: float = 120.0,
        gate: bool = False,
    ):
        """speed: simulated seconds per wall second at most (1.0 keeps the host's wall-clock
        heartbeat and reply timeouts meaningful; ignored with gate); max_s: the simulation stops
        after this long (simulated s); gate: lock step, the clock runs only as `run_until` allows
        and while the link talks (module docstring).

        Raises:
            RuntimeError: the harness exited without printing its pty (the message has its stderr).
        """
        self.log_path = Path(log_path)
        self.stderr_path = self.log_path.with_suffix(".stderr.txt")
        self.gate = gate
        cmd = [str(harness), str(elf), str(self.log_path), "--speed", str(speed), "--max-s", str(max_s)]
        with open(self.stderr_path, "w") as err:
            self._proc = subprocess.Popen(
                cmd + (["--gate"] if gate else []),
                stdin=subprocess.PIPE if gate else None,
                stdout=subprocess.PIPE,
                stderr=err,
                text=True,
            )
        self.port = None
        for line in self._proc.stdout:
            if line.startswith("PTY "):
                self.port = line.split(None, 1)[1].strip()
                break
        if self.port is None:
            try:
                self._proc.wait(5)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
            finally:
                self._proc.stdout.close()
                if self._proc.stdin is not None:
                    self._proc.stdin.close()
            err = self.stderr_path.read_text()
            raise RuntimeError(f"the simavr harness exited without a pty (rc {self._proc.returncode}): {err}")
        self.freq_hz = 0
        self._fh = None
        self._partial = ""
        self._now_cycle = 0
        self.pulse_log: list[Pulse] = []
        self.rx: list[tuple[float, int]] = []  # (time s, byte) into the board
        self.tx: list[tuple[float, int]] = []  # (time s, byte) out of the board
        self.resets: list[tuple[float, int]] = []  # (time s, MCUSR)
        self.errors: list[str] = []
        self._paused_cycle = -1  # gate: the cycle of the last stop ("P" line)

    # -- log -----------------------------------------------------------------------------------
    def poll(self) -> None:
        """Read the log lines the harness has flushed since the last call."""
        if self._fh is None:
            if not self.log_path.exists():
                return
            self._fh = open(self.log_path)  # kept open: each poll reads what was appended
        chunk = self._fh.read()
        if not chunk:
            return
        data = self._partial + chunk
        lines = data.split("\n")
        self._partial = lines.pop()
        f = self.freq_hz
        for ln in lines:
            p = ln.split()
            if not p:
                continue
            k = p[0]
            if k == "C":
                self._now_cycle = int(p[1])
            elif k == "W":
                self.pulse_log.append(Pulse(int(p[1]), int(p[2]) / f, int(p[3]) * 1e6 / f))
            elif k == "R":
                self.rx.append((int(p[1]) / f, int(p[2], 16)))
            elif k == "T":
                self.tx.append((int(p[1]) / f, int(p[2], 16)))
            elif k == "X":
                self.resets.append((int(p[1]) / f, int(p[2], 16)))
            elif k == "P":
                self._paused_cycle = self._now_cycle = int(p[1])
            elif k == "FREQ":
                self.freq_hz = f = int(p[1])
            else:
                self.errors.append(ln)

    def now_s(self) -> float:
        """Simulated time the log has reached (s)."""
        self.poll()
        return self._now_cycle / self.freq_hz if self.freq_hz else 0.0

    def wait_sim_s(self, t_s: float, timeout_s: float = 60.0) -> None:
        """Block until the simulation has passed t_s simulated seconds (raises after timeout_s of wall time)."""
        deadline = time.monotonic() + timeout_s
        while self.now_s() < t_s:
            if self._proc.poll() is not None:
                raise RuntimeError(f"the simavr harness exited (rc {self._proc.returncode}) before t = {t_s:.3f} s")
            if time.monotonic() > deadline:
                raise TimeoutError(f"simulated time reached only {self.now_s():.3f} s of {t_s:.3f} s in {timeout_s} s")
            time.sleep(0.002)

    def run_until(self, t_s: float, timeout_s: float = 60.0) -> float:
        """gate only: raise the barrier to t_s (simulated s) and block until the CPU has stopped at
        or after it. Returns the simulated time it stopped at: t_s up to one instruction (< 1 us),
        later only if the link was still talking at t_s.

        Raises:
            RuntimeError: not a gated board, or the harness exited.
            TimeoutError: the CPU did not stop within timeout_s of wall time.
        """
        if not self.gate:
            raise RuntimeError("run_until needs a board started with gate=True")
        deadline = time.monotonic() + timeout_s
        while not self.freq_hz:  # the FREQ line comes first; it is there once the pty is
            self._check_alive(t_s)
            if time.monotonic() > deadline:
                raise TimeoutError("the simavr harness wrote no FREQ line")
            self.poll()
            time.sleep(0.001)
        cycle = math.ceil(t_s * self.freq_hz - 1e-6)
        self._proc.stdin.write(f"B {cycle}\n")
        self._proc.stdin.flush()
        while True:
            self.poll()
            if self._paused_cycle >= cycle:
                return self._paused_cycle / self.freq_hz
            self._check_alive(t_s)
            if time.monotonic() > deadline:
                raise TimeoutError(
                    f"the gated board did not stop at t = {t_s:.4f} s within {timeout_s} s "
                    f"(simulated time reached {self.now_s():.4f} s)"
                )
            time.sleep(0.0005)

    def _check_alive(self, t_s: float) -> None:
        if self._proc.poll() is not None:
            raise RuntimeError(
                f"the simavr harness exited (rc {self._proc.returncode}) before t = {t_s:.3f} s: "
                f"{self.stderr_path.read_text().strip()}"
            )

    def pulses(self, channel: int | None = None, after_s: float = 0.0, before_s: float = float("inf")) -> list[Pulse]:
        """Complete pulses whose rising edge lies in [after_s, before_s), optionally on one channel."""
        self.poll()
        return [
            p for p in self.pulse_log if after_s <= p.rise_s < before_s and (channel is None or p.channel == channel)
        ]

    def rx_frames(self) -> list[tuple[float, Frame]]:
        """Valid frames the board received, each with the simulated time its last byte entered UART0."""
        self.poll()
        return _frames(self.rx)

    def tx_frames(self) -> list[tuple[float, Frame]]:
        """Valid frames the board sent, each with the simulated time of its last byte."""
        self.poll()
        return _frames(self.tx)

    def last_rx_s(self) -> float:
        """Simulated time of the last byte the board received (s)."""
        self.poll()
        return self.rx[-1][0] if self.rx else 0.0

    # -- lifecycle -----------------------------------------------------------------------------
    def close(self) -> None:
        if self._proc.stdin is not None and not self._proc.stdin.closed:
            try:
                self._proc.stdin.close()  # gate: EOF ends the simulation
            except OSError:
                pass
        if self._proc.poll() is None:
            self._proc.terminate()
            try:
                self._proc.wait(5)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait(5)
        self.poll()
        if self._fh is not None:
            self._fh.close()
            self._fh = None
        if self._proc.stdout is not None:
            self._proc.stdout.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
