"""The comparison harness and the reference controllers (oracle, Broyden) with tiny budgets."""

import json

import numpy as np
import pytest

from continuum_bench.baselines.reference import BroydenConfig, BroydenController
from continuum_bench.contracts import BaseController
from continuum_bench.envs.env import TendonRobotEnv
from continuum_bench.envs.oracle import SimulatorJacobian
from continuum_bench.harness.compare import CompareConfig, paper_claims, run_compare
from continuum_bench.harness.compare_report import markdown
from continuum_bench.harness.stats import success_rate, wilson_interval


@pytest.fixture(scope="module")
def proj_env():
    env = TendonRobotEnv(obs_mode="projected", tip_noise_std_m=0.0)
    yield env
    env.close()


def test_oracle_jacobian_predicts_the_response_and_leaves_the_state_alone(proj_env):
    env = proj_env
    u = np.array([0.4, -0.3, 0.2, 0.1, -0.5, 0.3])
    obs, _ = env.reset(seed=0, options={"initial_u": u, "settle_steps": 30})
    jac = SimulatorJacobian(env.backend)
    qpos = env.backend.data.qpos.copy()
    js, jp = jac(u)
    assert js.shape == (24, 6) and jp.shape == (3, 6)
    np.testing.assert_array_equal(env.backend.data.qpos, qpos)  # the real robot was not moved
    du = np.array([0.05, 0, 0, 0, -0.05, 0])
    after, *_ = env.step(u + du)
    pred = obs["shape"] + js @ du
    # the linear prediction explains the one-period response far better than "no motion"
    assert np.abs(after["shape"] - pred).max() < 0.3 * np.abs(after["shape"] - obs["shape"]).max()


def test_oracle_jacobian_refuses_a_non_simulator_backend_and_bad_u(proj_env):
    with pytest.raises(ValueError, match="MuJoCo backend"):
        SimulatorJacobian(object())
    with pytest.raises(ValueError, match="finite"):
        SimulatorJacobian(proj_env.backend)(np.full(6, np.nan))


def test_broyden_probes_each_input_then_updates():
    ctrl = BroydenController(np.zeros((2, 2)), broyden=BroydenConfig(probe_du=0.1, probe_settle_steps=1))
    true_j = np.random.default_rng(0).normal(size=(27, 6))
    u = np.full(6, 0.5)
    y = np.zeros(27)
    ref = {"shape_ref": np.ones(24), "tip_ref": np.ones(3)}
    for _ in range(12):  # 6 probes x (1 + 1 settle)
        assert ctrl.probing
        a, _ = ctrl.predict({"shape": y[:24], "tip": y[24:], "u": u, **ref})
        y = true_j @ (a - 0.5)  # a static linear robot around u0
        u = a.astype(np.float64)
    assert not ctrl.probing
    np.testing.assert_allclose(ctrl.jacobian, true_j, atol=1e-5)  # probes move toward the middle (u0 > 0)
    a, _ = ctrl.predict({"shape": y[:24], "tip": y[24:], "u": u, **ref})
    assert np.all(np.abs(a) <= 1.0)


def test_compare_smoke_and_claims(tmp_path, tiny_tasks):
    cfg = CompareConfig(
        controllers=("oracle", "broyden"),
        n_references=2,
        n_obstacle=1,
        n_self_motion=1,
        include_tasks=True,
        out_dir=str(tmp_path / "cmp"),
        cache_dir=str(tmp_path / "cache"),
        task_config=tiny_tasks,
    )
    res = run_compare(cfg, log=lambda *_: None)
    out = tmp_path / "cmp"
    c = json.loads((out / "comparison.json").read_text())
    assert c["controllers"] == ["oracle", "broyden"]
    for name in c["controllers"]:
        tasks = [e["task"] for e in c["episodes"][name]]
        assert tasks.count("regulation") == 2 and tasks.count("obstacle") == 1
        assert tasks.count("tracking") == 2 and tasks.count("self_motion") == 1
        assert len(c["summary"][name]["final_shape_px_view1"]) == 2
    # both contenders saw the very same references
    refs = [[e["name"] for e in c["episodes"][n]] for n in c["controllers"]]
    assert refs[0] == refs[1]
    assert (out / "boxplot_view1.png").stat().st_size > 0 and (out / "boxplot_view2.png").stat().st_size > 0
    md = (out / "comparison.md").read_text()
    assert "| oracle |" in md
    for task, title in (
        ("obstacle", "## Obstacle-aware regulation (1 certified instance)"),
        ("self_motion", "## Self-motion (1 certified instance)"),
    ):
        assert title in md
        for name in c["controllers"]:
            r = c["summary"][name][f"{task}_rates"]
            eps = [e for e in c["episodes"][name] if e["task"] == task]
            assert r["passed"] == sum(e["success"] for e in eps) and r["episodes"] == 1
            assert r["min_clearance_mm"] == pytest.approx(1e3 * eps[0]["min_clearance_m"])
            assert r["worst_chatter_periods"] == eps[0]["chatter_periods"]
        assert c["witness"][task]["instances"] == 1
    assert md.count("| witness (simulator plan, the upper bound) | 1/1 | 1/1 |") == 2  # both witnesses pass
    assert all(cl["reproduced"] is None for cl in res["claims"])  # neither node nor dvik ran: not tested


