"""`continuum-bench compare`: every contender on the same references, seeds and time budget.

The paper's comparison: N (default 12) random reachable reference shapes, recorded on the robot at
random commands like the regulation task, each run for the regulation duration (10 s) from the
straight pose; the final maximum shape error per view is the score. Then the obstacle
instances (default 10; contact or not, minimum 3D clearance). Optionally (`include_tasks`) the tracking
and self-motion (default 10) tasks too, for the contenders that can run them (DVIK needs a static
goal image, so it cannot track). Obstacle and self-motion rates come with 95 % Wilson intervals,
and the instances' witnesses (envs/witness.py) are reported as the "witness" row.

All contenders see the same task instances (recorded once), the same episode seeds
(`seed * 1000 + i`) and the same number of control periods. Controllers that need a checkpoint are
loaded from the cache (`cache_dir`) or trained there with their default budget when missing.

The paper's four comparative claims become tests on the medians of the final max shape error over
the references (`paper_claims`): (a) node's view-2 error is close to its view-1 error, median
view 2 ≤ `CLOSE_RATIO` × median view 1 + `CLOSE_SLACK_PX`; (b) DVIK's view-2 error is much larger
than its view-1 error, median view 2 ≥ `MUCH_LARGER_RATIO` × median view 1; (c) node's view-1
median is smaller than DVIK's; (d) node has no contact in any obstacle instance and DVIK has
contact in at least one, stated with both contact-free rates (and node_mpc's). A claim whose
contenders did not run is "not tested".

Outputs in `out_dir`: comparison.json (per-episode metrics per contender, summary, the paper's
claims with the numbers and whether each reproduced), comparison.md (the table and the claims),
boxplot_view1.png and boxplot_view2.png (final shape error per contender; both from
harness/compare_report.py), and episodes/CONTENDER/*.npz when `save_episodes`.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from continuum_bench.envs.tasks import (
    DEFAULT_EPISODES,
    TaskConfig,
    obstacle_tasks,
    regulation_tasks,
    self_motion_tasks,
    tracking_tasks,
)
from continuum_bench.harness.cache import ensure_selfmodels
from continuum_bench.harness.compare_report import markdown, plot_boxplots
from continuum_bench.harness.contenders import CONTROLLER_NAMES, CONTROLLERS, make_controller
from continuum_bench.harness.evaluate import (
    EvalConfig,
    _jsonable,
    check_checkpoints,
    check_torch_threads,
    instance_metrics,
    summarize,
    summarize_witnesses,
)
from continuum_bench.harness.metrics import episode_metrics
from continuum_bench.harness.runner import run_episode, unsupported_reason
from continuum_bench.harness.stats import success_rate

COMPARISON_SCHEMA_VERSION = (
    3  # 2: obstacle/self-motion rates, witnesses, claim (d) as rates; 3: the rates' clearances, worst errors, chatter
)
DEFAULT_CONTROLLERS = tuple(n for n in CONTROLLER_NAMES if not CONTROLLERS[n].slow)
# Thresholds that turn the paper's words into tests (stated in comparison.md with the outcome).
CLOSE_RATIO = 1.5  # (a) "close": median view-2 error <= 1.5 x median view-1 error + CLOSE_SLACK_PX
CLOSE_SLACK_PX = 0.5
MUCH_LARGER_RATIO = 2.0  # (b) "much larger": median view-2 error >= 2 x median view-1 error


@dataclass(frozen=True, kw_only=True)
class CompareConfig:
    controllers: tuple[str, ...] = DEFAULT_CONTROLLERS
    seed: int = 0
    n_references: int = 12
    n_obstacle: int = DEFAULT_EPISODES["obstacle"]
    n_self_motion: int = DEFAULT_EPISODES["self_motion"]  # with include_tasks
    include_tasks: bool = True  # also tracking (both paths) and self-motion
    out_dir: str = "results/compare"
    cache_dir: str = "results/cache"
    n_samples: int = 1000
    checkpoints: dict = field(default_factory=dict)  # controller -> checkpoint path
    torch_threads: int = 1  # torch.set_num_threads for the run (as EvalConfig.torch_threads)
    save_episodes: bool = True
    task_config: TaskConfig = TaskConfig()

    def __post_init__(self):
        unknown = [c for c in self.controllers if c not in CONTROLLERS]
        if unknown or not self.controllers:
            raise ValueError(f"unknown controllers {unknown}; choose from {', '.join(CONTROLLER_NAMES)}")
        check_checkpoints(self.checkpoints)
        check_torch_threads(self.torch_threads)
        if self.n_references < 1 or self.n_obstacle < 0 or self.n_self_motion < 0:
            raise ValueError("need n_references >= 1, n_obstacle >= 0 and n_self_motion >= 0")


def build_instances(env, planner, cfg: CompareConfig) -> list:
    """The shared task instances: references, obstacle case(s), then (optionally) tracking and self-motion."""
    rng = np.random.default_rng(cfg.seed)
    refs = [
        replace(inst, name=f"reference_{i:02d}")
        for i, inst in enumerate(regulation_tasks(env, rng, cfg.n_references, cfg.task_config))
    ]
    out = refs + obstacle_tasks(env, planner, rng, cfg.n_obstacle, cfg.task_config)
    if cfg.include_tasks:
        out += tracking_tasks(env, rng, cfg.task_config) + self_motion_tasks(
            env, planner, rng, cfg.n_self_motion, cfg.task_config
        )
    return out


def summarize_contender(episodes: list[dict]) -> dict:
    refs = [e for e in episodes if e["task"] == "regulation"]
    out: dict = {"references": len(refs)}
    if refs:
        fin = np.array([e["shape_err_px"]["final_max"] for e in refs])  # (n, 2)
        tip = np.array([e["tip_err_m"]["final"] for e in refs])
        out.update(
            {
                "final_shape_px_view1": fin[:, 0].tolist(),
                "final_shape_px_view2": fin[:, 1].tolist(),
                "median_final_shape_px": np.median(fin, axis=0).tolist(),
                "mean_final_shape_px": fin.mean(0).tolist(),
                "median_final_tip_mm": float(1e3 * np.median(tip)),
                "regulation_passed": int(sum(e["success"] for e in refs)),
            }
        )
    tasks = summarize(episodes)  # eval's per-task numbers (harness/evaluate.py)
    for task in ("obstacle", "self_motion"):
        eps = [e for e in episodes if e["task"] == task]
        if eps:
            t = tasks[task]
            free = sum(e["contact"] is False for e in eps)
            rates = {
                **{k: t[k] for k in ("episodes", "passed", "success_rate")},
                "contact_free": free,
                "contact_free_rate": success_rate(free, len(eps)).as_dict(),
                **{
                    k: t[k]
                    for k in ("min_clearance_mm", "worst_final_shape_px", "worst_final_tip_mm", "worst_chatter_periods")
                },
            }
            if task == "self_motion":
                drifts = [e["tip_drift_max_m"] for e in eps if e.get("tip_drift_max_m") is not None]
                rates["worst_tip_drift_mm"] = 1e3 * max(drifts) if drifts else None
            out[f"{task}_rates"] = rates
    obst = [e for e in episodes if e["task"] == "obstacle"]
    if obst:
        out["obstacle"] = [
            {
                "name": e["name"],
                "contact": e["contact"],
                "min_clearance_m": e["min_clearance_m"],
                "final_shape_px": e["shape_err_px"]["final_max"],
                "success": e["success"],
            }
            for e in obst
        ]
    for task in ("tracking", "self_motion"):
        eps = [e for e in episodes if e["task"] == task]
        if eps:
            out[task] = [
                {
                    "name": e["name"],
                    "max_shape_px": e["shape_err_px"]["max"],
                    "mean_tip_mm": 1e3 * e["tip_err_m"]["mean"],
                    "contact": e["contact"],
                    "tip_drift_max_mm": None if e.get("tip_drift_max_m") is None else 1e3 * e["tip_drift_max_m"],
                    "success": e["success"],
                }
                for e in eps
            ]
    return out


def paper_claims(summary: dict) -> list[dict]:
    """The paper's four comparative claims, each with the numbers and 'reproduced' true/false/None (not run)."""
    node, dvik = summary.get("node"), summary.get("dvik")

    def med(s):
        return None if s is None or "median_final_shape_px" not in s else s["median_final_shape_px"]

    claims = []
    m = med(node)
    claims.append(
        {
            "id": "a",
            "claim": "the self-model controller's view-2 error is close to its view-1 error",
            "test": f"median view-2 <= {CLOSE_RATIO} x median view-1 + {CLOSE_SLACK_PX} px "
            "(node, final max shape error)",
            "numbers": m,
            "reproduced": None if m is None else bool(m[1] <= CLOSE_RATIO * m[0] + CLOSE_SLACK_PX),
        }
    )
    d = med(dvik)
    claims.append(
        {
            "id": "b",
            "claim": "DVIK's view-2 error is much larger than its view-1 error",
            "test": f"median view-2 >= {MUCH_LARGER_RATIO} x median view-1 (dvik)",
            "numbers": d,
            "reproduced": None if d is None else bool(d[1] >= MUCH_LARGER_RATIO * d[0]),
        }
    )
    claims.append(
        {
            "id": "c",
            "claim": "the self-model controller's view-1 error is smaller than DVIK's",
            "test": "median view-1 (node) < median view-1 (dvik)",
            "numbers": None if m is None or d is None else {"node": m[0], "dvik": d[0]},
            "reproduced": None if m is None or d is None else bool(m[0] < d[0]),
        }
    )
    rates = {
        n: summary[n]["obstacle_rates"] for n in ("node", "node_mpc", "dvik") if "obstacle_rates" in summary.get(n, {})
    }
    tested = "node" in rates and "dvik" in rates
    claims.append(
        {
            "id": "d",
            "claim": "with the obstacle, the self-model controller avoids contact and DVIK does not",
            "test": "no contact in any obstacle instance (node, the paper's controller) and contact in at least "
            "one (dvik); contact-free rates with 95 % Wilson intervals, node_mpc's beside when it ran",
            "numbers": {
                n: f"{r['contact_free']}/{r['episodes']} contact-free "
                f"({100 * r['contact_free_rate']['ci95_low']:.0f}-{100 * r['contact_free_rate']['ci95_high']:.0f} %)"
                for n, r in rates.items()
            }
            or None,
            "reproduced": None
            if not tested
            else bool(
                rates["node"]["contact_free"] == rates["node"]["episodes"]
                and rates["dvik"]["contact_free"] < rates["dvik"]["episodes"]
            ),
        }
    )
    return claims


