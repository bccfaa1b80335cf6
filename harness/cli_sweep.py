"""`continuum-bench sweep` and `continuum-bench bench sweep`: parsers and handlers.

Heavy imports (Ray, torch, MuJoCo) happen inside the handlers, so `--help` stays fast.
"""

from __future__ import annotations

import argparse
import json
import sys

from continuum_bench.harness.cli_types import COUNT, NON_NEGATIVE, positive

SWEEP_EPILOG = """\
examples:
  # 2 seeds x 2 controllers x 2 conditions with small budgets, on this machine (embedded Ray):
  continuum-bench sweep --seeds 0,1 --controllers oracle,broyden --tasks regulation \\
      --conditions nominal,friction=2 --episodes regulation=2 --out results/sweep_small
  # the same grid on a running Ray cluster (ray start --head; every node with this package):
  continuum-bench sweep ... --address HEAD_IP:6379      (or RAY_ADDRESS=HEAD_IP:6379)
  # robustness curves: nominal and the default levels of some condition families
  continuum-bench sweep --seeds 0-4 --controllers node,oracle --tasks regulation --curves friction,backlash
  # a TOML file with the same names (harness/sweep_spec.py shows one); flags override it
  continuum-bench sweep --file study.toml --workers 1
rerun the same command to resume: only cells without a finished result run.
"""


def _seeds(text: str) -> list[int]:
    """'0,1,5' or '0-4' (inclusive) or a mix -> seeds."""
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        a, sep, b = part.partition("-")
        try:
            out += list(range(int(a), int(b) + 1)) if sep else [int(part)]
        except ValueError:
            raise argparse.ArgumentTypeError(f"seeds are integers or ranges like 0-4, got {part!r}") from None
    if not out or min(out) < 0:
        raise argparse.ArgumentTypeError(f"need at least one seed >= 0, got {text!r}")
    return out


