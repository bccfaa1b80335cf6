"""`continuum-bench sweep`: a grid of evaluation cells on Ray, resumable, with one tidy results table.

The grid (harness/sweep_spec.py) is seeds × conditions × tasks × controllers. Every cell runs as
one Ray task with one CPU (`num_cpus=1`) and `torch_threads` torch threads (default 1; the math
libraries' pools pinned to one thread, harness/sweep_cell.py `WORKER_ENV`), at most `workers` at
a time. Before a seed's first cell that needs a trained model, one preparation task per seed and
model builds it into the cache (collect + train, trained on the nominal robot); the cells wait
for it and then only load it.

Ray: by default an embedded local instance (`ray.init(address="local", num_cpus=workers)`) that
starts and stops with the sweep. `address` (or the RAY_ADDRESS environment variable) joins an
existing cluster instead (`ray start --head` on one machine, `ray start --address=HEAD:6379` on
the others); every node then needs this package installed and `cache_dir` on a shared file
system (or each node trains its own, identical, copy). The driver writes every result itself.

Results in `out_dir`:
- sweep.json: the spec, its settings key, the versions, the status;
- cells/CELL_ID.json: one file per finished cell (written atomically by the driver): status "ok"
  with per-episode metrics, or "failed" with the error and traceback; a failed cell does not stop
  the others;
- results.csv: the tidy table, one row per episode (harness/sweep_table.py), rebuilt from the
  cell files at the end: identical for an uninterrupted run and an interrupted one completed by a
  rerun (no wall times in it); cells.csv: one row per cell with status, wall time, host, error;
- report.md, summary.json and figures/ (harness/sweep_report.py).
Resuming: a rerun with the same settings runs only the cells without an "ok" file (failed cells
again, unless `retry_failed=False`). A folder holding another settings key is refused.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

from continuum_bench.checkpoint import write_json
from continuum_bench.harness.sweep_spec import Cell, SweepSpec, expand_grid

MANIFEST_TOOL = "continuum-bench sweep"
PROGRESS_INTERVAL_S = 30.0


@dataclass(frozen=True, kw_only=True)
class Execution:
    """How a sweep runs (not part of its results).

    Attributes:
        workers: cells at a time (None: every CPU of the Ray instance or cluster).
        address: a Ray cluster to join (None: RAY_ADDRESS if set, else an embedded local instance).
        retry_failed: rerun cells whose earlier result is "failed".
        progress_interval_s: a progress line at least this often while cells run.
    """

    workers: int | None = None
    address: str | None = None
    retry_failed: bool = True
    progress_interval_s: float = PROGRESS_INTERVAL_S


def _needs(spec: SweepSpec, controller: str) -> str | None:
    """The cache entry a controller's cells need built first (None: none, or a named checkpoint)."""
    from continuum_bench.harness.contenders import CONTROLLERS

    if controller in spec.checkpoints:
        return None
    if CONTROLLERS[controller].uses_selfmodels:
        return "selfmodels"
    return controller if controller in ("dvik", "sac", "ppo") else None


def cell_payload(spec: SweepSpec, cell: Cell) -> dict:
    """What a worker needs to run `cell` (plain data)."""
    return {
        **cell.keys(),
        "episodes": spec.episodes_for(cell.task),
        "n_samples": spec.n_samples,
        "node_epochs": spec.node_epochs,
        "task_config": dict(spec.task_config),
        "law": spec.law,
        "jacobian": spec.jacobian,
        "checkpoints": dict(spec.checkpoints),
        "torch_threads": spec.torch_threads,
        "cache_dir": str(Path(spec.cache_dir).resolve()),
    }


def load_cell_records(out: Path) -> dict[str, dict]:
    """cell id -> its record, for every readable cells/*.json in `out`."""
    records = {}
    for p in sorted((out / "cells").glob("*.json")):
        try:
            records[p.stem] = json.loads(p.read_text())
        except (OSError, ValueError):
            continue  # a torn file cannot exist (atomic writes); an unreadable one is run again
    return records


def _write_atomic(path: Path, data: dict) -> None:
    from continuum_bench.harness.evaluate import _jsonable

    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(json.dumps(_jsonable(data), indent=1, sort_keys=True))
    os.replace(tmp, path)


def check_out_dir(out: Path, spec: SweepSpec) -> None:
    """Raises ValueError when `out` holds files but no sweep, or a sweep with other settings."""
    manifest = out / "sweep.json"
    if manifest.exists():
        try:
            old = json.loads(manifest.read_text())
        except ValueError:
            old = {}
        key = old.get("spec", {}).get("settings_key")
        if old.get("tool") != MANIFEST_TOOL or key != spec.settings_key:
            raise ValueError(
                f"{out} holds a sweep with other settings (settings key {key}, this one {spec.settings_key}: budgets, "
                "task settings, law, Jacobian or checkpoints differ); choose another --out, or delete the folder"
            )
    elif out.exists() and any(out.iterdir()):
        raise ValueError(f"{out} is not empty and holds no continuum-bench sweep (sweep.json); choose another --out")


