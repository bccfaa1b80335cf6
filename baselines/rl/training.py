"""Training of the RL baselines: the SB3 model and policy, the training run and its artefacts.

`train_rl(cfg, out)` trains SAC (optionally with HER, strategy "future") or PPO from
stable-baselines3 on the scaled goal env (`make_goal_env`) and writes

    OUT/model.zip           SB3 `save`, for resuming training with SB3 (never loaded here: it is pickled)
    OUT/policy.pt           the policy's tensors (`continuum_bench.checkpoint.save_torch`, with its
                            policy.json): what `load_rl_controller` loads, with weights_only=True
    OUT/model.json          sidecar (schema `SCHEMA` v`SCHEMA_VERSION`, written atomically):
                            config, observation scale, reward config, versions, machine, wall and
                            training time, evaluation history
    OUT/learning_curve.png  final shape error per view and tip error against training steps

The evaluation callback (baselines/rl/monitoring.py) runs the deterministic policy on
`cfg.eval_episodes` fixed goals every `cfg.eval_interval` env steps (and before training) and
records the mean final shape error per view (max over control points, px) and tip error (m);
the learning curve is drawn from that history. The budget of the published numbers is
`DEFAULT_TIMESTEPS`; docs/rl.md reports what it costs.

stable-baselines3 is imported inside the functions, so importing this module does not need it.
"""

from __future__ import annotations

import platform
import time
from dataclasses import asdict
from pathlib import Path

import gymnasium as gym
import numpy as np

from continuum_bench.baselines.rl.config import (
    ALGOS,
    CURVE_FILE,
    GOAL_ENV_ID,
    INSTALL_HINT,
    MODEL_FILE,
    POLICY_FILE,
    POLICY_SCHEMA,
    SCHEMA,
    SCHEMA_VERSION,
    SIDECAR_FILE,
    RlConfig,
    require_sb3,
)
from continuum_bench.baselines.rl.monitoring import curve_title, make_callbacks, plot_learning_curve
from continuum_bench.baselines.rl.wrappers import make_goal_env
from continuum_bench.checkpoint import save_torch, tensors_digest, write_json


def _versions() -> dict:
    from importlib.metadata import version

    import stable_baselines3
    import torch

    import continuum_bench

    return {
        "continuum_bench": continuum_bench.__version__,
        "stable_baselines3": stable_baselines3.__version__,
        "torch": torch.__version__,
        "gymnasium": gym.__version__,
        "mujoco": version("mujoco"),
        "numpy": np.__version__,
        "python": platform.python_version(),
    }


def policy_kwargs(cfg: RlConfig) -> dict:
    """The SB3 `policy_kwargs` of `cfg.algo`'s "MultiInputPolicy" (training and loading use the same)."""
    if cfg.algo == "sac":
        return dict(net_arch=list(cfg.net_arch))
    return dict(net_arch=list(cfg.net_arch), log_std_init=cfg.log_std_init)


def build_policy(cfg: RlConfig, observation_space, action_space):
    """The untrained SB3 policy of `cfg` (the networks only: no algorithm, env or replay buffer), on CPU.

    Its parameters are those of `build_model(cfg, venv).policy` for a venv with these spaces, so
    a saved `policy.state_dict()` loads into it.
    """
    sb3 = require_sb3()
    policy_class = getattr(sb3, ALGOS[cfg.algo]).policy_aliases["MultiInputPolicy"]
    return policy_class(observation_space, action_space, lambda _progress: 0.0, **policy_kwargs(cfg))


