"""Speed benchmarks (not tests): env steps per second, real-time factor, encoder time per view."""

from __future__ import annotations

import time

import numpy as np

from continuum_bench.envs.env import TendonRobotEnv


def bench_env(n_steps: int = 200, seed: int = 0, repeats: int = 5, warmup_s: float = 2.0) -> dict:
    """Median over `repeats` runs of `n_steps` random-command control steps, per obs mode."""
    rng = np.random.default_rng(seed)
    results = {}
    for mode in ("image", "projected"):
        env = TendonRobotEnv(obs_mode=mode)
        env.reset(seed=seed)
        t_warm = time.perf_counter()
        while time.perf_counter() - t_warm < warmup_s:  # warm-up: GL context, caches, CPU clock
            env.step(rng.uniform(-1, 1, 6))
        walls = []
        for _ in range(repeats):
            actions = rng.uniform(-1, 1, (n_steps, 6))
            t0 = time.perf_counter()
            for a in actions:
                env.step(a)
            walls.append(time.perf_counter() - t0)
        wall = float(np.median(walls))
        dt = env.backend.control_dt_s
        results[mode] = {
            "steps_per_s": n_steps / wall,
            "real_time_factor": n_steps * dt / wall,
            "real_time_factor_range": [n_steps * dt / max(walls), n_steps * dt / min(walls)],
            "ms_per_step": wall / n_steps * 1e3,
            "control_dt_s": dt,
            "repeats": repeats,
        }
        if mode == "image":
            images = env.backend.capture()
            times = []
            for _ in range(50):
                for view, img in images.items():
                    t = time.perf_counter()
                    env.encoder.encode(view, img)
                    times.append(time.perf_counter() - t)
            results["encoder_ms_per_view"] = {
                "median": float(np.median(times) * 1e3),
                "p95": float(np.percentile(times, 95) * 1e3),
            }
        env.close()
    return results