def test_comparison_tables_give_each_contender_its_rates_and_the_witness_beside():
    def rates(passed, free, n=10, **kw):
        return {
            "episodes": n,
            "passed": passed,
            "success_rate": success_rate(passed, n).as_dict(),
            "contact_free": free,
            "contact_free_rate": success_rate(free, n).as_dict(),
            **kw,
        }

    obst = rates(
        9, 10, min_clearance_mm=4.56, worst_final_shape_px=2.5, worst_final_tip_mm=1.2, worst_chatter_periods=6
    )
    sm = rates(
        0,
        9,
        min_clearance_mm=-1.1,
        worst_tip_drift_mm=20.29,
        worst_final_shape_px=9.0,
        worst_final_tip_mm=3.0,
        worst_chatter_periods=50,
    )
    c = {
        "seed": 0,
        "protocol": {"n_references": 0, "reference_duration_s": 10},
        "controllers": ["node_mpc", "node"],
        "summary": {"node_mpc": {"obstacle_rates": obst}, "node": {"self_motion_rates": sm}},
        "claims": [],
        "witness": {
            "obstacle": {
                "instances": 10,
                "within_bars": 10,
                "contacts": 0,
                "min_clearance_mm": 5.3,
                "worst_final_shape_px": 0.0,
                "worst_final_tip_mm": 0.0,
            },
            "self_motion": {
                "instances": 10,
                "within_bars": 10,
                "contacts": 0,
                "min_clearance_mm": 12.1,
                "worst_tip_drift_mm": 2.34,
            },
        },
    }
    md = markdown(c)
    # 9 of 10: Wilson 60-98 %; 10 of 10: 72-100 %; 0 of 10: 0-28 %
    assert "| node_mpc | 9/10 (60–98 %) | 10/10 (72–100 %) | 4.6 | 2.50 / 1.20 | 6 |" in md
    assert "| node | 0/10 (0–28 %) | 9/10 (60–98 %) | -1.1 | 20.29 | 50 |" in md
    assert "| witness (simulator plan, the upper bound) | 10/10 | 10/10 | 5.3 | 0.00 / 0.00 | – |" in md
    assert "| witness (simulator plan, the upper bound) | 10/10 | 10/10 | 12.1 | 2.34 | – |" in md


def test_paper_claims_follow_the_numbers():
    def s(v1, v2, contact_free, n=10):
        rate = success_rate(contact_free, n).as_dict()
        rates = {"episodes": n, "contact_free": contact_free, "contact_free_rate": rate}
        return {"median_final_shape_px": [v1, v2], "obstacle_rates": rates}

    out = paper_claims({"node": s(1.0, 1.2, 10), "dvik": s(3.0, 9.0, 6)})
    assert {c["id"]: c["reproduced"] for c in out} == {"a": True, "b": True, "c": True, "d": True}
    assert out[3]["numbers"] == {"node": "10/10 contact-free (72-100 %)", "dvik": "6/10 contact-free (31-83 %)"}
    claims = {c["id"]: c["reproduced"] for c in paper_claims({"node": s(1.0, 5.0, 9), "dvik": s(0.5, 0.6, 10)})}
    assert claims == {"a": False, "b": False, "c": False, "d": False}
    assert "not tested" in markdown(
        {
            "seed": 0,
            "protocol": {"n_references": 0, "reference_duration_s": 10},
            "controllers": [],
            "summary": {},
            "claims": paper_claims({}),
        }
    )


