"""The evaluation figures (matplotlib, Agg backend, PNG), written by harness/report.py.

- <name>_views.png: the paper's snapshot figure, one column per Snapshot (fixed fractions of the
  episode and, with an obstacle, the instant of minimum clearance), rows view1 and view2, reference
  curve red solid, actual curve blue dashed (the colours of envs.drawing), a planning
  controller's predicted curves over its horizon purple dotted.
- <name>_errors.png: shape error per view (px) and tip error (mm) against time, plus, when there
  is an obstacle, the paper's image distance d per view (closest backbone point to the obstacle's
  image centre) with its warning band d_w, and the 3D clearance (robot surface to obstacle
  surface) with the 3D margins a planning controller kept (soft margin shaded, hard margin
  dashed; `EpisodeRecord.margin_m`: thresholds on the controller's own predicted clearance, drawn
  against the simulator's true one), the obstacle mode and contact shaded.
- <name>_tip.png: true tip path against the reference in three orthogonal projections (mm).
- error_distributions.png: box plots of the per-step shape error per view and the tip error per
  task over all episodes (regulation: only the settled last 20 % of the steps).
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from continuum_bench.envs import bezier
from continuum_bench.envs.drawing import ACTUAL_RGB, REFERENCE_RGB
from continuum_bench.envs.tasks import TASK_NAMES
from continuum_bench.harness import metrics
from continuum_bench.harness.records import EpisodeRecord

DPI = 120
ACTUAL_COLOR = tuple(c / 255 for c in ACTUAL_RGB)
REFERENCE_COLOR = tuple(c / 255 for c in REFERENCE_RGB)
VIEW_COLORS = ("tab:blue", "tab:orange")
PLAN_COLOR = "tab:purple"
WARNING_DISTANCE_PX = 16.0  # the paper's d_w as the tasks and the escape law use it (TaskConfig, ObstacleConfig)
VIEW_NAMES = ("view1", "view2")
SETTLED_FRACTION = 0.2  # regulation: the last 20 % of the steps count as settled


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
                if s.planned_points is not None:
                    for step, plan in enumerate(np.asarray(s.planned_points, dtype=float)):
                        c = bezier.evaluate(plan[v], 30)
                        ax.plot(
                            c[:, 0],
                            c[:, 1],
                            ":",
                            color=PLAN_COLOR,
                            lw=0.8,
                            alpha=0.35 + 0.65 * (step + 1) / len(s.planned_points),
                        )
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
        if any(sn.planned_points is not None for sn in snaps):
            handles.append(Line2D([], [], color=PLAN_COLOR, ls=":", label="planned (horizon)"))
        fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=8, frameon=False)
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
        dt = float(rec.dt_s) if rec.dt_s else (float(np.median(np.diff(t))) if len(t) > 1 else 0.0)
        extra = []  # the controller's modes (node_mpc), where recorded
        for mask, color, label in (
            (rec.hold_active, "tab:green", "command held"),
            (rec.probe_active, "tab:purple", "probing"),
            (rec.guard_active, "tab:red", "chatter guard held an input"),
        ):
            if mask is not None and np.any(mask):
                _shade(ax, t, dt, np.asarray(mask, bool), color, 0.15)
                extra.append(Patch(color=color, alpha=0.15, label=label))
        ax.legend(handles=ax.get_legend_handles_labels()[0] + extra, fontsize=8, loc="upper right")
        ax.grid(alpha=0.3)

        if obstacle:
            ax = axes[2]
            _shade(ax, t, dt, rec.avoid_active, "gold", 0.3)
            _shade(ax, t, dt, rec.contact, "red", 0.35)
            dist = np.asarray(rec.image_dist_px, dtype=float)
            for v in range(2):
                ax.plot(t, dist[:, v], color=VIEW_COLORS[v], lw=1.2, label=f"image distance {VIEW_NAMES[v]}")
            ax.axhspan(
                0.0,
                WARNING_DISTANCE_PX,
                color="orange",
                alpha=0.08,
                label=f"warning band (d_w = {WARNING_DISTANCE_PX:g} px)",
            )
            ax.set_ylabel("image distance d (px)")
            ax.grid(alpha=0.3)
            ax2 = ax.twinx()
            ax2.plot(
                t,
                np.asarray(rec.min_clearance_m, dtype=float) * 1e3,
                color="green",
                lw=1.2,
                ls="-.",
                label="3D clearance",
            )
            ax2.axhline(0.0, color="green", lw=0.6, ls=":")
            margin = None if rec.margin_m is None else np.asarray(rec.margin_m, dtype=float) * 1e3
            if margin is not None and np.isfinite(margin).any():  # what a planner kept, where it measured in 3D
                ax2.fill_between(
                    t, 0.0, margin[:, 0], step="mid", color="green", alpha=0.1, lw=0, label="planner's 3D margin"
                )
                ax2.step(t, margin[:, 1], where="mid", color="green", lw=0.8, ls="--", label="planner's hard margin")
            ax2.set_ylabel("3D clearance (mm)", color="green")
            handles = ax.get_legend_handles_labels()[0] + ax2.get_legend_handles_labels()[0]
            handles += [
                Patch(color="gold", alpha=0.3, label="avoidance active"),
                Patch(color="red", alpha=0.35, label="contact"),
            ]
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
    order = [t for t in TASK_NAMES if t in out] + sorted(t for t in out if t not in TASK_NAMES)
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
            bp = ax1.boxplot(
                data,
                positions=pos + (v - 0.5) * width,
                widths=width * 0.9,
                patch_artist=True,
                showfliers=True,
                flierprops={"markersize": 2},
                medianprops={"color": "black"},
            )
            for box in bp["boxes"]:
                box.set_facecolor(VIEW_COLORS[v])
                box.set_alpha(0.6)
        ax1.set_xticks(pos)
        ax1.set_xticklabels(tasks)
        ax1.set_xlim(-0.6, len(tasks) - 0.4)
        ax1.set_ylabel("max shape error (px)")
        ax1.set_title("shape error per step", fontsize=10)
        ax1.legend(handles=[Patch(color=VIEW_COLORS[v], alpha=0.6, label=VIEW_NAMES[v]) for v in range(2)], fontsize=8)
        ax1.grid(alpha=0.3, axis="y")

        ax2.boxplot(
            [samples[t]["tip"] for t in tasks],
            positions=pos,
            widths=0.5,
            showfliers=True,
            flierprops={"markersize": 2},
            medianprops={"color": "black"},
        )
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
