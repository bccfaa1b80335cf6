"""Reinforcement-learning baselines: stable-baselines3 SAC and PPO on the goal-conditioned env.

Training
    `TendonRobotGoalEnv` (registered as ContinuumBench/TendonRobotGoal-v0) with
    `obs_mode="projected"` (no rendering), episodes of `RlConfig.episode_steps` control periods
    from the straight pose to a random reachable (shape, tip) goal. The reward is the env's own,
    r = -(mean control-point error / 10 px + tip error / 0.01 m) (`GoalRewardConfig`), and its
    terms are in `info["reward_terms"]` (shape, tip, shape_err_px_mean, shape_err_px_max per view,
    tip_err_m) with `info["is_success"]`. HER (`HerReplayBuffer`, strategy "future") is a flag for
    SAC; the env's `compute_reward` is vectorized so relabelled goals get the same reward.

Observation scaling (`ObsScale`)
    Pixels (~60-200) and metres (~0.1) differ by three orders of magnitude, so every goal-env key
    goes through one fixed affine map taken from the geometry, not running statistics (running
    statistics would drift under HER's relabelling and would have to be saved and frozen):
    shape px -> (px - image_size/2) / (image_size/4); tip m -> (tip - c) / (L/3) with
    c = base - (0, 0, 2L/3) (the middle of the hanging workspace), L = 0.30 m robot length;
    u is already in [-1, 1]. The map is stored in the checkpoint's JSON sidecar and
    `RlController` applies exactly the same map at inference. `NormalizedGoalObs` is the wrapper
    that applies it in training; its `compute_reward` maps the goals back to px/m first.

Artefacts (`train_rl`, `continuum-bench train rl`)
    OUT/model.zip (SB3 `save`), OUT/model.json (schema, config, observation scale, reward config,
    versions, timing, evaluation history), OUT/learning_curve.png, optional TensorBoard logs.
    The evaluation callback runs the deterministic policy on `eval_episodes` fixed goals every
    `eval_every` steps (and before training) and records the mean final shape error per view
    (max over control points, px) and tip error (m).

Budget (published numbers)
    Measured on the 2-core development machine with one torch thread (see docs/rl.md or the
    closing note of issue 4): defaults `RlConfig()` train SAC and PPO for
    `DEFAULT_TIMESTEPS[algo]` steps, about 10-15 min each.

Inference
    `load_rl_controller(path)` -> `RlController` with `predict(obs, deterministic=True) ->
    (action, None)` on the harness observation; works in image mode (the encoder's shape has the
    same meaning as the projected one).
"""

from __future__ import annotations

import json
import platform
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from continuum_bench.envs.backend import N_INPUTS
from continuum_bench.selfmodel import bezier

SCHEMA = "continuum_bench.rl"
SCHEMA_VERSION = 1
ALGOS = ("sac", "ppo")
GOAL_ENV_ID = "ContinuumBench/TendonRobotGoal-v0"
ROBOT_LENGTH_M = 0.30
# Budget for the published numbers (steps of the env), chosen from the measured training speed
# on the 2-core development machine so that each run takes about 10-15 min (see train_rl's report).
DEFAULT_TIMESTEPS = {"sac": 25_000, "ppo": 100_000}
INSTALL_HINT = "pip install -e .[rl]"
MODEL_FILE, SIDECAR_FILE, CURVE_FILE = "model.zip", "model.json", "learning_curve.png"


def _require_sb3():
    try:
        import stable_baselines3  # noqa: F401
    except ImportError as exc:  # pragma: no cover - exercised only without the extra
        raise ImportError(
            f"the RL baselines need stable-baselines3, which is not installed; install it with `{INSTALL_HINT}`"
        ) from exc
    return stable_baselines3


