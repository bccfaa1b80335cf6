"""The Cosserat reference against closed forms, the MuJoCo statics builder, and `validate physics`."""

from __future__ import annotations

import json

import numpy as np
import pytest

from continuum_bench.assets.params import RobotParams
from continuum_bench.assets.statics import PointWrench, StaticsError, rod_params, solve_static
from continuum_bench.harness.validate_physics import RODS, _timestep_s, hanging_rod
from continuum_bench.validation import closed_forms
from continuum_bench.validation.cosserat import CosseratRod, PointLoad, Tendon, solve_statics

L, EI, GJ = 0.3, 0.0149, 0.0112
ROD = CosseratRod(length_m=L, bending_stiffness_nm2=EI, torsional_stiffness_nm2=GJ)  # along +z from the origin
NO_GRAVITY = (0.0, 0.0, 0.0)
BAR = 1e-3 * L  # the reference within 0.1 % of length of every closed form


def tip(**loads) -> np.ndarray:
    return solve_statics(ROD, gravity_m_s2=NO_GRAVITY, **loads).positions_m[-1]


@pytest.mark.parametrize("kappa_l", [0.5, 2.0])
def test_end_moment_gives_the_circular_arc(kappa_l):
    moment = kappa_l * EI / L
    axial, transverse = closed_forms.end_moment_tip(L, EI, moment)
    got = tip(loads=(PointLoad(arc_length_m=L, moment_nm=(moment, 0.0, 0.0)),))
    assert np.linalg.norm(got - [0.0, -transverse, axial]) < BAR


def test_small_tip_force_gives_the_beam_deflection():
    force = 0.01 * 3 * EI / L**2  # deflection 1 % of L
    got = tip(loads=(PointLoad(arc_length_m=L, force_n=(force, 0.0, 0.0)),))
    assert got[0] == pytest.approx(closed_forms.small_force_tip(L, EI, force), abs=BAR)


@pytest.mark.parametrize("alpha2", [2.0, 10.0])
def test_large_tip_force_gives_the_elastica(alpha2):
    force = alpha2 * EI / L**2
    axial, transverse, psi0 = closed_forms.elastica_tip(L, EI, force)
    assert psi0 > 0.5  # a large deflection: linear theory would be far off
    got = tip(loads=(PointLoad(arc_length_m=L, force_n=(force, 0.0, 0.0)),))
    assert np.linalg.norm(got - [transverse, 0.0, axial]) < BAR
    assert abs(transverse - closed_forms.small_force_tip(L, EI, force)) > 10 * BAR


def test_one_parallel_tendon_bends_the_rod_into_an_arc_of_curvature_tr_over_ei():
    tension, offset = 8.0, 0.007
    kappa = closed_forms.tendon_curvature(EI, tension, offset)
    axial, transverse = closed_forms.end_moment_tip(L, EI, kappa * EI)
    got = tip(tendons=(Tendon(offset_m=(offset, 0.0), end_m=L, tension_n=tension),))
    assert np.linalg.norm(got - [transverse, 0.0, axial]) < BAR


def test_routing_through_disks_without_load_between_them_matches_the_parallel_routing_for_a_straight_pull():
    # a tendon anchored at the tip, on the axis' plane: both routings give the same arc to first order
    disks = tuple(np.linspace(0.025, L, 12))
    tendon = dict(offset_m=(0.007, 0.0), end_m=L, tension_n=1.0, disks_m=disks)
    cont = solve_statics(ROD, gravity_m_s2=NO_GRAVITY, tendons=(Tendon(**tendon),), routing="continuous")
    disk = solve_statics(ROD, gravity_m_s2=NO_GRAVITY, tendons=(Tendon(**tendon),), routing="disks")
    assert np.linalg.norm(cont.positions_m[-1] - disk.positions_m[-1]) < 0.01 * L
    assert disk.residual < 1e-9


def test_reference_rejects_bad_input_with_the_rule():
    with pytest.raises(ValueError, match="routing"):
        solve_statics(ROD, routing="spiral")
    with pytest.raises(ValueError, match="outside"):
        solve_statics(ROD, loads=(PointLoad(arc_length_m=2 * L),))
    with pytest.raises(ValueError, match="disks_m"):
        solve_statics(ROD, tendons=(Tendon(offset_m=(0.007, 0.0), end_m=L, tension_n=1.0),), routing="disks")
    with pytest.raises(ValueError, match="bending_stiffness"):
        CosseratRod(length_m=L, bending_stiffness_nm2=0.0, torsional_stiffness_nm2=GJ)


