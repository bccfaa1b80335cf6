"""`continuum-bench eval`: data and self-models (cached), the four tasks, metrics, report, videos."""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from continuum_bench.checkpoint import write_json
from continuum_bench.envs.tasks import DEFAULT_EPISODES, TASK_NAMES, TaskConfig, build_tasks
from continuum_bench.envs.witness import WITNESS_BARS
from continuum_bench.harness.cache import ensure_selfmodels
from continuum_bench.harness.contenders import CONTROLLERS, make_controller
from continuum_bench.harness.metrics import BARS, RUN_BARS, episode_metrics, judge_run, predict_ms_summary
from continuum_bench.harness.runner import run_episode, unsupported_reason
from continuum_bench.harness.stats import success_rate

# 2: per-episode "witness" and "instance", per-task "witness"; 3: "predict_ms"; 4: "run_bars"
RESULTS_SCHEMA_VERSION = 4


@dataclass(frozen=True, kw_only=True)
class EvalConfig:
    controller: str = "node"
    tasks: tuple[str, ...] = TASK_NAMES
    seed: int = 0
    episodes: dict = field(default_factory=lambda: dict(DEFAULT_EPISODES))
    out_dir: str = "results/eval"
    cache_dir: str = "results/cache"
    n_samples: int = 1000  # exploration samples when no dataset is cached
    node_epochs: int | None = None  # None: NodeConfig's default
    jacobian: str = "fd"
    law: str = "stacked"  # hybrid law of node/oracle/broyden: control/hybrid.py LAWS ("paper": the paper's sum)
    video: bool = True
    task_config: TaskConfig = TaskConfig()
    checkpoints: dict = field(default_factory=dict)  # controller name -> checkpoint path (overrides the cache)
    torch_threads: int = 1  # torch.set_num_threads for the run (training included): docs/decisions.md §19

    def __post_init__(self):
        """Raises ValueError naming the field and the choices, before anything runs."""
        from continuum_bench.control.hybrid import LAWS
        from continuum_bench.control.jacobians import JACOBIAN_MODES

        if self.controller not in CONTROLLERS:
            raise ValueError(f"unknown controller {self.controller!r}; choose from {', '.join(CONTROLLERS)}")
        unknown = sorted(set(self.tasks) - set(TASK_NAMES))
        if unknown or not self.tasks:
            raise ValueError(f"unknown tasks {unknown}; choose from {', '.join(TASK_NAMES)}")
        if self.jacobian not in JACOBIAN_MODES:
            raise ValueError(f"jacobian must be one of {JACOBIAN_MODES}, got {self.jacobian!r}")
        if self.law not in LAWS:
            raise ValueError(f"law must be one of {tuple(LAWS)}, got {self.law!r}")
        bad = {
            k: v
            for k, v in self.episodes.items()
            if k not in TASK_NAMES or isinstance(v, bool) or not isinstance(v, int) or v < 0
        }
        if bad:
            raise ValueError(f"episodes must map task names to counts >= 0, got {bad}")
        check_checkpoints(self.checkpoints)
        check_torch_threads(self.torch_threads)


def check_torch_threads(n) -> None:
    """Raises ValueError unless n is an integer >= 1."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"torch_threads must be an integer >= 1, got {n!r}")


def check_checkpoints(checkpoints: dict) -> None:
    """Raises ValueError for a checkpoint named for a controller that is unknown or has none to load."""
    for name in checkpoints:
        if name not in CONTROLLERS:
            raise ValueError(f"checkpoint given for unknown controller {name!r}; choose from {', '.join(CONTROLLERS)}")
        if not CONTROLLERS[name].takes_checkpoint:
            raise ValueError(
                f"{name} has no checkpoint to load ({CONTROLLERS[name].summary}); drop --checkpoint for it"
            )


def instance_metrics(inst, task_config: TaskConfig) -> dict:
    """What the instance itself records: its witness's metrics and bars, and how many draws it took."""
    w = inst.witness
    out: dict = {"instance": dict(inst.info), "witness": None}
    if w is not None:
        out["witness"] = {**w.metrics.as_dict(), "within_bars": WITNESS_BARS[inst.task](w.metrics, task_config.witness)}
    return out


