"""node_mpc's in-position hold (control/hold.py): still at a reached static reference, moving otherwise.

In closed loop on the linear robot: tests/test_mpc.py."""

from __future__ import annotations

import numpy as np
import pytest

from continuum_bench.contracts import N_INPUTS, SHAPE_DIM, TIP_DIM
from continuum_bench.control.hold import HoldConfig, InPositionHold, tip_in_deadband


def _obs(shape_err_px: float, tip_err_m: float, rate: float = 0.0) -> dict:
    """An observation whose first control point is `shape_err_px` off and tip `tip_err_m` off."""
    shape_ref, tip_ref = np.zeros(SHAPE_DIM), np.zeros(TIP_DIM)
    shape, tip = shape_ref.copy(), tip_ref.copy()
    shape[0] += shape_err_px
    tip[0] += tip_err_m
    return {
        "shape": shape,
        "tip": tip,
        "u": np.zeros(N_INPUTS),
        "shape_ref": shape_ref,
        "tip_ref": tip_ref,
        "shape_ref_rate": np.full(SHAPE_DIM, rate),
        "tip_ref_rate": np.zeros(TIP_DIM),
    }


def test_holds_after_arriving_and_releases_when_the_error_grows():
    hold = InPositionHold(HoldConfig())
    assert not hold.update(_obs(20.0, 0.02))  # far away
    assert [hold.update(_obs(0.5, 0.5e-3)) for _ in range(3)] == [False, False, True]  # three settled periods
    assert hold.update(_obs(1.4, 1.1e-3))  # noise inside the release band keeps it
    assert hold.update(_obs(0.5, 0.5e-3))
    assert hold.update(_obs(2.2, 0.5e-3))  # one spike: the window's mean (1.07 px) stays inside
    assert not hold.update(_obs(3.0, 0.5e-3))  # the mean (1.9 px) leaves the release band: the law resumes
    assert not hold.update(_obs(0.5, 0.5e-3))  # and must settle again before holding
    tip = InPositionHold(HoldConfig())
    tip.update(_obs(20.0, 0.02))
    assert [tip.update(_obs(0.5, 0.5e-3)) for _ in range(3)][-1]
    assert not tip.update(_obs(0.5, 3.5e-3))  # the tip's window mean (1.5 mm) leaves its 1.25 mm band


def test_a_task_that_starts_at_its_reference_is_held_from_its_first_period():
    started_there = InPositionHold(HoldConfig())
    assert all(started_there.update(_obs(1.4, 0.2e-3)) for _ in range(10))  # e.g. self-motion's start
    assert not started_there.update(_obs(3.0, 3e-3)) and not started_there.update(_obs(3.0, 3e-3))  # released
    assert not started_there.update(_obs(1.4, 0.2e-3))  # inside the release band, not the hold band: the law acts
    started_off = InPositionHold(HoldConfig())
    assert not started_off.update(_obs(1.6, 0.2e-3))  # outside the release band: it must arrive first
    assert [started_off.update(_obs(0.5, 0.5e-3)) for _ in range(3)] == [False, False, True]


def test_the_tip_dead_band_covers_a_static_tip_reference_only():
    assert tip_in_deadband(_obs(5.0, 0.5e-3), HoldConfig())  # the shape error does not matter
    assert not tip_in_deadband(_obs(0.0, 0.9e-3), HoldConfig())  # outside the 0.75 mm band
    assert not tip_in_deadband(_obs(0.0, 0.5e-3, rate=1.0), HoldConfig())  # a moving reference (tracking)
    assert not tip_in_deadband(_obs(0.0, 0.5e-3), HoldConfig(tip_deadband_m=0.0))  # switched off
    assert not tip_in_deadband({**_obs(0.0, 0.5e-3), "tip": None}, HoldConfig())  # no tip measured
    with pytest.raises(ValueError, match="tip_deadband_m"):
        HoldConfig(tip_deadband_m=2e-3)  # at or above the 1.5 mm bar it would never correct


