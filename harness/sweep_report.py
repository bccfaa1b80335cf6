"""The sweep's statistics, report.md, summary.json and figures (from the tidy rows of harness/sweep_table.py).

Statistics (harness/stats.py):
- per task, condition and controller: episodes, successes and the success rate with its 95 %
  Wilson interval, the median of the task's primary error (`PRIMARY_ERROR`) and of the final tip error;
- paired comparisons: the first controller of the grid against each other one, on the instances
  both ran (same seed, condition, task and episode: the `instance` column), pooled over seeds:
  mean difference (first − other) of the primary error and of success (1/0), each with a 95 %
  percentile paired-bootstrap interval (10,000 resamples, seed 0). An interval that excludes 0 is
  a difference at that level; seeds' self-models are pooled with their instances, not modelled;
- robustness curves: per condition family in the grid, the success rate and the median error
  against the family's level (the nominal condition at the family's nominal level).

Figures (out/figures): box_TASK.png (the primary error per controller, a box and a violin per
condition), robustness_FAMILY.png (success rate with Wilson intervals and median error against
the level, per task and controller) and paired_differences.png (a forest plot of the paired
intervals).
"""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path

import numpy as np

from continuum_bench.checkpoint import write_json
from continuum_bench.harness.conditions import FAMILIES, NOMINAL, parse_condition
from continuum_bench.harness.stats import paired_bootstrap, success_rate
from continuum_bench.harness.sweep_spec import Cell, SweepSpec
from continuum_bench.harness.sweep_table import PRIMARY_ERROR, result_rows


def _finite(xs) -> list[float]:
    return [float(x) for x in xs if x is not None and math.isfinite(float(x))]


def group_stats(rows: list[dict]) -> list[dict]:
    """One entry per (task, condition, controller) present in `rows`, in their first-seen order."""
    groups: dict = defaultdict(list)
    for r in rows:
        groups[(r["task"], r["condition"], r["controller"])].append(r)
    out = []
    for (task, cond, ctl), rs in groups.items():
        rate = success_rate(sum(bool(r["success"]) for r in rs), len(rs))
        err = _finite(r["error"] for r in rs)
        tip = _finite(r["final_tip_mm"] for r in rs)
        out.append(
            {
                "task": task,
                "condition": cond,
                "controller": ctl,
                "seeds": len({r["seed"] for r in rs}),
                "success": rate.as_dict(),
                "median_error": float(np.median(err)) if err else None,
                "error_unit": PRIMARY_ERROR[task][1],
                "median_final_tip_mm": float(np.median(tip)) if tip else None,
            }
        )
    return out


def paired_differences(rows: list[dict], controllers: tuple[str, ...]) -> list[dict]:
    """controllers[0] − each other controller, per task and condition, on shared instances."""
    if len(controllers) < 2:
        return []
    by = {(r["instance"], r["controller"]): r for r in rows}
    keys = list(dict.fromkeys((r["task"], r["condition"]) for r in rows))
    first = controllers[0]
    out = []
    for task, cond in keys:
        instances = list(dict.fromkeys(r["instance"] for r in rows if r["task"] == task and r["condition"] == cond))
        for other in controllers[1:]:
            pairs = [
                (by[(i, first)], by[(i, other)])
                for i in instances
                if (i, first) in by
                and (i, other) in by
                and by[(i, first)]["error"] is not None
                and by[(i, other)]["error"] is not None
            ]
            if not pairs:
                continue
            err = paired_bootstrap([a["error"] for a, _ in pairs], [b["error"] for _, b in pairs])
            suc = paired_bootstrap([float(a["success"]) for a, _ in pairs], [float(b["success"]) for _, b in pairs])
            out.append(
                {
                    "task": task,
                    "condition": cond,
                    "a": first,
                    "b": other,
                    "error_unit": PRIMARY_ERROR[task][1],
                    "error_difference": err.as_dict(),
                    "success_difference": suc.as_dict(),
                }
            )
    return out


def robustness_curves(stats: list[dict]) -> dict:
    """family -> task -> controller -> [(level, success dict, median error)] sorted by level."""
    out: dict = {}
    conds = {s["condition"] for s in stats}
    families = list(dict.fromkeys(parse_condition(c).family for c in conds))
    for fam in (f for f in FAMILIES if f in families):
        curve: dict = defaultdict(lambda: defaultdict(list))
        for s in stats:
            c = parse_condition(s["condition"])
            if c.family == fam or c.name == NOMINAL:
                level = FAMILIES[fam].nominal if c.name == NOMINAL else c.level
                curve[s["task"]][s["controller"]].append((level, s["success"], s["median_error"]))
        out[fam] = {t: {k: sorted(v, key=lambda p: p[0]) for k, v in d.items()} for t, d in curve.items()}
    return out


def _pct(r: dict) -> str:
    if not r["trials"]:
        return "–"
    return f"{r['successes']}/{r['trials']} ({100 * r['ci95_low']:.0f}–{100 * r['ci95_high']:.0f} %)"


