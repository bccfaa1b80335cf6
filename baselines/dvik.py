"""DVIK: deep visual inverse kinematics, after Almanzor et al., IEEE T-RO 2023 ("Static Shape Control
of Soft Continuum Robots Using Deep Visual Inverse Kinematic Models"), the paper's comparison baseline.

One CNN maps (current view-1 image, current actuation, goal view-1 image) to the absolute actuation
that reaches the goal, u_net ∈ [-1, 1]^6. It sees view 1 only, so it controls the planar shape seen
by that camera and knows nothing of view 2 or of obstacles.

Network. Input: 8 channels of 128×128: the current grayscale frame, the goal grayscale frame (both
made by `selfmodel.dataset.small_gray`, the function that made the training frames, then inverted,
x = (255 - gray) / 255, so the dark robot is bright on a zero background and max-pooling keeps the
thin body) and the 6 actuations tiled as constant channels. Then `len(channels)` blocks of a 2×2
convolution (no padding), ReLU and 2×2 max-pooling, and one fully connected layer to 6 outputs with
tanh. The first convolution is computed as the convolution of the two image channels plus, for the
six constant channels, the kernel sums times u as a per-channel bias: for a valid (unpadded)
convolution that is exactly the convolution of the tiled input (a test holds the two together).
MSE loss on the command; Adam at `lr`, cosine decay to `lr` × `lr_final_fraction` over `epochs`.
Where this differs from the public code of Almanzor et al.: docs/decisions.md §16.

Training pairs and augmentation: baselines/dvik_data.py.

Closed loop (`DvikController`): each control period u ← clip(u + β (u_net - u), -1, 1), β = `beta`,
starting from the held command obs["u"] of the first step. It needs the camera images and a static
goal image (`needs_images`); without a goal image `predict` raises ValueError, so tracking tasks
are skipped.

Checkpoint (`continuum_bench.checkpoint`): torch.save of {"meta_json", "state_dict"} (loadable with
weights_only=True) and a .json sidecar; the meta carries the schema version, the weights' sha256,
the config, the dataset's meta, the training report and library versions.
"""

from __future__ import annotations

import platform
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn import functional

from continuum_bench.baselines.dvik_data import DvikError, Frames, augment, draw_pairs, frames_from_dataset
from continuum_bench.checkpoint import CheckpointError, config_from_dict, load_torch, save_torch
from continuum_bench.contracts import N_INPUTS, VIEWS, ControllerInput
from continuum_bench.selfmodel.dataset import IMAGE_PX, Dataset, small_gray

CHECKPOINT_SCHEMA = "continuum_bench.dvik"
CHECKPOINT_VERSION = 2  # 2: sha256 in the metadata
VIEW_INDEX = VIEWS.index("view1")  # DVIK sees view 1 only
NO_GOAL_MESSAGE = "DVIK needs a static goal image; it cannot do tracking"


@dataclass(frozen=True, kw_only=True)
class DvikConfig:
    # network
    image_px: int = IMAGE_PX
    channels: tuple[int, ...] = (8, 16, 32, 32)  # one 2×2 conv + ReLU + 2×2 max-pool per entry
    # training
    epochs: int = 16  # held-out MSE levels off after ~8 on the default 1000 samples
    pairs_per_epoch: int = 2048
    batch_size: int = 32
    lr: float = 2e-3
    lr_final_fraction: float = 0.05  # cosine decay to lr * this
    weight_decay: float = 0.0
    val_fraction: float = 0.15  # last part of every episode held out
    val_pairs: int = 512
    # training pairs (see module docstring)
    settle_periods: int = 2
    settled_goal_fraction: float = 0.5
    same_pair_fraction: float = 0.1
    near_goal_fraction: float = 0.0  # goals among the current frame's nearest frames in command space
    near_goal_k: int = 16
    # augmentation
    shift_px: int = 4
    occlusion_prob: float = 0.3
    occlusion_max_px: int = 24
    noise_std_max: float = 0.03  # in units of the [0, 1] input
    # closed loop
    beta: float = 0.3  # low-pass gain: u <- u + beta (u_net - u)
    seed: int = 0

    def __post_init__(self):
        if self.image_px != IMAGE_PX:
            raise ValueError(f"image_px must be {IMAGE_PX} (the size of the dataset frames), got {self.image_px}")
        if not self.channels or min(self.channels) < 1:
            raise ValueError(f"channels must be a non-empty tuple of positive ints, got {self.channels}")
        if _feature_px(self.image_px, len(self.channels)) < 1:
            raise ValueError(f"{len(self.channels)} conv/pool blocks leave nothing of a {self.image_px}px image")
        if not 0.0 < self.beta <= 1.0:
            raise ValueError(f"beta must be in (0, 1], got {self.beta}")
        for name in (
            "settled_goal_fraction",
            "same_pair_fraction",
            "near_goal_fraction",
            "occlusion_prob",
            "val_fraction",
        ):
            v = getattr(self, name)
            if not 0.0 <= v < 1.0 or (name == "val_fraction" and v == 0.0):
                raise ValueError(f"{name} must be in [0, 1) (val_fraction > 0), got {v}")
        if self.same_pair_fraction + self.near_goal_fraction >= 1.0:
            raise ValueError("same_pair_fraction + near_goal_fraction must be below 1")
        if min(self.epochs, self.pairs_per_epoch, self.batch_size, self.val_pairs, self.near_goal_k) < 1:
            raise ValueError("epochs, pairs_per_epoch, batch_size, val_pairs and near_goal_k must be positive")


