"""Speed benchmarks (not tests): env steps per second, real-time factor, encoder time per view."""

from __future__ import annotations

import time

import numpy as np

from continuum_bench.envs.env import TendonRobotEnv


def bench_env(
    n_steps: int = 200, seed: int = 0, repeats: int = 5, warmup_s: float = 2.0, scene_path: str | None = None
) -> dict:
    """Median over `repeats` runs of `n_steps` random-command control steps, per obs mode (on the
    scene at `scene_path`; None = the benchmark's)."""
    rng = np.random.default_rng(seed)
    results = {}
    for mode in ("image", "projected"):
        env = TendonRobotEnv(obs_mode=mode, **({"scene_path": str(scene_path)} if scene_path else {}))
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


def bench_control(
    checkpoint: str | None = None, steps: int = 300, seed: int = 0, warmup_steps: int = 30, torch_threads: int = 1
) -> dict:
    """Median and 95th-percentile wall time of one node-controller step per Jacobian mode.

    One step = both self-model Jacobians, the damped pseudo-inverses, the obstacle terms of both
    views and the integration to the next command. States are drawn from a short random episode
    of the projected-mode env (render-free), with an obstacle in view. `torch_threads`: torch's
    intra-op threads (`torch.set_num_threads`; 1 is what eval uses by default).
    """
    import torch

    from continuum_bench.contracts import N_INPUTS, SHAPE_DIM, TIP_DIM
    from continuum_bench.control.hybrid import HybridConfig
    from continuum_bench.control.jacobians import JACOBIAN_MODES
    from continuum_bench.control.obstacle import ObstacleAwareController
    from continuum_bench.envs import bezier
    from continuum_bench.selfmodel import node

    torch.set_num_threads(torch_threads)
    if checkpoint:
        models = node.load_selfmodels(checkpoint)
    else:
        cfg = node.NodeConfig()
        models = node.SelfModels(
            node.NodeModel(SHAPE_DIM, cfg).eval(), node.NodeModel(TIP_DIM, cfg).eval(), {"control_dt_s": 0.05}
        )
    env = TendonRobotEnv(obs_mode="projected")
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    states = []
    for _ in range(50):
        obs, *_ = env.step(rng.uniform(-1, 1, N_INPUTS))
        states.append(obs)
    base = env.backend.base_pixels()
    base_px = np.stack([base[v] for v in env.views])
    cams = env.backend.camera_matrices()
    cameras_3x4 = np.stack([cams[v] for v in env.views])
    env.close()
    ref = states[0]
    out = {"modes": {}, "steps": steps, "checkpoint": checkpoint, "torch_threads": torch_threads}
    for mode in JACOBIAN_MODES:
        ctl = ObstacleAwareController(models, base_px, HybridConfig(jacobian=mode))
        times = []
        for k in range(warmup_steps + steps):
            o = dict(states[k % len(states)], shape_ref=ref["shape"], tip_ref=ref["tip"], obstacle_px=base_px + 60.0)
            t0 = time.perf_counter()
            ctl.predict(o)
            if k >= warmup_steps:
                times.append(time.perf_counter() - t0)
        ms = np.array(times) * 1e3
        out["modes"][mode] = {"median_ms": float(np.median(ms)), "p95_ms": float(np.percentile(ms, 95))}
    # node_mpc with the obstacle on the body in both views, so that every step plans (its slow path)
    from continuum_bench.control.mpc import PredictiveController

    # node_mpc: as eval runs it around a static obstacle (calibrated cameras, the obstacle fixed
    # where the first state's body is: the epipolar clearance of every predicted curve, its slowest
    # path); node_mpc_3d: calibrated cameras, the obstacle moves from state to state (the
    # self-motion path, 3D clearance); node_mpc_image: no cameras (image clearance, a rig without
    # calibration)
    first_p2 = bezier.split_shape_vector(np.asarray(states[0]["shape"], np.float64))[:, 1]
    for label, cameras, moving in (
        ("node_mpc", cameras_3x4, False),
        ("node_mpc_3d", cameras_3x4, True),
        ("node_mpc_image", None, True),
    ):
        ctl = PredictiveController(models, base_px, HybridConfig(jacobian="fd"))
        times, planned = [], 0
        for k in range(warmup_steps + steps):
            st = states[k % len(states)]
            cps = bezier.split_shape_vector(np.asarray(st["shape"], np.float64))  # (2, 6, 2); [:, 1] = p2, on the curve
            o = dict(
                st,
                shape_ref=ref["shape"],
                tip_ref=ref["tip"],
                obstacle_px=cps[:, 1] if moving else first_p2,
                obstacle_radius_px=np.full(2, 5.0),
            )
            if cameras is not None:
                o["camera_matrices"] = cameras
            t0 = time.perf_counter()
            ctl.predict(o)
            if k >= warmup_steps:
                times.append(time.perf_counter() - t0)
                planned += bool(ctl.last_terms.get("avoid"))
        ms = np.array(times) * 1e3
        out["modes"][label] = {
            "median_ms": float(np.median(ms)),
            "p95_ms": float(np.percentile(ms, 95)),
            "planning_fraction": planned / len(times),
        }
    return out
