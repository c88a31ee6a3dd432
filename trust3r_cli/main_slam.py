"""``trust3r-slam``: uncertainty-weighted RGB-D SLAM on a sequence, one run per weighting scheme.

    trust3r-slam [SEQUENCE] [--predictor NAME [--predictor-option KEY=VALUE ...]]
                 [--schemes a,b,...|standard|all]
                 [--out DIR] [--force] [--first-frame N] [--max-frames N] [--stride K]
                 [--config FILE] [--intrinsics FILE] [--map [--map-voxel M] [--map-max-std M]]
                 [--rerun FILE.rrd] [--rerun-spawn] [--no-plots]

``python run_tum.py ...`` in a checkout is the same command. SEQUENCE is a TUM folder, a
7-Scenes folder or a TUM ROS bag (``.bag``); with none, a synthetic TUM-style sequence is
generated once into the cache and run. Every scheme runs on the same frames in one pass
(the predictor runs once per frame); the run writes DIR/<scheme>/trajectory.txt (TUM
format) and covariances.txt (every frame's 6x6 pose covariance), DIR/results.json,
DIR/results.md, DIR/config.yaml and plots, and prints the comparison table, the best
scheme by ATE beside the default, and where everything was written. ``--map`` also fuses
each scheme's keyframes into DIR/<scheme>/map.ply.

Every option and the output folder are checked before any work: a bad one is one line
``error: ...`` and exit code 1. DIR is locked (``DIR/.lock``) for the run's life; the
reuse policy is ``slam.output_folder``'s. SIGINT / SIGTERM stop the run with one line
naming the partial trajectory, and exit codes 130 / 143.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import sys
import threading
from pathlib import Path

from datasets.cli import ArgumentParser
from datasets.defaults import (  # noqa: F401 (default_sequence: for callers)
    DEFAULT_CACHE,
    DEFAULT_SYNTHETIC,
    MAX_SYNTHETIC_FRAMES,
    default_folder,
    default_sequence,
)
from trust3r_cli.scripts import install_early_handlers

PROG = "trust3r-slam"
#: The source checkout this module runs from (its root holds pyproject.toml), or None when
#: installed: the default DIR is then ./outputs/<name> in the current folder.
_CHECKOUT = Path(__file__).resolve().parents[1]
REPO: Path | None = _CHECKOUT if (_CHECKOUT / "pyproject.toml").is_file() else None
DEFAULT_PREDICTOR = "trust3r"
MIN_SIDE, MAX_SIDE = 32, 4096  # --resolution bounds, pixels per side
MAP_VOXEL_RANGE = (1e-3, 1.0)  # --map-voxel bounds, metres (a room-scale map)
#: Set when run as a script: a second SIGINT / SIGTERM stays ignored until the process ends.
_SCRIPT = False

log = logging.getLogger(PROG)

EPILOG = """\
schemes:
  standard (the default): the prediction's default scheme
    (uncertainty.weights.default_scheme), then those of sensor, sensor_adaptive,
    niw_anchored, conf, uniform, niw_epi that the prediction supports
    (uncertainty.weights.STANDARD_SCHEMES);
  all: every scheme the prediction supports; or a comma-separated list of names.

output folder (--out DIR):
  default: outputs/<sequence name>[_f<first>-<stop>][_s<stride>][_<predictor>] (the frame
  range when --first-frame / --max-frames cut it, the predictor when not trust3r), under
  the checkout, or the current folder when installed. A folder that holds another run's
  results (results.json, results.md or <scheme>/trajectory.txt) is refused; --force
  replaces that run: its results, config.yaml, figures (*.png) and scheme folders are
  removed before the new run starts, other files are kept. A folder in use by a live run
  is refused; the stale lock of a run that crashed is taken over (one log line).

