"""The sweep's grid, conditions and statistics, without Ray (harness/sweep_spec.py, conditions.py, sweep_report.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from continuum_bench.harness.cli import build_parser


def _spec(**kw):
    from continuum_bench.harness.sweep_spec import normalized_spec

    settings = {"seeds": [0, 1], "controllers": ["oracle", "broyden"], "tasks": ["regulation"]}
    settings.update(kw)
    return normalized_spec(settings, "results/x", "results/cache")


def test_grid_expands_seeds_conditions_tasks_controllers_in_order():
    from continuum_bench.harness.sweep_spec import expand_grid

    spec = _spec(tasks=["regulation", "tracking"], conditions=["nominal", "friction=2"])
    cells = expand_grid(spec)
    assert len(cells) == 2 * 2 * 2 * 2
    assert [c.keys() for c in cells[:3]] == [
        {"seed": 0, "condition": "nominal", "task": "regulation", "controller": "oracle"},
        {"seed": 0, "condition": "nominal", "task": "regulation", "controller": "broyden"},
        {"seed": 0, "condition": "nominal", "task": "tracking", "controller": "oracle"},
    ]
    assert cells[-1].keys() == {"seed": 1, "condition": "friction=2", "task": "tracking", "controller": "broyden"}
    assert len({c.cell_id for c in cells}) == len(cells)
    assert cells[4].cell_id == "seed0__friction=2__regulation__oracle"


def test_conditions_are_canonical_and_nominal_levels_are_the_nominal_robot():
    from continuum_bench.harness.conditions import parse_condition

    assert parse_condition("friction=1").name == "nominal"
    assert parse_condition("backlash=1+friction=2.0").name == "friction=2+backlash=1"
    assert parse_condition("stiffness=-20").settings == (("stiffness", -20.0),)
    spec = _spec(conditions=["nominal", "friction=1", "friction=2", "friction=2.0"])
    assert spec.conditions == ("nominal", "friction=2")
    with pytest.raises(ValueError, match="a family of friction"):
        parse_condition("wind=3")
    with pytest.raises(ValueError, match="must be a number"):
        parse_condition("friction=lots")
    with pytest.raises(ValueError, match="stiffness_scale must be > 0"):
        parse_condition("stiffness=-100")


def test_curves_add_nominal_and_the_default_levels():
    from continuum_bench.harness.cli_sweep import sweep_settings

    args = build_parser().parse_args(
        ["sweep", "--seeds", "0-2", "--controllers", "node", "--tasks", "regulation", "--curves", "friction,stiffness"]
    )
    s = sweep_settings(args)
    assert s["seeds"] == [0, 1, 2]
    spec = _spec(**{k: s[k] for k in ("seeds", "controllers", "tasks", "conditions")})
    assert spec.conditions == ("nominal", "friction=0", "friction=2", "stiffness=-20", "stiffness=20")


def test_sweep_file_with_flags_on_top(tmp_path):
    from continuum_bench.harness.cli_sweep import sweep_settings
    from continuum_bench.harness.sweep_spec import normalized_spec

    f = tmp_path / "study.toml"
    f.write_text(
        'seeds = [3, 4]\ncontrollers = ["node", "oracle"]\ntasks = ["regulation", "tracking"]\n'
        'conditions = ["nominal", "backlash=1"]\nsamples = 200\n[episodes]\nregulation = 2\n'
        "[task_config]\nregulation_duration_s = 5.0\n"
    )
    args = build_parser().parse_args(["sweep", "--file", str(f), "--seeds", "7", "--episodes", "regulation=3"])
    spec = normalized_spec(sweep_settings(args), "o", "c")
    assert spec.seeds == (7,) and spec.controllers == ("node", "oracle") and spec.n_samples == 200
    assert spec.episodes_for("regulation") == 3 and spec.episodes_for("tracking") == 2
    assert spec.task_config == {"regulation_duration_s": 5.0}
    f.write_text("seeds = [0]\nworkers = 3\n")
    with pytest.raises(ValueError, match="unknown keys \\['workers'\\]"):
        sweep_settings(build_parser().parse_args(["sweep", "--file", str(f)]))


def test_settings_key_follows_budgets_not_axes():
    base = _spec()
    assert _spec(seeds=[0, 1, 2], conditions=["friction=2"]).settings_key == base.settings_key
    assert _spec(episodes={"regulation": 2}).settings_key != base.settings_key
    assert _spec(task_config={"regulation_duration_s": 3}).settings_key != base.settings_key
    assert _spec(samples=500).settings_key != base.settings_key


def test_spec_rejects_what_cannot_run():
    with pytest.raises(ValueError, match="controllers"):
        _spec(controllers=["nobody"])
    with pytest.raises(ValueError, match="holds a value twice"):
        _spec(seeds=[1, 1])
    with pytest.raises(ValueError, match="task_config: unknown field 'speed'"):
        _spec(task_config={"speed": 2})
    with pytest.raises(ValueError, match="needs tasks"):
        from continuum_bench.harness.sweep_spec import normalized_spec

        normalized_spec({"seeds": [0], "controllers": ["node"]}, "o", "c")


def test_condition_sim_configs():
    from continuum_bench.envs.mujoco_backend import SimConfig
    from continuum_bench.harness.conditions import FAMILIES, condition_sim_config

    assert condition_sim_config("nominal", seed=5) == SimConfig()
    sim = condition_sim_config("tip_noise=1+stiffness=20+camera_shift=2", seed=5)
    assert sim.tip_noise_std_m == pytest.approx(1e-3)
    assert sim.perturbation.stiffness_scale == pytest.approx(1.2)
    assert sim.perturbation.camera_shift_mm == 2.0 and sim.perturbation.seed == 5
    for fam, f in FAMILIES.items():  # every default level is a valid robot other than the nominal one
        for level in f.levels:
            assert condition_sim_config(f"{fam}={level:g}", seed=0) != SimConfig()


def test_perturbed_models(physics_backend):
    from continuum_bench.envs.mujoco_backend import MujocoBackend, SimConfig
    from continuum_bench.envs.perturb import Perturbation

    nominal = physics_backend.model
    b = MujocoBackend(
        SimConfig(
            render=False,
            perturbation=Perturbation(cable_friction_scale=2.0, stiffness_scale=0.8, obstacle_radius_mm=25.0),
        )
    )
    np.testing.assert_allclose(b.model.tendon_frictionloss, 2 * nominal.tendon_frictionloss)
    np.testing.assert_allclose(b.model.jnt_stiffness, 0.8 * nominal.jnt_stiffness)
    assert b.obstacle_radius_m == pytest.approx(0.025)
    b.close()


def test_camera_error_is_unknown_to_the_controller(physics_backend):
    from continuum_bench.envs.mujoco_backend import MujocoBackend, SimConfig
    from continuum_bench.envs.perturb import Perturbation

    def cams(seed):
        b = MujocoBackend(
            SimConfig(render=False, perturbation=Perturbation(camera_shift_mm=5, camera_tilt_deg=1, seed=seed))
        )
        out = b.camera_matrices(), b.ground_truth()["camera_matrix"], b.camera_errors
        b.close()
        return out

    calib, truth, errors = cams(3)
    nominal = physics_backend.camera_matrices()
    for v in physics_backend.views:
        np.testing.assert_array_equal(calib[v], nominal[v])  # the controller's calibration: nominal
        assert np.abs(truth[v] - nominal[v]).max() > 1e-3  # the cameras as they are: moved
        assert np.linalg.norm(errors[v]["shift_m"]) == pytest.approx(5e-3)
    again = cams(3)[1]
    other = cams(4)[1]
    assert all(np.array_equal(truth[v], again[v]) for v in truth)  # seeded
    assert not all(np.array_equal(truth[v], other[v]) for v in truth)


def test_backlash_dead_band():
    from continuum_bench.envs.perturb import backlash_update

    out = np.zeros(2)
    out = backlash_update(out, np.array([0.01, -0.01]), 0.02)  # inside the play: the cables stay
    np.testing.assert_array_equal(out, [0.0, 0.0])
    out = backlash_update(out, np.array([0.05, -0.05]), 0.02)  # dragged along at the play's edge
    np.testing.assert_allclose(out, [0.03, -0.03])
    out = backlash_update(out, np.array([0.04, -0.04]), 0.02)  # reversing: inside the play again
    np.testing.assert_allclose(out, [0.03, -0.03])


def test_backlash_changes_the_response_and_is_saved_with_the_state():
    from continuum_bench.envs.mujoco_backend import MujocoBackend, SimConfig
    from continuum_bench.envs.perturb import Perturbation

    b = MujocoBackend(SimConfig(render=False, perturbation=Perturbation(servo_backlash_deg=6.0)))
    n = MujocoBackend(SimConfig(render=False))
    u = np.full(6, 0.3)
    for _ in range(10):
        b.apply(u)
        n.apply(u)
    assert np.abs(b.true_tip_m() - n.true_tip_m()).max() > 1e-4
    state = b.save_state()
    b.apply(-u)
    tip_a = b.true_tip_m()
    b.restore_state(state)
    b.apply(-u)
    np.testing.assert_array_equal(b.true_tip_m(), tip_a)
    b.close()
    n.close()


# -- statistics --------------------------------------------------------------------------------


def test_paired_bootstrap_known_values():
    from continuum_bench.harness.stats import paired_bootstrap

    d = paired_bootstrap([3.0, 4.0, 5.5], [1.0, 2.0, 3.5])  # constant difference 2: no spread
    assert (d.mean, d.low, d.high, d.n) == (2.0, 2.0, 2.0, 3)
    # two pairs with differences 0 and 1: resampled means are 0, 0.5, 1 with probabilities 1/4, 1/2, 1/4
    d = paired_bootstrap([0.0, 1.0], [0.0, 0.0], n_resamples=20000)
    assert d.mean == 0.5 and d.low == 0.0 and d.high == 1.0
    # large normal sample: the interval is mean +- 1.96 s / sqrt(n) to within a few percent
    rng = np.random.default_rng(1)
    a = rng.normal(1.0, 2.0, 400)
    d = paired_bootstrap(a, np.zeros(400))
    half = 1.959964 * a.std(ddof=1) / math.sqrt(400)
    assert d.high - d.mean == pytest.approx(half, rel=0.06)
    assert d.mean - d.low == pytest.approx(half, rel=0.06)
    assert paired_bootstrap(a, np.zeros(400)) == d  # seeded: reproducible
    with pytest.raises(ValueError, match="one length"):
        paired_bootstrap([1.0, 2.0], [1.0])
    with pytest.raises(ValueError, match="at least one pair"):
        paired_bootstrap([], [])


def _rows():
    rows = []
    for seed in (0, 1):
        for i in range(5):
            inst = f"seed{seed}/nominal/regulation/regulation_{i:02d}"
            base = {"seed": seed, "task": "regulation", "condition": "nominal", "instance": inst, "final_tip_mm": 1.0}
            rows.append({**base, "controller": "a", "error": 1.0 + 0.1 * i, "success": True})
            rows.append({**base, "controller": "b", "error": 2.0 + 0.1 * i, "success": i < 2})
    return rows


def test_group_stats_and_paired_differences_on_known_rows():
    from continuum_bench.harness.sweep_report import group_stats, paired_differences

    stats = {s["controller"]: s for s in group_stats(_rows())}
    assert stats["a"]["success"]["successes"] == 10 and stats["b"]["success"]["successes"] == 4
    assert stats["b"]["success"]["ci95_low"] == pytest.approx(0.1682, abs=1e-4)  # Wilson 4/10
    assert stats["b"]["success"]["ci95_high"] == pytest.approx(0.6873, abs=1e-4)
    assert stats["a"]["median_error"] == pytest.approx(1.2)
    (d,) = paired_differences(_rows(), ("a", "b"))
    assert d["error_difference"]["mean"] == pytest.approx(-1.0)
    assert d["error_difference"]["ci_low"] == pytest.approx(-1.0) and d["error_difference"]["ci_high"] == pytest.approx(
        -1.0
    )
    assert d["success_difference"]["mean"] == pytest.approx(0.6) and d["success_difference"]["pairs"] == 10
    assert 0.2 < d["success_difference"]["ci_low"] < 0.6 < d["success_difference"]["ci_high"] <= 1.0


def test_robustness_curve_puts_nominal_at_the_family_level():
    from continuum_bench.harness.sweep_report import group_stats, robustness_curves

    rows = _rows()
    rows += [{**r, "condition": "friction=2", "instance": r["instance"].replace("nominal", "friction=2")} for r in rows]
    curves = robustness_curves(group_stats(rows))
    pts = curves["friction"]["regulation"]["b"]
    assert [p[0] for p in pts] == [1.0, 2.0]
    assert pts[0][1]["successes"] == 4


def test_dry_run_lists_the_grid_and_runs_nothing(tmp_path, capsys):
    from continuum_bench.harness.cli import main

    out = tmp_path / "out"
    args = ["sweep", "--seeds", "0,1", "--controllers", "node", "--tasks", "regulation", "--out", str(out)]
    assert main([*args, "--conditions", "nominal,backlash=1", "--dry-run"]) == 0
    printed = capsys.readouterr().out.splitlines()
    assert printed[0].split() == ["seed0__nominal__regulation__node", "missing"]
    assert printed[-1].startswith("4 cells, settings key ")
    assert not out.exists()
    assert main([*args, "--conditions", "gravity=2", "--dry-run"]) == 2  # a user error, one line
    assert "gravity=2" in capsys.readouterr().err
