"""The evaluation report: report.md with a summary table, the bars, and per-episode figures.

Figures (harness/figures.py) go under <out_dir>/figures:
- <name>_views.png: the paper's snapshot figure, one column per Snapshot, rows view1 and view2,
  reference curve red solid, actual curve blue dashed (the colours of envs.drawing).
- <name>_errors.png: shape error per view (px) and tip error (mm) against time, plus image
  distance and 3D clearance with the obstacle mode and contact shaded when there is an obstacle.
- <name>_tip.png: true tip path against the reference in three orthogonal projections (mm).
- error_distributions.png: box plots of the per-step shape error per view and the tip error per
  task over all episodes (regulation: only the settled last 20 % of the steps).
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np

from continuum_bench.harness import metrics
from continuum_bench.harness.figures import plot_error_distributions, plot_errors, plot_tip, plot_views
from continuum_bench.harness.records import EpisodeRecord
from continuum_bench.harness.stats import success_rate

DASH = "–"


# --------------------------------------------------------------------------------------------
# Entry point


def write_report(out_dir: Path, results: dict, records: list[EpisodeRecord]) -> list[Path]:
    """Write report.md and the figures into out_dir (figures under out_dir/'figures'); return the paths written."""
    out_dir = Path(out_dir)
    fig_dir = out_dir / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    episodes = _episode_metrics(results, records)
    stems = _unique_stems([r.name for r in records])

    written: list[Path] = []
    figure_links: list[dict[str, str]] = []
    for rec, stem in zip(records, stems):
        links: dict[str, str] = {}
        if len(rec.t_s) == 0:
            figure_links.append(links)
            continue
        if rec.snapshots:
            p = plot_views(rec, fig_dir / f"{stem}_views.png")
            written.append(p)
            links["views"] = f"figures/{p.name}"
        p = plot_errors(rec, fig_dir / f"{stem}_errors.png")
        written.append(p)
        links["errors"] = f"figures/{p.name}"
        p = plot_tip(rec, fig_dir / f"{stem}_tip.png")
        written.append(p)
        links["tip"] = f"figures/{p.name}"
        figure_links.append(links)

    dist_link = None
    if any(len(r.t_s) for r in records):
        p = plot_error_distributions(records, fig_dir / "error_distributions.png")
        written.append(p)
        dist_link = f"figures/{p.name}"

    md = _markdown(results, records, episodes, figure_links, dist_link)
    report = out_dir / "report.md"
    report.write_text(md, encoding="utf-8")
    written.append(report)
    return written


def _episode_metrics(results: dict, records: list[EpisodeRecord]) -> list[dict]:
    """The metrics of results["episodes"] when they match the records, else computed here."""
    eps = results.get("episodes")
    if isinstance(eps, list) and len(eps) == len(records):
        return eps
    return [metrics.episode_metrics(r) if len(r.t_s) else {"task": r.task, "name": r.name} for r in records]


def _unique_stems(names: list[str]) -> list[str]:
    stems, seen = [], {}
    for n in names:
        s = re.sub(r"[^A-Za-z0-9_.-]+", "_", str(n)) or "episode"
        k = seen.get(s, 0)
        seen[s] = k + 1
        stems.append(s if k == 0 else f"{s}_{k}")
    return stems


# --------------------------------------------------------------------------------------------
# Markdown


def _num(x, digits: int = 2, scale: float = 1.0) -> str:
    if x is None or isinstance(x, bool):
        return DASH if x is None else str(x)
    try:
        f = float(x) * scale
    except (TypeError, ValueError):
        return str(x)
    if not math.isfinite(f):
        return DASH
    return f"{f:.{digits}f}"


def _get(d, *keys):
    for k in keys:
        if not isinstance(d, dict) and not (isinstance(d, list) and isinstance(k, int)):
            return None
        try:
            d = d[k]
        except (KeyError, IndexError, TypeError):
            return None
    return d


def _pair(d, *keys, digits=2, scale=1.0) -> str:
    v = _get(d, *keys)
    if not isinstance(v, (list, tuple)) or len(v) < 2:
        return DASH
    return f"{_num(v[0], digits, scale)} / {_num(v[1], digits, scale)}"


def _cell(s) -> str:
    return str(s).replace("|", "\\|").replace("\n", " ")


def _success_mark(m: dict) -> str:
    s = m.get("success")
    return DASH if s is None else ("✓" if s else "✗")


def _bar_text(key: str, value: float) -> str:
    if key.endswith("_px"):
        return f"{key} ≤ {value:g} px"
    if key.endswith("_m"):
        return f"{key} ≤ {value * 1e3:g} mm"
    return f"{key} ≤ {value:g}"


def _summary_table(episodes: list[dict]) -> list[str]:
    head = [
        "task",
        "episode",
        "final shape err view1/view2 (px)",
        "max shape err view1/view2 (px)",
        "tip err final / mean / max (mm)",
        "backbone err final (mm)",
        "contact",
        "min clearance (mm)",
        "tip drift (mm)",
        "success",
        "chatter (periods)",
        "controller ms per period: median / p95",
        "wall (s)",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * len(head)) + "|"]
    for m in episodes:
        tip = " / ".join(_num(_get(m, "tip_err_m", k), 2, 1e3) for k in ("final", "mean", "max"))
        contact = m.get("contact")
        if contact is None:
            contact_s = DASH
        elif contact:
            n = m.get("contact_steps")
            contact_s = "yes" + (f" ({n} steps)" if n is not None else "")
        else:
            contact_s = "no"
        row = [
            m.get("task", DASH),
            m.get("name", DASH),
            _pair(m, "shape_err_px", "final_max"),
            _pair(m, "shape_err_px", "max"),
            tip,
            _num(_get(m, "backbone_err_mm", "final_mean")),
            contact_s,
            _num(m.get("min_clearance_m"), 2, 1e3),
            _num(m.get("tip_drift_max_m"), 2, 1e3),
            _success_mark(m),
            str(m.get("chatter_periods", DASH))
            + (f" (guard held {m['chatter_guard_periods']})" if m.get("chatter_guard_periods") else ""),
            f"{_num(_get(m, 'predict_ms', 'median'), 1)} / {_num(_get(m, 'predict_ms', 'p95'), 1)}"
            if m.get("predict_ms")
            else DASH,
            _num(m.get("wall_s"), 2),
        ]
        lines.append("| " + " | ".join(_cell(c) for c in row) + " |")
        w = m.get("witness")
        if w:
            wrow = [
                DASH,
                f"{m.get('name', DASH)} (witness)",
                _pair(w, "final_shape_err_px") if m.get("task") == "obstacle" else DASH,
                DASH,
                f"{_num(w.get('final_tip_err_m'), 2, 1e3)} / – / –" if m.get("task") == "obstacle" else DASH,
                DASH,
                "yes" if w.get("contact") else "no",
                _num(w.get("min_clearance_m"), 2, 1e3),
                _num(w.get("tip_drift_max_m"), 2, 1e3) if m.get("task") == "self_motion" else DASH,
                "✓" if w.get("within_bars") else "✗",
                DASH,
                DASH,
                DASH,
            ]
            lines.append("| " + " | ".join(_cell(c) for c in wrow) + " |")
    return lines


def _bars_section(episodes: list[dict]) -> list[str]:
    lines = ["## Bars", ""]
    for task, bars in metrics.BARS.items():
        eps = [m for m in episodes if m.get("task") == task]
        bar_s = ", ".join(_bar_text(k, v) for k, v in bars.items())
        extra = ", no contact" if task in ("obstacle", "self_motion") else ""
        if eps:
            passed = sum(bool(m.get("success")) for m in eps)
            contacts = sum(bool(m.get("contact")) for m in eps)
            status = f"**{passed} / {len(eps)} passed** (95 % Wilson interval {_interval(passed, len(eps))})"
            if task in ("obstacle", "self_motion"):
                status += f", {contacts} with contact"
                clear = [m["min_clearance_m"] for m in eps if m.get("min_clearance_m") is not None]
                if clear:
                    status += f", closest 3D clearance {1e3 * min(clear):.1f} mm"
        else:
            status = "no episodes"
        lines.append(f"- **{task}**: {bar_s}{extra}: {status}")
        ws = [m["witness"] for m in eps if m.get("witness")]
        if ws:
            ok = sum(bool(w.get("within_bars")) for w in ws)
            rejected = sum(int((m.get("instance") or {}).get("no_witness", 0)) for m in eps)
            clear = min(w["min_clearance_m"] for w in ws)
            drift = max(w["tip_drift_max_m"] for w in ws)
            lines.append(
                f"  - witnesses (the simulator's own plan, the upper bound): {ok} / {len(ws)} within their bars, "
                f"{sum(bool(w.get('contact')) for w in ws)} with contact, smallest clearance {1e3 * clear:.1f} mm"
                + (f", worst tip drift {1e3 * drift:.2f} mm" if task == "self_motion" else "")
                + f"; {rejected} draws rejected for want of a witness"
            )
        for m in eps:
            failed = [k for k, ok in (m.get("bars") or {}).items() if not ok]
            if failed:
                lines.append(f"  - {m.get('name', DASH)} ✗: failed {', '.join(failed)}")
    times = metrics.predict_ms_summary(episodes)
    if times:
        lines.append(
            f"- controller time per control period (wall clock of `predict` on this machine, every episode): "
            f"the median of the episodes' medians {times['median']:.1f} ms, the worst episode's 95th percentile "
            f"{times['worst_p95']:.1f} ms, longest {times['max']:.1f} ms"
        )
    lines.append("")
    return lines


def _interval(successes: int, trials: int) -> str:
    r = success_rate(successes, trials)
    return f"{100 * r.low:.0f}–{100 * r.high:.0f} %"


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    return repr(o)


def _is_scalar(v) -> bool:
    return v is None or isinstance(v, (str, bool, int, float, np.generic))


def _dict_block(d) -> list[str]:
    """A small key/value table for a flat dict of scalars, else a JSON code block."""
    if isinstance(d, dict) and d and all(_is_scalar(v) for v in d.values()):
        lines = ["| key | value |", "|---|---|"]
        for k, v in d.items():
            if isinstance(v, (float, np.floating)) and not isinstance(v, bool):
                vs = DASH if not math.isfinite(float(v)) else f"{float(v):.6g}"
            else:
                vs = DASH if v is None else str(v.item() if isinstance(v, np.generic) else v)
            lines.append(f"| {_cell(k)} | {_cell(vs)} |")
        return lines
    return ["```json", json.dumps(d, indent=2, default=_json_default, sort_keys=False), "```"]


def _markdown(
    results: dict,
    records: list[EpisodeRecord],
    episodes: list[dict],
    figure_links: list[dict[str, str]],
    dist_link: str | None,
) -> str:
    controller = results.get("controller") or (records[0].controller if records else DASH)
    seed = results.get("seed", records[0].seed if records else None)
    n_pass = sum(bool(m.get("success")) for m in episodes)
    lines = [f"# Evaluation: {controller}", ""]
    lines.append(f"- seed: {DASH if seed is None else seed}")
    if "schema_version" in results:
        lines.append(f"- schema version: {results['schema_version']}")
    lines.append(f"- episodes: {len(episodes)}, passed: {n_pass} / {len(episodes)}")
    if results.get("run_bars"):
        lines.append(
            f"- the benchmark's bars of a run ({metrics.run_bars_description()}; harness/metrics.py "
            f"`RUN_BARS`): **{metrics.run_bars_text(results['run_bars'])}**"
        )
    lines += ["", "## Summary", ""]
    lines += _summary_table(episodes)
    lines.append("")
    lines.append(
        "Shape errors are the largest control-point distance per view; tip errors use the "
        "tracker's tip; ✓/✗ is the episode against the bars below; – means not applicable. A "
        "(witness) row is the instance's certificate replayed on the simulator (projected, true "
        "physics; errors against the settled reference pose) with ✓/✗ against the witness bars "
        "(envs/witness.py)."
    )
    lines.append("")
    lines += _bars_section(episodes)
    if dist_link:
        lines += ["## Error distributions", "", f"![error distributions]({dist_link})", ""]

    lines += ["## Episodes", ""]
    for m, rec, links in zip(episodes, records, figure_links):
        name = m.get("name", rec.name)
        lines.append(f"### {name}")
        lines.append("")
        lines.append(
            f"task: {m.get('task', rec.task)}, steps: {m.get('steps', len(rec.t_s))}, "
            f"duration: {_num(m.get('duration_s'), 1)} s, success: {_success_mark(m)}"
        )
        lines.append("")
        if not links:
            lines += ["(no steps recorded, no figures)", ""]
        for key, caption in (("views", "snapshots"), ("errors", "errors against time"), ("tip", "tip path")):
            if key in links:
                lines += [f"![{name} {caption}]({links[key]})", ""]

    for key, title in (("config", "Config"), ("selfmodel", "Self-model"), ("summary", "Run summary")):
        d = results.get(key)
        if d is None or d == {}:
            continue
        lines += [f"## {title}", ""]
        lines += _dict_block(d)
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"
