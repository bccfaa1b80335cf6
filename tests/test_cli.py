import subprocess
import sys

import pytest

from continuum_bench.harness.cache import robot_tag
from continuum_bench.harness.cli import main


@pytest.mark.parametrize(
    "argv",
    [
        ["--help"],
        ["demo", "--help"],
        ["bench", "--help"],
        ["bench", "env", "--help"],
        ["bench", "control", "--help"],
        ["validate", "shape", "--help"],
        ["eval", "--help"],
        ["collect", "--help"],
        ["train", "--help"],
        ["train", "selfmodel", "--help"],
    ],
)
def test_every_subcommand_has_help(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 0
    assert "usage" in capsys.readouterr().out


def test_console_script_is_installed():
    out = subprocess.run(
        [sys.executable, "-m", "continuum_bench.harness.cli", "--help"], capture_output=True, text=True
    )
    assert out.returncode == 0 and "demo" in out.stdout


def test_demo_writes_video_and_png(tmp_path):
    assert main(["demo", "--out", str(tmp_path), "--duration-s", "0.5"]) == 0
    assert (tmp_path / "demo.mp4").stat().st_size > 1000
    assert (tmp_path / "demo.png").stat().st_size > 1000
    import cv2

    cap = cv2.VideoCapture(str(tmp_path / "demo.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 10
    import imageio_ffmpeg

    frames = imageio_ffmpeg.read_frames(str(tmp_path / "demo.mp4"))
    meta = next(frames)
    assert meta["codec"] == "h264" and meta["pix_fmt"].startswith("yuv420p")  # what browsers play
    assert sum(1 for _ in frames) == 10


def test_torch_threads_must_be_positive(capsys):
    from continuum_bench.harness.evaluate import EvalConfig

    with pytest.raises(SystemExit) as exc:
        main(["eval", "--torch-threads", "0"])
    assert exc.value.code == 2 and "--torch-threads: must be an integer >= 1" in capsys.readouterr().err
    with pytest.raises(ValueError, match="torch_threads must be an integer >= 1"):
        EvalConfig(torch_threads=True)


def test_eval_compare_and_sweep_run_at_least_ten_obstacle_and_self_motion_instances_by_default():
    from continuum_bench.harness.cli import build_parser
    from continuum_bench.harness.compare import CompareConfig
    from continuum_bench.harness.evaluate import EvalConfig
    from continuum_bench.harness.sweep_spec import SweepSpec

    parser = build_parser()
    for args in (parser.parse_args(["eval"]), parser.parse_args(["compare"])):
        assert args.obstacle_episodes >= 10 and args.self_motion_episodes >= 10
    assert EvalConfig().episodes["obstacle"] >= 10 and EvalConfig().episodes["self_motion"] >= 10
    assert CompareConfig().n_obstacle >= 10 and CompareConfig().n_self_motion >= 10
    spec = SweepSpec(seeds=(0,), controllers=("node",), tasks=("obstacle",))
    assert spec.episodes["obstacle"] >= 10 and spec.episodes["self_motion"] >= 10


def test_eval_rejects_unknown_task(capsys):
    assert main(["eval", "--tasks", "regulation,juggling"]) == 2
    assert "juggling" in capsys.readouterr().err


def test_collect_never_overwrites_without_force_and_train_finds_the_main_jobs_dataset(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["train", "selfmodel", "--epochs", "1"]) == 2  # nothing collected yet: says where and how
    err = capsys.readouterr().err
    assert f"results/cache/dataset_v2_n1000_seed0{robot_tag()}.npz: no such dataset" in err
    assert "continuum-bench collect" in err
    data = tmp_path / "d.npz"
    data.write_bytes(b"precious")
    assert main(["collect", "--samples", "10", "--obs-mode", "projected", "--out", str(data)]) == 2
    assert "--force" in capsys.readouterr().err and data.read_bytes() == b"precious"
    assert main(["collect", "--samples", "10", "--obs-mode", "projected", "--out", str(data), "--force"]) == 0
    assert data.stat().st_size > 1000
    assert main(["collect", "--samples", "10", "--obs-mode", "projected"]) == 0
    assert f"results/cache/dataset_projected_n10_seed0{robot_tag()}.npz" in capsys.readouterr().out


def test_collect_and_train_from_the_command_line(tmp_path, capsys):
    data = tmp_path / "d.npz"
    assert main(["collect", "--samples", "50", "--obs-mode", "projected", "--out", str(data)]) == 0
    assert main(["train", "selfmodel", "--data", str(data), "--out", str(tmp_path / "m.pt"), "--epochs", "5"]) == 0
    out = capsys.readouterr().out
    assert "held-out one-step error" in out and (tmp_path / "m.json").exists()
    from continuum_bench.selfmodel import node

    assert node.load_selfmodels(tmp_path / "m.pt").shape.uses_prev_u  # the default
    assert (
        main(
            [
                "train",
                "selfmodel",
                "--data",
                str(data),
                "--out",
                str(tmp_path / "p.pt"),
                "--epochs",
                "5",
                "--no-prev-u",
                "--ensemble",
                "1",
            ]
        )
        == 0
    )
    paper = node.load_selfmodels(tmp_path / "p.pt")
    assert not paper.shape.uses_prev_u and paper.shape.n_ensemble == 1
    # a named checkpoint is what eval loads (not the cache, which stays empty); a missing one is an error
    from continuum_bench.checkpoint import CheckpointError
    from continuum_bench.harness.cache import ensure_selfmodels
    from continuum_bench.harness.evaluate import EvalConfig

    named = {"node": str(tmp_path / "m.pt")}
    empty = EvalConfig(controller="node", cache_dir=str(tmp_path / "empty"), checkpoints=named)
    models, path = ensure_selfmodels(empty, lambda *_: None, empty.checkpoints["node"])
    assert path == tmp_path / "m.pt" and models.meta["sha256"] and not (tmp_path / "empty").exists()
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        ensure_selfmodels(empty, lambda *_: None, str(tmp_path / "nope.pt"))
    with pytest.raises(ValueError, match="oracle has no checkpoint to load"):
        EvalConfig(controller="oracle", checkpoints={"oracle": str(tmp_path / "m.pt")})
    with pytest.raises(SystemExit) as exc:
        main(["train", "selfmodel", "--data", str(data), "--out", str(tmp_path / "q.pt"), "--ensemble", "0"])
    assert exc.value.code == 2 and "--ensemble: must be an integer >= 1, got 0" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["bench", "env", "--steps", "0"], "--steps: must be an integer >= 1, got 0"),
        (["bench", "env", "--repeats", "0"], "--repeats: must be an integer >= 1, got 0"),
        (["bench", "control", "--steps", "-2"], "--steps: must be an integer >= 1, got -2"),
        (["demo", "--duration-s", "nan"], "--duration-s: must be a finite number of seconds > 0"),
        (["demo", "--duration-s", "0"], "--duration-s: must be a finite number of seconds > 0"),
        (["eval", "--episodes", "0"], "--episodes: must be an integer >= 1, got 0"),
        (["eval", "--seed", "-1"], "--seed: must be an integer >= 0, got -1"),
        (["collect", "--samples", "many"], "--samples: must be an integer >= 1, got 'many'"),
    ],
)
def test_bad_counts_and_durations_are_refused_before_anything_runs(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_a_user_error_is_one_line_and_debug_shows_the_traceback(tmp_path, capsys):
    argv = ["eval", "--controller", "dvik", "--checkpoint", str(tmp_path / "missing.pt"), "--tasks", "regulation"]
    argv += ["--episodes", "1", "--no-video", "--out", str(tmp_path / "out")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "missing.pt" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    with pytest.raises((ValueError, OSError)):
        main(["--debug", *argv])


def test_video_writer_refuses_bad_frames_and_sizes(tmp_path):
    import numpy as np

    from continuum_bench.harness.video import VideoWriter

    with pytest.raises(ValueError, match="even frame size"):
        VideoWriter(tmp_path / "odd.mp4", 20.0, (255, 256))
    with VideoWriter(tmp_path / "v.mp4", 20.0, (64, 32)) as video:
        with pytest.raises(ValueError, match=r"expected a \(32, 64, 3\) uint8 frame"):
            video.write(np.zeros((64, 32, 3), np.uint8))
        video.write(np.zeros((32, 64, 3), np.uint8))
    assert video.n_frames == 1 and (tmp_path / "v.mp4").stat().st_size > 0
