"""Episode metrics (DESIGN.md §5) and the benchmark's bars.

- Shape error of a view at one instant: the largest Euclidean distance between corresponding
  control points p1..p6 of actual and reference (the paper's "maximum shape error"), px; the mean
  over p1..p6 is reported too.
- Tip error: Euclidean distance between the tracker's tip and the reference, m (and, final, in %
  of the robot length 0.30 m).
- 3D backbone error: mean distance between actual and reference backbone points at equal arc
  length (the backbone has fixed length and the same discretization), mm.
- Obstacle: any robot-obstacle contact, smallest 3D clearance, smallest image distance per view.
- Self-motion: tip drift, the largest distance of the true tip from where it was at the first
  step of the episode (the obstacle starts moving with the episode).
- Chatter (every task): `chatter_periods`, the longest run of consecutive control periods in which
  the command change Δu_k = u_k − u_(k−1) reverses its sign on some axis: every nonzero change
  counts, however small (`CHATTER_DU_MIN` = 0; a zero change, a held input, is no reversal).
  metrics.json records the threshold; `chatter_periods(u, du_min)` counts with another one
  (docs/decisions.md §10i: how the count depends on it). `chatter_guard_periods`: the periods in
  which node_mpc's chatter guard (control/null_space.py) held an input that would have reversed
  again (0 for a controller without one; None for a record that does not carry it), so that a run
  the guard cut is visible.
Regulation is read at the end of the episode, tracking over the whole run.

An episode succeeds when it meets every bar of its task (`BARS`): regulation and obstacle, final
shape error ≤ 2 px in both views and final tip error ≤ 1.5 mm; tracking, shape error ≤ 2.5 px in
both views at every step, mean tip error ≤ 2 mm and max ≤ 4 mm; self-motion, tip drift ≤ 3 mm and
no chattering (`chatter_periods` ≤ 4).
Obstacle and self-motion also need "no contact", which fails where contact is unknown (real robot).
How the bars relate to the paper's reported numbers: docs/decisions.md §18.

A run (one seed's `eval --tasks all`) meets the benchmark's bars (`RUN_BARS`, `judge_run`) when,
per task, at least `min_within_share` of its episodes succeed (rounded up: 9 of 10), at most
`max_contacts` of them have a contact, and none chatters longer than `max_chatter_periods`:
every regulation and tracking episode; obstacle 9 of 10 and no contact;
self-motion 9 of 10, no contact and no chattering in any episode.
"""

from __future__ import annotations

import numpy as np

from continuum_bench.envs import bezier
from continuum_bench.harness.records import EpisodeRecord

ROBOT_LENGTH_M = 0.30
CHATTER_DU_MIN = 0.0  # command change per period at or below which a sign reversal is not counted

# The benchmark's bars (simulated robot, default non-idealities).
BARS = {
    "regulation": {"final_shape_px": 2.0, "final_tip_m": 1.5e-3},
    "tracking": {"max_shape_px": 2.5, "mean_tip_m": 2.0e-3, "max_tip_m": 4.0e-3},
    "obstacle": {"final_shape_px": 2.0, "final_tip_m": 1.5e-3},
    "self_motion": {"tip_drift_m": 3.0e-3, "chatter_periods": 4},
}

# The bars of a run (one seed, every task): per task, the least share of its episodes within `BARS`,
# the most episodes with contact, the longest chatter run allowed in any episode.
RUN_BARS = {
    "regulation": {"min_within_share": 1.0},
    "tracking": {"min_within_share": 1.0},
    "obstacle": {"min_within_share": 0.9, "max_contacts": 0},
    "self_motion": {"min_within_share": 0.9, "max_contacts": 0, "max_chatter_periods": 4},
}


def shape_error_per_view_px(shape: np.ndarray, shape_ref: np.ndarray) -> np.ndarray:
    """(..., 2) max control-point distance per view."""
    a = bezier.split_shape_vector(shape)  # (..., 2, 6, 2)
    r = bezier.split_shape_vector(shape_ref)
    return np.linalg.norm(a - r, axis=-1).max(-1)


def shape_error_mean_per_view_px(shape: np.ndarray, shape_ref: np.ndarray) -> np.ndarray:
    a = bezier.split_shape_vector(shape)
    r = bezier.split_shape_vector(shape_ref)
    return np.linalg.norm(a - r, axis=-1).mean(-1)


