"""The evaluation report: report.md with a summary table, the bars, and per-episode figures.

Figures (matplotlib, Agg backend, PNG) go under <out_dir>/figures:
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

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

from continuum_bench.envs.drawing import ACTUAL_RGB, REFERENCE_RGB  # noqa: E402
from continuum_bench.harness import metrics  # noqa: E402
from continuum_bench.harness.records import TASKS, EpisodeRecord  # noqa: E402
from continuum_bench.selfmodel import bezier  # noqa: E402

DPI = 120
ACTUAL_COLOR = tuple(c / 255 for c in ACTUAL_RGB)
REFERENCE_COLOR = tuple(c / 255 for c in REFERENCE_RGB)
VIEW_COLORS = ("tab:blue", "tab:orange")
VIEW_NAMES = ("view1", "view2")
SETTLED_FRACTION = 0.2  # regulation: the last 20 % of the steps count as settled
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
# Figures


def _save(fig, path: Path) -> Path:
    try:
        fig.savefig(path, dpi=DPI)
    finally:
        plt.close(fig)
    return Path(path)


def plot_views(rec: EpisodeRecord, path: Path) -> Path:
    """Paper-style snapshots: one column per Snapshot, rows view1/view2."""
    snaps = rec.snapshots
    n = len(snaps)
    fig, axes = plt.subplots(2, n, figsize=(2.4 * n + 0.4, 5.3), squeeze=False)
    try:
        for j, s in enumerate(snaps):
            for v in range(2):
                ax = axes[v, j]
                img = np.asarray(s.images[v])
                h, w = img.shape[:2]
                ax.imshow(img, interpolation="nearest")
                ref = np.asarray(s.reference_points[v], dtype=float)
                act = np.asarray(s.control_points[v], dtype=float)
                if np.isfinite(ref).all():
                    c = bezier.evaluate(ref, 30)
                    ax.plot(c[:, 0], c[:, 1], "-", color=REFERENCE_COLOR, lw=1.4)
                    ax.plot(ref[:, 0], ref[:, 1], "o", color=REFERENCE_COLOR, ms=2.0)
                if np.isfinite(act).all():
                    c = bezier.evaluate(act, 30)
                    ax.plot(c[:, 0], c[:, 1], "--", color=ACTUAL_COLOR, lw=1.4)
                    ax.plot(act[:, 0], act[:, 1], "o", color=ACTUAL_COLOR, ms=2.0)
                obs = np.asarray(s.obstacle_px[v], dtype=float)
                if np.isfinite(obs).all():
                    ax.plot(obs[0], obs[1], "x", color="black", ms=6, mew=1.5)
                ax.set_xlim(-0.5, w - 0.5)
                ax.set_ylim(h - 0.5, -0.5)
                ax.set_xticks([])
                ax.set_yticks([])
                if v == 0:
                    ax.set_title(f"t = {float(s.t_s):.1f} s", fontsize=10)
                if j == 0:
                    ax.set_ylabel(VIEW_NAMES[v])
        handles = [
            Line2D([], [], color=REFERENCE_COLOR, ls="-", label="reference"),
            Line2D([], [], color=ACTUAL_COLOR, ls="--", label="actual"),
            Line2D([], [], color="black", ls="", marker="x", label="obstacle"),
        ]
        fig.legend(handles=handles, loc="lower center", ncol=3, fontsize=8, frameon=False)
        fig.suptitle(f"{rec.name} ({rec.controller})", fontsize=10)
        fig.tight_layout(rect=(0, 0.05, 1, 0.95))
    except BaseException:
        plt.close(fig)
        raise
    return _save(fig, path)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) index pairs of the runs of True in a 1-D bool array."""
    m = np.concatenate([[False], np.asarray(mask, dtype=bool), [False]])
    d = np.diff(m.astype(np.int8))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def _shade(ax, t: np.ndarray, dt: float, mask: np.ndarray, color: str, alpha: float) -> None:
    """Shade the control periods where mask holds; t is the end of each period."""
    for a, b in _runs(mask):
        ax.axvspan(t[a] - dt, t[b - 1], color=color, alpha=alpha, lw=0)


def _has_obstacle(rec: EpisodeRecord) -> bool:
    return bool(np.isfinite(np.asarray(rec.min_clearance_m, dtype=float)).any())


