"""`continuum-bench`: the command-line interface.

The parser is built from the project's tables, so a new entry appears here by itself:
controllers (harness/contenders.py CONTROLLERS), tasks (envs/tasks.py TASKS), hybrid laws
(control/hybrid.py LAWS), Jacobian modes (control/jacobians.py JACOBIAN_MODES), RL algorithms
(baselines/rl ALGOS) and observation modes (envs/env.py OBS_MODES). The handlers are in
harness/commands.py.

When stderr is not a terminal (a log file, CI), progress bars redraw at most every
`LOG_PROGRESS_INTERVAL_S` seconds (tqdm's `TQDM_MININTERVAL`, unless already set), so a log holds
a progress line per half minute instead of one per update.
"""

from __future__ import annotations

import argparse
import os
import sys

LOG_PROGRESS_INTERVAL_S = 30
if not sys.stderr.isatty():  # before tqdm is imported: it reads its defaults from the environment then
    os.environ.setdefault("TQDM_MININTERVAL", str(LOG_PROGRESS_INTERVAL_S))

from continuum_bench.baselines.rl.config import ALGOS  # noqa: E402
from continuum_bench.control.hybrid import LAWS  # noqa: E402
from continuum_bench.control.jacobians import JACOBIAN_MODES  # noqa: E402
from continuum_bench.envs.env import OBS_MODES  # noqa: E402
from continuum_bench.envs.tasks import DEFAULT_EPISODES, TASK_NAMES  # noqa: E402
from continuum_bench.harness import commands  # noqa: E402
from continuum_bench.harness.cli_sweep import add_bench_sweep_parser, add_sweep_parser  # noqa: E402
from continuum_bench.harness.cli_types import COUNT, NON_NEGATIVE, positive  # noqa: E402
from continuum_bench.harness.cli_validate import add_validate_parser  # noqa: E402
from continuum_bench.harness.contenders import CONTROLLER_NAMES, CONTROLLERS  # noqa: E402


def _add_demo(sub) -> None:
    p = sub.add_parser(
        "demo",
        help="run a short demo episode; write both views with fitted curves to MP4 and PNG",
        description="Drive the simulated robot along a smooth command path for a few "
        "seconds with the obstacle in the scene, encode both camera views every control "
        "period and write DEMO/demo.mp4, DEMO/demo.png (three instants) and DEMO/demo.json.",
    )
    p.add_argument("--out", default="results/demo", help="output folder (default: results/demo)")
    p.add_argument("--duration-s", type=positive("seconds"), default=6.0, help="episode length in seconds (default 6)")
    p.add_argument("--seed", type=NON_NEGATIVE, default=0, help="seed of the env's noise (default 0)")
    p.add_argument("--no-obstacle", action="store_true", help="leave the red obstacle out of the scene")
    p.set_defaults(func=commands.cmd_demo)


def _add_collect(sub) -> None:
    p = sub.add_parser(
        "collect",
        help="explore the workspace and save self-model training samples",
        description="Drive the simulated robot along a random waypoint walk in command space "
        "(command held over each control period) and save samples (x_s(t0), u(t0), x_s(t+)) and "
        "(x_p(t0), u(t0), x_p(t+)) to an .npz with schema version, env config and seed.",
    )
    p.add_argument("--samples", type=COUNT, default=1000, help="number of samples (default 1000, the paper's)")
    p.add_argument("--seed", type=NON_NEGATIVE, default=0)
    p.add_argument(
        "--obs-mode",
        choices=OBS_MODES,
        default="image",
        help="image: render and encode (what the controller sees, default); projected: no rendering",
    )
    p.add_argument(
        "--out",
        default=None,
        help="output file (default: image mode, the eval cache's results/cache/dataset_v2_nN_seedS.npz, so "
        "`eval --samples N --seed S` uses it; projected mode, results/cache/dataset_projected_nN_seedS.npz)",
    )
    p.add_argument("--force", action="store_true", help="overwrite an existing --out file")
    p.set_defaults(func=commands.cmd_collect)


