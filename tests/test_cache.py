"""The evaluation cache under concurrent runs: every run succeeds and each entry is built once; the robot's
MJCF hash in the names and keys of another robot's entries."""

import dataclasses
import os
import subprocess
import sys

SCRIPT = """
import sys
import torch
torch.set_num_threads(1)
from continuum_bench.harness.cache import ensure_selfmodels
from continuum_bench.harness.evaluate import EvalConfig
cfg = EvalConfig(cache_dir=sys.argv[1], n_samples=60, node_epochs=15)
models, path = ensure_selfmodels(cfg, log=lambda line: print(line, flush=True))
print("PATH", path)
"""


def test_two_runs_on_one_empty_cache_both_succeed_and_train_once(tmp_path):
    cache = str(tmp_path / "cache")
    runs = [
        subprocess.Popen(
            [sys.executable, "-c", SCRIPT, cache],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")},
        )
        for _ in range(2)
    ]
    outs = [r.communicate(timeout=300)[0] for r in runs]
    assert [r.returncode for r in runs] == [0, 0], outs
    logs = "\n".join(outs)
    assert logs.count("self-models: trained") == 1 and logs.count("self-models: cache hit") == 1, logs
    assert logs.count("dataset: collected") == 1, logs
    paths = {line.split(" ", 1)[1] for line in logs.splitlines() if line.startswith("PATH ")}
    assert len(paths) == 1  # both use the one cache entry


def test_cache_names_and_keys_carry_the_robot_hash_so_another_robot_never_reuses_them(tmp_path, monkeypatch):
    from continuum_bench.assets.generate import write_assets
    from continuum_bench.assets.params import RobotParams
    from continuum_bench.harness import cache
    from continuum_bench.harness.evaluate import EvalConfig
    from continuum_bench.selfmodel.node import CHECKPOINT_VERSION, NodeConfig

    cfg = dataclasses.replace(EvalConfig(), cache_dir=str(tmp_path))
    committed = cache.robot_sha256()
    assert cache.dataset_path(cfg).name == f"dataset_v2_n1000_seed0_mjcf{committed[:10]}.npz"
    committed_key = cache.entry_key(NodeConfig(seed=0), CHECKPOINT_VERSION, cfg)
    write_assets(tmp_path, RobotParams(joint_placement="link_start"))  # the chain before node_centred
    other = cache.robot_sha256(tmp_path / "scene.xml")
    assert other != committed
    monkeypatch.setattr(cache, "robot_sha256", lambda scene_path=None: other)
    assert cache.dataset_path(cfg).name == f"dataset_v2_n1000_seed0_mjcf{other[:10]}.npz"
    assert cache.entry_key(NodeConfig(seed=0), CHECKPOINT_VERSION, cfg) != committed_key
    # an edit of the included robot.xml changes the hash too
    (tmp_path / "robot.xml").write_text((tmp_path / "robot.xml").read_text().replace("0.04", "0.05", 1))
    monkeypatch.undo()
    assert cache.robot_sha256(tmp_path / "scene.xml") != other
