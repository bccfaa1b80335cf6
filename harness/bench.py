"""Speed benchmarks (not tests): env steps per second, real-time factor, encoder time per view."""

from __future__ import annotations

import time

import numpy as np

from continuum_bench.envs.env import TendonRobotEnv


def bench_env(n_steps: int = 200, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    results = {}
    for mode in ("image", "projected"):
        env = TendonRobotEnv(obs_mode=mode)
        env.reset(seed=seed)
        actions = rng.uniform(-1, 1, (n_steps, 6))
        for a in actions[:10]:  # warm-up (GL context, caches)
            env.step(a)
        t0 = time.perf_counter()
        for a in actions:
            env.step(a)
        wall = time.perf_counter() - t0
        dt = env.backend.control_dt_s
        results[mode] = {
            "steps_per_s": n_steps / wall,
            "real_time_factor": n_steps * dt / wall,
            "ms_per_step": wall / n_steps * 1e3,
            "control_dt_s": dt,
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