def test_a_converged_plain_rod_in_mujoco_matches_the_reference():
    # steel rod of the bars at 32 links per segment, gravity sideways and a tip force
    p = rod_params(**RODS["steel"], links_per_segment=32, physics_timestep_s=_timestep_s(32))
    gravity = (9.81, 0.0, 0.0)
    wrench = PointWrench(arc_length_m=0.6, force_n=(0.0, 0.05, 0.0))
    sim = solve_static(p, plain_rod=True, gravity_m_s2=gravity, wrenches=(wrench,))
    rod = hanging_rod(p, p.rod_line_density_kg_m)
    ref = solve_statics(rod, gravity_m_s2=gravity, loads=(PointLoad(arc_length_m=0.6, force_n=wrench.force_n),))
    deflection = np.linalg.norm(sim.positions_m[-1] - [0.0, 0.0, -0.6])
    assert deflection > 0.05  # a large deflection (> 8 % of L), not a trivial case
    errors = np.linalg.norm(sim.positions_m - ref.position_at(sim.arc_length_m), axis=1)
    assert errors[-1] < 0.005 * 0.6 and errors.mean() < 0.003 * 0.6


def test_statics_builder_errors_name_the_fix():
    p = RobotParams()
    with pytest.raises(ValueError, match="no cables"):
        solve_static(
            rod_params(
                length_m=0.3, outer_radius_m=1e-3, youngs_modulus_pa=1e9, poisson_ratio=0.3, density_kg_m3=1000.0
            ),
            plain_rod=True,
            cable_tensions_n=np.zeros(12),
        )
    with pytest.raises(ValueError, match=r"\[0, 60"):
        solve_static(p, plain_rod=False, cable_tensions_n=np.full(12, 100.0))
    with pytest.raises(ValueError, match="outside"):
        solve_static(p, plain_rod=False, wrenches=(PointWrench(arc_length_m=1.0),))
    with pytest.raises(StaticsError, match="raise max_time_s"):
        solve_static(p, plain_rod=False, cable_tensions_n=np.r_[10.0, np.zeros(11)], max_time_s=0.05)


def test_missed_bars_names_every_bar_a_result_misses():
    from continuum_bench.harness.validate_physics import missed_bars

    res = {
        "closed_forms": [{"case": "end_moment", "meets_bar": True}, {"case": "elastica", "meets_bar": True}],
        "frequency": [{"rod": "steel", "meets_bar": True}, {"rod": "steel", "meets_bar": None}],
        "robot": {"meets_bars": True},
        "rod_meets_bars": True,
    }
    assert missed_bars(res) == []  # None: a row reported without a bar (with armature)
    res["closed_forms"][1]["meets_bar"] = False
    res["frequency"][0]["meets_bar"] = False
    res["robot"]["meets_bars"] = False
    res["rod_meets_bars"] = False
    assert missed_bars(res) == ["closed form elastica", "frequency steel", "robot tip/backbone", "plain rod tip"]


def test_validate_physics_cli_writes_tables_and_figures(tmp_path, capsys):
    from continuum_bench.harness.cli import main
    from continuum_bench.harness.validate_physics import missed_bars

    out = tmp_path / "physics"
    args = ["validate", "physics", "--robot-cases", "2", "--rod-cases", "2", "--links", "4", "--study-cases", "1"]
    status = main([*args, "--out", str(out), "--strict"])
    res = json.loads((out / "results.json").read_text())
    missed = missed_bars(res)
    assert status == (1 if missed else 0)  # --strict: the exit status says whether every bar is met
    err = capsys.readouterr().err
    assert all(name in err for name in missed)
    assert all(r["meets_bar"] for r in res["closed_forms"])
    assert res["robot"]["summary"]["disks"]["cases"] == 2 and set(res["robot"]["families"]) == {
        "operating",
        "independent",
    }
    assert [r["links_per_segment"] for r in res["convergence"]] == [4]
    for name in ("shapes.png", "error_along_arc.png", "convergence.png"):
        assert (out / name).stat().st_size > 10_000
    assert main(["validate", "physics", "--robot-cases", "1", "--study-cases", "2", "--out", str(out)]) == 2