def run_compare(cfg: CompareConfig, log=print) -> dict:
    import torch

    from continuum_bench.envs.env import TendonRobotEnv

    t_start = time.perf_counter()
    torch.set_num_threads(cfg.torch_threads)
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ecfg = EvalConfig(
        seed=cfg.seed,
        cache_dir=cfg.cache_dir,
        n_samples=cfg.n_samples,
        checkpoints=dict(cfg.checkpoints),
        video=False,
        torch_threads=cfg.torch_threads,
    )
    env = TendonRobotEnv(obs_mode="image")
    planner = TendonRobotEnv(obs_mode="projected")
    results: dict = {"episodes": {}, "skipped": {}, "wall_s": {}, "witness": {}}
    try:
        # Every contender's artefacts first, so a failure to train shows before the long part.
        controllers = {}
        for name in cfg.controllers:
            models = None
            if CONTROLLERS[name].uses_selfmodels:
                models = ensure_selfmodels(ecfg, log, cfg.checkpoints.get(name))[0]
            controllers[name] = make_controller(name, models, env, "fd", ecfg, log)
        log("recording the shared references on the robot ...")
        instances = build_instances(env, planner, cfg)
        certified = [{"task": i.task, **instance_metrics(i, cfg.task_config)} for i in instances if i.witness]
        results["witness"] = {
            t: summarize_witnesses([e for e in certified if e["task"] == t]) for t in ("obstacle", "self_motion")
        }
        for name, ctrl in controllers.items():
            t0 = time.perf_counter()
            eps, skipped = [], []
            for i, inst in enumerate(instances):
                why = unsupported_reason(ctrl, inst)
                if why is not None:
                    skipped.append({"name": inst.name, "reason": why})
                    continue
                rec = run_episode(env, ctrl, inst, seed=cfg.seed * 1000 + i, controller_name=name)
                if cfg.save_episodes:
                    (out / "episodes" / name).mkdir(parents=True, exist_ok=True)
                    rec.save(out / "episodes" / name / f"{inst.name}.npz")
                m = episode_metrics(rec)
                eps.append(m)
                log(
                    f"{name:8s} {inst.name:18s} final {m['shape_err_px']['final_max'][0]:6.2f} / "
                    f"{m['shape_err_px']['final_max'][1]:6.2f} px  tip {1e3 * m['tip_err_m']['final']:6.2f} mm  "
                    f"contact {m['contact']}"
                )
            results["episodes"][name] = eps
            results["skipped"][name] = skipped
            results["wall_s"][name] = time.perf_counter() - t0
    finally:
        env.close()
        planner.close()
    summary = {name: summarize_contender(eps) for name, eps in results["episodes"].items()}
    comparison = {
        "schema_version": COMPARISON_SCHEMA_VERSION,
        "seed": cfg.seed,
        "controllers": list(cfg.controllers),
        "config": _jsonable(asdict(cfg)),
        "protocol": {
            "n_references": cfg.n_references,
            "reference_duration_s": cfg.task_config.regulation_duration_s,
            "episode_seeds": "seed * 1000 + episode index, the same for every contender",
            "obs_mode": "image",
        },
        "summary": summary,
        "claims": paper_claims(summary),
        **results,
        "total_wall_s": time.perf_counter() - t_start,
    }
    comparison = _jsonable(comparison)
    (out / "comparison.json").write_text(json.dumps(comparison, indent=2))
    plot_boxplots(summary, out)
    (out / "comparison.md").write_text(markdown(comparison))
    return comparison
