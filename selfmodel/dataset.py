"""Exploration data for the self-models: samples (x_s(t0), u(t0), x_s(t+)) and (x_p(t0), u(t0), x_p(t+)).

One sample is (x(t0), u(t0), x(t+)) with u held over [t0, t+] and t+ − t0 one control period of
the env; x_s (24,) px and x_p (3,) m are the env's `shape` and `tip` observations. The commands
(`exploration_commands`) are a waypoint walk in command space: a waypoint is drawn uniformly in
[-1, 1]^6, the command moves toward it by random steps of (0.3-1) × `max_step_u` in the max-norm
per period, and on arrival it is held for 0 to `max_hold_periods` periods before the next
waypoint. The env is reset (straight pose, u = 0) every `episode_length` samples. The walk visits
moving and settled states, as closed-loop control does. Why one period and this walk:
docs/decisions.md §14.

Samples are consecutive: x(t+) of sample i is x(t0) of sample i+1 within one `episode` id, so
open-loop rollouts can be checked against the data. The command held over the period *before* t0
(`Dataset.u_prev`, for self-models that take it, `NodeConfig.prev_u_input`) follows from that: u of
sample i-1 within an episode, and the reset command 0 at an episode's first sample (`collect`
resets the env without options, which holds u = 0). It is derived on load, not stored.
`split_indices` holds out the last `val_fraction` of every episode, contiguous, for the held-out
one-step and rollout errors.

Images (image mode only): `view1_t0` and `view1_t1` (N, 128, 128) uint8 hold the view-1 camera frame
at t0 and t+ as `small_gray` makes it (grayscale, 2×2 block mean), for the image-based baselines
(DVIK). Controllers must use the same `small_gray` on their camera images, so training and inference
see the same pixels. Projected-mode datasets have no images (the fields are None) and `meta["images"]`
is None.

File format: a NumPy .npz with the arrays below and `meta_json`, a JSON string carrying
`schema_version`, the collect config, the env config and the seed. `load` checks all of it.
Schema history: 1 = no images; 2 = optional view-1 images.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from continuum_bench.checkpoint import atomic_write, first_line, is_zip
from continuum_bench.contracts import N_INPUTS, SHAPE_DIM, TIP_DIM

SCHEMA = "continuum_bench.dataset"
SCHEMA_VERSION = 2

IMAGE_VIEW = "view1"  # the view whose frames are stored (DVIK is single-view)
IMAGE_PX = 128  # stored frames are IMAGE_PX × IMAGE_PX grayscale
IMAGE_ARRAYS = ("view1_t0", "view1_t1")  # optional: present in image-mode datasets only
MIN_SAMPLES = 8  # `load` refuses smaller files: training holds out part of every episode
# `load`'s plausibility ranges: values outside are a unit or scaling error, not a robot
U_LIMIT = 1.0 + 1e-6  # commands are normalized to [-1, 1]
SHAPE_LIMIT_PX = 1e4  # control points, image px (the cameras are 256 px wide)
TIP_LIMIT_M = 10.0  # tip positions, m (the robot is ~0.2 m long)
_LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32)  # ITU-R BT.601


def small_gray(image: np.ndarray, size_px: int = IMAGE_PX) -> np.ndarray:
    """Camera image(s) (..., H, W, 3) uint8 -> grayscale (..., size_px, size_px) uint8.

    BT.601 luma, then a k×k block mean (k = H / size_px, an integer), rounded. The one function that
    makes the stored dataset frames and the frames image-based controllers see at run time.
    """
    img = np.asarray(image)
    if img.ndim < 3 or img.shape[-1] != 3 or img.dtype != np.uint8:
        raise ValueError(f"expected uint8 RGB images (..., H, W, 3), got shape {img.shape} dtype {img.dtype}")
    h, w = img.shape[-3:-1]
    if h != w or h % size_px:
        raise ValueError(f"cannot downsample {h}x{w} images to {size_px}x{size_px} by an integer block mean")
    k = h // size_px
    gray = img.astype(np.float32) @ _LUMA
    gray = gray.reshape(*gray.shape[:-2], size_px, k, size_px, k).mean(axis=(-3, -1))
    return np.clip(np.rint(gray), 0, 255).astype(np.uint8)


ARRAYS = {  # name -> (trailing shape, dtype)
    "shape_t0": ((SHAPE_DIM,), np.float32),
    "shape_t1": ((SHAPE_DIM,), np.float32),
    "tip_t0": ((TIP_DIM,), np.float32),
    "tip_t1": ((TIP_DIM,), np.float32),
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
    view1_t0: np.ndarray | None = None  # (N, IMAGE_PX, IMAGE_PX) uint8, image-mode datasets only
    view1_t1: np.ndarray | None = None
    u_prev: np.ndarray | None = None  # (N, 6) command held before t0; derived (module docstring) when None

    def __post_init__(self):
        if self.u_prev is None:
            object.__setattr__(self, "u_prev", previous_commands(self.u, self.episode))

    @property
    def has_images(self) -> bool:
        return self.view1_t0 is not None and self.view1_t1 is not None

    def __len__(self) -> int:
        return len(self.u)

    @property
    def control_dt_s(self) -> float:
        return float(self.meta["control_dt_s"])

    def subset(self, idx: np.ndarray) -> Dataset:
        images = {k: getattr(self, k)[idx] for k in IMAGE_ARRAYS if getattr(self, k) is not None}
        return Dataset(**{k: getattr(self, k)[idx] for k in ARRAYS}, **images, meta=self.meta, u_prev=self.u_prev[idx])


def previous_commands(u: np.ndarray, episode: np.ndarray) -> np.ndarray:
    """The command held over the period before each sample: u[i-1] within an episode, 0 at its start."""
    u = np.asarray(u)
    prev = np.zeros_like(u)
    cont = np.flatnonzero(np.asarray(episode)[1:] == np.asarray(episode)[:-1]) + 1
    prev[cont] = u[cont - 1]
    return prev


def split_indices(episode: np.ndarray, val_fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """Hold out the last `val_fraction` of every episode (contiguous, so rollouts can be checked)."""
    train, val = [], []
    for e in np.unique(episode):
        idx = np.flatnonzero(episode == e)
        n_val = int(round(len(idx) * val_fraction))
        train.append(idx[: len(idx) - n_val])
        val.append(idx[len(idx) - n_val :])
    return np.concatenate(train), np.concatenate(val)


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
    frames = {k: [] for k in IMAGE_ARRAYS}
    commands = exploration_commands(cfg, rng)
    frame = None
    episode = -1
    obs = None
    bar = tqdm(total=cfg.n_samples, desc=f"collect ({cfg.obs_mode} obs)", unit="sample", disable=not progress)
    try:
        for i in range(cfg.n_samples):
            if i % cfg.episode_length == 0:
                episode += 1
                obs, _ = env.reset(seed=int(rng.integers(2**31 - 1)))
                commands = exploration_commands(cfg, rng)
                frame = _view1_frame(env)
            u = next(commands)
            nxt, *_ = env.step(u)
            nxt_frame = _view1_frame(env)
            if frame is not None and nxt_frame is not None:
                frames["view1_t0"].append(frame)
                frames["view1_t1"].append(nxt_frame)
            frame = nxt_frame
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
    has_images = len(frames["view1_t0"]) == cfg.n_samples
    if has_images:
        arrays.update({k: np.stack(v) for k, v in frames.items()})
    meta = {
        "schema": SCHEMA,
        "schema_version": SCHEMA_VERSION,
        "collect_config": asdict(cfg),
        "env_config": _env_config(env),
        "seed": cfg.seed,
        "control_dt_s": float(env.backend.control_dt_s),
        "images": {
            "view": IMAGE_VIEW,
            "size_px": IMAGE_PX,
            "arrays": list(IMAGE_ARRAYS),
            "made_by": "continuum_bench.selfmodel.dataset.small_gray",
        }
        if has_images
        else None,
    }
    return Dataset(**arrays, meta=meta)


def _view1_frame(env) -> np.ndarray | None:
    """The latest view-1 frame as small_gray makes it, or None where the env renders nothing."""
    last = getattr(env, "last_images", None)
    images = last() if last is not None else None
    if not images or IMAGE_VIEW not in images:
        return None
    return small_gray(images[IMAGE_VIEW])


def _env_config(env) -> dict:
    cfg = {"obs_mode": env.obs_mode, "encoder": asdict(env.config.encoder)}
    sim = getattr(env.backend, "config", None)
    if sim is not None:
        cfg["backend"] = type(env.backend).__name__
        cfg["sim_config"] = asdict(sim)
    return cfg


def save(ds: Dataset, path: str | Path) -> Path:
    """Write the dataset to `path` (.npz) atomically: a unique temporary file, then a rename."""
    arrays = {k: getattr(ds, k) for k in (*ARRAYS, *IMAGE_ARRAYS) if getattr(ds, k) is not None}

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, meta_json=np.array(json.dumps(ds.meta)), **arrays)

    return atomic_write(path, write)


def load(path: str | Path) -> Dataset:
    """Read and check a dataset written by `save`.

    Raises:
        DatasetError: missing or unreadable file; meta_json that is not a JSON object of this
            schema and version, or without a positive `control_dt_s`; missing, mis-shaped or
            non-finite arrays; fewer than `MIN_SAMPLES` samples; values outside the plausibility
            ranges (`U_LIMIT`, `SHAPE_LIMIT_PX`, `TIP_LIMIT_M`); image arrays that do not match
            meta_json's `images`.
    """
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: no such dataset; make one with `continuum-bench collect --out {path}`")
    if not is_zip(path):
        raise DatasetError(f"{path}: not an .npz file (no zip header); make one with `continuum-bench collect`")
    try:
        with np.load(path, allow_pickle=False) as z:
            files = dict(z)
    except Exception as exc:  # noqa: BLE001  (zip/format errors come in many types)
        raise DatasetError(f"{path}: not a readable .npz dataset ({first_line(exc)})") from exc
    if "meta_json" not in files:
        raise DatasetError(f"{path}: no meta_json entry; this is not a continuum_bench dataset")
    again = "collect it again with `continuum-bench collect`"
    try:
        meta = json.loads(str(files["meta_json"]))
    except ValueError as exc:
        raise DatasetError(f"{path}: meta_json is not valid JSON ({exc}); {again}") from exc
    if not isinstance(meta, dict):
        raise DatasetError(f"{path}: meta_json is a JSON {type(meta).__name__}, not an object; {again}")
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
                f"{path}: array {name!r} has shape {a.shape} dtype {a.dtype}, "
                f"expected (N, *{trailing}) {np.dtype(dtype)}"
            )
        if a.dtype.kind == "f" and not np.isfinite(a).all():
            raise DatasetError(f"{path}: array {name!r} contains NaN or inf")
        n = len(a)
        arrays[name] = a
    dt = meta.get("control_dt_s")
    if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not np.isfinite(dt) or dt <= 0:
        raise DatasetError(f"{path}: meta_json control_dt_s must be a positive number of seconds, got {dt!r}; {again}")
    if n < MIN_SAMPLES:
        raise DatasetError(f"{path}: {n} samples; training needs at least {MIN_SAMPLES} (collect more with --samples)")
    for names, limit, unit in (
        (("u",), U_LIMIT, ""),
        (("shape_t0", "shape_t1"), SHAPE_LIMIT_PX, " px"),
        (("tip_t0", "tip_t1"), TIP_LIMIT_M, " m"),
    ):
        for name in names:
            worst = float(np.abs(arrays[name]).max())
            if worst > limit:
                raise DatasetError(
                    f"{path}: |{name}| reaches {worst:.6g}{unit}, beyond {limit:g}{unit} (commands are normalized "
                    f"to [-1, 1], shapes in image px, tips in m): a unit or scaling error; {again}"
                )
    present = [k for k in IMAGE_ARRAYS if k in files]
    if present and len(present) != len(IMAGE_ARRAYS):
        raise DatasetError(f"{path}: has image array(s) {present} but not all of {list(IMAGE_ARRAYS)}")
    for name in present:
        a = files[name]
        if a.dtype != np.uint8 or a.shape != (n, IMAGE_PX, IMAGE_PX):
            raise DatasetError(
                f"{path}: image array {name!r} has shape {a.shape} dtype {a.dtype}, "
                f"expected ({n}, {IMAGE_PX}, {IMAGE_PX}) uint8"
            )
        arrays[name] = a
    if bool(present) != bool(meta.get("images")):
        raise DatasetError(
            f"{path}: meta_json 'images' ({meta.get('images')!r}) does not match the "
            f"image arrays in the file ({present or 'none'})"
        )
    return Dataset(**arrays, meta=meta)