def _names(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def _pairs(items: list[str], what: str) -> dict:
    out = {}
    for item in items:
        for part in item.split(","):
            k, sep, v = part.partition("=")
            if not sep or not k.strip() or not v.strip():
                raise ValueError(f"{what} expects KEY=VALUE, got {part!r}")
            out[k.strip()] = v.strip()
    return out


def add_sweep_parser(sub) -> None:
    from continuum_bench.control.hybrid import LAWS
    from continuum_bench.control.jacobians import JACOBIAN_MODES

    p = sub.add_parser(
        "sweep",
        help="run a grid of evals (seeds x controllers x tasks x conditions) on Ray; tidy table, statistics, report",
        description="Evaluate every cell of seeds x conditions x tasks x controllers, each cell one `eval` of one "
        "controller on one task's instances (same instances and episode seeds as `eval --tasks TASK`) on the robot "
        "of one condition (a named, seeded perturbation: --list-conditions). Self-models are collected and trained "
        "once per seed on the nominal robot (cached in --cache) and tested on the perturbed one. Cells run as Ray "
        "tasks with one CPU and --torch-threads torch threads each, --workers at a time, on an embedded local Ray "
        "(default) or the cluster at --address / RAY_ADDRESS. Rerunning the same command resumes: only missing (and "
        "failed) cells run. Writes OUT/results.csv (one row per episode), OUT/cells.csv, OUT/report.md (success "
        "rates with Wilson intervals, paired bootstrap differences, robustness), OUT/summary.json, OUT/figures/.",
        epilog=SWEEP_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--file", default=None, help="TOML sweep file (keys as these flags; flags override it)")
    p.add_argument("--seeds", type=_seeds, default=None, help="seeds, e.g. 0,1 or 0-4")
    p.add_argument("--controllers", type=_names, default=None, help="comma list of controllers ('all': but the slow)")
    p.add_argument("--tasks", type=_names, default=None, help="comma list of tasks, or 'all'")
    p.add_argument(
        "--conditions",
        type=_names,
        default=None,
        help="comma list: nominal, FAMILY=LEVEL (friction=2, camera_shift=5, ...), parts joined by + (default nominal)",
    )
    p.add_argument(
        "--curves",
        type=_names,
        default=None,
        help="condition families whose default levels (and nominal) are added to --conditions, for robustness curves",
    )
    p.add_argument(
        "--episodes", action="append", default=[], metavar="TASK=N", help="instances per cell, e.g. regulation=4"
    )
    p.add_argument("--samples", type=COUNT, default=None, help="exploration samples per seed (default 1000)")
    p.add_argument("--epochs", type=COUNT, default=None, help="self-model training iterations (default NodeConfig's)")
    p.add_argument(
        "--task-option",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="a TaskConfig field, e.g. regulation_duration_s=5 (shorter episodes for a quick sweep)",
    )
    p.add_argument(
        "--law", choices=tuple(LAWS), default=None, help="hybrid law of node/oracle/broyden (default stacked)"
    )
    p.add_argument(
        "--jacobian", choices=JACOBIAN_MODES, default=None, help="Jacobian mode of the self-models (default fd)"
    )
    p.add_argument(
        "--checkpoint", action="append", default=[], metavar="NAME=PATH", help="a checkpoint instead of the cache"
    )
    p.add_argument(
        "--workers",
        type=COUNT,
        default=None,
        help="cells at a time (default: every CPU of the Ray instance or cluster)",
    )
    p.add_argument("--address", default=None, help="join this Ray cluster (HOST:PORT) instead of an embedded one")
    p.add_argument("--torch-threads", type=COUNT, default=None, help="torch intra-op threads per cell (default 1)")
    p.add_argument("--no-retry-failed", action="store_true", help="on resume, keep failed cells' records as they are")
    p.add_argument(
        "--progress-interval-s", type=positive("seconds"), default=30.0, help="a progress line at least this often"
    )
    p.add_argument("--out", default="results/sweep", help="results folder (default results/sweep)")
    p.add_argument("--cache", default="results/cache", help="where datasets and checkpoints are cached")
    p.add_argument("--dry-run", action="store_true", help="print the grid and what a run would do; run nothing")
    p.add_argument("--list-conditions", action="store_true", help="print the table of condition families and exit")
    p.set_defaults(func=cmd_sweep)


def sweep_settings(args: argparse.Namespace) -> dict:
    """The sweep's settings: the file's (if any) with the flags given on top (names of sweep_spec.FILE_KEYS)."""
    from continuum_bench.harness.conditions import default_curve_conditions
    from continuum_bench.harness.sweep_spec import load_sweep_file

    settings = load_sweep_file(args.file) if args.file else {}
    for key, value in (
        ("seeds", args.seeds),
        ("controllers", args.controllers),
        ("tasks", args.tasks),
        ("conditions", args.conditions),
        ("samples", args.samples),
        ("epochs", args.epochs),
        ("law", args.law),
        ("jacobian", args.jacobian),
        ("torch_threads", args.torch_threads),
    ):
        if value is not None:
            settings[key] = value
    if args.curves:
        settings["conditions"] = list(settings.get("conditions") or []) + list(
            default_curve_conditions(tuple(args.curves))
        )
    if args.episodes:
        eps = _pairs(args.episodes, "--episodes")
        try:
            settings["episodes"] = {**(settings.get("episodes") or {}), **{k: int(v) for k, v in eps.items()}}
        except ValueError:
            raise ValueError(f"--episodes counts must be integers, got {eps}") from None
    if args.task_option:
        opts: dict = dict(settings.get("task_config") or {})
        opts.update(_pairs(args.task_option, "--task-option"))
        settings["task_config"] = opts
    if args.checkpoint:
        settings["checkpoints"] = {**(settings.get("checkpoints") or {}), **_pairs(args.checkpoint, "--checkpoint")}
    return settings


def cmd_sweep(args: argparse.Namespace) -> int:
    from continuum_bench.harness.conditions import conditions_table

    if args.list_conditions:
        print(conditions_table())
        return 0
    from continuum_bench.harness.sweep import Execution, load_cell_records, run_sweep
    from continuum_bench.harness.sweep_spec import expand_grid, normalized_spec

    spec = normalized_spec(sweep_settings(args), args.out, args.cache)
    if args.dry_run:
        from pathlib import Path

        records = load_cell_records(Path(spec.out_dir))
        cells = expand_grid(spec)
        for c in cells:
            r = records.get(c.cell_id)
            state = "missing" if r is None or r.get("settings_key") != spec.settings_key else r.get("status")
            print(f"{c.cell_id:60s} {state}")
        print(f"{len(cells)} cells, settings key {spec.settings_key}")
        return 0
    try:
        res = run_sweep(
            spec,
            Execution(
                workers=args.workers,
                address=args.address,
                retry_failed=not args.no_retry_failed,
                progress_interval_s=args.progress_interval_s,
            ),
        )
    except KeyboardInterrupt:
        print(
            f"sweep interrupted: the finished cells are kept in {spec.out_dir}/cells; rerun the same command to run "
            "the missing ones (results.csv and report.md are written when the grid is complete or a run ends)",
            file=sys.stderr,
        )
        return 130
    print(
        f"sweep: {res['ok']}/{res['cells']} cells ok, {res['failed']} failed or missing ({res['ran']} run now) in "
        f"{res['wall_s']:.0f} s; wrote {res['results']}, {res['cells_table']} and {res['report']}"
    )
    return 0 if res["failed"] == 0 else 1


def add_bench_sweep_parser(bsub) -> None:
    b = bsub.add_parser(
        "sweep",
        help="sweep throughput: cells per hour with 1 and 2 workers (embedded Ray)",
        description="Run the same small grid (the oracle on one regulation instance per seed, nominal robot: nothing "
        "to train) once per worker count in --workers, each on a fresh embedded Ray with that many CPUs, and report "
        "the cells per hour (from the first submission to the last result: worker start-up included, Ray's own "
        "start-up not) and the speed-up over the first count.",
    )
    b.add_argument("--cells", type=COUNT, default=8, help="cells per run (seeds 0..N-1; default 8)")
    b.add_argument("--workers", default="1,2", help="comma list of worker counts (default 1,2)")
    b.add_argument("--controller", default="oracle", help="controller of the cells (default oracle: no training)")
    b.add_argument("--episodes", type=COUNT, default=1, help="regulation instances per cell (default 1)")
    b.add_argument(
        "--duration-s", type=positive("seconds"), default=10.0, help="regulation episode length (default 10 s)"
    )
    b.add_argument("--seed", type=NON_NEGATIVE, default=0, help="first seed (default 0)")
    b.add_argument("--out", default="results/bench_sweep", help="scratch folder for the runs (replaced)")
    b.add_argument("--cache", default="results/cache")
    b.add_argument("--json", action="store_true")
    b.set_defaults(func=cmd_bench_sweep)


def cmd_bench_sweep(args: argparse.Namespace) -> int:
    from continuum_bench.harness.sweep_bench import bench_sweep

    try:
        workers = tuple(int(w) for w in _names(args.workers))
    except ValueError:
        raise ValueError(f"--workers is a comma list of counts, got {args.workers!r}") from None
    res = bench_sweep(
        n_cells=args.cells,
        workers=workers,
        controller=args.controller,
        episodes=args.episodes,
        duration_s=args.duration_s,
        first_seed=args.seed,
        out_dir=args.out,
        cache_dir=args.cache,
    )
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    for r in res["runs"]:
        print(
            f"{r['workers']} worker(s): {r['cells']} cells in {r['wall_s']:.1f} s = "
            f"{r['cells_per_hour']:.0f} cells/hour "
            f"(speed-up {r['speedup']:.2f}x over {res['runs'][0]['workers']}; mean cell {r['mean_cell_s']:.1f} s wall, "
            f"{r['mean_cell_cpu_s']:.1f} s CPU)"
        )
    print(
        f"machine: {res['cpus']} CPUs; load average (1, 5, 15 min) before {res['load_before']}, after "
        f"{res['load_after']} (well above the worker count: other jobs shared the cores)"
    )
    return 0
