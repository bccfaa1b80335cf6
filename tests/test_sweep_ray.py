"""`continuum-bench sweep` end to end on Ray: embedded, against a separately started cluster, interrupted and resumed.

The cells are the oracle and the Broyden controller (nothing to train) on one short regulation
instance, so each takes seconds.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from continuum_bench.harness.cli import main

QUICK = [
    "--tasks",
    "regulation",
    "--episodes",
    "regulation=1",
    "--task-option",
    "regulation_duration_s=1.5,settle_steps=10,average_frames=2",
    "--progress-interval-s",
    "5",
]


def _cells(out: Path) -> dict:
    return {p.stem: json.loads(p.read_text()) for p in (out / "cells").glob("*.json")}


def test_failed_cell_is_recorded_and_a_rerun_runs_only_missing_cells(tmp_path, capsys):
    out, cache = tmp_path / "out", tmp_path / "cache"
    args = ["sweep", "--seeds", "0", "--controllers", "oracle,dvik", *QUICK, "--out", str(out), "--cache", str(cache)]
    args += ["--checkpoint", f"dvik={tmp_path / 'missing.pt'}", "--workers", "2"]
    assert main(args) == 1  # a failed cell: exit status 1, the others done
    cells = _cells(out)
    assert cells["seed0__nominal__regulation__oracle"]["status"] == "ok"
    failed = cells["seed0__nominal__regulation__dvik"]
    assert failed["status"] == "failed" and "no such DVIK checkpoint" in failed["error"]
    assert "CheckpointError" in failed["traceback"]
    table = (out / "results.csv").read_text()
    assert len(table.splitlines()) == 2  # header + the oracle's episode
    assert "seed0__nominal__regulation__dvik" in (out / "report.md").read_text()
    assert "failed" in (out / "cells.csv").read_text()
    capsys.readouterr()

    assert main([*args, "--no-retry-failed"]) == 1  # nothing left to run
    assert "0 to run" in capsys.readouterr().out
    (out / "cells" / "seed0__nominal__regulation__oracle.json").unlink()
    assert main([*args, "--no-retry-failed"]) == 1
    printed = capsys.readouterr().out
    assert "1 finished earlier" in printed and "1 to run" in printed
    assert (out / "results.csv").read_text() == table  # the same numbers again
    assert main([*args, "--episodes", "regulation=2"]) == 2  # other budgets: refused, nothing touched
    assert "holds a sweep with other settings" in capsys.readouterr().err
    assert (out / "results.csv").read_text() == table


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def ray_head(tmp_path):
    """A Ray head started separately (`ray start --head --block`), stopped (its process group) afterwards."""
    port = _free_port()
    ray_bin = Path(sys.executable).with_name("ray")
    log = open(tmp_path / "ray_head.log", "w")
    proc = subprocess.Popen(
        [
            str(ray_bin),
            "start",
            "--head",
            "--block",
            f"--port={port}",
            "--num-cpus=2",
            "--include-dashboard=false",
            "--disable-usage-stats",
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    try:
        deadline = time.time() + 90
        while "will now block" not in (tmp_path / "ray_head.log").read_text():
            if proc.poll() is not None or time.time() > deadline:
                pytest.fail(f"ray start --head did not come up:\n{(tmp_path / 'ray_head.log').read_text()[-2000:]}")
            time.sleep(0.5)
        yield f"127.0.0.1:{port}"
    finally:
        os.killpg(proc.pid, signal.SIGTERM)  # `ray start --block` stops what it started
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        log.close()


def test_sweep_runs_on_a_separately_started_cluster(ray_head, tmp_path, capsys):
    out = tmp_path / "out"
    args = ["sweep", "--seeds", "0", "--controllers", "oracle", *QUICK, "--out", str(out), "--cache", str(tmp_path)]
    assert main([*args, "--address", ray_head]) == 0
    assert f"joined the cluster at {ray_head}" in capsys.readouterr().out
    rows = (out / "results.csv").read_text().splitlines()
    assert len(rows) == 2 and rows[1].startswith("0,nominal,nominal,,,regulation,oracle,regulation_00")


def _sweep_cmd(out: Path, cache: Path) -> list[str]:
    return [
        sys.executable,
        "-m",
        "continuum_bench.harness.cli",
        "sweep",
        "--seeds",
        "0,1",
        "--controllers",
        "oracle,broyden",
        "--conditions",
        "nominal,friction=2",
        *QUICK,
        "--workers",
        "1",
        "--out",
        str(out),
        "--cache",
        str(cache),
    ]


@pytest.mark.slow
def test_interrupted_sweep_resumed_equals_an_uninterrupted_one(tmp_path):
    """2 seeds x 2 controllers x 2 conditions: interrupted after its first cells and rerun, the same table."""
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    whole = tmp_path / "whole"
    subprocess.run(_sweep_cmd(whole, tmp_path), check=True, env=env, capture_output=True, timeout=900)
    part = tmp_path / "part"
    proc = subprocess.Popen(_sweep_cmd(part, tmp_path), env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    deadline = time.time() + 600
    while len(list((part / "cells").glob("*.json"))) < 2:
        assert proc.poll() is None and time.time() < deadline, "the sweep ended before it could be interrupted"
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    proc.communicate(timeout=120)
    done = len(_cells(part))
    assert 2 <= done < 8
    res = subprocess.run(_sweep_cmd(part, tmp_path), check=True, env=env, capture_output=True, text=True, timeout=900)
    assert f"{done} finished earlier" in res.stdout and f"{8 - done} to run" in res.stdout
    assert (part / "results.csv").read_text() == (whole / "results.csv").read_text()


def test_bench_sweep_reports_cells_per_hour(tmp_path, capsys):
    args = ["bench", "sweep", "--cells", "2", "--workers", "1", "--duration-s", "0.5", "--json"]
    assert main([*args, "--out", str(tmp_path / "bench"), "--cache", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    res = json.loads(printed[printed.index("\n{\n") :])  # the log lines, then the JSON
    (run,) = res["runs"]
    assert run["workers"] == 1 and run["cells"] == run["ok"] == 2 and run["speedup"] == 1.0
    assert run["cells_per_hour"] == pytest.approx(3600 * 2 / run["wall_s"])
    assert 0 < run["mean_cell_cpu_s"] < 1.5 * run["mean_cell_s"]  # one core per cell
    assert len(res["load_before"]) == len(res["load_after"]) == 3
