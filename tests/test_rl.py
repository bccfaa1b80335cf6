"""RL baselines (baselines/rl.py): training env, SAC/PPO/HER with tiny budgets, checkpoints, controller, CLI."""

import json

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
import torch  # noqa: E402

from continuum_bench.baselines import rl  # noqa: E402
from continuum_bench.harness.cli import main  # noqa: E402

torch.set_num_threads(1)

TINY = dict(episode_steps=20, eval_episodes=1, eval_every=10**9, net_arch=(32, 32), seed=0)


def harness_obs(raw: dict) -> dict:
    """What harness.runner gives a controller, built from a raw goal-env observation."""
    o, g = raw["observation"], raw["desired_goal"]
    return {
        "shape": o[:24],
        "tip": o[24:27],
        "u": o[27:],
        "shape_ref": g[:24],
        "tip_ref": g[24:],
        "shape_ref_rate": np.zeros(24),
        "tip_ref_rate": np.zeros(3),
        "obstacle_px": np.full((2, 2), np.nan),
    }


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny PPO and a tiny SAC checkpoint, trained once for the module."""
    out = {}
    for algo, steps in (("ppo", 256), ("sac", 200)):
        d = tmp_path_factory.mktemp(algo)
        cfg = rl.RlConfig(algo=algo, timesteps=steps, n_steps=128, learning_starts=100, batch_size=64, **TINY)
        out[algo] = (d, rl.train_rl(cfg, d, progress=False))
    return out


def test_training_env_passes_sb3_check_env():
    from stable_baselines3.common.env_checker import check_env

    env = rl.make_goal_env(rl.RlConfig(**TINY))
    check_env(env, warn=True)  # includes the goal-env checks: reward == compute_reward, vectorized
    env.close()


def test_scaled_reward_equals_env_reward_and_scale_is_order_one():
    env = rl.make_goal_env(rl.RlConfig(**TINY))
    obs, info = env.reset(seed=3)
    for key in ("observation", "achieved_goal", "desired_goal"):
        assert np.abs(obs[key]).max() < 3.0, key  # px and m brought to O(1)
    _, r, _, _, info = env.step(np.full(6, 0.3))
    t = info["reward_terms"]
    assert r == pytest.approx(t["shape"] + t["tip"], rel=1e-5)  # the terms reported in info
    raw, _ = env.env.reset(seed=3)
    np.testing.assert_allclose(env.scale.goal_inv(env.scale.goal(raw["desired_goal"])), raw["desired_goal"], rtol=1e-6)
    env.close()


@pytest.mark.parametrize("algo", ["ppo", "sac"])
def test_train_save_load_predict(trained, algo):
    d, meta = trained[algo]
    assert (d / rl.MODEL_FILE).stat().st_size > 1000 and (d / rl.CURVE_FILE).stat().st_size > 1000
    side = json.loads((d / rl.SIDECAR_FILE).read_text())
    assert side["schema"] == rl.SCHEMA and side["algo"] == algo and side["config"]["algo"] == algo
    assert side["timesteps_done"] >= side["config"]["timesteps"] and "stable_baselines3" in side["versions"]
    assert [h["timesteps"] for h in side["eval_history"]][0] == 0 and len(side["eval_history"]) == 2
    assert side["policy_file"] == rl.POLICY_FILE and (d / rl.POLICY_FILE).is_file()
    ctrl = rl.load_rl_controller(d)
    assert ctrl.checkpoint == {
        "path": str(d / rl.POLICY_FILE),
        "sha256": side["policy_sha256"],
        "config": side["config"],
    }
    model = meta["model"]  # the trained SB3 model, in memory
    env = rl.make_goal_env(rl.RlConfig(**TINY), scale=ctrl.obs_scale)
    raw, _ = env.env.reset(seed=5)  # the unscaled goal-env observation (px, m)
    scaled = env.scale.apply(raw)
    action, state = ctrl.predict(harness_obs(raw))
    assert state is None and action.shape == (6,) and np.all(np.abs(action) <= 1.0)
    expected, _ = model.predict(scaled, deterministic=True)  # same policy on the training env's observation
    np.testing.assert_allclose(action, np.clip(expected, -1, 1), atol=1e-5)
    env.close()


def test_her_variant_trains_loads_without_env_and_relabels_with_compute_reward(tmp_path):
    from stable_baselines3 import HerReplayBuffer

    cfg = rl.RlConfig(algo="sac", her=True, timesteps=150, learning_starts=60, batch_size=32, **TINY)
    meta = rl.train_rl(cfg, tmp_path, progress=False)
    model = meta["model"]
    assert isinstance(model.replay_buffer, HerReplayBuffer) and model.num_timesteps == 150
    assert json.loads((tmp_path / rl.SIDECAR_FILE).read_text())["config"]["her"] is True
    env = rl.make_goal_env(cfg)
    batch = model.replay_buffer.sample(64)  # real and relabelled transitions
    ag = batch.next_observations["achieved_goal"].numpy()
    dg = batch.observations["desired_goal"].numpy()
    np.testing.assert_allclose(batch.rewards.numpy().ravel(), env.compute_reward(ag, dg, None), rtol=1e-5)
    # the checkpoint loads for inference without an env (a HerReplayBuffer needs one)
    a, _ = rl.load_rl_controller(tmp_path).predict(harness_obs(env.env.reset(seed=1)[0]))
    assert a.shape == (6,) and np.all(np.abs(a) <= 1)
    env.close()


class _CreatesFile:
    """Unpickling this creates `path`: stands in for any code a crafted pickle could run."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def _craft_model_zip(zip_path, marker):
    """Rewrite the zip's `data` entry so that SB3's `load` unpickles a `_CreatesFile(marker)`."""
    import base64
    import zipfile

    import cloudpickle

    with zipfile.ZipFile(zip_path) as z:
        entries = {n: z.read(n) for n in z.namelist()}
    data = json.loads(entries["data"])
    data["policy_class"] = {
        ":type:": "<class 'type'>",
        ":serialized:": base64.b64encode(cloudpickle.dumps(_CreatesFile(marker))).decode(),
    }
    entries["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(zip_path, "w") as z:
        for n, b in entries.items():
            z.writestr(n, b)


def test_loading_a_checkpoint_never_unpickles_its_model_zip(trained, tmp_path):
    import shutil

    from stable_baselines3 import PPO

    d = tmp_path / "ckpt"
    shutil.copytree(trained["ppo"][0], d)
    marker = tmp_path / "code_ran"
    _craft_model_zip(d / rl.MODEL_FILE, marker)
    for where in (d, d / rl.MODEL_FILE, d / rl.SIDECAR_FILE, d / rl.POLICY_FILE):
        ctrl = rl.load_rl_controller(where)
        assert ctrl.predict(harness_obs(rl.make_goal_env(rl.RlConfig(**TINY)).env.reset(seed=2)[0]))[0].shape == (6,)
    assert not marker.exists()  # the crafted pickle was never loaded ...
    with pytest.raises(TypeError, match="not callable"):  # SB3 fails only after unpickling the object
        PPO.load(d / rl.MODEL_FILE)
    assert marker.exists()  # ... while SB3's own load runs it: the crafted zip is a real exploit


def test_altered_or_old_rl_checkpoints_are_refused(trained, tmp_path):
    import shutil

    from continuum_bench.checkpoint import CheckpointError

    d = tmp_path / "ckpt"
    shutil.copytree(trained["sac"][0], d)
    blob = torch.load(d / rl.POLICY_FILE, weights_only=True)
    key = next(k for k, t in blob["policy"].items() if t.is_floating_point())
    blob["policy"][key] = blob["policy"][key] + 1e-3  # weights changed after saving
    torch.save(blob, d / rl.POLICY_FILE)
    with pytest.raises(CheckpointError, match="sha256"):
        rl.load_rl_controller(d)
    side = json.loads((d / rl.SIDECAR_FILE).read_text())
    (d / rl.SIDECAR_FILE).write_text(json.dumps({**side, "schema_version": 1}))
    with pytest.raises(CheckpointError, match="retrain"):
        rl.load_rl_controller(d)
    (d / rl.SIDECAR_FILE).write_text(json.dumps({**side, "policy_file": "../elsewhere.pt"}))
    with pytest.raises(CheckpointError, match="policy_file"):
        rl.load_rl_controller(d)


def test_her_needs_sac():
    with pytest.raises(ValueError, match="HER"):
        rl.RlConfig(algo="ppo", her=True)
    with pytest.raises(ValueError, match="algo"):
        rl.RlConfig(algo="dqn")


def test_controller_without_tip_raises_clearly():
    ctrl = rl.RlController(model=None)
    obs = {"shape": np.zeros(24), "tip": None, "u": np.zeros(6), "shape_ref": np.zeros(24), "tip_ref": np.zeros(3)}
    with pytest.raises(ValueError, match="tip tracker"):
        ctrl.predict(obs)


def test_tensorboard_flag(tmp_path):
    from stable_baselines3.common.vec_env import DummyVecEnv

    cfg = rl.RlConfig(algo="ppo", timesteps=64, n_steps=64, **TINY)
    venv = DummyVecEnv([lambda: rl.make_goal_env(cfg)])
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        with pytest.raises(ImportError, match=r"pip install -e \.\[rl\]"):
            rl.build_model(cfg, venv, tensorboard_dir=tmp_path)
        return
    rl.build_model(cfg, venv, tensorboard_dir=tmp_path).learn(64)
    assert list(tmp_path.rglob("events.out.tfevents.*"))


def test_controller_runs_through_the_harness_in_image_mode(trained):
    from continuum_bench.envs.env import TendonRobotEnv
    from continuum_bench.envs.tasks import TaskConfig, regulation_tasks
    from continuum_bench.harness.metrics import episode_metrics
    from continuum_bench.harness.runner import run_episode

    env = TendonRobotEnv(obs_mode="image")
    inst = regulation_tasks(
        env, np.random.default_rng(0), 1, TaskConfig(regulation_duration_s=0.2, settle_steps=5, average_frames=1)
    )[0]
    ctrl = rl.load_rl_controller(trained["ppo"][0])
    rec = run_episode(env, ctrl, inst, seed=0, controller_name="ppo", progress=False)
    m = episode_metrics(rec)
    assert m["steps"] == 4 and len(m["shape_err_px"]["final_max"]) == 2 and np.isfinite(m["tip_err_m"]["final"])
    assert np.all(np.abs(rec.u) <= 1.0)
    env.close()


def test_cli_train_rl_help(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["train", "rl", "--help"])
    out = capsys.readouterr().out
    assert exc.value.code == 0 and "--her" in out and "--tensorboard" in out
    assert str(rl.DEFAULT_TIMESTEPS["sac"]) in out and str(rl.DEFAULT_TIMESTEPS["ppo"]) in out


def test_cli_train_rl_writes_checkpoint_sidecar_and_curve(tmp_path, capsys):
    assert main(["train", "rl", "--algo", "ppo", "--her"]) == 2
    assert "--algo sac" in capsys.readouterr().err
    out = tmp_path / "ppo"
    assert (
        main(
            [
                "train",
                "rl",
                "--algo",
                "ppo",
                "--timesteps",
                "128",
                "--episode-steps",
                "16",
                "--eval-episodes",
                "1",
                "--out",
                str(out),
                "--no-progress",
            ]
        )
        == 0
    )
    assert "wrote" in capsys.readouterr().out
    for f in (rl.MODEL_FILE, rl.SIDECAR_FILE, rl.CURVE_FILE):
        assert (out / f).stat().st_size > 500, f
    assert json.loads((out / rl.SIDECAR_FILE).read_text())["config"]["timesteps"] == 128
