"""DVIK baseline: dataset image fields, the network, training, checkpoints, the controller, the CLI."""

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
import torch

from continuum_bench.baselines import dvik, dvik_data
from continuum_bench.checkpoint import CheckpointError, config_from_dict
from continuum_bench.selfmodel import dataset

TINY = dvik.DvikConfig(channels=(4, 8, 8, 8), epochs=2, pairs_per_epoch=64, batch_size=16, val_pairs=32, seed=0)


@pytest.fixture(scope="module")
def image_dataset():
    return dataset.collect(
        dataset.CollectConfig(n_samples=60, seed=5, obs_mode="image", episode_length=30), progress=False
    )


def _synthetic_dataset(n=120, seed=0):
    """Frames whose bright bar position encodes u[0] and u[1]: learnable in a few hundred steps."""
    rng = np.random.default_rng(seed)
    a, b = np.repeat(rng.uniform(-1, 1, (2, n // 2)), 2, axis=1)  # every command held twice
    u = np.stack([a, b, 0.5 * a, 0.5 * b, -a, -b], axis=1).astype(np.float32)
    imgs = np.full((n, dataset.IMAGE_PX, dataset.IMAGE_PX), 255, np.uint8)
    for i in range(n):
        r = int(64 + 40 * u[i, 0])
        c = int(64 + 40 * u[i, 1])
        imgs[i, r - 3 : r + 3, :] = 0
        imgs[i, :, c - 3 : c + 3] = 0
    z = lambda k: np.zeros((n, k), np.float32)  # noqa: E731
    return dataset.Dataset(
        shape_t0=z(24),
        shape_t1=z(24),
        tip_t0=z(3),
        tip_t1=z(3),
        u=u,
        episode=np.repeat(np.arange(2), n // 2).astype(np.int32),
        meta={
            "schema": dataset.SCHEMA,
            "schema_version": dataset.SCHEMA_VERSION,
            "images": {"view": "view1"},
            "control_dt_s": 0.05,
        },
        view1_t0=np.roll(imgs, 1, axis=0),
        view1_t1=imgs,
    )


# -- dataset images -------------------------------------------------------------------------------
def test_small_gray_is_block_mean_luma():
    img = np.zeros((256, 256, 3), np.uint8)
    img[:2, :2] = [255, 0, 0]  # one 2x2 block of pure red
    img[2:4, :2, 1] = [[255, 255], [0, 0]]  # half-green block
    g = dataset.small_gray(img)
    assert g.shape == (128, 128) and g.dtype == np.uint8
    assert g[0, 0] == round(0.299 * 255) and g[1, 0] == round(0.587 * 255 / 2) and g[5, 5] == 0
    assert dataset.small_gray(np.stack([img, img])).shape == (2, 128, 128)
    with pytest.raises(ValueError, match="integer block"):
        dataset.small_gray(np.zeros((200, 200, 3), np.uint8))


def test_collect_stores_view1_frames_and_roundtrips(image_dataset, tmp_path):
    ds = image_dataset
    assert ds.has_images and ds.view1_t0.shape == (60, 128, 128) and ds.view1_t0.dtype == np.uint8
    assert ds.meta["images"]["view"] == "view1" and ds.meta["schema_version"] == 2
    same = ds.episode[1:] == ds.episode[:-1]
    np.testing.assert_array_equal(ds.view1_t1[:-1][same], ds.view1_t0[1:][same])  # consecutive frames
    assert (ds.view1_t0 < 100).any() and (ds.view1_t0 > 200).any()  # dark robot on a bright backdrop
    back = dataset.load(dataset.save(ds, tmp_path / "img.npz"))
    np.testing.assert_array_equal(back.view1_t1, ds.view1_t1)
    sub = ds.subset(np.arange(10))
    assert sub.view1_t0.shape == (10, 128, 128)

    z = dict(np.load(tmp_path / "img.npz"))
    bad = dict(z, view1_t1=z["view1_t1"][:, :64])
    np.savez(tmp_path / "bad_shape.npz", **bad)
    with pytest.raises(dataset.DatasetError, match="view1_t1"):
        dataset.load(tmp_path / "bad_shape.npz")
    one = {k: v for k, v in z.items() if k != "view1_t0"}
    np.savez(tmp_path / "one.npz", **one)
    with pytest.raises(dataset.DatasetError, match="not all"):
        dataset.load(tmp_path / "one.npz")
    meta = json.loads(str(z["meta_json"]))
    meta["schema_version"] = 1
    np.savez(tmp_path / "v1.npz", **dict(z, meta_json=np.array(json.dumps(meta))))
    with pytest.raises(dataset.DatasetError, match="version 1.*collect it again"):
        dataset.load(tmp_path / "v1.npz")


def test_projected_dataset_has_no_images_and_dvik_refuses_it():
    ds = dataset.collect(dataset.CollectConfig(n_samples=5, seed=1, obs_mode="projected"), progress=False)
    assert not ds.has_images and ds.view1_t0 is None and ds.meta["images"] is None
    with pytest.raises(dvik.DvikError, match="image mode"):
        dvik_data.frames_from_dataset(ds)


# -- network --------------------------------------------------------------------------------------
def test_network_output_shape_bounds_and_tiling_equivalence():
    net = dvik.DvikNet(TINY)
    torch.manual_seed(0)
    x = torch.rand(3, 2, 128, 128)
    u = torch.rand(3, 6) * 2 - 1
    with torch.no_grad():
        net.fc.weight.mul_(100.0)  # drive tanh into saturation: outputs must stay in [-1, 1]
        out = net(x, u)
        assert out.shape == (3, 6) and out.abs().max() <= 1.0
        torch.testing.assert_close(out, net.forward_tiled(x, u), atol=1e-5, rtol=1e-4)
        # the actuation channels matter
        assert (net(x, u) - net(x, -u)).abs().max() > 1e-4


def test_frames_and_pairs(image_dataset):
    cfg = replace(TINY, val_fraction=0.2)
    fr = dvik_data.frames_from_dataset(image_dataset, cfg)
    n_ep = len(np.unique(image_dataset.episode))
    assert len(fr.images) == len(image_dataset) + n_ep  # t+ frames plus the reset pose of each episode
    np.testing.assert_array_equal(fr.u[-n_ep:], 0.0)
    held = np.r_[False, np.abs(np.diff(image_dataset.u, axis=0)).max(1) <= 1e-7]
    np.testing.assert_array_equal(
        fr.settled[: len(image_dataset)], held & np.r_[False, np.diff(image_dataset.episode) == 0]
    )
    assert fr.val.sum() == 12 and not fr.val[-n_ep:].any()
    rng = np.random.default_rng(0)
    pool = np.flatnonzero(~fr.val)
    cur, goal = dvik_data.draw_pairs(
        fr, pool, 4000, rng, replace(cfg, same_pair_fraction=0.2, settled_goal_fraction=0.5, near_goal_fraction=0.0)
    )
    assert set(cur) <= set(pool) and set(goal) <= set(pool)
    assert 0.15 < (cur == goal).mean() < 0.3
    settled_share = fr.settled[goal[cur != goal]].mean()
    assert settled_share > 0.45  # half the goals are drawn from the settled frames, plus chance hits
    far = np.abs(fr.u[cur] - fr.u[goal]).max(1).mean()
    cur, goal = dvik_data.draw_pairs(
        fr, pool, 4000, rng, replace(cfg, same_pair_fraction=0.0, near_goal_fraction=0.99, near_goal_k=3)
    )
    near = np.abs(fr.u[cur] - fr.u[goal]).max(1)
    assert (cur != goal).mean() > 0.98 and near.mean() < 0.5 * far  # near goals: among the 3 closest commands
    d = np.abs(fr.u[pool][:, None] - fr.u[pool][None]).max(-1)
    np.fill_diagonal(d, np.inf)
    third = np.sort(d, axis=1)[:, 2]
    pos = {f: i for i, f in enumerate(pool)}
    assert np.mean([near[j] <= third[pos[c]] + 1e-6 for j, c in enumerate(cur)]) > 0.98


def test_augment_shifts_current_and_goal_together():
    rng, gen = np.random.default_rng(0), torch.Generator().manual_seed(0)
    img = np.zeros((5, 128, 128), np.float32)
    img[:, 60:64, 40:44] = 1.0
    cfg = replace(TINY, shift_px=6, occlusion_prob=0.0, noise_std_max=0.0)
    x = dvik_data.augment(img, img, rng, cfg, gen).numpy()
    assert x.shape == (5, 2, 128, 128)
    np.testing.assert_array_equal(x[:, 0], x[:, 1])  # same shift for the pair
    moved = [np.argwhere(x[i, 0] > 0.5)[0] for i in range(5)]
    assert any(tuple(m) != (60, 40) for m in moved)
    cfg = replace(TINY, shift_px=0, occlusion_prob=0.999, noise_std_max=0.0)
    x = dvik_data.augment(img, img, rng, cfg, gen).numpy()
    assert (x[:, 0] != img).any() and np.array_equal(x[:, 1], img)  # occlusion on the current image only
    cfg = replace(TINY, shift_px=0, occlusion_prob=0.0, noise_std_max=0.05)
    x = dvik_data.augment(img, img, rng, cfg, gen).numpy()
    assert (x[:, 0] != x[:, 1]).any() and x.min() >= 0.0 and x.max() <= 1.0  # independent noise, clipped


# -- training and checkpoints ----------------------------------------------------------------------
@pytest.fixture(scope="module")
def trained_synthetic():
    torch.set_num_threads(1)
    ds = _synthetic_dataset()
    cfg = replace(TINY, epochs=12, pairs_per_epoch=128, lr=3e-3, shift_px=1, occlusion_prob=0.0, noise_std_max=0.01)
    return dvik.train_dvik(ds, cfg, progress=False), ds


def test_training_reduces_loss(trained_synthetic):
    (net, meta), _ = trained_synthetic
    h = meta["report"]["history"]
    assert np.mean(h["train_mse"][-3:]) < 0.6 * h["train_mse"][0]
    # predicting 0 gives about half the hold error here; the net must read the goal image to beat it
    assert meta["report"]["val_mse"] < 0.4 * meta["report"]["val_hold_mse"]


def test_training_is_seeded():
    ds = _synthetic_dataset(n=40)
    cfg = replace(TINY, epochs=1, pairs_per_epoch=32)
    a, _ = dvik.train_dvik(ds, cfg, progress=False)
    b, _ = dvik.train_dvik(ds, cfg, progress=False)
    c, _ = dvik.train_dvik(ds, replace(cfg, seed=1), progress=False)
    assert torch.equal(a.fc.weight, b.fc.weight) and not torch.equal(a.fc.weight, c.fc.weight)


def test_checkpoint_roundtrip_and_refusals(trained_synthetic, tmp_path):
    (net, meta), ds = trained_synthetic
    path = dvik.save_dvik(net, tmp_path / "dvik.pt")
    assert json.loads(path.with_suffix(".json").read_text())["schema"] == dvik.CHECKPOINT_SCHEMA
    torch.load(path, weights_only=True)  # plain tensors and strings only
    ctrl = dvik.load_dvik(path)
    assert isinstance(ctrl, dvik.DvikController) and ctrl.cfg == net.config
    saved = json.loads(path.with_suffix(".json").read_text())
    assert ctrl.checkpoint == {"path": str(path), "sha256": saved["sha256"], "config": saved["dvik_config"]}
    x, u = torch.rand(2, 2, 128, 128), torch.zeros(2, 6)
    with torch.no_grad():
        torch.testing.assert_close(ctrl.model(x, u), net(x, u))
    assert dvik.load_dvik(path, beta=0.7).cfg.beta == 0.7

    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        dvik.load_dvik(tmp_path / "junk.pt")
    torch.save({"state_dict": {}}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not a continuum_bench DVIK checkpoint"):
        dvik.load_dvik(tmp_path / "other.pt")
    blob = torch.load(path, weights_only=True)
    m = json.loads(blob["meta_json"])
    torch.save(dict(blob, meta_json=json.dumps(dict(m, schema_version=99))), tmp_path / "v99.pt")
    with pytest.raises(CheckpointError, match="version 99.*train dvik"):
        dvik.load_dvik(tmp_path / "v99.pt")
    m["dvik_config"]["channels"] = [4, 8, 8, 16]
    torch.save(dict(blob, meta_json=json.dumps(m)), tmp_path / "mismatch.pt")
    with pytest.raises(CheckpointError, match="do not match"):
        dvik.load_dvik(tmp_path / "mismatch.pt")
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        dvik.load_dvik(tmp_path / "missing.pt")


# -- controller -----------------------------------------------------------------------------------
class _ConstNet(torch.nn.Module):
    def __init__(self, value):
        super().__init__()
        self.value = torch.as_tensor(value, dtype=torch.float32)
        self.config = dvik.DvikConfig(beta=0.25)
        self.seen = []

    def forward(self, images, u):
        self.seen.append((images.clone(), u.clone()))
        return self.value.expand(images.shape[0], 6)


def _obs(u, goal=True):
    rng = np.random.default_rng(0)
    imgs = rng.integers(0, 256, (2, 256, 256, 3), dtype=np.uint8)
    return {"images": imgs, "goal_images": imgs[::-1].copy() if goal else None, "u": np.asarray(u, np.float32)}


def test_controller_low_pass_and_clipping():
    net = _ConstNet([2.0, -2.0, 0.5, 0.0, 1.0, -1.0])  # outside [-1, 1] on purpose
    ctrl = dvik.DvikController(net, net.config)
    assert ctrl.needs_images is True
    obs = _obs(np.zeros(6))
    a, state = ctrl.predict(obs)
    assert state is None and a.shape == (6,)
    np.testing.assert_allclose(a, 0.25 * np.array([2.0, -2.0, 0.5, 0.0, 1.0, -1.0]), atol=1e-6)
    u = a.astype(np.float64)
    for _ in range(40):
        a, _ = ctrl.predict(dict(obs, u=a))
        u = np.clip(u + 0.25 * (net.value.numpy() - u), -1, 1)
        np.testing.assert_allclose(a, u, atol=1e-6)
    np.testing.assert_allclose(a, [1.0, -1.0, 0.5, 0.0, 1.0, -1.0], atol=1e-4)  # clipped at the bounds
    # the net saw view 1 of current and goal through small_gray, and the held command
    images, u_in = net.seen[0]
    np.testing.assert_allclose(images[0, 0].numpy(), dvik.to_input(dataset.small_gray(obs["images"][0])))
    np.testing.assert_allclose(images[0, 1].numpy(), dvik.to_input(dataset.small_gray(obs["goal_images"][0])))
    np.testing.assert_array_equal(u_in[0].numpy(), 0.0)
    ctrl.reset()
    a, _ = ctrl.predict(_obs(np.full(6, 0.8)))  # after reset the filter starts from the held command
    np.testing.assert_allclose(a, np.clip(0.8 + 0.25 * (net.value.numpy() - 0.8), -1, 1), atol=1e-6)


def test_controller_refuses_tracking_without_goal_images():
    ctrl = dvik.DvikController(_ConstNet(np.zeros(6)))
    with pytest.raises(ValueError, match="DVIK needs a static goal image; it cannot do tracking"):
        ctrl.predict(_obs(np.zeros(6), goal=False))


def test_config_validation():
    with pytest.raises(ValueError, match="beta"):
        dvik.DvikConfig(beta=0.0)
    with pytest.raises(ValueError, match="image_px"):
        dvik.DvikConfig(image_px=64)
    assert config_from_dict(dvik.DvikConfig, json.loads(json.dumps(dvik.DvikConfig().__dict__))) == dvik.DvikConfig()


# -- CLI ------------------------------------------------------------------------------------------
def test_cli_train_dvik_help():
    out = subprocess.run(
        [sys.executable, "-m", "continuum_bench.harness.cli", "train", "dvik", "--help"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    for flag in ("--data", "--out", "--epochs", "--seed"):
        assert flag in out


def test_cli_train_dvik_runs(tmp_path):
    from continuum_bench.harness import cli

    dataset.save(_synthetic_dataset(n=40), tmp_path / "ds.npz")
    rc = cli.main(
        [
            "train",
            "dvik",
            "--data",
            str(tmp_path / "ds.npz"),
            "--out",
            str(tmp_path / "d.pt"),
            "--epochs",
            "1",
            "--seed",
            "3",
            "--pairs-per-epoch",
            "16",
        ]
    )
    assert rc == 0
    ctrl = dvik.load_dvik(tmp_path / "d.pt")
    assert ctrl.cfg.seed == 3 and ctrl.cfg.epochs == 1
