"""Pseudo ground truth (TSDF fusion + ray casting) against the synthetic generator's truth."""

from __future__ import annotations

import cv2
import numpy as np
import open3d as o3d
import pytest
from scipy.spatial.transform import Rotation

from datasets import pseudo_gt
from datasets.errors import DatasetError
from datasets.seven_scenes import SevenScenesSequence
from datasets.synthetic import SyntheticConfig, generate_sequence
from datasets.tum import TumSequence, read_file_list
from tests.datasets.test_seven_scenes import SIZE, make_seven_scenes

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


# --------------------------------------------------------------------------- leave-window-out

# m: walls z = +2.003 and z = -1.497 of the two-wall scene; off the 1 cm voxel grid, as a
# plane exactly on voxel centres has SDF 0 there and marching cubes leaves holes.
WALL_FRONT, WALL_BACK = 2.003, 1.497
BACKWARD = (4, 5, 6)  # the only frames of the two-wall scene that face the back wall


def _two_wall_folder(root):
    """10 frames of a 7-Scenes folder (64x48, f = 100 px, so a pixel spans 2 cm, about
    the voxel: much coarser depth samples leave the TSDF holey): frames 4-6 look down -z
    at the back wall 1.497 m away, the others down +z at the front wall 2.003 m away;
    cameras move 1 cm along x per frame, so each wall is seen only by its own group."""
    w, h = SIZE
    poses = np.tile(np.eye(4), (10, 1, 1))
    poses[:, 0, 3] = 0.01 * np.arange(10)
    for k in BACKWARD:
        poses[k, :3, :3] = np.diag([-1.0, 1.0, -1.0])  # rotation by pi about y
    depth = {k: WALL_BACK if k in BACKWARD else WALL_FRONT for k in range(10)}
    return make_seven_scenes(root, 10, poses=poses, name="walls",
                             intrinsics=f"100 0 {(w - 1) / 2}\n0 100 {(h - 1) / 2}\n0 0 1\n",
                             depth_mm=lambda k: np.full((h, w), round(depth[k] * 1000), np.uint16))


@pytest.fixture(scope="module")
def walls(tmp_path_factory):
    return SevenScenesSequence(_two_wall_folder(tmp_path_factory.mktemp("walls")))


def _coverage(label):
    return float((label > 0).mean())


def test_seven_scenes_depth_time_poses_are_the_frame_poses(walls):
    poses = pseudo_gt.poses_at_depth_time(walls)
    for frame, pose in zip(walls, poses):
        np.testing.assert_array_equal(pose, frame.T_w_c)


def test_leave_window_out_excludes_the_window(walls):
    common = dict(fuse_stride=1, block=1)
    # Without exclusion the back-facing frame 5 is labelled from its own depth...
    mesh = pseudo_gt.fuse_tsdf(list(walls))
    alone = pseudo_gt.render_depth(mesh, walls.K, walls[5].T_w_c, *walls.camera.width_height)
    assert _coverage(alone) > 0.8
    # ...window 0 still excludes frame 5 itself, but frames 4 and 6 see the same wall,
    labels = pseudo_gt.leave_window_out_depth(walls, [5], window=0, **common)
    assert _coverage(labels[5]) > 0.8
    assert np.median(np.abs(labels[5][labels[5] > 0] - WALL_BACK)) < 0.005
    # ...and window 1 removes them too: no fused frame saw the back wall, no label.
    labels = pseudo_gt.leave_window_out_depth(walls, [5, 2], window=1, **common)
    assert _coverage(labels[5]) == 0.0
    assert labels[5].shape == (SIZE[1], SIZE[0]) and labels[5].dtype == np.float32
    # A front-facing target keeps its label from the other front-facing frames.
    assert _coverage(labels[2]) > 0.8
    assert np.median(np.abs(labels[2][labels[2] > 0] - WALL_FRONT)) < 0.005


def test_leave_window_out_label_does_not_depend_on_the_targets_depth(walls, tmp_path):
    # Rewrite frame 5's depth (1.497 m -> 1.2 m): its window-0 label must not change.
    changed = _two_wall_folder(tmp_path)
    cv2.imwrite(str(changed / "frame-000005.depth.png"), np.full((SIZE[1], SIZE[0]), 1200,
                                                                  np.uint16))
    before = pseudo_gt.leave_window_out_depth(walls, [5], window=0, fuse_stride=1, block=1)
    after = pseudo_gt.leave_window_out_depth(SevenScenesSequence(changed), [5], window=0,
                                             fuse_stride=1, block=1)
    assert _coverage(before[5]) > 0.8
    np.testing.assert_array_equal(after[5], before[5])