def backbone_error_mm(backbone: np.ndarray, backbone_ref: np.ndarray) -> np.ndarray:
    """(T,) mean point distance; backbone (T, N, 3), ref (N, 3) or (T, N, 3)."""
    return np.linalg.norm(backbone - backbone_ref, axis=-1).mean(-1) * 1e3


def chatter_periods(u: np.ndarray, du_min: float = CHATTER_DU_MIN) -> int:
    """Longest run of consecutive periods whose command change reverses sign on some axis.

    Args:
        u: (T, m) commands, one row per control period.
        du_min: changes with |Δu| <= du_min on an axis count as no change there.
    """
    du = np.diff(np.asarray(u, dtype=np.float64), axis=0)
    if len(du) < 2:
        return 0
    sign = np.where(np.abs(du) > du_min, np.sign(du), 0.0)
    flips = ((sign[1:] * sign[:-1]) < 0).any(axis=1)
    best = run = 0
    for f in flips:
        run = run + 1 if f else 0
        best = max(best, run)
    return int(best)


def episode_metrics(rec: EpisodeRecord) -> dict:
    if len(rec.t_s) == 0:
        raise ValueError(f"episode {rec.name!r} has no steps; nothing to measure")
    se = shape_error_per_view_px(rec.shape, rec.shape_ref)  # (T, 2)
    se_mean = shape_error_mean_per_view_px(rec.shape, rec.shape_ref)
    tip_err = np.linalg.norm(rec.tip - rec.tip_ref, axis=-1)
    bb = backbone_error_mm(rec.backbone, rec.backbone_ref)
    has_obstacle = bool(np.isfinite(rec.min_clearance_m).any())
    m = {
        "task": rec.task,
        "name": rec.name,
        "steps": int(len(rec.t_s)),
        "duration_s": float(rec.t_s[-1]) if len(rec.t_s) else 0.0,
        "shape_err_px": {
            "final_max": [float(x) for x in se[-1]],
            "max": [float(x) for x in se.max(0)],
            "mean": [float(x) for x in se.mean(0)],
            "final_mean": [float(x) for x in se_mean[-1]],
        },
        "tip_err_m": {
            "final": float(tip_err[-1]),
            "mean": float(tip_err.mean()),
            "max": float(tip_err.max()),
            "final_pct_length": float(100 * tip_err[-1] / ROBOT_LENGTH_M),
        },
        "backbone_err_mm": {"final_mean": float(bb[-1]), "mean": float(bb.mean())},
        "contact": bool(rec.contact.any()) if rec.has_ground_truth else None,  # None: unknown (real robot)
        "contact_steps": int(rec.contact.sum()),
        "min_clearance_m": float(np.nanmin(rec.min_clearance_m)) if has_obstacle else None,
        "min_image_dist_px": [
            float(np.nanmin(rec.image_dist_px[:, v])) if np.isfinite(rec.image_dist_px[:, v]).any() else None
            for v in range(2)
        ],
        "avoid_active_steps": int(rec.avoid_active.sum()),
        "chatter_periods": chatter_periods(rec.u),
        "chatter_du_min": CHATTER_DU_MIN,
        # periods in which node_mpc's chatter guard held an input that would have reversed again
        "chatter_guard_periods": None if rec.guard_active is None else int(rec.guard_active.sum()),
        "tip_drift_max_m": None,
        "wall_s": float(rec.wall_s),
        # wall time of the controller's predict per period (this machine, whatever else ran on it)
        "predict_ms": None
        if rec.predict_s is None or len(rec.predict_s) == 0
        else {
            "median": float(1e3 * np.median(rec.predict_s)),
            "p95": float(1e3 * np.percentile(rec.predict_s, 95)),
            "max": float(1e3 * np.max(rec.predict_s)),
        },
    }
    if rec.task == "self_motion":
        start = rec.tip_true[0]
        m["tip_drift_max_m"] = float(np.linalg.norm(rec.tip_true - start, axis=-1).max())
    m["success"], m["bars"] = _judge(rec.task, m)
    return m


