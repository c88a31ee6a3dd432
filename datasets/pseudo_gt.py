"""Pseudo-ground-truth depth for real RGB-D sequences: TSDF fusion, then ray casting.

Works on any sequence reader of ``datasets`` (TUM RGB-D or 7-Scenes, see
``datasets.sequence.RgbdSequence``) that has ground-truth poses.

Real sequences have no ground-truth depth, only sensor depth and ground-truth poses. Fusing
the sensor depth of many views with the ground-truth poses in a TSDF volume (Curless and
Levoy, SIGGRAPH 1996; KinectFusion, Newcombe et al., ISMAR 2011) averages out per-frame
noise and fills per-frame holes with what other views saw; rendering the fused surface back
into each camera gives a per-frame depth map to score predictions against.

Limits (the fused surface is not independent of the sensor): it inherits the sensor's
systematic biases (depth scale, multipath, missing glass), it has holes where no view saw
the surface, and the truncated SDF rounds thin structures and depth edges over about
``sdf_trunc``. Evaluate only where ``render_depth`` returns a hit.

Leave-window-out labels (``leave_window_out_depth``): a frame's own sensor depth (and
that of its temporal neighbours, whose noise and holes are nearly the same) must not be
in the surface its label is rendered from, or a model trained to predict the label is
rewarded for copying the sensor. Each label is rendered from a TSDF that excludes every
frame within ``window`` frames of it.

Conventions: depth in metres along the optical axis (OpenCV camera axes, x right, y down,
z forward); ``T_w_c`` is camera-to-world (4, 4) float64; K maps camera points to pixels
whose integer coordinates are pixel centres.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Sequence
from typing import TYPE_CHECKING

import numpy as np
import open3d as o3d

from datasets.errors import DatasetError
from datasets.frame import Frame
from datasets.tum import interpolate_poses

if TYPE_CHECKING:
    from datasets.sequence import RgbdSequence

logger = logging.getLogger(__name__)

VOXEL = 0.01  # m, TSDF voxel edge
SDF_TRUNC = 0.04  # m, truncation distance of the signed distance
DEPTH_TRUNC = 3.0  # m, sensor depth beyond this is not integrated
# Leave-window-out defaults, in frames of a 30 Hz sequence (TUM and 7-Scenes are 30 Hz).
WINDOW = 15  # frames each side of a target that its TSDF never holds (0.5 s)
FUSE_STRIDE = 10  # fuse every 10th allowed frame (3 Hz; redkitchen moves ~7 cm per 10 frames)
BLOCK = 30  # consecutive targets sharing one TSDF (1 s; exclusion 0.5 - 1.5 s per side)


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


def poses_at_depth_time(
    seq: RgbdSequence, *, max_gap: float = 0.1
) -> list[np.ndarray | None]:
    """Ground-truth ``T_w_c`` of each frame's depth image, interpolated at its time stamp.

    TUM: ``Frame.T_w_c`` is the pose at the rgb time; depth is taken up to 20 ms apart,
    which at fr1_rpy's rotation rates is several pixels. Fuse and render depth at depth
    time. 7-Scenes: depth and rgb share the time stamp, which is a ground-truth sample, so
    this is the frame's own pose (``interpolate_poses`` returns samples exactly).

    Args:
        seq: a sequence reader with ``groundtruth`` and ``depth_timestamps``.
        max_gap: seconds, largest ground-truth interval that may be interpolated.

    Returns:
        one (4, 4) float64 camera-to-world pose per frame, None where the ground truth
        does not cover the depth time (see ``datasets.tum.interpolate_poses``).
    """
    if seq.groundtruth is None:
        raise DatasetError(f"{seq.name}: no ground-truth poses, cannot make pseudo ground truth")
    gt_t, gt_T = seq.groundtruth
    poses, ok = interpolate_poses(gt_t, gt_T, np.asarray(seq.depth_timestamps), max_gap=max_gap)
    return [poses[k].copy() if ok[k] else None for k in range(len(ok))]


def _check_lengths(voxel: float, sdf_trunc: float, depth_trunc: float) -> None:
    for name, value in (("voxel", voxel), ("sdf_trunc", sdf_trunc), ("depth_trunc", depth_trunc)):
        if not (np.isfinite(value) and value > 0):
            raise DatasetError(f"{name} must be a positive number of metres, got {value}")


class _Tsdf:
    """A projective TSDF (KinectFusion) on Open3D's voxel hash, fused one depth map at a time.

    Open3D 0.20's legacy ScalableTSDFVolume extracts nothing on this build (even for a
    fronto-parallel plane fused 5 times), so this uses the tensor VoxelBlockGrid.
    """

    def __init__(self, *, voxel: float, sdf_trunc: float, depth_trunc: float,
                 block_count: int = 50_000):
        _check_lengths(voxel, sdf_trunc, depth_trunc)
        self._grid = o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight"), attr_dtypes=(o3d.core.float32, o3d.core.float32),
            attr_channels=(1, 1), voxel_size=float(voxel), block_resolution=8,
            block_count=int(block_count), device=o3d.core.Device("CPU:0"))
        self._trunc_mult = float(sdf_trunc) / float(voxel)
        self._depth_trunc = float(depth_trunc)
        self.fused = 0

    def integrate(self, depth: np.ndarray, K: np.ndarray, T_w_c: np.ndarray) -> None:
        """Fuse (H, W) depth in metres (0/NaN = missing) seen with (3, 3) K at (4, 4) T_w_c."""
        K = o3d.core.Tensor(_check_K(K))
        depth = np.ascontiguousarray(depth, dtype=np.float32)
        depth = o3d.t.geometry.Image(o3d.core.Tensor(
            np.where(np.isfinite(depth), depth, np.float32(0.0))))
        extrinsic = o3d.core.Tensor(np.linalg.inv(T_w_c))  # world -> camera
        blocks = self._grid.compute_unique_block_coordinates(
            depth, K, extrinsic, depth_scale=1.0, depth_max=self._depth_trunc,
            trunc_voxel_multiplier=self._trunc_mult)
        self._grid.integrate(blocks, depth, K, extrinsic, depth_scale=1.0,
                             depth_max=self._depth_trunc, trunc_voxel_multiplier=self._trunc_mult)
        self.fused += 1

    def mesh(self, min_views: int = 1) -> o3d.geometry.TriangleMesh:
        """Legacy mesh of the zero level set (world frame, metres); each integration adds
        weight 1 to the voxels it touches, so ``min_views`` is a weight threshold."""
        return self._grid.extract_triangle_mesh(
            weight_threshold=float(min_views) - 0.5).to_legacy()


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
    tsdf = _Tsdf(voxel=voxel, sdf_trunc=sdf_trunc, depth_trunc=depth_trunc,
                 block_count=block_count)
    frames = list(frames)
    poses = [f.T_w_c for f in frames] if T_w_c is None else list(T_w_c)
    if len(poses) != len(frames):
        raise DatasetError(f"T_w_c: expected one pose per frame ({len(frames)}), got {len(poses)}")
    for frame, pose in zip(frames, poses):
        if pose is None:
            continue
        tsdf.integrate(frame.depth, frame.K, _check_pose(pose, f"frame {frame.index}"))
    if tsdf.fused == 0:
        raise DatasetError(f"no frame with a pose to fuse (of {len(frames)} frames)")
    mesh = tsdf.mesh(min_views)
    logger.info("fused %d frames: %d vertices, %d triangles", tsdf.fused, len(mesh.vertices),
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


# --------------------------------------------------------------------------- leave-window-out


def _index_list(values, count: int, what: str) -> list[int]:
    out = []
    for v in values:
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
            raise DatasetError(f"{what}: frame indices must be integers, got {v!r}")
        if not 0 <= int(v) < count:
            raise DatasetError(f"{what}: frame index {v} out of range for {count} frames")
        out.append(int(v))
    return sorted(set(out))


def _positive_int(name: str, value, minimum: int) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) \
            or int(value) < minimum:
        raise DatasetError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def target_blocks(targets: Sequence[int], block: int) -> list[list[int]]:
    """Group sorted frame indices into blocks: a block starts at its first target ``t0``
    and holds the targets ``< t0 + block``. Returns the blocks in order."""
    blocks: list[list[int]] = []
    for t in sorted(set(int(t) for t in targets)):
        if blocks and t < blocks[-1][0] + block:
            blocks[-1].append(t)
        else:
            blocks.append([t])
    return blocks


def fused_for_block(
    block_targets: Sequence[int], *, window: int, fuse_stride: int, fuse_range: tuple[int, int]
) -> list[int]:
    """Frames fused into the TSDF of one block of targets.

    Every ``fuse_stride``-th frame of ``range(*fuse_range)`` (counted from its start) that
    lies outside ``[min(block_targets) - window, max(block_targets) + window]``.
    """
    lo, hi = min(block_targets) - window, max(block_targets) + window
    return [k for k in range(fuse_range[0], fuse_range[1], fuse_stride) if not lo <= k <= hi]


def leave_window_out_depth(
    sequence: RgbdSequence,
    targets: Iterable[int],
    *,
    window: int = WINDOW,
    fuse_stride: int = FUSE_STRIDE,
    block: int = BLOCK,
    fuse_range: tuple[int, int] | None = None,
    voxel: float = VOXEL,
    sdf_trunc: float = SDF_TRUNC,
    depth_trunc: float = DEPTH_TRUNC,
    min_views: int = 1,
    T_w_c: Sequence[np.ndarray | None] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict[int, np.ndarray]:
    """Pseudo-ground-truth depth of ``targets``, each rendered from a TSDF without itself.

    A target frame t's label is ray-cast from a TSDF fused from frames k with
    ``|k - t| > window``, so no frame is its own label and neither are the neighbours
    whose sensor noise it shares. For efficiency the sorted targets are grouped into
    blocks of consecutive frames (``target_blocks``: a block spans at most ``block``
    frames) and one TSDF is built per block from every ``fuse_stride``-th frame of
    ``fuse_range`` outside ``[block_start - window, block_end + window]``
    (``fused_for_block``). The exclusion around a target is therefore ``window`` frames
    at least and ``window + block - 1`` at most each side; the cost is one TSDF per
    block, each fusing about ``len(fuse_range) / fuse_stride`` frames. Defaults at 30 Hz:
    window 15 frames (0.5 s), fuse_stride 10 (3 Hz), block 30 (1 s).

    Fused depth maps are read once and kept (``(H, W)`` float32 each, e.g. 30 MB for 100
    frames at 320x240); target images are not read (only their poses are used).

    Args:
        sequence: a sequence reader (``TumSequence``, ``SevenScenesSequence``) with ground
            truth; indices are positions in it (``Frame.index``), not file numbers.
        targets: frame indices to label.
        window: frames each side of a target excluded from its TSDF (>= 0; 0 excludes
            only the target).
        fuse_stride: fuse every ``fuse_stride``-th allowed frame (>= 1).
        block: at most this many consecutive frames of targets share a TSDF (>= 1).
        fuse_range: ``(start, stop)``, the half-open index range whose frames may be
            fused, e.g. ``(0, 700)`` for training labels and ``(700, 1000)`` for held-out
            labels of 7-Scenes; default the whole sequence. Every target must lie in it,
            so the labels of one range never contain depth from another.
        voxel, sdf_trunc, depth_trunc: metres, as in ``fuse_tsdf``.
        min_views: as in ``fuse_tsdf``.
        T_w_c: per-frame (4, 4) camera-to-world poses of the depth images; default
            ``poses_at_depth_time(sequence)``. Frames with None are neither fused nor
            labelled.
        progress: called as ``progress(done, total)`` after each target is rendered.

    Returns:
        target index -> (H, W) float32 depth, metres along the optical axis, of the
        sequence's camera (``sequence.camera``, after any resize); 0 where no fused
        surface was hit. A target whose TSDF has no frame to fuse (or no surface) gets
        all zeros, with a warning; a target without a pose is left out, with a warning.

    Raises:
        DatasetError: bad options, a target outside the sequence or ``fuse_range``, or a
            pose list of the wrong length.
    """
    n = len(sequence)
    window = _positive_int("window", window, 0)
    fuse_stride = _positive_int("fuse_stride", fuse_stride, 1)
    block = _positive_int("block", block, 1)
    _positive_int("min_views", min_views, 1)
    _check_lengths(voxel, sdf_trunc, depth_trunc)
    if fuse_range is None:
        fuse_range = (0, n)
    try:
        start, stop = (int(v) for v in fuse_range)
    except (TypeError, ValueError):
        raise DatasetError(f"fuse_range must be (start, stop), got {fuse_range!r}") from None
    if not 0 <= start < stop <= n:
        raise DatasetError(
            f"fuse_range must satisfy 0 <= start < stop <= {n} (frames), got {fuse_range!r}")
    targets = _index_list(targets, n, "targets")
    outside = [t for t in targets if not start <= t < stop]
    if outside:
        raise DatasetError(
            f"targets {outside[:5]}{'...' if len(outside) > 5 else ''} lie outside fuse_range "
            f"[{start}, {stop}): a range's labels are fused only from that range")
    poses = poses_at_depth_time(sequence) if T_w_c is None else list(T_w_c)
    if len(poses) != n:
        raise DatasetError(f"T_w_c: expected one pose per frame ({n}), got {len(poses)}")
    missing = [t for t in targets if poses[t] is None]
    if missing:
        logger.warning("%s: %d targets have no pose and get no label (first: %d)",
                       sequence.name, len(missing), missing[0])
        targets = [t for t in targets if poses[t] is not None]

    K = np.asarray(sequence.K, dtype=np.float64)
    width, height = sequence.camera.width_height
    depth_cache: dict[int, np.ndarray] = {}
    labels: dict[int, np.ndarray] = {}
    blocks = target_blocks(targets, block)
    for block_targets in blocks:
        fused = [k for k in fused_for_block(block_targets, window=window,
                                            fuse_stride=fuse_stride, fuse_range=(start, stop))
                 if poses[k] is not None]
        scene = None
        if fused:
            tsdf = _Tsdf(voxel=voxel, sdf_trunc=sdf_trunc, depth_trunc=depth_trunc)
            for k in fused:
                if k not in depth_cache:
                    depth_cache[k] = sequence[k].depth
                tsdf.integrate(depth_cache[k], K, _check_pose(poses[k], f"frame {k}"))
            mesh = tsdf.mesh(min_views)
            if len(mesh.triangles):
                scene = make_scene(mesh)
        if scene is None:
            logger.warning("%s: targets %d-%d: no surface from the %d frames allowed to fuse; "
                           "their labels are empty", sequence.name, block_targets[0],
                           block_targets[-1], len(fused))
        logger.debug("%s: targets %d-%d from %d fused frames", sequence.name, block_targets[0],
                     block_targets[-1], len(fused))
        for t in block_targets:
            labels[t] = (render_depth(scene, K, poses[t], width, height) if scene is not None
                         else np.zeros((height, width), np.float32))
            if progress is not None:
                progress(len(labels), len(targets))
    logger.info("%s: %d leave-window-out labels from %d TSDFs (window %d, fuse_stride %d, "
                "block %d)", sequence.name, len(labels), len(blocks), window, fuse_stride, block)
    return labels
