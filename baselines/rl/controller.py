"""Inference of the RL baselines: checkpoint lookup, loading and the harness controller.

`load_rl_controller(path)` -> `RlController`, a `continuum_bench.contracts.Controller`: from the
harness input it builds the goal-env observation observation = concat(shape, tip, u),
achieved_goal = concat(shape, tip), desired_goal = concat(shape_ref, tip_ref), scales it with
the checkpoint's `ObsScale` and returns the policy's deterministic command in [-1, 1]^6. It works
in image mode too (the encoder's shape has the same meaning as the projected one).

`path` is the run folder, its model.zip or its model.json; `resolve_checkpoint` does that lookup.
Every failure to find or read a checkpoint raises `continuum_bench.checkpoint.CheckpointError`
(a ValueError).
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
    OFF_POLICY_ALGOS,
    SCHEMA,
    SCHEMA_VERSION,
    SIDECAR_FILE,
    require_sb3,
)
from continuum_bench.baselines.rl.wrappers import ObsScale
from continuum_bench.checkpoint import CheckpointError, config_from_dict, read_sidecar
from continuum_bench.contracts import N_INPUTS, ControllerInput


@dataclass
class RlController:
    """An SB3 goal-conditioned policy behind the `Controller` protocol.

    Attributes:
        model: the SB3 model (anything with SB3's `predict`).
        obs_scale: the observation map the model was trained with.
        name: the contender's name (the algorithm when loaded by `load_rl_controller`).
        needs_images: False (the policy reads the shape vector, not the images).
        needs_shape_reference: True: its goal is concat(shape_ref, tip_ref), so tip-only
            (self-motion) tasks are skipped for it.
        last_terms: always empty (no diagnostics).
    """

    model: object
    obs_scale: ObsScale = field(default_factory=ObsScale)
    name: str = "rl"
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
    """(model zip path, sidecar dict) for a run folder, its model.zip or its model.json.

    Raises:
        CheckpointError: no sidecar, an unreadable one, another schema or a newer version, an
            unknown algorithm, or no model file next to it.
    """
    p = Path(path)
    if p.is_dir():
        p = p / SIDECAR_FILE
    elif p.suffix == ".zip":
        p = p.with_suffix(".json")
    meta = read_sidecar(p, schema=SCHEMA, max_version=SCHEMA_VERSION, hint=CHECKPOINT_HINT)
    if meta.get("algo") not in ALGOS:
        raise CheckpointError(f"{p}: unknown algo {meta.get('algo')!r}; this code knows {tuple(ALGOS)}")
    model_file = meta.get("model_file", MODEL_FILE)
    if not isinstance(model_file, str):
        raise CheckpointError(f"{p}: model_file must be a file name, got {model_file!r}")
    zip_path = p.parent / model_file
    if not zip_path.is_file():
        raise CheckpointError(f"{zip_path}: no such model next to its sidecar {p}; {CHECKPOINT_HINT}")
    return zip_path, meta


def load_model(path: str | Path, device: str = "cpu"):
    """(SB3 model, sidecar dict) from OUT/, OUT/model.zip or OUT/model.json, for inference only.

    Off-policy models load with a one-slot plain replay buffer, so HER checkpoints need no env.

    Raises:
        CheckpointError: as `resolve_checkpoint`, or SB3 cannot read the model file.
        ImportError: stable-baselines3 is not installed.
    """
    sb3 = require_sb3()
    zip_path, meta = resolve_checkpoint(path)
    algo_class = getattr(sb3, ALGOS[meta["algo"]])
    kwargs = {}
    if meta["algo"] in OFF_POLICY_ALGOS:
        from stable_baselines3.common.buffers import DictReplayBuffer

        kwargs["custom_objects"] = {
            "replay_buffer_class": DictReplayBuffer,
            "replay_buffer_kwargs": {},
            "buffer_size": 1,
        }
    try:
        model = algo_class.load(zip_path, device=device, **kwargs)
    except Exception as exc:  # noqa: BLE001  (SB3 raises many types for a bad file)
        raise CheckpointError(
            f"{zip_path}: not a readable {ALGOS[meta['algo']]} model ({exc}); {CHECKPOINT_HINT}"
        ) from exc
    return model, meta


def load_rl_controller(path: str | Path, device: str = "cpu", name: str | None = None) -> RlController:
    """The `RlController` of a checkpoint (see `load_model`); name: default the sidecar's algo.

    Raises:
        CheckpointError: as `load_model`, or the sidecar's obs_scale is not a valid `ObsScale`.
    """
    model, meta = load_model(path, device)
    scale = config_from_dict(ObsScale, meta.get("obs_scale"), where=f"{path}: obs_scale")
    return RlController(model=model, obs_scale=scale, name=name or meta["algo"])
