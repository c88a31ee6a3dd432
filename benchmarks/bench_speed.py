"""Speed of the pipeline, measured so that load from other processes cannot fool it: CPU
milliseconds per component per frame (per-thread CPU clocks) beside wall-clock frames/s,
each path with its baseline measured in the same run.

    python benchmarks/bench_speed.py [SEQUENCE] [--max-frames N] [--workers 2] [--out DIR]
                                     [--parts sensor,default,lockstep,standard]

SEQUENCE defaults to the shared fr1_rpy subset (``$TRUST3R_DATA``, default ../shared/data),
read at 320x240. The parts, one after another in this process:

- ``sensor``: ``--predictor sensor --schemes sensor`` (``run_slam``).
- ``default``: the ``trust3r`` predictor and its default scheme (``run_slam``), with
  ``PipelineConfig.predict_threads`` 1 (the default) and, as its baseline, None (torch's own
  thread count in the read-ahead thread, what ran before issue 20).
- ``lockstep``: every scheme of the ``trust3r`` predictor in lockstep (``run_lockstep``), in
  this process (``workers=1``) and in ``--workers`` worker processes; the baseline is the
  default scheme alone (the ``default`` part's run with predict_threads 1, rerun here if
  that part was not asked for).
- ``standard``: the standard scheme set (``weights.standard_schemes``: what ``trust3r-slam``
  runs when ``--schemes`` is not given) in lockstep in ``--workers`` processes, against the
  same baseline.

Components (CPU ms per frame, the calling thread's ``time.thread_time``; nested ones are
included in their parents): ``Session.step``; ``Tracker.track`` and within it the dense
alignment ``Tracker._align`` (``Tracker.align``, also called by loop verification) with its
``_samples`` / ``_keyframe_points`` (prepared once per level / keyframe), ``_associate``,
``_weigh`` (of it ``weights.compute_prepared`` and ``_add_tangent_covariance``) and
``_solve``; the
keyframe switch ``Session._switch_keyframe`` (keyframe, ORB, loop closure, iSAM2); the
prediction (read-ahead thread). A component the code no longer has is reported as n/a. In
worker processes only each worker's whole step is timed (``slam.parallel``'s answers).

Baselines, measured in the same run: Open3D's RGB-D odometry (``benchmarks.peers``) for
the sensor path; the default path with predict_threads None for the default path; the
default scheme alone for the lockstep runs. Ratios: wall time against the baseline, and the
same ratio on the critical path, the CPU time that must run in sequence (for lockstep with
workers: per frame the slowest worker, summed, plus the slowest finish; in one process:
the tracking thread; the prediction when it is longer; for the peer its process CPU): what
the wall ratio would be on idle cores. (Sessions are CPU-bound and autogroup scheduling
shares the cores between sessions, so on a loaded machine the wall ratio of workers says
little.) The machine's load average (before and after
each run) and its CPU model are printed with the table; ``--out`` also writes
``bench_speed.json``.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import resource
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
DATA = Path(os.environ.get("TRUST3R_DATA", REPO.parent / "shared" / "data"))
RPY = DATA / "tum" / "rgbd_dataset_freiburg1_rpy_first200"

# (label, module, attribute path): what is timed, in table order.
COMPONENTS = (
    ("Session.step", "slam.pipeline", "Session.step"),
    ("tracking (Tracker.track)", "slam.frontend", "Tracker.track"),
    ("dense alignment (Tracker.align)", "slam.frontend", "Tracker._align"),
    ("- level samples (prepared once per level)", "slam.frontend", "Tracker._samples"),
    ("- keyframe points (prepared once per keyframe)", "slam.frontend",
     "Tracker._keyframe_points"),
    ("- _associate", "slam.frontend", "Tracker._associate"),
    ("- _weigh", "slam.frontend", "Tracker._weigh"),
    ("  - weights.compute_prepared", "uncertainty.weights", "compute_prepared"),
    ("  - tangent covariance", "slam.frontend", "_add_tangent_covariance"),
    ("- _solve", "slam.frontend", "_solve"),
    ("keyframe switch", "slam.pipeline", "Session._switch_keyframe"),
)


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def load() -> float:
    return os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")


def children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


class Timers:
    """CPU seconds (``time.thread_time`` of the calling thread) and calls per component,
    by wrapping the functions of ``COMPONENTS`` while active."""

    def __init__(self):
        self.cpu: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self.missing: list[str] = []
        self._undo: list = []

    def _wrap(self, label: str, fn):
        cpu, calls = self.cpu, self.calls

        @functools.wraps(fn)
        def timed(*args, **kwargs):
            t = time.thread_time()
            try:
                return fn(*args, **kwargs)
            finally:
                cpu[label] += time.thread_time() - t
                calls[label] += 1

        return timed

    def __enter__(self):
        import importlib

        for label, module, path in COMPONENTS:
            owner = importlib.import_module(module)
            *parents, name = path.split(".")
            for p in parents:
                owner = getattr(owner, p, None)
            fn = getattr(owner, name, None) if owner is not None else None
            if fn is None:
                self.missing.append(label)
                continue
            original = owner.__dict__[name]
            setattr(owner, name, self._wrap(label, fn))
            self._undo.append((owner, name, original))
        return self

    def __exit__(self, *exc):
        for owner, name, original in reversed(self._undo):
            setattr(owner, name, original)
        self._undo.clear()


class TimedPredictor:
    """``predict`` with its CPU time (the predicting thread's clock) and wall time."""

    def __init__(self, inner):
        self.inner = inner
        self.name = getattr(inner, "name", "")
        self.cpu = self.wall = 0.0
        self.threads: set[str] = set()

    def predict(self, frame):
        t, w = time.thread_time(), time.perf_counter()
        try:
            return self.inner.predict(frame)
        finally:
            self.cpu += time.thread_time() - t
            self.wall += time.perf_counter() - w
            self.threads.add(threading.current_thread().name)


def measure(label: str, run, frames: int, predictor: TimedPredictor,
            baseline: str | None = None) -> dict:
    """Run ``run()`` (a run_slam / run_lockstep call) with the timers; its figures."""
    from slam import parallel

    pools = []

    class RecordingPool(parallel.WorkerPool):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            pools.append(self)

    original_pool = parallel.WorkerPool
    parallel.WorkerPool = RecordingPool
    load_before = load()
    c0, m0, k0 = time.process_time(), time.thread_time(), children_cpu()
    predictor.cpu = predictor.wall = 0.0
    try:
        with Timers() as timers:
            w0 = time.perf_counter()
            result = run()
            wall = time.perf_counter() - w0
    finally:
        parallel.WorkerPool = original_pool
    main_cpu = time.thread_time() - m0
    row = {"label": label, "baseline": baseline, "frames": frames, "wall_s": wall,
           "fps": frames / wall,
           "process_cpu_s": time.process_time() - c0, "main_thread_cpu_s": main_cpu,
           "children_cpu_s": children_cpu() - k0, "predict_cpu_s": predictor.cpu,
           "predict_wall_s": predictor.wall, "load_before": load_before, "load_after": load(),
           "components_ms": {k: 1000 * v / frames for k, v in timers.cpu.items()},
           "missing": timers.missing}
    tracking = main_cpu  # in one process the tracking thread is this one
    if pools and pools[0].step_cpu:
        steps = pools[0].step_cpu
        per_frame = [max(v.values()) for v in steps.values()]
        mean = [sum(v.values()) / len(v) for v in steps.values()]
        totals = defaultdict(float)
        for v in steps.values():
            for k, s in v.items():
                totals[k] += s
        tracking = sum(per_frame) + max(pools[0].finish_cpu.values(), default=0.0)
        row.update(worker_step_cpu_s={str(k): s for k, s in sorted(totals.items())},
                   imbalance=sum(per_frame) / sum(mean))
    if predictor.inner is None:  # a peer: its own threads, no read-ahead
        tracking = row["process_cpu_s"]
    row["critical_cpu_s"] = max(tracking, predictor.cpu)
    row["results"] = result
    return row


def run_parts(args) -> list[dict]:
    from dataclasses import replace

    from datasets.tum import TumSequence
    from slam.config import PipelineConfig, with_scheme
    from slam.pipeline import run_lockstep, run_slam
    from uncertainty import weights
    from uncertainty.predictors import make_predictor

    seq = TumSequence(args.sequence, resize=(320, 240), undistort=True,
                      max_frames=args.max_frames)
    frames = list(seq)  # decoded once, outside every clock
    n = len(frames)
    parts = set(args.parts.split(","))
    rows: list[dict] = []

    def report(row):
        rows.append(row)
        print(f"  {row['label']}: {row['wall_s']:.1f} s wall, {row['fps']:.2f} frames/s, "
              f"critical path {row['critical_cpu_s']:.1f} s CPU, load "
              f"{row['load_before']:.2f} -> {row['load_after']:.2f}", flush=True)
        return row

    base = PipelineConfig()
    if "sensor" in parts:
        from benchmarks.peers import run_peer

        peer = "Open3D RGB-D odometry (o3d_rgbd_hybrid, peer)"
        none = TimedPredictor(None)
        report(measure(peer, lambda: run_peer("o3d_rgbd_hybrid", frames), n, none))
        pred = TimedPredictor(make_predictor("sensor"))
        report(measure("sensor path (sensor predictor, scheme sensor)",
                       lambda: run_slam(frames, pred, with_scheme(base, "sensor")), n, pred,
                       baseline=peer))
    one = None
    if parts & {"default", "lockstep", "standard"}:
        pred = TimedPredictor(make_predictor("trust3r"))
        first = pred.inner.predict(frames[0])
        default = weights.default_scheme(first)
        schemes = weights.supported_schemes(first)
        old = f"default path (trust3r, {default}), predict_threads None (before)"
        if "default" in parts:
            report(measure(old, lambda: run_slam(
                frames, pred, with_scheme(replace(base, predict_threads=None), default)),
                n, pred))
        one = report(measure(f"default path (trust3r, {default}), predict_threads 1",
                             lambda: run_slam(frames, pred, with_scheme(base, default)), n,
                             pred, baseline=old if "default" in parts else None))
    if "lockstep" in parts:
        for workers in (1, args.workers):
            configs = {s: with_scheme(replace(base, workers=workers), s) for s in schemes}
            report(measure(f"{len(schemes)} schemes in lockstep, workers={workers}",
                           lambda configs=configs: run_lockstep(frames, pred, configs), n,
                           pred, baseline=one["label"]))
    if "standard" in parts:  # what trust3r-slam runs by default: the standard set
        standard = weights.standard_schemes(first)
        configs = {s: with_scheme(replace(base, workers=args.workers), s) for s in standard}
        report(measure(f"standard set ({len(standard)} schemes) in lockstep, "
                       f"workers={args.workers}",
                       lambda: run_lockstep(frames, pred, configs), n, pred,
                       baseline=one["label"]))
    for row in rows:
        row.pop("results", None)
    return rows


def table(rows: list[dict]) -> str:
    """The components table (CPU ms per frame) and the throughput table, markdown."""
    labels = [label for label, _, _ in COMPONENTS]
    short = [f"({chr(ord('A') + k)})" for k in range(len(rows))]
    lines = ["| component (CPU ms / frame) | " + " | ".join(short) + " |",
             "|---|" + "---:|" * len(rows)]
    for label in labels:
        cells = []
        for r in rows:
            if label in r["missing"]:
                cells.append("n/a")
            elif label in r["components_ms"]:
                cells.append(f"{r['components_ms'][label]:.1f}")
            else:
                cells.append("-")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines.append("| prediction (read-ahead thread) | " + " | ".join(
        f"{1000 * r['predict_cpu_s'] / r['frames']:.1f}" if r["predict_cpu_s"] else "-"
        for r in rows) + " |")
    lines.append("| worker step, per worker | " + " | ".join(
        ", ".join(f"{1000 * s / r['frames']:.0f}" for s in r["worker_step_cpu_s"].values())
        if "worker_step_cpu_s" in r else "-" for r in rows) + " |")
    lines += ["", "| run | frames/s | wall s | process CPU s | children CPU s | critical "
              "path CPU s | wall / baseline | critical / baseline | load |",
              "|---|---:|---:|---:|---:|---:|---:|---:|---|"]
    by_label = {r["label"]: r for r in rows}
    for k, r in enumerate(rows):
        base = by_label.get(r["baseline"]) if r["baseline"] else None
        ratio = f"{r['wall_s'] / base['wall_s']:.2f}x" if base else ""
        cratio = f"{r['critical_cpu_s'] / base['critical_cpu_s']:.2f}x" if base else ""
        against = f" (vs {short[rows.index(base)]})" if base else ""
        lines.append(f"| {short[k]} {r['label']} | {r['fps']:.2f} | {r['wall_s']:.1f} | "
                     f"{r['process_cpu_s']:.1f} | {r['children_cpu_s']:.1f} | "
                     f"{r['critical_cpu_s']:.1f} | {ratio}{against} | {cratio} | "
                     f"{r['load_before']:.2f} -> {r['load_after']:.2f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("sequence", nargs="?", default=str(RPY), help="TUM folder (fr1_rpy subset)")
    p.add_argument("--max-frames", type=int, default=None, help="use the first N frames")
    p.add_argument("--parts", default="sensor,default,lockstep,standard",
                   help="comma-separated: sensor, default, lockstep, standard (%(default)s)")
    p.add_argument("--workers", type=int, default=2, help="worker processes of the lockstep")
    p.add_argument("--out", help="folder for bench_speed.json")
    args = p.parse_args(argv)
    unknown = set(args.parts.split(",")) - {"sensor", "default", "lockstep", "standard"}
    if unknown:
        p.error(f"--parts: unknown {sorted(unknown)}; valid: sensor, default, lockstep, "
                "standard")
    print(f"machine: {cpu_model()}, {os.cpu_count()} cores, Python {platform.python_version()};"
          f" load average {load():.2f}", flush=True)
    t0 = time.perf_counter()
    rows = run_parts(args)
    text = table(rows)
    print()
    print(f"{args.sequence} ({rows[0]['frames']} frames at 320x240); machine: {cpu_model()}, "
          f"{os.cpu_count()} cores; load average during the runs "
          f"{min(r['load_before'] for r in rows):.2f}-{max(r['load_after'] for r in rows):.2f}; "
          f"{time.perf_counter() - t0:.0f} s in all")
    print(text)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "bench_speed.json").write_text(json.dumps(
            {"sequence": str(args.sequence), "machine": cpu_model(), "cores": os.cpu_count(),
             "rows": rows, "table": text}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