def summarize_witnesses(episodes: list[dict]) -> dict | None:
    """The witnesses' numbers over one task's episodes (None: no witnesses); the bars' quantities of that task."""
    ws = [e["witness"] for e in episodes if e.get("witness")]
    if not ws:
        return None
    out = {
        "instances": len(ws),
        "within_bars": sum(bool(w["within_bars"]) for w in ws),
        "contacts": sum(bool(w["contact"]) for w in ws),
        "min_clearance_mm": 1e3 * min(w["min_clearance_m"] for w in ws),
        "draws": sum(int((e.get("instance") or {}).get("draws", 0)) for e in episodes),
        "draws_without_witness": sum(int((e.get("instance") or {}).get("no_witness", 0)) for e in episodes),
    }
    if episodes[0]["task"] == "self_motion":
        out["worst_tip_drift_mm"] = 1e3 * max(w["tip_drift_max_m"] for w in ws)
    else:
        out["worst_final_shape_px"] = max(max(w["final_shape_err_px"]) for w in ws)
        out["worst_final_tip_mm"] = 1e3 * max(w["final_tip_err_m"] for w in ws)
    return out


def summarize(episodes: list[dict]) -> dict:
    out = {}
    for task in TASK_NAMES:
        eps = [e for e in episodes if e["task"] == task]
        if not eps:
            continue
        passed = sum(e["success"] for e in eps)
        clearances = [e["min_clearance_m"] for e in eps if e["min_clearance_m"] is not None]
        out[task] = {
            "episodes": len(eps),
            "passed": passed,
            "success_rate": success_rate(passed, len(eps)).as_dict(),
            "contacts": sum(bool(e["contact"]) for e in eps),
            "min_clearance_mm": 1e3 * min(clearances) if clearances else None,
            "worst_chatter_periods": max(e["chatter_periods"] for e in eps),
            "chatter_guard_episodes": sum(bool(e.get("chatter_guard_periods")) for e in eps),
            "predict_ms": predict_ms_summary(eps),
            "worst_final_shape_px": max(max(e["shape_err_px"]["final_max"]) for e in eps),
            "worst_max_shape_px": max(max(e["shape_err_px"]["max"]) for e in eps),
            "worst_final_tip_mm": 1e3 * max(e["tip_err_m"]["final"] for e in eps),
            "worst_mean_tip_mm": 1e3 * max(e["tip_err_m"]["mean"] for e in eps),
            "worst_max_tip_mm": 1e3 * max(e["tip_err_m"]["max"] for e in eps),
            "any_contact": any(e["contact"] for e in eps),
            "witness": summarize_witnesses(eps),
        }
    return out


RUN_ARTEFACTS = ("metrics.json", "report.md", "manifest.json", "episodes", "figures", "videos")


MANIFEST_TOOL = "continuum-bench eval"


def _is_results_folder(out: Path) -> bool:
    """Whether `out` holds an earlier run of this tool (its manifest.json, or a metrics.json of ours)."""
    for name, key in (("manifest.json", "tool"), ("metrics.json", "bars")):
        try:
            d = json.loads((out / name).read_text())
        except (OSError, ValueError):
            continue
        if isinstance(d, dict) and (d.get(key) == MANIFEST_TOOL if key == "tool" else key in d):
            return True
    return False


def check_out_dir(out: Path) -> None:
    """Raises ValueError when `out` holds files but no earlier run of this tool (nothing is touched)."""
    if out.exists() and any(out.iterdir()) and not _is_results_folder(out):
        raise ValueError(
            f"{out} is not empty and holds no earlier continuum-bench eval run (manifest.json); choose another --out"
        )


def start_run(out: Path, cfg: EvalConfig, log=print) -> None:
    """Make `out` a fresh results folder: a previous run's artefacts (`RUN_ARTEFACTS`) are removed,
    so the folder is never a mix of runs, and manifest.json records this run (status "running"
    until `finish_run`).

    Raises:
        ValueError: see `check_out_dir`.
    """
    import platform
    import shutil
    import sys
    from datetime import datetime, timezone
    from importlib.metadata import version

    check_out_dir(out)
    if out.exists() and any(out.iterdir()):
        for name in RUN_ARTEFACTS:
            p = out / name
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()
        log(f"{out}: removed the previous run's results")
    out.mkdir(parents=True, exist_ok=True)
    versions = {"python": platform.python_version()}
    for pkg in ("continuum-bench", "numpy", "torch", "mujoco", "gymnasium"):
        try:
            versions[pkg] = version(pkg)
        except Exception:  # noqa: BLE001  (not installed as a distribution)
            versions[pkg] = None
    write_json(
        out / "manifest.json",
        {
            "tool": MANIFEST_TOOL,
            "command": sys.argv,
            "controller": cfg.controller,
            "seed": cfg.seed,
            "versions": versions,
            "started": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "status": "running",
        },
    )


