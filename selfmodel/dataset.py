"""Exploration data for the self-models: samples (x_s(t0), u(t0), x_s(t+)) and (x_p(t0), u(t0), x_p(t+)).

The paper has the robot "explore its workspace" for 1000 samples, with the command held constant
over each interval [t0, t+]. Here t+ - t0 is one control period of the env, and the exploration is a
waypoint walk in command space: a waypoint is drawn uniformly in [-1, 1]^6, the command moves toward
it by a random step (at most `max_step_u` per period, about what the servos can follow in one
period), and on arrival it is held for a few periods before the next waypoint. This covers the whole
command cube and, like closed-loop control, visits both moving and settled states, so the one-period
response x(t+) | x(t0), u(t0) the models learn is the one the controller later differentiates.

Samples are consecutive: x(t+) of sample i is x(t0) of sample i+1 within one `episode` id, so
open-loop rollouts can be checked against the data.

File format: a NumPy .npz with the arrays below and `meta_json`, a JSON string carrying
`schema_version`, the collect config, the env config and the seed. `load` checks all of it.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from continuum_bench.envs.backend import N_INPUTS
from continuum_bench.selfmodel.bezier import SHAPE_DIM

SCHEMA = "continuum_bench.dataset"
SCHEMA_VERSION = 1

ARRAYS = {  # name -> (trailing shape, dtype)
    "shape_t0": ((SHAPE_DIM,), np.float32),
    "shape_t1": ((SHAPE_DIM,), np.float32),
    "tip_t0": ((3,), np.float32),
    "tip_t1": ((3,), np.float32),
    "u": ((N_INPUTS,), np.float32),
    "episode": ((), np.int32),
}


class DatasetError(ValueError):
    """A dataset file is missing, of another schema, or malformed."""


@dataclass(frozen=True, kw_only=True)
class CollectConfig:
    n_samples: int = 1000
    seed: int = 0
    obs_mode: str = "image"  # what the controller will see; "projected" for fast sweeps
    max_step_u: float = 0.25  # largest command change per control period (normalized units)
    max_hold_periods: int = 4  # periods the command rests at a reached waypoint (0..this)
    episode_length: int = 250  # samples per episode (env reset between episodes)


@dataclass(frozen=True)
class Dataset:
    shape_t0: np.ndarray
    shape_t1: np.ndarray
    tip_t0: np.ndarray
    tip_t1: np.ndarray
    u: np.ndarray
    episode: np.ndarray
    meta: dict

    def __len__(self) -> int:
        return len(self.u)

    @property
    def control_dt_s(self) -> float:
        return float(self.meta["control_dt_s"])

    def subset(self, idx: np.ndarray) -> "Dataset":
        return Dataset(**{k: getattr(self, k)[idx] for k in ARRAYS}, meta=self.meta)


def exploration_commands(cfg: CollectConfig, rng: np.random.Generator):
    """Yield commands u_k ∈ [-1, 1]^6 forever (waypoint walk, see module docstring)."""
    u = np.zeros(N_INPUTS)
    while True:
        target = rng.uniform(-1.0, 1.0, N_INPUTS)
        while np.abs(target - u).max() > 1e-9:
            step = rng.uniform(0.3, 1.0) * cfg.max_step_u
            delta = target - u
            dist = np.abs(delta).max()
            u = target.copy() if dist <= step else u + delta * (step / dist)
            yield u.copy()
        for _ in range(int(rng.integers(0, cfg.max_hold_periods + 1))):
            yield u.copy()


def collect(cfg: CollectConfig = CollectConfig(), env=None, progress: bool = True) -> Dataset:
    """Run the exploration on the simulated robot (or a given env) and return the samples."""
    from continuum_bench.envs.env import TendonRobotEnv

    if cfg.n_samples < 2:
        raise ValueError(f"n_samples must be at least 2, got {cfg.n_samples}")
    own_env = env is None
    if own_env:
        env = TendonRobotEnv(obs_mode=cfg.obs_mode)
    rng = np.random.default_rng(cfg.seed)
    out = {k: [] for k in ARRAYS}
    commands = exploration_commands(cfg, rng)
    episode = -1
    obs = None
    bar = tqdm(total=cfg.n_samples, desc=f"collect ({cfg.obs_mode} obs)", unit="sample", disable=not progress)
    try:
        for i in range(cfg.n_samples):
            if i % cfg.episode_length == 0:
                episode += 1
                obs, _ = env.reset(seed=int(rng.integers(2**31 - 1)))
                commands = exploration_commands(cfg, rng)
            u = next(commands)
            nxt, *_ = env.step(u)
            out["shape_t0"].append(obs["shape"])
            out["tip_t0"].append(obs["tip"])
            out["u"].append(u)
            out["shape_t1"].append(nxt["shape"])
            out["tip_t1"].append(nxt["tip"])
            out["episode"].append(episode)
            obs = nxt
            bar.update()
    finally:
        bar.close()
        if own_env:
            env.close()
    arrays = {k: np.asarray(v, dtype=ARRAYS[k][1]) for k, v in out.items()}
    meta = {
        "schema": SCHEMA,
        "schema_version": SCHEMA_VERSION,
        "collect_config": asdict(cfg),
        "env_config": _env_config(env),
        "seed": cfg.seed,
        "control_dt_s": float(env.backend.control_dt_s),
    }
    return Dataset(**arrays, meta=meta)


def _env_config(env) -> dict:
    cfg = {"obs_mode": env.obs_mode, "encoder": asdict(env.config.encoder)}
    sim = getattr(env.backend, "config", None)
    if sim is not None:
        cfg["backend"] = type(env.backend).__name__
        cfg["sim_config"] = asdict(sim)
    return cfg


def save(ds: Dataset, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, meta_json=np.array(json.dumps(ds.meta)), **{k: getattr(ds, k) for k in ARRAYS})
    tmp.replace(path)  # never leave a half-written file under the real name
    return path


def load(path: str | Path) -> Dataset:
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: no such dataset; make one with `continuum-bench collect --out {path}`")
    try:
        with np.load(path, allow_pickle=False) as z:
            files = dict(z)
    except Exception as exc:  # noqa: BLE001  (zip/format errors come in many types)
        raise DatasetError(f"{path}: not a readable .npz dataset ({exc})") from exc
    if "meta_json" not in files:
        raise DatasetError(f"{path}: no meta_json entry; this is not a continuum_bench dataset")
    meta = json.loads(str(files["meta_json"]))
    if meta.get("schema") != SCHEMA or meta.get("schema_version") != SCHEMA_VERSION:
        raise DatasetError(
            f"{path}: schema {meta.get('schema')!r} version {meta.get('schema_version')!r}, but this "
            f"code reads {SCHEMA!r} version {SCHEMA_VERSION}; collect it again with `continuum-bench collect`"
        )
    arrays = {}
    n = None
    for name, (trailing, dtype) in ARRAYS.items():
        if name not in files:
            raise DatasetError(f"{path}: missing array {name!r}")
        a = files[name]
        if a.dtype != dtype or a.shape[1:] != trailing or (n is not None and len(a) != n):
            raise DatasetError(
                f"{path}: array {name!r} has shape {a.shape} dtype {a.dtype}, expected (N, *{trailing}) {np.dtype(dtype)}"
            )
        if a.dtype.kind == "f" and not np.isfinite(a).all():
            raise DatasetError(f"{path}: array {name!r} contains NaN or inf")
        n = len(a)
        arrays[name] = a
    return Dataset(**arrays, meta=meta)