def _add_train(sub) -> None:
    p = sub.add_parser(
        "train", help="train models (selfmodel, rl, dvik)", description="Train models from collected data."
    )
    tsub = p.add_subparsers(dest="what", required=True, metavar="WHAT")
    t = tsub.add_parser(
        "selfmodel",
        help="train the shape and tip neural ODEs",
        description="Train the shape NODE and the tip NODE (torchdiffeq, RK4 over one control "
        "period, command held) on a dataset; print held-out one-step errors (px, mm) and a "
        "20-step open-loop rollout error; save a checkpoint (state_dict + JSON metadata).",
    )
    t.add_argument(
        "--data",
        default=None,
        help="dataset from `continuum-bench collect` "
        "(default: the main job's, results/cache/dataset_v2_n1000_seed0_mjcf<robot>.npz; <robot>: 10 hex "
        "digits of the robot's MJCF hash)",
    )
    t.add_argument(
        "--out", default="results/cache/selfmodel.pt", help="checkpoint path (a .json sidecar is written too)"
    )
    t.add_argument("--epochs", type=COUNT, default=None, help="training iterations (default: NodeConfig's)")
    t.add_argument(
        "--ensemble",
        type=COUNT,
        default=None,
        help="NODEs per model, averaged (default: NodeConfig's; 1 = the paper's single NODE)",
    )
    t.add_argument(
        "--no-prev-u",
        action="store_true",
        help="the paper's f_NN(x, u, t): do not give the nets the "
        "command held over the previous period (docs/decisions.md explains the default)",
    )
    t.add_argument("--seed", type=NON_NEGATIVE, default=0)
    t.set_defaults(func=commands.cmd_train_selfmodel)
    t = tsub.add_parser(
        "dvik",
        help="train the DVIK baseline (single-view CNN inverse kinematics)",
        description="Train deep visual inverse kinematics (after Almanzor et al., T-RO 2023): a CNN "
        "from (current view-1 image, current command, goal view-1 image) to the command that reaches "
        "the goal, on the view-1 frames of an image-mode dataset; print the held-out command MSE; "
        "save a checkpoint (state_dict + JSON metadata).",
    )
    t.add_argument(
        "--data",
        default=None,
        help="image-mode dataset from `continuum-bench collect` (schema v2, with view-1 frames; default: the "
        "main job's, results/cache/dataset_v2_n1000_seed0_mjcf<robot>.npz)",
    )
    t.add_argument("--out", default="results/cache/dvik.pt", help="checkpoint path (a .json sidecar is written too)")
    t.add_argument("--epochs", type=COUNT, default=None, help="training epochs (default: DvikConfig's)")
    t.add_argument(
        "--pairs-per-epoch", type=COUNT, default=None, help="training pairs per epoch (default: DvikConfig's)"
    )
    t.add_argument("--seed", type=NON_NEGATIVE, default=0)
    t.set_defaults(func=commands.cmd_train_dvik)
    t = tsub.add_parser(
        "rl",
        help="train an RL baseline (stable-baselines3 SAC or PPO) on the goal-conditioned env",
        description="Train SAC or PPO (stable-baselines3, `pip install -e .[rl]`) on "
        "ContinuumBench/TendonRobotGoal-v0 with projected observations (no rendering), reward "
        "-(mean control-point error/10 px + tip error/10 mm). Evaluates on fixed goals during "
        "training and writes OUT/model.json (config, observation scale, versions, learning curve "
        "data), OUT/policy.pt (the policy's tensors: what eval loads), OUT/model.zip (SB3's "
        "pickled save, to resume training with SB3; never loaded here) and OUT/learning_curve.png.",
    )
    t.add_argument("--algo", choices=tuple(ALGOS), default="sac", help="algorithm (default sac)")
    t.add_argument(
        "--timesteps",
        type=COUNT,
        default=None,
        help="env steps (default: the documented budget, 25000 for sac, 100000 for ppo)",
    )
    t.add_argument("--seed", type=NON_NEGATIVE, default=0)
    t.add_argument("--her", action="store_true", help="SAC with HER (HerReplayBuffer, 'future' relabelling)")
    t.add_argument(
        "--episode-steps", type=COUNT, default=None, help="control periods per training episode (default 50)"
    )
    t.add_argument("--eval-episodes", type=COUNT, default=None, help="fixed goals per periodic evaluation (default 8)")
    t.add_argument("--out", default=None, help="output folder (default results/rl/ALGO[_her]_seedS)")
    t.add_argument(
        "--tensorboard", default=None, metavar="DIR", help="also write TensorBoard logs to DIR (needs tensorboard)"
    )
    t.add_argument(
        "--max-wall-min",
        type=positive("minutes"),
        default=None,
        help="stop training early after this many minutes (recorded in the sidecar)",
    )
    t.add_argument("--no-progress", action="store_true", help="no progress bar")
    t.set_defaults(func=commands.cmd_train_rl)