def test_never_holds_where_the_reference_or_scene_moves():
    moving_ref = InPositionHold(HoldConfig())
    moving_ref.update(_obs(20.0, 0.02, rate=1.0))
    assert not any(moving_ref.update(_obs(0.2, 0.2e-3, rate=1.0)) for _ in range(10))  # tracking
    scene = InPositionHold(HoldConfig())
    scene.update(_obs(20.0, 0.02))
    assert [scene.update(_obs(0.2, 0.2e-3)) for _ in range(3)][-1]
    assert not scene.update(_obs(0.2, 0.2e-3), allowed=False)  # the obstacle moves: released
    off = InPositionHold(HoldConfig(enabled=False))
    off.update(_obs(20.0, 0.02))
    assert not any(off.update(_obs(0.2, 0.2e-3)) for _ in range(5))


def test_reset_starts_a_new_episode_and_a_term_the_law_does_not_control_is_not_checked():
    hold = InPositionHold(HoldConfig())
    assert not hold.update(_obs(20.0, 0.02))
    assert not hold.update(_obs(1.4, 0.2e-3))  # not its first period: it must settle in the hold band
    hold.reset()  # a new episode that starts at its reference (self-motion) is held from its start
    assert all(hold.update(_obs(1.4, 0.2e-3)) for _ in range(5))
    shape_only = InPositionHold(HoldConfig(), use_tip=False)
    shape_only.update(_obs(20.0, 0.02))
    assert [shape_only.update(_obs(0.5, 5e-3)) for _ in range(3)][-1]  # the tip is not the law's


def test_hold_config_refuses_bands_outside_their_release_bands():
    with pytest.raises(ValueError, match="release"):
        HoldConfig(shape_px=2.0, release_shape_px=1.5)
    with pytest.raises(ValueError, match="settle_periods"):
        HoldConfig(settle_periods=0)


def test_the_stall_balance_waits_for_a_stall_then_weighs_the_term_further_out_of_its_bar():
    from continuum_bench.control.hold import StallBalance

    cfg = HoldConfig(stall_periods=3)
    bal = StallBalance(cfg, 500.0)
    tip_out = _obs(0.5, 3.0e-3)  # shape well inside its 2 px bar, tip twice its 1.5 mm bar
    for _ in range(2):
        assert bal.tip_weight(tip_out, allowed=True, holding=False) == 500.0
        bal.note(tip_out, np.full(N_INPUTS, 0.001), law_sent=True, allowed=True)
    bal.note(tip_out, np.full(N_INPUTS, 0.05), law_sent=True, allowed=True)  # the law moved: not stalled
    assert not bal.active
    for _ in range(3):
        bal.note(tip_out, np.full(N_INPUTS, 0.001), law_sent=True, allowed=True)
    assert bal.active
    weights = [bal.tip_weight(tip_out, allowed=True, holding=False) for _ in range(40)]
    assert weights[0] > 500.0 and all(b >= a for a, b in zip(weights, weights[1:]))
    assert weights[-1] == cfg.tip_weight_range[1]  # bounded
    shape_out = _obs(4.0, 0.2e-3)
    assert bal.tip_weight(shape_out, allowed=True, holding=False) < weights[-1]  # and back toward the shape
    assert bal.tip_weight(shape_out, allowed=True, holding=True) == 500.0  # holding: the config's weight again
    planner = StallBalance(cfg, 500.0)
    for _ in range(5):
        planner.note(tip_out, np.zeros(N_INPUTS), law_sent=False, allowed=True)  # the planner held, not the law
    assert not planner.active


def test_the_balance_measures_against_the_benchmarks_bars():
    from continuum_bench.harness.metrics import BARS

    c = HoldConfig()
    assert (c.bar_shape_px, c.bar_tip_m) == (BARS["regulation"]["final_shape_px"], BARS["regulation"]["final_tip_m"])
    assert BARS["obstacle"] == BARS["regulation"]  # the hold and the balance serve both
