"""The typed boundaries: the Controller protocol, the backend protocols, checkpoint and config I/O."""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import pytest
import torch

from continuum_bench import checkpoint
from continuum_bench.contracts import N_INPUTS, SHAPE_DIM, TIP_DIM, Controller, input_array
from continuum_bench.envs.backend import Backend, SimBackend, is_sim_backend


@pytest.fixture(scope="module")
def proj_env():
    from continuum_bench.envs.env import TendonRobotEnv

    env = TendonRobotEnv(obs_mode="projected")
    yield env
    env.close()


def _untrained_models():
    from continuum_bench.selfmodel import node

    cfg = node.NodeConfig(hidden=8, n_ensemble=2, epochs=1)
    return node.SelfModels(
        node.NodeModel(SHAPE_DIM, cfg).eval(), node.NodeModel(TIP_DIM, cfg).eval(), {"control_dt_s": 0.05}
    )


def test_every_model_free_contender_is_a_controller_with_a_unique_name(proj_env):
    from continuum_bench.harness.contenders import CONTROLLERS, make_controller

    names = []
    for name, spec in CONTROLLERS.items():
        if name in ("dvik", "sac", "ppo"):
            continue  # need trained checkpoints; their classes are checked below
        c = make_controller(name, _untrained_models() if spec.uses_selfmodels else None, proj_env)
        assert isinstance(c, Controller), name
        assert c.name == name
        names.append(c.name)
    assert len(set(names)) == len(names)


def test_baseline_controller_classes_satisfy_the_protocol():
    from continuum_bench.baselines.dvik import DvikConfig, DvikController, DvikNet
    from continuum_bench.baselines.rl import RlController
    from continuum_bench.control.hybrid import HybridController

    dvik = DvikController(DvikNet(DvikConfig()))
    rl = RlController(model=None, name="sac")
    hybrid = HybridController(_untrained_models())
    for c in (dvik, rl, hybrid):
        assert isinstance(c, Controller)
    assert len({dvik.name, rl.name, hybrid.name, "node", "oracle", "broyden"}) == 6


def test_sb3_signature_passes_the_state_through(proj_env):
    from continuum_bench.harness.contenders import make_controller

    ctl = make_controller("node", _untrained_models(), proj_env)
    obs, _ = proj_env.reset(seed=0)
    inp = {"shape": obs["shape"], "tip": obs["tip"], "u": obs["u"], "shape_ref": obs["shape"], "tip_ref": obs["tip"]}
    action, state = ctl.predict(inp, state="s", episode_start=np.array([True]), deterministic=True)
    assert action.shape == (N_INPUTS,) and state == "s"