def test_leave_window_out_blocks_exclude_the_whole_block(walls):
    # One TSDF for targets 4-6 excludes all three: none of the back-wall views is fused.
    labels = pseudo_gt.leave_window_out_depth(walls, [6, 4, 5], window=0, fuse_stride=1,
                                              block=3)
    assert sorted(labels) == [4, 5, 6]
    assert all(_coverage(labels[k]) == 0.0 for k in BACKWARD)
    # One TSDF per target (block 1) labels each from the other two.
    labels = pseudo_gt.leave_window_out_depth(walls, BACKWARD, window=0, fuse_stride=1, block=1)
    assert all(_coverage(labels[k]) > 0.8 for k in BACKWARD)
    assert pseudo_gt.target_blocks([9, 0, 1, 2, 5, 3], 3) == [[0, 1, 2], [3, 5], [9]]
    assert pseudo_gt.fused_for_block([3, 5], window=1, fuse_stride=2,
                                     fuse_range=(0, 10)) == [0, 8]


def test_leave_window_out_fuses_only_the_fuse_range(walls):
    # Target 8 (front wall), window 3: frames 5-9 are excluded. With fuse_range [4, 10)
    # only frame 4 (back wall) may be fused, so frames 0-3 must not leak in.
    seen = []
    labels = pseudo_gt.leave_window_out_depth(walls, [8], window=3, fuse_stride=1,
                                              fuse_range=(4, 10),
                                              progress=lambda d, n: seen.append((d, n)))
    assert _coverage(labels[8]) == 0.0 and seen == [(1, 1)]
    labels = pseudo_gt.leave_window_out_depth(walls, [8], window=3, fuse_stride=1)
    assert _coverage(labels[8]) > 0.8


def test_leave_window_out_rejects_bad_input(walls):
    lwo = pseudo_gt.leave_window_out_depth
    with pytest.raises(DatasetError, match="lie outside fuse_range"):
        lwo(walls, [2, 8], fuse_range=(4, 10))
    with pytest.raises(DatasetError, match="out of range for 10 frames"):
        lwo(walls, [10])
    with pytest.raises(DatasetError, match="window must be an integer >= 0"):
        lwo(walls, [1], window=-1)
    with pytest.raises(DatasetError, match="fuse_stride"):
        lwo(walls, [1], fuse_stride=0)
    with pytest.raises(DatasetError, match="fuse_range must satisfy"):
        lwo(walls, [1], fuse_range=(5, 11))
    with pytest.raises(DatasetError, match="one pose per frame"):
        lwo(walls, [1], T_w_c=[np.eye(4)])
    with pytest.raises(DatasetError, match="voxel"):
        lwo(walls, [1], voxel=0.0)


def test_leave_window_out_label_matches_synthetic_truth(synthetic_seq):
    # Frame 5 of the 10-frame synthetic sequence, labelled without frames 4-6.
    seq = TumSequence(synthetic_seq)
    labels = pseudo_gt.leave_window_out_depth(seq, [5], window=1, fuse_stride=1, block=1,
                                              depth_trunc=6.0)
    stamps, files = read_file_list(synthetic_seq / "gt_depth.txt")
    gt_file = dict(zip((f"{t:.6f}" for t in stamps), files))[f"{seq.depth_timestamps[5]:.6f}"]
    gt = cv2.imread(str(synthetic_seq / gt_file), cv2.IMREAD_UNCHANGED) / TUM_DEPTH_SCALE
    both = (labels[5] > 0) & (gt > 0)
    assert both.sum() / (gt > 0).sum() > 0.7
    assert np.median(np.abs(labels[5] - gt)[both]) < 0.015


def test_real_seven_scenes_leave_window_out_labels(seven_scenes_dir):
    redkitchen_dir = seven_scenes_dir
    # Training-range labels of two frames at 160x120, fused from every 15th frame of
    # frames 0-299 outside +-15 frames of them.
    seq = SevenScenesSequence(redkitchen_dir, resize=(160, 120), max_frames=300)
    labels = pseudo_gt.leave_window_out_depth(seq, [100, 200], fuse_stride=15, block=1,
                                              fuse_range=(0, 300))
    for k, label in labels.items():
        sensor = seq[k].depth
        valid = (sensor > 0) & (sensor < pseudo_gt.DEPTH_TRUNC)
        both = valid & (label > 0)
        assert both.sum() / valid.sum() > 0.5, k
        assert np.median(np.abs(label - sensor)[both]) < 0.03, k
