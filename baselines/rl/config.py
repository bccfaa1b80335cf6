"""Configuration of the RL baselines: `RlConfig`, the algorithm table and the artefact constants.

`ALGOS` is the one table of RL algorithms: name -> stable-baselines3 class name. The config
checks against it, the CLI takes its `--algo` choices from it and training and loading pick the
SB3 class from it. `DEFAULT_TIMESTEPS` is the budget of the published numbers, in env steps
(docs/rl.md says how it was chosen).

Artefacts of one run (`train_rl`): OUT/`SIDECAR_FILE` (JSON of schema `SCHEMA` version
`SCHEMA_VERSION`), OUT/`POLICY_FILE` (the policy's tensors, schema `POLICY_SCHEMA`; what inference
loads), OUT/`MODEL_FILE` (SB3 `save`, pickled: for resuming training only) and OUT/`CURVE_FILE`.

stable-baselines3 is an optional extra (`INSTALL_HINT`); nothing here imports it except
`require_sb3`.
"""

from __future__ import annotations

from dataclasses import dataclass

SCHEMA = "continuum_bench.rl"
SCHEMA_VERSION = 2  # 2: the policy's tensors in POLICY_FILE (version 1 had only the pickled model.zip)
ALGOS: dict[str, str] = {"sac": "SAC", "ppo": "PPO"}  # name -> stable_baselines3 class name
OFF_POLICY_ALGOS: tuple[str, ...] = ("sac",)  # those that take a replay buffer (and so HER)
GOAL_ENV_ID = "ContinuumBench/TendonRobotGoal-v0"
DEFAULT_TIMESTEPS: dict[str, int] = {"sac": 25_000, "ppo": 100_000}  # env steps of the published runs
INSTALL_HINT = "pip install -e .[rl]"
MODEL_FILE, SIDECAR_FILE, CURVE_FILE = "model.zip", "model.json", "learning_curve.png"
POLICY_FILE = "policy.pt"  # the policy's state dict (`continuum_bench.checkpoint.save_torch`): what inference loads
POLICY_SCHEMA = "continuum_bench.rl_policy"
CHECKPOINT_HINT = (
    f"an RL checkpoint is a folder with {SIDECAR_FILE} and {POLICY_FILE}; train one with `continuum-bench train rl`"
)


def require_sb3():
    """The `stable_baselines3` module.

    Raises:
        ImportError: stable-baselines3 is not installed; the message gives `INSTALL_HINT`.
    """
    try:
        import stable_baselines3
    except ImportError as exc:  # pragma: no cover - exercised only without the extra
        raise ImportError(
            f"the RL baselines need stable-baselines3, which is not installed; install it with `{INSTALL_HINT}`"
        ) from exc
    return stable_baselines3


@dataclass(frozen=True, kw_only=True)
class RlConfig:
    """Everything that defines one RL training run (stored in the sidecar as `config`).

    Attributes:
        algo: a key of `ALGOS` ("sac" or "ppo").
        timesteps: env steps to train; None: `DEFAULT_TIMESTEPS[algo]` (see `total_timesteps`).
        seed: seed of the model, the training env and its goals.
        her: SAC only: `HerReplayBuffer` with "future" relabelling.
        her_n_sampled_goal: relabelled goals per real transition (HER).
        learning_rate: Adam learning rate of every network.
        net_arch: hidden layer widths of the actor and of each critic.
        gamma: discount per control period; 0.95 is a horizon of ~20 periods (1 s), the servos
            reach a command in ~1.5 s.
        episode_steps: control periods per training episode (50 = 2.5 s at 0.05 s per period).
        batch_size, buffer_size, learning_starts, train_freq, gradient_steps: SAC; buffer_size
            None holds the whole run (`total_timesteps` transitions); learning_starts is capped
            at half the run.
        n_steps, ppo_batch_size, n_epochs, gae_lambda, clip_range, ent_coef: PPO; n_steps is
            capped at max(total_timesteps, 2 * ppo_batch_size).
        log_std_init: PPO's initial log std of the Gaussian policy (-0.5: std ~0.6 of the
            [-1, 1] command range).
        eval_every: env steps between evaluations (one more runs before training); None: 1/12
            of the run (see `eval_interval`).
        eval_episodes: fixed goals per evaluation.
        eval_seed: evaluation goal i is `env.reset(seed=eval_seed + i)`, disjoint from training.
        max_wall_s: stop training early after this many seconds of wall time (the sidecar says
            so in `stopped_by_wall_limit`); None: no limit.
        torch_threads: `torch.set_num_threads` during training.
        device: torch device of the model ("cpu", "cuda").

    Raises:
        ValueError: an unknown algo, HER with an on-policy algorithm, or a non-positive
            timesteps or episode_steps.
    """

    algo: str = "sac"
    timesteps: int | None = None
    seed: int = 0
    her: bool = False
    her_n_sampled_goal: int = 4
    learning_rate: float = 3e-4
    net_arch: tuple[int, ...] = (256, 256)
    gamma: float = 0.95
    episode_steps: int = 50
    # SAC
    batch_size: int = 256
    buffer_size: int | None = None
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
    log_std_init: float = -0.5
    # evaluation
    eval_every: int | None = None
    eval_episodes: int = 8
    eval_seed: int = 10_000
    max_wall_s: float | None = None
    torch_threads: int = 1
    device: str = "cpu"

    def __post_init__(self):
        if self.algo not in ALGOS:
            raise ValueError(f"algo must be one of {tuple(ALGOS)}, got {self.algo!r}")
        if self.her and self.algo not in OFF_POLICY_ALGOS:
            raise ValueError("HER needs an off-policy algorithm: use algo='sac' with her=True")
        if self.timesteps is not None and self.timesteps < 1:
            raise ValueError(f"timesteps must be positive, got {self.timesteps}")
        if self.episode_steps < 1:
            raise ValueError(f"episode_steps must be positive, got {self.episode_steps}")

    @property
    def eval_interval(self) -> int:
        """Env steps between two evaluations (>= 1)."""
        return int(self.eval_every) if self.eval_every is not None else max(self.total_timesteps // 12, 1)

    @property
    def total_timesteps(self) -> int:
        """Env steps of the run: `timesteps`, or `DEFAULT_TIMESTEPS[algo]` when it is None."""
        return int(self.timesteps if self.timesteps is not None else DEFAULT_TIMESTEPS[self.algo])
