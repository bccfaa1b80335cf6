"""Controllers: the hybrid law, the obstacle geometry, and bounds."""

import numpy as np
import pytest
import torch

from continuum_bench.control.hybrid import HybridConfig, HybridController
from continuum_bench.control.jacobians import selfmodel_jacobians
from continuum_bench.control.obstacle import (
    ObstacleAwareController,
    ObstacleConfig,
    closest_point,
    closest_point_jacobian,
    curve_weights,
)
from continuum_bench.envs import bezier
from continuum_bench.selfmodel import node


@pytest.fixture(scope="module")
def models():
    cfg = node.NodeConfig(hidden=16)
    return node.SelfModels(node.NodeModel(24, cfg).eval(), node.NodeModel(3, cfg).eval(), {"control_dt_s": 0.05})


def _ensemble_models(n_ensemble=3, prev_u_input=False):
    """Untrained ensemble self-models with realistic normalizations (tanh units not saturated)."""
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    cfg = node.NodeConfig(hidden=16, n_ensemble=n_ensemble, prev_u_input=prev_u_input)
    shape, tip = node.NodeModel(24, cfg).eval(), node.NodeModel(3, cfg).eval()
    shape.set_normalization(rng.normal(120, 20, (50, 24)), rng.normal(0, 3, (50, 24)))
    tip.set_normalization(rng.normal(0, 0.05, (50, 3)) + [0, 0, 0.12], rng.normal(0, 0.01, (50, 3)))
    return node.SelfModels(shape, tip, {"control_dt_s": 0.05})


@pytest.mark.parametrize("n_ensemble,prev_u_input", [(1, False), (3, False), (3, True)])
def test_fused_jacobians_match_per_model_and_modes_agree(n_ensemble, prev_u_input):
    """The one-solve shape+tip Jacobians equal the per-model ones, in every mode, for ensembles
    (and for models that also take the previous command, which the controller sets to the held u)."""
    sm = _ensemble_models(n_ensemble, prev_u_input)
    rng = np.random.default_rng(2)
    shape, tip, u = rng.normal(120, 20, 24), np.array([0.02, -0.01, 0.12]), rng.uniform(-0.9, 0.9, 6)
    ref = selfmodel_jacobians(sm, shape, tip, u, "func")  # torch.func through torchdiffeq, per model
    for mode, tol in (("exact", 1e-4), ("fd", 2e-2)):
        fused = selfmodel_jacobians(sm, shape, tip, u, mode)
        single = selfmodel_jacobians(sm, shape, tip, u, mode, fused=False)
        for a, b, r in zip(fused, single, ref):
            scale = np.abs(r).max()
            assert scale > 0
            np.testing.assert_allclose(a, b, atol=1e-5 * scale if mode == "exact" else 1e-3 * scale)
            np.testing.assert_allclose(a, r, atol=tol * scale)
    # the fused solver notices new weights (its stacked copy is rebuilt)
    before = selfmodel_jacobians(sm, shape, tip, u, "exact")[1]
    with torch.no_grad():
        sm.tip.field.weights[-1].mul_(2.0)
    after = selfmodel_jacobians(sm, shape, tip, u, "exact")[1]
    assert np.abs(after - before).max() > 0.1 * np.abs(before).max()
    np.testing.assert_allclose(
        after, selfmodel_jacobians(sm, shape, tip, u, "exact", fused=False)[1], atol=1e-5 * np.abs(after).max()
    )


