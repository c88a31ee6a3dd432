"""Pseudo-ground-truth depth for real RGB-D sequences: TSDF fusion, then ray casting.

Real sequences have no ground-truth depth, only sensor depth and ground-truth poses. Fusing
the sensor depth of many views with the ground-truth poses in a TSDF volume (Curless and
Levoy, SIGGRAPH 1996; KinectFusion, Newcombe et al., ISMAR 2011) averages out per-frame
noise and fills per-frame holes with what other views saw; rendering the fused surface back
into each camera gives a per-frame depth map to score predictions against.

Limits (the fused surface is not independent of the sensor): it inherits the sensor's
systematic biases (depth scale, multipath, missing glass), it has holes where no view saw
the surface, and the truncated SDF rounds thin structures and depth edges over about
``sdf_trunc``. Evaluate only where ``render_depth`` returns a hit.

Conventions: depth in metres along the optical axis (OpenCV camera axes, x right, y down,
z forward); ``T_w_c`` is camera-to-world (4, 4) float64; K maps camera points to pixels
whose integer coordinates are pixel centres.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Sequence

import numpy as np
import open3d as o3d

from datasets.errors import DatasetError
from datasets.frame import Frame
from datasets.tum import TumSequence, interpolate_poses

logger = logging.getLogger(__name__)

VOXEL = 0.01  # m, TSDF voxel edge
SDF_TRUNC = 0.04  # m, truncation distance of the signed distance
DEPTH_TRUNC = 3.0  # m, sensor depth beyond this is not integrated


def _check_pose(T_w_c: np.ndarray, what: str) -> np.ndarray:
    T = np.asarray(T_w_c, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise DatasetError(f"{what}: expected a finite (4, 4) T_w_c, got shape {T.shape}")
    return T


def _check_K(K: np.ndarray) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise DatasetError(f"K: expected finite (3, 3) intrinsics with fx, fy > 0, got {K}")
    return K


def poses_at_depth_time(seq: TumSequence, *, max_gap: float = 0.1) -> list[np.ndarray | None]:
    """Ground-truth ``T_w_c`` of each frame's depth image, interpolated at its time stamp.

    ``Frame.T_w_c`` is the pose at the rgb time; depth is taken up to 20 ms apart, which
    at fr1_rpy's rotation rates is several pixels. Fuse and render depth at depth time.

    Returns:
        one (4, 4) float64 camera-to-world pose per frame, None where the ground truth
        does not cover the depth time (see ``datasets.tum.interpolate_poses``).
    """
    if seq.groundtruth is None:
        raise DatasetError(f"{seq.name}: no groundtruth.txt, cannot make pseudo ground truth")
    gt_t, gt_T = seq.groundtruth
    poses, ok = interpolate_poses(gt_t, gt_T, np.asarray(seq.depth_timestamps), max_gap=max_gap)
    return [poses[k].copy() if ok[k] else None for k in range(len(ok))]


def fuse_tsdf(
    frames: Iterable[Frame],
    *,
    voxel: float = VOXEL,
    sdf_trunc: float = SDF_TRUNC,
    depth_trunc: float = DEPTH_TRUNC,
    T_w_c: Sequence[np.ndarray | None] | None = None,
    min_views: int = 1,
    block_count: int = 50_000,
) -> o3d.geometry.TriangleMesh:
    """Fuse sensor depth with known poses into a TSDF volume and extract its surface.

    Args:
        frames: frames whose ``depth`` ((H, W) float32 m, 0 = missing) and ``K`` are used;
            ``rgb`` is ignored (no colour is fused).
        voxel: m, voxel edge of the TSDF grid (``open3d.t.geometry.VoxelBlockGrid``).
        sdf_trunc: m, SDF truncation distance (smooths about this much at depth edges).
        depth_trunc: m, depth beyond this is ignored.
        T_w_c: per-frame camera-to-world poses of the depth images, e.g. from
            ``poses_at_depth_time``; default each frame's ``T_w_c``. Frames whose pose is
            None are skipped.
        min_views: a voxel needs at least this many integrations to be on the surface.
        block_count: initial number of 8^3-voxel blocks of the hash map.

    Returns:
        legacy ``open3d.geometry.TriangleMesh`` of the zero level set, world frame, metres.

    Raises:
        DatasetError: bad parameters, a pose list of the wrong length, or no frame fused.
    """
    for name, value in (("voxel", voxel), ("sdf_trunc", sdf_trunc), ("depth_trunc", depth_trunc)):
        if not (np.isfinite(value) and value > 0):
            raise DatasetError(f"{name} must be a positive number of metres, got {value}")
    frames = list(frames)
    poses = [f.T_w_c for f in frames] if T_w_c is None else list(T_w_c)
    if len(poses) != len(frames):
        raise DatasetError(f"T_w_c: expected one pose per frame ({len(frames)}), got {len(poses)}")
    # Open3D 0.20's legacy ScalableTSDFVolume extracts nothing on this build (even for a
    # fronto-parallel plane fused 5 times), so fuse with the tensor VoxelBlockGrid, the
    # same projective TSDF (KinectFusion) on a voxel hash.
    device = o3d.core.Device("CPU:0")
    grid = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight"), attr_dtypes=(o3d.core.float32, o3d.core.float32),
        attr_channels=(1, 1), voxel_size=float(voxel), block_resolution=8,
        block_count=block_count, device=device)
    trunc_mult = float(sdf_trunc) / float(voxel)
    fused = 0
    for frame, pose in zip(frames, poses):
        if pose is None:
            continue
        T = _check_pose(pose, f"frame {frame.index}")
        K = o3d.core.Tensor(_check_K(frame.K))
        depth = np.ascontiguousarray(frame.depth, dtype=np.float32)
        depth = o3d.t.geometry.Image(o3d.core.Tensor(
            np.where(np.isfinite(depth), depth, np.float32(0.0))))
        extrinsic = o3d.core.Tensor(np.linalg.inv(T))  # world -> camera
        blocks = grid.compute_unique_block_coordinates(
            depth, K, extrinsic, depth_scale=1.0, depth_max=float(depth_trunc),
            trunc_voxel_multiplier=trunc_mult)
        grid.integrate(blocks, depth, K, extrinsic, depth_scale=1.0,
                       depth_max=float(depth_trunc), trunc_voxel_multiplier=trunc_mult)
        fused += 1
    if fused == 0:
        raise DatasetError(f"no frame with a pose to fuse (of {len(frames)} frames)")
    # Each integration adds weight 1 to the voxels it touches.
    mesh = grid.extract_triangle_mesh(weight_threshold=float(min_views) - 0.5).to_legacy()
    logger.info("fused %d frames: %d vertices, %d triangles", fused, len(mesh.vertices),
                len(mesh.triangles))
    return mesh


def make_scene(mesh: o3d.geometry.TriangleMesh) -> o3d.t.geometry.RaycastingScene:
    """A ``RaycastingScene`` holding ``mesh``; build once to render many frames."""
    if len(mesh.triangles) == 0:
        raise DatasetError("mesh has no triangles (nothing was fused?)")
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return scene


def render_depth(
    mesh: o3d.geometry.TriangleMesh | o3d.t.geometry.RaycastingScene,
    K: np.ndarray,
    T_w_c: np.ndarray,
    width: int,
    height: int,
) -> np.ndarray:
    """Ray-cast the first surface of ``mesh`` into a pinhole camera.

    The ray of pixel (u, v) is d_c = K^-1 [u, v, 1]^T, not normalised, so d_c,z = 1 and
    the z-depth of a hit is t_hit * d_c,z = t_hit.

    Args:
        mesh: world-frame mesh (metres), or a scene from ``make_scene``.
        K: (3, 3) intrinsics of the rendered image.
        T_w_c: (4, 4) float64 camera-to-world pose.
        width, height: image size in pixels.

    Returns:
        (height, width) float32 depth, metres along the optical axis; 0 where no hit.
    """
    K = _check_K(K)
    T = _check_pose(T_w_c, "render_depth")
    if int(width) <= 0 or int(height) <= 0:
        raise DatasetError(f"image size must be positive, got {width}x{height}")
    scene = mesh if isinstance(mesh, o3d.t.geometry.RaycastingScene) else make_scene(mesh)
    u, v = np.meshgrid(np.arange(int(width), dtype=np.float64),
                       np.arange(int(height), dtype=np.float64))
    pix = np.stack([u, v, np.ones_like(u)], axis=-1).reshape(-1, 3)
    d_c = pix @ np.linalg.inv(K).T
    d_w = d_c @ T[:3, :3].T
    origin = np.broadcast_to(T[:3, 3], d_w.shape)
    rays = np.concatenate([origin, d_w], axis=1).astype(np.float32)
    t_hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)
    z = t_hit * d_c[:, 2]
    z = np.where(np.isfinite(z) & (z > 0), z, 0.0)
    return z.reshape(int(height), int(width)).astype(np.float32)
