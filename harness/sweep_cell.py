"""One sweep cell, and the per-seed preparation it depends on; both run in a worker process.

`run_cell(payload)` evaluates one controller on one task's instances for one seed under one
condition: the instances come from `build_tasks` with `np.random.default_rng(seed)` and episode i
runs with seed `seed * 1000 + i`, as in `continuum-bench eval --tasks TASK` (harness/evaluate.py),
but on the condition's robot (harness/conditions.py) for the episode env and the planner env
alike, without videos, figures or episode files. Self-models (and DVIK, RL policies) come from the
evaluation cache, trained on the nominal robot; `prepare(payload)` builds those entries before a
seed's cells run, so that the cells only load them (the cache's file locks keep concurrent
builders apart anyway).

Both return a JSON-ready dict and never raise: an exception becomes {"status": "failed",
"error": "Type: message", "traceback": ...}, so one failing cell does not stop a sweep.
"""

from __future__ import annotations

import os
import socket
import time
import traceback

WORKER_ENV = {  # one core per worker: the math libraries' own thread pools stay at one thread
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "LP_NUM_THREADS": "1",  # Mesa's llvmpipe renderer, when EGL falls back to it
    "TQDM_DISABLE": "1",
}


def eval_settings(payload: dict):
    """The EvalConfig of a cell or preparation (`payload` from harness/sweep.py `cell_payload`).

    Raises:
        ValueError: settings EvalConfig rejects (law, Jacobian, checkpoints).
    """
    from continuum_bench.harness.evaluate import EvalConfig
    from continuum_bench.harness.sweep_spec import task_config

    task = payload.get("task")
    return EvalConfig(
        controller=payload["controller"],
        tasks=(task,) if task else ("regulation",),
        seed=payload["seed"],
        episodes={task: payload["episodes"]} if task and task != "tracking" else {},
        cache_dir=payload["cache_dir"],
        n_samples=payload["n_samples"],
        node_epochs=payload["node_epochs"],
        jacobian=payload["jacobian"],
        law=payload["law"],
        video=False,
        task_config=task_config(payload["task_config"]),
        checkpoints=dict(payload["checkpoints"]),
        torch_threads=payload["torch_threads"],
    )


def _pin_threads(n: int) -> None:
    import cv2
    import torch

    torch.set_num_threads(n)
    cv2.setNumThreads(1)


def _failure(exc: BaseException, t0: float, log_lines: list[str]) -> dict:
    return {
        "status": "failed",
        "error": f"{type(exc).__name__}: {exc}",
        "traceback": traceback.format_exc(),
        "wall_s": time.perf_counter() - t0,
        "log": log_lines[-20:],
        "host": socket.gethostname(),
        "pid": os.getpid(),
    }


def prepare(payload: dict) -> dict:
    """Build the cache entry `payload["need"]` ("selfmodels", "dvik", "sac" or "ppo") for its seed."""
    t0 = time.perf_counter()
    lines: list[str] = []
    try:
        from continuum_bench.harness import cache

        cfg = eval_settings(payload)
        _pin_threads(cfg.torch_threads)
        need = payload["need"]
        if need == "selfmodels":
            cache.ensure_selfmodels(cfg, lines.append)
        elif need == "dvik":
            cache.ensure_dvik(cfg, lines.append)
        else:
            cache.ensure_rl(cfg, need, lines.append)
        return {"status": "ok", "wall_s": time.perf_counter() - t0, "log": lines[-20:]}
    except Exception as exc:  # noqa: BLE001  (recorded, the sweep goes on)
        return _failure(exc, t0, lines)


def run_cell(payload: dict) -> dict:
    """Evaluate one cell; {"status": "ok", "episodes": [metrics per episode], "skipped": [...], ...}.

    `wall_s` and `cpu_s` (this process's CPU time in the cell, all threads): a cell that waited for
    a core has wall_s well above cpu_s.
    """
    t0, c0 = time.perf_counter(), time.process_time()
    lines: list[str] = []
    env = planner = None
    try:
        import numpy as np

        from continuum_bench.envs.env import TendonRobotEnv
        from continuum_bench.envs.tasks import build_tasks
        from continuum_bench.harness.cache import ensure_selfmodels
        from continuum_bench.harness.conditions import condition_sim_config
        from continuum_bench.harness.contenders import CONTROLLERS, make_controller
        from continuum_bench.harness.evaluate import instance_metrics
        from continuum_bench.harness.metrics import episode_metrics
        from continuum_bench.harness.runner import run_episode, unsupported_reason

        cfg = eval_settings(payload)
        _pin_threads(cfg.torch_threads)
        models, ckpt = (
            ensure_selfmodels(cfg, lines.append, cfg.checkpoints.get(cfg.controller))
            if CONTROLLERS[cfg.controller].uses_selfmodels
            else (None, None)
        )
        sim = condition_sim_config(payload["condition"], seed=cfg.seed)
        env = TendonRobotEnv(obs_mode="image", sim_config=sim)
        planner = TendonRobotEnv(obs_mode="projected", sim_config=sim)
        controller = make_controller(cfg.controller, models, env, cfg.jacobian, cfg, lines.append)
        rng = np.random.default_rng(cfg.seed)
        instances = build_tasks(env, planner, cfg.tasks, rng, dict(cfg.episodes), cfg.task_config)
        episodes, skipped = [], []
        for i, inst in enumerate(instances):
            why = unsupported_reason(controller, inst)
            if why is not None:
                skipped.append({"name": inst.name, "reason": f"{cfg.controller} {why}"})
                continue
            episode_seed = cfg.seed * 1000 + i
            rec = run_episode(env, controller, inst, seed=episode_seed, controller_name=cfg.controller, progress=False)
            m = episode_metrics(rec)
            m.update(instance_metrics(inst, cfg.task_config))
            m["episode_index"], m["episode_seed"] = i, episode_seed
            episodes.append(m)
        return {
            "status": "ok",
            "episodes": episodes,
            "skipped": skipped,
            "selfmodel_sha256": None if models is None else models.meta.get("sha256"),
            "selfmodel_checkpoint": None if ckpt is None else str(ckpt),
            "wall_s": time.perf_counter() - t0,
            "cpu_s": time.process_time() - c0,
            "log": lines[-20:],
            "host": socket.gethostname(),
            "pid": os.getpid(),
        }
    except Exception as exc:  # noqa: BLE001  (recorded, the sweep goes on)
        return _failure(exc, t0, lines)
    finally:
        for e in (env, planner):
            if e is not None:
                e.close()