def _feature_px(px: int, n_blocks: int) -> int:
    for _ in range(n_blocks):
        px = (px - 1) // 2  # 2×2 valid conv, then 2×2 max-pool
    return px


# -- images -------------------------------------------------------------------------------------
def to_input(gray: np.ndarray) -> np.ndarray:
    """small_gray frame(s) uint8 -> float32 in [0, 1], robot bright (1 - gray / 255)."""
    return (255.0 - np.asarray(gray, dtype=np.float32)) / 255.0


class DvikNet(nn.Module):
    """(current image, goal image, actuation) -> absolute actuation in [-1, 1]^6."""

    N_IMAGES = 2

    def __init__(self, config: DvikConfig = DvikConfig()):
        super().__init__()
        self.config = config
        ch = config.channels
        self.convs = nn.ModuleList(
            [nn.Conv2d(self.N_IMAGES + N_INPUTS, ch[0], 2)] + [nn.Conv2d(a, b, 2) for a, b in zip(ch[:-1], ch[1:])]
        )
        n = _feature_px(config.image_px, len(ch))
        self.fc = nn.Linear(ch[-1] * n * n, N_INPUTS)
        self.to(memory_format=torch.channels_last)  # faster 2x2 conv and pooling on a CPU

    def forward(self, images: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """images (B, 2, H, W) float (current, goal; as `to_input` makes them), u (B, 6) -> (B, 6).

        Pooling comes before the ReLU here: max-pooling commutes with a monotonic activation, so
        this is conv -> ReLU -> pool computed on a quarter of the pixels (`forward_tiled` is the
        literal version; a test holds the two together).
        """
        first = self.convs[0]
        w = first.weight
        images = images.contiguous(memory_format=torch.channels_last)
        # constant tiled channels: a valid 2×2 conv of a constant u_c is u_c · sum(kernel_c)
        bias_u = u @ w[:, self.N_IMAGES :].sum(dim=(2, 3)).T
        # ... and a per-channel constant commutes with max-pooling, so it is added after the pool
        h = functional.max_pool2d(functional.conv2d(images, w[:, : self.N_IMAGES], first.bias), 2)
        h = functional.relu(h + bias_u[:, :, None, None])
        for conv in self.convs[1:]:
            h = functional.relu(functional.max_pool2d(conv(h), 2))
        return torch.tanh(self.fc(h.flatten(1)))

    def forward_tiled(self, images: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """The same network on the literally tiled 8-channel input (reference for the tests)."""
        b, _, hh, ww = images.shape
        x = torch.cat([images, u[:, :, None, None].expand(b, u.shape[1], hh, ww)], dim=1)
        h = functional.max_pool2d(functional.relu(self.convs[0](x)), 2)
        for conv in self.convs[1:]:
            h = functional.max_pool2d(functional.relu(conv(h)), 2)
        return torch.tanh(self.fc(h.flatten(1)))


def _batch(
    frames: Frames,
    inputs: np.ndarray,
    cur: np.ndarray,
    goal: np.ndarray,
    config: DvikConfig,
    rng: np.random.Generator | None = None,
    gen: torch.Generator | None = None,
):
    if rng is None:
        x = torch.from_numpy(np.stack([inputs[cur], inputs[goal]], axis=1))
    else:
        x = augment(inputs[cur], inputs[goal], rng, config, gen)
    return x, torch.from_numpy(frames.u[cur]), torch.from_numpy(frames.u[goal])


@torch.no_grad()
def pair_mse(
    net: DvikNet, frames: Frames, inputs: np.ndarray, cur: np.ndarray, goal: np.ndarray, batch_size: int = 128
) -> float:
    """Mean squared command error (per input) of the net on the given pairs, no augmentation."""
    net.eval()
    se = 0.0
    for a in range(0, len(cur), batch_size):
        c, g = cur[a : a + batch_size], goal[a : a + batch_size]
        x, u, target = _batch(frames, inputs, c, g, net.config)
        se += float(((net(x, u) - target) ** 2).sum())
    return se / (len(cur) * N_INPUTS)


def train_dvik(ds: Dataset, config: DvikConfig = DvikConfig(), progress: bool = True) -> tuple[DvikNet, dict]:
    """Train DVIK on an exploration dataset with images. Returns (net, meta) with meta["report"]."""
    from tqdm import trange

    frames = frames_from_dataset(ds, config)
    inputs = to_input(frames.images)
    train_pool, val_pool = np.flatnonzero(~frames.val), np.flatnonzero(frames.val)
    if len(val_pool) == 0:
        raise DvikError(f"val_fraction={config.val_fraction} leaves no held-out frames in {len(ds)} samples")
    rng = np.random.default_rng(config.seed)
    val_rng = np.random.default_rng([config.seed, 1])
    val_cur, val_goal = draw_pairs(frames, val_pool, config.val_pairs, val_rng, config, settled_only_goals=True)
    hold_mse = float(((frames.u[val_cur] - frames.u[val_goal]) ** 2).mean())

    gen = torch.Generator().manual_seed(config.seed)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(torch.randint(2**31 - 1, (1,), generator=gen)))
        net = DvikNet(config)
    opt = torch.optim.Adam(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    n_batches = -(-config.pairs_per_epoch // config.batch_size)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(
        opt, T_max=config.epochs * n_batches, eta_min=config.lr * config.lr_final_fraction
    )
    history = {"train_mse": [], "val_mse": []}
    t0 = time.perf_counter()
    bar = trange(config.epochs, desc="train DVIK", unit="epoch", disable=not progress)
    for _ in bar:
        net.train()
        cur, goal = draw_pairs(frames, train_pool, n_batches * config.batch_size, rng, config)
        total = 0.0
        for bi in range(n_batches):
            sl = slice(bi * config.batch_size, (bi + 1) * config.batch_size)
            x, u, target = _batch(frames, inputs, cur[sl], goal[sl], config, rng, gen)
            loss = functional.mse_loss(net(x, u), target)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            total += float(loss.detach())
        history["train_mse"].append(total / n_batches)
        history["val_mse"].append(pair_mse(net, frames, inputs, val_cur, val_goal))
        bar.set_postfix(train_mse=f"{history['train_mse'][-1]:.4f}", val_mse=f"{history['val_mse'][-1]:.4f}")
    net.eval()
    report = {
        "n_frames_train": int(len(train_pool)),
        "n_frames_val": int(len(val_pool)),
        "n_settled_train": int(frames.settled[train_pool].sum()),
        "n_settled_val": int(frames.settled[val_pool].sum()),
        "val_pairs": int(config.val_pairs),
        "val_mse": history["val_mse"][-1],
        "val_hold_mse": hold_mse,  # "keep the current command", for scale
        "final_train_mse": history["train_mse"][-1],
        "history": history,
        "train_s": time.perf_counter() - t0,
        "torch_threads": torch.get_num_threads(),
    }
    meta = {
        "schema": CHECKPOINT_SCHEMA,
        "schema_version": CHECKPOINT_VERSION,
        "dvik_config": asdict(config),
        "dataset_meta": ds.meta,
        "image": {
            "view_index": VIEW_INDEX,
            "preprocess": "continuum_bench.selfmodel.dataset.small_gray",
            "size_px": IMAGE_PX,
            "input": "(255 - gray) / 255",
        },
        "report": report,
        "versions": {"torch": torch.__version__, "numpy": np.__version__, "python": platform.python_version()},
    }
    net.meta = meta
    return net, meta


def format_report(report: dict) -> str:
    return (
        f"DVIK validation ({report['val_pairs']} held-out pairs, settled goals): command MSE "
        f"{report['val_mse']:.4f} (holding the current command: {report['val_hold_mse']:.4f}); "
        f"final training MSE {report['final_train_mse']:.4f} (augmented); "
        f"{report['n_frames_train']} training frames ({report['n_settled_train']} settled), "
        f"{report['n_frames_val']} held out; {report['train_s']:.0f} s on {report['torch_threads']} thread(s)"
    )


# -- checkpoint ------------------------------------------------------------------------------------
RETRAIN_HINT = "Train one with `continuum-bench train dvik` (eval retrains a cached one by itself)"


def save_dvik(net: DvikNet, path: str | Path, meta: dict | None = None) -> Path:
    """Write the network and its metadata to `path` (+ a .json sidecar), atomically. Returns the path."""
    meta = meta if meta is not None else getattr(net, "meta", None)
    if meta is None:
        raise DvikError("no metadata to save with this network; train it with train_dvik")
    return save_torch(path, meta, {"state_dict": net.state_dict()})


def load_dvik_net(path: str | Path) -> DvikNet:
    """The trained network (with .config and .meta) from a checkpoint written by `save_dvik`.

    Raises:
        CheckpointError: missing, unreadable, another schema or version, altered or non-finite
            weights, or weights that do not match the stored DvikConfig.
    """
    meta, states = load_torch(
        path,
        schema=CHECKPOINT_SCHEMA,
        version=CHECKPOINT_VERSION,
        parts=("state_dict",),
        hint=RETRAIN_HINT,
        label="DVIK",
    )
    config = config_from_dict(DvikConfig, meta.get("dvik_config"), where=f"{path}: dvik_config")
    net = DvikNet(config)
    try:
        net.load_state_dict(states["state_dict"])
    except (RuntimeError, TypeError) as exc:
        raise CheckpointError(f"{path}: the weights do not match DvikConfig {config} ({exc}); {RETRAIN_HINT}") from exc
    net.meta = meta
    return net.eval()


def load_dvik(path: str | Path, beta: float | None = None) -> DvikController:
    """A closed-loop DVIK controller from a checkpoint (beta overrides the trained config's).

    Its `checkpoint` attribute records what was loaded: path, sha256 of the weights, DvikConfig.

    Raises:
        CheckpointError: as `load_dvik_net`.
    """
    net = load_dvik_net(path)
    cfg = net.config if beta is None else replace(net.config, beta=beta)
    controller = DvikController(net, cfg)
    controller.checkpoint = {"path": str(path), "sha256": net.meta["sha256"], "config": net.meta.get("dvik_config")}
    return controller


# -- controller ------------------------------------------------------------------------------------
class DvikController:
    """Closed-loop DVIK: u <- clip(u + beta (u_net - u), -1, 1) every control period (view 1 only)."""

    name = "dvik"
    needs_images = True
    needs_shape_reference = True  # its goal is a static image of the reference pose

    def __init__(self, model: DvikNet, cfg: DvikConfig | None = None):
        self.model = model.eval()
        self.cfg = cfg if cfg is not None else model.config
        self.meta = getattr(model, "meta", None)
        self.checkpoint: dict | None = None  # what `load_dvik` loaded (path, sha256, config)
        self.reset()

    def reset(self) -> None:
        self._u: np.ndarray | None = None
        self.last_u_net: np.ndarray | None = None
        self.last_terms: dict = {}

    @torch.no_grad()
    def network_command(self, image: np.ndarray, goal_image: np.ndarray, u: np.ndarray) -> np.ndarray:
        """u_net for one (H, W, 3) uint8 camera image, goal image and held command u (6,)."""
        x = np.stack([to_input(small_gray(image)), to_input(small_gray(goal_image))])[None]
        out = self.model(torch.from_numpy(x), torch.as_tensor(np.asarray(u, np.float32)[None]))
        return out[0].numpy().astype(np.float64)

    def predict(self, obs: ControllerInput, state=None, episode_start=None, deterministic: bool = True):
        """SB3-style (action, state): the low-passed network command for the current and goal images.

        Raises:
            ValueError: no goal image (tracking tasks) or no camera images (projected mode).
        """
        goal = obs.get("goal_images")
        if goal is None:
            raise ValueError(NO_GOAL_MESSAGE)
        images = obs.get("images")
        if images is None:
            raise ValueError("DVIK needs the current camera images (obs['images']); run the env in image mode")
        u_held = np.asarray(obs["u"], dtype=np.float64)
        if self._u is None:
            self._u = u_held.copy()
        u_net = self.network_command(images[VIEW_INDEX], goal[VIEW_INDEX], u_held)
        self.last_u_net = u_net
        self._u = np.clip(self._u + self.cfg.beta * (u_net - self._u), -1.0, 1.0)
        return self._u.astype(np.float32), state
