"""What a sweep runs: the grid (`SweepSpec`), its cells (`expand_grid`) and its TOML file.

A sweep is the product seeds × conditions × tasks × controllers; each `Cell` is one evaluation
of one controller on one task's instances for one seed under one condition, exactly what
`continuum-bench eval --controller C --tasks T --seed S --no-video` runs (the same instances and
episode seeds), on the robot of the condition (harness/conditions.py). Settings that change a
cell's numbers (budgets, task settings, law, Jacobian, checkpoints) are hashed into
`SweepSpec.settings_key`; a results folder only ever holds cells of one key, so a resumed or
extended sweep never mixes budgets.

A sweep file is TOML with the same names as the command-line flags (all optional; a flag given
on the command line wins):

    seeds = [0, 1, 2, 3, 4]
    controllers = ["node", "oracle"]
    tasks = ["regulation", "tracking"]
    conditions = ["nominal", "friction=0", "friction=2"]
    samples = 1000            # exploration samples per seed (collected once, cached)
    epochs = 200              # self-model training iterations (omit: NodeConfig's default)
    law = "stacked"
    jacobian = "fd"
    [episodes]                # per task (tracking always has its two paths)
    regulation = 4
    [task_config]             # envs/task_instance.py TaskConfig fields, e.g. shorter episodes
    regulation_duration_s = 10.0
    [checkpoints]             # controller -> checkpoint file, instead of the cache
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

from continuum_bench.envs.tasks import DEFAULT_EPISODES, TASK_NAMES, TASKS, TaskConfig
from continuum_bench.harness.contenders import CONTROLLER_NAMES, CONTROLLERS

FILE_KEYS = (
    "seeds",
    "controllers",
    "tasks",
    "conditions",
    "samples",
    "epochs",
    "law",
    "jacobian",
    "episodes",
    "task_config",
    "checkpoints",
    "torch_threads",
)


@dataclass(frozen=True, kw_only=True)
class SweepSpec:
    """A sweep's grid and the settings every cell shares.

    Attributes:
        seeds, controllers, tasks, conditions: the axes (conditions as canonical names).
        episodes: task -> instances per cell (tracking: ignored, always its two paths).
        n_samples: exploration samples per seed; node_epochs: self-model training iterations
            (None: NodeConfig's default) — both as in `eval`, cached per seed under `cache_dir`.
        task_config: TaskConfig field overrides (durations in s, draws ...).
        law, jacobian: the hybrid law and Jacobian mode of node/oracle/broyden.
        checkpoints: controller -> checkpoint path used instead of the cache.
        torch_threads: torch intra-op threads per cell (1: one core per worker).

    Raises:
        ValueError (in __post_init__): an empty or unknown axis value, duplicated values, a bad
            count, an unknown TaskConfig field.
    """

    seeds: tuple[int, ...]
    controllers: tuple[str, ...]
    tasks: tuple[str, ...]
    conditions: tuple[str, ...] = ("nominal",)
    episodes: dict = field(default_factory=lambda: dict(DEFAULT_EPISODES))
    n_samples: int = 1000
    node_epochs: int | None = None
    task_config: dict = field(default_factory=dict)
    law: str = "stacked"
    jacobian: str = "fd"
    checkpoints: dict = field(default_factory=dict)
    torch_threads: int = 1
    out_dir: str = "results/sweep"
    cache_dir: str = "results/cache"

    def __post_init__(self):
        from continuum_bench.harness.conditions import parse_condition
        from continuum_bench.harness.evaluate import check_checkpoints, check_torch_threads

        for name, values, choices in (
            ("controllers", self.controllers, CONTROLLER_NAMES),
            ("tasks", self.tasks, TASK_NAMES),
        ):
            bad = [v for v in values if v not in choices]
            if bad or not values:
                raise ValueError(f"{name}: unknown or none {bad}; choose from {', '.join(choices)}")
        if not self.seeds or any(isinstance(s, bool) or not isinstance(s, int) or s < 0 for s in self.seeds):
            raise ValueError(f"seeds must be integers >= 0, at least one, got {list(self.seeds)}")
        if not self.conditions:
            raise ValueError("conditions: at least one (e.g. 'nominal')")
        canonical = tuple(parse_condition(c).name for c in self.conditions)
        if canonical != tuple(self.conditions):
            raise ValueError(f"conditions must be canonical names ({list(canonical)}); use `normalized_spec`")
        for name in ("seeds", "controllers", "tasks", "conditions"):
            values = getattr(self, name)
            if len(set(values)) != len(values):
                raise ValueError(f"{name} holds a value twice: {list(values)}")
        bad = {k: v for k, v in self.episodes.items() if k not in TASK_NAMES or not _is_count(v, 1)}
        if bad:
            raise ValueError(f"episodes must map task names to counts >= 1, got {bad}")
        if not _is_count(self.n_samples, 2) or (self.node_epochs is not None and not _is_count(self.node_epochs, 1)):
            raise ValueError(f"need samples >= 2 and epochs >= 1, got {self.n_samples} and {self.node_epochs}")
        task_config(self.task_config)
        check_checkpoints(self.checkpoints)
        check_torch_threads(self.torch_threads)

    @property
    def settings_key(self) -> str:
        """12 hex digits of the SHA-256 of every setting that changes a cell's numbers (not the axes)."""
        blob = {
            "episodes": {t: self.episodes_for(t) for t in TASK_NAMES},
            "n_samples": self.n_samples,
            "node_epochs": self.node_epochs,
            "task_config": asdict(task_config(self.task_config)),
            "law": self.law,
            "jacobian": self.jacobian,
            "checkpoints": dict(sorted(self.checkpoints.items())),
        }
        return hashlib.sha256(json.dumps(blob, sort_keys=True, default=str).encode()).hexdigest()[:12]

    def episodes_for(self, task: str) -> int:
        """Instances per cell of `task` (tracking: its fixed two paths)."""
        if TASKS[task].fixed_instances:
            return 2
        return int(self.episodes.get(task, DEFAULT_EPISODES.get(task, TASKS[task].default_episodes)))

    def describe(self) -> dict:
        """JSON-ready record of the spec (what sweep.json holds)."""
        d = asdict(self)
        d["settings_key"] = self.settings_key
        return d


def _is_count(v, minimum: int) -> bool:
    return not isinstance(v, bool) and isinstance(v, int) and v >= minimum


def task_config(overrides: dict) -> TaskConfig:
    """TaskConfig with `overrides` (field -> value; numbers coerced to the default's type).

    Raises:
        ValueError: an unknown field (the message lists them) or a value of the wrong kind.
    """
    known = {f.name: f for f in fields(TaskConfig)}
    kw = {}
    for k, v in overrides.items():
        if k not in known or k == "witness":
            raise ValueError(
                f"task_config: unknown field {k!r}; choose from {', '.join(n for n in known if n != 'witness')}"
            )
        default = getattr(TaskConfig(), k)
        try:
            kw[k] = tuple(float(x) for x in v) if isinstance(default, tuple) else type(default)(v)
        except (TypeError, ValueError):
            raise ValueError(f"task_config: {k} must be like {default!r}, got {v!r}") from None
    return replace(TaskConfig(), **kw)


@dataclass(frozen=True, order=True)
class Cell:
    """One grid point: a seed, a condition, a task and a controller."""

    seed: int
    condition: str
    task: str
    controller: str

    @property
    def cell_id(self) -> str:
        """A file-name-safe id, unique in the grid: seed0__nominal__regulation__node."""
        cond = re.sub(r"[^A-Za-z0-9=+.-]", "_", self.condition)
        return f"seed{self.seed}__{cond}__{self.task}__{self.controller}"

    def keys(self) -> dict:
        return {"seed": self.seed, "condition": self.condition, "task": self.task, "controller": self.controller}


def expand_grid(spec: SweepSpec) -> list[Cell]:
    """Every cell of the grid, seeds outermost, then conditions, tasks, controllers (in the spec's order)."""
    return [
        Cell(seed, cond, task, ctl)
        for seed in spec.seeds
        for cond in spec.conditions
        for task in spec.tasks
        for ctl in spec.controllers
    ]


def load_sweep_file(path: str | Path) -> dict:
    """The settings of a TOML sweep file (keys: `FILE_KEYS`).

    Raises:
        ValueError: unknown keys (the message lists the known ones) or a file that is not TOML.
        OSError: the file cannot be read.
    """
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib

    text = Path(path).read_text(encoding="utf-8")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not a TOML file ({exc})") from None
    unknown = sorted(set(data) - set(FILE_KEYS))
    if unknown:
        raise ValueError(f"{path}: unknown keys {unknown}; a sweep file may set {', '.join(FILE_KEYS)}")
    return data


def normalized_spec(settings: dict, out_dir: str, cache_dir: str) -> SweepSpec:
    """A SweepSpec from file/CLI settings (the names of `FILE_KEYS`); conditions are made canonical.

    Raises:
        ValueError: see SweepSpec; a missing axis.
    """
    from continuum_bench.harness.conditions import parse_condition

    missing = [k for k in ("seeds", "controllers", "tasks") if not settings.get(k)]
    if missing:
        raise ValueError(f"the sweep needs {', '.join(missing)} (flags --{' --'.join(missing)}, or a sweep file)")
    tasks = settings["tasks"]
    if list(tasks) == ["all"]:
        tasks = TASK_NAMES
    controllers = tuple(settings["controllers"])
    if controllers == ("all",):
        controllers = tuple(n for n in CONTROLLER_NAMES if not CONTROLLERS[n].slow)
    episodes = dict(DEFAULT_EPISODES)
    episodes.update(settings.get("episodes") or {})
    return SweepSpec(
        seeds=tuple(int(s) for s in settings["seeds"]),
        controllers=controllers,
        tasks=tuple(tasks),
        conditions=tuple(dict.fromkeys(parse_condition(c).name for c in settings.get("conditions") or ["nominal"])),
        episodes=episodes,
        n_samples=int(settings.get("samples", 1000)),
        node_epochs=None if settings.get("epochs") is None else int(settings["epochs"]),
        task_config=dict(settings.get("task_config") or {}),
        law=settings.get("law", "stacked"),
        jacobian=settings.get("jacobian", "fd"),
        checkpoints=dict(settings.get("checkpoints") or {}),
        torch_threads=int(settings.get("torch_threads", 1)),
        out_dir=out_dir,
        cache_dir=cache_dir,
    )
