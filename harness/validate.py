"""`continuum-bench validate shape`: the two-view reconstruction (envs/reconstruction.py)
against the simulator's 3D backbone over many poses.

Pose families (`POSE_FAMILIES`), drawn in turn, each held `settle_steps` periods from straight:
    random     u uniform in [-1, 1]^6
    planar_ac  only the a/c pairs: a bend in one vertical plane, seen edge-on by one camera
    planar_bd  only the b/d pairs: the other plane, edge-on in the other camera
    s_shape    planar, alternate segments bent the other way (an S in one view, a line in the other)
Per pose, the shape vector is the env's observation (image mode: the encoder's fit; projected
mode: the fit to the projected true backbone, without image noise), the reconstruction is compared
with the true backbone (`backbone_errors_m`), and the fraction of ill-conditioned matches (sine of
the epipolar crossing angle < `ILL_CONDITIONED_SIN`) is recorded.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from continuum_bench.checkpoint import write_json
from continuum_bench.envs.env import TendonRobotEnv
from continuum_bench.envs.reconstruction import TwoViewGeometry, backbone_errors_m, reconstruct

ILL_CONDITIONED_SIN = 0.15  # a match whose epipolar line meets the view-2 curve at < ~9° is ill-conditioned
BARS_MM = {"mean": 2.0, "p99": 5.0}  # backbone error over all poses (issue bars: mean, 99th percentile)


def _planar(rng: np.random.Generator, pairs: slice, signs=(1.0, 1.0, 1.0)) -> np.ndarray:
    u = np.zeros(6)
    u[pairs] = rng.uniform(0.3, 1.0, 3) * np.asarray(signs) * rng.choice([-1.0, 1.0])
    return u


POSE_FAMILIES = {
    "random": lambda rng: rng.uniform(-1.0, 1.0, 6),
    "planar_ac": lambda rng: _planar(rng, slice(0, 6, 2)),
    "planar_bd": lambda rng: _planar(rng, slice(1, 6, 2)),
    "s_shape": lambda rng: _planar(rng, slice(int(rng.integers(2)), 6, 2), signs=(1.0, -1.0, 1.0)),
}


def validate_shape(
    n_poses: int = 200, seed: int = 0, obs_mode: str = "image", settle_steps: int = 40, progress: bool = True
) -> dict:
    """Reconstruct `n_poses` poses and compare with the true backbone.

    Returns:
        "summary": backbone error over all true points (mm: mean, p50, p95, p99, max), the worst
        excursion of a reconstruction from the truth (mm), ill-conditioned fraction, ms per
        reconstruction, bars met; "per_family": the same per pose family; "poses": per pose the
        family, command, mean and max error (mm), ill-conditioned fraction; "worst": the pose
        index of the largest error, with its points (for the figure).
    """
    rng = np.random.default_rng(seed)
    env = TendonRobotEnv(obs_mode=obs_mode)
    try:
        base = env.backend.base_pixels()
        cams = env.backend.camera_matrices()
        geometry = TwoViewGeometry(np.stack([cams[v] for v in env.views]), np.stack([base[v] for v in env.views]))
        families = list(POSE_FAMILIES)
        poses, errors, worst = [], [], None
        recon_s = 0.0
        for i in tqdm(range(n_poses), desc="validate shape", unit="pose", disable=not progress):
            family = families[i % len(families)]
            u = POSE_FAMILIES[family](rng)
            obs, info = env.reset(seed=seed * 100_003 + i, options={"initial_u": u, "settle_steps": settle_steps})
            truth = info["ground_truth"]["backbone_m"]
            t0 = time.perf_counter()
            rec = reconstruct(obs["shape"], geometry)
            recon_s += time.perf_counter() - t0
            cover, excursion = backbone_errors_m(rec.points_m, truth)
            errors.append(cover * 1e3)
            pose = {
                "family": family,
                "u": u.tolist(),
                "mean_mm": float(cover.mean() * 1e3),
                "max_mm": float(max(cover.max(), excursion.max()) * 1e3),
                "ill_conditioned_fraction": float((rec.sin_angle < ILL_CONDITIONED_SIN).mean()),
            }
            poses.append(pose)
            if worst is None or pose["max_mm"] > poses[worst["index"]]["max_mm"]:
                worst = {"index": i, "truth_m": truth.tolist(), "reconstructed_m": rec.points_m.tolist()}
    finally:
        env.close()

    def stats(idx: list[int]) -> dict:
        e = np.concatenate([errors[i] for i in idx])
        return {
            "poses": len(idx),
            "mean_mm": float(e.mean()),
            "p50_mm": float(np.percentile(e, 50)),
            "p95_mm": float(np.percentile(e, 95)),
            "p99_mm": float(np.percentile(e, 99)),
            "max_mm": float(e.max()),
            "worst_excursion_mm": float(max(poses[i]["max_mm"] for i in idx)),
            "ill_conditioned_fraction": float(np.mean([poses[i]["ill_conditioned_fraction"] for i in idx])),
        }

    summary = stats(list(range(n_poses)))
    summary["ms_per_reconstruction"] = 1e3 * recon_s / n_poses
    summary["bars_mm"] = BARS_MM
    summary["meets_bars"] = summary["mean_mm"] <= BARS_MM["mean"] and summary["p99_mm"] <= BARS_MM["p99"]
    per_family = {f: stats([i for i, p in enumerate(poses) if p["family"] == f]) for f in POSE_FAMILIES}
    return {
        "obs_mode": obs_mode,
        "seed": seed,
        "settle_steps": settle_steps,
        "summary": summary,
        "per_family": {f: s for f, s in per_family.items() if s["poses"]},
        "poses": poses,
        "worst": worst,
    }


def write_shape_validation(res: dict, out_dir: str | Path) -> Path:
    """results.json and shape_reconstruction.png (error histogram; the worst pose in 3D) in out_dir."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "results.json", res)
    fig = plt.figure(figsize=(11, 4.2))
    ax = fig.add_subplot(1, 3, 1)
    means = np.array([p["mean_mm"] for p in res["poses"]])
    maxes = np.array([p["max_mm"] for p in res["poses"]])
    bins = np.logspace(np.log10(max(min(means.min(), maxes.min()), 1e-2)), np.log10(maxes.max() * 1.1), 30)
    ax.hist(means, bins=bins, alpha=0.7, label="mean along the arc")
    ax.hist(maxes, bins=bins, alpha=0.5, label="max (either direction)")
    ax.axvline(BARS_MM["mean"], color="k", ls="--", lw=1, label=f"{BARS_MM['mean']} mm")
    ax.set_xscale("log")
    ax.set_xlabel("backbone error per pose (mm)")
    ax.set_ylabel("poses")
    s = res["summary"]
    ax.set_title(
        f"{s['poses']} poses, {res['obs_mode']} mode: mean {s['mean_mm']:.2f} mm, p99 {s['p99_mm']:.2f} mm", fontsize=8
    )
    ax.legend(fontsize=7)
    w = res["worst"]
    truth, rec = np.asarray(w["truth_m"]) * 1e3, np.asarray(w["reconstructed_m"]) * 1e3
    worst = res["poses"][w["index"]]
    for k, (a, b, name) in enumerate(((0, 2, "x-z (view 1)"), (1, 2, "y-z (view 2)"))):
        ax = fig.add_subplot(1, 3, 2 + k)
        ax.plot(truth[:, a], truth[:, b], "k-", lw=2, label="simulator")
        ax.plot(rec[:, a], rec[:, b], "r.-", ms=3, lw=1, label="reconstructed")
        ax.set_aspect("equal")
        ax.set_xlabel(f"{'xyz'[a]} (mm)")
        ax.set_ylabel("z (mm)")
        ax.set_title(f"worst pose ({worst['family']}, max {worst['max_mm']:.1f} mm): {name}", fontsize=8)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "shape_reconstruction.png", dpi=110)
    plt.close(fig)
    return out


