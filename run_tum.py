#!/usr/bin/env python
"""Uncertainty-weighted RGB-D SLAM on a TUM or 7-Scenes sequence: one run per weighting scheme.

    python run_tum.py SEQUENCE [--predictor NAME] [--schemes a,b,...] [--out DIR]
                      [--first-frame N] [--max-frames N] [--stride K] [--config FILE]

With no SEQUENCE, a synthetic TUM-style sequence is generated (or reused from the cache)
and the full comparison runs on it. Writes DIR/<scheme>/trajectory.txt, DIR/results.json,
DIR/results.md and plots; prints the comparison table.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent
DEFAULT_CACHE = REPO / "cache"
DEFAULT_SYNTHETIC = {"frames": 660, "seed": 7}  # ~22 s: the path closes its loop

log = logging.getLogger("run_tum")


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("sequence", nargs="?",
                   help="TUM or 7-Scenes sequence folder (default: synthetic)")
    p.add_argument("--predictor", default="trust3r",
                   help="prediction source: trust3r (the embedded Trust3R predictor, default), "
                        "sensor (measured depth + Kinect noise model), npz, or another "
                        "registered predictor")
    p.add_argument("--npz-dir", help="folder of per-frame .npz predictions (--predictor npz)")
    p.add_argument("--schemes", help="comma-separated weighting schemes "
                                     "(default: every scheme the predictor supports)")
    p.add_argument("--out", help="output folder (default: outputs/<sequence name>)")
    p.add_argument("--max-frames", type=int, help="use at most N frames (after --stride)")
    p.add_argument("--stride", type=int, default=1, help="use every K-th frame")
    p.add_argument("--first-frame", type=int, default=0,
                   help="index of the first frame used (before --stride), e.g. 700")
    p.add_argument("--config", help="YAML/JSON pipeline configuration (unknown keys rejected)")
    p.add_argument("--resolution", default="320x240",
                   help="tracking resolution WxH (frames are resized; K adjusted)")
    p.add_argument("--no-undistort", action="store_true",
                   help="skip undistortion (by default images are undistorted with OpenCV "
                        "when the camera model has distortion, e.g. Freiburg 1/2)")
    p.add_argument("--intrinsics", help="camera intrinsics override file (YAML/JSON)")
    p.add_argument("--synthetic-frames", type=int, default=DEFAULT_SYNTHETIC["frames"],
                   help="frames of the generated default sequence")
    p.add_argument("--cache", default=str(DEFAULT_CACHE), help="cache folder of the default")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return p.parse_args(argv)


def _resolution(text: str) -> tuple[int, int]:
    from slam.errors import SlamError

    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise SlamError(f"--resolution: expected WxH like 320x240, got {text!r}") from None
    if w <= 0 or h <= 0:
        raise SlamError(f"--resolution: width and height must be positive, got {text!r}")
    return w, h


def default_sequence(cache: Path, frames: int, progress: bool, seed: int | None = None) -> Path:
    """Generate (once) the embedded default synthetic sequence (or another ``seed``'s) and
    return its folder."""
    from datasets import synthetic

    seed = DEFAULT_SYNTHETIC["seed"] if seed is None else int(seed)
    folder = cache / f"synthetic_seed{seed}_{frames}f"
    done = folder / ".complete"
    if done.is_file():
        log.info("reusing cached synthetic sequence %s", folder)
        return folder
    log.info("generating synthetic sequence %s (%d frames)", folder, frames)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=frames, desc="synthetic", unit="frame")
    synthetic.generate_sequence(folder, frames=frames, seed=seed,
                                progress=(lambda n: bar.update(1)) if bar else None)
    if bar:
        bar.close()
    done.write_text("ok\n")
    return folder


def main(argv=None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    from datasets.errors import Trust3RError

    try:
        return _run(args)
    except Trust3RError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1


def _run(args) -> int:
    from datasets.sequence import open_sequence
    from slam.config import load_config
    from slam.experiment import compatible_schemes, run_comparison
    from slam.pipeline import PipelineConfig
    from uncertainty.predictors import make_predictor

    if args.sequence is None:
        seq_path = default_sequence(Path(args.cache), args.synthetic_frames,
                                    progress=not args.no_progress)
    else:
        seq_path = Path(args.sequence)
    if args.stride < 1:
        from slam.errors import SlamError

        raise SlamError(f"--stride must be >= 1, got {args.stride}")
    sequence = open_sequence(seq_path, intrinsics=args.intrinsics,
                             undistort=not args.no_undistort, resize=_resolution(args.resolution),
                             max_frames=args.max_frames, stride=args.stride,
                             first_frame=args.first_frame)
    options = {"folder": args.npz_dir} if args.predictor == "npz" else {}
    predictor = make_predictor(args.predictor, **options)
    config = PipelineConfig()
    if args.config:
        config = load_config(args.config, base=config)
    if args.schemes:
        schemes = [s.strip() for s in args.schemes.split(",") if s.strip()]
    else:
        schemes = compatible_schemes(predictor.predict(sequence[0]))
    out = Path(args.out) if args.out else REPO / "outputs" / sequence.name
    log.info("%s: %d frames at %s, predictor %s, schemes %s -> %s", sequence.name,
             len(sequence), args.resolution, args.predictor, ",".join(schemes), out)

    factory = None
    if not args.no_progress:
        from tqdm import tqdm

        def factory(scheme, total):
            bar = tqdm(total=total, desc=f"{scheme:>10}", unit="frame", leave=True)

            class _Cb:
                def __call__(self, count, result):
                    bar.update(1)

                def close(self):
                    bar.close()

            return _Cb()

    results = run_comparison(sequence, predictor, schemes, out, config=config,
                             progress_factory=factory, sequence_name=sequence.name)
    print((out / "results.md").read_text())
    print(f"written: {out}/<scheme>/trajectory.txt, {out}/results.json, {out}/results.md"
          + (", plots" if any("ate_rmse" in r for r in results.values()) else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
