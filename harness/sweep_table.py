"""The sweep's tidy tables: results.csv (one row per episode) and cells.csv (one row per cell).

results.csv columns (`RESULT_COLUMNS`): the cell keys (seed, condition with its family, level and
unit, task, controller), the episode (name, index, seed, and `instance`, the id shared by every
controller that ran the same instance: seed/condition/task/name), whether it met the task's bars
(`success`, harness/metrics.py BARS), the metrics in px and mm, the task's primary error
(`error`, see `PRIMARY_ERROR`), and the versions of the code the cell ran on (settings key,
package, git commit, numpy, torch, mujoco, ray; the self-model checkpoint's SHA-256). Rows follow
the grid's order, episodes in instance order; floats are written with `repr` (exact round trip).
Wall times are left out, so the table of a run equals that of the same sweep interrupted and
resumed; they are in cells.csv with each cell's status, host and error.
"""

from __future__ import annotations

import csv
from pathlib import Path

from continuum_bench.harness.conditions import FAMILIES, parse_condition
from continuum_bench.harness.sweep_spec import Cell, SweepSpec

# The error a task is judged by most: (column, unit). Regulation and obstacle are read at the end,
# tracking over the run (its largest shape error), self-motion by the tip's drift.
PRIMARY_ERROR = {
    "regulation": ("final_shape_px", "px"),
    "tracking": ("max_shape_px", "px"),
    "obstacle": ("final_shape_px", "px"),
    "self_motion": ("tip_drift_mm", "mm"),
}
KEY_COLUMNS = ["seed", "condition", "family", "level", "unit", "task", "controller"]
EPISODE_COLUMNS = ["episode", "episode_index", "episode_seed", "instance", "success", "error", "error_unit"]
METRIC_COLUMNS = [
    "final_shape_px",
    "final_shape_px_view1",
    "final_shape_px_view2",
    "max_shape_px",
    "max_shape_px_view1",
    "max_shape_px_view2",
    "mean_shape_px",
    "final_tip_mm",
    "mean_tip_mm",
    "max_tip_mm",
    "tip_drift_mm",
    "backbone_final_mm",
    "contact",
    "min_clearance_mm",
    "chatter_periods",
    "witness_within_bars",
]
VERSION_COLUMNS = [
    "settings_key",
    "continuum_bench",
    "git_commit",
    "numpy",
    "torch",
    "mujoco",
    "ray",
    "selfmodel_sha256",
]
RESULT_COLUMNS = KEY_COLUMNS + EPISODE_COLUMNS + METRIC_COLUMNS + VERSION_COLUMNS
CELL_COLUMNS = [
    "cell_id",
    "seed",
    "condition",
    "task",
    "controller",
    "status",
    "episodes",
    "skipped",
    "wall_s",
    "cpu_s",
    "host",
    "error",
]


def _mm(x):
    return None if x is None else 1e3 * x


def episode_row(cell: Cell, ep: dict) -> dict:
    """One results.csv row (without versions) from a cell and one episode's metrics (`episode_metrics`)."""
    cond = parse_condition(cell.condition)
    s = ep["shape_err_px"]
    t = ep["tip_err_m"]
    w = ep.get("witness")
    row = {
        **cell.keys(),
        "family": cond.family,
        "level": cond.level,
        "unit": FAMILIES[cond.family].unit if cond.family in FAMILIES else None,
        "episode": ep["name"],
        "episode_index": ep.get("episode_index"),
        "episode_seed": ep.get("episode_seed"),
        "instance": f"seed{cell.seed}/{cell.condition}/{cell.task}/{ep['name']}",
        "success": bool(ep["success"]),
        "final_shape_px": max(s["final_max"]),
        "final_shape_px_view1": s["final_max"][0],
        "final_shape_px_view2": s["final_max"][1],
        "max_shape_px": max(s["max"]),
        "max_shape_px_view1": s["max"][0],
        "max_shape_px_view2": s["max"][1],
        "mean_shape_px": max(s["mean"]),
        "final_tip_mm": _mm(t["final"]),
        "mean_tip_mm": _mm(t["mean"]),
        "max_tip_mm": _mm(t["max"]),
        "tip_drift_mm": _mm(ep.get("tip_drift_max_m")),
        "backbone_final_mm": (ep.get("backbone_err_mm") or {}).get("final_mean"),
        "contact": ep.get("contact"),
        "min_clearance_mm": _mm(ep.get("min_clearance_m")),
        "chatter_periods": ep.get("chatter_periods"),
        "witness_within_bars": None if not w else bool(w.get("within_bars")),
    }
    col, unit = PRIMARY_ERROR[cell.task]
    row["error"], row["error_unit"] = row[col], unit
    return row


def result_rows(spec: SweepSpec, cells: list[Cell], records: dict, versions: dict) -> list[dict]:
    """Every episode row of the grid's "ok" cells, in grid order."""
    rows = []
    for cell in cells:
        r = records.get(cell.cell_id)
        if not r or r.get("status") != "ok" or r.get("settings_key") != spec.settings_key:
            continue
        v = r.get("versions") or versions  # the code the cell ran on (older records: the table's)
        for ep in r["episodes"]:
            row = episode_row(cell, ep)
            row.update(
                settings_key=spec.settings_key,
                continuum_bench=v.get("continuum-bench"),
                **{k: v.get(k) for k in ("git_commit", "numpy", "torch", "mujoco", "ray")},
                selfmodel_sha256=r.get("selfmodel_sha256"),
            )
            rows.append(row)
    return rows


def _cell(v):
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    return v


def write_csv(path: Path, columns: list[str], rows: list[dict]) -> Path:
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(columns)
        for row in rows:
            w.writerow([_cell(row.get(c)) for c in columns])
    return path


def read_results(path: str | Path) -> list[dict]:
    """results.csv back into rows: numbers as float/int, booleans as bool, empty cells as None."""
    ints = {"seed", "episode_index", "episode_seed", "chatter_periods"}
    bools = {"success", "contact", "witness_within_bars"}
    floats = {"level"} | {c for c in METRIC_COLUMNS if c not in ints | bools} | {"error"}
    out = []
    with open(path, newline="", encoding="utf-8") as f:
        for raw in csv.DictReader(f):
            row: dict = {}
            for k, v in raw.items():
                if v == "":
                    row[k] = None
                elif k in ints:
                    row[k] = int(v)
                elif k in bools:
                    row[k] = v == "True"
                elif k in floats:
                    row[k] = float(v)
                else:
                    row[k] = v
            out.append(row)
    return out


def write_tables(out: Path, spec: SweepSpec, cells: list[Cell], records: dict, versions: dict) -> tuple[Path, Path]:
    """Write out/results.csv and out/cells.csv; return both paths."""
    table = write_csv(out / "results.csv", RESULT_COLUMNS, result_rows(spec, cells, records, versions))
    cell_rows = []
    for cell in cells:
        r = records.get(cell.cell_id) or {"status": "missing"}
        cell_rows.append(
            {
                "cell_id": cell.cell_id,
                **cell.keys(),
                "status": r.get("status"),
                "episodes": len(r.get("episodes") or []),
                "skipped": len(r.get("skipped") or []),
                "wall_s": r.get("wall_s"),
                "cpu_s": r.get("cpu_s"),
                "host": r.get("host"),
                "error": r.get("error"),
            }
        )
    return table, write_csv(out / "cells.csv", CELL_COLUMNS, cell_rows)