def build_model(cfg: RlConfig, venv, tensorboard_dir: str | Path | None = None):
    """The untrained SB3 model (`ALGOS[cfg.algo]`, "MultiInputPolicy") on the vectorized env `venv`.

    Raises:
        ImportError: stable-baselines3 is missing, or `tensorboard_dir` is given without the
            tensorboard package.
    """
    sb3 = require_sb3()
    tb = None
    if tensorboard_dir is not None:
        try:
            import tensorboard  # noqa: F401
        except ImportError as exc:
            raise ImportError(
                f"--tensorboard needs the tensorboard package, which is not installed; "
                f"install it with `{INSTALL_HINT}` (or `pip install tensorboard`)"
            ) from exc
        tb = str(tensorboard_dir)
    algo_class = getattr(sb3, ALGOS[cfg.algo])
    common = dict(
        learning_rate=cfg.learning_rate,
        gamma=cfg.gamma,
        seed=cfg.seed,
        device=cfg.device,
        tensorboard_log=tb,
        verbose=0,
    )
    if cfg.algo == "sac":
        from stable_baselines3 import HerReplayBuffer

        kw = dict(
            policy_kwargs=policy_kwargs(cfg),
            batch_size=cfg.batch_size,
            buffer_size=int(cfg.buffer_size or cfg.total_timesteps),
            learning_starts=min(cfg.learning_starts, max(cfg.total_timesteps // 2, 1)),
            train_freq=cfg.train_freq,
            gradient_steps=cfg.gradient_steps,
        )
        if cfg.her:
            kw.update(
                replay_buffer_class=HerReplayBuffer,
                replay_buffer_kwargs=dict(n_sampled_goal=cfg.her_n_sampled_goal, goal_selection_strategy="future"),
            )
        return algo_class("MultiInputPolicy", venv, **common, **kw)
    n_steps = min(cfg.n_steps, max(cfg.total_timesteps, 2 * cfg.ppo_batch_size))
    batch = min(cfg.ppo_batch_size, n_steps)
    return algo_class(
        "MultiInputPolicy",
        venv,
        n_steps=n_steps,
        batch_size=batch,
        n_epochs=cfg.n_epochs,
        gae_lambda=cfg.gae_lambda,
        clip_range=cfg.clip_range,
        ent_coef=cfg.ent_coef,
        policy_kwargs=policy_kwargs(cfg),
        **common,
    )


def train_rl(
    cfg: RlConfig = RlConfig(),
    out_dir: str | Path | None = None,
    tensorboard_dir: str | Path | None = None,
    progress: bool = True,
) -> dict:
    """Train, evaluate periodically, save OUT/model.zip + model.json + learning_curve.png.

    Args:
        cfg: the run.
        out_dir: the output folder (created); None: `default_out_dir(cfg)`.
        tensorboard_dir: where SB3 writes TensorBoard logs; None: none.
        progress: show a tqdm progress bar.

    Returns:
        The sidecar's content plus "paths" (model, sidecar, curve) and "model" (the trained SB3
        model). Times in the sidecar (wall_s, eval_s, train_s) are seconds.

    Raises:
        ImportError: stable-baselines3 (or tensorboard, when asked for) is not installed.
    """
    require_sb3()
    import torch
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    torch.set_num_threads(cfg.torch_threads)
    out = Path(out_dir) if out_dir is not None else default_out_dir(cfg)
    out.mkdir(parents=True, exist_ok=True)
    total = cfg.total_timesteps
    train_env = make_goal_env(cfg)
    scale = train_env.scale
    venv = DummyVecEnv([lambda: Monitor(train_env, info_keywords=("is_success",))])
    eval_env = make_goal_env(cfg, scale)
    model = build_model(cfg, venv, tensorboard_dir)
    history: list[dict] = []
    cbs, ev, wall_cb = make_callbacks(cfg, total, eval_env, history, progress)
    t0 = time.perf_counter()
    model.learn(
        total_timesteps=total,
        callback=cbs,
        progress_bar=False,
        tb_log_name=f"{cfg.algo}{'_her' if cfg.her else ''}_seed{cfg.seed}",
    )
    wall = time.perf_counter() - t0
    model_path = out / MODEL_FILE
    model.save(model_path)  # for resuming training with SB3; continuum_bench never loads it (it is pickled)
    policy = {"policy": model.policy.state_dict()}  # what `load_rl_controller` loads (tensors only)
    save_torch(
        out / POLICY_FILE,
        {"schema": POLICY_SCHEMA, "schema_version": SCHEMA_VERSION, "algo": cfg.algo, "config": asdict(cfg)},
        policy,
    )
    train_s = wall - ev.eval_s
    meta = {
        "schema": SCHEMA,
        "schema_version": SCHEMA_VERSION,
        "model_file": MODEL_FILE,
        "policy_file": POLICY_FILE,
        "policy_sha256": tensors_digest(policy),
        "algo": cfg.algo,
        "config": asdict(cfg),
        "timesteps_done": int(model.num_timesteps),
        "obs_scale": asdict(scale),
        "env_id": GOAL_ENV_ID,
        "obs_mode": "projected",
        "reward_config": asdict(train_env.unwrapped.reward_config),
        "reward": "-(mean control-point error / shape_scale_px + tip error / tip_scale_m)",
        "versions": _versions(),
        "machine": {"platform": platform.platform(), "torch_threads": cfg.torch_threads},
        "wall_s": wall,
        "eval_s": ev.eval_s,
        "train_s": train_s,
        "stopped_by_wall_limit": wall_cb.stopped,
        "steps_per_s": float(model.num_timesteps / max(train_s, 1e-9)),
        "eval_history": history,
        "final_eval": history[-1] if history else None,
    }
    sidecar = write_json(out / SIDECAR_FILE, meta)
    plot_learning_curve(history, out / CURVE_FILE, title=curve_title(meta))
    venv.close()
    eval_env.close()
    meta["paths"] = {"model": str(model_path), "sidecar": str(sidecar), "curve": str(out / CURVE_FILE)}
    meta["model"] = model  # the trained SB3 model (not in the sidecar)
    return meta


def default_out_dir(cfg: RlConfig) -> Path:
    """results/rl/ALGO[_her]_seedS (relative to the working directory)."""
    return Path("results/rl") / f"{cfg.algo}{'_her' if cfg.her else ''}_seed{cfg.seed}"
