"""Dataset files, the neural-ODE self-models and their Jacobians."""

import numpy as np
import pytest
import torch

from continuum_bench import checkpoint
from continuum_bench.control.jacobians import damped_pinv, model_jacobian
from continuum_bench.selfmodel import dataset, node, ode, training


@pytest.fixture(scope="module")
def small_dataset():
    return dataset.collect(
        dataset.CollectConfig(n_samples=240, seed=3, obs_mode="projected", episode_length=240), progress=False
    )


def test_collect_is_consecutive_and_in_range(small_dataset):
    ds = small_dataset
    assert len(ds) == 240 and ds.meta["seed"] == 3 and ds.meta["schema_version"] == dataset.SCHEMA_VERSION
    same_ep = ds.episode[1:] == ds.episode[:-1]
    # x(t+) of a sample is x(t0) of the next one within an episode (rollouts rely on it)
    np.testing.assert_array_equal(ds.shape_t1[:-1][same_ep], ds.shape_t0[1:][same_ep])
    assert np.abs(ds.u).max() <= 1.0
    step = np.abs(np.diff(ds.u, axis=0))[same_ep].max()
    assert step <= dataset.CollectConfig().max_step_u + 1e-6
    assert np.ptp(ds.u, axis=0).min() > 0.5  # the walk explores every input


def test_previous_command_is_the_one_held_before_each_sample(small_dataset):
    """u_prev (derived, not stored) is the command of the sample before, 0 where an episode starts."""
    u = np.arange(5 * 6, dtype=np.float32).reshape(5, 6)
    episode = np.array([0, 0, 0, 1, 1], dtype=np.int32)
    prev = dataset.previous_commands(u, episode)
    np.testing.assert_array_equal(prev, np.stack([np.zeros(6), u[0], u[1], np.zeros(6), u[3]]))
    ds = small_dataset
    np.testing.assert_array_equal(ds.u_prev[0], np.zeros(6))
    np.testing.assert_array_equal(ds.u_prev[1:], ds.u[:-1])  # one episode
    sub = ds.subset(np.array([5, 9, 10]))  # a subset keeps each sample's own previous command
    np.testing.assert_array_equal(sub.u_prev, ds.u[[4, 8, 9]])


def test_save_load_roundtrip_and_schema_checks(small_dataset, tmp_path):
    path = dataset.save(small_dataset, tmp_path / "d.npz")
    back = dataset.load(path)
    np.testing.assert_array_equal(back.shape_t0, small_dataset.shape_t0)
    np.testing.assert_array_equal(back.u_prev, small_dataset.u_prev)
    assert back.meta == small_dataset.meta
    # another schema version is refused with a message that says what to do
    z = dict(np.load(path))
    import json

    meta = json.loads(str(z["meta_json"]))
    meta["schema_version"] = 999
    z["meta_json"] = np.array(json.dumps(meta))
    np.savez(tmp_path / "old.npz", **z)
    with pytest.raises(dataset.DatasetError, match="collect"):
        dataset.load(tmp_path / "old.npz")
    z["meta_json"] = np.array(json.dumps(small_dataset.meta))
    z["u"] = z["u"][:, :5]
    np.savez(tmp_path / "bad.npz", **z)
    with pytest.raises(dataset.DatasetError, match="'u'"):
        dataset.load(tmp_path / "bad.npz")
    with pytest.raises(dataset.DatasetError, match="no such dataset"):
        dataset.load(tmp_path / "missing.npz")


@pytest.fixture(scope="module")
def trained(small_dataset):
    # a 3-member ensemble of 64-unit nets (the default is 4 x 96) keeps the test short and still
    # exercises the ensemble axis
    return training.train_selfmodels(
        small_dataset, node.NodeConfig(epochs=500, n_ensemble=3, hidden=64), progress=False
    )


def _random_model(n_x, seed=0, **kw):
    """An untrained model with a realistic normalization (so the tanh units are not saturated)."""
    torch.manual_seed(seed)
    m = node.NodeModel(n_x, node.NodeConfig(**kw)).eval()
    rng = np.random.default_rng(seed)
    x = rng.normal(120.0, 20.0, (50, n_x))
    m.set_normalization(x, rng.normal(0.0, 3.0, (50, n_x)))
    return m


