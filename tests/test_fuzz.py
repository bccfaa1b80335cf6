"""Fuzzing every input family a user or a file can get wrong: env actions, simulator config,
hardware calibration, datasets and checkpoints on disk.

Each case draws random bad (and some good) inputs from a seeded generator. What must hold for
every draw: the input is either accepted, or refused with the family's documented error (never
another exception type), and nothing is left broken (the env still steps; a file that loads has
exactly the content that was written).
"""

import json
import math

import numpy as np
import pytest
import torch

from continuum_bench.checkpoint import CheckpointError, tensors_digest
from continuum_bench.envs.env import TendonRobotEnv
from continuum_bench.envs.hardware.calibration import CalibrationError, from_dict, template
from continuum_bench.envs.mujoco_backend import SimConfig
from continuum_bench.selfmodel import dataset, node, training

DRAWS = 40
JUNK = [
    None,
    True,
    False,
    -1,
    0,
    0.5,
    1e300,
    -1e300,
    math.nan,
    math.inf,
    -math.inf,
    "",
    "x",
    "1",
    [],
    [1],
    {},
    {"a": 1},
]


def _junk(rng):
    return JUNK[rng.integers(len(JUNK))]


@pytest.fixture(scope="module")
def env():
    e = TendonRobotEnv(obs_mode="projected")
    yield e
    e.close()


def _random_action(rng):
    kind = rng.integers(6)
    if kind == 0:
        return rng.uniform(-3, 3, rng.integers(0, 9))  # wrong length
    if kind == 1:
        a = rng.uniform(-1, 1, 6)
        a[rng.integers(6)] = rng.choice([np.nan, np.inf, -np.inf])
        return a
    if kind == 2:
        return [_junk(rng) for _ in range(6)]
    if kind == 3:
        return rng.uniform(-1e6, 1e6, 6)  # out of range: clipped, documented
    if kind == 4:
        return rng.uniform(-1, 1, (2, 3))
    return rng.uniform(-1, 1, 6).astype(rng.choice([np.float16, np.float32, np.int64, np.complex64]))


def test_fuzzed_actions_are_applied_or_refused_and_the_env_stays_usable(env):
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    refused = 0
    for _ in range(DRAWS):
        action = _random_action(rng)
        try:
            obs, *_ = env.step(action)
        except ValueError:
            refused += 1
        else:
            assert np.isfinite(obs["shape"]).all() and np.all(np.abs(obs["u"]) <= 1.0)
        obs, *_ = env.step(np.zeros(6))  # still usable after every draw
        assert np.isfinite(obs["shape"]).all()
    assert 0 < refused < DRAWS  # the draws exercise both outcomes


def test_fuzzed_sim_configs_are_accepted_valid_or_refused():
    rng = np.random.default_rng(1)
    names = ("control_dt_s", "image_noise_std", "tip_noise_std_m", "cable_friction", "render")
    for _ in range(DRAWS):
        name = names[rng.integers(len(names))]
        value = _junk(rng)
        try:
            cfg = SimConfig(**{name: value})
        except ValueError:
            continue
        v = getattr(cfg, name)
        if name in ("cable_friction", "render"):
            assert isinstance(v, bool)
        else:
            assert not isinstance(v, bool) and math.isfinite(v) and v >= 0 and (name != "control_dt_s" or v > 0)


def _leaves(d, path=()):
    """Every (path, value) leaf of a JSON-like tree."""
    if isinstance(d, dict):
        for k, v in d.items():
            yield from _leaves(v, (*path, k))
    elif isinstance(d, list):
        for i, v in enumerate(d):
            yield from _leaves(v, (*path, i))
    else:
        yield path, d


def test_fuzzed_calibration_files_load_valid_or_name_the_problem():
    rng = np.random.default_rng(2)
    base = json.loads(json.dumps(template().to_dict()))
    leaves = [p for p, _ in _leaves(base) if p[-1] not in ("notes", "schema")]
    accepted = 0
    for _ in range(DRAWS):
        d = json.loads(json.dumps(base))
        path = leaves[rng.integers(len(leaves))]
        node_ = d
        for k in path[:-1]:
            node_ = node_[k]
        node_[path[-1]] = _junk(rng)
        try:
            cal = from_dict(d)
        except CalibrationError as exc:
            assert str(exc)  # says what is wrong
            continue
        accepted += 1
        assert from_dict(cal.to_dict()) == cal  # what loads, round-trips
    assert accepted < DRAWS


@pytest.fixture(scope="module")
def small_files(tmp_path_factory):
    """A saved dataset and a saved (barely trained) self-model checkpoint."""
    d = tmp_path_factory.mktemp("fuzz")
    ds = dataset.collect(dataset.CollectConfig(n_samples=16, seed=4, obs_mode="projected"), progress=False)
    data = dataset.save(ds, d / "d.npz")
    models, _ = training.train_selfmodels(ds, node.NodeConfig(epochs=2, n_ensemble=1, hidden=8), progress=False)
    ckpt = node.save_selfmodels(models, d / "m.pt")
    return data, ckpt


def _flip_bytes(src, dst, rng, n):
    blob = bytearray(src.read_bytes())
    for i in rng.integers(0, len(blob), n):
        blob[i] ^= 1 << int(rng.integers(8))
    dst.write_bytes(bytes(blob))


def test_corrupted_datasets_are_refused_or_load_unchanged(small_files, tmp_path):
    data, _ = small_files
    good = dataset.load(data)
    rng = np.random.default_rng(3)
    for i in range(DRAWS):
        bad = tmp_path / f"d{i}.npz"
        _flip_bytes(data, bad, rng, int(rng.integers(1, 4)))
        try:
            ds = dataset.load(bad)
        except dataset.DatasetError:
            continue
        for name in dataset.ARRAYS:  # the zip's CRCs catch flipped array bytes
            np.testing.assert_array_equal(getattr(ds, name), getattr(good, name))


def test_corrupted_checkpoints_are_refused_or_load_the_same_weights(small_files, tmp_path):
    _, ckpt = small_files
    good = node.load_selfmodels(ckpt)
    digest = tensors_digest({"shape": good.shape.state_dict(), "tip": good.tip.state_dict()})
    rng = np.random.default_rng(4)
    refused = 0
    for i in range(DRAWS):
        bad = tmp_path / f"m{i}.pt"
        _flip_bytes(ckpt, bad, rng, int(rng.integers(1, 4)))
        try:
            sm = node.load_selfmodels(bad)
        except CheckpointError:
            refused += 1
            continue
        assert tensors_digest({"shape": sm.shape.state_dict(), "tip": sm.tip.state_dict()}) == digest
    assert refused > 0
    blob = torch.load(ckpt, weights_only=True)
    for key in ("shape", "tip"):  # a finite, well-formed but altered weight is caught by its sha256
        name = next(iter(blob[key]))
        altered = {**blob, key: {**blob[key], name: blob[key][name] * 1.001}}
        torch.save(altered, tmp_path / "altered.pt")
        with pytest.raises(CheckpointError, match="sha256"):
            node.load_selfmodels(tmp_path / "altered.pt")