def plot_errors(rec: EpisodeRecord, path: Path) -> Path:
    t = np.asarray(rec.t_s, dtype=float)
    se = metrics.shape_error_per_view_px(rec.shape, rec.shape_ref)  # (T, 2)
    tip_mm = np.linalg.norm(rec.tip - rec.tip_ref, axis=-1) * 1e3
    obstacle = _has_obstacle(rec)
    n = 3 if obstacle else 2
    fig, axes = plt.subplots(n, 1, figsize=(7.0, 2.3 * n + 0.4), sharex=True, squeeze=False)
    axes = axes[:, 0]
    try:
        ax = axes[0]
        for v in range(2):
            ax.plot(t, se[:, v], color=VIEW_COLORS[v], lw=1.2, label=VIEW_NAMES[v])
        bar = metrics.BARS.get(rec.task, {})
        for key in ("final_shape_px", "max_shape_px"):
            if key in bar:
                ax.axhline(bar[key], color="gray", ls=":", lw=1.0, label=f"bar {bar[key]:g} px")
        ax.set_ylabel("max shape error (px)")
        ax.set_ylim(bottom=0)
        ax.legend(fontsize=8, loc="upper right")
        ax.grid(alpha=0.3)

        ax = axes[1]
        ax.plot(t, tip_mm, color="black", lw=1.2, label="tip error")
        for key in ("final_tip_m", "mean_tip_m", "max_tip_m"):
            if key in bar:
                ax.axhline(bar[key] * 1e3, color="gray", ls=":", lw=1.0, label=f"bar {key} {bar[key] * 1e3:g} mm")
        ax.set_ylabel("tip error (mm)")
        ax.set_ylim(bottom=0)
        ax.legend(fontsize=8, loc="upper right")
        ax.grid(alpha=0.3)

        if obstacle:
            ax = axes[2]
            dt = float(rec.dt_s) if rec.dt_s else (float(np.median(np.diff(t))) if len(t) > 1 else 0.0)
            _shade(ax, t, dt, rec.avoid_active, "gold", 0.3)
            _shade(ax, t, dt, rec.contact, "red", 0.35)
            dist = np.asarray(rec.image_dist_px, dtype=float)
            for v in range(2):
                ax.plot(t, dist[:, v], color=VIEW_COLORS[v], lw=1.2, label=f"image distance {VIEW_NAMES[v]}")
            ax.set_ylabel("image distance (px)")
            ax.grid(alpha=0.3)
            ax2 = ax.twinx()
            ax2.plot(t, np.asarray(rec.min_clearance_m, dtype=float) * 1e3, color="green", lw=1.2, ls="-.",
                     label="3D clearance")
            ax2.axhline(0.0, color="green", lw=0.6, ls=":")
            ax2.set_ylabel("3D clearance (mm)", color="green")
            handles = ax.get_legend_handles_labels()[0] + ax2.get_legend_handles_labels()[0]
            handles += [Patch(color="gold", alpha=0.3, label="avoidance active"),
                        Patch(color="red", alpha=0.35, label="contact")]
            ax.legend(handles=handles, fontsize=7, loc="best", ncol=2, framealpha=0.7)
        axes[-1].set_xlabel("time (s)")
        fig.suptitle(f"{rec.name} ({rec.controller})", fontsize=10)
        fig.tight_layout()
    except BaseException:
        plt.close(fig)
        raise
    return _save(fig, path)


def plot_tip(rec: EpisodeRecord, path: Path) -> Path:
    act = np.asarray(rec.tip_true, dtype=float) * 1e3
    ref = np.asarray(rec.tip_ref, dtype=float) * 1e3
    fig, axes = plt.subplots(1, 3, figsize=(11.0, 3.9))
    try:
        for ax, (i, j), title in zip(axes, ((0, 1), (0, 2), (1, 2)), ("top view x-y", "x-z", "y-z")):
            ax.plot(ref[:, i], ref[:, j], "-", color=REFERENCE_COLOR, lw=1.4, label="reference")
            ax.plot(act[:, i], act[:, j], "--", color=ACTUAL_COLOR, lw=1.4, label="actual (true tip)")
            ax.plot(act[:1, i], act[:1, j], "o", color=ACTUAL_COLOR, ms=4)
            ax.set_xlabel(f"{'xyz'[i]} (mm)")
            ax.set_ylabel(f"{'xyz'[j]} (mm)")
            ax.set_title(title, fontsize=10)
            ax.set_aspect("equal", adjustable="datalim")
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=8)
        fig.suptitle(f"{rec.name}: tip path ({rec.controller})", fontsize=10)
        fig.tight_layout()
    except BaseException:
        plt.close(fig)
        raise
    return _save(fig, path)


def _settled(rec: EpisodeRecord) -> slice:
    n = len(rec.t_s)
    if rec.task == "regulation":
        return slice(n - max(1, int(math.ceil(SETTLED_FRACTION * n))), n)
    return slice(0, n)


def error_samples(records: list[EpisodeRecord]) -> dict[str, dict[str, np.ndarray]]:
    """Per task: per-step max shape error per view (n, 2) px and tip error (n,) mm, pooled."""
    out: dict[str, dict[str, list]] = {}
    for rec in records:
        if len(rec.t_s) == 0:
            continue
        sl = _settled(rec)
        se = metrics.shape_error_per_view_px(rec.shape[sl], rec.shape_ref[sl])
        tip = np.linalg.norm(rec.tip[sl] - rec.tip_ref[sl], axis=-1) * 1e3
        d = out.setdefault(rec.task, {"shape": [], "tip": []})
        d["shape"].append(se)
        d["tip"].append(tip)
    order = [t for t in TASKS if t in out] + sorted(t for t in out if t not in TASKS)
    return {t: {"shape": np.concatenate(out[t]["shape"]), "tip": np.concatenate(out[t]["tip"])} for t in order}