def test_compare_refuses_unknown_controllers():
    with pytest.raises(ValueError, match="unknown controllers"):
        CompareConfig(controllers=("node", "magic"))


def test_tasks_a_contender_cannot_do_are_skipped_with_a_reason():
    from continuum_bench.envs.tasks import TaskInstance
    from continuum_bench.harness.runner import unsupported_reason

    def _instance(**kw):
        z = np.zeros((3, 24))
        return TaskInstance(
            task="tracking",
            name="t",
            n_steps=3,
            shape_ref=z,
            shape_ref_rate=z,
            tip_ref=z[:, :3],
            tip_ref_rate=z[:, :3],
            backbone_ref=np.zeros((4, 3)),
            initial_u=None,
            **kw,
        )

    class NeedsImages(BaseController):
        needs_images = True

    class NeedsShapeGoal(BaseController):
        needs_shape_reference = True

    moving = _instance()  # no goal images: a tracking reference
    assert "static goal image" in unsupported_reason(NeedsImages(), moving)
    assert unsupported_reason(NeedsShapeGoal(), moving) is None
    tip_only = _instance(shape_objective=False)
    assert "shape goal" in unsupported_reason(NeedsShapeGoal(), tip_only)
    assert unsupported_reason(BaseController(), tip_only) is None


def test_unknown_controller_name_is_refused_with_the_choices(proj_env):
    from continuum_bench.harness.evaluate import make_controller

    with pytest.raises(ValueError, match="available: node, dvik"):
        make_controller("magic", None, proj_env)


def test_law_option_reaches_every_hybrid_law_controller(proj_env):
    """`eval --law paper` runs the paper's sum law (λ 4 /s) in node, oracle and broyden; default stacked."""
    from continuum_bench.control.hybrid import law_config
    from continuum_bench.harness.evaluate import EvalConfig, make_controller
    from continuum_bench.selfmodel import node

    cfg = node.NodeConfig(hidden=8, n_ensemble=1)
    models = node.SelfModels(node.NodeModel(24, cfg).eval(), node.NodeModel(3, cfg).eval(), {"control_dt_s": 0.05})
    for law, combine, lam in (("paper", "sum", 4.0), ("stacked", "stacked", 8.0)):
        for name in ("node", "oracle", "broyden"):
            c = make_controller(name, models, proj_env, "exact", EvalConfig(law=law)).config
            assert (c.combine, c.lambda_s, c.lambda_p) == (combine, lam, lam), (law, name)
        assert make_controller("node", models, proj_env, "exact", EvalConfig(law=law)).config.jacobian == "exact"
    with pytest.raises(ValueError, match="unknown law"):
        law_config("fastest")


def test_a_schema_2_comparison_fills_clearance_and_drift_from_its_episodes_and_intervals_from_counts():
    # schema 2 stored neither the rates' clearance, drift nor (in hand-made dicts) every interval
    obst = {"episodes": 3, "passed": 1, "contact_free": 2, "success_rate": success_rate(1, 3).as_dict()}
    sm = {"episodes": 1, "passed": 1, "contact_free": 1}
    c = {
        "seed": 0,
        "protocol": {"n_references": 0, "reference_duration_s": 10},
        "controllers": ["node"],
        "summary": {
            "node": {
                "obstacle_rates": obst,
                "obstacle": [{"min_clearance_m": m} for m in (0.004, -0.002, 0.01)],
                "self_motion_rates": sm,
                "self_motion": [{"tip_drift_max_mm": 2.5}],
            }
        },
        "claims": [],
    }
    md = markdown(c)
    low, high = (round(100 * x) for x in wilson_interval(2, 3))
    assert f"| node | 1/3 (6–79 %) | 2/3 ({low}–{high} %) | -2.0 | – / – | – |" in md
    assert "| node | 1/1 (21–100 %) | 1/1 (21–100 %) | – | 2.50 | – |" in md
    assert "## Self-motion (1 certified instance)" in md
