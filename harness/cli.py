"""`continuum-bench`: the command-line interface."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _cmd_demo(args: argparse.Namespace) -> int:
    from continuum_bench.harness.demo import run_demo

    summary = run_demo(Path(args.out), duration_s=args.duration_s, seed=args.seed,
                       obstacle=not args.no_obstacle)
    print(f"wrote {summary['video']} ({summary['steps']} frames) and {summary['png']}")
    print(f"encodings held (untrusted) over the episode: {summary['held_encodings']}; "
          f"steps in contact with the obstacle: {summary['steps_in_contact']}")
    return 0


def _cmd_bench_env(args: argparse.Namespace) -> int:
    from continuum_bench.harness.bench import bench_env

    res = bench_env(n_steps=args.steps, seed=args.seed, repeats=args.repeats)
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    for mode in ("image", "projected"):
        r = res[mode]
        print(f"{mode:9s}: {r['steps_per_s']:7.1f} control steps/s, real-time factor "
              f"{r['real_time_factor']:5.2f}x (range {r['real_time_factor_range'][0]:.2f}-"
              f"{r['real_time_factor_range'][1]:.2f} over {r['repeats']} runs; {r['ms_per_step']:.2f} ms/step, "
              f"control_dt_s={r['control_dt_s']})")
    e = res["encoder_ms_per_view"]
    print(f"encoder  : {e['median']:.2f} ms per view (median), {e['p95']:.2f} ms (95th percentile)")
    return 0


def _cmd_collect(args: argparse.Namespace) -> int:
    from continuum_bench.selfmodel import dataset as D

    ds = D.collect(D.CollectConfig(n_samples=args.samples, seed=args.seed, obs_mode=args.obs_mode))
    path = D.save(ds, args.out)
    print(f"wrote {path}: {len(ds)} samples (schema {D.SCHEMA} v{D.SCHEMA_VERSION}, seed {args.seed}, "
          f"{args.obs_mode} observations, control period {ds.control_dt_s} s)")
    return 0


def _cmd_train_selfmodel(args: argparse.Namespace) -> int:
    from continuum_bench.harness.evaluate import format_training_report
    from continuum_bench.selfmodel import dataset as D
    from continuum_bench.selfmodel import node as N

    ds = D.load(args.data)
    kw = {"seed": args.seed}
    if args.epochs is not None:
        kw["epochs"] = args.epochs
    models, report = N.train_selfmodels(ds, N.NodeConfig(**kw))
    path = N.save_selfmodels(models, args.out)
    print(format_training_report(report))
    print(f"trained on {report['n_train']} samples, held out {report['n_val']}, in {report['train_s_total']:.0f} s; "
          f"wrote {path} and {path.with_suffix('.json')}")
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from continuum_bench.envs.tasks import TASKS
    from continuum_bench.harness.evaluate import EvalConfig, run_eval

    tasks = TASKS if args.tasks == "all" else tuple(t.strip() for t in args.tasks.split(","))
    bad = set(tasks) - set(TASKS)
    if bad:
        print(f"unknown task(s) {sorted(bad)}; choose from {', '.join(TASKS)} or 'all'", file=sys.stderr)
        return 2
    episodes = {"regulation": args.episodes, "obstacle": args.obstacle_episodes, "self_motion": args.self_motion_episodes}
    cfg = EvalConfig(controller=args.controller, tasks=tasks, seed=args.seed, episodes=episodes,
                     out_dir=args.out, cache_dir=args.cache, n_samples=args.samples, node_epochs=args.epochs,
                     jacobian=args.jacobian, video=not args.no_video)
    res = run_eval(cfg)
    s = res["summary"]
    for task, v in s.items():
        print(f"{task:12s}: {v['passed']}/{v['episodes']} episodes meet the bars")
    print(f"wrote {cfg.out_dir}/metrics.json, report.md, figures/ and videos/ in {res['wall_s']:.0f} s")
    return 0


def _cmd_bench_control(args: argparse.Namespace) -> int:
    from continuum_bench.harness.bench import bench_control

    res = bench_control(checkpoint=args.checkpoint, steps=args.steps, seed=args.seed)
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    for mode, r in res["modes"].items():
        print(f"jacobian={mode:5s}: {r['median_ms']:6.2f} ms per controller step (median), {r['p95_ms']:6.2f} ms (95th pct)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="continuum-bench",
        description="Benchmark and Gymnasium env for vision-based control of a simulated "
        "three-segment tendon-driven continuum robot seen by two 256x256 cameras.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("demo", help="run a short demo episode; write both views with fitted curves to MP4 and PNG",
                       description="Drive the simulated robot along a smooth command path for a few "
                       "seconds with the obstacle in the scene, encode both camera views every control "
                       "period and write DEMO/demo.mp4, DEMO/demo.png (three instants) and DEMO/demo.json.")
    p.add_argument("--out", default="results/demo", help="output folder (default: results/demo)")
    p.add_argument("--duration-s", type=float, default=6.0, help="episode length in seconds (default 6)")
    p.add_argument("--seed", type=int, default=0, help="seed of the env's noise (default 0)")
    p.add_argument("--no-obstacle", action="store_true", help="leave the red obstacle out of the scene")
    p.set_defaults(func=_cmd_demo)

    p = sub.add_parser("collect", help="explore the workspace and save self-model training samples",
                       description="Drive the simulated robot along a random waypoint walk in command space "
                       "(command held over each control period) and save samples (x_s(t0), u(t0), x_s(t+)) and "
                       "(x_p(t0), u(t0), x_p(t+)) to an .npz with schema version, env config and seed.")
    p.add_argument("--samples", type=int, default=1000, help="number of samples (default 1000, the paper's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--obs-mode", choices=("image", "projected"), default="image",
                   help="image: render and encode (what the controller sees, default); projected: no rendering")
    p.add_argument("--out", default="results/cache/dataset.npz", help="output file (default results/cache/dataset.npz)")
    p.set_defaults(func=_cmd_collect)

    p = sub.add_parser("train", help="train models (selfmodel)", description="Train models from collected data.")
    tsub = p.add_subparsers(dest="what", required=True, metavar="WHAT")
    t = tsub.add_parser("selfmodel", help="train the shape and tip neural ODEs",
                        description="Train the shape NODE and the tip NODE (torchdiffeq, RK4 over one control "
                        "period, command held) on a dataset; print held-out one-step errors (px, mm) and a "
                        "20-step open-loop rollout error; save a checkpoint (state_dict + JSON metadata).")
    t.add_argument("--data", default="results/cache/dataset.npz", help="dataset from `continuum-bench collect`")
    t.add_argument("--out", default="results/cache/selfmodel.pt", help="checkpoint path (a .json sidecar is written too)")
    t.add_argument("--epochs", type=int, default=None, help="training iterations (default: NodeConfig's)")
    t.add_argument("--seed", type=int, default=0)
    t.set_defaults(func=_cmd_train_selfmodel)

    p = sub.add_parser("eval", help="run the paper's four tasks with a controller; write metrics, report, figures, videos",
                       description="Evaluate a controller on the four tasks of the paper (regulation, tracking, "
                       "obstacle-aware regulation, self-motion) on the simulated robot in image mode. Collects "
                       "data and trains the self-models first when the cache has none for this seed. Writes "
                       "OUT/metrics.json, OUT/report.md, OUT/figures/*.png, OUT/videos/*.mp4, OUT/episodes/*.npz.")
    p.add_argument("--controller", default="node", help="controller to evaluate (default node: the paper's method)")
    p.add_argument("--tasks", default="all", help="'all' or a comma list of regulation,tracking,obstacle,self_motion")
    p.add_argument("--seed", type=int, default=0, help="seed of data, training, references and noise (default 0)")
    p.add_argument("--episodes", type=int, default=4, help="regulation episodes (default 4, the paper's count)")
    p.add_argument("--obstacle-episodes", type=int, default=1, help="obstacle-aware regulation episodes (default 1)")
    p.add_argument("--self-motion-episodes", type=int, default=1, help="self-motion episodes (default 1)")
    p.add_argument("--samples", type=int, default=1000, help="exploration samples if no dataset is cached (default 1000)")
    p.add_argument("--epochs", type=int, default=None, help="self-model training iterations if none is cached")
    p.add_argument("--jacobian", choices=("fd", "exact", "func"), default="fd", help="Jacobian of the self-models (default fd)")
    p.add_argument("--out", default="results/eval", help="results folder (default results/eval)")
    p.add_argument("--cache", default="results/cache", help="where datasets and checkpoints are cached")
    p.add_argument("--no-video", action="store_true", help="skip the per-episode videos")
    p.set_defaults(func=_cmd_eval)

    p = sub.add_parser("bench", help="speed benchmarks", description="Speed benchmarks (wall-clock; not tests).")
    bsub = p.add_subparsers(dest="target", required=True, metavar="TARGET")
    b = bsub.add_parser("env", help="env control steps/s and real-time factor in both obs modes, encoder ms/view",
                        description="Step the env with random commands in obs_mode=image and "
                        "obs_mode=projected; print control steps per second, the real-time factor "
                        "(simulated seconds per wall second) and the encoder's time per view.")
    b.add_argument("--steps", type=int, default=200, help="timed control steps per mode (default 200)")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--repeats", type=int, default=5, help="timed runs per mode; the median is reported (default 5)")
    b.add_argument("--json", action="store_true", help="print the results as JSON")
    b.set_defaults(func=_cmd_bench_env)
    b = bsub.add_parser("control", help="controller step time for each Jacobian mode",
                        description="Time one step of the node controller (both Jacobians, pseudo-inverses, "
                        "integration) for jacobian=fd, exact and func on recorded states.")
    b.add_argument("--checkpoint", default=None, help="self-model checkpoint (default: an untrained model of the default size)")
    b.add_argument("--steps", type=int, default=300, help="timed steps per mode (default 300)")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--json", action="store_true")
    b.set_defaults(func=_cmd_bench_control)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
