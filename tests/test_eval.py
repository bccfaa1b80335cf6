"""End-to-end smoke run of `continuum-bench eval` with tiny budgets: every task, every artefact."""

import json
from dataclasses import replace

import numpy as np
import pytest

from continuum_bench.control.mpc import MpcConfig
from continuum_bench.envs.tasks import TASKS
from continuum_bench.harness.evaluate import EvalConfig, run_eval
from continuum_bench.harness.metrics import judge_run, run_bars_text
from continuum_bench.harness.records import EpisodeRecord
from continuum_bench.harness.stats import wilson_interval


def test_eval_smoke_all_tasks(tmp_path, tiny_tasks):
    cfg = EvalConfig(
        out_dir=str(tmp_path / "out"),
        cache_dir=str(tmp_path / "cache"),
        n_samples=60,
        node_epochs=20,
        episodes={"regulation": 1, "obstacle": 1, "self_motion": 1},
        task_config=tiny_tasks,
    )
    res = run_eval(cfg, log=lambda *_: None)
    out = tmp_path / "out"
    metrics = json.loads((out / "metrics.json").read_text())
    loaded = metrics["selfmodel"]  # what was loaded, with its own training config and data
    assert (
        loaded["node_config"]["epochs"] == cfg.node_epochs
        and len(loaded["sha256"]) == len(loaded["dataset_sha256"]) == 64
    )
    assert metrics["schema_version"] == 4 and metrics["controller"] == "node" and metrics["seed"] == 0
    tasks = [e["task"] for e in metrics["episodes"]]
    assert sorted(set(tasks)) == sorted(TASKS) and tasks.count("tracking") == 2
    for e in metrics["episodes"]:
        for key in (
            "name",
            "shape_err_px",
            "tip_err_m",
            "backbone_err_mm",
            "contact",
            "min_clearance_m",
            "tip_drift_max_m",
            "success",
            "wall_s",
        ):
            assert key in e
        assert len(e["shape_err_px"]["final_max"]) == 2
        assert (out / "videos" / f"{e['name']}.mp4").stat().st_size > 0
        assert (e["min_clearance_m"] is not None) == (e["task"] in ("obstacle", "self_motion"))
    assert (out / "report.md").read_text().count("regulation_00") >= 1
    assert (out / "figures" / "error_distributions.png").exists()
    # the second run uses the cache instead of collecting and training again
    (out / "episodes" / "stale_from_an_older_run.npz").write_bytes(b"x")
    logs = []
    run_eval(cfg, log=logs.append)
    assert any("cache hit" in line and "key" in line for line in logs)
    # the folder holds this run only, and says so
    assert not (out / "episodes" / "stale_from_an_older_run.npz").exists()
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "complete" and manifest["seed"] == 0 and manifest["versions"]["numpy"]
    foreign = tmp_path / "not_results"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("keep me")
    with pytest.raises(ValueError, match="holds no earlier continuum-bench eval run"):
        run_eval(replace(cfg, out_dir=str(foreign)), log=lambda *_: None)
    assert (foreign / "thesis.tex").read_text() == "keep me"
    # the cache key holds every training setting: other epochs are another entry, trained anew
    from continuum_bench.harness.cache import ensure_selfmodels

    logs = []
    _, path = ensure_selfmodels(replace(cfg, node_epochs=21), logs.append)
    assert any("trained" in line for line in logs) and str(path) != metrics["selfmodel"]["checkpoint"]
    assert res["summary"]["regulation"]["episodes"] == 1
    # a model trained on another version of the cached dataset file is trained again
    from continuum_bench.harness.cache import dataset_path
    from continuum_bench.selfmodel import dataset

    data = dataset.load(dataset_path(cfg))
    dataset.save(replace(data, shape_t0=data.shape_t0 + 0.5), dataset_path(cfg))
    logs = []
    _, again = ensure_selfmodels(cfg, logs.append)
    assert str(again) == metrics["selfmodel"]["checkpoint"]  # same key (same inputs by name) ...
    assert any("another version of" in line for line in logs) and any("trained" in line for line in logs)


