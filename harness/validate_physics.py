"""`continuum-bench validate physics`: the simulated backbone against Cosserat-rod theory.

Runs, with errors in % of the backbone length L (point distance between the MuJoCo equilibrium
at the chain's joints and tip and the reference at the same arc lengths):

    closed_forms  the Cosserat reference (validation/cosserat.py) against closed forms
                  (validation/closed_forms.py): end moment, small and large tip force, one tendon;
    frequency     the first bending frequency of clamped plain rods in MuJoCo (undamped, no
                  armature: the robot's numerical armature is reported separately) vs Euler-Bernoulli;
    robot         `robot_cases` load cases on the default robot, drawn in turn from
                  `TENSION_FAMILIES`, applied as constant tensions to frictionless cables, with
                  gravity; reference: the Cosserat rod with the cables through the disks (routing
                  "disks", the robot's routing; the parallel routing is reported beside);
    rod           `rod_cases` cases on plain rods (steel and TPU, alternating), hanging along −z:
                  gravity in a random direction of the lower hemisphere (from hanging to a
                  horizontal cantilever), a random wrench at mid length and one at the tip (forces
                  up to EI/L², also from the lower hemisphere, couples up to EI/(2L) in any
                  direction): no load compresses the rod toward its base, so no case is near
                  buckling, where the equilibrium would not be unique;
    convergence   the first `study_cases` robot and rod cases again at every links-per-segment
                  count of `links`, with the physics real-time factor of the robot at that count
                  (simulated / wall time of `mj_step`, timestep 2.5 ms · min(1, 8/links): finer
                  chains need the smaller step to come to rest).
"""

from __future__ import annotations

import dataclasses
import math
import time

import mujoco
import numpy as np
from tqdm import tqdm

from continuum_bench.assets.generate import straight_ctrl_m
from continuum_bench.assets.params import CABLE_ANGLES_DEG, CABLE_NAMES, RobotParams
from continuum_bench.assets.statics import (
    PointWrench,
    StaticsError,
    build_model,
    cable_names,
    rod_params,
    solve_static,
)
from continuum_bench.contracts import N_INPUTS
from continuum_bench.validation import closed_forms
from continuum_bench.validation.cosserat import CosseratRod, PointLoad, Tendon, solve_statics

# Bars, % of length: reference vs closed forms; robot tip mean / max and backbone mean; rod tip
# mean; MuJoCo's first bending frequency vs Euler-Bernoulli (%).
BARS = {"closed_form_pct": 0.1, "robot_tip_mean_pct": 1.0, "robot_tip_max_pct": 2.0, "robot_backbone_mean_pct": 1.5}
BARS |= {"rod_tip_mean_pct": 1.0, "frequency_pct": 5.0}
R_HANGING = ((1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0))  # d1 = x, d2 = -y, d3 = -z: the chain hangs
# The plain rods of the bars (radius, E, ν, density); links per segment as the robot's.
RODS = {
    "steel": dict(
        length_m=0.6, outer_radius_m=0.8e-3, youngs_modulus_pa=200e9, poisson_ratio=0.33, density_kg_m3=7870.0
    ),
    "tpu": dict(length_m=0.4, outer_radius_m=5e-3, youngs_modulus_pa=70e6, poisson_ratio=0.4, density_kg_m3=1200.0),
}


def chain_params(chain: dict | None = None, **fields) -> RobotParams:
    """The robot's RobotParams with the chain options of `chain` (e.g. joint_placement) and `fields`."""
    return RobotParams(**(chain or {}), **fields)


def _timestep_s(links_per_segment: int) -> float:
    """The study's physics step (s): the default step, scaled down for finer chains than the default."""
    default = RobotParams()
    return default.physics_timestep_s * min(1.0, default.links_per_segment / links_per_segment)


def hanging_rod(p: RobotParams, line_density_kg_m: float) -> CosseratRod:
    """The Cosserat rod of the chain `p`: its length and stiffnesses, clamped at its base, hanging along −z."""
    return CosseratRod(
        length_m=p.total_length_m,
        bending_stiffness_nm2=p.bending_stiffness_nm2,
        torsional_stiffness_nm2=p.torsional_stiffness_nm2,
        line_density_kg_m=line_density_kg_m,
        base_position_m=(0.0, 0.0, p.base_height_m),
        base_rotation=R_HANGING,
    )


