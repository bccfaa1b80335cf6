"""Sim-in-the-loop closed loop through the firmware: one regulation episode of the benchmark,

    host controller -> HardwareBackend -> protocol over the pty -> continuum_servo ELF in simavr
    -> pulses on the servo pins -> servo targets (calibration) -> MuJoCo robot -> rendered views
    and the UDP tip -> HardwareBackend -> controller,

must meet the regulation bar (final shape error <= 2 px in both views, final tip error <= 1.5 mm).
The rig is tests/support/simavr/firmware_rig.py (lock-stepped AVR and physics clocks; its
docstring says how the two times agree). The robot has the default non-idealities (image and tip
noise, cable friction). The reference is the benchmark's: regulation_00 of `continuum-bench eval
--seed 0`, recorded on the simulator.

In the default suite the controller is the oracle (the hybrid law with the simulator's own
one-period Jacobians, here of a mirror of the rig's robot): no training. The paper's controller
(node, learned self-models) runs in the slow test on the cached seed-0 self-models (trained when
missing):

    pytest -m slow -s tests/test_firmware_closed_loop.py

Needs the firmware toolchain and simavr; without them these tests skip with the reason, unless
CONTINUUM_BENCH_REQUIRE_FIRMWARE=1 (set by .ci/run when it installed them), where they fail.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import pytest

from continuum_bench.envs.env import TendonRobotEnv
from continuum_bench.envs.hardware import protocol
from continuum_bench.envs.mujoco_backend import MujocoBackend, SimConfig
from continuum_bench.envs.oracle import SimulatorJacobian
from continuum_bench.envs.tasks import regulation_tasks
from continuum_bench.harness.metrics import BARS, episode_metrics
from continuum_bench.harness.runner import run_episode

sys.path.insert(0, str(Path(__file__).resolve().parent))
from support.simavr.firmware_rig import FirmwareRig  # noqa: E402
from support.simavr.simboard import (  # noqa: E402
    PWM_PERIOD_S,
    SERVO_MAX_US,
    SERVO_MIN_US,
    build_firmware,
    build_harness,
    require_toolchain,
)

SEED = 0  # regulation_00 of `continuum-bench eval --seed 0`, episode seed 0
CACHE_DIR = Path(__file__).resolve().parents[1] / "results" / "cache"  # eval's default cache, from any cwd
PIN_TOL_US = 1.0  # pins vs frame: the firmware's whole-us rounding (-1..0) + its 0.5 us tick + edge jitter
RUNT_MAX_US = 20.0  # a runt after a raised OCR lasts the difference of the two values (a few us)


@pytest.fixture(scope="module")
def firmware(tmp_path_factory):
    """The harness and the default firmware build (skips or fails without the toolchain)."""
    require_toolchain()
    root = tmp_path_factory.mktemp("simavr_closed_loop")
    (root / "fw").mkdir()
    return {"harness": build_harness(root), "elf": build_firmware(root / "fw")}


@pytest.fixture(scope="module")
def regulation_00():
    """The eval's first regulation instance for seed 0 (same env settings, same rng draws)."""
    env = TendonRobotEnv(obs_mode="image")
    try:
        return regulation_tasks(env, np.random.default_rng(SEED), 1)[0]
    finally:
        env.close()


