"""Training of the RL baselines: SB3 model, evaluation callbacks, artefacts and learning curve.

`train_rl(cfg, out)` trains SAC (optionally with HER, strategy "future") or PPO from
stable-baselines3 on the scaled goal env (`make_goal_env`) and writes

    OUT/model.zip           SB3 `save`, for resuming training with SB3 (never loaded here: it is pickled)
    OUT/policy.pt           the policy's tensors (`continuum_bench.checkpoint.save_torch`, with its
                            policy.json): what `load_rl_controller` loads, with weights_only=True
    OUT/model.json          sidecar (schema `SCHEMA` v`SCHEMA_VERSION`, written atomically):
                            config, observation scale, reward config, versions, machine, wall and
                            training time, evaluation history
    OUT/learning_curve.png  final shape error per view and tip error against training steps

The evaluation callback runs the deterministic policy on `cfg.eval_episodes` fixed goals every
`cfg.eval_interval` env steps (and before training) and records the mean final shape error per
view (max over control points, px) and tip error (m). The budget of the published numbers is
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
from continuum_bench.baselines.rl.wrappers import NormalizedGoalObs, make_goal_env
from continuum_bench.checkpoint import config_from_dict, save_torch, tensors_digest, write_json


def evaluate_policy_goals(model, env: NormalizedGoalObs, n_episodes: int, seed: int) -> dict:
    """Deterministic episodes on fixed goals (`env.reset(seed=seed + i)`), run to the time limit.

    Returns:
        final_shape_err_px_max_per_view: per view, the mean over episodes of the final max
            control-point error (px); final_shape_err_px_mean (px); final_tip_err_m (m);
            return_mean; success_rate in [0, 1]; episodes.
    """
    shape_max, shape_mean, tip, ret, succ = [], [], [], [], []
    for i in range(n_episodes):
        obs, info = env.reset(seed=seed + i)
        done, total = False, 0.0
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, r, terminated, truncated, info = env.step(action)
            total += r
            done = terminated or truncated
        t = info["reward_terms"]
        shape_max.append(t["shape_err_px_max"])
        shape_mean.append(t["shape_err_px_mean"])
        tip.append(t["tip_err_m"])
        ret.append(total)
        succ.append(bool(info["is_success"]))
    sm = np.asarray(shape_max)
    return {
        "final_shape_err_px_max_per_view": [float(x) for x in sm.mean(0)],
        "final_shape_err_px_mean": float(np.mean(shape_mean)),
        "final_tip_err_m": float(np.mean(tip)),
        "return_mean": float(np.mean(ret)),
        "success_rate": float(np.mean(succ)),
        "episodes": n_episodes,
    }


def make_callbacks(cfg: RlConfig, total: int, eval_env: NormalizedGoalObs, history: list, progress: bool):
    """SB3 callbacks of one run: (callbacks, evaluation callback, wall-limit callback).

    The evaluation callback appends `evaluate_policy_goals` results (plus "timesteps" and
    "train_return_mean") to `history` before training, every `cfg.eval_interval` steps and at
    the end, and keeps its own wall time in `eval_s` (s). The wall-limit callback stops training
    after `cfg.max_wall_s` and sets `stopped`. With `progress`, a tqdm bar over `total` steps.
    """
    from stable_baselines3.common.callbacks import BaseCallback

    class GoalEvalCallback(BaseCallback):
        """Every cfg.eval_interval steps: mean final shape/tip error on fixed goals (also logged)."""

        def __init__(self):
            super().__init__()
            self.eval_s = 0.0
            self._next = 0

        def _evaluate(self):
            t0 = time.perf_counter()
            res = evaluate_policy_goals(self.model, eval_env, cfg.eval_episodes, cfg.eval_seed)
            self.eval_s += time.perf_counter() - t0
            res["timesteps"] = int(self.num_timesteps)
            buf = getattr(self.model, "ep_info_buffer", None) or []
            res["train_return_mean"] = float(np.mean([e["r"] for e in buf])) if len(buf) else None
            history.append(res)
            v = res["final_shape_err_px_max_per_view"]
            self.logger.record("eval/final_shape_err_px_view1", v[0])
            self.logger.record("eval/final_shape_err_px_view2", v[1])
            self.logger.record("eval/final_tip_err_mm", 1e3 * res["final_tip_err_m"])
            self.logger.record("eval/success_rate", res["success_rate"])
            self.logger.record("eval/return_mean", res["return_mean"])

        def _on_training_start(self):
            self._evaluate()
            self._next = cfg.eval_interval

        def _on_step(self):
            if self.num_timesteps >= self._next:
                self._evaluate()
                self._next += cfg.eval_interval
            return True

        def _on_training_end(self):
            if not history or history[-1]["timesteps"] != self.num_timesteps:
                self._evaluate()

    class WallLimitCallback(BaseCallback):
        """Stops training once cfg.max_wall_s has passed (the sidecar records it)."""

        def __init__(self):
            super().__init__()
            self.t0 = None
            self.stopped = False

        def _on_training_start(self):
            self.t0 = time.perf_counter()

        def _on_step(self):
            if cfg.max_wall_s is not None and time.perf_counter() - self.t0 > cfg.max_wall_s:
                self.stopped = True
                return False
            return True

    class TqdmCallback(BaseCallback):
        """A progress bar with the latest evaluation."""

        def __init__(self):
            super().__init__()
            self.bar = None

        def _on_training_start(self):
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=f"train {cfg.algo}", unit="step", smoothing=0.05, mininterval=2.0)

        def _on_step(self):
            self.bar.update(self.training_env.num_envs)
            if history and self.n_calls % 500 == 0:
                h = history[-1]
                v = h["final_shape_err_px_max_per_view"]
                self.bar.set_postfix_str(
                    f"eval@{h['timesteps']}: shape {v[0]:.1f}/{v[1]:.1f} px, tip {1e3 * h['final_tip_err_m']:.1f} mm",
                    refresh=False,
                )
            return True

        def _on_training_end(self):
            self.bar.close()

    ev, wall = GoalEvalCallback(), WallLimitCallback()
    cbs = [wall, ev] + ([TqdmCallback()] if progress else [])
    return cbs, ev, wall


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


def curve_title(meta: dict) -> str:
    """The learning curve's title from a sidecar: algorithm, HER, seed and steps done.

    Raises:
        CheckpointError: `meta["config"]` is not a valid `RlConfig`.
    """
    c = meta["config"]
    done = meta["timesteps_done"]
    total = config_from_dict(RlConfig, c, where="sidecar config").total_timesteps
    steps = f"{done} steps" if not meta.get("stopped_by_wall_limit") else f"{done} of {total} steps (wall limit)"
    return f"{c['algo'].upper()}{' + HER' if c['her'] else ''} seed {c['seed']}, {steps}"


def default_out_dir(cfg: RlConfig) -> Path:
    """results/rl/ALGO[_her]_seedS (relative to the working directory)."""
    return Path("results/rl") / f"{cfg.algo}{'_her' if cfg.her else ''}_seed{cfg.seed}"


def plot_learning_curve(history: list[dict], path: str | Path, title: str = "") -> Path:
    """Plot an evaluation history (shape error per view in px, tip error in mm, log scale) to `path`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.array([h["timesteps"] for h in history])
    sv = np.array([h["final_shape_err_px_max_per_view"] for h in history]).reshape(len(history), -1)
    tip = np.array([h["final_tip_err_m"] for h in history]) * 1e3
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.4))
    for v in range(sv.shape[1]):
        ax[0].plot(t, sv[:, v], marker="o", ms=3, label=f"view {v + 1}")
    ax[0].set_ylabel("final shape error, max over points (px)")
    ax[0].legend()
    ax[1].plot(t, tip, marker="o", ms=3, color="C2")
    ax[1].set_ylabel("final tip error (mm)")
    for a in ax:
        a.set_xlabel("training steps")
        a.set_yscale("log")
        a.grid(alpha=0.3, which="both")
    n = history[0]["episodes"] if history else 0
    fig.suptitle(f"{title} (mean over {n} fixed eval goals)", fontsize=10)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