def finish_run(out: Path, status: str) -> None:
    """Mark the run in out/manifest.json "complete" or "failed", with its end time."""
    from datetime import datetime, timezone

    manifest = json.loads((out / "manifest.json").read_text())
    manifest.update(status=status, finished=datetime.now(timezone.utc).isoformat(timespec="seconds"))
    write_json(out / "manifest.json", manifest)


def run_eval(cfg: EvalConfig, log=print) -> dict:
    import torch

    from continuum_bench.envs.env import TendonRobotEnv
    from continuum_bench.harness.report import write_report

    t_start = time.perf_counter()
    torch.set_num_threads(cfg.torch_threads)
    out = Path(cfg.out_dir)
    check_out_dir(out)
    models, ckpt = (
        ensure_selfmodels(cfg, log, cfg.checkpoints.get(cfg.controller))
        if CONTROLLERS[cfg.controller].uses_selfmodels
        else (None, None)
    )
    env = TendonRobotEnv(obs_mode="image", render_mode="rgb_array" if cfg.video else None)
    planner = TendonRobotEnv(obs_mode="projected")
    started = False
    try:
        controller = make_controller(cfg.controller, models, env, cfg.jacobian, cfg, log)
        start_run(out, cfg, log)  # only now, when everything loaded: a failed start keeps the last run
        started = True
        (out / "episodes").mkdir(parents=True, exist_ok=True)
        rng = np.random.default_rng(cfg.seed)
        log("recording the task references on the robot ...")
        instances = build_tasks(env, planner, tuple(cfg.tasks), rng, dict(cfg.episodes), cfg.task_config)
        records, metrics = [], []
        for i, inst in enumerate(instances):
            why = unsupported_reason(controller, inst)
            if why is not None:
                log(f"{inst.name:22s} skipped: {cfg.controller} {why}")
                continue
            video = out / "videos" / f"{inst.name}.mp4" if cfg.video else None
            rec = run_episode(
                env, controller, inst, seed=cfg.seed * 1000 + i, controller_name=cfg.controller, video_path=video
            )
            rec.save(out / "episodes" / f"{inst.name}.npz")
            m = episode_metrics(rec)
            m.update(instance_metrics(inst, cfg.task_config))
            records.append(rec)
            metrics.append(m)
            log(
                f"{inst.name:22s} final shape {max(m['shape_err_px']['final_max']):5.2f} px  "
                f"max {max(m['shape_err_px']['max']):5.2f} px  "
                f"tip final {m['tip_err_m']['final'] * 1e3:5.2f} mm mean {m['tip_err_m']['mean'] * 1e3:5.2f} mm  "
                f"contact {m['contact']}  {'PASS' if m['success'] else 'FAIL'}  ({rec.wall_s:.0f} s)"
            )
    except BaseException:
        if started:
            finish_run(out, "failed")
        raise
    finally:
        env.close()
        planner.close()
    summary = summarize(metrics)
    results = {
        "schema_version": RESULTS_SCHEMA_VERSION,
        "controller": cfg.controller,
        "seed": cfg.seed,
        "config": _jsonable(asdict(cfg)),
        "selfmodel": None
        if models is None
        else {
            "checkpoint": str(ckpt),
            "sha256": models.meta.get("sha256"),
            "node_config": models.meta.get("node_config"),
            "dataset_sha256": models.meta.get("dataset_sha256"),
            **models.meta.get("report", {}),
        },
        "checkpoint": controller.checkpoint,  # a contender's own weights (DVIK, RL): as loaded
        "bars": BARS,
        "episodes": metrics,
        "summary": summary,
        "run_bars": {"bars": RUN_BARS, **judge_run(summary)},  # the benchmark's bars of a whole run
        "wall_s": time.perf_counter() - t_start,
    }
    write_report(out, results, records)
    write_json(out / "metrics.json", _jsonable(results))  # after every other result file
    finish_run(out, "complete")
    return results


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x