class MirroredJacobian:
    """The oracle's Jacobian at the rig's robot state: `SimulatorJacobian` on a second, render-free
    MujocoBackend (one control period per apply) that copies the rig's physics state first.

    Call with u (6,) -> (J_s (24, 6) px, J_p (3, 6) m) per unit command; the rig's robot is only read.
    """

    def __init__(self, rig: FirmwareRig, control_dt_s: float):
        self.rig = rig
        self.mirror = MujocoBackend(SimConfig(control_dt_s=control_dt_s, render=False))
        self.jacobian = SimulatorJacobian(self.mirror)

    def __call__(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self.mirror.restore_state(self.rig.sim.save_state())
        return self.jacobian(u)


def oracle_controller(rig: FirmwareRig, env: TendonRobotEnv):
    from continuum_bench.baselines.reference import OracleController
    from continuum_bench.control.hybrid import law_config

    base = env.backend.base_pixels()
    dt = env.backend.control_dt_s
    return OracleController(
        MirroredJacobian(rig, dt), np.stack([base[v] for v in env.views]), law_config("stacked"), control_dt_s=dt
    )


def node_controller(rig: FirmwareRig, env: TendonRobotEnv):
    """node as `continuum-bench eval` builds it: the seed-0 self-models from results/cache."""
    import torch

    from continuum_bench.harness.cache import ensure_selfmodels
    from continuum_bench.harness.contenders import make_controller
    from continuum_bench.harness.evaluate import EvalConfig

    torch.set_num_threads(1)
    cfg = EvalConfig(seed=SEED, cache_dir=str(CACHE_DIR))
    models, path = ensure_selfmodels(cfg, print)
    print(f"node: self-models {path}")
    return make_controller("node", models, env, cfg.jacobian, cfg)


def run_through_firmware(firmware, log_path: Path, inst, make_ctl) -> dict:
    """One episode of inst through the firmware rig; returns metrics, the rig's periods and the board's counters."""
    t_wall = time.perf_counter()
    with FirmwareRig(firmware["harness"], firmware["elf"], log_path) as rig:
        env = TendonRobotEnv(backend="hardware", rig=rig)
        try:
            ctl = make_ctl(rig, env)
            rec = run_episode(env, ctl, inst, seed=SEED, controller_name=ctl.name, progress=False)
            status = env.backend.link.status()
            host_u = env.backend.servo_u.copy()
            report = env.backend.report()
            deg_per_u = float(np.abs(rig.calibration.u_to_deg(np.ones(6)) - rig.calibration.u_to_deg(np.zeros(6)))[0])
        finally:
            env.close()
        out = {
            "metrics": episode_metrics(rec),
            "periods": rig.periods[-inst.n_steps :],
            "status": status,
            "host_u": host_u,
            "report": report,
            "invalid_us": [q.width_us for q in rig.invalid_pulses],
            "n_pulses": len(rig.board.pulse_log),
            "resets": list(rig.board.resets),
            "errors": list(rig.board.errors),
            "avr_s": rig.t_phys,
            "u_per_us": 180.0 / (SERVO_MAX_US - SERVO_MIN_US) / deg_per_u,
            "wall_s": time.perf_counter() - t_wall,
        }
    return out


def check_chain(res: dict, inst, dt: float) -> str:
    """The episode went through the firmware: asserts and returns a summary line."""
    periods = res["periods"]
    assert len(periods) == inst.n_steps
    starts = np.array([p["start_s"] for p in periods])
    # consecutive periods of exactly dt of AVR time: the physics covered the board's clock
    np.testing.assert_allclose(np.diff(starts), dt, atol=1e-9)
    assert all(p["frame_s"] is not None for p in periods), "a period without its SET_TARGETS frame"
    frame_s = np.array([p["frame_s"] for p in periods])
    pins_s = np.array([p["pins_s"] for p in periods if p["pins_s"] is not None])
    assert frame_s.max() < 0.005 and len(pins_s) > 0 and pins_s.max() < dt
    # at every period's end the servo targets the pins gave are the frame's, to the pulse resolution
    d_u = np.array([np.abs(p["u_pins"] - p["u_frame"]).max() for p in periods])
    assert d_u.max() <= PIN_TOL_US * res["u_per_us"], d_u.max()
    np.testing.assert_allclose(periods[-1]["u_frame"], res["host_u"], atol=1e-4)  # frame = host command
    st = res["status"]
    assert st.watchdog_trips == 0 and st.actuations >= inst.n_steps and st.rx_rejected == 0
    assert res["resets"] == [] and res["errors"] == []
    # the only pulses the servos ignored are simavr's OCR-update glitches (firmware_rig.py), and rare:
    # high through the rest of a PWM period and the next pulse, or a runt of a few us
    invalid = np.array(res["invalid_us"])
    period_us = PWM_PERIOD_S * 1e6
    missed = (invalid > period_us + 500) & (invalid < period_us + 2500)
    runt = invalid < RUNT_MAX_US
    assert (missed | runt).all(), invalid
    assert len(invalid) <= 0.01 * res["n_pulses"], (len(invalid), res["n_pulses"])
    link = res["report"]["link"]
    assert link["retries"] == 0 and link["nacks"] == 0
    late = pins_s > PWM_PERIOD_S + 0.005  # a PWM period later: a simavr glitch pulse came first
    return (
        f"{len(periods)} periods of {dt * 1e3:.0f} ms AVR time; frame in UART0 {1e3 * frame_s.min():.2f}.."
        f"{1e3 * frame_s.max():.2f} ms and new widths complete on the pins {1e3 * pins_s[~late].min():.1f}.."
        f"{1e3 * pins_s[~late].max():.1f} ms into the period ({late.sum()} of {len(pins_s)} periods one PWM "
        f"period later, <= {1e3 * pins_s.max():.1f} ms); pins vs frame at period end <= {d_u.max():.5f} u "
        f"({d_u.max() / res['u_per_us']:.2f} us); {len(invalid)} of {res['n_pulses']} pulses ignored as "
        f"simavr OCR glitches ({missed.sum()} missed compares, {runt.sum()} runts); board: "
        f"{st.actuations} actuations, {st.watchdog_trips} "
        f"watchdog trips, {st.rx_rejected} rejected; {res['avr_s']:.2f} s of AVR time in {res['wall_s']:.1f} s"
    )


def summary(name: str, m: dict) -> str:
    se = m["shape_err_px"]["final_max"]
    return (
        f"{name} regulation_00 through the firmware: final shape error {se[0]:.2f} / {se[1]:.2f} px "
        f"(view1 / view2), final tip error {m['tip_err_m']['final'] * 1e3:.2f} mm, max shape "
        f"{max(m['shape_err_px']['max']):.1f} px, chatter {m['chatter_periods']} periods"
    )


def assert_regulation_bar(m: dict) -> None:
    bar = BARS["regulation"]
    assert max(m["shape_err_px"]["final_max"]) <= bar["final_shape_px"], m["shape_err_px"]
    assert m["tip_err_m"]["final"] <= bar["final_tip_m"], m["tip_err_m"]
    assert m["success"], m["bars"]


def test_oracle_regulation_through_the_firmware_meets_the_bar(firmware, regulation_00, tmp_path):
    res = run_through_firmware(firmware, tmp_path / "board.log", regulation_00, oracle_controller)
    chain = check_chain(res, regulation_00, 0.05)
    print(f"\n{summary('oracle', res['metrics'])}\n  {chain}")
    assert_regulation_bar(res["metrics"])


@pytest.mark.slow
def test_node_regulation_through_the_firmware_meets_the_bar(firmware, regulation_00, tmp_path):
    res = run_through_firmware(firmware, tmp_path / "board.log", regulation_00, node_controller)
    chain = check_chain(res, regulation_00, 0.05)
    print(f"\n{summary('node', res['metrics'])}\n  {chain}")
    assert_regulation_bar(res["metrics"])


def test_pin_record_drives_the_servo_targets(firmware, tmp_path):
    """The physics' servo targets come from the pins, not the host: a frame injected past the host
    (raw SET_TARGETS on the link) moves the pins and with them the targets the rig reads, and the
    targets before the first pulse on a pin are the hold value."""
    from continuum_bench.envs.hardware.link import LinkConfig, SerialLink

    with FirmwareRig(firmware["harness"], firmware["elf"], tmp_path / "board.log") as rig:
        rig.read_board()
        assert np.isnan(rig.pin_u(rig.t_phys)).all()  # power-up: outputs off, no pulse yet
        np.testing.assert_array_equal(rig.pin_u(rig.t_phys, hold_u=np.full(6, 0.25)), 0.25)
        link = SerialLink(LinkConfig(port=rig.board.port, reply_timeout_s=0.2, heartbeat_period_s=0.0))
        link.open()
        try:
            cal = rig.calibration
            link.configure(
                protocol.deg_to_cdeg(cal.min_deg),
                protocol.deg_to_cdeg(cal.max_deg),
                protocol.deg_to_cdeg(cal.safe_pose_deg),
                int(round(cal.max_step_deg_per_period * 100)),
            )
            u = np.array([0.1, -0.2, 0.05, 0.0, -0.1, 0.2])
            link.set_targets(protocol.deg_to_cdeg(cal.to_board_order(cal.u_to_deg(u))))
            rig.wait_period(0.05)  # the new widths reach the pins within the period ...
            rig.wait_period(0.05)  # ... and the servos (350 deg/s) reach them within the next
            got = rig.periods[-1]["u_pins"]
            assert np.abs(got - u).max() <= 1.5 * 180.0 / (SERVO_MAX_US - SERVO_MIN_US) / 60.0, got
            assert np.abs(rig.sim.servo_u - u).max() < 0.02  # the simulated servos followed the pins
        finally:
            link.close_port()
