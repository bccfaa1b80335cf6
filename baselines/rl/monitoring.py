"""What a training run reports about itself: goal evaluations, the SB3 callbacks and the learning curve.

`evaluate_policy_goals` runs the deterministic policy on fixed goals (`env.reset(seed=seed + i)`)
to the time limit and averages the final errors. `make_callbacks` gives the callbacks of one
`train_rl` run (baselines/rl/training.py): the evaluation callback runs it on `cfg.eval_episodes`
goals before training, every `cfg.eval_interval` env steps and at the end, appending each result
(plus "timesteps" and "train_return_mean") to the run's history and logging it; the wall-limit
callback stops training after `cfg.max_wall_s`; an optional tqdm bar shows the latest
evaluation. `plot_learning_curve` draws a history (final shape error per view in px and tip
error in mm against training steps, log axes), titled by `curve_title` from a sidecar.

stable-baselines3 is imported inside the functions, so importing this module does not need it.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from continuum_bench.baselines.rl.config import RlConfig
from continuum_bench.baselines.rl.wrappers import NormalizedGoalObs
from continuum_bench.checkpoint import config_from_dict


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