def test_eval_smoke_node_mpc_reports_rates(tmp_path, tiny_tasks):
    cfg = EvalConfig(
        controller="node_mpc",
        out_dir=str(tmp_path / "out"),
        cache_dir=str(tmp_path / "cache"),
        n_samples=60,
        node_epochs=20,
        tasks=("obstacle", "self_motion"),
        episodes={"obstacle": 1, "self_motion": 1},
        task_config=tiny_tasks,
        video=False,
    )
    res = run_eval(cfg, log=lambda *_: None)
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["controller"] == "node_mpc"
    for task in ("obstacle", "self_motion"):
        eps = [e for e in metrics["episodes"] if e["task"] == task]
        summary = metrics["summary"][task]
        rate = summary["success_rate"]
        passed = sum(e["success"] for e in eps)
        # the rate, its interval, the contacts and the clearance are those of the episodes
        assert (rate["successes"], rate["trials"]) == (passed, len(eps)) == (summary["passed"], 1)
        assert (rate["ci95_low"], rate["ci95_high"]) == pytest.approx(wilson_interval(passed, len(eps)))
        assert summary["contacts"] == sum(e["contact"] for e in eps)
        assert summary["min_clearance_mm"] == pytest.approx(1e3 * min(e["min_clearance_m"] for e in eps))
        assert res["summary"][task] == summary
    assert all(isinstance(e["chatter_periods"], int) for e in metrics["episodes"])
    assert all(isinstance(e["chatter_guard_periods"], int) for e in metrics["episodes"])
    # the controller's time per period is recorded for every episode and summarized (not judged here)
    for e in metrics["episodes"]:
        t = e["predict_ms"]
        assert 0 < t["median"] <= t["p95"] <= t["max"]
    assert "controller time per control period" in (tmp_path / "out" / "report.md").read_text()
    # every command node_mpc sent respects the rate limit and the bounds
    for name in ("obstacle_00", "self_motion_00"):
        u = np.load(tmp_path / "out" / "episodes" / f"{name}.npz")["u"]
        assert (
            np.abs(u).max() <= 1.0 and np.abs(np.diff(u, axis=0)).max() <= MpcConfig().max_du_per_step + 1e-6
        )  # float32 actions
        # where it planned, some snapshot carries the planned horizon, which the views figure draws
        d = np.load(tmp_path / "out" / "episodes" / f"{name}.npz")
        planned = any(f"snap{i}_planned_points" in d for i in range(int(d["n_snapshots"])))
        assert planned == bool(d["avoid_active"].any())
        assert (tmp_path / "out" / "figures" / f"{name}_views.png").is_file()
        # the 3D margins it kept (the clearance figure draws them): where it planned in 3D
        back = EpisodeRecord.load(tmp_path / "out" / "episodes" / f"{name}.npz")
        assert back.margin_m.shape == (len(back.t_s), 2) and back.predict_s.shape == (len(back.t_s),)
        margin = d["margin_m"]
        kept = np.isfinite(margin).all(axis=1)
        assert kept.any() or not d["avoid_active"].any()  # NaN only where it planned in the image (a stale view)
        c = MpcConfig()
        assert set(np.round(1e3 * margin[kept, 1], 9)) <= {c.static_hard_mm, c.hard_margin_mm}
        assert (margin[kept, 0] > margin[kept, 1]).all()
    assert np.load(tmp_path / "out" / "episodes" / "obstacle_00.npz")["avoid_active"].any()
    # self-motion starts on its reference: held from its first period until the obstacle is seen moving
    assert np.load(tmp_path / "out" / "episodes" / "self_motion_00.npz")["hold_active"][0]
    report = (tmp_path / "out" / "report.md").read_text()
    assert "Wilson interval" in report
    # every certified instance's witness is reported beside the controller's numbers
    for e in metrics["episodes"]:
        assert e["witness"]["within_bars"] is True and e["instance"]["draws"] >= 1
        assert f"{e['name']} (witness)" in report
    for task in ("obstacle", "self_motion"):
        assert res["summary"][task]["witness"]["within_bars"] == 1
    assert "draws rejected for want of a witness" in report
    # the run's verdict on the benchmark's bars is the one its own summary gives, in both files
    verdict = metrics["run_bars"]
    assert {k: verdict[k] for k in ("met", "tasks")} == judge_run(metrics["summary"])
    assert set(verdict["tasks"]) == {"obstacle", "self_motion"}
    assert f"**{run_bars_text(verdict)}**" in report

    rec = EpisodeRecord.load(tmp_path / "out" / "episodes" / "obstacle_00.npz")
    t_closest = rec.t_s[int(np.nanargmin(rec.min_clearance_m))]
    assert any(abs(s.t_s - t_closest) < 1e-9 for s in rec.snapshots)  # the figure shows the closest instant


def test_harness_runs_without_ground_truth(tmp_path, tiny_tasks):
    """A real robot has no simulator truth: the runner scores the sensors and marks 3D/contact unknown."""
    import numpy as np
    import pytest

    from continuum_bench.contracts import BaseController
    from continuum_bench.envs.env import TendonRobotEnv
    from continuum_bench.envs.mujoco_backend import MujocoBackend
    from continuum_bench.envs.tasks import regulation_tasks, self_motion_tasks
    from continuum_bench.harness.metrics import episode_metrics
    from continuum_bench.harness.runner import run_episode

    class Blind(MujocoBackend):  # the simulated robot seen only through its cameras and tracker
        def ground_truth(self):
            return None

    env = TendonRobotEnv(backend=Blind(), obs_mode="image")
    try:
        inst = regulation_tasks(env, np.random.default_rng(0), 1, tiny_tasks)[0]

        class Hold(BaseController):
            def predict(self, obs, state=None, episode_start=None, deterministic=True):
                return np.asarray(obs["u"], np.float32), state

        rec = run_episode(env, Hold(), inst, seed=0, progress=False)
        m = episode_metrics(rec)
        assert not rec.has_ground_truth and m["contact"] is None
        assert m["shape_err_px"]["final_max"][0] > 0 and np.isfinite(m["tip_err_m"]["final"])
        with pytest.raises(ValueError, match="simulated 3D backbone"):
            self_motion_tasks(env, env, np.random.default_rng(0), 1, tiny_tasks)
    finally:
        env.close()
