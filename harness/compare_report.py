"""The comparison's report: comparison.md (`markdown`) and the box plots (`plot_boxplots`).

Input is the comparison dict `run_compare` writes to comparison.json (harness/compare.py):
"summary" (contender -> `summarize_contender`), "claims" (`paper_claims`), "protocol", "controllers",
"witness" and "skipped". comparison.md holds one table row per contender (final shape error
medians per view, tip, references within the bars, tracking), then per certified task (obstacle,
self-motion) a table with per contender the rate within the bars and the contact-free rate with
their 95 % Wilson intervals, the closest 3D clearance, the worst error and the longest chatter
run, the witnesses' numbers in the last row; the paper's claims with their verdicts, and what was
skipped. boxplot_view1.png and
boxplot_view2.png show the final max shape error per contender on a log axis, values below
`PLOT_FLOOR_PX` drawn at it, with the 2 px regulation bar.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from continuum_bench.harness.stats import success_rate

PLOT_FLOOR_PX = 0.01  # px: the log axis's floor (an encoding identical to the reference's gives 0)


def plot_boxplots(summary: dict, out: Path) -> list[Path]:
    """Write out/boxplot_view1.png and out/boxplot_view2.png for the contenders with references; their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [n for n, s in summary.items() if s.get("references")]
    paths = []
    for v in (1, 2):
        fig, ax = plt.subplots(figsize=(1.2 * max(len(names), 3) + 1.5, 3.6))
        # log axis: errors below PLOT_FLOOR_PX (an encoding identical to the reference's) sit on the floor
        data = [np.maximum(summary[n][f"final_shape_px_view{v}"], PLOT_FLOOR_PX) for n in names]
        if data:
            ax.boxplot(data, showfliers=True)
            ax.set_xticks(range(1, len(names) + 1), names)
            for i, d in enumerate(data, start=1):
                ax.scatter(
                    np.full(len(d), i) + np.linspace(-0.12, 0.12, len(d)), d, s=10, color="k", alpha=0.5, zorder=3
                )
        ax.axhline(2.0, color="tab:red", lw=0.8, ls=":", label="regulation bar 2 px")
        ax.set_yscale("log")
        ax.set_ylim(bottom=0.5 * PLOT_FLOOR_PX)
        ax.set_ylabel(
            f"final max shape error, view {v} (px)\n(< {PLOT_FLOOR_PX} px drawn at {PLOT_FLOOR_PX})", fontsize=8
        )
        n_refs = max((summary[n]["references"] for n in names), default=0)
        ax.set_title(f"view {v}: {n_refs} reference shapes, same seeds for every controller")
        ax.legend(loc="upper left", fontsize=8)
        fig.tight_layout()
        path = out / f"boxplot_view{v}.png"
        fig.savefig(path, dpi=120)
        plt.close(fig)
        paths.append(path)
    return paths


def _rate_cell(r: dict | None, key: str) -> str:
    if not r:
        return "–"
    rate = r[f"{key}_rate"] if f"{key}_rate" in r else success_rate(r[key], r["episodes"]).as_dict()
    return f"{r[key]}/{r['episodes']} ({100 * rate['ci95_low']:.0f}–{100 * rate['ci95_high']:.0f} %)"


TASK_TABLES = {  # the certified-instance tasks' tables: title and the column of the task's worst error
    "obstacle": ("Obstacle-aware regulation", "worst final shape px / tip mm"),
    "self_motion": ("Self-motion", "worst tip drift (mm)"),
}


def _worst(r: dict, task: str) -> str:
    if task == "obstacle":
        return f"{_f(r.get('worst_final_shape_px'))} / {_f(r.get('worst_final_tip_mm'))}"
    return _f(r.get("worst_tip_drift_mm"))


def _with_episode_numbers(d: dict, task: str) -> dict | None:
    """A contender's `{task}_rates` with the closest clearance and worst drift filled in from its
    per-episode lists where a comparison.json of schema 2 lacks them (None: the task did not run)."""
    r = d.get(f"{task}_rates")
    if not r:
        return None
    r = dict(r)
    eps = d.get(task, [])
    if "min_clearance_mm" not in r:
        clear = [e["min_clearance_m"] for e in eps if e.get("min_clearance_m") is not None]
        r["min_clearance_mm"] = 1e3 * min(clear) if clear else None
    if task == "self_motion" and "worst_tip_drift_mm" not in r:
        drifts = [e["tip_drift_max_mm"] for e in eps if e.get("tip_drift_max_mm") is not None]
        r["worst_tip_drift_mm"] = max(drifts) if drifts else None
    return r


