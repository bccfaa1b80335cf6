"""Simulation in the loop: backend="hardware" over the fake board and fake cameras reproduces
backend="mujoco" (same seed, same actions; both noise-free, see rig.py for why)."""

import numpy as np
import pytest

from continuum_bench.contracts import BaseController
from continuum_bench.envs.env import TendonRobotEnv
from continuum_bench.envs.hardware import protocol
from continuum_bench.envs.hardware.rig import NOISE_FREE, SimRig
from continuum_bench.envs.mujoco_backend import SimConfig

PX_TOL, MM_TOL = 1.0, 1.0


def _actions(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.clip(np.cumsum(rng.uniform(-0.35, 0.35, (n, 6)), axis=0), -1.0, 1.0)


def test_env_episode_matches_mujoco_within_1px_1mm():
    acts = _actions(np.random.default_rng(11), 40)
    opts = {"initial_u": [0.3, -0.2, 0.1, 0.0, -0.3, 0.2], "settle_steps": 10}
    sim_env = TendonRobotEnv(backend="mujoco", sim_config=SimConfig(**NOISE_FREE))
    ref = [sim_env.reset(seed=5, options=opts)[0]] + [sim_env.step(a)[0] for a in acts]
    sim_env.close()
    with SimRig() as rig:
        env = TendonRobotEnv(backend="hardware", rig=rig)
        obs0, info0 = env.reset(seed=5, options=opts)
        got = [obs0] + [env.step(a)[0] for a in acts]
        report = env.backend.report()
        assert info0["tip_available"]
        env.close()
        assert rig.board.snapshot()["state"] == protocol.BoardState.SAFE  # close() left the robot safe
    d_px = max(float(np.abs(a["shape"] - b["shape"]).max()) for a, b in zip(ref, got))
    d_mm = max(float(np.linalg.norm(a["tip"] - b["tip"])) for a, b in zip(ref, got)) * 1e3
    print(
        f"sim-in-the-loop env episode (41 observations): max shape difference {d_px:.4f} px, "
        f"max tip difference {d_mm:.4f} mm; host clamps {report['host']['host_clamped']}, "
        f"board clamps {report['link']['board_clamped']}"
    )
    assert report["host"]["host_clamped"] > 0  # the rate limiter was exercised
    assert d_px <= PX_TOL and d_mm <= MM_TOL


class Scripted(BaseController):
    def __init__(self, actions):
        super().__init__()
        self.actions, self.k = actions, 0

    def reset(self):
        super().reset()
        self.k = 0

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        a = self.actions[self.k]
        self.k += 1
        return a, state


def test_harness_episode_matches_mujoco():
    from continuum_bench.envs.tasks import TaskInstance
    from continuum_bench.harness.runner import run_episode

    n = 30
    acts = _actions(np.random.default_rng(3), n)
    z24, z3 = np.zeros((n, 24)), np.zeros((n, 3))
    inst = TaskInstance(
        task="regulation",
        name="rig",
        n_steps=n,
        shape_ref=z24,
        shape_ref_rate=z24,
        tip_ref=z3,
        tip_ref_rate=z3,
        backbone_ref=np.zeros((31, 3)),
        initial_u=np.array([0.2, 0.0, -0.2, 0.1, 0.0, 0.0]),
        settle_steps=10,
    )
    sim_env = TendonRobotEnv(backend="mujoco", sim_config=SimConfig(**NOISE_FREE))
    rec_sim = run_episode(sim_env, Scripted(acts), inst, seed=9, progress=False)
    sim_env.close()
    with SimRig() as rig:
        env = TendonRobotEnv(backend="hardware", rig=rig)
        rec_hw = run_episode(env, Scripted(acts), inst, seed=9, progress=False)
        assert env.backend.ground_truth()["source"] == "simulation-in-the-loop"
        env.close()
    d_px = float(np.abs(rec_sim.shape - rec_hw.shape).max())
    d_mm = float(np.linalg.norm(rec_sim.tip - rec_hw.tip, axis=1).max()) * 1e3
    d_bb = float(np.linalg.norm(rec_sim.backbone - rec_hw.backbone, axis=-1).max()) * 1e3
    print(
        f"sim-in-the-loop harness episode ({n} steps): max shape {d_px:.4f} px, max tip {d_mm:.4f} mm, "
        f"max backbone {d_bb:.4f} mm"
    )
    assert d_px <= PX_TOL and d_mm <= MM_TOL and d_bb <= MM_TOL
    assert np.allclose(rec_sim.u, rec_hw.u)


def test_real_hardware_has_no_ground_truth_and_refuses_projected():
    with pytest.raises(ValueError, match="obs_mode='image'"):
        TendonRobotEnv(backend="hardware", obs_mode="projected", calibration="x.json")
    with pytest.raises(ValueError, match="calibration=PATH"):
        TendonRobotEnv(backend="hardware")