def _add_eval(sub) -> None:
    p = sub.add_parser(
        "eval",
        help="run the paper's four tasks with a controller; write metrics, report, figures, videos",
        description="Evaluate a controller on the four tasks of the paper (regulation, tracking, "
        "obstacle-aware regulation, self-motion) on the simulated robot in image mode. Collects "
        "data and trains the self-models first when the cache has none for this seed. Every "
        "obstacle and self-motion instance is certified by a witness found on the simulator "
        "(reported beside the controller's numbers); draws without one are rejected. Writes "
        "OUT/metrics.json, OUT/report.md, OUT/figures/*.png, OUT/videos/*.mp4, OUT/episodes/*.npz.",
    )
    p.add_argument(
        "--controller",
        default="node",
        choices=CONTROLLER_NAMES,
        help="controller to evaluate (default node); "
        + "; ".join(f"{name}: {spec.summary}" for name, spec in CONTROLLERS.items())
        + " (dvik, sac, ppo are trained into the cache when missing)",
    )
    p.add_argument(
        "--checkpoint",
        default=None,
        help="load this checkpoint instead of the cache: self-models for node/node_mpc (from `train selfmodel`), "
        "or a dvik/sac/ppo checkpoint; refused for controllers with nothing to load",
    )
    p.add_argument("--tasks", default="all", help=f"'all' or a comma list of {','.join(TASK_NAMES)}")
    p.add_argument(
        "--seed", type=NON_NEGATIVE, default=0, help="seed of data, training, references and noise (default 0)"
    )
    n = DEFAULT_EPISODES
    p.add_argument(
        "--episodes",
        type=COUNT,
        default=n["regulation"],
        help=f"regulation episodes (default {n['regulation']}, the paper's count)",
    )
    _add_rate_episodes(p, allow_none=False)
    _add_samples(p)
    p.add_argument("--epochs", type=COUNT, default=None, help="self-model training iterations if none is cached")
    p.add_argument("--jacobian", choices=JACOBIAN_MODES, default="fd", help="Jacobian of the self-models (default fd)")
    p.add_argument(
        "--law",
        choices=tuple(LAWS),
        default="stacked",
        help="hybrid law of node/oracle/broyden: stacked (default: one least-squares solve of the shape and "
        "tip tasks, lambda 8/s) or paper (the paper's sum of the two terms, lambda 4/s); control/hybrid.py",
    )
    p.add_argument("--out", default="results/eval", help="results folder (default results/eval)")
    _add_torch_threads(p)
    _add_cache(p)
    p.add_argument("--no-video", action="store_true", help="skip the per-episode videos")
    p.set_defaults(func=commands.cmd_eval)


def _add_compare(sub) -> None:
    p = sub.add_parser(
        "compare",
        help="run every contender on the same references and obstacle instances; write the comparison",
        description="The paper's comparison: N random reachable reference shapes (final shape error "
        "per view) and certified obstacle instances (contact-free rate with its 95 % Wilson interval, "
        "minimum clearance), plus tracking and self-motion for the contenders that can do them; the "
        "same references, instances, seeds and time budget for every controller, image observations. "
        "Trains missing baselines into the cache with their default budgets first (README.md gives "
        "the training times). Writes "
        "OUT/comparison.json, OUT/comparison.md (table and the paper's claims, reproduced or not) and "
        "OUT/boxplot_view1.png, OUT/boxplot_view2.png.",
    )
    p.add_argument(
        "--controllers",
        default=",".join(n for n in CONTROLLER_NAMES if not CONTROLLERS[n].slow),
        help=f"comma list of {','.join(CONTROLLER_NAMES)} (default: all but the slow oracle_mpc)",
    )
    p.add_argument(
        "--seed", type=NON_NEGATIVE, default=0, help="seed of references, noise and cached models (default 0)"
    )
    p.add_argument("--references", type=COUNT, default=12, help="random reference shapes (default 12, the paper's)")
    _add_rate_episodes(p, allow_none=True)
    p.add_argument("--no-tasks", action="store_true", help="skip the tracking and self-motion tasks")
    p.add_argument(
        "--checkpoint",
        action="append",
        default=[],
        metavar="NAME=PATH",
        help="use this checkpoint for a contender (repeatable), e.g. dvik=my_dvik.pt",
    )
    _add_samples(p)
    p.add_argument("--out", default="results/compare", help="results folder (default results/compare)")
    _add_torch_threads(p)
    _add_cache(p)
    p.set_defaults(func=commands.cmd_compare)


