"""`continuum-bench`: the command-line interface."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


CONTROLLER_CHOICES = ("node", "dvik", "sac", "ppo", "oracle", "broyden")  # = harness.evaluate.CONTROLLERS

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
    if args.ensemble is not None:
        kw["n_ensemble"] = args.ensemble
    if args.no_prev_u:
        kw["prev_u_input"] = False
    try:
        config = N.NodeConfig(**kw)
    except ValueError as exc:
        raise SystemExit(f"train selfmodel: {exc}") from exc
    models, report = N.train_selfmodels(ds, config)
    path = N.save_selfmodels(models, args.out)
    print(format_training_report(report))
    print(f"trained on {report['n_train']} samples, held out {report['n_val']}, in {report['train_s_total']:.0f} s; "
          f"wrote {path} and {path.with_suffix('.json')}")
    return 0


def _cmd_train_dvik(args: argparse.Namespace) -> int:
    from continuum_bench.baselines import dvik as V
    from continuum_bench.selfmodel import dataset as D

    ds = D.load(args.data)
    kw = {"seed": args.seed}
    if args.epochs is not None:
        kw["epochs"] = args.epochs
    if args.pairs_per_epoch is not None:
        kw["pairs_per_epoch"] = args.pairs_per_epoch
    try:
        net, meta = V.train_dvik(ds, V.DvikConfig(**kw))
    except V.DvikError as exc:
        print(f"{args.data}: {exc}", file=sys.stderr)
        return 2
    path = V.save_dvik(net, args.out, meta)
    print(V.format_report(meta["report"]))
    print(f"wrote {path} and {path.with_suffix('.json')}")
    return 0


def _cmd_train_rl(args: argparse.Namespace) -> int:
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        print("`train rl` needs stable-baselines3, which is not installed; install it with "
              "`pip install -e .[rl]`", file=sys.stderr)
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
    print(f"trained {cfg.algo}{' + HER' if cfg.her else ''} for {meta['timesteps_done']} steps in {meta['wall_s']:.0f} s "
          f"({meta['steps_per_s']:.0f} steps/s); final eval on {f['episodes']} goals: shape {v[0]:.2f} / {v[1]:.2f} px "
          f"(view 1 / view 2), tip {1e3 * f['final_tip_err_m']:.2f} mm, success {f['success_rate']:.0%}")
    if meta["stopped_by_wall_limit"]:
        print(f"stopped by --max-wall-min after {meta['timesteps_done']} of {cfg.total_timesteps} steps")
    print(f"wrote {meta['paths']['model']}, {meta['paths']['sidecar']} and {meta['paths']['curve']}")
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
                     jacobian=args.jacobian, law=args.law, video=not args.no_video,
                     checkpoints={args.controller: args.checkpoint} if args.checkpoint else {})
    res = run_eval(cfg)
    s = res["summary"]
    for task, v in s.items():
        print(f"{task:12s}: {v['passed']}/{v['episodes']} episodes meet the bars")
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


def _cmd_compare(args: argparse.Namespace) -> int:
    from continuum_bench.harness.compare import CompareConfig, run_compare

    names = tuple(c.strip() for c in args.controllers.split(",") if c.strip())
    bad = [c for c in names if c not in CONTROLLER_CHOICES]
    if bad or not names:
        print(f"unknown controller(s) {bad}; choose from {', '.join(CONTROLLER_CHOICES)}", file=sys.stderr)
        return 2
    cfg = CompareConfig(controllers=names, seed=args.seed, n_references=args.references,
                        n_obstacle=args.obstacle_episodes, include_tasks=not args.no_tasks, out_dir=args.out,
                        cache_dir=args.cache, n_samples=args.samples, checkpoints=_parse_checkpoints(args.checkpoint))
    res = run_compare(cfg)
    for name, d in res["summary"].items():
        med = d.get("median_final_shape_px") or [float("nan")] * 2
        print(f"{name:8s} median final shape error {med[0]:6.2f} / {med[1]:6.2f} px (view 1 / view 2), "
              f"{d.get('regulation_passed', 0)}/{d.get('references', 0)} references within the bars")
    for cl in res["claims"]:
        print(f"claim ({cl['id']}) {cl['claim']}: "
              f"{ {True: 'reproduced', False: 'NOT reproduced', None: 'not tested'}[cl['reproduced']] }")
    print(f"wrote {cfg.out_dir}/comparison.json, comparison.md, boxplot_view1.png, boxplot_view2.png "
          f"in {res['total_wall_s']:.0f} s")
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

    p = sub.add_parser("train", help="train models (selfmodel, rl, dvik)", description="Train models from collected data.")
    tsub = p.add_subparsers(dest="what", required=True, metavar="WHAT")
    t = tsub.add_parser("selfmodel", help="train the shape and tip neural ODEs",
                        description="Train the shape NODE and the tip NODE (torchdiffeq, RK4 over one control "
                        "period, command held) on a dataset; print held-out one-step errors (px, mm) and a "
                        "20-step open-loop rollout error; save a checkpoint (state_dict + JSON metadata).")
    t.add_argument("--data", default="results/cache/dataset.npz", help="dataset from `continuum-bench collect`")
    t.add_argument("--out", default="results/cache/selfmodel.pt", help="checkpoint path (a .json sidecar is written too)")
    t.add_argument("--epochs", type=int, default=None, help="training iterations (default: NodeConfig's)")
    t.add_argument("--ensemble", type=int, default=None, help="NODEs per model, averaged (default: NodeConfig's; "
                   "1 = the paper's single NODE)")
    t.add_argument("--no-prev-u", action="store_true", help="the paper's f_NN(x, u, t): do not give the nets the "
                   "command held over the previous period (selfmodel/node.py explains the default)")
    t.add_argument("--seed", type=int, default=0)
    t.set_defaults(func=_cmd_train_selfmodel)
    t = tsub.add_parser("dvik", help="train the DVIK baseline (single-view CNN inverse kinematics)",
                        description="Train deep visual inverse kinematics (after Almanzor et al., T-RO 2023): a CNN "
                        "from (current view-1 image, current command, goal view-1 image) to the command that reaches "
                        "the goal, on the view-1 frames of an image-mode dataset; print the held-out command MSE; "
                        "save a checkpoint (state_dict + JSON metadata).")
    t.add_argument("--data", default="results/cache/dataset.npz",
                   help="image-mode dataset from `continuum-bench collect` (schema v2, with view-1 frames)")
    t.add_argument("--out", default="results/cache/dvik.pt", help="checkpoint path (a .json sidecar is written too)")
    t.add_argument("--epochs", type=int, default=None, help="training epochs (default: DvikConfig's)")
    t.add_argument("--pairs-per-epoch", type=int, default=None, help="training pairs per epoch (default: DvikConfig's)")
    t.add_argument("--seed", type=int, default=0)
    t.set_defaults(func=_cmd_train_dvik)
    t = tsub.add_parser("rl", help="train an RL baseline (stable-baselines3 SAC or PPO) on the goal-conditioned env",
                        description="Train SAC or PPO (stable-baselines3, `pip install -e .[rl]`) on "
                        "ContinuumBench/TendonRobotGoal-v0 with projected observations (no rendering), reward "
                        "-(mean control-point error/10 px + tip error/10 mm). Evaluates on fixed goals during "
                        "training and writes OUT/model.zip (SB3 save), OUT/model.json (config, observation "
                        "scale, versions, learning curve data) and OUT/learning_curve.png.")
    t.add_argument("--algo", choices=("sac", "ppo"), default="sac", help="algorithm (default sac)")
    t.add_argument("--timesteps", type=int, default=None,
                   help="env steps (default: the documented budget, 25000 for sac, 100000 for ppo)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--her", action="store_true", help="SAC with HER (HerReplayBuffer, 'future' relabelling)")
    t.add_argument("--episode-steps", type=int, default=None, help="control periods per training episode (default 50)")
    t.add_argument("--eval-episodes", type=int, default=None, help="fixed goals per periodic evaluation (default 8)")
    t.add_argument("--out", default=None, help="output folder (default results/rl/ALGO[_her]_seedS)")
    t.add_argument("--tensorboard", default=None, metavar="DIR", help="also write TensorBoard logs to DIR (needs tensorboard)")
    t.add_argument("--max-wall-min", type=float, default=None,
                   help="stop training early after this many minutes (recorded in the sidecar)")
    t.add_argument("--no-progress", action="store_true", help="no progress bar")
    t.set_defaults(func=_cmd_train_rl)

    p = sub.add_parser("eval", help="run the paper's four tasks with a controller; write metrics, report, figures, videos",
                       description="Evaluate a controller on the four tasks of the paper (regulation, tracking, "
                       "obstacle-aware regulation, self-motion) on the simulated robot in image mode. Collects "
                       "data and trains the self-models first when the cache has none for this seed. Writes "
                       "OUT/metrics.json, OUT/report.md, OUT/figures/*.png, OUT/videos/*.mp4, OUT/episodes/*.npz.")
    p.add_argument("--controller", default="node", choices=CONTROLLER_CHOICES,
                   help="controller to evaluate (default node: the paper's method; dvik, sac, ppo: baselines, trained "
                   "into the cache when missing; oracle: the simulator's Jacobian; broyden: model-free)")
    p.add_argument("--checkpoint", default=None, help="checkpoint for dvik/sac/ppo instead of the cached one")
    p.add_argument("--tasks", default="all", help="'all' or a comma list of regulation,tracking,obstacle,self_motion")
    p.add_argument("--seed", type=int, default=0, help="seed of data, training, references and noise (default 0)")
    p.add_argument("--episodes", type=int, default=4, help="regulation episodes (default 4, the paper's count)")
    p.add_argument("--obstacle-episodes", type=int, default=1, help="obstacle-aware regulation episodes (default 1)")
    p.add_argument("--self-motion-episodes", type=int, default=1, help="self-motion episodes (default 1)")
    p.add_argument("--samples", type=int, default=1000, help="exploration samples if no dataset is cached (default 1000)")
    p.add_argument("--epochs", type=int, default=None, help="self-model training iterations if none is cached")
    p.add_argument("--jacobian", choices=("fd", "exact", "func"), default="fd", help="Jacobian of the self-models (default fd)")
    p.add_argument("--law", choices=("stacked", "paper"), default="stacked",
                   help="hybrid law of node/oracle/broyden: stacked (default: one least-squares solve of the shape and "
                   "tip tasks, lambda 8/s) or paper (the paper's sum of the two terms, lambda 4/s); control/hybrid.py")
    p.add_argument("--out", default="results/eval", help="results folder (default results/eval)")
    p.add_argument("--cache", default="results/cache", help="where datasets and checkpoints are cached")
    p.add_argument("--no-video", action="store_true", help="skip the per-episode videos")
    p.set_defaults(func=_cmd_eval)

    p = sub.add_parser("compare", help="run every contender on the same references and obstacle case; write the comparison",
                       description="The paper's comparison: N random reachable reference shapes (final shape error "
                       "per view) and the obstacle case (contact, minimum clearance), plus tracking and self-motion "
                       "for the contenders that can do them; the same references, seeds and time budget for every "
                       "controller, image observations. Trains missing baselines into the cache with their default "
                       "budgets first (DVIK about 15 min, SAC and PPO about 15 min each on a 2-core CPU). Writes "
                       "OUT/comparison.json, OUT/comparison.md (table and the paper's claims, reproduced or not) and "
                       "OUT/boxplot_view1.png, OUT/boxplot_view2.png.")
    p.add_argument("--controllers", default=",".join(CONTROLLER_CHOICES),
                   help=f"comma list (default all: {','.join(CONTROLLER_CHOICES)})")
    p.add_argument("--seed", type=int, default=0, help="seed of references, noise and cached models (default 0)")
    p.add_argument("--references", type=int, default=12, help="random reference shapes (default 12, the paper's)")
    p.add_argument("--obstacle-episodes", type=int, default=1, help="obstacle cases (default 1)")
    p.add_argument("--no-tasks", action="store_true", help="skip the tracking and self-motion tasks")
    p.add_argument("--checkpoint", action="append", default=[], metavar="NAME=PATH",
                   help="use this checkpoint for a contender (repeatable), e.g. dvik=my_dvik.pt")
    p.add_argument("--samples", type=int, default=1000, help="exploration samples if no dataset is cached (default 1000)")
    p.add_argument("--out", default="results/compare", help="results folder (default results/compare)")
    p.add_argument("--cache", default="results/cache", help="where datasets and checkpoints are cached")
    p.set_defaults(func=_cmd_compare)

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

    from continuum_bench.envs.hardware.cli import add_hardware_parser

    add_hardware_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
