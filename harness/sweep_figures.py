"""The sweep report's figures (matplotlib, Agg): error boxes, robustness curves, paired-difference forest plot."""

from __future__ import annotations

import math
import textwrap
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from continuum_bench.harness.conditions import FAMILIES  # noqa: E402
from continuum_bench.harness.sweep_table import PRIMARY_ERROR  # noqa: E402

COLOURS = plt.rcParams["axes.prop_cycle"].by_key()["color"]


def _finite(xs) -> list[float]:
    return [float(x) for x in xs if x is not None and math.isfinite(float(x))]


def plot_boxes(rows: list[dict], spec, fig_dir: Path) -> list[Path]:
    """figures/box_TASK.png per task: the primary error per controller, one violin and box per condition."""
    out = []
    for task in spec.tasks:
        trows = [r for r in rows if r["task"] == task]
        if not trows:
            continue
        conds = [c for c in spec.conditions if any(r["condition"] == c for r in trows)]
        ctls = [c for c in spec.controllers if any(r["controller"] == c for r in trows)]
        width = 0.8 / max(len(conds), 1)
        fig, ax = plt.subplots(figsize=(max(5.0, 1.6 * len(ctls) * max(1, len(conds)) ** 0.5), 4.0))
        for j, cond in enumerate(conds):
            pos, data = [], []
            for i, ctl in enumerate(ctls):
                vals = _finite(r["error"] for r in trows if r["controller"] == ctl and r["condition"] == cond)
                if vals:
                    pos.append(i - 0.4 + width * (j + 0.5))
                    data.append(vals)
            if not data:
                continue
            colour = COLOURS[j % len(COLOURS)]
            if all(len(d) > 1 for d in data):
                parts = ax.violinplot(data, positions=pos, widths=0.9 * width, showextrema=False)
                for body in parts["bodies"]:
                    body.set_facecolor(colour)
                    body.set_alpha(0.25)
            ax.boxplot(data, positions=pos, widths=0.45 * width, showfliers=True, patch_artist=False)
            ax.plot([], [], color=colour, lw=6, alpha=0.4, label=cond)
        ax.set_xticks(range(len(ctls)), ctls)
        col, unit = PRIMARY_ERROR[task]
        ax.set_ylabel(f"{col} ({unit})")
        ax.set_title(f"{task}: {col} per controller")
        if len(conds) > 1:
            ax.legend(fontsize=8, title="condition")
        ax.grid(axis="y", alpha=0.3)
        fig.tight_layout()
        path = fig_dir / f"box_{task}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        out.append(path)
    return out


def plot_robustness(family: str, by_task: dict, fig_dir: Path) -> Path:
    """figures/robustness_FAMILY.png: success rate (Wilson interval) and median error against the level."""
    tasks = list(by_task)
    fig, axes = plt.subplots(2, len(tasks), figsize=(4.2 * len(tasks), 6.0), squeeze=False)
    f = FAMILIES[family]
    for k, task in enumerate(tasks):
        for i, (ctl, pts) in enumerate(by_task[task].items()):
            x = np.array([p[0] for p in pts])
            rate = np.array([p[1]["rate"] if p[1]["rate"] is not None else np.nan for p in pts])
            lo = np.array([p[1]["ci95_low"] for p in pts])
            hi = np.array([p[1]["ci95_high"] for p in pts])
            err = np.array([np.nan if p[2] is None else p[2] for p in pts])
            c = COLOURS[i % len(COLOURS)]
            x = x + 0.01 * (i - 0.5 * (len(by_task[task]) - 1)) * (np.ptp(x) or 1.0)  # keep the bars apart
            axes[0, k].errorbar(
                x, 100 * rate, yerr=[100 * (rate - lo), 100 * (hi - rate)], marker="o", capsize=3, color=c, label=ctl
            )
            axes[1, k].plot(x, err, marker="o", color=c, label=ctl)
        if all(ln.get_ydata().size and np.nanmin(ln.get_ydata()) > 0 for ln in axes[1, k].get_lines()):
            axes[1, k].set_yscale("log")  # errors span decades when a controller breaks
        axes[0, k].axvline(f.nominal, color="0.6", ls=":", lw=1)
        axes[1, k].axvline(f.nominal, color="0.6", ls=":", lw=1)
        axes[0, k].set_ylim(-5, 105)
        axes[0, k].set_title(task)
        axes[0, k].set_ylabel("success (%), 95 % Wilson")
        axes[1, k].set_ylabel(f"median {PRIMARY_ERROR[task][0]} ({PRIMARY_ERROR[task][1]})")
        axes[1, k].set_xlabel(f"{family} ({f.unit}); dotted: nominal")
        axes[0, k].legend(fontsize=8)
        for ax in axes[:, k]:
            ax.grid(alpha=0.3)
    fig.suptitle(textwrap.fill(f"robustness to {family}: {f.meaning}", width=int(11 * 4.2 * len(tasks))), fontsize=9)
    fig.tight_layout()
    path = fig_dir / f"robustness_{family}.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_forest(diffs: list[dict], path: Path) -> Path:
    """A forest plot: each paired difference (a − b) with its 95 % bootstrap interval, error and success."""
    n = len(diffs)
    fig, axes = plt.subplots(1, 2, figsize=(10.0, 1.2 + 0.35 * n), sharey=True)
    y = np.arange(n)[::-1]
    labels = [f"{d['task']} · {d['condition']} · {d['a']} − {d['b']}" for d in diffs]
    for ax, key, scale, xlabel in (
        (axes[0], "error_difference", 1.0, "primary error difference (px; self-motion mm)"),
        (axes[1], "success_difference", 100.0, "success difference (percentage points)"),
    ):
        m = np.array([scale * d[key]["mean"] for d in diffs])
        lo = np.array([scale * d[key]["ci_low"] for d in diffs])
        hi = np.array([scale * d[key]["ci_high"] for d in diffs])
        ax.errorbar(m, y, xerr=[m - lo, hi - m], fmt="o", capsize=3, color="k")
        ax.axvline(0.0, color="r", lw=1)
        ax.set_xlabel(xlabel)
        ax.grid(axis="x", alpha=0.3)
    axes[0].set_yticks(y, labels, fontsize=8)
    fig.suptitle("paired differences on shared instances (95 % paired bootstrap)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
