"""Tables and figures of `continuum-bench validate physics` (harness/validate_physics.py)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from continuum_bench.checkpoint import write_json


def format_physics_validation(res: dict) -> str:
    """Plain-text tables of every check."""
    bars = res["bars"]
    lines = [f"Cosserat reference vs closed forms (tip error, % of length; bar <= {bars['closed_form_pct']} %)"]
    if res.get("chain"):  # a chain option other than the benchmark's robot (RobotParams fields)
        options = ", ".join(f"{k}={v}" for k, v in res["chain"].items())
        lines.insert(0, f"chain: {options} (not the benchmark's; the load cases are drawn on the benchmark's robot)")
    lines += [f"  {r['case']:42s} {r['error_pct']:.2e} %" for r in res["closed_forms"]]
    lines.append(
        f"first bending frequency, MuJoCo vs Euler-Bernoulli (default links; bar within {bars['frequency_pct']} %)"
    )
    for r in res["frequency"]:
        lines.append(
            f"  {r['rod']:6s} armature {r['armature_kgm2']:.0e} kg m^2: {r['mujoco_hz']:.3f} Hz vs "
            f"{r['euler_bernoulli_hz']:.3f} Hz ({r['error_pct']:+.2f} %)"
        )
    lines.append("default robot vs Cosserat reference, % of length (tip mean / max, backbone mean / max)")
    for routing, s in res["robot"]["summary"].items():
        lines.append(
            f"  routing {routing:10s} {s['cases']:3d} cases: tip {s['tip_mean_pct']:.2f} / {s['tip_max_pct']:.2f}, "
            f"backbone {s['backbone_mean_pct']:.2f} / {s['backbone_max_pct']:.2f}"
        )
    for name, s in res["robot"]["per_family"].items():
        lines.append(
            f"  disks, {name:11s} {s['cases']:3d} cases: tip {s['tip_mean_pct']:.2f} / {s['tip_max_pct']:.2f}, "
            f"backbone {s['backbone_mean_pct']:.2f} / {s['backbone_max_pct']:.2f}"
        )
    lines.append(
        f"  bars (routing disks): tip mean <= {bars['robot_tip_mean_pct']} %, max <= {bars['robot_tip_max_pct']} %, "
        f"backbone mean <= {bars['robot_backbone_mean_pct']} %: "
        f"{'met' if res['robot']['meets_bars'] else 'NOT met'}"
    )
    lines.append(
        "plain rods vs Cosserat reference, % of length (gravity + mid and tip wrenches; "
        f"bar tip mean <= {bars['rod_tip_mean_pct']} %)"
    )
    for name, s in res["rod"].items():
        lines.append(
            f"  {name:6s} {s['cases']:3d} cases: tip {s['tip_mean_pct']:.3f} / {s['tip_max_pct']:.3f}, "
            f"backbone {s['backbone_mean_pct']:.3f} / {s['backbone_max_pct']:.3f}"
        )
    lines.append("convergence over links per segment (first cases; tip mean / max %; physics real-time factor)")
    for r in res["convergence"]:
        robot = r["robot"]
        text = f"robot {robot['tip_mean_pct']:.2f} / {robot['tip_max_pct']:.2f}" if robot else "robot -"
        if r["robot_not_at_rest"]:
            text += f" ({r['robot_not_at_rest']} not at rest)"
        if "rod" in r:
            rod = r["rod"]
            text += f", rod {rod['tip_mean_pct']:.3f} / {rod['tip_max_pct']:.3f}" if rod else ", rod -"
            if r["rod_not_at_rest"]:
                text += f" ({r['rod_not_at_rest']} not at rest)"
        lines.append(
            f"  {r['links_per_segment']:3d} links, dt {1e3 * r['timestep_s']:.3g} ms: {text}, "
            f"{r['physics_real_time_factor']:.2g}x real time"
        )
    lines.append(f"({res['seconds']:.0f} s)")
    return "\n".join(lines)


def write_physics_validation(res: dict, out_dir: str | Path) -> Path:
    """results.json and three figures in out_dir: shapes.png, error_along_arc.png, convergence.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "results.json", res)
    shapes = res["robot"]["shapes"]
    fig, axes = plt.subplots(2, max(1, len(shapes)), figsize=(2.2 * max(1, len(shapes)), 5.2), squeeze=False)
    for k, shape in enumerate(shapes):
        sim = np.asarray(shape["mujoco_m"]) * 1e3
        axes[0, k].set_title(res["robot"]["families"][k], fontsize=7)
        for row, (a, name) in enumerate(((0, "x"), (1, "y"))):
            ax = axes[row, k]
            for routing, style in (("disks", "k-"), ("continuous", "c--")):
                ref = np.asarray(shape[routing]) * 1e3
                ax.plot(ref[:, a], ref[:, 2], style, lw=1.2, label=f"Cosserat, {routing}")
            ax.plot(sim[:, a], sim[:, 2], "r.", ms=3, label="MuJoCo")
            ax.set_aspect("equal")
            ax.tick_params(labelsize=6)
            ax.set_xlabel(f"{name} (mm)", fontsize=7)
            if k == 0:
                ax.set_ylabel("z (mm)", fontsize=7)
    axes[0, 0].legend(fontsize=6)
    fig.suptitle("default robot under cable tensions (family above each case): MuJoCo vs Cosserat rod", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "shapes.png", dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(5, 3.4))
    s_mm = np.asarray(res["robot"]["arc_length_m"]) * 1e3
    for routing, style in (("disks", "k-"), ("continuous", "c--")):
        ax.plot(s_mm, res["robot"]["error_along_arc_pct"][routing], style, label=f"reference routing {routing}")
    ax.set_xlabel("arc length (mm)")
    ax.set_ylabel("mean error (% of length)")
    ax.set_title(f"default robot, {res['robot']['summary']['disks']['cases']} cases", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "error_along_arc.png", dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(5, 3.4))
    n = [r["links_per_segment"] for r in res["convergence"]]
    robot = [(r["links_per_segment"], r["robot"]["tip_mean_pct"]) for r in res["convergence"] if r["robot"]]
    rod = [(r["links_per_segment"], r["rod"]["tip_mean_pct"]) for r in res["convergence"] if r.get("rod")]
    if robot:
        ax.loglog(*zip(*robot), "ko-", label="robot tip (mean)")
    if rod:
        ax.loglog(*zip(*rod), "bs-", label="plain rods tip (mean)")
    ax.axhline(1.0, color="gray", ls=":", lw=1)
    ax.set_xlabel("links per segment")
    ax.set_ylabel("tip error (% of length)")
    ax.set_xticks(n, [str(v) for v in n])
    ax.xaxis.set_minor_formatter(plt.NullFormatter())
    ax2 = ax.twinx()
    ax2.loglog(n, [r["physics_real_time_factor"] for r in res["convergence"]], "r^--", label="physics real-time factor")
    ax2.set_ylabel("real-time factor (physics only)", color="r")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "convergence.png", dpi=110)
    plt.close(fig)
    return out


def dumps(res: dict) -> str:
    """The results as JSON without the shape point lists."""
    robot = {k: v for k, v in res["robot"].items() if k != "shapes"}
    return json.dumps({**res, "robot": robot}, indent=2)
