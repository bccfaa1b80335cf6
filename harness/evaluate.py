"""`continuum-bench eval`: data and self-models (cached), the four tasks, metrics, report, videos."""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from continuum_bench.envs.tasks import TASKS, TaskConfig, build_tasks
from continuum_bench.harness.metrics import BARS, episode_metrics
from continuum_bench.harness.runner import run_episode, unsupported_reason

RESULTS_SCHEMA_VERSION = 1
CONTROLLERS = ("node", "dvik", "sac", "ppo", "oracle", "broyden")


@dataclass(frozen=True, kw_only=True)
class EvalConfig:
    controller: str = "node"
    tasks: tuple[str, ...] = TASKS
    seed: int = 0
    episodes: dict = field(default_factory=lambda: {"regulation": 4, "obstacle": 1, "self_motion": 1})
    out_dir: str = "results/eval"
    cache_dir: str = "results/cache"
    n_samples: int = 1000  # exploration samples when no dataset is cached
    node_epochs: int | None = None  # None: NodeConfig's default
    jacobian: str = "fd"
    law: str = "stacked"  # hybrid law of node/oracle/broyden: control/hybrid.py LAWS ("paper": the paper's sum)
    video: bool = True
    task_config: TaskConfig = TaskConfig()
    checkpoints: dict = field(default_factory=dict)  # controller name -> checkpoint path (overrides the cache)


def dataset_path(cfg: EvalConfig) -> Path:
    """Cache file of the exploration data; the schema version is in the name, so switching code
    versions does not re-collect over the other version's file."""
    from continuum_bench.selfmodel.dataset import SCHEMA_VERSION

    return Path(cfg.cache_dir) / f"dataset_v{SCHEMA_VERSION}_n{cfg.n_samples}_seed{cfg.seed}.npz"


def ensure_dataset(cfg: EvalConfig, log=print):
    """The cached exploration dataset for this seed, or a freshly collected (and cached) one."""
    from continuum_bench.selfmodel import dataset as D

    path = dataset_path(cfg)
    if path.exists():
        try:
            ds = D.load(path)
            log(f"dataset: loaded {path} ({len(ds)} samples)")
            return ds
        except D.DatasetError as exc:
            log(f"dataset: {exc}; collecting again")
    ds = D.collect(D.CollectConfig(n_samples=cfg.n_samples, seed=cfg.seed))
    D.save(ds, path)
    log(f"dataset: collected {len(ds)} samples -> {path}")
    return ds


def ensure_selfmodels(cfg: EvalConfig, log=print):
    """Load the cached checkpoint for this seed, or train one (on the cached or a new dataset) and cache it."""
    from continuum_bench.selfmodel import node as N

    ckpt_path = Path(cfg.cache_dir) / f"selfmodel_n{cfg.n_samples}_seed{cfg.seed}.pt"
    if ckpt_path.exists():
        try:
            models = N.load_selfmodels(ckpt_path)
            log(f"self-models: loaded {ckpt_path}")
            return models, ckpt_path
        except N.CheckpointError as exc:
            log(f"self-models: {exc}; training again")
    ds = ensure_dataset(cfg, log)
    node_cfg = N.NodeConfig(seed=cfg.seed) if cfg.node_epochs is None else N.NodeConfig(seed=cfg.seed, epochs=cfg.node_epochs)
    models, report = N.train_selfmodels(ds, node_cfg)
    N.save_selfmodels(models, ckpt_path)
    log(f"self-models: trained in {report['train_s_total']:.0f} s -> {ckpt_path}")
    log(format_training_report(report))
    return models, ckpt_path


def format_training_report(rep: dict) -> str:
    s, p = rep["shape"], rep["tip"]
    return (f"held-out one-step error: shape {s['one_step_mean_px']:.2f} px mean (hold-still baseline "
            f"{s['hold_baseline_mean_px']:.2f} px), tip {p['one_step_mean_mm']:.2f} mm mean (baseline "
            f"{p['hold_baseline_mean_mm']:.2f} mm); 20-step open-loop rollout: shape "
            f"{s['rollout20_mean_px'] or float('nan'):.2f} px, tip {p['rollout20_mean_mm'] or float('nan'):.2f} mm "
            f"({s['rollout_windows']} windows)")


def ensure_dvik(cfg: EvalConfig, log=print) -> Path:
    """The DVIK checkpoint for this seed (cached), trained on the same exploration data when missing."""
    from continuum_bench.baselines import dvik as V

    path = Path(cfg.checkpoints.get("dvik") or Path(cfg.cache_dir) / f"dvik_n{cfg.n_samples}_seed{cfg.seed}.pt")
    if path.exists():
        try:
            V.load_dvik_net(path)
            log(f"dvik: loaded {path}")
            return path
        except V.DvikError as exc:
            if "dvik" in cfg.checkpoints:
                raise
            log(f"dvik: {exc}; training again")
    elif "dvik" in cfg.checkpoints:
        raise FileNotFoundError(f"{path}: no such DVIK checkpoint; train one with `continuum-bench train dvik`")
    ds = ensure_dataset(cfg, log)
    net, meta = V.train_dvik(ds, V.DvikConfig(seed=cfg.seed))
    V.save_dvik(net, path, meta)
    log(f"dvik: trained -> {path}; {V.format_report(meta['report'])}")
    return path


