"""Training of the embedded backbone and of the Trust3R heads and baselines on its features.

Two stages, each a plain function with keyword arguments (the CLI only maps flags):

1. ``train_backbone``: ``RGBDBackbone`` on synthetic RGB-D frames with realistic
   augmentation (random crops with K shifted, horizontal flips with cx mirrored, colour
   jitter, extra depth noise and holes), DUSt3R confidence loss (alpha = 0.2) against the
   ground-truth points unprojected from ``gt_depth``.
2. ``train_head``: one head family on the *frozen* backbone (TRUST3R.md section 6: the
   backbone is frozen, only heads are trained), using features precomputed once per frame
   (``precompute_features``). Recipe of TRUST3R.md section 7: AdamW, weight decay 0.05,
   lr 3e-4 scaled by batch / 10, cosine schedule, no warm-up. Families (``HEAD_KINDS``):

   - ``trust3r``: ``Trust3RHead`` (NIW head + gated residual mean), ``niw_loss``.
   - ``trust3r_x0``: the ablation without the gated residual (NIW head on m = X0).
   - ``hetero``: ``HeteroHead`` on the frozen mean, Gaussian NLL.
   - ``mc_dropout``: ``GaussianResidualHead`` with Dropout2d (T passes at test time).
   - ``ensemble``: K independently seeded ``GaussianResidualHead`` members.
   - ``nig``: XYZ-NIG ``NIGHead``, ``nig_loss``.
   - ``conf``: ``ConfHead``, the DUSt3R confidence retrained on the heads' data and inputs
     (``dust3r_conf_loss`` on X0): the confidence baseline of the weighting comparison.

Both loops are resumable (a state file in ``work_dir`` with model, optimiser and step;
the per-step data randomness is derived from (seed, step), so a resumed run draws the same
batches), validate periodically and report progress through an optional callback (the CLI
passes a tqdm bar). Shipped checkpoints are model state dicts plus
``uncertainty/checkpoints/manifest.json`` (``write_manifest``); the loader lives in
``uncertainty.trust3r_predictor``.

CLI: ``python -m uncertainty.training --help`` (the command that reproduces the shipped
models is in benchmarks/UQ_REPORT.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor, nn

from datasets import tum
from datasets.camera import TUM_DEPTH_SCALE
from datasets.errors import Trust3RError
from uncertainty.backbone import (
    CUE_CHANNELS,
    BackboneConfig,
    RGBDBackbone,
    rgb_to_tensor,
    unproject_depth,
)
from uncertainty.errors import UncertaintyError, UnknownNameError
from uncertainty.heads import (
    UPSAMPLE_MODES,
    ConfHead,
    ConvHead,
    GaussianOutput,
    HeadConfig,
    HeteroHead,
    NIGHead,
    Trust3RConfig,
    Trust3RHead,
    fine_input,
)
from uncertainty.losses import (
    NIGLossConfig,
    NIWLossConfig,
    dust3r_conf_loss,
    gaussian_nll_loss,
    nig_loss,
    niw_loss_terms,
)
from uncertainty.torch_dist import var_from_raw

logger = logging.getLogger(__name__)

#: Head families trained on the frozen backbone features.
HEAD_KINDS: tuple[str, ...] = ("trust3r", "trust3r_x0", "hetero", "mc_dropout", "ensemble",
                               "nig", "conf")
#: alpha of the DUSt3R confidence loss ``c ||X0 - x|| - alpha log c`` (TRUST3R.md section 1),
#: for the backbone's confidence and the retrained confidence head alike.
CONF_ALPHA = 0.2
#: The Trust3R family: with the gated residual mean, and the ablation trained with m = X0.
TRUST3R_KINDS: tuple[str, ...] = ("trust3r", "trust3r_x0")

#: Seeds of the synthetic sequences: train, validation (periodic and manifest), held-out test.
TRAIN_SEEDS: tuple[int, ...] = tuple(range(1000, 1012))
VAL_SEEDS: tuple[int, ...] = (2000, 2001)
TEST_SEEDS: tuple[int, ...] = (2002, 2003)


class TrainingError(UncertaintyError):
    """Invalid training input (no frames, bad configuration, unreadable data)."""


# --------------------------------------------------------------------------- data


@dataclass(frozen=True, eq=False)
class FrameSet:
    """RGB-D frames with ground truth (synthetic, or real with pseudo ground truth), stacked
    in memory.

    Attributes:
        rgb: (N, H, W, 3) uint8 RGB.
        depth: (N, H, W) float32 sensor depth, metres, 0 = missing.
        gt_depth: (N, H, W) float32 ground-truth first-surface depth (real frames: the
            leave-window-out TSDF render), metres, 0 = none.
        K: (N, 3, 3) float32 intrinsics.
        material: (N, H, W) uint8 ``datasets.synthetic_scene.Material`` ids, or None.
        names: N strings "<sequence>/<index>".
    """

    rgb: np.ndarray
    depth: np.ndarray
    gt_depth: np.ndarray
    K: np.ndarray
    material: np.ndarray | None
    names: tuple[str, ...]

    def __len__(self) -> int:
        return int(self.rgb.shape[0])

    def subset(self, index: Sequence[int]) -> FrameSet:
        index = list(index)
        return FrameSet(
            rgb=self.rgb[index], depth=self.depth[index], gt_depth=self.gt_depth[index],
            K=self.K[index], material=None if self.material is None else self.material[index],
            names=tuple(self.names[i] for i in index),
        )


def _read_png(path: Path, what: str) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise TrainingError(f"cannot read {what} image {path}")
    return image


def load_synthetic_frames(folders: Sequence[str | Path], *, max_frames: int | None = None,
                          stride: int = 1) -> FrameSet:
    """Read synthetic sequences (``datasets.synthetic`` layout) into one ``FrameSet``.

    Sensor rgb/depth come through ``datasets.tum.TumSequence``; ground-truth depth and
    material masks are looked up in ``gt_depth.txt`` / ``masks.txt`` at each frame's depth
    time stamp (the generator writes them on the depth clock).

    Args:
        folders: sequence folders.
        max_frames: frames per sequence (after ``stride``), None for all.
        stride: take every ``stride``-th frame.
    """
    rgb, depth, gt, Ks, mats, names = [], [], [], [], [], []
    for folder in folders:
        folder = Path(folder)
        seq = tum.TumSequence(folder, stride=stride, max_frames=max_frames)
        lists = {}
        for key in ("gt_depth", "masks"):
            path = folder / f"{key}.txt"
            if not path.is_file():
                raise TrainingError(f"{folder}: not a synthetic sequence (no {key}.txt)")
            stamps, files = tum.read_file_list(path)
            lists[key] = {f"{t:.6f}": folder / f for t, f in zip(stamps, files)}
        for frame in seq:
            key = f"{frame.depth_timestamp:.6f}"
            if key not in lists["gt_depth"]:
                raise TrainingError(f"{folder}: no gt_depth at depth time {key}")
            rgb.append(frame.rgb)
            depth.append(frame.depth.astype(np.float32))
            gt.append(_read_png(lists["gt_depth"][key], "gt_depth").astype(np.float32)
                      / TUM_DEPTH_SCALE)
            mats.append(_read_png(lists["masks"][key], "mask").astype(np.uint8))
            Ks.append(frame.K.astype(np.float32))
            names.append(f"{folder.name}/{frame.index}")
    if not rgb:
        raise TrainingError(f"no frames found in {list(map(str, folders))}")
    return FrameSet(rgb=np.stack(rgb), depth=np.stack(depth), gt_depth=np.stack(gt),
                    K=np.stack(Ks), material=np.stack(mats), names=tuple(names))


#: Licence line of the real training data, written into the manifest.
SEVEN_SCENES_LICENCE = ("Microsoft Research 7-Scenes, non-commercial research use only; cite "
                        "Shotton et al., Scene Coordinate Regression Forests for Camera "
                        "Relocalization in RGB-D Images, CVPR 2013")


@dataclass(frozen=True)
class RealSpec:
    """A frame range of a real sequence with leave-window-out pseudo ground truth.

    Attributes:
        path: sequence folder (TUM or 7-Scenes layout, ``datasets.open_sequence``).
        first, stop: frame range [first, stop) of the folder; only these frames are fused
            and labelled, so a training range and a held-out range never share labels.
        every: label every this-many-th frame of the range.
        window: frames on each side of a target left out of its TSDF (the frame is never
            its own label).
    """

    path: str
    first: int
    stop: int
    every: int = 5
    window: int = 15

    @classmethod
    def parse(cls, text: str, **options) -> RealSpec:
        """``PATH@FIRST:STOP`` (e.g. ``.../redkitchen_first1000@0:600``)."""
        path, sep, rng = text.rpartition("@")
        try:
            if not sep:
                raise ValueError
            first, stop = (int(v) for v in rng.split(":"))
        except ValueError:
            raise TrainingError(f"real data spec {text!r}: expected PATH@FIRST:STOP") from None
        if not 0 <= first < stop:
            raise TrainingError(f"real data spec {text!r}: need 0 <= FIRST < STOP")
        return cls(path=path, first=first, stop=stop, **options)

    @property
    def name(self) -> str:
        return f"{Path(self.path).name}_{self.first}-{self.stop}_every{self.every}_w{self.window}"


def load_real_frames(spec: RealSpec, *, cache_dir: str | Path | None = None,
                     resolution: tuple[int, int] = (320, 240),
                     progress: Callable[[int, int], object] | None = None) -> FrameSet:
    """Frames of a real range with pseudo ground-truth depth (``RealSpec``), as a FrameSet.

    Labels are ``datasets.pseudo_gt.leave_window_out_depth`` renders of a TSDF fused from
    the range's own sensor depth and poses; they are cached in ``cache_dir`` (npz) since the
    fusion takes minutes. ``gt_depth`` is 0 where the TSDF has no surface.
    """
    from datasets import open_sequence
    from datasets.pseudo_gt import leave_window_out_depth

    seq = open_sequence(spec.path, first_frame=spec.first, max_frames=spec.stop - spec.first,
                        resize=resolution)
    targets = list(range(0, len(seq), spec.every))
    cache = Path(cache_dir) / f"{spec.name}_{resolution[0]}x{resolution[1]}.npz" if (
        cache_dir is not None) else None
    labels = None
    if cache is not None and cache.is_file():
        with np.load(cache) as f:
            if list(f["targets"]) == targets:
                labels = dict(zip(targets, f["depth"]))
    if labels is None:
        labels = leave_window_out_depth(seq, targets, window=spec.window, progress=progress)
        if cache is not None:
            cache.parent.mkdir(parents=True, exist_ok=True)
            tmp = cache.with_suffix(".tmp.npz")
            np.savez_compressed(tmp, targets=np.asarray(targets),
                                depth=np.stack([labels[t] for t in targets]))
            tmp.replace(cache)
    rgb, depth, gt, Ks, names = [], [], [], [], []
    for t in targets:
        frame = seq[t]
        rgb.append(frame.rgb)
        depth.append(np.nan_to_num(frame.depth.astype(np.float32), nan=0.0))
        gt.append(np.asarray(labels[t], np.float32))
        Ks.append(frame.K.astype(np.float32))
        names.append(f"{Path(spec.path).name}/{spec.first + t}")
    return FrameSet(rgb=np.stack(rgb), depth=np.stack(depth), gt_depth=np.stack(gt),
                    K=np.stack(Ks), material=None, names=tuple(names))


@dataclass(frozen=True)
class DataSpec:
    """Which synthetic sequences make a split (generated with ``datasets.synthetic``).

    Attributes:
        seeds: one sequence per seed.
        frames: frames per sequence.
        fps: frame rate of the generator, Hz (low: more viewpoint change per frame).
        width, height: pixels (the tracking resolution).
    """

    seeds: tuple[int, ...]
    frames: int
    fps: float = 3.0
    width: int = 320
    height: int = 240

    def folder_name(self, seed: int) -> str:
        return f"seed{seed}_f{self.frames}_fps{self.fps:g}_{self.width}x{self.height}"


TRAIN_DATA = DataSpec(seeds=TRAIN_SEEDS, frames=30)
VAL_DATA = DataSpec(seeds=VAL_SEEDS, frames=15)
TEST_DATA = DataSpec(seeds=TEST_SEEDS, frames=15)
#: The small fixed set on which tests reproduce the manifest's check metrics.
CHECK_DATA = DataSpec(seeds=(VAL_SEEDS[0],), frames=3)


def ensure_synthetic_data(root: str | Path, spec: DataSpec,
                          progress: Callable[[int], object] | None = None) -> list[Path]:
    """Generate (once) and return the sequence folders of ``spec`` under ``root``."""
    from datasets.synthetic import SyntheticConfig, cached_sequence

    root = Path(root)
    config = SyntheticConfig(width=spec.width, height=spec.height, fps=spec.fps)
    return [cached_sequence(root / spec.folder_name(seed), frames=spec.frames, seed=seed,
                            config=config, progress=progress) for seed in spec.seeds]


@dataclass(frozen=True)
class AugmentConfig:
    """Backbone training augmentation (applied per sample).

    Attributes:
        crop: (height, width) of random crops, pixels, multiples of 8; K's principal point
            is shifted by the crop offset.
        hflip: probability of a horizontal flip (cx -> W - 1 - cx).
        brightness, contrast, saturation: half-widths of multiplicative colour jitter.
        depth_noise: probability of adding z-dependent axial noise sigma = k z^2.
        depth_noise_k: k of that noise, 1/m.
        max_holes: up to this many random rectangular holes punched into the sensor depth.
        max_hole_px: largest hole side, pixels.
    """

    crop: tuple[int, int] = (192, 256)
    hflip: float = 0.5
    brightness: float = 0.25
    contrast: float = 0.25
    saturation: float = 0.25
    depth_noise: float = 0.5
    depth_noise_k: float = 0.003
    max_holes: int = 3
    max_hole_px: int = 48


def augment_sample(rgb: np.ndarray, depth: np.ndarray, gt_depth: np.ndarray, K: np.ndarray,
                   rng: np.random.Generator, config: AugmentConfig
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One augmented training sample (inputs are not modified).

    Args:
        rgb: (H, W, 3) uint8; depth, gt_depth: (H, W) float32 m; K: (3, 3).

    Returns:
        rgb (h, w, 3) float32 in [0, 1], depth (h, w), gt_depth (h, w), K (3, 3) float32,
        (h, w) = ``config.crop``; gt and K stay consistent (same crop and flip).
    """
    H, W = depth.shape
    ch, cw = config.crop
    if ch > H or cw > W:
        raise TrainingError(f"augment: crop {config.crop} larger than the frame {H}x{W}")
    y0, x0 = int(rng.integers(0, H - ch + 1)), int(rng.integers(0, W - cw + 1))
    sl = (slice(y0, y0 + ch), slice(x0, x0 + cw))
    rgb_f = rgb[sl].astype(np.float32) / 255.0
    d, g = depth[sl].copy(), gt_depth[sl].copy()
    K = K.astype(np.float32).copy()
    K[0, 2] -= x0
    K[1, 2] -= y0
    if rng.random() < config.hflip:
        rgb_f, d, g = rgb_f[:, ::-1], d[:, ::-1], g[:, ::-1]
        K[0, 2] = cw - 1 - K[0, 2]
    gray = rgb_f.mean(axis=-1, keepdims=True)
    sat = 1.0 + rng.uniform(-config.saturation, config.saturation)
    rgb_f = gray + sat * (rgb_f - gray)
    con = 1.0 + rng.uniform(-config.contrast, config.contrast)
    rgb_f = (rgb_f - rgb_f.mean()) * con + rgb_f.mean()
    rgb_f = rgb_f * (1.0 + rng.uniform(-config.brightness, config.brightness))
    rgb_f = np.clip(rgb_f, 0.0, 1.0).astype(np.float32)
    d = np.ascontiguousarray(d)
    if rng.random() < config.depth_noise:
        noise = rng.standard_normal(d.shape).astype(np.float32) * config.depth_noise_k * d * d
        d = np.where(d > 0, d + noise, 0.0).astype(np.float32)
    for _ in range(int(rng.integers(0, config.max_holes + 1))):
        hh, ww = (int(v) for v in rng.integers(4, config.max_hole_px + 1, size=2))
        yy, xx = int(rng.integers(0, ch - hh + 1)), int(rng.integers(0, cw - ww + 1))
        d[yy:yy + hh, xx:xx + ww] = 0.0
    return np.ascontiguousarray(rgb_f), d, np.ascontiguousarray(g), K


