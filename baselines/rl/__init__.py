"""Reinforcement-learning baselines: stable-baselines3 SAC and PPO on the goal-conditioned env.

Modules
    config      `RlConfig`, `ALGOS` (name -> SB3 class name), `DEFAULT_TIMESTEPS`, file names.
    wrappers    the training env: `make_goal_env`, `NormalizedGoalObs`, `ObsScale`.
    training    `train_rl`, `build_model`, `build_policy`, `default_out_dir`.
    monitoring  `evaluate_policy_goals`, the training callbacks, `plot_learning_curve`, `curve_title`.
    controller  `resolve_checkpoint`, `load_policy`, `load_rl_controller`, `RlController`.

Training (`train_rl`, `continuum-bench train rl`)
    `TendonRobotGoalEnv` (registered as ContinuumBench/TendonRobotGoal-v0) with
    `obs_mode="projected"` (no rendering), episodes of `RlConfig.episode_steps` control periods
    from the straight pose to a random reachable (shape, tip) goal, observations scaled to order
    one by a fixed affine map (`ObsScale`). The reward is the env's own,
    r = -(mean control-point error / 10 px + tip error / 0.01 m). HER (`HerReplayBuffer`,
    strategy "future") is a flag for SAC. Writes OUT/model.json (the sidecar), OUT/policy.pt (the
    policy's tensors), OUT/model.zip (SB3's pickled save, for resuming training only) and
    OUT/learning_curve.png. The budget of the published numbers is `DEFAULT_TIMESTEPS`; docs/rl.md
    reports what it costs and the results.

Inference
    `load_rl_controller(path)` -> `RlController` (a `continuum_bench.contracts.Controller`) with
    `predict(observation, state=None, episode_start=None, deterministic=True) -> (action, state)`
    on the harness input. Failures to find or read a checkpoint raise
    `continuum_bench.checkpoint.CheckpointError` (a ValueError).

Importing this package does not need stable-baselines3; the functions that do import it lazily
and raise an ImportError naming `INSTALL_HINT` when it is missing.
"""

from continuum_bench.baselines.rl.config import (
    ALGOS,
    CURVE_FILE,
    DEFAULT_TIMESTEPS,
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
from continuum_bench.baselines.rl.controller import RlController, load_policy, load_rl_controller, resolve_checkpoint
from continuum_bench.baselines.rl.monitoring import curve_title, evaluate_policy_goals, plot_learning_curve
from continuum_bench.baselines.rl.training import build_model, build_policy, default_out_dir, train_rl
from continuum_bench.baselines.rl.wrappers import ROBOT_LENGTH_M, NormalizedGoalObs, ObsScale, make_goal_env

__all__ = [
    "ALGOS",
    "CURVE_FILE",
    "DEFAULT_TIMESTEPS",
    "GOAL_ENV_ID",
    "INSTALL_HINT",
    "MODEL_FILE",
    "POLICY_FILE",
    "POLICY_SCHEMA",
    "ROBOT_LENGTH_M",
    "SCHEMA",
    "SCHEMA_VERSION",
    "SIDECAR_FILE",
    "NormalizedGoalObs",
    "ObsScale",
    "RlConfig",
    "RlController",
    "build_model",
    "build_policy",
    "curve_title",
    "default_out_dir",
    "evaluate_policy_goals",
    "load_policy",
    "load_rl_controller",
    "make_goal_env",
    "plot_learning_curve",
    "require_sb3",
    "resolve_checkpoint",
    "train_rl",
]
