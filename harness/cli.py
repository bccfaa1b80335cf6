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
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
