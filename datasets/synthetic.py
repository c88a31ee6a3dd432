"""Synthetic TUM-style RGB-D sequences: a procedural room, a hand-held path, a Kinect model.

``generate_sequence`` writes a folder that ``datasets.tum.TumSequence`` reads unchanged::

    OUT_DIR/
      rgb/<t>.png         8-bit RGB (stored BGR, as cv2 writes), at the rgb time stamps
      depth/<t>.png       16-bit Kinect-like depth, 5000 units per metre, 0 = missing
      gt_depth/<t>.png    16-bit ground-truth depth (first surface, transparent ones
                          included), 5000 per metre, same time stamps as depth/
      masks/<t>.png       8-bit ``synthetic_scene.Material`` id of the first surface, per
                          depth pixel (``GLASS`` marks transparent objects)
      rgb.txt depth.txt gt_depth.txt masks.txt   TUM lists (3 comment lines, then
                          ``timestamp filename``)
      groundtruth.txt     ``t tx ty tz qx qy qz qw`` at 100 Hz, T_w_c, world z up
      camera.yaml         fx fy cx cy width height dist depth_scale
      synthetic.yaml      seed, configuration and the material legend

Clocks: rgb frames at ``i / fps`` (plus +-0.5 ms jitter); depth on its own clock
``depth_clock_offset_s`` later with +-``clock_jitter_s`` jitter; each image is rendered at
the pose of its own time stamp, so rgb and depth of a pair are a few ms apart, as in TUM.

Interrupted runs: the lists are appended only after a frame's images are on disk, and the
pose file is complete before the first frame, so a partial folder is a readable prefix.

Command line: ``trust3r-synthetic OUT_DIR --frames N --seed S [--width W --height H --fps F
--no-sensor-noise --overwrite]`` (``trust3r_cli.main_synthetic``; also ``python -m
datasets.synthetic``).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import shutil
import sys
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import yaml

from datasets import tum
from datasets.atomic_file import atomic_write_text
from datasets.camera import TUM_DEFAULT_INTRINSICS, TUM_DEPTH_SCALE, CameraIntrinsics
from datasets.errors import DatasetError
from datasets.limits import MAX_SYNTHETIC_FRAMES
from datasets.sensor_model import KinectConfig, kinect_axial_sigma, simulate_kinect_depth
from datasets.synthetic_scene import (
    CameraTrajectory,
    Material,
    RenderConfig,
    Room,
    SceneConfig,
    SceneRenderer,
    TrajectoryConfig,
    build_room,
    make_trajectory,
)

logger = logging.getLogger(__name__)

# TUM-like colour camera of a 640 x 480 Kinect (the ROS default of the TUM benchmark).
BASE_CAMERA = TUM_DEFAULT_INTRINSICS

_LISTS = {  # list file -> (image folder, first header line)
    "rgb.txt": ("rgb", "# color images"),
    "depth.txt": ("depth", "# depth maps"),
    "gt_depth.txt": ("gt_depth", "# ground-truth depth maps (first surface, 5000 per metre)"),
    "masks.txt": ("masks", "# material masks (uint8 datasets.synthetic_scene.Material ids)"),
}
_OWNED_FILES = (*_LISTS, "groundtruth.txt", tum.CAMERA_FILE, "synthetic.yaml")
_MAX_DEPTH_M = 65535 / TUM_DEPTH_SCALE  # 13.1 m, the largest 16-bit depth
MIN_SIDE, MAX_SIDE = 16, 4096  # image width / height bounds, pixels


@dataclass(frozen=True)
class SyntheticConfig:
    """Everything that defines a synthetic sequence besides the seed and the frame count.

    Attributes:
        width, height: image size, pixels; intrinsics are ``BASE_CAMERA`` scaled to it.
        fps: rgb frame rate, Hz.
        start_time_s: time stamp of frame 0, seconds (TUM stamps are Unix times).
        depth_clock_offset_s: depth clock minus rgb clock, seconds.
        clock_jitter_s: half-width of the uniform jitter of depth stamps, seconds.
        gt_rate_hz: rate of groundtruth.txt (TUM's motion capture runs at 100 Hz).
        sensor_noise: False writes the ground-truth depth as the sensor depth.
        png_compression: cv2 PNG compression level 0-9 (1: fast, files ~1.3x larger).
        write_threads: background threads writing PNGs (0: write in the calling thread).
        parallel_depth: render each frame's depth view in a worker thread while the
            colour view renders in the caller (Open3D and numpy release the GIL); helps
            with idle cores, hurts on a busy 2-core machine (Open3D already threads).
        scene, trajectory, sensor, render: the parts' own configurations.
    """

    width: int = 640
    height: int = 480
    fps: float = 30.0
    start_time_s: float = 1_700_000_000.0
    depth_clock_offset_s: float = 0.004
    clock_jitter_s: float = 0.002
    gt_rate_hz: float = 100.0
    sensor_noise: bool = True
    png_compression: int = 1
    write_threads: int = 1
    parallel_depth: bool = True
    scene: SceneConfig = field(default_factory=SceneConfig)
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    sensor: KinectConfig = field(default_factory=KinectConfig)
    render: RenderConfig = field(default_factory=RenderConfig)

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise DatasetError(f"SyntheticConfig.{name} must be an integer, got {value!r}")
        if not (MIN_SIDE <= self.width <= MAX_SIDE and MIN_SIDE <= self.height <= MAX_SIDE):
            # The renderer holds several float images of this size per frame: 100000 x 100000
            # would ask for terabytes before failing.
            raise DatasetError(f"SyntheticConfig: image must be between {MIN_SIDE}x{MIN_SIDE} "
                               f"and {MAX_SIDE}x{MAX_SIDE} pixels, got {self.width}x{self.height}")
        if not 1.0 <= self.fps <= 120.0:
            raise DatasetError(f"SyntheticConfig.fps must be in [1, 120], got {self.fps}")
        # Stamps must stay ordered and pairs within TUM's 0.02 s association window.
        if not 0.0 <= self.clock_jitter_s < 0.25 / self.fps:
            raise DatasetError("SyntheticConfig.clock_jitter_s must be in [0, 0.25 / fps), got "
                               f"{self.clock_jitter_s}")
        if abs(self.depth_clock_offset_s) + self.clock_jitter_s + 0.0005 >= tum.MAX_DIFFERENCE:
            raise DatasetError(
                "SyntheticConfig: |depth_clock_offset_s| + clock_jitter_s must stay under the "
                f"{tum.MAX_DIFFERENCE} s association window, got {self.depth_clock_offset_s} "
                f"and {self.clock_jitter_s}")
        if self.gt_rate_hz < 2.0 * self.fps and self.gt_rate_hz < 100.0:
            raise DatasetError(f"SyntheticConfig.gt_rate_hz must be >= min(100, 2 fps), got "
                               f"{self.gt_rate_hz}")
        if not 0 <= self.png_compression <= 9 or self.write_threads < 0:
            raise DatasetError("SyntheticConfig: png_compression must be 0-9 and write_threads "
                               f">= 0, got {self.png_compression} and {self.write_threads}")

    @property
    def camera(self) -> CameraIntrinsics:
        """Intrinsics of the rendered images (``BASE_CAMERA`` scaled, no distortion)."""
        return BASE_CAMERA.scaled(self.width, self.height)


@dataclass(frozen=True, eq=False)
class SequencePlan:
    """The deterministic part of a sequence: world, path and clocks (no images yet).

    Attributes:
        room: the drawn room.
        trajectory: camera path; ``trajectory.poses(t - start_time_s)`` gives ``T_w_c``.
        rgb_times, depth_times: (N,) float64 seconds, rounded to the 6 decimals written.
        gt_times: (M,) float64 seconds of groundtruth.txt, covering both clocks.
    """

    config: SyntheticConfig
    seed: int
    room: Room
    trajectory: CameraTrajectory
    rgb_times: np.ndarray
    depth_times: np.ndarray
    gt_times: np.ndarray

    def poses(self, times: np.ndarray) -> np.ndarray:
        """(N, 4, 4) float64 ``T_w_c`` at absolute times (N,) seconds."""
        return self.trajectory.poses(np.asarray(times, np.float64) - self.config.start_time_s)


# Independent random streams: changing how much one part draws never changes another.
_STREAM_ROOM, _STREAM_PATH, _STREAM_CLOCK, _STREAM_NOISE_GRID, _STREAM_FRAME = range(5)


def _rng(seed: int, stream: int, *extra: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), stream, *extra])


def plan_sequence(*, frames: int, seed: int, config: SyntheticConfig | None = None
                  ) -> SequencePlan:
    """Draw the room, the camera path and the time stamps of a sequence (no rendering)."""
    config = config or SyntheticConfig()
    if isinstance(frames, bool) or int(frames) != frames or frames < 1:
        raise DatasetError(f"frames must be a positive integer, got {frames!r}")
    if frames > MAX_SYNTHETIC_FRAMES:
        raise DatasetError(f"frames must be at most {MAX_SYNTHETIC_FRAMES}, got {frames}")
    if isinstance(seed, bool) or int(seed) != seed or seed < 0:
        raise DatasetError(f"seed must be a non-negative integer, got {seed!r}")
    frames, seed = int(frames), int(seed)
    room = build_room(config.scene, _rng(seed, _STREAM_ROOM))
    clock = _rng(seed, _STREAM_CLOCK)
    i = np.arange(frames, dtype=np.float64)
    rgb_rel = i / config.fps + clock.uniform(-0.0005, 0.0005, size=frames)
    depth_rel = rgb_rel + config.depth_clock_offset_s + clock.uniform(
        -config.clock_jitter_s, config.clock_jitter_s, size=frames)
    t0 = config.start_time_s
    rgb_times = np.round(t0 + rgb_rel, 6)
    depth_times = np.round(t0 + depth_rel, 6)
    first = min(rgb_times[0], depth_times[0]) - 0.05
    last = max(rgb_times[-1], depth_times[-1]) + 0.05
    k0, k1 = math.floor(first * config.gt_rate_hz), math.ceil(last * config.gt_rate_hz)
    gt_times = np.round(np.arange(k0, k1 + 1) / config.gt_rate_hz, 6)
    duration = max(rgb_rel[-1], depth_rel[-1])
    trajectory = make_trajectory(room, config.trajectory, _rng(seed, _STREAM_PATH),
                                 duration_s=float(duration))
    return SequencePlan(config, seed, room, trajectory, rgb_times, depth_times, gt_times)


def _depth_png(depth_m: np.ndarray) -> np.ndarray:
    """float32 metres (0 / inf / NaN = none) -> uint16 at 5000 units per metre."""
    ok = np.isfinite(depth_m) & (depth_m > 0.0) & (depth_m <= _MAX_DEPTH_M)
    return np.where(ok, np.rint(depth_m * TUM_DEPTH_SCALE), 0).astype(np.uint16)


def _write_png(path: Path, image: np.ndarray, compression: int) -> None:
    """Write a PNG under a temporary name, then rename: a file exists only when complete."""
    params = [cv2.IMWRITE_PNG_COMPRESSION, compression]
    if image.ndim == 3:
        # Noisy colour images: Huffman-only deflate is faster and smaller than LZ77 here.
        params += [cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY]
    tmp = path.with_name(f".{path.stem}.tmp.png")
    if not cv2.imwrite(str(tmp), image, params):
        raise DatasetError(f"cannot write image {path}")
    os.replace(tmp, path)




class _FrameWriter:
    """Writes frames' PNGs in background threads and appends their list lines in order.

    A frame's lines are appended (and flushed) only after all its images are on disk, so
    the lists always describe a readable prefix. At most ``max_pending`` frames wait for
    their writes (memory stays bounded when rendering outpaces the disk).
    """

    def __init__(self, out_dir: Path, *, seed: int, threads: int, compression: int,
                 progress: Callable[[int], object] | None, max_pending: int = 4):
        self.out_dir, self.compression, self.progress = out_dir, compression, progress
        self.max_pending = max_pending
        self.pool = ThreadPoolExecutor(threads) if threads else None
        self.pending: list[tuple[list[Future], dict[str, str]]] = []
        self.lists = {}
        for name, (_, header) in _LISTS.items():
            f = open(out_dir / name, "w", encoding="utf-8")  # closed by abort()
            f.write(f"{header}\n# file: 'synthetic seed={seed}'\n# timestamp filename\n")
            f.flush()
            self.lists[name] = f

    def _submit(self, path: Path, image: np.ndarray) -> Future:
        if self.pool is not None:
            return self.pool.submit(_write_png, path, image, self.compression)
        done: Future = Future()
        _write_png(path, image, self.compression)
        done.set_result(None)
        return done

    def add(self, images: dict[str, tuple[str, np.ndarray]]) -> None:
        """Queue one frame: list file name -> (time stamp text, image)."""
        futures, lines = [], {}
        for name, (stamp, image) in images.items():
            folder = _LISTS[name][0]
            futures.append(self._submit(self.out_dir / folder / f"{stamp}.png", image))
            lines[name] = f"{stamp} {folder}/{stamp}.png\n"
        self.pending.append((futures, lines))
        self._drain(wait_for=len(self.pending) - self.max_pending)

    def _drain(self, wait_for: int) -> None:
        """List finished frames in order, first waiting for the oldest ``wait_for`` ones."""
        while self.pending:
            futures, lines = self.pending[0]
            if wait_for <= 0 and not all(f.done() for f in futures):
                return
            self.pending.pop(0)
            for f in futures:
                f.result()  # re-raises a failed write before its lines are listed
            for name, line in lines.items():
                self.lists[name].write(line)
                self.lists[name].flush()
            wait_for -= 1
            if self.progress is not None:
                self.progress(1)

    def close(self) -> None:
        """Wait for every write and list every frame."""
        self._drain(wait_for=len(self.pending))

    def abort(self) -> None:
        """Stop the writers; list the frames whose images did reach the disk; close lists."""
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
        while self.pending and all(f.done() and not f.cancelled() and f.exception() is None
                                   for f in self.pending[0][0]):
            for name, line in self.pending.pop(0)[1].items():
                self.lists[name].write(line)
        for f in self.lists.values():
            f.close()


def _check_folder(out_dir: Path, overwrite: bool) -> list[str]:
    """Names of this generator's files already in ``out_dir``; an error unless overwrite."""
    if out_dir.exists() and not out_dir.is_dir():
        raise DatasetError(f"output path exists and is not a folder: {out_dir}")
    existing = [name for name in _OWNED_FILES if (out_dir / name).exists()]
    if existing and not overwrite:
        raise DatasetError(
            f"{out_dir} already holds a sequence ({', '.join(existing)}); pass overwrite=True "
            "(CLI: --overwrite) to replace it")
    return existing


def _prepare_folder(out_dir: Path, overwrite: bool) -> None:
    existing = _check_folder(out_dir, overwrite)
    out_dir.mkdir(parents=True, exist_ok=True)
    for name in existing:
        (out_dir / name).unlink()
    for folder, _ in _LISTS.values():
        if (out_dir / folder).is_dir():
            shutil.rmtree(out_dir / folder)
        (out_dir / folder).mkdir()


def _metadata(plan: SequencePlan, frames: int) -> dict:
    return {
        "generator": "datasets.synthetic",
        "seed": plan.seed,
        "frames": frames,
        "world_frame": "metres, z up, floor at z = 0; room spans [0, Lx] x [0, Ly] x [0, Lz]",
        "room_size_m": [float(x) for x in plan.room.size],
        "loop_closes_at_s": plan.trajectory.lap_time_s,
        "materials": {m.name: int(m) for m in Material},
        "config": dataclasses.asdict(plan.config),
    }


#: Marker file of a completely generated sequence (``cached_sequence``).
COMPLETE_MARKER = ".complete"


def cached_sequence(
    out_dir: str | Path,
    *,
    frames: int,
    seed: int,
    config: SyntheticConfig | None = None,
    progress: Callable[[int], object] | None = None,
) -> Path:
    """``generate_sequence`` once: reuse ``out_dir`` when its ``.complete`` marker exists.

    One generator at a time: a second process asking for the same folder waits on a lock
    file next to it (``.<name>.lock``, POSIX ``flock``) and then reuses the first one's
    output; a folder left half-written by an interrupted generation (no marker) is
    regenerated. The marker is written only after every frame is on disk.
    """
    out_dir = Path(out_dir)
    done = out_dir / COMPLETE_MARKER
    if done.is_file():
        logger.info("reusing cached synthetic sequence %s", out_dir)
        return out_dir
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    with open(out_dir.parent / f".{out_dir.name}.lock", "a") as lock:
        try:
            import fcntl
        except ImportError:  # not POSIX: no lock
            fcntl = None
        if fcntl is not None:
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                logger.info("waiting for another process generating %s", out_dir)
                fcntl.flock(lock, fcntl.LOCK_EX)
        if done.is_file():
            logger.info("reusing cached synthetic sequence %s", out_dir)
            return out_dir
        logger.info("generating synthetic sequence %s (%d frames)", out_dir, frames)
        generate_sequence(out_dir, frames=frames, seed=seed, config=config, progress=progress,
                          overwrite=True)
        done.write_text("ok\n")
    return out_dir


def generate_sequence(
    out_dir: str | Path,
    *,
    frames: int,
    seed: int,
    config: SyntheticConfig | None = None,
    progress: Callable[[int], object] | None = None,
    overwrite: bool = False,
) -> Path:
    """Render and write a synthetic TUM RGB-D sequence (layout in the module docstring).

    Deterministic: the same ``frames``, ``seed`` and ``config`` give byte-identical files.

    Args:
        out_dir: folder to write (created; must not hold a sequence unless ``overwrite``).
        frames: number of rgb/depth pairs.
        seed: seed of the room, path, clocks and noise.
        config: everything else (``SyntheticConfig()`` by default).
        progress: called with 1 after each frame is written (e.g. ``tqdm.update``).
        overwrite: replace the files and image folders of an existing sequence.

    Returns:
        ``out_dir`` as a Path.

    Raises:
        DatasetError: invalid arguments, an existing sequence, or a failed write.
    """
    config = config or SyntheticConfig()
    out_dir = Path(out_dir)
    _check_folder(out_dir, overwrite)  # fail before any work
    plan = plan_sequence(frames=frames, seed=seed, config=config)
    _prepare_folder(out_dir, overwrite)
    camera = config.camera
    K = camera.K
    atomic_write_text(out_dir / tum.CAMERA_FILE, yaml.safe_dump(camera.to_dict(), sort_keys=False))
    atomic_write_text(out_dir / "synthetic.yaml", yaml.safe_dump(_metadata(plan, frames),
                                                            sort_keys=False))
    tum.write_trajectory(out_dir / "groundtruth.txt", plan.gt_times, plan.poses(plan.gt_times))
    noise_seed = int(_rng(seed, _STREAM_NOISE_GRID).integers(2**31))
    renderer = SceneRenderer(plan.room, noise_seed=noise_seed, config=config.render)
    rgb_poses, depth_poses = plan.poses(plan.rgb_times), plan.poses(plan.depth_times)
    pixel_scale = config.width / BASE_CAMERA.width

    def depth_branch(i: int, sensor_rng: np.random.Generator):
        view = renderer.render_depth(depth_poses[i], K, config.width, config.height,
                                     baseline_m=config.sensor.baseline_m)
        if not config.sensor_noise:
            return view, view.surfaces.depth
        return view, simulate_kinect_depth(view.surfaces, config=config.sensor, rng=sensor_rng,
                                           pixel_scale=pixel_scale)

    depth_pool = ThreadPoolExecutor(1) if config.parallel_depth else None
    writer = _FrameWriter(out_dir, seed=seed, threads=config.write_threads,
                          compression=config.png_compression, progress=progress)
    try:
        for i in range(frames):
            rgb_rng, sensor_rng = _rng(seed, _STREAM_FRAME, i).spawn(2)
            if depth_pool is not None:
                depth_job = depth_pool.submit(depth_branch, i, sensor_rng)
            rgb = renderer.render_rgb(rgb_poses[i], K, config.width, config.height, rgb_rng)
            view, depth = (depth_job.result() if depth_pool is not None
                           else depth_branch(i, sensor_rng))
            t_rgb, t_depth = f"{plan.rgb_times[i]:.6f}", f"{plan.depth_times[i]:.6f}"
            writer.add({
                "rgb.txt": (t_rgb, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)),
                "depth.txt": (t_depth, _depth_png(depth)),
                "gt_depth.txt": (t_depth, _depth_png(view.surfaces.depth)),
                "masks.txt": (t_depth, view.material),
            })
        writer.close()
    finally:
        if depth_pool is not None:
            depth_pool.shutdown(wait=True, cancel_futures=True)
        writer.abort()
    logger.info("wrote %d frames of seed %d to %s (room %.1f x %.1f x %.1f m)", frames, seed,
                out_dir, *plan.room.size)
    return out_dir


__all__ = [
    "BASE_CAMERA",
    "SequencePlan",
    "SyntheticConfig",
    "generate_sequence",
    "kinect_axial_sigma",
    "plan_sequence",
]

if __name__ == "__main__":
    # ``python -m datasets.synthetic``: the command line's home is trust3r_cli.main_synthetic.
    from trust3r_cli.main_synthetic import main as _main

    sys.exit(_main(prog="python -m datasets.synthetic"))