def robot_reference(
    p: RobotParams, tensions_n: np.ndarray, gravity_m_s2, routing: str
) -> tuple[CosseratRod, tuple, tuple]:
    """The Cosserat rod, point loads (disk weights) and tendons of robot `p` (hanging along −z)."""
    rod = hanging_rod(p, p.link_mass_kg / p.link_length_m)
    disks = [(i + 1) * p.link_length_m for i in p.disk_link_indices()]
    weight = tuple(p.disk_mass_kg * np.asarray(gravity_m_s2, dtype=float))
    loads = tuple(PointLoad(arc_length_m=s, force_n=weight) for s in disks)
    tendons = []
    for k in range(len(cable_names(p))):  # seg1 a..d, seg2 a..d, ...
        seg, cable = divmod(k, len(CABLE_NAMES))
        end = (seg + 1) * p.segment_length_m
        x, y = p.cable_offset_m(CABLE_ANGLES_DEG[cable])
        if tensions_n[k] > 0:
            on = tuple(d for d in disks if d <= end + 1e-12)
            tendons.append(Tendon(offset_m=(x, -y), end_m=end, tension_n=float(tensions_n[k]), disks_m=on))
    return rod, loads, tuple(tendons)


INDEPENDENT_MAX_TENSION_N = 12.0