def test_closest_point_jacobian_is_the_bernstein_map():
    rng = np.random.default_rng(0)
    cps = rng.uniform(20, 200, (2, 6, 2))
    base = np.array([[128.0, 10.0], [128.0, 10.0]])
    shape = bezier.shape_vector([bezier.with_base(cps[0], base[0]), bezier.with_base(cps[1], base[1])])
    w = curve_weights(90)
    for view in (0, 1):
        cp = bezier.with_base(cps[view], base[view])
        j, pc, d = closest_point(cp, np.array([100.0, 100.0]), w)
        jac = closest_point_jacobian(view, w[j])
        # p_c moves exactly as the Jacobian says when the shape vector moves
        dx = rng.normal(size=24)
        moved = bezier.split_shape_vector(shape + dx)[view]
        pc_moved = w[j] @ bezier.with_base(moved, base[view])
        np.testing.assert_allclose(pc_moved - pc, jac @ dx, atol=1e-9)
        assert np.count_nonzero(jac[:, [k for k in range(24) if (k % 12) // 6 != view]]) == 0


def test_hybrid_step_is_bounded_and_rejects_bad_observations(models):
    ctl = HybridController(models, HybridConfig(max_du_per_step=0.1))
    obs = {
        "shape": np.full(24, 100.0),
        "tip": np.array([0, 0, 0.12]),
        "u": np.full(6, 0.95),
        "shape_ref": np.full(24, 300.0),
        "tip_ref": np.array([0.1, 0, 0.12]),
    }
    a, _ = ctl.predict(obs)
    assert a.shape == (6,) and np.all(np.abs(a) <= 1.0)
    assert np.all(np.abs(a - obs["u"]) <= 0.1 + 1e-6)
    with pytest.raises(ValueError, match="shape_ref"):
        ctl.predict(dict(obs, shape_ref=np.full(24, np.nan)))
    with pytest.raises(ValueError, match="tip tracker"):
        ctl.predict(dict(obs, tip=None))
    a2, _ = HybridController(models, HybridConfig(use_tip=False)).predict(dict(obs, tip=None))
    assert np.isfinite(a2).all()


def test_escape_moves_the_closest_point_away(models):
    """With a self-model whose Jacobian is known, the escape rate pushes p_c away from the obstacle."""
    base = np.array([[128.0, 20.0], [128.0, 20.0]])
    ctl = ObstacleAwareController(models, base, HybridConfig(), ObstacleConfig(warning_distance_px=30.0))
    line = np.stack([np.full(6, 128.0), np.linspace(40, 140, 6)], axis=1)  # a straight robot in both views
    shape = bezier.shape_vector([bezier.with_base(line, base[0]), bezier.with_base(line, base[1])])
    rng = np.random.default_rng(1)
    js = rng.normal(size=(24, 6)) * 20
    obstacle = np.array([[138.0, 100.0], [118.0, 100.0]])
    (d1, e1), (d2, e2) = ctl.view_escapes(shape, obstacle, np.linalg.pinv(js))
    assert d1 == pytest.approx(10.0, abs=0.5) and d2 == pytest.approx(10.0, abs=0.5)
    for view, e in ((0, e1), (1, e2)):
        dx = js @ e  # shape rate the escape asks for, through the same Jacobian
        moved = bezier.split_shape_vector(shape + 1e-3 * dx)[view]
        _, _, d_after = closest_point(bezier.with_base(moved, base[view]), obstacle[view], curve_weights(90))
        assert d_after > [d1, d2][view]


def test_switching_rule(models):
    base = np.array([[128.0, 20.0], [128.0, 20.0]])
    ctl = ObstacleAwareController(models, base, HybridConfig(), ObstacleConfig(warning_distance_px=16.0))
    line = np.stack([np.full(6, 128.0), np.linspace(40, 140, 6)], axis=1)
    shape = bezier.shape_vector([bezier.with_base(line, base[0]), bezier.with_base(line, base[1])])
    obs = {
        "shape": shape,
        "tip": np.array([0, 0, 0.12]),
        "u": np.zeros(6),
        "shape_ref": shape + 5,
        "tip_ref": np.array([0, 0, 0.12]),
    }
    ctl.predict(dict(obs, obstacle_px=np.array([[138.0, 100.0], [118.0, 100.0]])))
    assert ctl.last_terms["avoid"]  # both views within d_w
    ctl.predict(dict(obs, obstacle_px=np.array([[138.0, 100.0], [60.0, 100.0]])))
    assert not ctl.last_terms["avoid"]  # view 2 is clear: no 3D contact possible
    # a view that loses sight of the obstacle keeps its last known position
    ctl.predict(dict(obs, obstacle_px=np.array([[138.0, 100.0], [118.0, 100.0]])))
    ctl.predict(dict(obs, obstacle_px=np.array([[138.0, 100.0], [np.nan, np.nan]])))
    assert ctl.last_terms["avoid"]


class _LinearJacobians(HybridController):
    """The hybrid law on a known linear robot (x_s = A u, x_p = B u): Jacobians without a model."""

    def __init__(self, a, b, config):
        super().__init__(None, config, control_dt_s=0.05)
        self.a, self.b = a, b

    def jacobians(self, obs):
        return self.a, self.b


def test_stacked_law_moves_at_the_reference_rate_and_the_paper_sum_twice_as_fast():
    """On the reference with consistent reference rates, "stacked" asks for the reference command
    rate; the paper's sum adds the tip term's copy of the same motion on top (control/hybrid.py)."""
    rng = np.random.default_rng(4)
    a, b = rng.normal(size=(24, 6)) * 30, rng.normal(size=(3, 6)) * 0.02
    u_rate = rng.normal(size=6) * 0.5
    u = np.zeros(6)
    obs = {
        "shape": a @ u,
        "tip": b @ u,
        "u": u,
        "shape_ref": a @ u,
        "tip_ref": b @ u,
        "shape_ref_rate": a @ u_rate,
        "tip_ref_rate": b @ u_rate,
    }
    tiny = dict(pinv_damping_shape_px=1e-6, pinv_damping_tip_m=1e-9, tip_weight_px_per_m=1e3)
    stacked = _LinearJacobians(a, b, HybridConfig(combine="stacked", **tiny))
    np.testing.assert_allclose(stacked.rate(obs), u_rate, atol=1e-6)
    summed = _LinearJacobians(a, b, HybridConfig(combine="sum", **tiny))
    np.testing.assert_allclose(summed.rate(obs), u_rate + np.linalg.pinv(b) @ b @ u_rate, atol=1e-6)
    # off the reference both reduce the error of each task they serve
    off = dict(obs, shape_ref_rate=np.zeros(24), tip_ref_rate=np.zeros(3), shape_ref=a @ u_rate, tip_ref=b @ u_rate)
    np.testing.assert_allclose(stacked.rate(off), stacked.config.lambda_s * u_rate, rtol=1e-6)
    # one task only: the stacked solve is that task's damped pseudo-inverse
    shape_only = _LinearJacobians(a, b, HybridConfig(combine="stacked", use_tip=False, **tiny))
    np.testing.assert_allclose(shape_only.rate(dict(obs, tip=None)), u_rate, atol=1e-6)
    with pytest.raises(ValueError, match="combine"):
        HybridConfig(combine="average")


@pytest.mark.parametrize("combine", ["stacked", "sum"])
def test_with_the_active_set_a_saturated_input_leaves_the_solve_and_the_others_make_up_for_it(combine):
    """x_s = A u on two rows, A = 40 [[1, 1], [0, 1]] px, reference (80, 0) px: the unbounded
    solution u = (2, 0) is out of range. Clipping input 0 at 1 the law settles where its rate on
    input 1 is zero, u = (1, 0), 40 px off on row 0; the best within the bounds is u = (1, 0.5),
    20 px off on each row, which the active-set law reaches (control/hybrid.py, "Discrete time")."""
    a = np.zeros((24, 6))
    a[0, :2], a[1, 1] = (40.0, 40.0), 40.0
    ref = np.zeros(24)
    ref[0] = 80.0
    finals = {}
    for saturation in ("clip", "active_set"):
        law = _LinearJacobians(a, np.zeros((3, 6)), HybridConfig(combine=combine, use_tip=False, saturation=saturation))
        u = np.zeros(6)
        for _ in range(400):
            u = law.predict({"shape": a @ u, "u": u, "shape_ref": ref})[0].astype(np.float64)
            assert np.all(np.abs(u) <= 1.0)
        finals[saturation] = np.abs(a @ u - ref)[:2]
    np.testing.assert_allclose(finals["clip"], [40.0, 0.0], atol=1.0)
    np.testing.assert_allclose(finals["active_set"], [20.0, 20.0], atol=1.0)
    with pytest.raises(ValueError, match="saturation"):
        HybridConfig(saturation="wrap")
