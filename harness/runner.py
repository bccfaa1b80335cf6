"""Run one task episode: the closed loop between a TendonRobotEnv and a `Controller`.

Every control period k the runner builds the controller's input (`contracts.ControllerInput`):
the env observation (`shape`, `tip` — None without a tip tracker —, `u`), the task's references
at the current time (`TaskInstance.observation_at(k)`), the obstacle's image centre per view as
the encoder found it (`obstacle_px` (2, 2) px, NaN where not seen) and, for a controller with
`needs_images`, the camera images and the reference pose's images. It then steps the env with
the controller's action and records observations, simulator truth (when there is one) and the
controller's obstacle mode (`last_terms["avoid"]`) and, for node_mpc, its hold, probe and
chatter-guard periods (`last_terms["hold"]`, `last_terms["probe"]`, `last_terms["guard"]`) and the
3D clearance margins its planner kept (`last_terms["margins"]` where `last_terms["clearance_space"]`
is "epipolar" or "3d"), and the wall time of every `predict` call, into an `EpisodeRecord`, with
snapshots of both views at fixed fractions of the episode and, with an obstacle, at the instant of minimum 3D clearance
(with the controller's planned horizon, `last_terms["plan_shape_px"]`, where it planned; where no
chosen instant had one, the first instant that did is added).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from continuum_bench.contracts import Controller, ControllerInput
from continuum_bench.envs import bezier
from continuum_bench.envs.backend import SimBackend
from continuum_bench.envs.obstacle_tasks import image_distances
from continuum_bench.envs.tasks import TaskInstance
from continuum_bench.harness.records import EpisodeRecord, Snapshot
from continuum_bench.harness.video import VideoWriter

SNAPSHOT_FRACTIONS = (0.0, 0.1, 0.3, 1.0)


def _margin_m(terms: dict) -> tuple[float, float]:
    """(soft, hard) m: the 3D clearance margins a planning controller kept this period (its
    `last_terms`), NaN where it measured no 3D clearance."""
    if terms.get("mpc") and terms.get("clearance_space") in ("epipolar", "3d") and "margins" in terms:
        soft, hard = terms["margins"]
        return 1e-3 * float(soft), 1e-3 * float(hard)
    return np.nan, np.nan


def _obstacle_px(info: dict, views) -> np.ndarray:
    out = np.full((len(views), 2), np.nan)
    for i, v in enumerate(views):
        p = info.get("encoder", {}).get(v, {}).get("obstacle_px")
        if p is not None:
            out[i] = p
    return out


def _obstacle_radius_px(info: dict, views) -> np.ndarray:
    out = np.full(len(views), np.nan)
    for i, v in enumerate(views):
        r = info.get("encoder", {}).get(v, {}).get("obstacle_radius_px")
        if r is not None:
            out[i] = r
    return out


def _shape_held(info: dict, views) -> np.ndarray:
    return np.array([bool(info.get("encoder", {}).get(v, {}).get("held", False)) for v in views])


def _planned_cps(plan_shape_px: np.ndarray, base_px: dict, views) -> np.ndarray:
    """(H, 24) predicted shapes -> (H, 2, 7, 2) control points with the base."""
    pts = bezier.split_shape_vector(plan_shape_px)  # (H, 2, 6, 2)
    return np.stack(
        [np.stack([bezier.with_base(pts[h, i], base_px[v]) for i, v in enumerate(views)]) for h in range(len(pts))]
    )


def _reference_cps(shape_ref: np.ndarray, base_px: dict, views) -> dict:
    pts = bezier.split_shape_vector(shape_ref)
    return {v: bezier.with_base(pts[i], base_px[v]) for i, v in enumerate(views)}


def controller_observation(
    obs: dict, info: dict, inst: TaskInstance, k: int, env, needs_images: bool
) -> ControllerInput:
    """The ControllerInput before control period k (see the module docstring)."""
    out: ControllerInput = {
        "shape": obs["shape"],
        "tip": obs["tip"] if info.get("tip_available", True) else None,
        "u": obs["u"],
    }
    out.update(inst.observation_at(k))
    out["obstacle_px"] = _obstacle_px(info, env.views)
    out["obstacle_radius_px"] = _obstacle_radius_px(info, env.views)
    out["shape_held"] = _shape_held(info, env.views)
    backend = getattr(env, "backend", None)  # a stand-in env may have none
    if isinstance(backend, SimBackend):  # calibrated cameras: the simulator's
        cameras = backend.camera_matrices()
        out["camera_matrices"] = np.stack([cameras[v] for v in env.views])
    if needs_images:
        imgs = env.last_images()
        if imgs is None:
            raise RuntimeError("this controller needs camera images; run the env with obs_mode='image'")
        out["images"] = np.stack([imgs[v] for v in env.views])
        out["goal_images"] = None if inst.goal_images is None else np.stack([inst.goal_images[v] for v in env.views])
    return out


def unsupported_reason(controller: Controller, inst: TaskInstance) -> str | None:
    """Why this controller cannot run this task instance (None: it can)."""
    if controller.needs_images and inst.goal_images is None:
        return "needs a static goal image; the task's reference moves (tracking)"
    if controller.needs_shape_reference and not inst.shape_objective:
        return "needs a shape goal; the task gives the tip reference only (self-motion)"
    return None


def run_episode(
    env,
    controller: Controller,
    inst: TaskInstance,
    seed: int,
    controller_name: str = "",
    video_path: Path | None = None,
    progress: bool = True,
) -> EpisodeRecord:
    """Reset the env for the task (`inst.reset_options()`), run the closed loop for inst.n_steps, return the record."""
    options = inst.reset_options()
    if not isinstance(controller, Controller):
        raise TypeError(
            f"{type(controller).__name__} is not a Controller: it needs name, needs_images, needs_shape_reference, "
            "last_terms, checkpoint, reset() and predict(obs, state=None, episode_start=None, deterministic=True) "
            "(continuum_bench.contracts; subclass BaseController for the defaults)"
        )
    obs, info = env.reset(seed=seed, options=options)
    controller.reset()
    needs_images = controller.needs_images
    base_px = env.backend.base_pixels()
    views = env.views
    dt = env.backend.control_dt_s
    n = inst.n_steps
    snap_steps = sorted({min(n - 1, int(round(f * (n - 1)))) for f in SNAPSHOT_FRACTIONS})
    closest_m, closest = np.inf, None  # the snapshot at the minimum 3D clearance so far (obstacle tasks)
    planned = None  # the snapshot at the first period with a planned horizon (a planning controller)
    rows: dict[str, list] = {
        k: []
        for k in (
            "shape",
            "tip",
            "tip_true",
            "u",
            "backbone",
            "contact",
            "clearance",
            "image_dist",
            "avoid",
            "hold",
            "probe",
            "guard",
            "margin",
            "predict_s",
        )
    }
    snapshots = []
    video = None
    if video_path is not None and env.render_mode == "rgb_array":
        frame = env.render()
        video = VideoWriter(video_path, 1.0 / dt, (frame.shape[1], frame.shape[0]))
    has_gt = True
    t0 = time.perf_counter()
    try:
        for k in tqdm(
            range(n),
            desc=f"{controller_name or 'controller'} {inst.name}",
            unit="step",
            disable=not progress,
            leave=False,
        ):
            if inst.obstacle_path_m is not None and k > 0:
                env.set_obstacle(inst.obstacle_path_m[k])
            cobs = controller_observation(obs, info, inst, k, env, needs_images)
            t_predict = time.perf_counter()
            action, _ = controller.predict(cobs, deterministic=True)
            rows["predict_s"].append(time.perf_counter() - t_predict)
            obs, _, _, _, info = env.step(action)
            gt = info.get("ground_truth")
            rows["shape"].append(obs["shape"])
            rows["tip"].append(obs["tip"])
            rows["u"].append(obs["u"])
            if gt is None:  # a real robot: score what the sensors see; 3D truth and contact are unknown
                has_gt = False
                rows["tip_true"].append(obs["tip"] if info.get("tip_available", True) else np.full(3, np.nan))
                rows["backbone"].append(np.full((1, 3), np.nan))
                rows["contact"].append(False)
                rows["clearance"].append(np.nan)
                rows["image_dist"].append([np.nan] * len(views))
            else:
                rows["tip_true"].append(gt["tip_m"])
                rows["backbone"].append(gt["backbone_m"])
                rows["contact"].append(bool(gt["contact"]))
                obst = gt.get("obstacle_m")
                rows["clearance"].append(np.nan if obst is None else gt["min_clearance_m"])
                rows["image_dist"].append(
                    [np.nan] * len(views)
                    if obst is None
                    else image_distances(gt["backbone_m"], np.asarray(obst), gt["camera_matrix"], views)
                )
            rows["avoid"].append(bool(controller.last_terms.get("avoid", False)))
            rows["hold"].append(bool(controller.last_terms.get("hold", False)))
            rows["probe"].append(bool(controller.last_terms.get("probe", False)))
            rows["guard"].append(bool(controller.last_terms.get("guard", False)))
            rows["margin"].append(_margin_m(controller.last_terms))
            clearance = rows["clearance"][-1]
            closer = bool(np.isfinite(clearance) and clearance < closest_m)
            first_plan = planned is None and controller.last_terms.get("plan_shape_px") is not None
            snap = (k in snap_steps or closer or first_plan) and env.last_images() is not None
            ref_cp = _reference_cps(inst.shape_ref[k], base_px, views) if snap or video is not None else None
            if snap:
                cps = env.control_points()
                imgs = env.last_images()
                plan = controller.last_terms.get("plan_shape_px")  # (H, 24) of a planning controller
                shot = Snapshot(
                    t_s=(k + 1) * dt,
                    images=np.stack([imgs[v] for v in views]),
                    control_points=np.stack([cps[v] for v in views]),
                    reference_points=np.stack([ref_cp[v] for v in views]),
                    obstacle_px=_obstacle_px(info, views),
                    planned_points=None if plan is None else _planned_cps(np.asarray(plan), base_px, views),
                )
                if k in snap_steps:
                    snapshots.append(shot)
                if closer:
                    closest_m, closest = clearance, shot
                if first_plan:
                    planned = shot
            if video is not None:
                env.set_reference_curves(ref_cp)
                video.write(env.render())
    finally:
        if video is not None:
            video.close()
    if closest is not None and all(abs(sn.t_s - closest.t_s) > 1e-9 for sn in snapshots):
        snapshots = sorted([*snapshots, closest], key=lambda sn: sn.t_s)  # the instant of minimum clearance
    if planned is not None and all(sn.planned_points is None for sn in snapshots):
        # no chosen instant planned (e.g. the command held there): one instant that did, for the figures
        snapshots = sorted([*snapshots, planned], key=lambda sn: sn.t_s)
    return EpisodeRecord(
        task=inst.task,
        name=inst.name,
        controller=controller_name,
        seed=seed,
        dt_s=dt,
        t_s=(np.arange(n) + 1) * dt,
        shape=np.asarray(rows["shape"], np.float64),
        shape_ref=np.asarray(inst.shape_ref[:n], np.float64),
        tip=np.asarray(rows["tip"], np.float64),
        tip_true=np.asarray(rows["tip_true"], np.float64),
        tip_ref=np.asarray(inst.tip_ref[:n], np.float64),
        u=np.asarray(rows["u"], np.float64),
        backbone=np.asarray(rows["backbone"], np.float64),
        backbone_ref=np.full((1, 3), np.nan)
        if inst.backbone_ref is None or not has_gt
        else np.asarray(inst.backbone_ref, np.float64),
        contact=np.asarray(rows["contact"], bool),
        min_clearance_m=np.asarray(rows["clearance"], np.float64),
        image_dist_px=np.asarray(rows["image_dist"], np.float64),
        avoid_active=np.asarray(rows["avoid"], bool),
        hold_active=np.asarray(rows["hold"], bool),
        probe_active=np.asarray(rows["probe"], bool),
        guard_active=np.asarray(rows["guard"], bool),
        margin_m=np.asarray(rows["margin"], np.float64),
        predict_s=np.asarray(rows["predict_s"], np.float64),
        wall_s=time.perf_counter() - t0,
        snapshots=snapshots,
        has_ground_truth=has_gt,
    )