@pytest.mark.parametrize("steps", [1, 2, 3])
def test_handwritten_rk4_matches_torchdiffeq(steps):
    m = _random_model(24, n_ensemble=4, rk4_steps=steps)
    x = torch.randn(9, 24) * 20 + 120
    u = torch.rand(9, 6) * 2 - 1
    up = torch.rand(9, 6) * 2 - 1  # the default model also takes the previous command
    with torch.no_grad():
        a = m.members(x, u, solver="rk4", u_prev=up)
        b = m.members(x, u, solver="torchdiffeq", u_prev=up)
    assert a.shape == (4, 9, 24)
    torch.testing.assert_close(a, b, rtol=0, atol=1e-6 * float(b.abs().max()))
    # the sensitivity solve (a tuple state) too
    pa, ja = m.jacobian_forward(x[0], u[0], solver="rk4", u_prev=up[0])
    pb, jb = m.jacobian_forward(x[0], u[0], solver="torchdiffeq", u_prev=up[0])
    torch.testing.assert_close(pa, pb, rtol=0, atol=1e-6 * float(pb.abs().max()))
    torch.testing.assert_close(ja, jb, rtol=0, atol=1e-6 * float(jb.abs().max()))
    # a fourth-order scheme takes dy/dτ = y one step h to exactly (1 + h + h²/2 + h³/6 + h⁴/24) y
    h = 1.0 / steps
    y1 = ode.rk4(lambda t, y: y, torch.ones(1, dtype=torch.float64), steps)
    assert float(y1) == pytest.approx((1 + h + h**2 / 2 + h**3 / 6 + h**4 / 24) ** steps, rel=1e-12)


@pytest.mark.parametrize("layers,prev", [(2, True), (3, False)])
def test_logistic_form_is_the_same_vector_field(layers, prev):
    # tanh(a) = 2σ(2a) − 1 folded into the weights: the same dx/dτ to float32 round-off
    m = _random_model(24, n_ensemble=3, n_hidden_layers=layers, prev_u_input=prev)
    x = (torch.randn(3, 7, 24) * 20 + 120).float()
    u = torch.rand(7, 6) * 2 - 1
    up = torch.rand(7, 6) * 2 - 1 if prev else None
    with torch.no_grad():
        folded = m.field.folded()
        for t in (0.0, 0.4, 1.0):
            ref = ode.VectorField.rate(ode.VectorField.hold(folded, u, up), t, x)
            got = ode.VectorField.rate(
                ode.VectorField.hold(ode.VectorField.logistic(folded), u, up), t, x, torch.sigmoid
            )
            torch.testing.assert_close(got, ref, rtol=0, atol=1e-5 * float(ref.abs().max()))


@pytest.mark.parametrize("rk4_steps", [None, 1, 3])
def test_pair_rollout_matches_each_models_step_by_step_solve(rk4_steps):
    shape, tip = _random_model(24, seed=1, n_ensemble=3), _random_model(3, seed=2, n_ensemble=3)
    pair = node.PairSolver(shape, tip)
    x_s, x_p = torch.randn(24) * 20 + 120, torch.randn(3) * 20 + 120
    plans = torch.rand(5, 4, 6) * 2 - 1  # K = 5 sequences over H = 4 periods
    u0 = torch.rand(6) * 2 - 1
    n = shape.config.rk4_steps if rk4_steps is None else rk4_steps
    with torch.no_grad():
        ys, yp = pair.rollout(x_s, x_p, plans, u0, rk4_steps=rk4_steps)
        assert ys.shape == (3, 5, 4, 24) and yp.shape == (3, 5, 4, 3)
        for model, x0, got in ((shape, x_s, ys), (tip, x_p, yp)):
            x, prev = x0.expand(3, 5, -1), u0.expand(5, -1)
            for k in range(4):  # each member integrates its own trajectory, n RK4 steps a period
                p = model.field.held(plans[:, k], prev)
                x = ode.rk4(lambda t, y, p=p, f=model.field: f.rate(p, t, y), x, n)
                prev = plans[:, k]
                torch.testing.assert_close(got[:, :, k], x, rtol=0, atol=1e-5 * float(x.abs().max()))
    with pytest.raises(ValueError, match="rk4_steps"):
        pair.rollout(x_s, x_p, plans, u0, rk4_steps=0)