def gt_points(gt_depth: Tensor, K: Tensor, max_depth: float) -> tuple[Tensor, Tensor]:
    """Ground-truth points (B, H, W, 3) m and validity (B, H, W) from gt depth (B, H, W)."""
    valid = (gt_depth > 0) & (gt_depth < max_depth) & torch.isfinite(gt_depth)
    return unproject_depth(torch.where(valid, gt_depth, torch.zeros_like(gt_depth)), K), valid


def frames_to_tensors(frames: FrameSet, index: Sequence[int] | slice
                      ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """rgb (B, 3, H, W) [0, 1], depth (B, H, W) m, gt_depth (B, H, W) m, K (B, 3, 3)."""
    return (rgb_to_tensor(frames.rgb[index]), torch.from_numpy(frames.depth[index]),
            torch.from_numpy(frames.gt_depth[index]), torch.from_numpy(frames.K[index]))


# --------------------------------------------------------------------------- state files


def _save_state(path: Path, state: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(state, tmp)
    tmp.replace(path)


def _cosine(optimizer: torch.optim.Optimizer, total_steps: int
            ) -> torch.optim.lr_scheduler.LambdaLR:
    """Cosine decay from the peak lr to 0 over ``total_steps``, no warm-up."""
    return torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: 0.5 * (1.0 + math.cos(math.pi * min(s, total_steps) / total_steps))
    )


ProgressFn = Callable[[int, dict[str, float]], object]


# --------------------------------------------------------------------------- backbone


@dataclass(frozen=True)
class BackboneTrainConfig:
    """Backbone training run.

    Attributes:
        model: architecture.
        augment: per-sample augmentation.
        steps: optimiser steps.
        batch: samples per step.
        lr: peak AdamW learning rate (cosine to 0, no warm-up).
        weight_decay: AdamW weight decay.
        alpha: DUSt3R confidence loss alpha (TRUST3R.md section 1).
        seed: seeds the initial weights and every step's batch (seed, step).
        val_every: steps between validations (0: only at the end).
        save_every: steps between resumable state files.
    """

    model: BackboneConfig = field(default_factory=BackboneConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    steps: int = 1500
    batch: int = 4
    lr: float = 1e-3
    weight_decay: float = 1e-4
    alpha: float = CONF_ALPHA
    seed: int = 0
    val_every: int = 250
    save_every: int = 250


@torch.no_grad()
def evaluate_backbone(model: RGBDBackbone, frames: FrameSet, *, alpha: float = CONF_ALPHA,
                      batch: int = 4) -> dict[str, float]:
    """Validation metrics of the backbone on full frames (no augmentation).

    Returns:
        conf_loss: DUSt3R loss averaged over frames; point_mae: mean ||X0 - x_gt|| (m) over
        gt-valid pixels (per frame, then averaged); sensor_mae: the same for the raw
        sensor points where the sensor has depth (reference); measured_mae: X0 error on
        those same pixels; fill_mae: X0 error on pixels where the sensor has no depth.
    """
    model.eval()
    acc: dict[str, list[float]] = {"conf_loss": [], "point_mae": [], "sensor_mae": [],
                                   "measured_mae": [], "fill_mae": []}
    for start in range(0, len(frames), batch):
        idx = slice(start, min(start + batch, len(frames)))
        rgb, depth, gt, K = frames_to_tensors(frames, idx)
        out = model(rgb, depth, K)
        x_gt, valid = gt_points(gt, K, model.config.max_depth)
        sensor = unproject_depth(depth, K)
        for b in range(rgb.shape[0]):
            v = valid[b]
            acc["conf_loss"].append(float(dust3r_conf_loss(out.points[b], out.conf_logit[b],
                                                           x_gt[b], v, alpha=alpha)))
            err = (out.points[b] - x_gt[b]).norm(dim=-1)
            acc["point_mae"].append(float(err[v].mean()))
            has = v & (depth[b] > 0)
            acc["sensor_mae"].append(float((sensor[b] - x_gt[b]).norm(dim=-1)[has].mean()))
            acc["measured_mae"].append(float(err[has].mean()))
            hole = v & ~(depth[b] > 0)
            if hole.any():
                acc["fill_mae"].append(float(err[hole].mean()))
    return {k: float(np.mean(v)) if v else float("nan") for k, v in acc.items()}


def train_backbone(*, train: FrameSet, val: FrameSet | None, config: BackboneTrainConfig,
                   work_dir: str | Path | None = None,
                   progress: ProgressFn | None = None) -> tuple[RGBDBackbone, dict]:
    """Train ``RGBDBackbone`` (see the module docstring); resumes from ``work_dir``.

    Args:
        train, val: frame sets (val may be None: no validation).
        config: the run.
        work_dir: folder for ``backbone_state.pt`` (resumable), None for no state file.
        progress: called after each step with (1, {"loss": ...}).

    Returns:
        (model in eval mode, history dict with "val" [(step, metrics)], "time_s", "steps").
    """
    if len(train) == 0:
        raise TrainingError("train_backbone: empty training set")
    torch.manual_seed(config.seed)
    model = RGBDBackbone(config.model)
    opt = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    sched = _cosine(opt, config.steps)
    history: dict = {"val": [], "time_s": 0.0, "steps": config.steps}
    step = 0
    state_path = Path(work_dir) / "backbone_state.pt" if work_dir is not None else None
    if state_path is not None and state_path.is_file():
        state = torch.load(state_path, map_location="cpu", weights_only=True)
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["opt"])
        sched.load_state_dict(state["sched"])
        step, history = state["step"], state["history"]
        logger.info("resumed backbone training at step %d", step)
    t0 = time.perf_counter() - history["time_s"]
    max_depth = config.model.max_depth
    while step < config.steps:
        model.train()
        rng = np.random.default_rng([config.seed, step])
        idx = rng.integers(0, len(train), size=config.batch)
        samples = [augment_sample(train.rgb[i], train.depth[i], train.gt_depth[i], train.K[i],
                                  rng, config.augment) for i in idx]
        rgb = torch.from_numpy(np.stack([s[0] for s in samples])).permute(0, 3, 1, 2)
        depth = torch.from_numpy(np.stack([s[1] for s in samples]))
        gt = torch.from_numpy(np.stack([s[2] for s in samples]))
        K = torch.from_numpy(np.stack([s[3] for s in samples]))
        out = model(rgb, depth, K)
        x_gt, valid = gt_points(gt, K, max_depth)
        loss = dust3r_conf_loss(out.points, out.conf_logit, x_gt, valid, alpha=config.alpha)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        sched.step()
        step += 1
        if progress is not None:
            progress(1, {"loss": float(loss.detach())})
        last = step == config.steps
        if val is not None and (last or (config.val_every and step % config.val_every == 0)):
            history["val"].append((step, evaluate_backbone(model, val, alpha=config.alpha)))
            logger.info("backbone step %d: %s", step, history["val"][-1][1])
        history["time_s"] = time.perf_counter() - t0
        if state_path is not None and (last or step % config.save_every == 0):
            _save_state(state_path, {"model": model.state_dict(), "opt": opt.state_dict(),
                                     "sched": sched.state_dict(), "step": step,
                                     "history": history})
    return model.eval(), history


# --------------------------------------------------------------------------- features


@dataclass(frozen=True, eq=False)
class FeatureSet:
    """Frozen-backbone outputs of a frame set, the inputs of head training.

    Attributes:
        features: (N, C, H/8, W/8) float32 [H, H'].
        fine: (N, c1, H, W) float32 full-resolution decoder features, or None when not
            kept (``precompute_features(keep_fine=False)``; token-only heads ignore them).
        X0: (N, H, W, 3) float32 backbone points, metres.
        conf: (N, H, W) float32 backbone confidence >= 1.
        x_gt: (N, H, W, 3) float32 ground-truth points, metres.
        valid: (N, H, W) bool ground-truth validity.
    """

    features: Tensor
    fine: Tensor | None
    X0: Tensor
    conf: Tensor
    x_gt: Tensor
    valid: Tensor

    def __len__(self) -> int:
        return int(self.features.shape[0])


@torch.no_grad()
def precompute_features(backbone: RGBDBackbone, frames: FrameSet, *, batch: int = 4,
                        keep_fine: bool = False, fine_source: str = "features") -> FeatureSet:
    """Run the frozen backbone once over full frames (eval mode, no augmentation).

    ``keep_fine`` keeps the full-resolution head input too, for heads with ``fine_channels``:
    ``fine_source`` as ``HeadConfig.fine_source`` ("features": the backbone's decoder
    features, about 2.5 MB per 320x240 frame; "cues": ``backbone.pixel_cues``; "both").
    """
    backbone.eval()
    parts: dict[str, list[Tensor]] = {
        k: [] for k in ("features", "fine", "X0", "conf", "x_gt", "valid")
    }
    for start in range(0, len(frames), batch):
        idx = slice(start, min(start + batch, len(frames)))
        rgb, depth, gt, K = frames_to_tensors(frames, idx)
        out = backbone(rgb, depth, K)
        x_gt, valid = gt_points(gt, K, backbone.config.max_depth)
        fine = fine_input(fine_source, out.fine, out.cues) if keep_fine else None
        for k, v in (("features", out.features), ("fine", fine), ("X0", out.points),
                     ("conf", out.conf), ("x_gt", x_gt), ("valid", valid)):
            if k != "fine" or keep_fine:
                parts[k].append(v)
    fine = parts.pop("fine")
    return FeatureSet(fine=torch.cat(fine) if keep_fine else None,
                      **{k: torch.cat(v) for k, v in parts.items()})


def concat_features(sets: Sequence[FeatureSet]) -> FeatureSet:
    """One ``FeatureSet`` of several (same resolution; all or none keep ``fine``)."""
    sets = [s for s in sets if len(s)]
    if not sets:
        raise TrainingError("concat_features: no frames")
    if len({s.fine is None for s in sets}) != 1:
        raise TrainingError("concat_features: some sets keep fine features, others not")
    fine = None if sets[0].fine is None else torch.cat([s.fine for s in sets])
    return FeatureSet(fine=fine, **{k: torch.cat([getattr(s, k) for s in sets])
                                    for k in ("features", "X0", "conf", "x_gt", "valid")})


# --------------------------------------------------------------------------- heads


class GaussianResidualHead(nn.Module):
    """Gaussian head with its own mean: N(X0 + Delta, var I) (MC-dropout / ensemble member).

    One ``ConvHead`` with 4 zero-initialised outputs (Delta (3), raw var (1)); var =
    softplus(raw) + MIN_VAR, m^2. Returns ``GaussianOutput`` (mean (B, H, W, 3), var
    (B, H, W)). With ``HeadConfig.dropout`` > 0 it is the MC-dropout model.
    """

    def __init__(self, config: HeadConfig):
        super().__init__()
        self.config = config
        self.head = ConvHead(config, 4)

    def forward(self, features: Tensor, X0: Tensor, fine: Tensor | None = None
                ) -> GaussianOutput:
        raw = self.head(features, tuple(X0.shape[1:3]), fine).permute(0, 2, 3, 1)
        return GaussianOutput(mean=X0 + raw[..., :3], var=var_from_raw(raw[..., 3]))


class Ensemble(nn.Module):
    """K independently trained ``GaussianResidualHead`` members (deep ensemble)."""

    def __init__(self, config: HeadConfig, k: int):
        super().__init__()
        self.members = nn.ModuleList(GaussianResidualHead(config) for _ in range(k))


@dataclass(frozen=True)
class HeadTrainConfig:
    """Head training run on the frozen backbone (TRUST3R.md section 7).

    Attributes:
        kind: one of ``HEAD_KINDS``.
        head: light head shape (in_channels = backbone feature channels, upsample = 8).
        epochs: passes over the training features (cosine over all steps).
        batch: frames per step (paper: effective batch 10).
        base_lr: lr at the reference batch (paper 3e-4 at batch 10); lr = base_lr batch / 10.
        weight_decay: AdamW weight decay (paper 0.05).
        seed: initial weights and batch order.
        niw_loss: NIW loss weights and regulariser variant (trust3r).
        nig_loss: XYZ-NIG loss (nig).
        ensemble_k: members of the deep ensemble (paper K = 5).
        mc_samples: stochastic passes of MC dropout at test time (paper T = 16).
        val_every: epochs between validations (0: only at the end).
        crop_cells: (rows, cols) of feature cells of a random crop per step (pixels x
            ``head.upsample``), the analogue of the paper's random crops; None: full frames.
        shared_trunk: trust3r only, one light head for the NIW and the mean outputs
            (``Trust3RConfig.shared_trunk``).
        ray_basis: trust3r only, Psi in the pixel's ray basis (``Trust3RConfig.ray_basis``).
    """

    kind: str
    head: HeadConfig
    epochs: int = 10
    batch: int = 10
    base_lr: float = 3e-4
    weight_decay: float = 0.05
    seed: int = 0
    niw_loss: NIWLossConfig = field(default_factory=NIWLossConfig)
    nig_loss: NIGLossConfig = field(default_factory=NIGLossConfig)
    ensemble_k: int = 5
    mc_samples: int = 16
    val_every: int = 5
    crop_cells: tuple[int, int] | None = (12, 16)
    shared_trunk: bool = False
    ray_basis: bool = False

    def __post_init__(self):
        if self.kind not in HEAD_KINDS:
            raise UnknownNameError("head kind", self.kind, HEAD_KINDS)
        if self.epochs < 1 or self.batch < 1 or self.ensemble_k < 1 or self.mc_samples < 1:
            raise TrainingError("HeadTrainConfig: epochs, batch, ensemble_k and mc_samples "
                                "must be >= 1")
        if self.kind == "mc_dropout" and self.head.dropout <= 0:
            raise TrainingError("HeadTrainConfig: mc_dropout needs head.dropout > 0")

    @property
    def lr(self) -> float:
        return self.base_lr * self.batch / 10.0


def build_head(kind: str, head: HeadConfig, *, ensemble_k: int = 5,
               shared_trunk: bool = False, ray_basis: bool = False) -> nn.Module:
    """An untrained head module of family ``kind`` (see ``HEAD_KINDS``).

    ``shared_trunk``, ``ray_basis``: trust3r only (``Trust3RConfig``): one light head for the
    NIW and mean outputs; Psi predicted in the pixel's ray basis. ``trust3r_x0`` is the NIW
    head alone (m = X0).
    """
    if kind in TRUST3R_KINDS:
        return Trust3RHead(Trust3RConfig(head, gated_residual=kind == "trust3r",
                                         shared_trunk=shared_trunk, ray_basis=ray_basis))
    if kind == "hetero":
        return HeteroHead(head)
    if kind == "mc_dropout":
        return GaussianResidualHead(head)
    if kind == "ensemble":
        return Ensemble(head, ensemble_k)
    if kind == "nig":
        return NIGHead(head)
    if kind == "conf":
        return ConfHead(head)
    raise UnknownNameError("head kind", kind, HEAD_KINDS)


def head_loss(kind: str, model: nn.Module, features: Tensor, fine: Tensor | None, X0: Tensor,
              x_gt: Tensor, valid: Tensor, config: HeadTrainConfig
              ) -> tuple[Tensor, dict[str, float]]:
    """Training loss of one head family on a batch; (scalar loss, logged parts).

    features (B, C, h, w), fine (B, c1, H, W) (read only by heads configured with
    ``fine_channels``), X0 and x_gt (B, H, W, 3) m, valid (B, H, W) bool. For an
    ``Ensemble`` ``model`` is a single member (members are trained one after the other).
    """
    if kind in TRUST3R_KINDS:
        terms = niw_loss_terms(model(features, X0, fine), x_gt, valid, config.niw_loss)
        parts = {"nll": float(terms.nll.detach()), "evidence": float(terms.evidence.detach())}
        if terms.regression is not None:
            parts["regression"] = float(terms.regression.detach())
        return terms.total, parts
    if kind == "nig":
        loss = nig_loss(model(features, X0, fine), x_gt, valid, config.nig_loss)
        return loss, {}
    if kind == "conf":
        loss = dust3r_conf_loss(X0, model(features, X0, fine), x_gt, valid,
                                alpha=CONF_ALPHA)
        return loss, {}
    loss = gaussian_nll_loss(model(features, X0, fine), x_gt, valid)
    return loss, {}


def _crop_slices(data: FeatureSet, config: HeadTrainConfig, rng: np.random.Generator
                 ) -> tuple[slice, slice, slice, slice]:
    """Feature-cell and pixel slices of one random crop (the whole frame if no crop)."""
    h, w = data.features.shape[-2:]
    ch, cw = config.crop_cells or (h, w)
    ch, cw = min(ch, h), min(cw, w)
    y0, x0 = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
    f = config.head.upsample
    return (slice(y0, y0 + ch), slice(x0, x0 + cw), slice(f * y0, f * (y0 + ch)),
            slice(f * x0, f * (x0 + cw)))


def _train_one(kind: str, model: nn.Module, train: FeatureSet, config: HeadTrainConfig,
               seed: int, progress: ProgressFn | None,
               on_epoch: Callable[[int], object] | None = None) -> nn.Module:
    torch.manual_seed(seed)
    opt = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    steps_per_epoch = max(1, math.ceil(len(train) / config.batch))
    sched = _cosine(opt, config.epochs * steps_per_epoch)
    for epoch in range(config.epochs):
        model.train()
        order = np.random.default_rng([seed, epoch]).permutation(len(train))
        for s in range(steps_per_epoch):
            idx = torch.from_numpy(order[s * config.batch:(s + 1) * config.batch])
            fy, fx, py, px = _crop_slices(train, config, np.random.default_rng([seed, epoch, s]))
            loss, parts = head_loss(kind, model, train.features[idx][..., fy, fx],
                                    None if train.fine is None else train.fine[idx, :, py, px],
                                    train.X0[idx][:, py, px], train.x_gt[idx][:, py, px],
                                    train.valid[idx][:, py, px], config)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            sched.step()
            if progress is not None:
                progress(1, {"loss": float(loss.detach()), **parts})
        if on_epoch is not None:
            on_epoch(epoch + 1)
    return model.eval()


@torch.no_grad()
def evaluate_head(kind: str, model: nn.Module, data: FeatureSet, config: HeadTrainConfig,
                  *, batch: int = 5) -> dict[str, float]:
    """Validation loss of a head (eval mode; ensemble: mean over members), frame-weighted."""
    model.eval()
    losses, extra = [], {}
    for start in range(0, len(data), batch):
        idx = slice(start, min(start + batch, len(data)))
        members = model.members if isinstance(model, Ensemble) else [model]
        vals = []
        for member in members:
            loss, parts = head_loss(kind, member, data.features[idx],
                                    None if data.fine is None else data.fine[idx],
                                    data.X0[idx],
                                    data.x_gt[idx], data.valid[idx], config)
            vals.append(float(loss))
            for k, v in parts.items():
                extra.setdefault(k, []).append(v)
        losses.append(np.mean(vals))
    out = {"loss": float(np.mean(losses))}
    out.update({k: float(np.mean(v)) for k, v in extra.items()})
    return out


def train_head(*, train: FeatureSet, val: FeatureSet | None, config: HeadTrainConfig,
               work_dir: str | Path | None = None,
               progress: ProgressFn | None = None) -> tuple[nn.Module, dict]:
    """Train one head family on frozen features (TRUST3R.md section 7 recipe).

    Resumable at member granularity for the ensemble (each finished member is stored in
    ``work_dir/<kind>_state.pt``); other kinds restart if interrupted (they take minutes).

    Returns:
        (model in eval mode, history with "val" metrics, "time_s", "steps").
    """
    if len(train) == 0:
        raise TrainingError("train_head: empty training set")
    torch.manual_seed(config.seed)
    model = build_head(config.kind, config.head, ensemble_k=config.ensemble_k,
                       shared_trunk=config.shared_trunk, ray_basis=config.ray_basis)
    if train.fine is not None:
        sample = train.fine[:: max(1, len(train) // 32)]
        for module in model.modules():
            if isinstance(module, ConvHead):
                module.set_fine_statistics(sample)
    history: dict = {"val": [], "time_s": 0.0}
    t0 = time.perf_counter()
    state_path = Path(work_dir) / f"{config.kind}_state.pt" if work_dir is not None else None
    if config.kind == "ensemble":
        done = 0
        if state_path is not None and state_path.is_file():
            state = torch.load(state_path, map_location="cpu", weights_only=True)
            model.load_state_dict(state["model"])
            done, history = state["done"], state["history"]
            t0 -= history["time_s"]
        for k in range(done, config.ensemble_k):
            _train_one("ensemble", model.members[k], train, config, config.seed + 101 * k,
                       progress)
            history["time_s"] = time.perf_counter() - t0
            if state_path is not None:
                _save_state(state_path, {"model": model.state_dict(), "done": k + 1,
                                         "history": history})
    else:
        def on_epoch(epoch: int) -> None:
            if val is not None and config.val_every and epoch % config.val_every == 0 and (
                    epoch < config.epochs):
                history["val"].append((epoch, evaluate_head(config.kind, model, val, config)))
                logger.info("%s epoch %d: %s", config.kind, epoch, history["val"][-1][1])

        _train_one(config.kind, model, train, config, config.seed, progress, on_epoch)
    if val is not None:
        history["val"].append((config.epochs, evaluate_head(config.kind, model, val, config)))
    history["time_s"] = time.perf_counter() - t0
    history["steps"] = config.epochs * max(1, math.ceil(len(train) / config.batch)) * (
        config.ensemble_k if config.kind == "ensemble" else 1)
    return model.eval(), history


# --------------------------------------------------------------------------- manifest


def _jsonable(value):
    if dataclasses.is_dataclass(value):
        return {k: _jsonable(v) for k, v in dataclasses.asdict(value).items()}
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    return value


def save_model(out_dir: str | Path, name: str, model: nn.Module, *, kind: str, config,
               history: dict, data: dict, check_metrics: dict | None = None) -> Path:
    """Write ``name`` (a state dict) into ``out_dir`` and its entry into manifest.json.

    The manifest maps each model name to its file, sha256, size, config, data seeds,
    training time and validation metrics (``uncertainty.trust3r_predictor`` reads it).
    """
    from uncertainty.trust3r_predictor import MANIFEST_NAME, sha256_file

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{name}.pt"
    state = {k: v.detach().clone().contiguous() for k, v in model.state_dict().items()}
    tmp = path.with_suffix(".pt.tmp")
    torch.save(state, tmp)
    tmp.replace(path)
    manifest_path = out_dir / MANIFEST_NAME
    manifest = (json.loads(manifest_path.read_text()) if manifest_path.is_file()
                else {"format": 1, "models": {}})
    manifest["models"][name] = {
        "file": path.name,
        "sha256": sha256_file(path),
        "bytes": path.stat().st_size,
        "kind": kind,
        "config": _jsonable(config),
        "data": _jsonable(data),
        "train_time_s": round(float(history.get("time_s", 0.0)), 1),
        "steps": int(history.get("steps", 0)),
        "val_metrics": _jsonable(history["val"][-1][1]) if history.get("val") else {},
        "val_history": _jsonable(history.get("val", [])),
        "check_metrics": _jsonable(check_metrics or {}),
        "torch": torch.__version__,
    }
    text = json.dumps(manifest, indent=2, sort_keys=True) + "\n"
    tmp = manifest_path.with_suffix(".json.tmp")
    tmp.write_text(text)
    tmp.replace(manifest_path)
    return path


# --------------------------------------------------------------------------- CLI


def default_head_config(kind: str, in_channels: int, fine_channels: int = 0, *,
                        fine_hidden: int = 8, upsample_mode: str = "pixel_shuffle",
                        fine_source: str = "features") -> HeadConfig:
    """The shipped head shapes: light 3x3 stack at 1/8 on the tokens, pixel shuffle x8
    (MC dropout p 0.1); ``fine_channels`` > 0 adds the full-resolution per-pixel MLP on the
    backbone's fine features (an ablation)."""
    return HeadConfig(in_channels=in_channels, hidden=32, num_layers=2, upsample=8,
                      upsample_mode=upsample_mode,
                      dropout=0.1 if kind == "mc_dropout" else 0.0,
                      fine_channels=fine_channels, fine_hidden=fine_hidden,
                      fine_source=fine_source)


def _parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m uncertainty.training",
                                description="Train the embedded backbone and Trust3R heads "
                                            "on synthetic data and write checkpoints.")
    p.add_argument("--stages", default="backbone," + ",".join(HEAD_KINDS),
                   help="comma-separated: backbone and/or head kinds (%(default)s)")
    p.add_argument("--data-dir", default="cache/train_data", help="synthetic data cache")
    p.add_argument("--work-dir", default="cache/train_runs", help="resumable state files")
    p.add_argument("--out-dir", default="uncertainty/checkpoints", help="shipped checkpoints")
    p.add_argument("--backbone-steps", type=int, default=BackboneTrainConfig.steps)
    p.add_argument("--head-epochs", type=int, default=HeadTrainConfig.epochs)
    p.add_argument("--head-lr", type=float, default=HeadTrainConfig.base_lr,
                   help="head lr at batch 10 (paper 3e-4; scaled by batch / 10)")
    p.add_argument("--baseline-epochs", type=int, default=None,
                   help="epochs of the baseline heads (default: --head-epochs)")
    p.add_argument("--ensemble-epochs", type=int, default=None,
                   help="epochs per ensemble member (default: --baseline-epochs)")
    p.add_argument("--head-upsample", default="pixel_shuffle", choices=UPSAMPLE_MODES,
                   help="token-to-pixel upsampling of the heads (%(default)s)")
    p.add_argument("--head-fine-hidden", type=int, default=0,
                   help="channels of a per-pixel MLP on the backbone's full-resolution "
                        "features added to every head (an ablation; did not help here); "
                        "0: heads read the 1/8 tokens only (%(default)s)")
    p.add_argument("--trust3r-trunk", default="shared", choices=("shared", "separate"),
                   help="trust3r: one light head for the NIW and mean outputs, or one each "
                        "(%(default)s)")
    p.add_argument("--lambda-evi", type=float, default=NIWLossConfig.lambda_evi,
                   help="trust3r evidence regulariser weight (paper %(default)g)")
    p.add_argument("--niw-regulariser", default=NIWLossConfig.variant,
                   choices=("paper", "public_code"),
                   help="trust3r evidence regulariser form (%(default)s)")
    p.add_argument("--lambda-reg", type=float, default=NIWLossConfig.lambda_reg,
                   help="trust3r: weight of the relative regression loss on the refined mean "
                        "(%(default)g: off, the appendix form)")
    p.add_argument("--evidence-scale", default=NIWLossConfig.evidence_scale,
                   choices=("metric", "relative"),
                   help="trust3r: paper regulariser in m^2 or relative to z^2 (%(default)s)")
    p.add_argument("--ray-basis", action="store_true",
                   help="trust3r: predict Psi in the pixel's ray basis")
    p.add_argument("--fine-source", default="features", choices=("features", "cues", "both"),
                   help="full-resolution input of every head with --head-fine-hidden > 0 "
                        "(%(default)s)")
    p.add_argument("--real-train", action="append", default=[], metavar="PATH@FIRST:STOP",
                   help="real training range with leave-window-out pseudo ground truth "
                        "(repeatable; e.g. the 7-Scenes folder @0:600)")
    p.add_argument("--real-val", action="append", default=[], metavar="PATH@FIRST:STOP",
                   help="real validation range (inside the training range, never test data)")
    p.add_argument("--real-every", type=int, default=RealSpec.every,
                   help="label every N-th real frame (%(default)s)")
    p.add_argument("--real-window", type=int, default=RealSpec.window,
                   help="frames each side left out of a label's TSDF (%(default)s)")
    p.add_argument("--label-cache", default="cache/real_labels",
                   help="cache of the real pseudo ground truth")
    p.add_argument("--seed", type=int, default=0,
                   help="training seed; heads of seed k > 0 are saved as <kind>_seed<k>")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    from tqdm import tqdm

    from uncertainty.trust3r_predictor import checkpoint_name, load_backbone

    args = _parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    torch.set_num_threads(args.threads)
    stages = [s.strip() for s in args.stages.split(",") if s.strip()]
    for s in stages:
        if s != "backbone" and s not in HEAD_KINDS:
            print(f"error: unknown stage {s!r}; valid: backbone, {', '.join(HEAD_KINDS)}",
                  file=sys.stderr)
            return 1
    try:
        data: dict[str, FrameSet] = {}
        for split, spec in (("train", TRAIN_DATA), ("val", VAL_DATA), ("check", CHECK_DATA)):
            with tqdm(desc=f"data {split}", unit="frame", leave=False) as bar:
                folders = ensure_synthetic_data(args.data_dir, spec, progress=bar.update)
            data[split] = load_synthetic_frames(folders)
        data_info = {"train": dataclasses.asdict(TRAIN_DATA), "val": dataclasses.asdict(VAL_DATA),
                     "check": dataclasses.asdict(CHECK_DATA), "test": dataclasses.asdict(TEST_DATA)}
        real: dict[str, list[FrameSet]] = {"train": [], "val": []}
        for split, texts in (("train", args.real_train), ("val", args.real_val)):
            for text in texts:
                spec = RealSpec.parse(text, every=args.real_every, window=args.real_window)
                with tqdm(desc=f"labels {spec.name}", unit="frame", leave=False) as bar:
                    real[split].append(load_real_frames(
                        spec, cache_dir=args.label_cache,
                        progress=lambda done, total, bar=bar: bar.update(1)))
                data_info.setdefault(f"real_{split}", []).append(
                    {**dataclasses.asdict(spec), "path": Path(spec.path).name,
                     "frames": len(real[split][-1]),
                     "labels": "leave-window-out TSDF pseudo ground truth "
                               "(datasets.pseudo_gt.leave_window_out_depth)",
                     "licence": SEVEN_SCENES_LICENCE if "7scenes" in spec.path
                     or "redkitchen" in spec.path else "see the data set's licence"})
        work = Path(args.work_dir)
        if "backbone" in stages:
            cfg = BackboneTrainConfig(steps=args.backbone_steps, seed=args.seed)
            with tqdm(total=cfg.steps, desc="backbone", unit="step") as bar:
                def progress(n, info, bar=bar):
                    bar.update(n)
                    bar.set_postfix(loss=f"{info['loss']:.4f}", refresh=False)
                model, hist = train_backbone(train=data["train"], val=data["val"], config=cfg,
                                             work_dir=work, progress=progress)
            check = evaluate_backbone(model, data["check"], alpha=cfg.alpha)
            save_model(args.out_dir, "backbone", model, kind="backbone", config=cfg,
                       history=hist, data=data_info, check_metrics=check)
        heads = [s for s in stages if s != "backbone"]
        if heads:
            backbone = load_backbone(args.out_dir)
            keep = {"keep_fine": args.head_fine_hidden > 0, "fine_source": args.fine_source}
            feats = {k: precompute_features(backbone, data[k], **keep)
                     for k in ("train", "val", "check")}
            for k in ("train", "val"):
                if real[k]:
                    feats[k] = concat_features([feats[k]] + [
                        precompute_features(backbone, f, **keep) for f in real[k]])
            for kind in heads:
                epochs = args.head_epochs
                if kind not in TRUST3R_KINDS and args.baseline_epochs:
                    epochs = args.baseline_epochs
                if kind == "ensemble" and args.ensemble_epochs:
                    epochs = args.ensemble_epochs
                fine = 0
                if args.head_fine_hidden > 0:
                    fine = {"features": backbone.config.fine_channels, "cues": CUE_CHANNELS,
                            "both": backbone.config.fine_channels + CUE_CHANNELS
                            }[args.fine_source]
                head = default_head_config(kind, backbone.config.feature_channels, fine,
                                           fine_hidden=args.head_fine_hidden or 8,
                                           upsample_mode=args.head_upsample,
                                           fine_source=args.fine_source)
                cfg = HeadTrainConfig(kind=kind, epochs=epochs, seed=args.seed,
                                      base_lr=args.head_lr, head=head,
                                      shared_trunk=kind in TRUST3R_KINDS
                                      and args.trust3r_trunk == "shared",
                                      ray_basis=kind in TRUST3R_KINDS and args.ray_basis,
                                      niw_loss=NIWLossConfig(
                                          lambda_evi=args.lambda_evi,
                                          variant=args.niw_regulariser,
                                          lambda_reg=args.lambda_reg if kind == "trust3r"
                                          else 0.0,
                                          evidence_scale=args.evidence_scale))
                steps = epochs * math.ceil(len(feats["train"]) / cfg.batch) * (
                    cfg.ensemble_k if kind == "ensemble" else 1)
                with tqdm(total=steps, desc=kind, unit="step") as bar:
                    def progress(n, info, bar=bar):
                        bar.update(n)
                        bar.set_postfix(loss=f"{info['loss']:.4f}", refresh=False)
                    model, hist = train_head(train=feats["train"], val=feats["val"],
                                             config=cfg, work_dir=work, progress=progress)
                check = evaluate_head(kind, model, feats["check"], cfg)
                save_model(args.out_dir, checkpoint_name(kind, args.seed), model, kind=kind,
                           config=cfg, history=hist, data=data_info, check_metrics=check)
    except Trust3RError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