def test_input_array_refuses_wrong_sizes_and_non_finite_numbers():
    assert input_array({}, "tip", 3) is None
    assert np.array_equal(input_array({"tip": [1, 2, 3]}, "tip", 3), [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="3 finite numbers"):
        input_array({"tip": [1, 2]}, "tip", 3)
    with pytest.raises(ValueError, match="finite"):
        input_array({"tip": [1, np.nan, 3]}, "tip", 3)


def test_backends_implement_their_protocols(physics_backend):
    assert isinstance(physics_backend, Backend) and isinstance(physics_backend, SimBackend)
    assert is_sim_backend(physics_backend)


def test_sim_state_restores_exactly(physics_backend):
    b = physics_backend
    b.reset(0)
    for _ in range(3):
        b.apply(np.full(N_INPUTS, 0.4))
    saved = b.save_state()
    b.apply(np.full(N_INPUTS, -0.6))
    after_one = b.ground_truth()["backbone_m"].copy()
    b.restore_state(saved)
    b.apply(np.full(N_INPUTS, -0.6))
    np.testing.assert_array_equal(b.ground_truth()["backbone_m"], after_one)


# -- checkpoint I/O ----------------------------------------------------------------------------
META = {"schema": "continuum_bench.test", "schema_version": 2}


def _save(path):
    state = {"w": torch.arange(6, dtype=torch.float32).reshape(2, 3), "n": torch.tensor(3)}
    return checkpoint.save_torch(path, META, {"net": state})


def _load(path):
    return checkpoint.load_torch(
        path, schema="continuum_bench.test", version=2, parts=("net",), hint="make a new one", label="test"
    )


def test_checkpoint_round_trip_writes_a_sidecar_and_no_temporary_files(tmp_path):
    path = _save(tmp_path / "a.pt")
    meta, states = _load(path)
    assert meta["schema_version"] == 2 and len(meta["sha256"]) == 64
    assert torch.equal(states["net"]["w"], torch.arange(6, dtype=torch.float32).reshape(2, 3))
    assert json.loads(path.with_suffix(".json").read_text())["sha256"] == meta["sha256"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "a.pt"]


def test_altered_or_non_finite_weights_are_refused(tmp_path):
    path = _save(tmp_path / "a.pt")
    blob = torch.load(path, weights_only=True)
    blob["net"]["w"][0, 0] += 0.5
    torch.save(blob, tmp_path / "flipped.pt")
    with pytest.raises(checkpoint.CheckpointError, match="do not match their sha256.*make a new one"):
        _load(tmp_path / "flipped.pt")
    blob["net"]["w"][0, 0] = float("nan")
    torch.save(blob, tmp_path / "nan.pt")
    with pytest.raises(checkpoint.CheckpointError, match="NaN or inf"):
        _load(tmp_path / "nan.pt")


@pytest.mark.parametrize(
    "meta_json, message",
    [
        ("{not json", "unreadable metadata"),
        ("[1, 2]", "not a JSON object"),
        (json.dumps({"schema": "continuum_bench.test", "schema_version": 1}), "version 1"),
        (json.dumps({"schema": "other", "schema_version": 2}), "schema 'other'"),
    ],
)
def test_bad_metadata_gives_a_checkpoint_error(tmp_path, meta_json, message):
    path = _save(tmp_path / "a.pt")
    blob = torch.load(path, weights_only=True)
    blob["meta_json"] = meta_json
    torch.save(blob, tmp_path / "bad.pt")
    with pytest.raises(checkpoint.CheckpointError, match=message):
        _load(tmp_path / "bad.pt")


def test_pickled_objects_and_foreign_files_are_refused(tmp_path):
    torch.save({"meta_json": json.dumps(META), "net": {"w": torch.zeros(1)}, "code": _Pickled()}, tmp_path / "p.pt")
    with pytest.raises(checkpoint.CheckpointError, match="holds pickled objects, which are refused"):
        _load(tmp_path / "p.pt")
    (tmp_path / "junk.pt").write_bytes(b"junk")
    with pytest.raises(checkpoint.CheckpointError, match="not a torch file"):
        _load(tmp_path / "junk.pt")
    with pytest.raises(checkpoint.CheckpointError, match="no such checkpoint"):
        _load(tmp_path / "missing.pt")


class _Pickled:
    pass


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "x.json"
    checkpoint.write_json(path, {"a": 1})

    def boom(tmp):
        tmp.write_text("half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        checkpoint.atomic_write(path, boom)
    assert json.loads(path.read_text()) == {"a": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["x.json"]


@dataclass(frozen=True, kw_only=True)
class _Inner:
    k: int = 1


@dataclass(frozen=True, kw_only=True)
class _Cfg:
    channels: tuple[int, ...] = (1, 2)
    maybe: tuple[float, float] | None = None
    inner: _Inner = _Inner()
    x: float = 0.0

    def __post_init__(self):
        if self.x < 0:
            raise ValueError("x must be >= 0")


def test_config_from_dict_restores_tuples_and_nested_configs_and_refuses_bad_input():
    cfg = _Cfg(channels=(3, 4), maybe=(1.0, 2.0), inner=_Inner(k=5), x=2.0)
    from dataclasses import asdict

    assert checkpoint.config_from_dict(_Cfg, json.loads(json.dumps(asdict(cfg)))) == cfg
    with pytest.raises(checkpoint.CheckpointError, match="unknown _Cfg fields"):
        checkpoint.config_from_dict(_Cfg, {"nope": 1})
    with pytest.raises(checkpoint.CheckpointError, match="rejects"):
        checkpoint.config_from_dict(_Cfg, {"x": -1.0})
    with pytest.raises(checkpoint.CheckpointError, match="JSON object"):
        checkpoint.config_from_dict(_Cfg, [1, 2])


def test_runner_refuses_an_object_that_is_not_a_controller(proj_env):
    from continuum_bench.envs.tasks import TaskConfig, regulation_tasks
    from continuum_bench.harness.runner import run_episode

    inst = regulation_tasks(proj_env, np.random.default_rng(0), 1, TaskConfig(regulation_duration_s=0.1))[0]

    class OnlyPredict:
        def predict(self, obs, deterministic=True):
            return obs["u"], None

    with pytest.raises(TypeError, match="not a Controller.*BaseController"):
        run_episode(proj_env, OnlyPredict(), inst, seed=0, progress=False)