def _add_bench(sub) -> None:
    p = sub.add_parser("bench", help="speed benchmarks", description="Speed benchmarks (wall-clock; not tests).")
    bsub = p.add_subparsers(dest="target", required=True, metavar="TARGET")
    b = bsub.add_parser(
        "env",
        help="env control steps/s and real-time factor in both obs modes, encoder ms/view",
        description="Step the env with random commands in obs_mode=image and "
        "obs_mode=projected; print control steps per second, the real-time factor "
        "(simulated seconds per wall second) and the encoder's time per view.",
    )
    b.add_argument("--steps", type=COUNT, default=200, help="timed control steps per mode (default 200)")
    b.add_argument("--seed", type=NON_NEGATIVE, default=0)
    b.add_argument("--repeats", type=COUNT, default=5, help="timed runs per mode; the median is reported (default 5)")
    b.add_argument(
        "--scene",
        default=None,
        help="scene.xml to load instead of the benchmark's (e.g. one written by `python -m "
        "continuum_bench.assets.generate --out DIR --joint-placement node_centred`)",
    )
    b.add_argument("--json", action="store_true", help="print the results as JSON")
    b.set_defaults(func=commands.cmd_bench_env)
    b = bsub.add_parser(
        "control",
        help="controller step time for each Jacobian mode and for node_mpc",
        description="Time one step of the node controller (both Jacobians, pseudo-inverses, "
        "integration) for jacobian=fd, exact and func on recorded states, and one step of node_mpc with "
        "the obstacle on the body in both views (so that it plans every step): node_mpc as eval runs it "
        "around a static obstacle (calibrated cameras, epipolar clearance: its slowest path), node_mpc_3d "
        "around a moving one (self-motion), node_mpc_image without camera calibration.",
    )
    b.add_argument(
        "--checkpoint", default=None, help="self-model checkpoint (default: an untrained model of the default size)"
    )
    b.add_argument("--steps", type=COUNT, default=300, help="timed steps per mode (default 300)")
    b.add_argument("--seed", type=NON_NEGATIVE, default=0)
    _add_torch_threads(b)
    b.add_argument("--json", action="store_true")
    b.set_defaults(func=commands.cmd_bench_control)
    add_bench_sweep_parser(bsub)


def _add_rate_episodes(p, allow_none: bool) -> None:
    """--obstacle-episodes and --self-motion-episodes: the tasks judged by a rate (0 allowed with `allow_none`)."""
    n = DEFAULT_EPISODES
    none = "; 0: none" if allow_none else ""
    for task, flag, what in (
        ("obstacle", "--obstacle-episodes", "obstacle-aware regulation episodes (certified instances)"),
        ("self_motion", "--self-motion-episodes", "self-motion episodes (certified instances)"),
    ):
        p.add_argument(
            flag,
            type=NON_NEGATIVE if allow_none else COUNT,
            default=n[task],
            help=f"{what} (default {n[task]}: a rate with its 95 %% Wilson interval{none})",
        )


def _add_samples(p) -> None:
    p.add_argument(
        "--samples", type=COUNT, default=1000, help="exploration samples if no dataset is cached (default 1000)"
    )


def _add_cache(p) -> None:
    p.add_argument("--cache", default="results/cache", help="where datasets and checkpoints are cached")


def _add_torch_threads(p) -> None:
    p.add_argument(
        "--torch-threads",
        type=COUNT,
        default=1,
        help="torch intra-op threads for the small networks (default 1: more threads oversubscribe the cores "
        "as soon as a second job runs; docs/decisions.md §19 has the measurements)",
    )


def build_parser() -> argparse.ArgumentParser:
    """The `continuum-bench` parser: one subcommand per job, each with its own --help."""
    from continuum_bench.envs.hardware.cli import add_hardware_parser

    parser = argparse.ArgumentParser(
        prog="continuum-bench",
        description="Benchmark and Gymnasium env for vision-based control of a simulated "
        "three-segment tendon-driven continuum robot seen by two 256x256 cameras.",
    )
    parser.add_argument("--debug", action="store_true", help="show the full traceback of an error")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in (
        _add_demo,
        _add_collect,
        _add_train,
        _add_eval,
        _add_compare,
        add_sweep_parser,
        _add_bench,
        add_validate_parser,
    ):
        add(sub)
    add_hardware_parser(sub)
    return parser


def user_errors() -> tuple[type[BaseException], ...]:
    """Exceptions that describe something the user can fix (bad input, a missing file, no GL, a
    dropped hardware link, a failed encoding): printed as one line, exit status 2."""
    from continuum_bench.envs.env import EncodingError
    from continuum_bench.envs.gl import RenderingUnavailableError
    from continuum_bench.envs.hardware.cameras import CameraError
    from continuum_bench.envs.hardware.link import LinkError

    return (ValueError, OSError, RenderingUnavailableError, EncodingError, LinkError, CameraError)


def main(argv: list[str] | None = None) -> int:
    """Run one subcommand. A user error (`user_errors`) is printed as one line with exit status 2;
    `--debug` shows its traceback instead."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except user_errors() as exc:
        if args.debug:
            raise
        print(
            f"continuum-bench {args.command}: error: {exc} (`continuum-bench --debug {args.command} ...` "
            "shows the traceback)",
            file=sys.stderr,
        )
        return 2


if __name__ == "__main__":
    sys.exit(main())
