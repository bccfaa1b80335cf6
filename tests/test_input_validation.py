"""Bad input to the env and the simulator config gets a clear error and leaves the env usable."""

import numpy as np
import pytest

from continuum_bench.envs.env import TendonRobotEnv
from continuum_bench.envs.mujoco_backend import SimConfig


@pytest.fixture(scope="module")
def env():
    e = TendonRobotEnv(obs_mode="projected")
    yield e
    e.close()


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("tip_noise_std_m", -1.0, "tip_noise_std_m must be a finite number >= 0"),
        ("image_noise_std", float("nan"), "image_noise_std must be a finite number >= 0"),
        ("control_dt_s", float("nan"), "control_dt_s must be a finite number of seconds > 0"),
        ("control_dt_s", -0.05, "control_dt_s must be a finite number of seconds > 0"),
        ("cable_friction", "yes", "cable_friction must be True or False"),
    ],
)
def test_sim_config_refuses_bad_values(field, value, message):
    with pytest.raises(ValueError, match=message):
        SimConfig(**{field: value})


@pytest.mark.parametrize(
    "action",
    [["a"] * 6, [True] * 6, np.full(6, 1 + 1j), np.array([object()] * 6, dtype=object)],
    ids=["strings", "bools", "complex", "objects"],
)
def test_actions_that_are_not_real_numbers_are_refused_and_the_env_stays_usable(env, action):
    env.reset(seed=0)
    with pytest.raises(ValueError, match="real numbers"):
        env.step(action)
    obs, *_ = env.step(np.zeros(6))  # still usable
    assert np.isfinite(obs["shape"]).all()


def test_reset_options_are_checked(env):
    with pytest.raises(ValueError, match="settle_steps needs initial_u"):
        env.reset(seed=0, options={"settle_steps": 5})
    for bad in (-1, 2.5, True):
        with pytest.raises(ValueError, match="settle_steps must be an integer >= 0"):
            env.reset(seed=0, options={"initial_u": np.zeros(6), "settle_steps": bad})
    _, info = env.reset(seed=0)
    inside = info["ground_truth"]["backbone_m"][10]
    with pytest.raises(ValueError, match="overlaps the robot at reset"):
        env.reset(seed=0, options={"obstacle_m": inside})
    _, info = env.reset(seed=0)  # the refused obstacle is gone
    assert info["ground_truth"]["obstacle_m"] is None


def test_images_in_the_observation_need_image_mode():
    with pytest.raises(ValueError, match="include_images=True needs obs_mode='image'"):
        TendonRobotEnv(obs_mode="projected", include_images=True)


# -- datasets --------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def dataset_file(tmp_path_factory):
    from continuum_bench.selfmodel import dataset

    ds = dataset.collect(dataset.CollectConfig(n_samples=12, seed=1, obs_mode="projected"), progress=False)
    return dataset.save(ds, tmp_path_factory.mktemp("data") / "d.npz")


def _altered(path, tmp_path, **changes):
    """A copy of the dataset at `path` with arrays (or meta_json, as text) replaced."""
    z = dict(np.load(path))
    for k, v in changes.items():
        z[k] = np.array(v) if k == "meta_json" else v(z[k])
    out = tmp_path / "altered.npz"
    np.savez(out, **z)
    return out


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"u": lambda u: u + 1.5}, r"\|u\| reaches .*beyond 1 .*unit or scaling error"),
        ({"shape_t0": lambda s: s * 1e6}, r"\|shape_t0\| reaches .* px"),
        ({"tip_t1": lambda t: t * 1e3}, r"\|tip_t1\| reaches .* m"),
        ({k: (lambda a: a[:3]) for k in ("shape_t0", "shape_t1", "tip_t0", "tip_t1", "u", "episode")}, "3 samples"),
        ({"meta_json": "[1, 2]"}, "not an object"),
        ({"meta_json": "{not json"}, "not valid JSON"),
    ],
    ids=["u-range", "shape-scale", "tip-scale", "too-few", "meta-list", "meta-garbage"],
)
def test_implausible_or_malformed_datasets_are_refused(dataset_file, tmp_path, changes, message):
    from continuum_bench.selfmodel import dataset

    with pytest.raises(dataset.DatasetError, match=message):
        dataset.load(_altered(dataset_file, tmp_path, **changes))


@pytest.mark.parametrize("dt", [-0.05, 0, "fast", None, float("inf")])
def test_dataset_control_period_must_be_positive(dataset_file, tmp_path, dt):
    import json

    from continuum_bench.selfmodel import dataset

    meta = json.loads(str(np.load(dataset_file)["meta_json"]))
    meta["control_dt_s"] = dt
    with pytest.raises(dataset.DatasetError, match="control_dt_s must be a positive number"):
        dataset.load(_altered(dataset_file, tmp_path, meta_json=json.dumps(meta)))


def test_a_file_that_is_not_an_npz_is_named_as_such(tmp_path):
    from continuum_bench.selfmodel import dataset

    (tmp_path / "notes.npz").write_text("x\n")
    with pytest.raises(dataset.DatasetError, match="not an .npz file"):
        dataset.load(tmp_path / "notes.npz")