def independent_tensions(n_cases: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Each cable slack or pulled with U(0, 12 N), independently (probability 1/2 each)."""
    n = len(cable_names(RobotParams()))
    return [rng.uniform(0, INDEPENDENT_MAX_TENSION_N, n) * (rng.uniform(size=n) < 0.5) for _ in range(n_cases)]


def operating_tensions(n_cases: int, rng: np.random.Generator, settle_steps: int = 30) -> list[np.ndarray]:
    """Cable tensions (N, `cable_names` order) the default robot holds at rest at random commands."""
    from continuum_bench.envs.env import TendonRobotEnv

    env = TendonRobotEnv(obs_mode="projected")
    try:
        model, data = env.backend.model, env.backend.data
        ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, f"{c}_servo") for c in cable_names(RobotParams())]
        out = []
        for i in range(n_cases):
            u = rng.uniform(-1.0, 1.0, N_INPUTS)
            env.reset(seed=i, options={"initial_u": u, "settle_steps": settle_steps})
            out.append(np.clip(-data.actuator_force[ids], 0.0, None))
        return out
    finally:
        env.close()


# Tension families of the robot cases (name -> draw(n, rng)):
#   operating    what the robot itself holds at rest `settle_steps` periods after a random command
#                u ∈ [-1, 1]^6 (servo springs, friction): the loads it works under, with the
#                co-contraction of the coupled pairs (a distal cable is stretched where a proximal
#                segment bends), up to ~60 N;
#   independent  lighter and uncoupled (INDEPENDENT_MAX_TENSION_N).
TENSION_FAMILIES = {"operating": operating_tensions, "independent": independent_tensions}


def _errors_pct(positions_m: np.ndarray, s_m: np.ndarray, ref, length_m: float) -> np.ndarray:
    return 100.0 * np.linalg.norm(positions_m - ref.position_at(s_m), axis=1) / length_m


def robot_case(p: RobotParams, tensions_n: np.ndarray, gravity=(0.0, 0.0, -9.81), routings=("disks", "continuous")):
    """MuJoCo vs reference for one tension case: {"sim": StaticResult, routing: (solution, error
    % of L at the chain's stations)}."""
    sim = solve_static(
        dataclasses.replace(p, cable_friction_n=0.0), plain_rod=False, gravity_m_s2=gravity, cable_tensions_n=tensions_n
    )
    out: dict = {"sim": sim}
    for routing in routings:
        rod, loads, tendons = robot_reference(p, tensions_n, gravity, routing)
        ref = solve_statics(rod, gravity_m_s2=gravity, loads=loads, tendons=tendons, routing=routing)
        out[routing] = (ref, _errors_pct(sim.positions_m, sim.arc_length_m, ref, p.total_length_m))
    return out


def random_rod_case(rng: np.random.Generator, index: int) -> dict:
    """One plain-rod case: the rod (alternating steel / TPU), gravity and two wrenches."""
    name = list(RODS)[index % len(RODS)]
    spec = RODS[name]
    probe = rod_params(**spec)
    L, EI = probe.total_length_m, probe.bending_stiffness_nm2

    def direction() -> np.ndarray:  # lower hemisphere: never pushing the hanging rod toward its base
        v = rng.normal(size=3)
        v[2] = -abs(v[2])
        return v / np.linalg.norm(v)

    wrenches = tuple(
        PointWrench(
            arc_length_m=s,
            force_n=tuple(direction() * rng.uniform(0, 1) * EI / L**2),
            moment_nm=tuple(direction() * rng.uniform(0, 0.5) * EI / L),
        )
        for s in (L / 2, L)
    )
    return {"rod": name, "gravity_m_s2": tuple(direction() * 9.81), "wrenches": wrenches}


def rod_case(case: dict, links_per_segment: int, chain: dict | None = None) -> tuple[np.ndarray, object, object]:
    """MuJoCo vs reference for a plain-rod case: (error % of L at the stations, StaticResult, reference).

    `chain`: RobotParams chain options (joint_placement, ...); None = the benchmark's chain."""
    p = rod_params(
        **RODS[case["rod"]],
        links_per_segment=links_per_segment,
        physics_timestep_s=_timestep_s(links_per_segment),
        **(chain or {}),
    )
    sim = solve_static(p, plain_rod=True, gravity_m_s2=case["gravity_m_s2"], wrenches=case["wrenches"])
    rod = hanging_rod(p, p.rod_line_density_kg_m)
    loads = tuple(
        PointLoad(arc_length_m=w.arc_length_m, force_n=w.force_n, moment_nm=w.moment_nm) for w in case["wrenches"]
    )
    ref = solve_statics(rod, gravity_m_s2=case["gravity_m_s2"], loads=loads)
    return _errors_pct(sim.positions_m, sim.arc_length_m, ref, p.total_length_m), sim, ref


def check_closed_forms() -> list[dict]:
    """The Cosserat reference vs every closed form (error % of L), on the robot's backbone rod."""
    p = RobotParams()
    L, EI, GJ = p.total_length_m, p.bending_stiffness_nm2, p.torsional_stiffness_nm2
    rod = CosseratRod(length_m=L, bending_stiffness_nm2=EI, torsional_stiffness_nm2=GJ)  # along +z, weightless
    none = (0.0, 0.0, 0.0)
    rows = []

    def tip(**kw) -> np.ndarray:
        return solve_statics(rod, gravity_m_s2=none, **kw).positions_m[-1]

    for kappa_l in (1.0, 2.5):  # end moment about d1: the arc bends toward -y
        moment = kappa_l * EI / L
        axial, transverse = closed_forms.end_moment_tip(L, EI, moment)
        got = tip(loads=(PointLoad(arc_length_m=L, moment_nm=(moment, 0.0, 0.0)),))
        rows.append(_row(f"end moment, kappa L = {kappa_l}", got, (0.0, -transverse, axial), L))
    force = 0.003 * 3 * EI / L**2  # deflection 0.3 % of L
    got = tip(loads=(PointLoad(arc_length_m=L, force_n=(force, 0.0, 0.0)),))
    rows.append(_row("small tip force, delta = FL^3/3EI", got[:1], (closed_forms.small_force_tip(L, EI, force),), L))
    for alpha2 in (1.0, 5.0, 20.0):
        force = alpha2 * EI / L**2
        axial, transverse, _ = closed_forms.elastica_tip(L, EI, force)
        got = tip(loads=(PointLoad(arc_length_m=L, force_n=(force, 0.0, 0.0)),))
        rows.append(_row(f"elastica, FL^2/EI = {alpha2}", got, (transverse, 0.0, axial), L))
    tension, offset = 10.0, p.cable_radius_m
    kappa = closed_forms.tendon_curvature(EI, tension, offset)
    axial, transverse = closed_forms.end_moment_tip(L, EI, kappa * EI)
    got = tip(tendons=(Tendon(offset_m=(offset, 0.0), end_m=L, tension_n=tension),))
    rows.append(_row(f"one tendon, T = {tension} N (kappa = Tr/EI)", got, (transverse, 0.0, axial), L))
    return rows


def _row(name: str, got, expected, length_m: float) -> dict:
    err = 100.0 * float(np.linalg.norm(np.asarray(got) - np.asarray(expected))) / length_m
    return {"case": name, "error_pct": err, "meets_bar": bool(err <= BARS["closed_form_pct"])}


def first_bending_frequency(p: RobotParams, duration_s: float = 3.0, amplitude: float = 0.01) -> float:
    """First bending frequency (Hz) of the plain rod `p` in MuJoCo, no gravity: released from the
    static shape of a small tip load (bending angles ∝ the moment, tip deflection ~ amplitude · L),
    the period from the upward zero crossings of the tip's x."""
    model = build_model(p, plain_rod=True, gravity_m_s2=(0.0, 0.0, 0.0))
    data = mujoco.MjData(model)
    n, l_m = p.n_links, p.link_length_m
    s_joint = p.joint_arc_lengths_m(plain_rod=True)
    for i in range(n):
        joint = model.joint(f"{p.link_body_name(i)}_by")
        moment_share = (p.total_length_m - s_joint[i]) / p.total_length_m
        data.qpos[model.jnt_qposadr[joint.id]] = 3 * amplitude * moment_share * l_m / p.total_length_m
    tip = model.site("tip").id
    xs = []
    for _ in range(math.ceil(duration_s / model.opt.timestep)):
        mujoco.mj_step(model, data)
        xs.append(data.site_xpos[tip, 0])
    x = np.asarray(xs) - np.mean(xs)
    up = np.flatnonzero((x[:-1] < 0) & (x[1:] >= 0))
    if len(up) < 3:
        raise RuntimeError("fewer than two periods in the record; raise duration_s")
    t = (up + x[up] / (x[up] - x[up + 1])) * model.opt.timestep  # interpolated crossings
    return (len(t) - 1) / (t[-1] - t[0])


def check_frequencies(chain: dict | None = None) -> list[dict]:
    """MuJoCo vs Euler-Bernoulli for each plain rod, undamped, without and with the robot's armature."""
    rows = []
    for name, spec in RODS.items():
        for armature in (0.0, RobotParams().joint_armature_kgm2):
            p = rod_params(
                **spec,
                joint_damping_nms_rad=0.0,
                joint_armature_kgm2=armature,
                physics_timestep_s=5e-5,
                **(chain or {}),
            )
            theory = closed_forms.first_bending_frequency_hz(
                p.total_length_m, p.bending_stiffness_nm2, p.rod_line_density_kg_m
            )
            sim = float(first_bending_frequency(p))
            err = 100.0 * (sim - theory) / theory
            rows.append(
                {
                    "rod": name,
                    "armature_kgm2": armature,
                    "mujoco_hz": sim,
                    "euler_bernoulli_hz": theory,
                    "error_pct": err,
                    "meets_bar": bool(abs(err) <= BARS["frequency_pct"]) if armature == 0.0 else None,
                }
            )
    return rows


def missed_bars(res: dict) -> list[str]:
    """The bars (`BARS`) that a `validate_physics` result misses, by name; [] when all are met."""
    missed = [f"closed form {c['case']}" for c in res["closed_forms"] if not c["meets_bar"]]
    missed += [f"frequency {f['rod']}" for f in res["frequency"] if f["meets_bar"] is False]
    if not res["robot"]["meets_bars"]:
        missed.append("robot tip/backbone")
    if not res["rod_meets_bars"]:
        missed.append("plain rod tip")
    return missed


def physics_real_time_factor(links_per_segment: int, duration_s: float = 2.0, chain: dict | None = None) -> float:
    """Simulated / wall time of `mj_step` for the robot at this link count (servo cables at rest)."""
    p = chain_params(chain, links_per_segment=links_per_segment, physics_timestep_s=_timestep_s(links_per_segment))
    model = build_model(p, plain_rod=False)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    data.ctrl[:] = straight_ctrl_m(model, data, p.cable_pretension_m)
    steps = math.ceil(duration_s / model.opt.timestep)
    t0 = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(model, data)
    return steps * model.opt.timestep / (time.perf_counter() - t0)


# Finer plain-rod chains than this are left out of the study: at 32 links per segment the steel and
# TPU chains still crept after 60 s at the robot's joint damping, and with a quarter of it the
# steel chain went unstable at the study's 0.625 ms step (docs/decisions.md §20).
ROD_STUDY_MAX_LINKS = 16


def _settled(run, cases) -> tuple[list, int]:
    """Errors of the cases that come to rest, and how many did not (StaticsError)."""
    errors, unsettled = [], 0
    for case in cases:
        try:
            errors.append(run(case))
        except StaticsError:
            unsettled += 1
    return errors, unsettled


def _summary(errors: list[np.ndarray]) -> dict:
    tips = np.array([e[-1] for e in errors])
    return {
        "cases": len(errors),
        "tip_mean_pct": float(tips.mean()),
        "tip_max_pct": float(tips.max()),
        "backbone_mean_pct": float(np.mean([e.mean() for e in errors])),
        "backbone_max_pct": float(max(e.max() for e in errors)),
    }


def validate_physics(
    robot_cases: int = 50,
    rod_cases: int = 50,
    seed: int = 0,
    links: tuple[int, ...] = (4, 8, 16, 32),
    study_cases: int = 8,
    progress: bool = True,
    chain: dict | None = None,
) -> dict:
    """Run every check (module docstring); returns the results as plain data (JSON-ready).

    `chain`: RobotParams chain options of the simulated chain (e.g. {"joint_placement":
    "node_centred"}) for the robot, the rods, the frequencies and the study; None = the benchmark's
    robot. The robot's load cases are drawn on the benchmark's robot either way."""
    rng = np.random.default_rng(seed)
    t_start = time.perf_counter()
    res: dict = {"seed": seed, "bars": BARS, "chain": dict(chain or {})}
    res |= {"closed_forms": check_closed_forms(), "frequency": check_frequencies(chain)}
    p = chain_params(chain)
    names = list(TENSION_FAMILIES)
    family_of = [names[i % len(names)] for i in range(robot_cases)]
    drawn = {name: iter(TENSION_FAMILIES[name](family_of.count(name), rng)) for name in names}
    tensions = [next(drawn[name]) for name in family_of]
    robot = {"disks": [], "continuous": []}
    shapes = []
    for i, t in enumerate(tqdm(tensions, desc="validate physics: robot", unit="case", disable=not progress)):
        case = robot_case(p, t)
        for routing in robot:
            robot[routing].append(case[routing][1])
        if i < 6:
            shapes.append(
                {
                    "mujoco_m": case["sim"].positions_m.tolist(),
                    **{
                        routing: case[routing][0]
                        .positions_m[:: max(1, len(case[routing][0].positions_m) // 200)]
                        .tolist()
                        for routing in robot
                    },
                }
            )
    res["robot"] = {
        "tensions_n": [t.tolist() for t in tensions],
        "families": family_of,
        "summary": {routing: _summary(e) for routing, e in robot.items()},
        "per_family": {
            name: _summary([e for e, f in zip(robot["disks"], family_of) if f == name])
            for name in names
            if name in family_of
        },
        "per_case": [
            {
                "family": f,
                "tip_pct": float(d[-1]),
                "backbone_mean_pct": float(d.mean()),
                "continuous_tip_pct": float(c[-1]),
            }
            for d, c, f in zip(robot["disks"], robot["continuous"], family_of)
        ],
        "error_along_arc_pct": {routing: np.array(e).mean(axis=0).tolist() for routing, e in robot.items()},
        "arc_length_m": (np.arange(p.n_links + 1) * p.link_length_m).tolist(),
        "shapes": shapes,
    }
    s = res["robot"]["summary"]["disks"]
    res["robot"]["meets_bars"] = bool(
        s["tip_mean_pct"] <= BARS["robot_tip_mean_pct"]
        and s["tip_max_pct"] <= BARS["robot_tip_max_pct"]
        and s["backbone_mean_pct"] <= BARS["robot_backbone_mean_pct"]
    )
    rod_specs = [random_rod_case(rng, i) for i in range(rod_cases)]
    rod_errors: dict[str, list] = {name: [] for name in RODS}
    for case in tqdm(rod_specs, desc="validate physics: rods", unit="case", disable=not progress):
        rod_errors[case["rod"]].append(rod_case(case, p.links_per_segment, chain)[0])
    res["rod"] = {name: _summary(e) for name, e in rod_errors.items() if e}
    res["rod_meets_bars"] = bool(all(v["tip_mean_pct"] <= BARS["rod_tip_mean_pct"] for v in res["rod"].values()))
    study = []
    for n in tqdm(links, desc="validate physics: convergence", unit="count", disable=not progress):
        pn = chain_params(chain, links_per_segment=n, physics_timestep_s=_timestep_s(n))
        robot_e, robot_unsettled = _settled(
            lambda t, pn=pn: robot_case(pn, t, routings=("disks",))["disks"][1], tensions[:study_cases]
        )
        row = {
            "links_per_segment": n,
            "timestep_s": pn.physics_timestep_s,
            "robot": _summary(robot_e) if robot_e else None,
            "robot_not_at_rest": robot_unsettled,
            "physics_real_time_factor": physics_real_time_factor(n, chain=chain),
        }
        if n <= ROD_STUDY_MAX_LINKS:
            rod_e, rod_unsettled = _settled(lambda c, n=n: rod_case(c, n, chain)[0], rod_specs[:study_cases])
            row |= {"rod": _summary(rod_e) if rod_e else None, "rod_not_at_rest": rod_unsettled}
        study.append(row)
    res["convergence"] = study
    res["seconds"] = time.perf_counter() - t_start
    return res