written in DIR:
  <scheme>/trajectory.txt   TUM format (t tx ty tz qx qy qz qw), every frame
  <scheme>/covariances.txt  every frame's 6x6 pose covariance (21 upper-triangle entries)
  <scheme>/map.ply, map.png with --map: the fused map (per-point variance, std, count);
                            open map.ply with Open3D (python -c "import open3d as o3d;
                            o3d.visualization.draw_geometries([o3d.io.read_point_cloud(
                            'map.ply')])"), MeshLab or CloudCompare
  results.json, results.md  the metrics per scheme, and the table that is printed
  config.yaml               the resolved configuration (--config DIR/config.yaml reruns it)
  *.png                     plots (unless --no-plots)
  ATE later: slam.evaluation.evaluate, or evo_ape tum groundtruth.txt
  DIR/<scheme>/trajectory.txt --align (the files are TUM format).

--intrinsics FILE (YAML, or JSON for .json): the camera of the full-size images, keys
  fx, fy, cx, cy, width, height (pixels) and optional dist (5 OpenCV coefficients k1 k2
  p1 p2 k3) and depth_scale (raw depth units per metre, TUM 5000), e.g.
    fx: 517.3
    fy: 516.5
    cx: 318.6
    cy: 255.3
    width: 640
    height: 480
    dist: [0.2624, -0.9531, -0.0054, 0.0026, 1.1633]
  Unknown or missing keys are errors (datasets.camera.load_intrinsics).
"""


def parse_args(argv=None, *, prog: str = PROG) -> argparse.Namespace:
    p = ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0].replace("``", ""),
                       epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("sequence", nargs="?",
                   help="TUM or 7-Scenes sequence folder, or a TUM ROS bag (.bag) "
                        "(default: a generated synthetic sequence)")
    p.add_argument("--predictor", default=DEFAULT_PREDICTOR,
                   help="prediction source: trust3r (the embedded Trust3R predictor, default), "
                        "sensor (measured depth + Kinect noise model), npz, or another "
                        "registered predictor")
    p.add_argument("--npz-dir", help="folder of per-frame .npz predictions (--predictor npz)")
    p.add_argument("--predictor-option", action="append", default=[], metavar="KEY=VALUE",
                   help="predictor option, repeatable: e.g. checkpoint_dir=DIR (heads you "
                        "trained with trust3r-train), seed=1 (a shipped head seed), "
                        "method=ensemble; numbers and true/false are typed")
    p.add_argument("--schemes", default="standard",
                   help="weighting schemes: standard (default: the prediction's default "
                        "scheme and the standard baselines), all (every scheme the "
                        "prediction supports) or a comma-separated list")
    p.add_argument("--out", help="output folder DIR (default: outputs/<what was run>, below)")
    p.add_argument("--force", action="store_true",
                   help="replace the run that DIR holds (its results, figures and scheme "
                        "folders are removed first)")
    p.add_argument("--max-frames", type=int, help="use at most N frames (after --stride)")
    p.add_argument("--stride", type=int, default=1, help="use every K-th frame")
    p.add_argument("--first-frame", type=int, default=0,
                   help="index of the first frame used (before --stride), e.g. 700")
    p.add_argument("--config", help="YAML/JSON pipeline configuration (unknown keys rejected)")
    p.add_argument("--resolution", default="320x240",
                   help="tracking resolution WxH (frames are resized; K adjusted; "
                        "default %(default)s)")
    p.add_argument("--no-undistort", action="store_true",
                   help="skip undistortion (by default images are undistorted with OpenCV "
                        "when the camera model has distortion, e.g. Freiburg 1/2)")
    p.add_argument("--intrinsics", metavar="FILE",
                   help="camera intrinsics override (YAML/JSON: fx, fy, cx, cy, width, "
                        "height, optional dist, depth_scale; format below)")
    p.add_argument("--synthetic-frames", type=int, default=DEFAULT_SYNTHETIC["frames"],
                   help="frames of the generated default sequence (%(default)s)")
    p.add_argument("--cache", default=str(DEFAULT_CACHE),
                   help="cache folder of the generated sequence (%(default)s)")
    p.add_argument("--map", action="store_true",
                   help="fuse each scheme's keyframe pointmaps into DIR/<scheme>/map.ply "
                        "weighted by the scheme's per-point information, and score it "
                        "against the sensor depth fused with the ground-truth poses")
    p.add_argument("--map-voxel", type=float, default=0.02,
                   help="voxel size of the map, metres (%(default)s)")
    p.add_argument("--map-max-std", type=float, default=None,
                   help="drop map points whose posterior std exceeds this, metres "
                        "(default: keep all)")
    p.add_argument("--rerun", metavar="FILE.rrd",
                   help="record the run in 3D with Rerun (cameras, pointmaps coloured by "
                        "weight and epistemic uncertainty, trajectories, pose graph, "
                        "per-frame scalars); view with `rerun FILE.rrd`")
    p.add_argument("--rerun-spawn", action="store_true",
                   help="also open the Rerun viewer live (needs a display)")
    p.add_argument("--no-plots", action="store_true",
                   help="write no figures (results.json and results.md are written first "
                        "either way)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("-v", "--verbose", action="store_true",
                   help="debug logging (every tracking event of every scheme)")
    return p.parse_args(argv)


def _resolution(text: str) -> tuple[int, int]:
    """``slam.comparison.parse_resolution`` within the sides a run can track at."""
    from slam.comparison import parse_resolution
    from slam.errors import SlamError

    w, h = parse_resolution(text)
    if w < MIN_SIDE or h < MIN_SIDE:
        raise SlamError(f"--resolution: {w}x{h} is too small to track; each side must be at "
                        f"least {MIN_SIDE} px")
    if w > MAX_SIDE or h > MAX_SIDE:
        raise SlamError(f"--resolution: {w}x{h} is too large; each side must be at most "
                        f"{MAX_SIDE} px")
    return w, h


def _schemes(text: str | None) -> list[str] | str:
    """The ``--schemes`` names, or the name of a set (``uncertainty.weights.SCHEME_SETS``:
    ``standard``, the default, or ``all``); unknown, repeated or no names are errors, found
    before any frame is read."""
    from slam.errors import SlamError
    from uncertainty import weights

    if text is None:
        return "standard"
    if text.strip() in weights.SCHEME_SETS:
        return text.strip()
    names = [s.strip() for s in text.split(",") if s.strip()]
    if not names:
        raise SlamError(f"--schemes: no scheme named in {text!r}; valid: "
                        f"{', '.join(weights.SCHEME_SETS)} or names of "
                        f"{', '.join(sorted(weights.SCHEMES))}")
    seen = set()
    for name in names:
        weights.scheme_fields(name)  # unknown name -> error listing the valid ones
        if name in seen:
            raise SlamError(f"--schemes: scheme {name!r} is named twice in {text!r}")
        seen.add(name)
    return names


def check_options(args) -> tuple[tuple[int, int], list[str] | str]:
    """Check every option that needs no file; returns (resolution, schemes or a set name)."""
    from slam.errors import SlamError

    if args.max_frames is not None and args.max_frames < 1:
        raise SlamError(f"--max-frames must be >= 1, got {args.max_frames}")
    if args.stride < 1:
        raise SlamError(f"--stride must be >= 1, got {args.stride}")
    if args.first_frame < 0:
        raise SlamError(f"--first-frame must be >= 0, got {args.first_frame}")
    if args.sequence is None and not 1 <= args.synthetic_frames <= MAX_SYNTHETIC_FRAMES:
        raise SlamError(f"--synthetic-frames must be in [1, {MAX_SYNTHETIC_FRAMES}], got "
                        f"{args.synthetic_frames}")
    map_options = {"--map-voxel": args.map_voxel != 0.02, "--map-max-std":
                   args.map_max_std is not None}
    for name, given in map_options.items():
        if given and not args.map:
            raise SlamError(f"{name} needs --map")
    if args.predictor == "npz" and not args.npz_dir:
        raise SlamError("--predictor npz needs --npz-dir (the folder of per-frame .npz "
                        "predictions)")
    if args.npz_dir and args.predictor != "npz":
        raise SlamError(f"--npz-dir needs --predictor npz (the predictor is "
                        f"{args.predictor!r})")
    if args.map:
        from slam.errors import ConfigError
        from slam.mapping import MapConfig

        try:
            MapConfig(voxel_size=args.map_voxel, max_std=args.map_max_std)
        except ConfigError as exc:
            raise SlamError(f"--map-voxel / --map-max-std: {exc}") from None
        lo, hi = MAP_VOXEL_RANGE
        if not lo <= args.map_voxel <= hi:
            raise SlamError(f"--map-voxel must be in [{lo:g}, {hi:g}] m (a room-scale map), "
                            f"got {args.map_voxel:g}")
    if args.rerun is not None:
        target = Path(args.rerun)
        if target.is_dir():
            raise SlamError(f"--rerun {target}: is a folder; give a file such as run.rrd")
        if not target.parent.resolve().is_dir():
            raise SlamError(f"--rerun {target}: folder {target.parent} does not exist")
    return _resolution(args.resolution), _schemes(args.schemes)


def output_root() -> Path:
    """Where default output folders go: ``outputs/`` in the checkout, else in the current
    folder."""
    return (REPO / "outputs") if REPO is not None else Path("outputs")


def default_out_name(name: str, *, first_frame: int = 0, max_frames: int | None = None,
                     stride: int = 1, predictor: str = DEFAULT_PREDICTOR) -> str:
    """The default output folder's name for what was run: the sequence's name, the frame
    range when cut (``_f<first>-<stop>``, stop ``end`` without ``--max-frames``), the stride
    when not 1 (``_s<K>``) and the predictor when not the default (``_<predictor>``), e.g.
    ``rgbd_dataset_freiburg1_rpy_first200_f0-60_sensor``."""
    if first_frame or max_frames is not None:
        stop = "end" if max_frames is None else first_frame + max_frames * stride
        name += f"_f{first_frame}-{stop}"
    if stride != 1:
        name += f"_s{stride}"
    if predictor != DEFAULT_PREDICTOR:
        name += f"_{predictor}"
    return name


class Interrupted(KeyboardInterrupt):
    """Raised in the main thread by SIGINT / SIGTERM; ``signum`` is the signal."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = int(signum)


class Progress:
    """What the run has reached, for the interrupt message: the output folder, the schemes
    being run (in lockstep), the frame count and the total."""

    def __init__(self, bars: bool):
        self.bars = bars
        self.out: Path | None = None
        self.schemes: list[str] = []
        self.count = 0
        self.total = 0
        self.started = False  # some scheme made a keyframe (found a frame to start on)

    def factory(self, schemes: tuple[str, ...], total: int):
        """``run_comparison``'s progress factory: counts frames, draws a bar if asked."""
        self.schemes, self.count, self.total = list(schemes), 0, int(total)
        bar = None
        if self.bars:
            from tqdm import tqdm

            desc = schemes[0] if len(schemes) == 1 else f"{len(schemes)} schemes"
            bar = tqdm(total=total, desc=desc, unit="frame", leave=True)
        progress = self

        class _Callback:
            def __call__(self, count, step):
                progress.count = int(count)
                if not progress.started:
                    progress.started = any(getattr(r, "kf_id", -1) >= 0
                                           for r in dict(step or {}).values())
                if bar is not None:
                    bar.update(1)

            def close(self):
                if bar is not None:
                    bar.close()

        return _Callback()

    def interrupted_message(self) -> str:
        if not self.schemes:
            where = f" (output folder {self.out})" if self.out is not None else ""
            return f"interrupted before tracking started{where}"
        msg = (f"interrupted after {self.count} frames of schemes {','.join(self.schemes)} "
               f"(of {self.total})")
        if self.out is not None:
            written = [s for s in self.schemes if (self.out / s / "trajectory.txt").is_file()]
            msg += (f"; partial trajectories in {self.out}/<scheme>/trajectory.txt for "
                    f"{','.join(written)}" if written else "; no trajectory written yet")
        return msg


@contextlib.contextmanager
def _interrupts(keep_ignoring: bool = False):
    """SIGINT and SIGTERM raise ``Interrupted`` in the main thread, once: from then on the
    handler ignores both, so cleanup and the one-line message finish. Handlers are restored
    after, unless a signal fired and ``keep_ignoring`` (the script: a second signal is
    ignored until the process has exited, as the README says). The ignoring stays a Python
    handler, not ``SIG_IGN``: a signal already pending when the handler changed would make
    CPython raise ``OSError: Signal N ignored due to race condition``."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    fired = []

    def handler(signum, frame):
        if fired:
            return
        fired.append(signum)
        raise Interrupted(signum)

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        if not (fired and keep_ignoring):
            for s, h in previous.items():
                signal.signal(s, h)


def main(argv=None, *, prog: str = PROG) -> int:
    """Run the command in-process; returns its exit code (0; 1 after one ``error:`` line;
    130 / 143 when interrupted)."""
    args = parse_args(argv, prog=prog)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    from datasets.cli import run_cli

    progress = Progress(bars=not args.no_progress)

    def body(_argv) -> int:
        # SIGINT / SIGTERM raise Interrupted (exit 128 + signal); a signal in the very moment
        # the handlers are swapped is a plain KeyboardInterrupt (130), same message.
        with _interrupts(keep_ignoring=_SCRIPT), _log_above_bars(progress.bars):
            return _run(args, progress)

    return run_cli(body, argv, interrupted=lambda exc: progress.interrupted_message())


@contextlib.contextmanager
def _log_above_bars(bars: bool):
    """Log lines printed above the progress bars instead of through them."""
    if not bars:
        yield
        return
    from tqdm.contrib.logging import logging_redirect_tqdm

    with logging_redirect_tqdm():
        yield


def _run(args, progress: Progress) -> int:
    from datasets.sequence import open_sequence
    from datasets.tum import folder_name
    from slam import output_folder
    from slam.config import PipelineConfig, load_config
    from slam.errors import SlamError
    from slam.experiment import run_comparison
    from slam.protocol import parse_option
    from uncertainty import weights
    from uncertainty.predictors import make_predictor

    # The cheap checks first, in this order: options, DIR's reuse, the config file, the
    # predictor, the sequence's lists; only then is DIR created and locked (a bad --config
    # or --predictor leaves no DIR/.lock behind).
    resolution, schemes = check_options(args)
    if args.sequence is None:
        folder = default_folder(Path(args.cache), args.synthetic_frames)
    else:
        folder = Path(args.sequence)
    # The default DIR is named after what was run: the folder's real name (also for '.'),
    # the frame range when cut, the predictor when not the default.
    name = folder_name(folder)
    if folder.suffix.lower() == ".bag":
        name = folder.stem
    out = Path(args.out) if args.out else output_root() / default_out_name(
        name, first_frame=args.first_frame, max_frames=args.max_frames, stride=args.stride,
        predictor=args.predictor)
    output_folder.check_reusable(out, force=args.force)
    config = PipelineConfig()
    if args.config:
        config = load_config(args.config, base=config)  # scheme_options checked here too
    options = {"folder": args.npz_dir} if args.predictor == "npz" else {}
    for text in args.predictor_option:
        key, value = parse_option(text)
        if key in options:
            raise SlamError(f"--predictor-option {text!r}: {key} is already set"
                            + (" (by --npz-dir)" if key == "folder" else ""))
        options[key] = value
    if args.predictor == "trust3r" and not isinstance(schemes, str) and not any(
            "conf" in weights.scheme_fields(s) for s in schemes):
        options.setdefault("conf_source", "none")  # no scheme reads conf: skip the conf head
    predictor = make_predictor(args.predictor, **options)

    def open_it(path):
        return open_sequence(path, intrinsics=args.intrinsics, undistort=not args.no_undistort,
                             resize=resolution, max_frames=args.max_frames, stride=args.stride,
                             first_frame=args.first_frame)

    with contextlib.ExitStack() as stack:
        if args.sequence is None:
            stack.enter_context(output_folder.claim(out, force=args.force))  # before generating
            progress.out = out
            seq_path = default_sequence(Path(args.cache), args.synthetic_frames,
                                        progress=not args.no_progress)
            sequence = open_it(seq_path)
        else:
            sequence = open_it(folder)  # a bad sequence path leaves no output folder behind
            stack.enter_context(output_folder.claim(out, force=args.force))
            progress.out = out
        shown = schemes if isinstance(schemes, str) else ",".join(schemes)
        log.info("%s: %d frames at %s, predictor %s, schemes %s -> %s", sequence.name,
                 len(sequence), args.resolution, args.predictor, shown, out)

        map_config = None
        if args.map:
            from slam.mapping import MapConfig

            map_config = MapConfig(voxel_size=args.map_voxel, max_std=args.map_max_std)
        recorder = None
        if args.rerun or args.rerun_spawn:
            from slam.rerun_log import RerunRecorder

            recorder = RerunRecorder(args.rerun, spawn=args.rerun_spawn,
                                     groundtruth=sequence.groundtruth
                                     if getattr(sequence, "has_groundtruth", False) else None)
            stack.callback(recorder.close)
        try:
            results = run_comparison(sequence, predictor, schemes, out, config=config,
                                     progress_factory=progress.factory,
                                     sequence_name=sequence.name, map_config=map_config,
                                     recorder=recorder, plots=not args.no_plots,
                                     metadata={"predictor_options": {
                                         k: v for k, v in sorted(options.items())
                                         if isinstance(v, (str, int, float, bool))}})
        except SlamError as exc:
            if progress.total and progress.count >= progress.total and not progress.started:
                # Every session waited for a frame to start on and none came; the pipeline's
                # own error (about empty covariances) would hide that.
                raise SlamError(
                    f"{sequence.name}: no frame had valid points to track on (each of the "
                    f"{progress.total} frames gave fewer than "
                    f"{config.frontend.min_inliers} valid points: empty or all-zero depth, "
                    f"depth outside the predictor's range, or intrinsics that invalidate "
                    f"every point); nothing was tracked") from exc
            raise
    print((out / "results.md").read_text().rstrip("\n"))
    print(written_line(out, results, plots=not args.no_plots, rerun=args.rerun))
    return 0


def written_line(out: Path, results: dict, *, plots: bool, rerun: str | None) -> str:
    """The last line of a run: every file it wrote (how to open the map and the recording)."""
    files = ["<scheme>/trajectory.txt", "<scheme>/covariances.txt", "results.json",
             "results.md", "config.yaml"]
    if any("map_points" in r for r in results.values()):
        files.append("<scheme>/map.ply (open with Open3D, MeshLab or CloudCompare)")
    figures = sorted(p.name for p in out.glob("*.png")) if plots else []
    if figures:
        files.append(f"{len(figures)} plots ({', '.join(figures)})")
    line = f"written: {out}/: {', '.join(files)}"
    if rerun:
        line += f"; {rerun} (view with: rerun {rerun})"
    return line


def script(prog: str = PROG) -> None:
    """The ``trust3r-slam`` console script (and ``python run_tum.py``): one line on an
    interrupt during the imports, a second SIGINT / SIGTERM ignored until the process
    ends."""
    global _SCRIPT
    install_early_handlers()
    _SCRIPT = True
    code = main(prog=prog)
    if code in (128 + signal.SIGINT, 128 + signal.SIGTERM):
        # Interrupted: leave without the interpreter's finalisation, which resets the signal
        # handlers to SIG_DFL (a signal arriving then would kill the process by the signal
        # after its message). Every output was written and closed when the run unwound.
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)


if __name__ == "__main__":
    script()
