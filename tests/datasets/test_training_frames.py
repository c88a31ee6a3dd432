"""Tests of datasets/training_frames.py: synthetic frame loading, the real-range spec, the
fixed data splits and the backbone training augmentation (numpy only, no torch)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from datasets.errors import DatasetError, TrainingDataError
from datasets.synthetic import SyntheticConfig, generate_sequence
from datasets.training_frames import (
    CHECK_DATA,
    TEST_DATA,
    TRAIN_DATA,
    VAL_DATA,
    AugmentConfig,
    DataSpec,
    RealSpec,
    augment_sample,
    load_synthetic_frames,
)


@pytest.fixture(scope="module")
def tiny_folders(tmp_path_factory):
    """Two 3-frame 64x48 synthetic sequences (seeds outside the shipped splits)."""
    root = tmp_path_factory.mktemp("tiny_frames")
    return [generate_sequence(root / f"s{seed}", frames=3, seed=seed,
                              config=SyntheticConfig(width=64, height=48, fps=3.0))
            for seed in (31, 32)]


@pytest.fixture(scope="module")
def tiny_frames(tiny_folders):
    return load_synthetic_frames(tiny_folders)


def _unproject(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W) metres -> (H, W, 3) camera points (pinhole, pixel centres at integers)."""
    v, u = np.mgrid[:depth.shape[0], :depth.shape[1]].astype(np.float64)
    x = (u - K[0, 2]) / K[0, 0] * depth
    y = (v - K[1, 2]) / K[1, 1] * depth
    return np.stack([x, y, depth], axis=-1)


def test_load_synthetic_frames(tiny_frames):
    f = tiny_frames
    assert len(f) == 6 and f.rgb.shape == (6, 48, 64, 3) and f.rgb.dtype == np.uint8
    assert f.depth.shape == f.gt_depth.shape == (6, 48, 64)
    assert f.depth.dtype == f.gt_depth.dtype == f.K.dtype == np.float32
    assert f.material.shape == (6, 48, 64) and f.K.shape == (6, 3, 3)
    assert f.names[0] == "s31/0" and f.names[-1] == "s32/2"
    assert (f.gt_depth > 0).mean() > 0.9
    both = (f.depth > 0) & (f.gt_depth > 0)
    # The sensor model is noisy but close to the ground truth on most pixels.
    assert np.median(np.abs(f.depth - f.gt_depth)[both]) < 0.05


def test_max_frames_stride_and_subset(tiny_folders, tiny_frames):
    f = load_synthetic_frames(tiny_folders, max_frames=2, stride=2)
    # Names count the frames read (TumSequence's index after the stride).
    assert f.names == ("s31/0", "s31/1", "s32/0", "s32/1")
    np.testing.assert_array_equal(f.gt_depth[1], tiny_frames.gt_depth[2])
    np.testing.assert_array_equal(f.rgb[3], tiny_frames.rgb[5])
    sub = tiny_frames.subset([5, 0])
    assert sub.names == ("s32/2", "s31/0") and len(sub) == 2
    np.testing.assert_array_equal(sub.rgb[0], tiny_frames.rgb[5])
    np.testing.assert_array_equal(sub.material[1], tiny_frames.material[0])


def test_load_rejects_missing_and_non_synthetic_folders(tiny_folders, tmp_path):
    with pytest.raises(DatasetError):
        load_synthetic_frames([tmp_path / "missing"])
    plain = tmp_path / "plain"
    shutil.copytree(tiny_folders[0], plain)
    (plain / "gt_depth.txt").unlink()  # a TUM-layout sequence without ground truth
    with pytest.raises(TrainingDataError, match=r"plain: not a synthetic sequence \(no "
                                                r"gt_depth\.txt\)"):
        load_synthetic_frames([plain])