def format_shape_validation(res: dict) -> str:
    """A plain-text table of the summary and the per-family numbers."""
    rows = [("all", res["summary"]), *res["per_family"].items()]
    lines = [
        f"two-view reconstruction vs the simulator's backbone ({res['obs_mode']} mode, seed {res['seed']})",
        f"{'poses':10s} {'n':>4s} {'mean':>7s} {'p50':>7s} {'p95':>7s} {'p99':>7s} {'max':>7s} "
        f"{'excursion':>9s} {'ill-cond':>8s}",
    ]
    for name, s in rows:
        lines.append(
            f"{name:10s} {s['poses']:4d} {s['mean_mm']:7.2f} {s['p50_mm']:7.2f} {s['p95_mm']:7.2f} {s['p99_mm']:7.2f} "
            f"{s['max_mm']:7.2f} {s['worst_excursion_mm']:9.2f} {100 * s['ill_conditioned_fraction']:7.1f}%"
        )
    s = res["summary"]
    lines.append(
        f"(mm; per true backbone point; 'excursion': the largest distance of a reconstructed point from the truth) "
        f"{s['ms_per_reconstruction']:.1f} ms per reconstruction; bars mean <= {BARS_MM['mean']} mm and "
        f"p99 <= {BARS_MM['p99']} mm: {'met' if s['meets_bars'] else 'NOT met'}"
    )
    return "\n".join(lines)


def dumps(res: dict) -> str:
    """The results as JSON without the per-pose point lists."""
    return json.dumps({k: v for k, v in res.items() if k != "worst"}, indent=2)
