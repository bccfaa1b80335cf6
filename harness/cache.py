"""The evaluation cache: exploration data and trained contenders, per seed, trained when missing.

Files under `cache_dir` (default results/cache):
    dataset_v{schema}_n{samples}_seed{seed}_mjcf{robot}.npz   exploration data (selfmodel/dataset.py)
    selfmodel_n{samples}_seed{seed}_{key}.pt (+ .json)   shape and tip self-models
    dvik_n{samples}_seed{seed}_{key}.pt (+ .json)        DVIK
    rl_{algo}_seed{seed}_{key}/                           model.json + policy.pt (+ SB3's model.zip)
{key} (`entry_key`) is 10 hex digits of the SHA-256 of every input that changes the entry: all
training settings (NodeConfig, DvikConfig, RlConfig), the checkpoint schema version and, for
models trained on the exploration data, the dataset's file name and CollectConfig.
Every entry depends on the simulated robot: `robot_sha256` hashes the MJCF the env loads
(scene.xml and the files it includes, as text); {robot} is its first 10 hex digits (`robot_tag`)
and every {key} includes the whole hash, so a regenerated robot.xml never reuses another robot's
data or models. Models also
record the SHA-256 of the dataset file they were trained on (`dataset_sha256` in their metadata):
a cached model whose dataset file has since changed is trained again. Every hit is logged with
its key. A cached file that cannot be used (`CheckpointError`, `DatasetError`: older schema,
corrupt) is replaced by a fresh one; a checkpoint the user named (`checkpoints`) is never replaced: its
errors are raised. Every cache entry is checked and built under its own file lock
(`<entry>.lock`, `cache_lock`), so concurrent runs on one cache build it once.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict
from pathlib import Path
from typing import Protocol

from continuum_bench.checkpoint import CheckpointError


class CacheSettings(Protocol):
    """What the cache needs to know (EvalConfig has these fields)."""

    cache_dir: str
    n_samples: int
    seed: int
    node_epochs: int | None
    checkpoints: dict


@contextmanager
def cache_lock(entry: Path, log=print) -> Iterator[None]:
    """Hold the lock of one cache entry (`<entry>.lock`, the filelock package) while it is checked
    and, if missing, built: concurrent runs on one cache build an entry once; the others wait,
    then load it."""
    from filelock import FileLock, Timeout

    entry.parent.mkdir(parents=True, exist_ok=True)
    lock = FileLock(f"{entry}.lock")
    try:
        lock.acquire(timeout=0)
    except Timeout:
        log(f"waiting for another run to finish {entry} ...")
        lock.acquire()
    try:
        yield
    finally:
        lock.release()


_INCLUDE = re.compile(r"<include\s+file\s*=\s*['\"]([^'\"]+)['\"]")


def robot_sha256(scene_path: str | Path | None = None) -> str:
    """SHA-256 hex digest of the MJCF the env loads (default: SimConfig's scene.xml): each file's
    name and bytes, the scene first, then the files it includes in order (recursively)."""
    if scene_path is None:
        from continuum_bench.envs.mujoco_backend import SimConfig

        scene_path = SimConfig().scene_path
    h, seen = hashlib.sha256(), set()

    def add(path: Path) -> None:
        if path in seen:
            return
        seen.add(path)
        text = path.read_bytes()
        h.update(path.name.encode() + b"\0" + text + b"\0")
        for name in _INCLUDE.findall(text.decode()):
            add(path.parent / name)

    add(Path(scene_path))
    return h.hexdigest()


def robot_tag(scene_path: str | Path | None = None) -> str:
    """`_mjcf` + the first 10 hex digits of `robot_sha256(scene_path)`: the robot's part of a cache file name."""
    return f"_mjcf{robot_sha256(scene_path)[:10]}"


def dataset_path(cfg: CacheSettings) -> Path:
    """Cache file of the exploration data; the schema version is in the name, so switching code
    versions does not re-collect over the other version's file, and so is the robot (`robot_tag`)."""
    from continuum_bench.selfmodel.dataset import SCHEMA_VERSION

    return Path(cfg.cache_dir) / f"dataset_v{SCHEMA_VERSION}_n{cfg.n_samples}_seed{cfg.seed}{robot_tag()}.npz"


def ensure_dataset(cfg: CacheSettings, log=print):
    """The cached exploration dataset for this seed, or a freshly collected (and cached) one."""
    path = dataset_path(cfg)
    with cache_lock(path, log):
        return _dataset(cfg, path, log)


def _dataset(cfg: CacheSettings, path: Path, log):
    from continuum_bench.selfmodel import dataset

    if path.exists():
        try:
            ds = dataset.load(path)
            log(f"dataset: loaded {path} ({len(ds)} samples)")
            return ds
        except dataset.DatasetError as exc:
            log(f"dataset: {exc}; collecting again")
    ds = dataset.collect(dataset.CollectConfig(n_samples=cfg.n_samples, seed=cfg.seed))
    dataset.save(ds, path)
    log(f"dataset: collected {len(ds)} samples -> {path}")
    return ds


def ensure_selfmodels(cfg: CacheSettings, log=print, checkpoint: str | None = None):
    """(models, path): the checkpoint the user named, else the cached one for this seed, else one
    trained (on the cached or a new dataset) and cached.

    Raises:
        CheckpointError: the named checkpoint is missing or unusable (it is never replaced).
    """
    from continuum_bench.selfmodel import node

    if checkpoint is not None:
        models = node.load_selfmodels(checkpoint)
        log(f"self-models: loaded {checkpoint} (named, not the cache)")
        return models, Path(checkpoint)
    node_cfg = (
        node.NodeConfig(seed=cfg.seed)
        if cfg.node_epochs is None
        else node.NodeConfig(seed=cfg.seed, epochs=cfg.node_epochs)
    )
    key = entry_key(node_cfg, node.CHECKPOINT_VERSION, cfg)
    ckpt_path = Path(cfg.cache_dir) / f"selfmodel_n{cfg.n_samples}_seed{cfg.seed}_{key}.pt"
    with cache_lock(ckpt_path, log):
        return _selfmodels(cfg, node_cfg, key, ckpt_path, log)


def _selfmodels(cfg: CacheSettings, node_cfg, key: str, ckpt_path: Path, log):
    from continuum_bench.selfmodel import node, training

    if ckpt_path.exists():
        try:
            models = node.load_selfmodels(ckpt_path)
            check_trained_on(models.meta, cfg, ckpt_path)
            log(f"self-models: cache hit {ckpt_path.name} (key {key}: {node_cfg}, {dataset_path(cfg).name})")
            return models, ckpt_path
        except CheckpointError as exc:
            log(f"self-models: {exc}; training again")
    ds = ensure_dataset(cfg, log)
    models, report = training.train_selfmodels(ds, node_cfg)
    models.meta["dataset_sha256"] = file_sha256(dataset_path(cfg))
    node.save_selfmodels(models, ckpt_path)
    log(f"self-models: trained in {report['train_s_total']:.0f} s -> {ckpt_path}")
    log(format_training_report(report))
    return models, ckpt_path


def entry_key(config, schema_version: int, data: CacheSettings | None = None) -> str:
    """10 hex digits of the SHA-256 of a cache entry's inputs: its training config (a dataclass),
    its checkpoint schema version and, when it is trained on the exploration data (`data`), the
    dataset's cache file name and the CollectConfig that makes it; the robot's `robot_sha256`."""
    inputs: dict = {
        "kind": type(config).__name__,
        "config": asdict(config),
        "schema_version": schema_version,
        "robot_sha256": robot_sha256(),
    }
    if data is not None:
        from continuum_bench.selfmodel.dataset import CollectConfig

        inputs["dataset"] = {
            "file": dataset_path(data).name,
            "collect_config": asdict(CollectConfig(n_samples=data.n_samples, seed=data.seed)),
        }
    blob = json.dumps(inputs, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:10]


def file_sha256(path: Path) -> str:
    """SHA-256 hex digest of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def check_trained_on(meta: dict, cfg: CacheSettings, entry: Path) -> None:
    """Raises CheckpointError when the cached dataset file is not the one the model was trained on
    (a model without the record, or with no dataset file left to compare, passes)."""
    recorded, data = meta.get("dataset_sha256"), dataset_path(cfg)
    if recorded is not None and data.exists() and file_sha256(data) != recorded:
        raise CheckpointError(f"{entry}: trained on another version of {data.name} than the one in the cache")


def format_training_report(rep: dict) -> str:
    s, p = rep["shape"], rep["tip"]
    return (
        f"held-out one-step error: shape {s['one_step_mean_px']:.2f} px mean (hold-still baseline "
        f"{s['hold_baseline_mean_px']:.2f} px), tip {p['one_step_mean_mm']:.2f} mm mean (baseline "
        f"{p['hold_baseline_mean_mm']:.2f} mm); 20-step open-loop rollout: shape "
        f"{s['rollout20_mean_px'] or float('nan'):.2f} px, tip {p['rollout20_mean_mm'] or float('nan'):.2f} mm "
        f"({s['rollout_windows']} windows)"
    )


def ensure_dvik(cfg: CacheSettings, log=print) -> Path:
    """The DVIK checkpoint for this seed (cached), trained on the same exploration data when missing."""
    from continuum_bench.baselines import dvik

    if "dvik" in cfg.checkpoints:  # named by the user: loaded or refused, never built (no lock)
        return _dvik(cfg, Path(cfg.checkpoints["dvik"]), log)
    key = entry_key(dvik.DvikConfig(seed=cfg.seed), dvik.CHECKPOINT_VERSION, cfg)
    path = Path(cfg.cache_dir) / f"dvik_n{cfg.n_samples}_seed{cfg.seed}_{key}.pt"
    with cache_lock(path, log):
        return _dvik(cfg, path, log, key)


def _dvik(cfg: CacheSettings, path: Path, log, key: str | None = None) -> Path:
    from continuum_bench.baselines import dvik

    if path.exists():
        try:
            net = dvik.load_dvik_net(path)
            if key is None:
                log(f"dvik: loaded {path} (named, not the cache)")
            else:
                check_trained_on(net.meta, cfg, path)
                log(f"dvik: cache hit {path.name} (key {key}: {net.config}, {dataset_path(cfg).name})")
            return path
        except CheckpointError as exc:
            if "dvik" in cfg.checkpoints:
                raise
            log(f"dvik: {exc}; training again")
    elif "dvik" in cfg.checkpoints:
        raise CheckpointError(f"{path}: no such DVIK checkpoint; train one with `continuum-bench train dvik`")
    ds = ensure_dataset(cfg, log)
    net, meta = dvik.train_dvik(ds, dvik.DvikConfig(seed=cfg.seed))
    dvik.save_dvik(net, path, {**meta, "dataset_sha256": file_sha256(dataset_path(cfg))})
    log(f"dvik: trained -> {path}; {dvik.format_report(meta['report'])}")
    return path


def ensure_rl(cfg: CacheSettings, algo: str, log=print) -> Path:
    """The SB3 checkpoint folder for algo and this seed (cached), trained with the default budget when missing."""
    from continuum_bench.baselines import rl

    rl_cfg = rl.RlConfig(algo=algo, seed=cfg.seed)
    if algo in cfg.checkpoints:  # named by the user: loaded or refused, never built (no lock)
        return _rl(cfg, algo, rl_cfg, Path(cfg.checkpoints[algo]), log)
    key = entry_key(rl_cfg, rl.SCHEMA_VERSION)
    out = Path(cfg.cache_dir) / f"rl_{algo}_seed{cfg.seed}_{key}"
    with cache_lock(out, log):
        return _rl(cfg, algo, rl_cfg, out, log, key)


def _rl(cfg: CacheSettings, algo: str, rl_cfg, out: Path, log, key: str | None = None) -> Path:
    from continuum_bench.baselines import rl

    try:
        rl.load_policy(out)  # what load_rl_controller reads, fully checked: a corrupt entry is retrained
        log(
            f"{algo}: loaded {out} (named, not the cache)"
            if key is None
            else f"{algo}: cache hit {out.name} (key {key})"
        )
        return out
    except CheckpointError:
        if algo in cfg.checkpoints:
            raise
    log(f"{algo}: no checkpoint at {out}; training with the default budget ({rl_cfg.total_timesteps} steps)")
    rl.train_rl(rl_cfg, out)
    return out
