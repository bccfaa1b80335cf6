"""Task instances hand the controller the reference at the current time; self-motion has no shape goal."""

import numpy as np

from continuum_bench.envs.tasks import TaskInstance


def _instance(**kw):
    n = 5
    ref = np.arange(n, dtype=float)[:, None]
    return TaskInstance(
        task="tracking",
        name="t",
        n_steps=n,
        shape_ref=np.repeat(ref, 24, 1),
        shape_ref_rate=np.ones((n, 24)),
        tip_ref=np.repeat(ref, 3, 1),
        tip_ref_rate=np.ones((n, 3)),
        backbone_ref=np.zeros((4, 3)),
        initial_u=None,
        **kw,
    )


def test_controller_gets_the_reference_for_the_instant_of_its_observation():
    inst = _instance()
    # step k observes the state at the end of period k-1, so it is compared with *_ref[k-1]
    assert inst.observation_at(0)["shape_ref"][0] == 0.0
    assert inst.observation_at(1)["shape_ref"][0] == 0.0
    assert inst.observation_at(3)["shape_ref"][0] == 2.0
    assert inst.observation_at(3)["tip_ref"][0] == 2.0


def test_without_a_shape_objective_only_the_tip_reference_is_given():
    obs = _instance(shape_objective=False).observation_at(2)
    assert "shape_ref" not in obs and "shape_ref_rate" not in obs
    assert obs["tip_ref"][0] == 1.0