def plot_error_distributions(records: list[EpisodeRecord], path: Path) -> Path:
    samples = error_samples(records)
    tasks = list(samples)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(max(7.0, 2.2 * len(tasks) + 3.0), 4.0))
    try:
        pos = np.arange(len(tasks), dtype=float)
        width = 0.35
        for v in range(2):
            data = [samples[t]["shape"][:, v] for t in tasks]
            bp = ax1.boxplot(data, positions=pos + (v - 0.5) * width, widths=width * 0.9, patch_artist=True,
                             showfliers=True, flierprops={"markersize": 2},
                             medianprops={"color": "black"})
            for box in bp["boxes"]:
                box.set_facecolor(VIEW_COLORS[v])
                box.set_alpha(0.6)
        ax1.set_xticks(pos)
        ax1.set_xticklabels(tasks)
        ax1.set_xlim(-0.6, len(tasks) - 0.4)
        ax1.set_ylabel("max shape error (px)")
        ax1.set_title("shape error per step", fontsize=10)
        ax1.legend(handles=[Patch(color=VIEW_COLORS[v], alpha=0.6, label=VIEW_NAMES[v]) for v in range(2)],
                   fontsize=8)
        ax1.grid(alpha=0.3, axis="y")

        ax2.boxplot([samples[t]["tip"] for t in tasks], positions=pos, widths=0.5, showfliers=True,
                    flierprops={"markersize": 2}, medianprops={"color": "black"})
        ax2.set_xticks(pos)
        ax2.set_xticklabels(tasks)
        ax2.set_xlim(-0.6, len(tasks) - 0.4)
        ax2.set_ylabel("tip error (mm)")
        ax2.set_title("tip error per step", fontsize=10)
        ax2.grid(alpha=0.3, axis="y")
        fig.suptitle("error distributions (regulation: last 20 % of the steps)", fontsize=10)
        fig.tight_layout()
    except BaseException:
        plt.close(fig)
        raise
    return _save(fig, path)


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
    head = ["task", "episode", "final shape err view1/view2 (px)", "max shape err view1/view2 (px)",
            "tip err final / mean / max (mm)", "backbone err final (mm)", "contact", "min clearance (mm)",
            "tip drift (mm)", "success", "wall (s)"]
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
            _num(m.get("wall_s"), 2),
        ]
        lines.append("| " + " | ".join(_cell(c) for c in row) + " |")
    return lines


def _bars_section(episodes: list[dict]) -> list[str]:
    lines = ["## Bars", ""]
    for task, bars in metrics.BARS.items():
        eps = [m for m in episodes if m.get("task") == task]
        bar_s = ", ".join(_bar_text(k, v) for k, v in bars.items())
        extra = ", no contact" if task in ("obstacle", "self_motion") else ""
        if eps:
            passed = sum(bool(m.get("success")) for m in eps)
            status = f"**{passed} / {len(eps)} passed**"
        else:
            status = "no episodes"
        lines.append(f"- **{task}**: {bar_s}{extra}: {status}")
        for m in eps:
            failed = [k for k, ok in (m.get("bars") or {}).items() if not ok]
            if failed:
                lines.append(f"  - {m.get('name', DASH)} ✗: failed {', '.join(failed)}")
    lines.append("")
    return lines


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


def _markdown(results: dict, records: list[EpisodeRecord], episodes: list[dict],
              figure_links: list[dict[str, str]], dist_link: str | None) -> str:
    controller = results.get("controller") or (records[0].controller if records else DASH)
    seed = results.get("seed", records[0].seed if records else None)
    n_pass = sum(bool(m.get("success")) for m in episodes)
    lines = [f"# Evaluation: {controller}", ""]
    lines.append(f"- seed: {DASH if seed is None else seed}")
    if "schema_version" in results:
        lines.append(f"- schema version: {results['schema_version']}")
    lines.append(f"- episodes: {len(episodes)}, passed: {n_pass} / {len(episodes)}")
    lines += ["", "## Summary", ""]
    lines += _summary_table(episodes)
    lines.append("")
    lines.append("Shape errors are the largest control-point distance per view; tip errors use the "
                 "tracker's tip; ✓/✗ is the episode against the bars below; – means not applicable.")
    lines.append("")
    lines += _bars_section(episodes)
    if dist_link:
        lines += ["## Error distributions", "", f"![error distributions]({dist_link})", ""]

    lines += ["## Episodes", ""]
    for m, rec, links in zip(episodes, records, figure_links):
        name = m.get("name", rec.name)
        lines.append(f"### {name}")
        lines.append("")
        lines.append(f"task: {m.get('task', rec.task)}, steps: {m.get('steps', len(rec.t_s))}, "
                     f"duration: {_num(m.get('duration_s'), 1)} s, success: {_success_mark(m)}")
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
