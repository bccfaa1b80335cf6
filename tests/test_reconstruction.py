"""Two-view reconstruction (envs/reconstruction.py) and `continuum-bench validate shape`."""

import json

import numpy as np
import pytest

from continuum_bench.envs.env import TendonRobotEnv
from continuum_bench.envs.reconstruction import (
    TwoViewGeometry,
    backbone_errors_m,
    reconstruct,
    triangulate,
)


@pytest.fixture(scope="module")
def env():
    e = TendonRobotEnv(obs_mode="projected")
    yield e
    e.close()


@pytest.fixture(scope="module")
def geometry(env):
    cams, base = env.backend.camera_matrices(), env.backend.base_pixels()
    return TwoViewGeometry(np.stack([cams[v] for v in env.views]), np.stack([base[v] for v in env.views]))


def _project(p, x):
    h = np.concatenate([x, np.ones((len(x), 1))], 1) @ p.T
    return h[:, :2] / h[:, 2:]


def test_epipolar_constraint_and_triangulation_are_exact_on_projected_points(geometry):
    rng = np.random.default_rng(0)
    x = rng.uniform([-0.1, -0.1, 0.2], [0.1, 0.1, 0.45], (50, 3))
    x1, x2 = (_project(p, x) for p in geometry.cameras)
    residual = np.einsum("ni,ij,nj->n", np.c_[x2, np.ones(50)], geometry.fundamental, np.c_[x1, np.ones(50)])
    assert np.abs(residual).max() < 1e-6 * np.abs(geometry.fundamental).max() * 256**2
    np.testing.assert_allclose(triangulate(x1, x2, geometry.cameras), x, atol=1e-9)


@pytest.mark.parametrize(
    "u", [np.zeros(6), np.array([0.8, 0, -0.6, 0, 0.7, 0]), np.array([0.5, -0.7, 0.3, 0.6, -0.4, 0.2])]
)
def test_known_poses_are_reconstructed_within_two_millimetres(env, geometry, u):
    obs, info = env.reset(seed=0, options={"initial_u": u, "settle_steps": 40})
    rec = reconstruct(obs["shape"], geometry)
    cover, excursion = backbone_errors_m(rec.points_m, info["ground_truth"]["backbone_m"])
    assert cover.mean() < 2e-3 and excursion.max() < 5e-3
    np.testing.assert_allclose(rec.points_m[0], info["ground_truth"]["backbone_m"][0], atol=1e-3)  # the base


def test_bad_inputs_are_refused(geometry):
    with pytest.raises(ValueError, match="24 finite numbers"):
        reconstruct(np.full(24, np.nan), geometry)
    with pytest.raises(ValueError, match=r"cameras \(2, 3, 4\)"):
        TwoViewGeometry(np.zeros((2, 3, 3)), np.zeros((2, 2)))


def test_validate_shape_cli_writes_table_json_and_figure(tmp_path, capsys):
    from continuum_bench.harness.cli import main

    out = tmp_path / "v"
    assert main(["validate", "shape", "--poses", "8", "--obs-mode", "projected", "--out", str(out), "--strict"]) == 0
    text = capsys.readouterr().out
    assert "planar_ac" in text and "s_shape" in text and "bars mean <= 2.0 mm" in text
    res = json.loads((out / "results.json").read_text())
    assert len(res["poses"]) == 8 and res["summary"]["mean_mm"] < 2.0
    assert (out / "shape_reconstruction.png").stat().st_size > 10_000


def test_env_exposes_the_two_view_3d_backbone_in_the_encoder_info():
    env = TendonRobotEnv(obs_mode="projected", reconstruct_3d=True)
    try:
        _, info = env.reset(seed=0, options={"initial_u": [0.6, -0.4, 0.3, 0.5, -0.7, 0.2], "settle_steps": 30})
        rec = info["encoder"]["backbone_3d"]
        assert rec["points_m"].shape == (61, 3) and rec["sin_angle"].shape == (61,)
        cover, _ = backbone_errors_m(rec["points_m"], info["ground_truth"]["backbone_m"])
        assert cover.mean() < 2e-3  # the reconstruction bar, on one bent pose
        _, _, _, _, info = env.step(np.zeros(6))
        assert "backbone_3d" in info["encoder"]
    finally:
        env.close()
    plain = TendonRobotEnv(obs_mode="projected")
    try:
        assert "backbone_3d" not in plain.reset(seed=0)[1]["encoder"]
    finally:
        plain.close()