def _certified_table(c: dict) -> list[str]:
    """comparison.md's tables of the certified tasks: per contender the rate within the bars and the
    contact-free rate (95 % Wilson intervals), the closest 3D clearance, the worst error and the
    longest chatter run; the instances' witnesses (the simulator's plans) in the last row."""
    lines = []
    witness = c.get("witness") or {}
    for task, (title, worst) in TASK_TABLES.items():
        rows = [(n, _with_episode_numbers(c["summary"].get(n, {}), task)) for n in c["controllers"]]
        rows = [(n, r) for n, r in rows if r]
        if not rows:
            continue
        w = witness.get(task)
        n_instances = w["instances"] if w else rows[0][1]["episodes"]
        lines += [
            "",
            f"## {title} ({n_instances} certified instance{'s' if n_instances != 1 else ''})",
            "",
            f"| controller | within the bars (95 % CI) | contact-free (95 % CI) | closest 3D clearance (mm) | {worst} "
            "| longest chatter run (periods) |",
            "|---|---|---|---|---|---|",
        ]
        for name, r in rows:
            lines.append(
                f"| {name} | {_rate_cell(r, 'passed')} | {_rate_cell(r, 'contact_free')} | "
                f"{_f(r.get('min_clearance_mm'), 1)} | {_worst(r, task)} | {r.get('worst_chatter_periods', '–')} |"
            )
        if w:
            free = w["instances"] - w["contacts"]
            lines.append(
                f"| witness (simulator plan, the upper bound) | {w['within_bars']}/{w['instances']} | "
                f"{free}/{w['instances']} | {w['min_clearance_mm']:.1f} | {_worst(w, task)} | – |"
            )
    return lines


def _numbers(x) -> str:
    """A claim's numbers as text, floats to 2 decimals."""
    if isinstance(x, float):
        return f"{x:.2f}"
    if isinstance(x, (list, tuple)):
        return "[" + ", ".join(_numbers(v) for v in x) + "]"
    if isinstance(x, dict):
        return "{" + ", ".join(f"{k}: {_numbers(v)}" for k, v in x.items()) + "}"
    return "–" if x is None else str(x)


def _f(x, digits=2, scale=1.0):
    return "–" if x is None else f"{scale * x:.{digits}f}"


def markdown(c: dict) -> str:
    """comparison.md's text for the comparison dict `c` (module docstring)."""
    s = c["summary"]
    lines = [
        f"# Comparison (seed {c['seed']}, image observations)",
        "",
        f"{c['protocol']['n_references']} reference shapes × {c['protocol']['reference_duration_s']:.0f} s each, "
        "the same references, seeds and time budget for every controller. Final = at the end of the episode; "
        "shape error = largest control-point distance in the view.",
        "",
        "| controller | final shape err view 1 median (px) | view 2 median (px) | tip final median (mm) "
        "| references within bars | tracking max shape px / mean tip mm |",
        "|---|---|---|---|---|---|",
    ]
    for name in c["controllers"]:
        d = s.get(name, {})
        med = d.get("median_final_shape_px") or [None, None]
        trk = (
            "; ".join(f"{max(t['max_shape_px']):.1f} / {t['mean_tip_mm']:.1f}" for t in d.get("tracking", [])) or "n/a"
        )
        lines.append(
            f"| {name} | {_f(med[0])} | {_f(med[1])} | {_f(d.get('median_final_tip_mm'))} | "
            f"{d.get('regulation_passed', '–')}/{d.get('references', 0)} | {trk} |"
        )
    lines += _certified_table(c)
    lines += ["", "## The paper's claims", ""]
    for cl in c["claims"]:
        verdict = {True: "reproduced", False: "not reproduced", None: "not tested"}[cl["reproduced"]]
        lines.append(
            f"- ({cl['id']}) {cl['claim']}: **{verdict}**. Test: {cl['test']}; numbers: {_numbers(cl['numbers'])}"
        )
    skipped = {k: v for k, v in c.get("skipped", {}).items() if v}
    if skipped:
        lines += [
            "",
            "Skipped: "
            + "; ".join(f"{k}: {', '.join(e['name'] for e in v)} ({v[0]['reason']})" for k, v in skipped.items()),
        ]
    lines += ["", "![view 1](boxplot_view1.png) ![view 2](boxplot_view2.png)", ""]
    return "\n".join(lines)
