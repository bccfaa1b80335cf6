"""Checkpoint and config I/O shared by every trained artefact (self-models, DVIK, RL sidecars).

A torch checkpoint is one file written by `torch.save` holding only tensors and strings, so it
loads with `weights_only=True` (no pickled code), plus a `.json` sidecar with the same metadata
for people and tools:

    {"meta_json": json.dumps(meta), <part>: state_dict, ...}

`meta` always carries `schema` (a dotted name such as "continuum_bench.selfmodel"),
`schema_version` (an int) and `sha256`, the digest of every tensor's bytes in key order: a
file whose weights were altered after saving is refused. Tensors must also be finite. Every
write goes to a unique temporary file in the target folder and is then renamed over the
target (atomic on POSIX), so a reader never sees half a file and two writers never share a
temporary name.

Every failure to read raises `CheckpointError` (a ValueError) with a message that says what to do.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pickle
import tempfile
import typing
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, TypeVar

ConfigT = TypeVar("ConfigT")


class CheckpointError(ValueError):
    """A checkpoint or sidecar is missing, unreadable, of another schema, altered, or does not match the code."""


def atomic_write(path: str | Path, write: Callable[[Path], None]) -> Path:
    """Write a file through `write(tmp_path)` into a unique temporary file, then rename it to `path`.

    The temporary file lives in the target folder (same file system) and is removed on failure.
    Returns the final path.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(Path(tmp))
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def is_zip(path: str | Path) -> bool:
    """Whether the file starts with a zip archive's header (torch.save files and .npz are zips)."""
    with open(path, "rb") as f:
        return f.read(4) == b"PK\x03\x04"