def versions() -> dict:
    """Versions of Python, this package and its main dependencies, and the git commit when known."""
    import platform
    import subprocess
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version()}
    for pkg in ("continuum-bench", "numpy", "torch", "mujoco", "ray"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = None
    try:
        here = Path(__file__).resolve().parent
        out["git_commit"] = (
            subprocess.run(
                ["git", "-C", str(here), "rev-parse", "--short=12", "HEAD"], capture_output=True, text=True, timeout=10
            ).stdout.strip()
            or None
        )
    except (OSError, subprocess.SubprocessError):
        out["git_commit"] = None
    return out


def _fmt_s(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


class _Progress:
    """Counts and the progress line: done, running, failed, pending, elapsed, ETA."""

    def __init__(self, total: int, workers: int, log):
        self.total, self.workers, self.log = total, workers, log
        self.done = self.failed = self.running = 0
        self.walls: list[float] = []
        self.t0 = time.perf_counter()
        self.last = 0.0

    def line(self, preparing: int = 0, queued_preps: int = 0) -> str:
        """The progress line; the ETA is from the mean cell time and leaves out preparations to come."""
        elapsed = time.perf_counter() - self.t0
        left = self.total - self.done - self.failed
        if self.walls and left:
            eta = f"ETA {_fmt_s(left * (sum(self.walls) / len(self.walls)) / self.workers)}"
        else:
            eta = "ETA after the first cell" if left else "finished"
        prep = f", preparing {preparing} model(s)" if preparing else ""
        if queued_preps:
            eta += f" + {queued_preps} model preparation(s) to come (a new seed's collect + train takes minutes)"
        return (
            f"sweep: {self.done}/{self.total} cells done, {self.running} running, {self.failed} failed, "
            f"{left - self.running} pending{prep}; {_fmt_s(elapsed)} elapsed, {eta}"
        )

    def maybe_print(self, force: bool, interval_s: float, preparing: int = 0, queued_preps: int = 0) -> None:
        now = time.perf_counter()
        if force or now - self.last >= interval_s:
            self.log(self.line(preparing, queued_preps))
            self.last = now


def _init_ray(execution: Execution, log):
    import ray

    from continuum_bench.harness.sweep_cell import WORKER_ENV

    env_vars = dict(WORKER_ENV)
    for k in ("MUJOCO_GL", "PYOPENGL_PLATFORM"):
        env_vars[k] = os.environ.get(k, "egl")
    runtime_env = {"env_vars": env_vars}
    address = execution.address or os.environ.get("RAY_ADDRESS") or None
    if address:
        ray.init(address=address, runtime_env=runtime_env, log_to_driver=False, logging_level="WARNING")
        cpus = int(ray.cluster_resources().get("CPU", 1))
        workers = execution.workers or cpus
        log(f"ray: joined the cluster at {address} ({cpus} CPUs); {workers} cells at a time")
    else:
        workers = execution.workers or os.cpu_count() or 1
        ray.init(
            address="local",
            num_cpus=workers,
            include_dashboard=False,
            runtime_env=runtime_env,
            log_to_driver=False,
            logging_level="WARNING",
        )
        log(f"ray: started an embedded local instance with {workers} CPU(s); {workers} cells at a time")
    return ray, workers


def _schedule(spec: SweepSpec, todo: list[Cell], execution: Execution, out: Path, log) -> float:
    """Run `todo` (and the preparations it needs) on Ray; write each cell's record as it finishes.

    Returns:
        seconds from the first submission to the last result (Ray's own start-up not included).
    """
    from continuum_bench.harness.sweep_cell import prepare, run_cell

    ray, workers = _init_ray(execution, log)
    try:
        remote_cell = ray.remote(num_cpus=1, max_retries=0)(run_cell)
        remote_prep = ray.remote(num_cpus=1, max_retries=0)(prepare)
        queue: list[tuple[str, object]] = []  # ("prep", (seed, need)) | ("cell", Cell), seeds in order
        preps: dict[tuple[int, str], dict | None] = {}  # None: not finished
        for seed in dict.fromkeys(c.seed for c in todo):
            for cell in (c for c in todo if c.seed == seed):
                need = _needs(spec, cell.controller)
                if need is not None and (seed, need) not in preps:
                    preps[(seed, need)] = None
                    queue.append(("prep", (seed, need)))
            queue += [("cell", c) for c in todo if c.seed == seed]
        progress = _Progress(len(todo), workers, log)
        in_flight: dict = {}
        t_start = time.perf_counter()
        changed = True  # print a progress line once the free slots are filled again
        code_versions = versions()  # recorded with every cell: a resumed sweep may run on newer code

        def record(cell: Cell, result: dict) -> None:
            result = {"cell": cell.keys(), "cell_id": cell.cell_id, "settings_key": spec.settings_key, **result}
            result["versions"] = code_versions
            result["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
            _write_atomic(out / "cells" / f"{cell.cell_id}.json", result)
            if result["status"] == "ok":
                progress.done += 1
                progress.walls.append(float(result.get("wall_s", 0.0)))
            else:
                progress.failed += 1
                log(f"cell {cell.cell_id} FAILED: {result.get('error')}")

        while queue or in_flight:
            while len(in_flight) < workers:
                job = _next_ready(queue, preps, spec)
                if job is None:
                    break
                kind, item = job
                if kind == "prep":
                    seed, need = item
                    payload = cell_payload(spec, Cell(seed, "nominal", "regulation", _controller_for(spec, need)))
                    log(
                        f"seed {seed}: {need} from the cache, or collected and trained on the nominal robot into it ..."
                    )
                    in_flight[remote_prep.remote({**payload, "need": need})] = job
                elif kind == "cell-failed":
                    record(item[0], {"status": "failed", "error": item[1], "wall_s": 0.0})
                else:
                    in_flight[remote_cell.remote(cell_payload(spec, item))] = job
                    progress.running += 1
            progress.maybe_print(
                changed,
                execution.progress_interval_s,
                sum(k == "prep" for k, _ in in_flight.values()),
                sum(k == "prep" for k, _ in queue),
            )
            changed = False
            if not in_flight:
                continue
            ready, _ = ray.wait(list(in_flight), num_returns=1, timeout=execution.progress_interval_s)
            for ref in ready:
                kind, item = in_flight.pop(ref)
                try:
                    result = ray.get(ref)
                except Exception as exc:  # noqa: BLE001  (a worker that died: recorded, the sweep goes on)
                    result = {"status": "failed", "error": f"{type(exc).__name__}: {exc}", "wall_s": 0.0}
                if kind == "prep":
                    preps[item] = result
                    msg = "ok" if result["status"] == "ok" else f"FAILED: {result.get('error')}"
                    log(f"seed {item[0]}: {item[1]} {msg} ({_fmt_s(result.get('wall_s', 0.0))})")
                else:
                    progress.running -= 1
                    record(item, result)
                changed = changed or kind != "prep"
        return time.perf_counter() - t_start
    finally:
        ray.shutdown()


def _controller_for(spec: SweepSpec, need: str) -> str:
    """A controller of the spec whose cells need `need` (the preparation's EvalConfig names it)."""
    return next(c for c in spec.controllers if _needs(spec, c) == need)


def _next_ready(queue: list, preps: dict, spec: SweepSpec):
    """Pop the first job that can start: a preparation, or a cell whose preparation finished.

    A cell whose preparation failed comes back as ("cell-failed", (cell, error)).
    """
    for i, (kind, item) in enumerate(queue):
        if kind == "prep":
            return queue.pop(i)
        need = _needs(spec, item.controller)
        if need is None:
            return queue.pop(i)
        state = preps.get((item.seed, need))
        if state is None:
            continue
        queue.pop(i)
        if state["status"] == "ok":
            return ("cell", item)
        return ("cell-failed", (item, f"preparing {need} for seed {item.seed} failed: {state.get('error')}"))
    return None


def run_sweep(spec: SweepSpec, execution: Execution = Execution(), log=print) -> dict:
    """Run the missing cells of the grid, then write the tables and the report.

    Returns:
        {"cells": n, "ran": n run now, "ok": n, "failed": n, "wall_s": s, "results": path, "report": path}.
    Raises:
        ValueError: `spec.out_dir` holds something else (see `check_out_dir`).
        ConnectionError: `address` names no reachable Ray cluster.
    """
    from continuum_bench.harness.sweep_report import write_sweep_report
    from continuum_bench.harness.sweep_table import write_tables

    t0 = time.perf_counter()
    out = Path(spec.out_dir)
    check_out_dir(out, spec)
    (out / "cells").mkdir(parents=True, exist_ok=True)
    cells = expand_grid(spec)
    records = load_cell_records(out)

    def finished(c: Cell) -> bool:
        r = records.get(c.cell_id)
        if r is None or r.get("settings_key") != spec.settings_key:
            return False
        return r.get("status") == "ok" or (r.get("status") == "failed" and not execution.retry_failed)

    todo = [c for c in cells if not finished(c)]
    manifest = {"tool": MANIFEST_TOOL, "spec": spec.describe(), "versions": versions(), "status": "running"}
    write_json(out / "sweep.json", manifest)
    log(f"sweep: {len(cells)} cells ({len(cells) - len(todo)} finished earlier in {out}), {len(todo)} to run")
    schedule_s = _schedule(spec, todo, execution, out, log) if todo else 0.0
    records = load_cell_records(out)
    table, cells_csv = write_tables(out, spec, cells, records, manifest["versions"])
    report = write_sweep_report(out, spec, cells, records)
    n_ok = sum(records.get(c.cell_id, {}).get("status") == "ok" for c in cells)
    manifest.update(status="complete" if n_ok == len(cells) else "incomplete")
    write_json(out / "sweep.json", manifest)
    wall = time.perf_counter() - t0
    return {
        "cells": len(cells),
        "ran": len(todo),
        "ok": n_ok,
        "failed": len(cells) - n_ok,
        "wall_s": wall,
        "schedule_wall_s": schedule_s,
        "results": str(table),
        "cells_table": str(cells_csv),
        "report": str(report),
    }