def ensure_rl(cfg: EvalConfig, algo: str, log=print) -> Path:
    """The SB3 checkpoint folder for algo and this seed (cached), trained with the default budget when missing."""
    from continuum_bench.baselines import rl

    rl_cfg = rl.RlConfig(algo=algo, seed=cfg.seed)
    out = Path(cfg.checkpoints.get(algo) or Path(cfg.cache_dir) / f"rl_{algo}_seed{cfg.seed}")
    try:
        rl._resolve(out)  # the same lookup load_rl_controller does (folder, model.zip or model.json)
        log(f"{algo}: loaded {out}")
        return out
    except FileNotFoundError:
        if algo in cfg.checkpoints:
            raise
    log(f"{algo}: no checkpoint at {out}; training with the default budget ({rl_cfg.total_timesteps} steps)")
    rl.train_rl(rl_cfg, out)
    return out


def make_controller(name: str, models, env, jacobian: str = "fd", cfg: EvalConfig | None = None, log=print):
    """The controller `name` for this env. models: the self-models ("node" only); cfg: where the
    baselines' checkpoints are cached (they are trained when missing)."""
    from continuum_bench.control.hybrid import law_config
    from continuum_bench.control.obstacle import ObstacleAwareController

    cfg = cfg or EvalConfig()
    law = law_config(cfg.law)
    base = env.backend.base_pixels()
    base_px = np.stack([base[v] for v in env.views])
    dt = env.backend.control_dt_s
    if name == "node":
        return ObstacleAwareController(models, base_px, replace(law, jacobian=jacobian), control_dt_s=dt)
    if name == "oracle":
        from continuum_bench.baselines.reference import OracleController
        from continuum_bench.envs.oracle import SimulatorJacobian

        return OracleController(SimulatorJacobian(env.backend), base_px, law, control_dt_s=dt)
    if name == "broyden":
        from continuum_bench.baselines.reference import BroydenController

        return BroydenController(base_px, law, control_dt_s=dt)
    if name == "dvik":
        from continuum_bench.baselines.dvik import load_dvik

        return load_dvik(ensure_dvik(cfg, log))
    if name in ("sac", "ppo"):
        from continuum_bench.baselines.rl import load_rl_controller

        return load_rl_controller(ensure_rl(cfg, name, log), name=name)
    raise ValueError(f"unknown controller {name!r}; available: {', '.join(CONTROLLERS)}")


def summarize(episodes: list[dict]) -> dict:
    out = {}
    for task in TASKS:
        eps = [e for e in episodes if e["task"] == task]
        if not eps:
            continue
        out[task] = {
            "episodes": len(eps),
            "passed": sum(e["success"] for e in eps),
            "worst_final_shape_px": max(max(e["shape_err_px"]["final_max"]) for e in eps),
            "worst_max_shape_px": max(max(e["shape_err_px"]["max"]) for e in eps),
            "worst_final_tip_mm": 1e3 * max(e["tip_err_m"]["final"] for e in eps),
            "worst_mean_tip_mm": 1e3 * max(e["tip_err_m"]["mean"] for e in eps),
            "worst_max_tip_mm": 1e3 * max(e["tip_err_m"]["max"] for e in eps),
            "any_contact": any(e["contact"] for e in eps),
        }
    return out


def run_eval(cfg: EvalConfig, log=print) -> dict:
    from continuum_bench.envs.env import TendonRobotEnv
    from continuum_bench.harness.report import write_report

    t_start = time.perf_counter()
    out = Path(cfg.out_dir)
    (out / "episodes").mkdir(parents=True, exist_ok=True)
    models, ckpt = ensure_selfmodels(cfg, log) if cfg.controller == "node" else (None, None)
    env = TendonRobotEnv(obs_mode="image", render_mode="rgb_array" if cfg.video else None)
    planner = TendonRobotEnv(obs_mode="projected")
    try:
        controller = make_controller(cfg.controller, models, env, cfg.jacobian, cfg, log)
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
            rec = run_episode(env, controller, inst, seed=cfg.seed * 1000 + i, controller_name=cfg.controller,
                              video_path=video)
            rec.save(out / "episodes" / f"{inst.name}.npz")
            m = episode_metrics(rec)
            records.append(rec)
            metrics.append(m)
            log(f"{inst.name:22s} final shape {max(m['shape_err_px']['final_max']):5.2f} px  max {max(m['shape_err_px']['max']):5.2f} px  "
                f"tip final {m['tip_err_m']['final'] * 1e3:5.2f} mm mean {m['tip_err_m']['mean'] * 1e3:5.2f} mm  "
                f"contact {m['contact']}  {'PASS' if m['success'] else 'FAIL'}  ({rec.wall_s:.0f} s)")
    finally:
        env.close()
        planner.close()
    results = {
        "schema_version": RESULTS_SCHEMA_VERSION,
        "controller": cfg.controller,
        "seed": cfg.seed,
        "config": _jsonable(asdict(cfg)),
        "selfmodel": None if models is None else {"checkpoint": str(ckpt), **models.meta.get("report", {})},
        "bars": BARS,
        "episodes": metrics,
        "summary": summarize(metrics),
        "wall_s": time.perf_counter() - t_start,
    }
    (out / "metrics.json").write_text(json.dumps(_jsonable(results), indent=2))
    write_report(out, results, records)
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