def test_augment_keeps_points_consistent_with_K(tiny_frames):
    f = tiny_frames
    rng = np.random.default_rng(3)
    full = _unproject(f.gt_depth[0], f.K[0]).reshape(-1, 3)
    for flip in (0.0, 1.0):
        cfg = AugmentConfig(crop=(32, 48), hflip=flip, depth_noise=0.0, max_holes=0)
        rgb, depth, gt, K = augment_sample(f.rgb[0], f.depth[0], f.gt_depth[0], f.K[0], rng,
                                           cfg)
        assert rgb.shape == (32, 48, 3) and depth.shape == gt.shape == (32, 48)
        assert rgb.dtype == K.dtype == np.float32
        assert 0.0 <= rgb.min() and rgb.max() <= 1.0
        pts = _unproject(gt, K)
        # Each augmented point is an original point, with x mirrored under a flip.
        if flip:
            pts = pts * np.array([-1.0, 1.0, 1.0])
        d = np.abs(full[None, :, :] - pts.reshape(-1, 1, 3)[::97]).max(-1).min(-1)
        assert d.max() < 1e-4


def test_augment_punches_holes_and_leaves_its_inputs_alone(tiny_frames):
    f = tiny_frames
    depth, gt = f.depth[0].copy(), f.gt_depth[0].copy()
    cfg = AugmentConfig(crop=(48, 64), hflip=0.0, depth_noise=1.0, max_holes=3,
                        max_hole_px=12, brightness=0.0, contrast=0.0, saturation=0.0)
    holes = []
    for seed in range(8):
        _, d, g, _ = augment_sample(f.rgb[0], f.depth[0], f.gt_depth[0], f.K[0],
                                    np.random.default_rng(seed), cfg)
        np.testing.assert_array_equal(g, gt)  # full-frame crop: ground truth untouched
        holes.append(((d == 0) & (depth > 0)).sum())
        noisy = (d > 0) & (depth > 0)
        assert np.abs(d - depth)[noisy].max() > 0  # axial noise was added
    assert max(holes) > 0
    np.testing.assert_array_equal(f.depth[0], depth)
    np.testing.assert_array_equal(f.gt_depth[0], gt)


def test_augment_rejects_a_crop_larger_than_the_frame(tiny_frames):
    f = tiny_frames
    with pytest.raises(TrainingDataError, match=r"crop \(64, 64\) larger than the frame 48x64"):
        augment_sample(f.rgb[0], f.depth[0], f.gt_depth[0], f.K[0],
                       np.random.default_rng(0), AugmentConfig(crop=(64, 64)))


def test_real_spec_parse_and_name():
    spec = RealSpec.parse("/data/7scenes/redkitchen_first1000@0:600", every=4, window=10)
    assert (spec.path, spec.first, spec.stop, spec.every, spec.window) == (
        "/data/7scenes/redkitchen_first1000", 0, 600, 4, 10)
    assert spec.name == "redkitchen_first1000_0-600_every4_w10"
    for bad in ("/data/seq", "/data/seq@0", "/data/seq@a:b"):
        with pytest.raises(TrainingDataError, match="expected PATH@FIRST:STOP"):
            RealSpec.parse(bad)
    with pytest.raises(TrainingDataError, match="need 0 <= FIRST < STOP"):
        RealSpec.parse("/data/seq@10:10")


def test_data_splits_use_disjoint_seeds():
    train, val, test = set(TRAIN_DATA.seeds), set(VAL_DATA.seeds), set(TEST_DATA.seeds)
    assert not (train & val or train & test or val & test)
    assert set(CHECK_DATA.seeds) <= val
    assert DataSpec(seeds=(1,), frames=5).folder_name(7) == "seed7_f5_fps3_320x240"


def test_module_imports_no_torch():
    code = ("import sys, datasets.training_frames; "
            "sys.exit(1 if 'torch' in sys.modules else 0)")
    repo = Path(__file__).resolve().parents[2]
    assert subprocess.run([sys.executable, "-c", code], cwd=repo).returncode == 0
