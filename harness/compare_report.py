"""The comparison's report: comparison.md (`markdown`) and the box plots (`plot_boxplots`).

Input is the comparison dict `run_compare` writes to comparison.json (harness/compare.py):
"summary" (contender -> `summarize_contender`), "claims" (`paper_claims`), "protocol", "controllers",
"witness" and "skipped". comparison.md holds one table row per contender (final shape error
medians per view, tip, references within the bars, obstacle contact-free rate with its 95 %
Wilson interval and minimum clearance, tracking, self-motion rate and worst drift), the witness
row, the paper's claims with their verdicts, and what was skipped. boxplot_view1.png and
boxplot_view2.png show the final max shape error per contender on a log axis, values below
`PLOT_FLOOR_PX` drawn at it, with the 2 px regulation bar.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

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


def _rate_cell(r: dict | None, key: str, word: str) -> str:
    if not r:
        return "–"
    rate = r[f"{key}_rate"] if f"{key}_rate" in r else r["success_rate"]
    return f"{r[key]}/{r['episodes']} {word} ({100 * rate['ci95_low']:.0f}–{100 * rate['ci95_high']:.0f} %)"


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
        "| references within bars | obstacle: contact-free (95 % CI), min clearance "
        "| tracking max shape px / mean tip mm | self-motion: within bars (95 % CI), worst drift |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name in c["controllers"]:
        d = s.get(name, {})
        med = d.get("median_final_shape_px") or [None, None]
        obst = _rate_cell(d.get("obstacle_rates"), "contact_free", "contact-free")
        clear = [o["min_clearance_m"] for o in d.get("obstacle", []) if o["min_clearance_m"] is not None]
        if clear:
            obst += f", min {_f(min(clear), 1, 1e3)} mm"
        trk = (
            "; ".join(f"{max(t['max_shape_px']):.1f} / {t['mean_tip_mm']:.1f}" for t in d.get("tracking", [])) or "n/a"
        )
        sm = _rate_cell(d.get("self_motion_rates"), "passed", "passed")
        drifts = [t["tip_drift_max_mm"] for t in d.get("self_motion", []) if t["tip_drift_max_mm"] is not None]
        if drifts:
            sm += f", worst drift {max(drifts):.1f} mm"
        lines.append(
            f"| {name} | {_f(med[0])} | {_f(med[1])} | {_f(d.get('median_final_tip_mm'))} | "
            f"{d.get('regulation_passed', '–')}/{d.get('references', 0)} | {obst} | {trk} | {sm} |"
        )
    w = c.get("witness") or {}
    wo, ws = w.get("obstacle"), w.get("self_motion")
    if wo or ws:
        obst = "–"
        if wo:
            free = wo["instances"] - wo["contacts"]
            obst = f"{free}/{wo['instances']} contact-free, min {wo['min_clearance_mm']:.1f} mm"
        sm = "–"
        if ws:
            sm = f"{ws['within_bars']}/{ws['instances']} passed, worst drift {ws['worst_tip_drift_mm']:.1f} mm"
        lines.append(f"| witness (simulator plan, upper bound) | – | – | – | – | {obst} | – | {sm} |")
    lines += ["", "## The paper's claims", ""]
    for cl in c["claims"]:
        verdict = {True: "reproduced", False: "not reproduced", None: "not tested"}[cl["reproduced"]]
        lines.append(f"- ({cl['id']}) {cl['claim']}: **{verdict}**. Test: {cl['test']}; numbers: {cl['numbers']}")
    skipped = {k: v for k, v in c.get("skipped", {}).items() if v}
    if skipped:
        lines += [
            "",
            "Skipped: "
            + "; ".join(f"{k}: {', '.join(e['name'] for e in v)} ({v[0]['reason']})" for k, v in skipped.items()),
        ]
    lines += ["", "![view 1](boxplot_view1.png) ![view 2](boxplot_view2.png)", ""]
    return "\n".join(lines)
