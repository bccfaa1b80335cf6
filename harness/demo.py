"""A short demo episode on the simulated robot: both views with the fitted curves, to MP4 and PNG."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from continuum_bench.envs.env import TendonRobotEnv
from continuum_bench.harness.video import VideoWriter


def demo_command(t_s: float) -> np.ndarray:
    """A smooth command path that sweeps all six inputs (segments out of phase)."""
    w = 2 * np.pi / 6.0
    phases = np.array([0.0, 0.5, 1.0, 1.5, 2.0, 2.5])
    return 0.8 * np.sin(w * t_s + phases) * np.minimum(1.0, t_s / 1.0)


def run_demo(out_dir: Path, duration_s: float = 6.0, seed: int = 0, obstacle: bool = True, scale: int = 2) -> dict:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    env = TendonRobotEnv(obs_mode="image", render_mode="rgb_array")
    options = {"obstacle_m": np.array([0.12, -0.06, 0.24])} if obstacle else {}
    obs, info = env.reset(seed=seed, options=options)
    n_steps = int(round(duration_s / env.backend.control_dt_s))
    fps = 1.0 / env.backend.control_dt_s
    frame = env.render()
    h, w = frame.shape[:2]
    held = 0
    contacts = 0
    stills = []
    with VideoWriter(out_dir / "demo.mp4", fps, (w * scale, h * scale)) as video:
        for k in tqdm(range(n_steps), desc="demo episode", unit="step"):
            obs, _, _, _, info = env.step(demo_command(k * env.backend.control_dt_s))
            held += sum(bool(info["encoder"][view]["held"]) for view in env.views)
            contacts += bool(info["ground_truth"]["contact"])
            frame = env.render()
            big = cv2.resize(frame, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
            video.write(big)
            if k in (n_steps // 4, n_steps // 2, n_steps - 1):
                stills.append(big)
    png = out_dir / "demo.png"
    cv2.imwrite(str(png), cv2.cvtColor(np.concatenate(stills, axis=0), cv2.COLOR_RGB2BGR))
    summary = {
        "video": str(out_dir / "demo.mp4"),
        "png": str(png),
        "steps": n_steps,
        "control_dt_s": env.backend.control_dt_s,
        "held_encodings": held,
        "steps_in_contact": contacts,
        "final_tip_m": obs["tip"].tolist(),
        "final_shape_px": obs["shape"].tolist(),
    }
    (out_dir / "demo.json").write_text(json.dumps(summary, indent=2))
    env.close()
    return summary