def test_one_rk4_step_per_period_stays_close_to_the_models_own_two():
    # the predictive controller's rollouts take one step a period (MpcConfig.rollout_rk4_steps):
    # on a smooth field the difference is a small fraction of the predicted motion
    shape, tip = _random_model(24, seed=1, n_ensemble=3), _random_model(3, seed=2, n_ensemble=3)
    with torch.no_grad():  # states about 120 ± 20 px moving a few px a period, as the robot's shapes
        shape.field.x_mean.fill_(120.0), shape.field.x_std.fill_(20.0), shape.field.delta_std.fill_(30.0)
    pair = node.PairSolver(shape, tip)
    assert shape.config.rk4_steps == 2
    x_s, x_p = torch.randn(24) * 20 + 120, torch.randn(3) * 20 + 120
    plans = torch.rand(5, 4, 6) * 2 - 1
    u0 = torch.rand(6) * 2 - 1
    with torch.no_grad():
        one, _ = pair.rollout(x_s, x_p, plans, u0, rk4_steps=1)
        two, _ = pair.rollout(x_s, x_p, plans, u0)
        four, _ = pair.rollout(x_s, x_p, plans, u0, rk4_steps=4)
    motion = float((two - x_s).abs().mean())
    assert motion > 1.0
    assert float((one - two).abs().mean()) < 1e-3 * motion
    # and the two-step solve is the closer one to a finer one (the error shrinks with the step)
    assert float((four - two).abs().mean()) < float((four - one).abs().mean())


def test_ensemble_shapes_and_mean():
    m = _random_model(3, n_ensemble=5, hidden=16, prev_u_input=False)
    assert [tuple(w.shape) for w in m.field.weights] == [(5, 3 + 6 + 1, 16), (5, 16, 16), (5, 16, 3)]
    assert [tuple(b.shape) for b in m.field.biases] == [(5, 1, 16), (5, 1, 16), (5, 1, 3)]
    x = torch.randn(7, 3) * 20 + 120
    u = torch.rand(7, 6) * 2 - 1
    with torch.no_grad():
        each = m.members(x, u)
        mean = m(x, u)
        one = m(x[2], u[2])  # unbatched
        broadcast = m(x[2], u)  # one state, several commands
    assert each.shape == (5, 7, 3) and mean.shape == (7, 3) and one.shape == (3,) and broadcast.shape == (7, 3)
    torch.testing.assert_close(mean, each.mean(0))
    torch.testing.assert_close(one, mean[2])
    assert (each[0] - each[1]).abs().max() > 1e-3  # members start from different weights
    # member e of the batched net is a plain MLP NODE with that member's weights
    # and the Jacobian of the mean is the mean of the members' Jacobians
    jacs = []
    for e in range(5):
        single = node.NodeModel(3, node.NodeConfig(n_ensemble=1, hidden=16, prev_u_input=False))
        single.load_state_dict(
            {
                k: (v[e : e + 1] if k.startswith(("field.weights", "field.biases")) else v)
                for k, v in m.state_dict().items()
            }
        )
        with torch.no_grad():
            torch.testing.assert_close(single(x, u), each[e], rtol=1e-5, atol=1e-4)
        jacs.append(single.jacobian_forward(x[0], u[0])[1])
    _, j = m.jacobian_forward(x[0], u[0])
    assert j.shape == (3, 6)
    torch.testing.assert_close(j, torch.stack(jacs).mean(0), rtol=1e-4, atol=1e-6)


def test_previous_command_input():
    """With prev_u_input the prediction depends on u_prev, which must then be given; without, it is ignored."""
    m = _random_model(24, n_ensemble=3, hidden=16, prev_u_input=True)
    plain = _random_model(24, n_ensemble=3, hidden=16, prev_u_input=False)
    assert m.uses_prev_u and not plain.uses_prev_u
    assert tuple(m.field.weights[0].shape) == (3, 24 + 6 + 1 + 6, 16)
    x = torch.randn(5, 24) * 20 + 120
    u = torch.rand(5, 6) * 2 - 1
    up = torch.rand(5, 6) * 2 - 1
    with torch.no_grad():
        a, b = m(x, u, u_prev=up), m(x, u, u_prev=-up)
        assert (a - b).abs().max() > 1e-3
        # the u_prev rows of the first layer act exactly like an input: zero them and u_prev stops mattering
        m.field.weights[0][:, 24 + 6 + 1 :] = 0.0
        torch.testing.assert_close(m(x, u, u_prev=up), m(x, u, u_prev=-up))
        torch.testing.assert_close(plain(x, u, u_prev=up), plain(x, u))
    with pytest.raises(ValueError, match="u_prev"):
        m(x, u)
    # the Jacobian w.r.t. u holds u_prev fixed; all three ways agree
    m = _random_model(24, n_ensemble=3, hidden=16, prev_u_input=True)
    x0, u0, up0 = x[0].numpy(), u[0].numpy(), up[0].numpy()
    p_fn, j_fn = model_jacobian(m, x0, u0, "func", u_prev=up0)
    _, j_ex = model_jacobian(m, x0, u0, "exact", u_prev=up0)
    _, j_fd = model_jacobian(m, x0, u0, "fd", u_prev=up0)
    scale = np.abs(j_fn).max()
    np.testing.assert_allclose(j_ex, j_fn, atol=1e-4 * scale)
    np.testing.assert_allclose(j_fd, j_fn, atol=2e-2 * scale)
    np.testing.assert_allclose(p_fn, m(x[0], u[0], u_prev=up[0]).detach().numpy(), rtol=1e-5, atol=1e-4)
    assert np.abs(j_fn - model_jacobian(m, x0, u0, "func", u_prev=-up0)[1]).max() > 1e-3 * scale


