"""Pseudo ground truth (TSDF fusion + ray casting) against the synthetic generator's truth."""

from __future__ import annotations

import cv2
import numpy as np
import open3d as o3d
import pytest
from scipy.spatial.transform import Rotation

from datasets import pseudo_gt
from datasets.errors import DatasetError
from datasets.synthetic import SyntheticConfig, generate_sequence
from datasets.tum import TumSequence, read_file_list

TUM_DEPTH_SCALE = 5000.0


@pytest.fixture(scope="module")
def synthetic_seq(tmp_path_factory):
    out = tmp_path_factory.mktemp("pseudo_gt") / "seq"
    generate_sequence(out, frames=10, seed=3, config=SyntheticConfig(width=160, height=120))
    return out


def _plane_mesh(z: float, half: float = 50.0) -> o3d.geometry.TriangleMesh:
    v = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]])
    return o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v),
                                     o3d.utility.Vector3iVector(np.array([[0, 1, 2], [0, 2, 3]])))


def test_render_depth_matches_analytic_plane():
    # Camera 1 m above the world origin looking at the plane z = 3 with a tilt: the
    # z-depth of pixel (u, v) is (3 - t_z) / (R d_c)_z for d_c = K^-1 [u, v, 1].
    K = np.array([[100.0, 0, 39.5], [0, 100.0, 29.5], [0, 0, 1]])
    T_w_c = np.eye(4)
    T_w_c[:3, :3] = Rotation.from_euler("xy", [0.2, -0.15]).as_matrix()
    T_w_c[:3, 3] = [0.3, -0.2, 1.0]
    depth = pseudo_gt.render_depth(_plane_mesh(3.0), K, T_w_c, 80, 60)
    u, v = np.meshgrid(np.arange(80.0), np.arange(60.0))
    d_c = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    expected = (3.0 - 1.0) / (d_c @ T_w_c[:3, :3].T)[..., 2]
    assert depth.shape == (60, 80) and depth.dtype == np.float32
    np.testing.assert_allclose(depth, expected, rtol=1e-5)
    # Looking away from the plane: no hit, depth 0.
    T_away = T_w_c.copy()
    T_away[:3, :3] = Rotation.from_euler("x", np.pi).as_matrix()
    assert not pseudo_gt.render_depth(_plane_mesh(3.0), K, T_away, 80, 60).any()


def test_fused_depth_matches_synthetic_ground_truth(synthetic_seq):
    seq = TumSequence(synthetic_seq)
    frames = list(seq)
    poses = pseudo_gt.poses_at_depth_time(seq)
    assert all(p is not None for p in poses)
    # The synthetic room is larger than fr1's desk scenes: keep depth up to 6 m.
    mesh = pseudo_gt.fuse_tsdf(frames, voxel=0.01, sdf_trunc=0.04, depth_trunc=6.0, T_w_c=poses)
    scene = pseudo_gt.make_scene(mesh)
    stamps, files = read_file_list(synthetic_seq / "gt_depth.txt")
    gt_files = {f"{t:.6f}": synthetic_seq / f for t, f in zip(stamps, files)}
    errors, covered, gt_valid = [], 0, 0
    for frame, T_w_c in zip(frames, poses):
        gt = cv2.imread(str(gt_files[f"{frame.depth_timestamp:.6f}"]), cv2.IMREAD_UNCHANGED)
        gt = gt.astype(np.float32) / TUM_DEPTH_SCALE
        pseudo = pseudo_gt.render_depth(scene, frame.K, T_w_c, frame.width, frame.height)
        both = (pseudo > 0) & (gt > 0)
        errors.append(np.abs(pseudo - gt)[both])
        covered += int(both.sum())
        gt_valid += int((gt > 0).sum())
    err = np.concatenate(errors)
    assert np.median(err) < 0.015
    assert covered / gt_valid > 0.8
    # Fusion must beat a single noisy frame, or the test would pass on the sensor alone.
    sensor = frames[0].depth
    gt0 = cv2.imread(str(gt_files[f"{frames[0].depth_timestamp:.6f}"]),
                     cv2.IMREAD_UNCHANGED).astype(np.float32) / TUM_DEPTH_SCALE
    ok = (sensor > 0) & (gt0 > 0)
    assert np.median(err) < np.median(np.abs(sensor - gt0)[ok])


def test_wrong_pose_breaks_agreement(synthetic_seq):
    # The check above can fail: render with a pose shifted by 10 cm and the error grows.
    seq = TumSequence(synthetic_seq, max_frames=4)
    frames = list(seq)
    poses = pseudo_gt.poses_at_depth_time(seq)
    mesh = pseudo_gt.fuse_tsdf(frames, depth_trunc=6.0, T_w_c=poses)
    shifted = poses[0].copy()
    shifted[:3, 3] += poses[0][:3, :3] @ np.array([0.0, 0.0, 0.1])
    good = pseudo_gt.render_depth(mesh, frames[0].K, poses[0], 160, 120)
    bad = pseudo_gt.render_depth(mesh, frames[0].K, shifted, 160, 120)
    both = (good > 0) & (bad > 0)
    assert np.median(np.abs(good - bad)[both]) > 0.05


def test_fuse_tsdf_rejects_bad_input(synthetic_seq):
    frames = list(TumSequence(synthetic_seq, max_frames=2))
    with pytest.raises(DatasetError, match="voxel"):
        pseudo_gt.fuse_tsdf(frames, voxel=0.0)
    with pytest.raises(DatasetError, match="one pose per frame"):
        pseudo_gt.fuse_tsdf(frames, T_w_c=[np.eye(4)])
    with pytest.raises(DatasetError, match="no frame with a pose"):
        pseudo_gt.fuse_tsdf(frames, T_w_c=[None, None])


def test_real_rpy_pseudo_gt_covers_frame(rpy_dir):
    seq = TumSequence(rpy_dir, undistort=True, resize=(320, 240), max_frames=20)
    frames = list(seq)
    poses = pseudo_gt.poses_at_depth_time(seq)
    mesh = pseudo_gt.fuse_tsdf(frames, T_w_c=poses)
    pseudo = pseudo_gt.render_depth(mesh, frames[10].K, poses[10], 320, 240)
    sensor = frames[10].depth
    both = (pseudo > 0) & (sensor > 0) & (sensor < pseudo_gt.DEPTH_TRUNC)
    assert both.mean() > 0.5
    # Same sensor, so they agree closely where both exist (a few cm at edges).
    assert np.median(np.abs(pseudo - sensor)[both]) < 0.02