def _num(x, d=2) -> str:
    return "–" if x is None else f"{x:.{d}f}"


def markdown(spec: SweepSpec, cells: list[Cell], records: dict, stats, diffs, curves, figures) -> str:
    ok = [c for c in cells if records.get(c.cell_id, {}).get("status") == "ok"]
    failed = [c for c in cells if records.get(c.cell_id, {}).get("status") == "failed"]
    walls = [records[c.cell_id].get("wall_s") or 0.0 for c in ok]
    lines = [
        "# Sweep report",
        "",
        f"{len(cells)} cells ({len(spec.seeds)} seeds × {len(spec.conditions)} conditions × {len(spec.tasks)} tasks × "
        f"{len(spec.controllers)} controllers): {len(ok)} ok, {len(failed)} failed, "
        f"{len(cells) - len(ok) - len(failed)} missing; {sum(walls) / 3600:.2f} CPU-hours in the ok cells "
        f"(settings key `{spec.settings_key}`).",
        "",
        f"Seeds {list(spec.seeds)}; conditions {', '.join(f'`{c}`' for c in spec.conditions)}; "
        f"episodes per cell { ({t: spec.episodes_for(t) for t in spec.tasks}) }; {spec.n_samples} exploration samples, "
        f"self-models trained on the nominal robot. Success = the task's bars (harness/metrics.py BARS); "
        "intervals are 95 % (Wilson for rates, paired percentile bootstrap for differences).",
        "",
        "## Success rates and errors",
        "",
        "| task | condition | controller | seeds | success (95 % CI) | median error | median final tip (mm) |",
        "|---|---|---|---|---|---|---|",
    ]
    for s in stats:
        lines.append(
            f"| {s['task']} | `{s['condition']}` | {s['controller']} | {s['seeds']} | {_pct(s['success'])} | "
            f"{_num(s['median_error'])} {s['error_unit']} | {_num(s['median_final_tip_mm'])} |"
        )
    lines += ["", "Primary error: " + "; ".join(f"{t}: {c} ({u})" for t, (c, u) in PRIMARY_ERROR.items()), ""]
    if diffs:
        lines += [
            "## Paired differences",
            "",
            "| task | condition | a − b | pairs | error difference (95 % CI) | success difference (95 % CI) |",
            "|---|---|---|---|---|---|",
        ]
        for d in diffs:
            e, s = d["error_difference"], d["success_difference"]
            lines.append(
                f"| {d['task']} | `{d['condition']}` | {d['a']} − {d['b']} | {e['pairs']} | "
                f"{e['mean']:+.2f} {d['error_unit']} [{e['ci_low']:+.2f}, {e['ci_high']:+.2f}] | "
                f"{100 * s['mean']:+.0f} % [{100 * s['ci_low']:+.0f}, {100 * s['ci_high']:+.0f}] |"
            )
        lines.append("")
    if curves:
        lines += ["## Robustness", ""]
        for fam, by_task in curves.items():
            f = FAMILIES[fam]
            lines.append(f"**{fam}** ({f.meaning}; level in {f.unit}, nominal {f.nominal:g})")
            lines.append("")
            for task, by_ctl in by_task.items():
                for ctl, pts in by_ctl.items():
                    pts_s = ", ".join(f"{lv:g}: {_pct(r)}" for lv, r, _ in pts)
                    lines.append(f"- {task}, {ctl}: {pts_s}")
            lines.append("")
    if figures:
        lines += ["## Figures", ""] + [f"![{p.stem}](figures/{p.name})" for p in figures] + [""]
    if failed:
        lines += ["## Failed cells", ""]
        lines += [f"- `{c.cell_id}`: {records[c.cell_id].get('error')}" for c in failed]
        lines.append("")
    return "\n".join(lines)


def write_sweep_report(out: Path, spec: SweepSpec, cells: list[Cell], records: dict) -> Path:
    """Write out/report.md, out/summary.json and out/figures/*.png; return the report's path."""
    from continuum_bench.harness.sweep_figures import plot_boxes, plot_forest, plot_robustness

    rows = result_rows(spec, cells, records, {})
    stats = group_stats(rows)
    diffs = paired_differences(rows, spec.controllers)
    curves = robustness_curves(stats)
    figures: list[Path] = []
    if rows:
        fig_dir = out / "figures"
        fig_dir.mkdir(parents=True, exist_ok=True)
        figures += plot_boxes(rows, spec, fig_dir)
        figures += [plot_robustness(fam, by_task, fig_dir) for fam, by_task in curves.items()]
        if diffs:
            figures.append(plot_forest(diffs, fig_dir / "paired_differences.png"))
    write_json(
        out / "summary.json",
        {"settings_key": spec.settings_key, "groups": stats, "paired_differences": diffs, "robustness": curves},
    )
    path = out / "report.md"
    path.write_text(markdown(spec, cells, records, stats, diffs, curves, figures), encoding="utf-8")
    return path