def test_training_fits_the_one_period_response(trained, small_dataset):
    models, rep = trained
    tr, _ = dataset.split_indices(small_dataset.episode, node.NodeConfig().val_fraction)
    for which, model in (("shape", models.shape), ("tip", models.tip)):
        fit = training.one_step_errors(model, small_dataset, which, tr).mean()
        x0 = small_dataset.shape_t0 if which == "shape" else small_dataset.tip_t0
        x1 = small_dataset.shape_t1 if which == "shape" else small_dataset.tip_t1
        still = training._point_errors((x1 - x0)[tr].astype(np.float64), which).mean()
        assert fit < 0.5 * still, (which, fit, still)  # it learned the motion, not "stay put"
    for which in ("shape", "tip"):  # the report carries held-out numbers for the CLI
        assert rep[which]["rollout_windows"] > 0


def test_checkpoint_roundtrip_uses_weights_only(trained, tmp_path):
    models, _ = trained
    path = node.save_selfmodels(models, tmp_path / "sm.pt")
    assert path.with_suffix(".json").exists()
    back = node.load_selfmodels(path)
    x = torch.randn(4, 24) * 10 + 120
    u = torch.rand(4, 6) * 2 - 1
    up = torch.rand(4, 6) * 2 - 1
    assert back.shape.uses_prev_u and back.tip.uses_prev_u  # the default, kept through the file
    with torch.no_grad():
        torch.testing.assert_close(back.shape(x, u, u_prev=up), models.shape(x, u, u_prev=up))
        torch.testing.assert_close(
            back.tip.members(x[:, :3] * 1e-3, u, u_prev=up), models.tip.members(x[:, :3] * 1e-3, u, u_prev=up)
        )
    assert back.shape.n_ensemble == models.shape.n_ensemble == 3
    assert back.meta["node_config"]["n_ensemble"] == 3
    blob = torch.load(path, weights_only=True)
    for old_version in (1, 7):  # version 1 is the single-MLP format
        old = dict(
            blob,
            meta_json=blob["meta_json"].replace(
                f'"schema_version": {node.CHECKPOINT_VERSION}', f'"schema_version": {old_version}'
            ),
        )
        torch.save(old, tmp_path / "old.pt")
        with pytest.raises(checkpoint.CheckpointError, match="Train again"):
            node.load_selfmodels(tmp_path / "old.pt")
    # weights that do not fit the config are refused, not half-loaded
    bad = dict(blob, meta_json=blob["meta_json"].replace('"n_ensemble": 3', '"n_ensemble": 2'))
    torch.save(bad, tmp_path / "bad.pt")
    with pytest.raises(checkpoint.CheckpointError, match="does not match"):
        node.load_selfmodels(tmp_path / "bad.pt")


@pytest.mark.parametrize("which", ["shape", "tip"])
def test_jacobian_modes_agree(trained, small_dataset, which):
    models, _ = trained
    model = getattr(models, which)
    x = (small_dataset.shape_t0 if which == "shape" else small_dataset.tip_t0)[17]
    u = small_dataset.u[17]
    _, j_fd = model_jacobian(model, x, u, "fd", delta_u=1e-2)
    p_ex, j_ex = model_jacobian(model, x, u, "exact")
    p_fn, j_fn = model_jacobian(model, x, u, "func")
    scale = np.abs(j_fn).max()
    assert scale > 0
    np.testing.assert_allclose(j_ex, j_fn, atol=1e-4 * scale)  # both exact
    np.testing.assert_allclose(j_fd, j_fn, atol=2e-2 * scale)  # O(Δu²) and float32 round-off
    np.testing.assert_allclose(p_ex, p_fn, rtol=1e-5, atol=1e-5)


def test_damped_pinv_matches_pinv_when_well_conditioned():
    rng = np.random.default_rng(0)
    for shape in ((24, 6), (3, 6)):
        j = rng.normal(size=shape) * 10
        np.testing.assert_allclose(damped_pinv(j, 1e-6), np.linalg.pinv(j), atol=1e-6)
