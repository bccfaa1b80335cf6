"""The evaluation cache under concurrent runs: every run succeeds and each entry is built once."""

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