# -- configuration ------------------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class RlConfig:
    algo: str = "sac"  # "sac" | "ppo"
    timesteps: int | None = None  # env steps; None: DEFAULT_TIMESTEPS[algo]
    seed: int = 0
    her: bool = False  # SAC only: HerReplayBuffer with "future" relabelling
    her_n_sampled_goal: int = 4
    learning_rate: float = 3e-4
    net_arch: tuple[int, ...] = (256, 256)  # hidden layers of actor and critic (each)
    gamma: float = 0.95  # horizon ~20 periods (1 s): the servos reach a command in ~1.5 s
    episode_steps: int = 50  # control periods per training episode (2.5 s at 0.05 s)
    # SAC
    batch_size: int = 256
    buffer_size: int | None = None  # None: the whole run (timesteps)
    learning_starts: int = 1000
    train_freq: int = 1
    gradient_steps: int = 1
    # PPO
    n_steps: int = 2048
    ppo_batch_size: int = 64
    n_epochs: int = 10
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.0
    log_std_init: float = -0.5  # initial exploration std ~0.6 of the [-1, 1] command range
    # evaluation
    eval_every: int | None = None  # env steps between evaluations (and one before training); None: 1/12 of the run
    eval_episodes: int = 8
    eval_seed: int = 10_000  # eval goals: env.reset(seed=eval_seed + i), disjoint from training
    max_wall_s: float | None = None  # stop early (and say so in the sidecar) after this much wall time
    torch_threads: int = 1
    device: str = "cpu"

    def __post_init__(self):
        if self.algo not in ALGOS:
            raise ValueError(f"algo must be one of {ALGOS}, got {self.algo!r}")
        if self.her and self.algo != "sac":
            raise ValueError("HER needs an off-policy algorithm: use algo='sac' with her=True")
        if self.timesteps is not None and self.timesteps < 1:
            raise ValueError(f"timesteps must be positive, got {self.timesteps}")
        if self.episode_steps < 1:
            raise ValueError(f"episode_steps must be positive, got {self.episode_steps}")

    @property
    def eval_interval(self) -> int:
        return int(self.eval_every) if self.eval_every is not None else max(self.total_timesteps // 12, 1)

    @property
    def total_timesteps(self) -> int:
        return int(self.timesteps if self.timesteps is not None else DEFAULT_TIMESTEPS[self.algo])


def config_from_dict(d: dict) -> RlConfig:
    d = dict(d)
    if "net_arch" in d:
        d["net_arch"] = tuple(d["net_arch"])
    return RlConfig(**d)


# -- observation scaling ------------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class ObsScale:
    """Fixed affine map of the goal-env observation: x_n = (x - center) / scale per key."""

    shape_center_px: float = 128.0
    shape_scale_px: float = 64.0
    tip_center_m: tuple[float, float, float] = (0.0, 0.0, 0.22)
    tip_scale_m: float = 0.10

    @classmethod
    def from_env(cls, env) -> "ObsScale":
        base = env.unwrapped
        size = float(base.backend.image_size_px)
        gt = base.backend.ground_truth()
        base_m = np.asarray(gt["backbone_m"][0], float) if gt is not None else np.array([0.0, 0.0, 0.42])
        center = base_m - np.array([0.0, 0.0, 2.0 * ROBOT_LENGTH_M / 3.0])
        return cls(shape_center_px=size / 2, shape_scale_px=size / 4,
                   tip_center_m=tuple(float(x) for x in center), tip_scale_m=ROBOT_LENGTH_M / 3.0)

    def _goal_affine(self) -> tuple[np.ndarray, np.ndarray]:
        c = np.concatenate([np.full(bezier.SHAPE_DIM, self.shape_center_px), np.asarray(self.tip_center_m)])
        s = np.concatenate([np.full(bezier.SHAPE_DIM, self.shape_scale_px), np.full(3, self.tip_scale_m)])
        return c, s

    def _obs_affine(self) -> tuple[np.ndarray, np.ndarray]:
        c, s = self._goal_affine()
        return np.concatenate([c, np.zeros(N_INPUTS)]), np.concatenate([s, np.ones(N_INPUTS)])

    def goal(self, g) -> np.ndarray:
        c, s = self._goal_affine()
        return ((np.asarray(g, np.float64) - c) / s).astype(np.float32)

    def goal_inv(self, g_n) -> np.ndarray:
        c, s = self._goal_affine()
        return np.asarray(g_n, np.float64) * s + c

    def observation(self, o) -> np.ndarray:
        c, s = self._obs_affine()
        return ((np.asarray(o, np.float64) - c) / s).astype(np.float32)

    def apply(self, gobs: dict) -> dict:
        return {"observation": self.observation(gobs["observation"]),
                "achieved_goal": self.goal(gobs["achieved_goal"]),
                "desired_goal": self.goal(gobs["desired_goal"])}

    def box(self, space: spaces.Box, key: str) -> spaces.Box:
        f = self.observation if key == "observation" else self.goal
        return spaces.Box(f(space.low), f(space.high), dtype=np.float32)


class NormalizedGoalObs(gym.Wrapper):
    """Applies `ObsScale` to a goal env; reward = compute_reward on the scaled goals (px/m inside)."""

    def __init__(self, env: gym.Env, scale: ObsScale | None = None):
        super().__init__(env)
        self.scale = scale if scale is not None else ObsScale.from_env(env)
        inner = env.observation_space
        self.observation_space = spaces.Dict({k: self.scale.box(inner[k], k) for k in
                                              ("observation", "achieved_goal", "desired_goal")})

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return self.scale.apply(obs), info

    def step(self, action):
        obs, _, terminated, truncated, info = self.env.step(action)
        nobs = self.scale.apply(obs)
        # Recomputed from the scaled goals so that step and HER's relabelling agree to the bit.
        reward = float(self.compute_reward(nobs["achieved_goal"], nobs["desired_goal"], info))
        return nobs, reward, terminated, truncated, info

    def compute_reward(self, achieved_goal, desired_goal, info):
        return self.env.unwrapped.compute_reward(self.scale.goal_inv(achieved_goal),
                                                 self.scale.goal_inv(desired_goal), info)


def make_goal_env(cfg: RlConfig = RlConfig(), scale: ObsScale | None = None, **env_kwargs) -> NormalizedGoalObs:
    """The training env as used: registered goal env, projected observations, time limit, scaling."""
    import continuum_bench.envs  # noqa: F401  (registers the ids)

    env = gym.make(GOAL_ENV_ID, max_episode_steps=cfg.episode_steps, obs_mode="projected", **env_kwargs)
    return NormalizedGoalObs(env, scale)


# -- callbacks ----------------------------------------------------------------------------------
def evaluate_policy_goals(model, env: NormalizedGoalObs, n_episodes: int, seed: int) -> dict:
    """Deterministic episodes on fixed goals; mean final errors and return."""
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


def _make_callbacks(cfg: RlConfig, total: int, eval_env, history: list, progress: bool):
    from stable_baselines3.common.callbacks import BaseCallback

    class GoalEvalCallback(BaseCallback):
        """Every cfg.eval_every steps: mean final shape/tip error on fixed goals (also logged)."""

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
                self.bar.set_postfix_str(f"eval@{h['timesteps']}: shape {v[0]:.1f}/{v[1]:.1f} px, "
                                         f"tip {1e3 * h['final_tip_err_m']:.1f} mm", refresh=False)
            return True

        def _on_training_end(self):
            self.bar.close()

    ev, wall = GoalEvalCallback(), WallLimitCallback()
    cbs = [wall, ev] + ([TqdmCallback()] if progress else [])
    return cbs, ev, wall


# -- training -----------------------------------------------------------------------------------
def _versions() -> dict:
    import mujoco
    import stable_baselines3
    import torch

    import continuum_bench

    return {"continuum_bench": continuum_bench.__version__, "stable_baselines3": stable_baselines3.__version__,
            "torch": torch.__version__, "gymnasium": gym.__version__, "mujoco": mujoco.__version__,
            "numpy": np.__version__, "python": platform.python_version()}


def build_model(cfg: RlConfig, venv, tensorboard_dir: str | Path | None = None):
    sb3 = _require_sb3()
    tb = None
    if tensorboard_dir is not None:
        try:
            import tensorboard  # noqa: F401
        except ImportError as exc:
            raise ImportError(f"--tensorboard needs the tensorboard package, which is not installed; "
                              f"install it with `{INSTALL_HINT}` (or `pip install tensorboard`)") from exc
        tb = str(tensorboard_dir)
    common = dict(learning_rate=cfg.learning_rate, gamma=cfg.gamma, seed=cfg.seed, device=cfg.device,
                  tensorboard_log=tb, verbose=0)
    if cfg.algo == "sac":
        from stable_baselines3 import HerReplayBuffer

        kw = dict(policy_kwargs=dict(net_arch=list(cfg.net_arch)), batch_size=cfg.batch_size,
                  buffer_size=int(cfg.buffer_size or cfg.total_timesteps),
                  learning_starts=min(cfg.learning_starts, max(cfg.total_timesteps // 2, 1)),
                  train_freq=cfg.train_freq, gradient_steps=cfg.gradient_steps)
        if cfg.her:
            kw.update(replay_buffer_class=HerReplayBuffer,
                      replay_buffer_kwargs=dict(n_sampled_goal=cfg.her_n_sampled_goal, goal_selection_strategy="future"))
        return sb3.SAC("MultiInputPolicy", venv, **common, **kw)
    n_steps = min(cfg.n_steps, max(cfg.total_timesteps, 2 * cfg.ppo_batch_size))
    batch = min(cfg.ppo_batch_size, n_steps)
    return sb3.PPO("MultiInputPolicy", venv, n_steps=n_steps, batch_size=batch, n_epochs=cfg.n_epochs,
                   gae_lambda=cfg.gae_lambda, clip_range=cfg.clip_range, ent_coef=cfg.ent_coef,
                   policy_kwargs=dict(net_arch=list(cfg.net_arch), log_std_init=cfg.log_std_init), **common)


def train_rl(cfg: RlConfig = RlConfig(), out_dir: str | Path | None = None,
             tensorboard_dir: str | Path | None = None, progress: bool = True) -> dict:
    """Train, evaluate periodically, save OUT/model.zip + model.json + learning_curve.png.

    Returns the sidecar's content plus "paths" and "model" (the trained SB3 model).
    """
    _require_sb3()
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
    cbs, ev, wall_cb = _make_callbacks(cfg, total, eval_env, history, progress)
    t0 = time.perf_counter()
    model.learn(total_timesteps=total, callback=cbs, progress_bar=False,
                tb_log_name=f"{cfg.algo}{'_her' if cfg.her else ''}_seed{cfg.seed}")
    wall = time.perf_counter() - t0
    model_path = out / MODEL_FILE
    model.save(model_path)
    train_s = wall - ev.eval_s
    meta = {
        "schema": SCHEMA, "schema_version": SCHEMA_VERSION, "model_file": MODEL_FILE,
        "algo": cfg.algo, "config": asdict(cfg), "timesteps_done": int(model.num_timesteps),
        "obs_scale": asdict(scale), "env_id": GOAL_ENV_ID, "obs_mode": "projected",
        "reward_config": asdict(train_env.unwrapped.reward_config),
        "reward": "-(mean control-point error / shape_scale_px + tip error / tip_scale_m)",
        "versions": _versions(), "machine": {"platform": platform.platform(), "torch_threads": cfg.torch_threads},
        "wall_s": wall, "eval_s": ev.eval_s, "train_s": train_s, "stopped_by_wall_limit": wall_cb.stopped,
        "steps_per_s": float(model.num_timesteps / max(train_s, 1e-9)),
        "eval_history": history, "final_eval": history[-1] if history else None,
    }
    sidecar = out / SIDECAR_FILE
    sidecar.write_text(json.dumps(meta, indent=2))
    plot_learning_curve(history, out / CURVE_FILE, title=curve_title(meta))
    venv.close()
    eval_env.close()
    meta["paths"] = {"model": str(model_path), "sidecar": str(sidecar), "curve": str(out / CURVE_FILE)}
    meta["model"] = model  # the trained SB3 model (not in the sidecar)
    return meta


def curve_title(meta: dict) -> str:
    c = meta["config"]
    done, total = meta["timesteps_done"], config_from_dict(c).total_timesteps
    steps = f"{done} steps" if not meta.get("stopped_by_wall_limit") else f"{done} of {total} steps (wall limit)"
    return f"{c['algo'].upper()}{' + HER' if c['her'] else ''} seed {c['seed']}, {steps}"


def default_out_dir(cfg: RlConfig) -> Path:
    return Path("results/rl") / f"{cfg.algo}{'_her' if cfg.her else ''}_seed{cfg.seed}"


def plot_learning_curve(history: list[dict], path: str | Path, title: str = "") -> Path:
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


# -- inference ----------------------------------------------------------------------------------
@dataclass
class RlController:
    """An SB3 goal-conditioned policy behind the harness's `predict(obs) -> (action, state)`."""

    model: object
    obs_scale: ObsScale = field(default_factory=ObsScale)
    name: str = "rl"
    needs_images = False
    needs_shape_reference = True  # its goal is concat(shape_ref, tip_ref): no self-motion (tip-only) tasks

    def reset(self) -> None:
        pass

    def goal_observation(self, obs: dict) -> dict:
        missing = [k for k in ("shape", "tip", "u", "shape_ref", "tip_ref") if obs.get(k) is None]
        if "tip" in missing:
            raise ValueError(f"{self.name}: the RL policy needs the tip position (its observation is "
                             "concat(shape, tip, u) and its goal concat(shape_ref, tip_ref)), but obs['tip'] is "
                             "None: this run has no tip tracker. Use a backend with a tip tracker.")
        if "tip_ref" in missing:
            raise ValueError(f"{self.name}: the RL policy's goal includes the tip; obs['tip_ref'] is None")
        if missing:
            raise ValueError(f"{self.name}: observation lacks {missing}")
        shape, tip, u = (np.asarray(obs[k], np.float64).ravel() for k in ("shape", "tip", "u"))
        raw = {"observation": np.concatenate([shape, tip, u]),
               "achieved_goal": np.concatenate([shape, tip]),
               "desired_goal": np.concatenate([np.asarray(obs["shape_ref"], np.float64).ravel(),
                                               np.asarray(obs["tip_ref"], np.float64).ravel()])}
        return self.obs_scale.apply(raw)

    def predict(self, obs: dict, deterministic: bool = True):
        gobs = self.goal_observation(obs)  # raises a clear error before the policy is touched
        action, _ = self.model.predict(gobs, deterministic=deterministic)
        action = np.clip(np.asarray(action, np.float64).reshape(N_INPUTS), -1.0, 1.0)
        return action, None


def _resolve(path: str | Path) -> tuple[Path, dict]:
    p = Path(path)
    if p.is_dir():
        p = p / SIDECAR_FILE
    elif p.suffix == ".zip":
        p = p.with_suffix(".json")
    if not p.exists():
        raise FileNotFoundError(f"no RL checkpoint sidecar at {p}; train one with `continuum-bench train rl`")
    meta = json.loads(p.read_text())
    if meta.get("schema") != SCHEMA:
        raise ValueError(f"{p} is not an RL checkpoint sidecar (schema {meta.get('schema')!r}, expected {SCHEMA!r})")
    if int(meta.get("schema_version", -1)) > SCHEMA_VERSION:
        raise ValueError(f"{p} has schema version {meta['schema_version']}; this code reads up to {SCHEMA_VERSION}")
    return p.parent / meta.get("model_file", MODEL_FILE), meta


def load_model(path: str | Path, device: str = "cpu"):
    """(SB3 model, sidecar dict) from OUT/, OUT/model.zip or OUT/model.json (inference only)."""
    sb3 = _require_sb3()
    zip_path, meta = _resolve(path)
    if meta["algo"] == "sac":
        from stable_baselines3.common.buffers import DictReplayBuffer

        # Inference needs no replay buffer: a 1-slot plain buffer, so HER models load without an env.
        custom = {"replay_buffer_class": DictReplayBuffer, "replay_buffer_kwargs": {}, "buffer_size": 1}
        model = sb3.SAC.load(zip_path, device=device, custom_objects=custom)
    else:
        model = sb3.PPO.load(zip_path, device=device)
    return model, meta


def load_rl_controller(path: str | Path, device: str = "cpu", name: str | None = None) -> RlController:
    model, meta = load_model(path, device)
    scale = meta["obs_scale"]
    scale = ObsScale(**{**scale, "tip_center_m": tuple(scale["tip_center_m"])})
    return RlController(model=model, obs_scale=scale, name=name or meta["algo"])