def first_line(exc: BaseException) -> str:
    """An exception's first message line (its type name when it has none), for one-line errors."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def write_json(path: str | Path, obj: Any) -> Path:
    """Atomically write `obj` as indented JSON."""
    text = json.dumps(obj, indent=2)
    return atomic_write(path, lambda tmp: tmp.write_text(text))


def tensors_digest(parts: Mapping[str, Mapping[str, Any]]) -> str:
    """sha256 hex digest of every tensor of every part, in sorted key order (names included)."""
    h = hashlib.sha256()
    for part in sorted(parts):
        for key in sorted(parts[part]):
            t = parts[part][key].detach().cpu().contiguous()
            h.update(f"{part}/{key}:{t.dtype}:{tuple(t.shape)};".encode())
            h.update(t.numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def save_torch(path: str | Path, meta: dict, parts: Mapping[str, Mapping[str, Any]]) -> Path:
    """Save state dicts `parts` (name -> state_dict) with `meta` (needs schema and schema_version).

    Adds `sha256` to a copy of meta, writes the checkpoint and its `.json` sidecar atomically.
    Returns the checkpoint path.
    """
    import torch

    if "schema" not in meta or "schema_version" not in meta:
        raise ValueError("checkpoint metadata needs 'schema' and 'schema_version'")
    if "meta_json" in parts:
        raise ValueError("'meta_json' is reserved")
    meta = {**meta, "sha256": tensors_digest(parts)}
    blob = {"meta_json": json.dumps(meta), **{k: dict(v) for k, v in parts.items()}}
    path = atomic_write(path, lambda tmp: torch.save(blob, tmp))
    write_json(Path(path).with_suffix(".json"), meta)
    return path


def check_schema(meta: Any, where: str, schema: str, version: int, hint: str, *, exact: bool = True) -> dict:
    """Validate a metadata object: a JSON object of this schema and version (or <= version if not exact)."""
    if not isinstance(meta, dict):
        raise CheckpointError(f"{where}: the metadata is not a JSON object; {hint}")
    found_v = meta.get("schema_version")
    ok_v = (
        found_v == version
        if exact
        else isinstance(found_v, int) and not isinstance(found_v, bool) and found_v <= version
    )
    if meta.get("schema") != schema or not ok_v:
        raise CheckpointError(
            f"{where}: schema {meta.get('schema')!r} version {found_v!r}; this code reads {schema!r} version "
            f"{version}{'' if exact else ' or older'}. {hint}"
        )
    return meta


def load_torch(
    path: str | Path, *, schema: str, version: int, parts: tuple[str, ...], hint: str, label: str = ""
) -> tuple[dict, dict]:
    """Load a checkpoint written by `save_torch`: (meta, {part: state_dict}); `label` names the kind in errors.

    Raises:
        CheckpointError: missing file, not a torch file, pickled objects (refused by weights_only),
            unreadable or mismatched metadata, missing parts, altered or non-finite tensors.
    """
    import torch

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint; {hint}")
    if not is_zip(path):
        raise CheckpointError(f"{path}: not a readable checkpoint (not a torch file: no zip header); {hint}")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        raise CheckpointError(
            f"{path}: not a readable checkpoint (it holds pickled objects, which are refused because loading "
            f"them can run code); {hint}"
        ) from exc
    except Exception as exc:  # noqa: BLE001  (torch raises many types for a bad file)
        raise CheckpointError(f"{path}: not a readable checkpoint ({first_line(exc)}); {hint}") from exc
    if not isinstance(blob, dict) or not isinstance(blob.get("meta_json"), str):
        raise CheckpointError(f"{path}: not a continuum_bench {label + ' ' if label else ''}checkpoint; {hint}")
    try:
        meta = json.loads(blob["meta_json"])
    except ValueError as exc:
        raise CheckpointError(f"{path}: unreadable metadata ({exc}); {hint}") from exc
    check_schema(meta, str(path), schema, version, hint)
    missing = [p for p in parts if not isinstance(blob.get(p), dict)]
    if missing:
        raise CheckpointError(f"{path}: the checkpoint lacks {missing}; {hint}")
    states = {p: blob[p] for p in parts}
    for p, sd in states.items():
        for k, t in sd.items():
            if not isinstance(t, torch.Tensor):
                raise CheckpointError(f"{path}: {p}/{k} is not a tensor; {hint}")
            if t.is_floating_point() and not torch.isfinite(t).all():
                raise CheckpointError(f"{path}: {p}/{k} holds NaN or inf; the file is corrupt. {hint}")
    digest = meta.get("sha256")
    if digest is None:
        raise CheckpointError(f"{path}: no sha256 in the metadata (written by an older version); {hint}")
    if tensors_digest(states) != digest:
        raise CheckpointError(
            f"{path}: the weights do not match their sha256 (the file was altered or is corrupt); {hint}"
        )
    return meta, states


def read_sidecar(path: str | Path, *, schema: str, max_version: int, hint: str) -> dict:
    """Read and validate a JSON sidecar (schema, version <= max_version).

    Raises:
        CheckpointError: missing, unreadable, not an object, or of another schema or a newer version.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such file; {hint}")
    try:
        meta = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: unreadable JSON ({exc}); {hint}") from exc
    return check_schema(meta, str(path), schema, max_version, hint, exact=False)


def config_from_dict(cls: type[ConfigT], data: Any, *, where: str = "config") -> ConfigT:
    """Rebuild a (frozen) dataclass config from a JSON object written by `dataclasses.asdict`.

    Tuple-typed fields come back from JSON as lists and are turned into tuples; nested
    dataclass fields are rebuilt recursively.

    Raises:
        CheckpointError: `data` is not an object, has unknown fields, or the config rejects a value.
    """
    if not isinstance(data, dict):
        raise CheckpointError(f"{where}: expected a JSON object for {cls.__name__}, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise CheckpointError(f"{where}: unknown {cls.__name__} fields {unknown}; it was written by another version")
    kwargs = {}
    for name, value in data.items():
        hint = hints.get(name)
        origin = typing.get_origin(hint)
        args = typing.get_args(hint)
        if dataclasses.is_dataclass(hint) and isinstance(value, dict):
            value = config_from_dict(hint, value, where=f"{where}.{name}")
        elif isinstance(value, list) and (
            origin is tuple or any(typing.get_origin(a) is tuple or a is tuple for a in args)
        ):
            value = tuple(value)
        kwargs[name] = value
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{where}: {cls.__name__} rejects these values ({exc})") from exc
