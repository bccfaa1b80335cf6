"""Test conditions of a sweep: named, seeded perturbations of the simulated robot (`FAMILIES`).

One table, `FAMILIES`, defines every non-ideality a sweep can vary: its physical meaning, unit,
nominal value (what the main benchmark runs) and the default levels of its robustness curve. A
condition is named `nominal`, `FAMILY=LEVEL` (e.g. `friction=2`, `camera_shift=5`,
`stiffness=-20`) or several joined by `+` (`friction=2+backlash=1`). A level equal to the
family's nominal value is the nominal robot. `condition_sim_config(name, seed)` turns a condition
into the `SimConfig` of the robot it runs on; the seed draws its random parts (the camera error's
directions, envs/perturb.py), so every controller of a cell's seed meets the same perturbed robot.

Self-models and other learned contenders are trained on the nominal robot (the evaluation cache
holds one entry per seed, collected without perturbation) and tested on the perturbed one: the
sim-to-real question. The perturbation is unknown to every controller; the oracle is the one
exception where it reads the simulator (its Jacobian sees the true cameras and physics).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from continuum_bench.envs.mujoco_backend import SimConfig
from continuum_bench.envs.perturb import Perturbation

NOMINAL = "nominal"


@dataclass(frozen=True)
class Family:
    """One row of `FAMILIES`: which knob a condition sets, in what unit, and what it means.

    Attributes:
        knob: a `SimConfig` field or "perturbation.<field>" of `envs.perturb.Perturbation`.
        unit: the unit of a level as written in a condition name.
        nominal: the level of the nominal robot (the benchmark's defaults), in `unit`.
        levels: the default non-nominal levels of the family's robustness curve, in `unit`.
        to_knob: level (unit) -> the knob's value.
        meaning: what the perturbation does physically.
    """

    knob: str
    unit: str
    nominal: float
    levels: tuple[float, ...]
    to_knob: object
    meaning: str


def _same(x: float) -> float:
    return float(x)


FAMILIES: dict[str, Family] = {
    "friction": Family(
        "perturbation.cable_friction_scale",
        "x",
        1.0,
        (0.0, 2.0),
        _same,
        "tendon dry friction (hysteresis) of robot.xml times this factor",
    ),
    "image_noise": Family(
        "image_noise_std",
        "gray levels",
        2.0,
        (5.0, 10.0),
        _same,
        "Gaussian pixel noise, standard deviation per pixel (same on R, G, B)",
    ),
    "camera_shift": Family(
        "perturbation.camera_shift_mm",
        "mm",
        0.0,
        (2.0, 5.0),
        _same,
        "each camera displaced this far in a random direction; the calibration is not updated",
    ),
    "camera_tilt": Family(
        "perturbation.camera_tilt_deg",
        "deg",
        0.0,
        (0.5, 1.0),
        _same,
        "each camera turned this far about a random axis; the calibration is not updated",
    ),
    "light": Family(
        "perturbation.light_scale",
        "x",
        1.0,
        (0.5, 1.5),
        _same,
        "intensity of the headlight and the key light times this factor",
    ),
    "backdrop": Family(
        "perturbation.backdrop_gray",
        "reflectance",
        0.85,
        (0.5, 0.35),
        _same,
        "gray reflectance of both backdrops (0 black, 1 white); darker is closer to the robot's threshold",
    ),
    "obstacle": Family(
        "perturbation.obstacle_radius_mm",
        "mm",
        15.0,
        (10.0, 25.0),
        _same,
        "radius of the red obstacle sphere (obstacle and self-motion tasks)",
    ),
    "backlash": Family(
        "perturbation.servo_backlash_deg",
        "deg",
        0.0,
        (1.0, 3.0),
        _same,
        "dead band between each servo horn and its cables, in horn degrees (u = +-1 turns a horn +-60 deg)",
    ),
    "tip_noise": Family(
        "tip_noise_std_m",
        "mm",
        0.2,
        (0.5, 1.0),
        lambda mm: 1e-3 * mm,
        "tip tracker noise, standard deviation per axis",
    ),
    "stiffness": Family(
        "perturbation.stiffness_scale",
        "%",
        0.0,
        (-20.0, 20.0),
        lambda pct: 1.0 + pct / 100.0,
        "bending and torsion stiffness of every backbone joint changed by this percentage",
    ),
}


@dataclass(frozen=True)
class Condition:
    """A parsed condition: its canonical name and the (family, level) pairs it sets (none: nominal)."""

    name: str
    settings: tuple[tuple[str, float], ...]

    @property
    def family(self) -> str:
        """The family of a single-family condition, "nominal", or "combined"."""
        if not self.settings:
            return NOMINAL
        return self.settings[0][0] if len(self.settings) == 1 else "combined"

    @property
    def level(self) -> float | None:
        """The level of a single-family condition (None for nominal and combined ones)."""
        return self.settings[0][1] if len(self.settings) == 1 else None


def _format_level(x: float) -> str:
    return f"{x:g}"


def parse_condition(text: str) -> Condition:
    """`nominal`, `FAMILY=LEVEL` or parts joined by `+` -> a `Condition` with its canonical name
    (families in `FAMILIES` order, levels as %g, nominal levels dropped).

    Raises:
        ValueError: an unknown family (the message lists them), a level that is not a number, a
            family given twice, or a level the knob rejects.
    """
    text = str(text).strip()
    if text == NOMINAL:
        return Condition(NOMINAL, ())
    levels: dict[str, float] = {}
    for part in text.split("+"):
        fam, sep, value = part.strip().partition("=")
        fam = fam.strip()
        if not sep or fam not in FAMILIES:
            raise ValueError(
                f"condition {text!r}: {part!r} is not FAMILY=LEVEL with a family of {', '.join(FAMILIES)} "
                f"(or '{NOMINAL}'); `continuum-bench sweep --list-conditions` shows the table"
            )
        if fam in levels:
            raise ValueError(f"condition {text!r} sets {fam} twice")
        try:
            level = float(value)
        except ValueError:
            raise ValueError(f"condition {text!r}: the level of {fam} must be a number, got {value!r}") from None
        if not math.isfinite(level):
            raise ValueError(f"condition {text!r}: the level of {fam} must be finite")
        levels[fam] = level
    settings = tuple((f, levels[f]) for f in FAMILIES if f in levels and levels[f] != FAMILIES[f].nominal)
    name = "+".join(f"{f}={_format_level(v)}" for f, v in settings) or NOMINAL
    cond = Condition(name, settings)
    condition_sim_config(cond, seed=0)  # the knobs' own checks, now
    return cond


def condition_sim_config(condition: Condition | str, seed: int, base: SimConfig = SimConfig()) -> SimConfig:
    """The `SimConfig` of the robot under `condition`; `seed` draws its random parts.

    Raises:
        ValueError: see `parse_condition`, or a knob value out of its range.
    """
    cond = parse_condition(condition) if isinstance(condition, str) else condition
    sim_kw: dict = {}
    pert_kw: dict = {}
    for fam, level in cond.settings:
        spec = FAMILIES[fam]
        value = spec.to_knob(level)
        if spec.knob.startswith("perturbation."):
            pert_kw[spec.knob.split(".", 1)[1]] = value
        else:
            sim_kw[spec.knob] = value
    if not cond.settings:
        return base
    try:
        return replace(base, **sim_kw, perturbation=replace(base.perturbation, **pert_kw, seed=int(seed)))
    except ValueError as exc:
        raise ValueError(f"condition {cond.name!r}: {exc}") from None


def default_curve_conditions(families: tuple[str, ...]) -> tuple[str, ...]:
    """`nominal` and every default level of the given families: the points of their robustness curves."""
    out = [NOMINAL]
    for fam in families:
        if fam not in FAMILIES:
            raise ValueError(f"unknown condition family {fam!r}; choose from {', '.join(FAMILIES)}")
        out += [parse_condition(f"{fam}={_format_level(v)}").name for v in FAMILIES[fam].levels]
    return tuple(out)


def conditions_table() -> str:
    """The `FAMILIES` table as Markdown (what `sweep --list-conditions` prints)."""
    lines = [
        "| family | unit | nominal | default levels | knob | meaning |",
        "|---|---|---|---|---|---|",
    ]
    for name, f in FAMILIES.items():
        levels = ", ".join(_format_level(v) for v in f.levels)
        lines.append(f"| `{name}` | {f.unit} | {_format_level(f.nominal)} | {levels} | `{f.knob}` | {f.meaning} |")
    return "\n".join(lines)


__all__ = [
    "FAMILIES",
    "NOMINAL",
    "Condition",
    "Family",
    "Perturbation",
    "condition_sim_config",
    "conditions_table",
    "default_curve_conditions",
    "parse_condition",
]
