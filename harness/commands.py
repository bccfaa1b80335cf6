"""The handlers of the `continuum-bench` subcommands: parsed arguments in, exit status out.

harness/cli.py builds the parser and binds each subcommand to one `cmd_*` function here. Heavy
imports (torch, MuJoCo, stable-baselines3) happen inside the handlers, so `--help` stays fast.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from continuum_bench.harness.contenders import CONTROLLER_NAMES


def cmd_demo(args: argparse.Namespace) -> int:
    from continuum_bench.harness.demo import run_demo

    summary = run_demo(Path(args.out), duration_s=args.duration_s, seed=args.seed, obstacle=not args.no_obstacle)
    print(f"wrote {summary['video']} ({summary['steps']} frames) and {summary['png']}")
    print(
        f"encodings held (untrusted) over the episode: {summary['held_encodings']}; "
        f"steps in contact with the obstacle: {summary['steps_in_contact']}"
    )
    return 0


def cmd_bench_env(args: argparse.Namespace) -> int:
    from continuum_bench.harness.bench import bench_env

    res = bench_env(n_steps=args.steps, seed=args.seed, repeats=args.repeats, scene_path=args.scene)
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    for mode in ("image", "projected"):
        r = res[mode]
        print(
            f"{mode:9s}: {r['steps_per_s']:7.1f} control steps/s, real-time factor "
            f"{r['real_time_factor']:5.2f}x (range {r['real_time_factor_range'][0]:.2f}-"
            f"{r['real_time_factor_range'][1]:.2f} over {r['repeats']} runs; {r['ms_per_step']:.2f} ms/step, "
            f"control_dt_s={r['control_dt_s']})"
        )
    e = res["encoder_ms_per_view"]
    print(f"encoder  : {e['median']:.2f} ms per view (median), {e['p95']:.2f} ms (95th percentile)")
    return 0


def cached_dataset_path(n_samples: int = 1000, seed: int = 0) -> Path:
    """The file `eval --samples n_samples --seed seed` collects into and reads (harness/cache.py)."""
    from continuum_bench.harness.cache import dataset_path
    from continuum_bench.harness.evaluate import EvalConfig

    return dataset_path(EvalConfig(n_samples=n_samples, seed=seed))


def _dataset_arg(args: argparse.Namespace) -> Path:
    """--data, or the main job's cached dataset; a missing file is a one-line error saying how to make it."""
    path = Path(args.data) if args.data is not None else cached_dataset_path()
    if not path.exists():
        raise FileNotFoundError(
            f"{path}: no such dataset; make it with `continuum-bench collect`"
            + ("" if args.data is not None else " (or `bash scripts/run_eval.sh`, which caches it)")
            + ", or name one with --data"
        )
    return path


def cmd_collect(args: argparse.Namespace) -> int:
    from continuum_bench.harness.cache import cache_lock
    from continuum_bench.selfmodel import dataset

    if args.out is not None:
        out = Path(args.out)
    elif args.obs_mode == "image":
        out = cached_dataset_path(args.samples, args.seed)  # what eval with these settings would collect
    else:
        from continuum_bench.harness.cache import robot_tag

        out = cached_dataset_path(args.samples, args.seed).with_name(
            f"dataset_projected_n{args.samples}_seed{args.seed}{robot_tag()}.npz"
        )
    if out.exists() and not args.force:
        raise FileExistsError(f"{out} exists; pass --force to overwrite it, or --out another file")
    ds = dataset.collect(dataset.CollectConfig(n_samples=args.samples, seed=args.seed, obs_mode=args.obs_mode))
    with cache_lock(out):  # an eval reading the same cache entry waits
        path = dataset.save(ds, out)
    print(
        f"wrote {path}: {len(ds)} samples (schema {dataset.SCHEMA} v{dataset.SCHEMA_VERSION}, seed {args.seed}, "
        f"{args.obs_mode} observations, control period {ds.control_dt_s} s)"
    )
    return 0


def cmd_train_selfmodel(args: argparse.Namespace) -> int:
    from continuum_bench.harness.cache import format_training_report
    from continuum_bench.selfmodel import dataset, node, training

    ds = dataset.load(_dataset_arg(args))
    kw = {"seed": args.seed}
    if args.epochs is not None:
        kw["epochs"] = args.epochs
    if args.ensemble is not None:
        kw["n_ensemble"] = args.ensemble
    if args.no_prev_u:
        kw["prev_u_input"] = False
    try:
        config = node.NodeConfig(**kw)
    except ValueError as exc:
        raise SystemExit(f"train selfmodel: {exc}") from exc
    models, report = training.train_selfmodels(ds, config)
    path = node.save_selfmodels(models, args.out)
    print(format_training_report(report))
    print(
        f"trained on {report['n_train']} samples, held out {report['n_val']}, in {report['train_s_total']:.0f} s; "
        f"wrote {path} and {path.with_suffix('.json')}"
    )
    return 0


