"""Inference of the RL baselines: checkpoint lookup, loading and the harness controller.

`load_rl_controller(path)` -> `RlController`, a `continuum_bench.contracts.Controller`: from the
harness input it builds the goal-env observation observation = concat(shape, tip, u),
achieved_goal = concat(shape, tip), desired_goal = concat(shape_ref, tip_ref), scales it with
the checkpoint's `ObsScale` and returns the policy's deterministic command in [-1, 1]^6. It works
in image mode too (the encoder's shape has the same meaning as the projected one).

`path` is the run folder or a file in it; `resolve_checkpoint` does that lookup. Only the policy's
tensors (policy.pt, `weights_only=True`) are read: the pickled model.zip, whose loading by SB3
could run code, is never opened. Every failure to find or read a checkpoint raises
`continuum_bench.checkpoint.CheckpointError` (a ValueError).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from continuum_bench.baselines.rl.config import (
    ALGOS,
    CHECKPOINT_HINT,
    MODEL_FILE,
    POLICY_SCHEMA,
    SCHEMA,
    SCHEMA_VERSION,
    SIDECAR_FILE,
    RlConfig,
    require_sb3,
)
from continuum_bench.baselines.rl.wrappers import ObsScale, make_goal_env
from continuum_bench.checkpoint import CheckpointError, config_from_dict, load_torch, read_sidecar
from continuum_bench.contracts import N_INPUTS, ControllerInput


@dataclass
class RlController:
    """An SB3 goal-conditioned policy behind the `Controller` protocol.

    Attributes:
        model: the SB3 policy (anything with SB3's `predict`; `load_policy` gives one).
        obs_scale: the observation map the model was trained with.
        name: the contender's name (the algorithm when loaded by `load_rl_controller`).
        needs_images: False (the policy reads the shape vector, not the images).
        needs_shape_reference: True: its goal is concat(shape_ref, tip_ref), so tip-only
            (self-motion) tasks are skipped for it.
        last_terms: always empty (no diagnostics).
        checkpoint: what was loaded (path of policy.pt, its sha256, the RlConfig), or None.
    """

    model: object
    obs_scale: ObsScale = field(default_factory=ObsScale)
    name: str = "rl"
    checkpoint: dict | None = None
    last_terms: dict[str, Any] = field(default_factory=dict, init=False, repr=False)
    needs_images = False
    needs_shape_reference = True

    def reset(self) -> None:
        """Nothing to forget: the policy has no memory."""

    def goal_observation(self, observation: ControllerInput) -> dict:
        """The scaled goal-env observation (float32 dict) for a harness input.

        Raises:
            ValueError: `tip` is None (no tip tracker), or shape, u, shape_ref or tip_ref is missing.
        """
        missing = [k for k in ("shape", "tip", "u", "shape_ref", "tip_ref") if observation.get(k) is None]
        if "tip" in missing:
            raise ValueError(
                f"{self.name}: the RL policy needs the tip position (its observation is "
                "concat(shape, tip, u) and its goal concat(shape_ref, tip_ref)), but obs['tip'] is "
                "None: this run has no tip tracker. Use a backend with a tip tracker."
            )
        if "tip_ref" in missing:
            raise ValueError(f"{self.name}: the RL policy's goal includes the tip; obs['tip_ref'] is None")
        if missing:
            raise ValueError(f"{self.name}: observation lacks {missing}")
        shape, tip, u = (np.asarray(observation[k], np.float64).ravel() for k in ("shape", "tip", "u"))
        raw = {
            "observation": np.concatenate([shape, tip, u]),
            "achieved_goal": np.concatenate([shape, tip]),
            "desired_goal": np.concatenate(
                [
                    np.asarray(observation["shape_ref"], np.float64).ravel(),
                    np.asarray(observation["tip_ref"], np.float64).ravel(),
                ]
            ),
        }
        return self.obs_scale.apply(raw)

    def predict(
        self, observation: ControllerInput, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[np.ndarray, Any]:
        """SB3's signature: (command (N_INPUTS,) float64 clipped to [-1, 1], the policy's next state).

        `state` and `episode_start` go to the SB3 policy; the MLP policies trained here have no
        recurrent state and return `state` as given (None by default).

        Raises:
            ValueError: as `goal_observation`, before the policy is touched.
        """
        gobs = self.goal_observation(observation)
        action, state = self.model.predict(gobs, state=state, episode_start=episode_start, deterministic=deterministic)
        action = np.clip(np.asarray(action, np.float64).reshape(N_INPUTS), -1.0, 1.0)
        return action, state


def resolve_checkpoint(path: str | Path) -> tuple[Path, dict]:
    """(policy file path, sidecar dict) for a run folder, its model.json, policy.pt or model.zip.

    Raises:
        CheckpointError: no sidecar, an unreadable one, another schema, an older version (which
            had only the pickled model.zip) or a newer one, an unknown algorithm, or no policy
            file next to it.
    """
    p = Path(path)
    if p.is_dir():
        p = p / SIDECAR_FILE
    elif p.suffix in (".zip", ".pt"):
        p = p.parent / SIDECAR_FILE
    meta = read_sidecar(p, schema=SCHEMA, max_version=SCHEMA_VERSION, hint=CHECKPOINT_HINT)
    if meta.get("schema_version") != SCHEMA_VERSION:
        raise CheckpointError(
            f"{p}: an RL checkpoint of version {meta.get('schema_version')!r}, which stores the policy only in "
            f"the pickled {MODEL_FILE} (loading it could run code); retrain it with `continuum-bench train rl`"
        )
    if meta.get("algo") not in ALGOS:
        raise CheckpointError(f"{p}: unknown algo {meta.get('algo')!r}; this code knows {tuple(ALGOS)}")
    policy_file = meta.get("policy_file")
    if not isinstance(policy_file, str) or Path(policy_file).name != policy_file:
        raise CheckpointError(f"{p}: policy_file must be a file name next to the sidecar, got {policy_file!r}")
    policy_path = p.parent / policy_file
    if not policy_path.is_file():
        raise CheckpointError(f"{policy_path}: no such policy next to its sidecar {p}; {CHECKPOINT_HINT}")
    return policy_path, meta


def load_policy(path: str | Path, device: str = "cpu"):
    """(SB3 policy, sidecar dict) from OUT/, OUT/model.json, OUT/policy.pt or OUT/model.zip, for inference.

    Nothing is unpickled: the policy is rebuilt from the sidecar's `RlConfig` and the training
    env's spaces (`build_policy`), then given the tensors of OUT/policy.pt, read with
    `weights_only=True` and checked (finite, sha256 of the file and of the sidecar's
    `policy_sha256`). The pickled OUT/model.zip is never opened. The policy has SB3's `predict`.

    Raises:
        CheckpointError: as `resolve_checkpoint`; a sidecar config the code rejects; altered,
            non-finite or mismatched tensors.
        ImportError: stable-baselines3 is not installed.
    """
    import torch

    from continuum_bench.baselines.rl.training import build_policy

    require_sb3()
    policy_path, meta = resolve_checkpoint(path)
    cfg = config_from_dict(RlConfig, meta.get("config"), where=f"{policy_path.parent / SIDECAR_FILE}: config")
    scale = config_from_dict(ObsScale, meta.get("obs_scale"), where=f"{policy_path.parent / SIDECAR_FILE}: obs_scale")
    pmeta, states = load_torch(
        policy_path,
        schema=POLICY_SCHEMA,
        version=SCHEMA_VERSION,
        parts=("policy",),
        hint=CHECKPOINT_HINT,
        label="RL policy",
    )
    if pmeta["sha256"] != meta.get("policy_sha256"):
        raise CheckpointError(
            f"{policy_path}: these weights are not those its sidecar {SIDECAR_FILE} was written with; {CHECKPOINT_HINT}"
        )
    env = make_goal_env(cfg, scale)
    try:
        policy = build_policy(cfg, env.observation_space, env.action_space)
    finally:
        env.close()
    try:
        policy.load_state_dict(states["policy"], strict=True)
    except RuntimeError as exc:
        raise CheckpointError(
            f"{policy_path}: the tensors do not fit the policy of its config ({exc}); {CHECKPOINT_HINT}"
        ) from exc
    policy.set_training_mode(False)
    return policy.to(torch.device(device)), meta


def load_rl_controller(path: str | Path, device: str = "cpu", name: str | None = None) -> RlController:
    """The `RlController` of a checkpoint (see `load_policy`); name: default the sidecar's algo.

    Raises:
        CheckpointError: as `load_policy`.
    """
    policy, meta = load_policy(path, device)
    scale = config_from_dict(ObsScale, meta["obs_scale"], where=f"{path}: obs_scale")
    loaded = {"path": str(resolve_checkpoint(path)[0]), "sha256": meta["policy_sha256"], "config": meta["config"]}
    return RlController(model=policy, obs_scale=scale, name=name or meta["algo"], checkpoint=loaded)
