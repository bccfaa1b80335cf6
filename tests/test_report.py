"""The evaluation report (harness.report) on small synthetic episodes, and EpisodeRecord save/load."""

from __future__ import annotations

import json
from dataclasses import fields

import numpy as np
import pytest

from continuum_bench.envs import bezier
from continuum_bench.harness import figures, metrics, report
from continuum_bench.harness.records import EpisodeRecord, Snapshot

T = 40
DT = 0.05
N_BACKBONE = 12
IMG = 64


def _reference_cp(rng) -> np.ndarray:
    """(2, 7, 2) control points inside a 64x64 image, base at the bottom, curving upward."""
    cps = []
    for _ in range(2):
        base = np.array([32.0, 58.0])
        steps = np.stack([rng.uniform(-3, 3, 6), -rng.uniform(6, 8, 6)], axis=1)
        cps.append(base + np.concatenate([[[0.0, 0.0]], np.cumsum(steps, axis=0)]))
    cp = np.stack(cps)
    assert (cp >= 2).all() and (cp <= IMG - 3).all()
    return cp


def _make_record(
    task: str,
    name: str,
    rng,
    err0_px: float,
    err_final_px: float,
    tip_final_m: float,
    obstacle: bool = False,
    contact: bool = False,
) -> EpisodeRecord:
    t = DT * np.arange(1, T + 1)
    ref_cp = _reference_cp(rng)
    decay = err_final_px + (err0_px - err_final_px) * np.exp(-t / 0.4)  # (T,)
    noise = rng.normal(size=(T, 2, 7, 2))
    noise[:, :, 0] = 0.0  # p0 is fixed
    noise /= np.linalg.norm(noise, axis=-1, keepdims=True).max(axis=(-1, -2), keepdims=True).clip(1e-9)
    act_cp = ref_cp[None] + decay[:, None, None, None] * noise  # max point error per view == decay
    shape = np.stack([bezier.shape_vector(list(c)) for c in act_cp])
    shape_ref = np.repeat(bezier.shape_vector(list(ref_cp))[None], T, axis=0)

    s = np.linspace(0, 1, N_BACKBONE)
    backbone_ref = np.stack([0.02 * s, 0.01 * s**2, 0.3 * s], axis=1)  # (N, 3) m
    tip_ref = np.repeat(backbone_ref[-1][None], T, axis=0)
    if task == "tracking":
        tip_ref = tip_ref + 0.01 * np.stack([np.cos(2 * t), np.sin(2 * t), 0 * t], axis=1)
    tip_scale = tip_final_m + 0.01 * np.exp(-t / 0.4)
    dirs = rng.normal(size=(T, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    tip = tip_ref + tip_scale[:, None] * dirs
    tip_true = tip + rng.normal(scale=2e-4, size=(T, 3))
    backbone = backbone_ref[None] + rng.normal(scale=1e-3, size=(T, N_BACKBONE, 3))
    backbone[:, -1] = tip_true

    if obstacle:
        clearance = 0.02 - 0.03 * np.exp(-(((t - 1.0) / 0.3) ** 2))
        image_dist = np.stack([20 - 15 * np.exp(-(((t - 1.0) / 0.3) ** 2))] * 2, axis=1) + rng.uniform(0, 1, (T, 2))
        contact_arr = (clearance <= 0) if contact else np.zeros(T, bool)
        avoid = clearance < 0.012
        obs_px = np.array([[40.0, 30.0], [24.0, 28.0]])
    else:
        clearance = np.full(T, np.nan)
        image_dist = np.full((T, 2), np.nan)
        contact_arr = np.zeros(T, bool)
        avoid = np.zeros(T, bool)
        obs_px = np.full((2, 2), np.nan)

    snaps = []
    for k in (0, T // 3, 2 * T // 3, T - 1):
        snaps.append(
            Snapshot(
                t_s=float(t[k]),
                images=np.zeros((2, IMG, IMG, 3), np.uint8),
                control_points=act_cp[k].copy(),
                reference_points=ref_cp.copy(),
                obstacle_px=obs_px.copy(),
            )
        )
    return EpisodeRecord(
        task=task,
        name=name,
        controller="synthetic",
        seed=7,
        dt_s=DT,
        t_s=t,
        shape=shape,
        shape_ref=shape_ref,
        tip=tip,
        tip_true=tip_true,
        tip_ref=tip_ref,
        u=rng.uniform(-1, 1, (T, 6)),
        backbone=backbone,
        backbone_ref=backbone_ref,
        contact=contact_arr,
        min_clearance_m=clearance,
        image_dist_px=image_dist,
        avoid_active=avoid,
        wall_s=1.25,
        snapshots=snaps,
    )


@pytest.fixture(scope="module")
def records() -> list[EpisodeRecord]:
    rng = np.random.default_rng(1234)
    return [
        _make_record("regulation", "regulation_00", rng, err0_px=8.0, err_final_px=0.5, tip_final_m=5e-4),
        _make_record("tracking", "tracking_circle", rng, err0_px=6.0, err_final_px=1.0, tip_final_m=1e-3),
        _make_record(
            "obstacle", "obstacle_00", rng, err0_px=8.0, err_final_px=0.8, tip_final_m=5e-4, obstacle=True, contact=True
        ),
    ]


def _results(records, episodes):
    return {
        "schema_version": 1,
        "controller": "synthetic",
        "seed": 7,
        "config": {"dt_s": DT, "episodes": len(records), "noise": None},
        "selfmodel": {"train": {"shape_rmse_px": 0.4}, "val": {"shape_rmse_px": 0.6}},
        "episodes": episodes,
        "summary": {"passed": sum(m["success"] for m in episodes), "total": len(episodes)},
    }


def test_synthetic_metrics_are_as_designed(records):
    ms = [metrics.episode_metrics(r) for r in records]
    assert ms[0]["success"] is True
    assert ms[1]["success"] is False and not ms[1]["bars"]["max_shape_px"]
    assert ms[2]["contact"] and ms[2]["success"] is False and not ms[2]["bars"]["no_contact"]
    assert ms[2]["min_clearance_m"] < 0 and ms[0]["min_clearance_m"] is None


def test_write_report(tmp_path, records):
    episodes = [metrics.episode_metrics(r) for r in records]
    results = json.loads(json.dumps(_results(records, episodes)))  # as read back from metrics.json
    paths = report.write_report(tmp_path, results, records)

    md_path = tmp_path / "report.md"
    assert md_path in paths and md_path.is_file()
    for p in paths:
        assert p.is_file(), p
        if p.suffix == ".png":
            assert p.parent == tmp_path / "figures"
            assert p.stat().st_size > 1000
            assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    names = {p.name for p in paths}
    for r in records:
        for kind in ("views", "errors", "tip"):
            assert f"{r.name}_{kind}.png" in names
    assert "error_distributions.png" in names

    md = md_path.read_text(encoding="utf-8")
    assert md.startswith("# Evaluation: synthetic")
    assert "## Bars" in md
    rows = {
        line.split("|")[2].strip(): line for line in md.splitlines() if line.startswith("| ") and line.count("|") > 10
    }
    for r, m in zip(records, episodes):
        assert r.name in md
        assert r.name in rows
        cells = [c.strip() for c in rows[r.name].strip("|").split("|")]
        assert cells[9] == ("✓" if m["success"] else "✗")
        assert f"figures/{r.name}_views.png" in md
    assert "✓" in md and "✗" in md
    # No obstacle: clearance and drift are not applicable.
    reg_cells = [c.strip() for c in rows["regulation_00"].strip("|").split("|")]
    assert reg_cells[7] == "–" and reg_cells[8] == "–"
    assert "1 / 1 passed" in md  # regulation
    assert "shape_rmse_px" in md and "| dt_s |" in md


def test_write_report_without_optional_sections(tmp_path, records):
    episodes = [metrics.episode_metrics(r) for r in records[:1]]
    results = {"schema_version": 1, "controller": "c", "seed": 0, "episodes": episodes, "selfmodel": None}
    paths = report.write_report(tmp_path / "out", results, records[:1])
    assert all(p.is_file() for p in paths)
    md = (tmp_path / "out" / "report.md").read_text(encoding="utf-8")
    assert "## Config" not in md and "## Self-model" not in md


def test_error_samples_regulation_uses_settled_part(records):
    s = figures.error_samples(records)
    assert list(s) == ["regulation", "tracking", "obstacle"]
    assert s["regulation"]["shape"].shape == (int(np.ceil(0.2 * T)), 2)
    assert s["tracking"]["shape"].shape == (T, 2) and s["tracking"]["tip"].shape == (T,)


def test_record_save_load_roundtrip(tmp_path, records):
    rec = records[2]
    path = rec.save(tmp_path / "obstacle_00.npz")
    assert path.is_file()
    back = EpisodeRecord.load(path)
    for f in fields(EpisodeRecord):
        if f.name == "snapshots":
            continue
        a, b = getattr(rec, f.name), getattr(back, f.name)
        if isinstance(a, np.ndarray):
            assert a.dtype == b.dtype and a.shape == b.shape, f.name
            np.testing.assert_array_equal(a, b, err_msg=f.name)
        else:
            assert type(b) is type(a) and a == b, f.name
    assert back.task == "obstacle" and back.name == "obstacle_00" and back.controller == "synthetic"
    assert isinstance(back.name, str)
    assert len(back.snapshots) == len(rec.snapshots)
    for s0, s1 in zip(rec.snapshots, back.snapshots):
        assert isinstance(s1.t_s, float) and s1.t_s == s0.t_s
        for k in ("images", "control_points", "reference_points", "obstacle_px"):
            np.testing.assert_array_equal(getattr(s0, k), getattr(s1, k))
    assert json.dumps(metrics.episode_metrics(back)) == json.dumps(metrics.episode_metrics(rec))


def test_hold_and_probe_periods_survive_save_load_and_are_shaded(tmp_path, records):
    from dataclasses import replace

    from continuum_bench.harness.figures import plot_errors

    n = len(records[0].t_s)
    hold = np.zeros(n, bool)
    hold[n // 2 :] = True
    probe = np.zeros(n, bool)
    probe[n // 4 : n // 3] = True
    rec = replace(records[0], hold_active=hold, probe_active=probe)
    back = EpisodeRecord.load(rec.save(tmp_path / "regulation_00.npz"))
    np.testing.assert_array_equal(back.hold_active, hold)
    np.testing.assert_array_equal(back.probe_active, probe)
    assert EpisodeRecord.load(records[0].save(tmp_path / "old.npz")).hold_active is None  # not recorded
    for r in (rec, records[0]):
        assert plot_errors(r, tmp_path / f"{r.name}_{r.hold_active is None}.png").stat().st_size > 0


@pytest.mark.parametrize(
    "k, n, low, high",
    [
        (10, 10, 0.7225, 1.0),
        (0, 10, 0.0, 0.2775),
        (5, 10, 0.2366, 0.7634),
        (9, 10, 0.5958, 0.9821),
        (81, 263, 0.2553, 0.3662),  # Newcombe (1998), Stat. Med. 17:857, Table I example
    ],
)
def test_wilson_interval_matches_published_values(k, n, low, high):
    from continuum_bench.harness.stats import success_rate, wilson_interval

    lo, hi = wilson_interval(k, n)
    assert lo == pytest.approx(low, abs=1e-4) and hi == pytest.approx(high, abs=1e-4)
    assert success_rate(k, n).as_dict()["rate"] == k / n


def test_wilson_interval_refuses_impossible_counts():
    from continuum_bench.harness.stats import wilson_interval

    with pytest.raises(ValueError, match="cannot exceed"):
        wilson_interval(3, 2)
    with pytest.raises(ValueError, match="integer"):
        wilson_interval(-1, 2)
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_chatter_counts_the_longest_run_of_sign_reversals():
    u = np.zeros((12, 2))
    u[1:7, 0] = [0.1, 0.0, 0.1, 0.0, 0.1, 0.0]  # Δu: +,-,+,-,+,- on axis 0 -> 5 reversals in a row
    u[8:, 1] = np.linspace(0.1, 0.4, 4)  # a steady ramp is no chatter
    assert metrics.chatter_periods(u) == 5
    assert metrics.chatter_periods(u * 1e-4) == 5  # by default every nonzero change counts, however small
    assert metrics.chatter_periods(u * 0.01, du_min=0.01) == 0  # at or below a threshold given: none
    assert metrics.chatter_periods(u[:2]) == 0


def test_a_self_motion_episode_that_chatters_fails_its_bars():
    from dataclasses import replace

    rng = np.random.default_rng(5)
    rec = _make_record("self_motion", "self_motion_00", rng, 1.0, 1.0, 5e-4, obstacle=True)
    still = replace(rec, tip_true=np.repeat(rec.tip_true[:1], len(rec.t_s), axis=0), u=np.zeros_like(rec.u))
    assert metrics.episode_metrics(still)["success"]  # tip held, no contact, no chatter
    u = np.zeros_like(rec.u)
    u[10:15, 2] = [0.05, 0.0, 0.05, 0.0, 0.05]  # Δu +, -, +, -, +, then held: 4 reversals, at the bar
    u[15:, 2] = 0.05
    m = metrics.episode_metrics(replace(still, u=u))
    assert m["chatter_periods"] == 4 and m["success"]
    u[15:, 2] = 0.0  # one more reversal: 5 in a row
    m = metrics.episode_metrics(replace(still, u=u))
    assert m["chatter_periods"] == 5 and not m["success"] and m["bars"]["chatter_periods"] is False
    assert m["chatter_du_min"] == metrics.CHATTER_DU_MIN
    assert m["chatter_guard_periods"] is None  # a record without the guard's periods


def test_the_chatter_guards_periods_survive_save_load_and_are_reported(tmp_path):
    from dataclasses import replace

    rng = np.random.default_rng(6)
    rec = _make_record("self_motion", "self_motion_00", rng, 1.0, 1.0, 5e-4, obstacle=True)
    guard = np.zeros(len(rec.t_s), bool)
    guard[[7, 19]] = True
    loaded = EpisodeRecord.load(replace(rec, guard_active=guard).save(tmp_path / "ep.npz"))
    m = metrics.episode_metrics(loaded)
    assert m["chatter_guard_periods"] == 2
    assert f"| {m['chatter_periods']} (guard held 2) |" in "\n".join(report._summary_table([m]))


def test_planned_curves_survive_save_load_and_are_drawn(tmp_path, records):
    from dataclasses import replace

    rec = records[2]
    snap = rec.snapshots[0]
    plan = np.repeat(snap.control_points[None], 3, axis=0) + np.arange(3)[:, None, None, None]  # (H, 2, 7, 2)
    rec = replace(rec, snapshots=[replace(snap, planned_points=plan), *rec.snapshots[1:]])
    back = EpisodeRecord.load(rec.save(tmp_path / "planned.npz"))
    np.testing.assert_array_equal(back.snapshots[0].planned_points, plan)
    assert all(s.planned_points is None for s in back.snapshots[1:])
    assert figures.plot_views(back, tmp_path / "views.png").stat().st_size > 0


def _task_summary(episodes: int, passed: int, contacts: int = 0, chatter: int = 0) -> dict:
    return {"episodes": episodes, "passed": passed, "contacts": contacts, "worst_chatter_periods": chatter}


@pytest.mark.parametrize(
    ("obstacle", "self_motion", "tracking", "met", "failed"),
    [
        ((10, 9), (10, 9, 0, 4), (2, 2), True, set()),  # 9 of 10 is enough; chatter 4 is allowed
        ((10, 8), (10, 10), (2, 2), False, {"obstacle"}),  # 8 of 10 is not
        ((10, 10, 1), (10, 10), (2, 2), False, {"obstacle"}),  # one contact fails the seed
        ((10, 10), (10, 9, 0, 5), (2, 2), False, {"self_motion"}),  # a run of 5 reversals fails it
        ((10, 10), (10, 10), (2, 1), False, {"tracking"}),  # tracking needs every episode
        ((20, 18), (3, 3), (2, 2), True, set()),  # 90 % of 20 is 18; of 3, all 3
        ((20, 17), (3, 2), (2, 2), False, {"obstacle", "self_motion"}),
    ],
)
def test_a_run_is_judged_by_the_share_of_its_episodes_within_the_bars(obstacle, self_motion, tracking, met, failed):
    summary = {"obstacle": _task_summary(*obstacle), "self_motion": _task_summary(*self_motion)}
    summary["tracking"] = _task_summary(*tracking)
    v = metrics.judge_run(summary)
    assert v["met"] is met
    assert {t for t, r in v["tasks"].items() if not r["met"]} == failed
    assert set(v["tasks"]) == {"obstacle", "self_motion", "tracking"}  # regulation absent: not judged
    text = metrics.run_bars_text(v)
    assert text == "met" if met else all(t in text for t in failed)


def test_a_run_without_episodes_does_not_meet_the_bars():
    assert metrics.judge_run({})["met"] is False
    assert metrics.judge_run({"obstacle": _task_summary(0, 0)})["met"] is False