def cmd_train_dvik(args: argparse.Namespace) -> int:
    from continuum_bench.baselines import dvik
    from continuum_bench.selfmodel import dataset

    data = _dataset_arg(args)
    ds = dataset.load(data)
    kw = {"seed": args.seed}
    if args.epochs is not None:
        kw["epochs"] = args.epochs
    if args.pairs_per_epoch is not None:
        kw["pairs_per_epoch"] = args.pairs_per_epoch
    try:
        net, meta = dvik.train_dvik(ds, dvik.DvikConfig(**kw))
    except dvik.DvikError as exc:
        print(f"{data}: {exc}", file=sys.stderr)
        return 2
    path = dvik.save_dvik(net, args.out, meta)
    print(dvik.format_report(meta["report"]))
    print(f"wrote {path} and {path.with_suffix('.json')}")
    return 0


def cmd_train_rl(args: argparse.Namespace) -> int:
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        print(
            "`train rl` needs stable-baselines3, which is not installed; install it with `pip install -e .[rl]`",
            file=sys.stderr,
        )
        return 2
    from continuum_bench.baselines import rl

    if args.her and args.algo != "sac":
        print("--her needs an off-policy algorithm: use --algo sac", file=sys.stderr)
        return 2
    kw = {"algo": args.algo, "seed": args.seed, "her": args.her, "timesteps": args.timesteps}
    if args.episode_steps is not None:
        kw["episode_steps"] = args.episode_steps
    if args.eval_episodes is not None:
        kw["eval_episodes"] = args.eval_episodes
    if args.max_wall_min is not None:
        kw["max_wall_s"] = 60.0 * args.max_wall_min
    cfg = rl.RlConfig(**kw)
    out = Path(args.out) if args.out else rl.default_out_dir(cfg)
    try:
        meta = rl.train_rl(cfg, out, tensorboard_dir=args.tensorboard, progress=not args.no_progress)
    except ImportError as exc:
        print(str(exc), file=sys.stderr)
        return 2
    f = meta["final_eval"]
    v = f["final_shape_err_px_max_per_view"]
    print(
        f"trained {cfg.algo}{' + HER' if cfg.her else ''} for {meta['timesteps_done']} steps in {meta['wall_s']:.0f} s "
        f"({meta['steps_per_s']:.0f} steps/s); final eval on {f['episodes']} goals: shape {v[0]:.2f} / {v[1]:.2f} px "
        f"(view 1 / view 2), tip {1e3 * f['final_tip_err_m']:.2f} mm, success {f['success_rate']:.0%}"
    )
    if meta["stopped_by_wall_limit"]:
        print(f"stopped by --max-wall-min after {meta['timesteps_done']} of {cfg.total_timesteps} steps")
    print(f"wrote {meta['paths']['model']}, {meta['paths']['sidecar']} and {meta['paths']['curve']}")
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from continuum_bench.envs.tasks import TASK_NAMES
    from continuum_bench.harness.evaluate import EvalConfig, run_eval
    from continuum_bench.harness.metrics import run_bars_text

    tasks = TASK_NAMES if args.tasks == "all" else tuple(t.strip() for t in args.tasks.split(","))
    bad = set(tasks) - set(TASK_NAMES)
    if bad:
        print(f"unknown task(s) {sorted(bad)}; choose from {', '.join(TASK_NAMES)} or 'all'", file=sys.stderr)
        return 2
    episodes = {
        "regulation": args.episodes,
        "obstacle": args.obstacle_episodes,
        "self_motion": args.self_motion_episodes,
    }
    cfg = EvalConfig(
        controller=args.controller,
        tasks=tasks,
        seed=args.seed,
        episodes=episodes,
        out_dir=args.out,
        cache_dir=args.cache,
        n_samples=args.samples,
        node_epochs=args.epochs,
        jacobian=args.jacobian,
        law=args.law,
        video=not args.no_video,
        checkpoints={args.controller: args.checkpoint} if args.checkpoint else {},
        torch_threads=args.torch_threads,
    )
    res = run_eval(cfg)
    s = res["summary"]
    for task, v in s.items():
        r = v["success_rate"]
        print(
            f"{task:12s}: {v['passed']}/{v['episodes']} episodes meet the bars "
            f"(95 % Wilson interval {100 * r['ci95_low']:.0f}-{100 * r['ci95_high']:.0f} %), "
            f"{v['contacts']} with contact"
        )
    print(f"the benchmark's bars of a run (harness/metrics.py RUN_BARS): {run_bars_text(res['run_bars'])}")
    print(f"wrote {cfg.out_dir}/metrics.json, report.md, figures/ and videos/ in {res['wall_s']:.0f} s")
    return 0


def _parse_checkpoints(items: list[str]) -> dict:
    out = {}
    for item in items:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise SystemExit(f"--checkpoint expects NAME=PATH (e.g. dvik=results/cache/dvik.pt), got {item!r}")
        out[name] = path
    return out