def predict_ms_summary(episodes: list[dict]) -> dict | None:
    """The controller's time per period over episodes: the median of their medians, the largest of
    their 95th percentiles and the largest (ms); None where no episode recorded it."""
    t = [e["predict_ms"] for e in episodes if e.get("predict_ms")]
    if not t:
        return None
    return {
        "median": float(np.median([x["median"] for x in t])),
        "worst_p95": max(x["p95"] for x in t),
        "max": max(x["max"] for x in t),
    }


def _judge(task: str, m: dict) -> tuple[bool, dict]:
    """Whether the episode meets the benchmark's bars (`BARS`), and each check by name."""
    b = BARS[task]
    checks = {}
    if task in ("regulation", "obstacle"):
        checks["final_shape_px"] = max(m["shape_err_px"]["final_max"]) <= b["final_shape_px"]
        checks["final_tip_m"] = m["tip_err_m"]["final"] <= b["final_tip_m"]
    if task == "tracking":
        checks["max_shape_px"] = max(m["shape_err_px"]["max"]) <= b["max_shape_px"]
        checks["mean_tip_m"] = m["tip_err_m"]["mean"] <= b["mean_tip_m"]
        checks["max_tip_m"] = m["tip_err_m"]["max"] <= b["max_tip_m"]
    if task in ("obstacle", "self_motion"):
        checks["no_contact"] = m["contact"] is False
    if task == "self_motion":
        checks["tip_drift_m"] = m["tip_drift_max_m"] <= b["tip_drift_m"]
        checks["chatter_periods"] = m["chatter_periods"] <= b["chatter_periods"]
    return all(checks.values()), checks


def judge_run(summary: dict) -> dict:
    """Whether a run meets `RUN_BARS`, per task of `summary` (harness/evaluate.py's `summarize`).

    Args:
        summary: task -> {"episodes", "passed", "contacts", "worst_chatter_periods", ...}.

    Returns:
        {"met": bool (every task present met its bars), "tasks": {task: {"met": bool, "needed":
        int (episodes that must succeed), "checks": {"within": bool, "contacts": bool, "chatter":
        bool} (only the checks the task has)}}}. A task without episodes, or one `RUN_BARS` does not
        name, is left out.
    """
    tasks = {}
    for task, bars in RUN_BARS.items():
        s = summary.get(task)
        if not s or not s.get("episodes"):
            continue
        needed = int(np.ceil(bars["min_within_share"] * s["episodes"] - 1e-9))
        checks = {"within": s["passed"] >= needed}
        if "max_contacts" in bars:
            checks["contacts"] = s["contacts"] <= bars["max_contacts"]
        if "max_chatter_periods" in bars:
            checks["chatter"] = s["worst_chatter_periods"] <= bars["max_chatter_periods"]
        tasks[task] = {"met": all(checks.values()), "needed": needed, "checks": checks}
    return {"met": bool(tasks) and all(t["met"] for t in tasks.values()), "tasks": tasks}


def run_bars_text(verdict: dict) -> str:
    """One line for `judge_run`'s verdict: "met", or "NOT met (obstacle: fewer than 9 within the bars; ...)"."""
    if verdict["met"]:
        return "met"
    misses = []
    for task, t in verdict["tasks"].items():
        c = t["checks"]
        why = []
        if not c["within"]:
            why.append(f"fewer than {t['needed']} within the bars")
        if c.get("contacts") is False:
            why.append("contact")
        if c.get("chatter") is False:
            why.append(f"chatter over {RUN_BARS[task]['max_chatter_periods']} periods")
        if why:
            misses.append(f"{task}: {', '.join(why)}")
    return f"NOT met ({'; '.join(misses) or 'no task with episodes'})"


def run_bars_description() -> str:
    """`RUN_BARS` in words: "regulation: every episode within its bars; ...; obstacle: 90 % ..."."""
    parts = []
    for task, b in RUN_BARS.items():
        share = b["min_within_share"]
        text = (
            "every episode within its bars"
            if share >= 1.0
            else f"at least {100 * share:.0f} % of the episodes within their bars"
        )
        if "max_contacts" in b:
            text += ", no contact" if b["max_contacts"] == 0 else f", at most {b['max_contacts']} with contact"
        if "max_chatter_periods" in b:
            text += f", no episode chattering over {b['max_chatter_periods']} periods"
        parts.append(f"{task}: {text}")
    return "; ".join(parts)
