"""DVIK's training data: frames with their commands, (current, goal) pairs, augmentation.

Training pairs, from the exploration data of `continuum-bench collect` (the self-models' data).
A "frame" is a view-1 image with the command that was being held when it was taken: the t+ frame of
every sample with that sample's command u, plus the straight pose at every episode start with u = 0.
This is what the controller sees at run time (`obs["u"]` is the command held over the period that
ended at the current frame). A pair is (current frame j: image and command; goal frame k: image)
with target u_k, the known command of the goal frame:
- the current frame is drawn uniformly from all training frames, moving and settled (at run time
  the current frame is often moving);
- the goal frame is, with probability `same_pair_fraction`, the current frame itself ("already
  there" means "hold the command", the fixed point of the closed loop); with probability
  `near_goal_fraction` (default 0: off), one of the `near_goal_k` frames nearest to the current one
  in command space (max-norm); otherwise, with probability `settled_goal_fraction`, a settled frame
  (its command held for at least `settle_periods` periods, so the image is the static pose of u_k,
  like the static reference images of the tasks); else any frame. Moving goal frames lag their
  command by a fraction of a period; settled frames are few (about a fifth of a waypoint walk), so
  moving ones are kept and the settled ones over-weighted.
Pairs are drawn afresh every epoch (`pairs_per_epoch` of them). Validation: the last
`val_fraction` of every episode is held out (as for the self-models); the reported error is the
command MSE on fixed held-out pairs whose goal is a settled held-out frame, next to the MSE of
"hold the current command" for scale.

Augmentation (training only): translation by up to `shift_px` pixels, the same shift for the current
and the goal image of a pair (a camera that moves moves both; a shift of one image against the other
would mean a different pose, i.e. a wrong label); occlusion by a random rectangle of random gray
level on the current image only (disturbances such as the obstacle appear in the live view; the goal
images are references recorded in a clean scene); Gaussian pixel noise drawn independently for
each image (every frame has its own sensor noise).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

from continuum_bench.contracts import N_INPUTS
from continuum_bench.selfmodel.dataset import Dataset, split_indices

if TYPE_CHECKING:
    from continuum_bench.baselines.dvik import DvikConfig


class DvikError(ValueError):
    """Training data DVIK cannot use (no images, nothing to draw pairs from). Checkpoint errors are
    `continuum_bench.checkpoint.CheckpointError`."""


@dataclass(frozen=True)
class Frames:
    """View-1 frames with the command held when each was taken."""

    images: np.ndarray  # (M, 128, 128) uint8 (small_gray)
    u: np.ndarray  # (M, 6) float32
    settled: np.ndarray  # (M,) bool
    val: np.ndarray  # (M,) bool, held out


def frames_from_dataset(ds: Dataset, config: DvikConfig | None = None) -> Frames:
    """The frames of an exploration dataset (see the module docstring).

    Raises:
        DvikError: the dataset has no view-1 images.
    """
    from continuum_bench.baselines.dvik import DvikConfig

    config = config if config is not None else DvikConfig()
    if not getattr(ds, "has_images", False):
        raise DvikError(
            "this dataset has no view-1 images; collect one in image mode (`continuum-bench collect --obs-mode image`)"
        )
    ep = np.asarray(ds.episode)
    u = np.asarray(ds.u, dtype=np.float32)
    n = len(u)
    # held[i]: the command u[i] has been held for `settle_periods` periods ending at frame t+ of i
    held = np.ones(n, bool)
    for lag in range(1, config.settle_periods):
        same = np.zeros(n, bool)
        same[lag:] = (ep[lag:] == ep[:-lag]) & (np.abs(u[lag:] - u[:-lag]).max(1) <= 1e-7)
        held &= same
    _, val_idx = split_indices(ep, config.val_fraction)
    is_val = np.zeros(n, bool)
    is_val[val_idx] = True
    starts = np.flatnonzero(np.r_[True, ep[1:] != ep[:-1]])  # reset pose: straight, settled, u = 0
    images = np.concatenate([ds.view1_t1, ds.view1_t0[starts]])
    return Frames(
        images=images,
        u=np.concatenate([u, np.zeros((len(starts), N_INPUTS), np.float32)]),
        settled=np.concatenate([held, np.ones(len(starts), bool)]),
        val=np.concatenate([is_val, np.zeros(len(starts), bool)]),
    )


def draw_pairs(
    frames: Frames,
    pool: np.ndarray,
    n: int,
    rng: np.random.Generator,
    config: DvikConfig,
    settled_only_goals: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """n (current, goal) frame index pairs from the frame indices in `pool`."""
    if len(pool) == 0:
        raise DvikError("no frames to draw training pairs from")
    settled = pool[frames.settled[pool]]
    pos = rng.integers(0, len(pool), n)
    cur = pool[pos]
    if settled_only_goals:
        return cur, rng.choice(settled if len(settled) else pool, n)
    goal = rng.choice(pool, n)
    r = rng.random(n)
    p_same, p_near = config.same_pair_fraction, config.near_goal_fraction
    same = r < p_same
    goal[same] = cur[same]
    near = (~same) & (r < p_same + p_near)
    if near.any():
        k = min(config.near_goal_k, len(pool) - 1) if len(pool) > 1 else 1
        d = np.abs(frames.u[pool][:, None, :] - frames.u[pool][None, :, :]).max(-1)  # (P, P) command distance
        np.fill_diagonal(d, np.inf)  # another frame, not the current one itself
        nearest = np.argsort(d, axis=1, kind="stable")[:, :k] if len(pool) > 1 else np.zeros((1, 1), int)
        goal[near] = pool[nearest[pos[near], rng.integers(0, nearest.shape[1], int(near.sum()))]]
    rest = (~same) & (~near)
    if len(settled):
        use_settled = rest & (rng.random(n) < config.settled_goal_fraction)
        goal[use_settled] = rng.choice(settled, int(use_settled.sum()))
    return cur, goal


def augment(
    cur: np.ndarray, goal: np.ndarray, rng: np.random.Generator, config: DvikConfig, gen: torch.Generator
) -> torch.Tensor:
    """(B, H, W) inputs in [0, 1] -> (B, 2, H, W) augmented (see module docstring).

    Shifts and occlusions come from `rng`, the pixel noise from `gen` (torch draws normals faster).
    """
    b, h, w = cur.shape
    s = config.shift_px
    x = np.stack([cur, goal], axis=1)
    if s > 0:
        padded = np.pad(x, ((0, 0), (0, 0), (s, s), (s, s)))  # background is 0 after inversion
        dy, dx = rng.integers(0, 2 * s + 1, (2, b))
        x = np.stack([padded[i, :, dy[i] : dy[i] + h, dx[i] : dx[i] + w] for i in range(b)])
    else:
        x = x.copy()
    occ = np.flatnonzero(rng.random(b) < config.occlusion_prob)
    for i in occ:
        oh, ow = rng.integers(4, config.occlusion_max_px + 1, 2)
        y0, x0 = rng.integers(0, h - oh + 1), rng.integers(0, w - ow + 1)
        x[i, 0, y0 : y0 + oh, x0 : x0 + ow] = rng.uniform(0.0, 1.0)
    x = torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))
    if config.noise_std_max > 0:
        std = torch.from_numpy(rng.uniform(0.0, config.noise_std_max, (b, 2, 1, 1)).astype(np.float32))
        x += std * torch.randn(x.shape, generator=gen)
    return x.clamp_(0.0, 1.0)