def cmd_compare(args: argparse.Namespace) -> int:
    from continuum_bench.harness.compare import CompareConfig, run_compare

    names = tuple(c.strip() for c in args.controllers.split(",") if c.strip())
    bad = [c for c in names if c not in CONTROLLER_NAMES]
    if bad or not names:
        print(f"unknown controller(s) {bad}; choose from {', '.join(CONTROLLER_NAMES)}", file=sys.stderr)
        return 2
    cfg = CompareConfig(
        controllers=names,
        seed=args.seed,
        n_references=args.references,
        n_obstacle=args.obstacle_episodes,
        n_self_motion=args.self_motion_episodes,
        include_tasks=not args.no_tasks,
        out_dir=args.out,
        cache_dir=args.cache,
        n_samples=args.samples,
        checkpoints=_parse_checkpoints(args.checkpoint),
        torch_threads=args.torch_threads,
    )
    res = run_compare(cfg)
    for name, d in res["summary"].items():
        med = d.get("median_final_shape_px") or [float("nan")] * 2
        print(
            f"{name:8s} median final shape error {med[0]:6.2f} / {med[1]:6.2f} px (view 1 / view 2), "
            f"{d.get('regulation_passed', 0)}/{d.get('references', 0)} references within the bars"
        )
    for cl in res["claims"]:
        print(
            f"claim ({cl['id']}) {cl['claim']}: "
            f"{ {True: 'reproduced', False: 'NOT reproduced', None: 'not tested'}[cl['reproduced']] }"
        )
    print(
        f"wrote {cfg.out_dir}/comparison.json, comparison.md, boxplot_view1.png, boxplot_view2.png "
        f"in {res['total_wall_s']:.0f} s"
    )
    return 0


def cmd_bench_control(args: argparse.Namespace) -> int:
    from continuum_bench.harness.bench import bench_control

    res = bench_control(checkpoint=args.checkpoint, steps=args.steps, seed=args.seed, torch_threads=args.torch_threads)
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    for mode, r in res["modes"].items():
        label = mode if mode.startswith("node_mpc") else f"jacobian={mode}"
        extra = f", planning in {100 * r['planning_fraction']:.0f} % of the steps" if "planning_fraction" in r else ""
        print(
            f"{label:16s}: {r['median_ms']:6.2f} ms per controller step (median), "
            f"{r['p95_ms']:6.2f} ms (95th pct){extra}"
        )
    return 0


def cmd_validate_shape(args: argparse.Namespace) -> int:
    from continuum_bench.harness.validate import dumps, format_shape_validation, validate_shape, write_shape_validation

    res = validate_shape(n_poses=args.poses, seed=args.seed, obs_mode=args.obs_mode)
    out = write_shape_validation(res, args.out)
    print(dumps(res) if args.json else format_shape_validation(res))
    if not args.json:
        print(f"wrote {out / 'results.json'} and {out / 'shape_reconstruction.png'}")
    missed = [] if res["summary"]["meets_bars"] else ["two-view reconstruction mean/p99"]
    return _strict_status(args, missed)


def cmd_validate_physics(args: argparse.Namespace) -> int:
    from continuum_bench.assets.params import RobotParams
    from continuum_bench.harness.validate_physics import missed_bars, validate_physics
    from continuum_bench.harness.validate_physics_report import (
        dumps,
        format_physics_validation,
        write_physics_validation,
    )

    if args.study_cases > min(args.robot_cases, args.rod_cases):
        raise ValueError("--study-cases must not exceed --robot-cases and --rod-cases")
    disks = RobotParams().disks_per_segment
    if any(n % disks for n in args.links):
        raise ValueError(f"--links must be multiples of the {disks} spacer disks per segment, got {args.links}")
    chain = {}
    if args.joint_placement != RobotParams().joint_placement:
        chain = {"joint_placement": args.joint_placement, "disk_joint_offset_links": args.disk_joint_offset}
    RobotParams(**chain)  # ValueError naming a bad option before the long run
    res = validate_physics(
        robot_cases=args.robot_cases,
        rod_cases=args.rod_cases,
        seed=args.seed,
        links=tuple(args.links),
        study_cases=args.study_cases,
        chain=chain,
    )
    out = write_physics_validation(res, args.out)
    print(dumps(res) if args.json else format_physics_validation(res))
    if not args.json:
        print(f"wrote {out / 'results.json'}, shapes.png, error_along_arc.png and convergence.png in {out}")
    return _strict_status(args, missed_bars(res))


def _strict_status(args: argparse.Namespace, missed: list[str]) -> int:
    """`validate --strict`: 1 (and the missed bars on stderr) when a bar is missed; 0 otherwise."""
    if args.strict and missed:
        print(f"bars not met: {', '.join(missed)}", file=sys.stderr)
        return 1
    return 0
