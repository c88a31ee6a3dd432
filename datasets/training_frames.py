"""Training frames of the embedded backbone and heads: loading, data splits, augmentation.

numpy and OpenCV only (no torch): ``uncertainty.training`` turns these arrays into tensors.

- ``FrameSet``: RGB-D frames with ground-truth depth stacked in memory.
- ``load_synthetic_frames``: sequences of ``datasets.synthetic`` (ground-truth depth and
  material masks from the generator).
- ``RealSpec`` / ``load_real_frames``: a frame range of a real sequence with leave-window-out
  pseudo ground truth (``datasets.pseudo_gt.leave_window_out_depth``).
- ``DataSpec`` / ``ensure_synthetic_data`` and the fixed splits ``TRAIN_DATA``, ``VAL_DATA``,
  ``TEST_DATA``, ``CHECK_DATA`` (disjoint seeds).
- ``AugmentConfig`` / ``augment_sample``: random crops with K shifted, horizontal flips with
  cx mirrored, colour jitter, extra depth noise and holes.

Errors are ``DatasetError`` subclasses: ``ImageError`` for an unreadable PNG,
``TrainingDataError`` for everything else.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from datasets import tum
from datasets.camera import TUM_DEPTH_SCALE
from datasets.errors import ImageError, TrainingDataError
from datasets.sequence import open_sequence

#: Seeds of the synthetic sequences: train, validation (periodic and manifest), held-out test.
TRAIN_SEEDS: tuple[int, ...] = tuple(range(1000, 1012))
VAL_SEEDS: tuple[int, ...] = (2000, 2001)
TEST_SEEDS: tuple[int, ...] = (2002, 2003)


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
        raise ImageError(f"cannot read {what} image {path}")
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
                raise TrainingDataError(f"{folder}: not a synthetic sequence (no {key}.txt)")
            stamps, files = tum.read_file_list(path)
            lists[key] = {f"{t:.6f}": folder / f for t, f in zip(stamps, files)}
        for frame in seq:
            key = f"{frame.depth_timestamp:.6f}"
            if key not in lists["gt_depth"]:
                raise TrainingDataError(f"{folder}: no gt_depth at depth time {key}")
            rgb.append(frame.rgb)
            depth.append(frame.depth.astype(np.float32))
            gt.append(_read_png(lists["gt_depth"][key], "gt_depth").astype(np.float32)
                      / TUM_DEPTH_SCALE)
            mats.append(_read_png(lists["masks"][key], "mask").astype(np.uint8))
            Ks.append(frame.K.astype(np.float32))
            names.append(f"{folder.name}/{frame.index}")
    if not rgb:
        raise TrainingDataError(f"no frames found in {list(map(str, folders))}")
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
        path: sequence folder (TUM or 7-Scenes layout, ``datasets.sequence.open_sequence``).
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
            raise TrainingDataError(
                f"real data spec {text!r}: expected PATH@FIRST:STOP") from None
        if not 0 <= first < stop:
            raise TrainingDataError(f"real data spec {text!r}: need 0 <= FIRST < STOP")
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
    # Lazy: pseudo_gt imports Open3D, which the synthetic-only paths never need.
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
    # Lazy: the generator imports Open3D; reading already generated folders does not.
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
        raise TrainingDataError(f"augment: crop {config.crop} larger than the frame {H}x{W}")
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
