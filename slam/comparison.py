"""The paired comparison of weighting schemes over sequences and seeds: sequence entries,
seeded predictors, resumable task folders, the statistics and their Markdown tables.

Shared by the Ray sweep (``slam.sweep``, ``trust3r-sweep``) and the protocol
(``slam.protocol``, ``trust3r-compare`` / ``benchmarks/compare_schemes.py``): one
implementation of each.

A sequence entry (``parse_spec``) is one of:

- ``PATH``: a sequence folder (TUM, 7-Scenes, a bag: whatever ``datasets.open_sequence``
  reads);
- ``PATH@FIRST:STOP``: frames FIRST..STOP-1 of it (either bound may be left out);
- ``synthetic:SEED:FRAMES``: a synthetic sequence generated once into the cache
  (``datasets.defaults.default_sequence``).

A *run* is one (sequence, seed) with every scheme on the same predictions; ``METRICS`` are
compared run by run as ratios to a reference scheme (``slam.statistics``), ``CALIBRATION``
is reported as mean and std per sequence.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from datasets import defaults
from datasets.errors import Trust3RError
from slam.errors import SlamError

__all__ = ["CALIBRATION", "CALIBRATION_NOTE", "METRICS", "NO_SEED", "SequenceSpec", "aggregate",
           "check_options", "collect_values", "count", "fmt", "frame_range",
           "make_seeded_predictor", "mean_std_table_markdown", "open_spec", "overall_stats",
           "parse_resolution", "parse_spec", "per_sequence_stats", "ratio_stats",
           "ratio_table_markdown", "results_done", "sequence_name", "shown_metrics",
           "synthetic_folder"]

METRICS = ("ate_rmse", "rpe_trans_rmse", "rpe_rot_rmse")  # compared per run; lower is better
#: Pose-covariance calibration (``slam.covariance``), reported per sequence, not as ratios:
#: 1 (NEES/dof) and 0.95 (inside the bound) are calibrated, lower is not better.
CALIBRATION = ("nees_mean", "nees_inside_95", "nees_frame_mean", "nees_frame_inside_95")
NO_SEED = "none"  # seed label of a predictor without seeds
_RANGE = re.compile(r"^(\d*):(\d*)$")


# ------------------------------------------------------------------ sequence specs


@dataclass(frozen=True)
class SequenceSpec:
    """A parsed sequence entry.

    Attributes:
        text: the entry as given.
        path: the sequence folder, or None for a synthetic entry.
        first, stop: frame range [first, stop) (stop None: to the end).
        synthetic_seed, synthetic_frames: the generator's seed and length, or None.
    """

    text: str
    path: Path | None = None
    first: int = 0
    stop: int | None = None
    synthetic_seed: int | None = None
    synthetic_frames: int | None = None


def parse_spec(text: str) -> SequenceSpec:
    """``PATH``, ``PATH@FIRST:STOP`` or ``synthetic:SEED:FRAMES`` -> ``SequenceSpec``."""
    if text.startswith("synthetic:"):
        parts = text.split(":")
        try:
            seed, frames = (int(p) for p in parts[1:])
        except ValueError:
            raise SlamError(f"sequence {text!r}: expected synthetic:SEED:FRAMES with integers, "
                            "e.g. synthetic:7:300") from None
        if not 1 <= frames <= defaults.MAX_SYNTHETIC_FRAMES:
            raise SlamError(f"sequence {text[:60]!r}: FRAMES must be in [1, "
                            f"{defaults.MAX_SYNTHETIC_FRAMES}], got {frames}")
        if seed < 0 or seed > 2**63 - 1:
            raise SlamError(f"sequence {text[:60]!r}: SEED must be in [0, 2^63 - 1], got "
                            f"{seed}")
        return SequenceSpec(text, synthetic_seed=seed, synthetic_frames=frames)
    path, at, rng = text.rpartition("@")
    if not at or not _RANGE.match(rng):
        if at and ":" in rng:
            raise SlamError(f"sequence {text!r}: expected PATH@FIRST:STOP with integers, "
                            f"got range {rng!r}")
        return SequenceSpec(text, path=Path(text))
    first_s, stop_s = _RANGE.match(rng).groups()
    first = int(first_s) if first_s else 0
    stop = int(stop_s) if stop_s else None
    if stop is not None and stop <= first:
        raise SlamError(f"sequence {text!r}: empty frame range {first}:{stop}")
    return SequenceSpec(text, path=Path(path), first=first, stop=stop)


def parse_resolution(text: str, what: str = "--resolution") -> tuple[int, int]:
    """``"320x240"`` -> ``(320, 240)`` (width, height in pixels)."""
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise SlamError(f"{what}: expected WxH like 320x240 (two integers), got {text!r}") from None
    if w <= 0 or h <= 0:
        raise SlamError(f"{what}: width and height must be positive, got {text!r}")
    return w, h


def frame_range(spec: SequenceSpec, max_frames: int | None,
                stride: int = 1) -> tuple[int, int | None]:
    """Frames [first, stop) of the sequence that ``spec`` and ``max_frames`` select: at most
    ``max_frames`` frames after taking every ``stride``-th (stop None: to the end)."""
    stop = spec.stop
    if max_frames is not None:
        cap = spec.first + max_frames * stride
        stop = cap if stop is None else min(stop, cap)
    return spec.first, stop


def sequence_name(spec: SequenceSpec, folder: Path, max_frames: int | None,
                  stride: int = 1) -> str:
    """Folder-safe name of the frames a spec selects, e.g. ``redkitchen_first1000_700-1000``
    (``_s2`` appended for every second frame)."""
    first, stop = frame_range(spec, max_frames, stride)
    name = folder.name
    if first != 0 or stop is not None:
        name = f"{name}_{first}-{'end' if stop is None else stop}"
    return name if stride == 1 else f"{name}_s{stride}"


def open_spec(spec: SequenceSpec, *, folder: Path, max_frames: int | None,
              resolution: tuple[int, int], stride: int = 1):
    """The frames of ``spec`` (in ``folder``) as a re-iterable sequence with ground truth,
    opened as ``run_tum.py`` opens them (undistorted, resized to ``resolution``)."""
    first, stop = frame_range(spec, max_frames, stride)
    count = None if stop is None else -(-(stop - first) // stride)
    from datasets import open_sequence

    sequence = open_sequence(folder, first_frame=first, max_frames=count, stride=stride,
                             resize=resolution, undistort=True)
    if len(sequence) == 0:
        raise SlamError(f"sequence {spec.text!r}: no frames in range {first}:{stop}")
    if not getattr(sequence, "has_groundtruth", False):
        raise SlamError(f"sequence {spec.text!r}: no ground truth; schemes are compared on "
                        "ATE/RPE")
    return sequence


def synthetic_folder(cache: Path, seed: int, frames: int, progress: bool) -> Path:
    """The synthetic sequence ``seed``/``frames``, generated once into ``cache``
    (``datasets.defaults.default_sequence``: the cache layout and lock of run_tum.py)."""
    return defaults.default_sequence(Path(cache), frames, progress, seed=seed)


def make_seeded_predictor(name: str, seed: int, options: dict | None = None):
    """``(make_predictor(name, seed=seed, **options), True)``, or
    ``(make_predictor(name, **options), False)`` when the predictor has no ``seed`` option
    (its factory rejects the keyword)."""
    from uncertainty.predictors import make_predictor

    options = dict(options or {})
    try:
        return make_predictor(name, seed=seed, **options), True
    except (Trust3RError, TypeError) as exc:
        # Only "this factory takes no seed": any other failure (a missing checkpoint for
        # this seed, say) must not silently fall back to an unseeded predictor.
        if "unexpected keyword argument 'seed'" not in str(exc):
            raise
    return make_predictor(name, **options), False


def results_done(out_dir: Path, schemes: Sequence[str], meta: dict) -> bool:
    """True when ``out_dir/results.json`` lists every scheme in ``schemes`` for this task.

    Args:
        out_dir: a task's ``run_comparison`` folder.
        schemes: the schemes the task runs.
        meta: what identifies the task (JSON types); ``run_comparison`` wrote it as the
            header entry ``task``.

    Raises:
        SlamError: the results there were made by another task (other frames, predictor,
            ...): writing over them would silently mix two experiments.
    """
    path = Path(out_dir) / "results.json"
    if not path.is_file():
        return False
    try:
        done = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise SlamError(f"{path}: not valid JSON ({exc}); remove it to rerun") from None
    theirs = done.get("task")
    if theirs != meta:
        diff = ("no task recorded" if not isinstance(theirs, dict) else ", ".join(
            f"{k} {theirs.get(k)!r} (now {v!r})" for k, v in meta.items() if theirs.get(k) != v))
        raise SlamError(f"{path} was written by another task: {diff}; use another --out")
    return all(s in done.get("schemes", {}) for s in schemes)


def check_options(out: Path, *, workers: int | None, n_boot: int, confidence: float) -> None:
    """The options of ``run_sweep`` that need no spec, before any planning (synthetic
    sequences may take minutes to generate): ``out`` a folder or creatable, the rest in
    range. Nothing is created here."""
    if out.exists() and not out.is_dir():
        raise SlamError(f"--out {out}: exists and is not a folder")
    ancestor = out
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir() or not os.access(ancestor, os.W_OK | os.X_OK):
        raise SlamError(f"--out {out}: cannot be created in {ancestor} (not a writable "
                        "folder)")
    if workers is not None and int(workers) < 1:
        raise SlamError(f"--workers must be >= 1, got {workers}")
    if int(n_boot) < 1:
        raise SlamError(f"--n-boot must be >= 1, got {n_boot}")
    if not 0.0 < float(confidence) < 1.0:
        raise SlamError(f"--confidence must be in (0, 1), got {confidence}")


# ------------------------------------------------------------------ statistics


def collect_values(runs: Mapping[tuple[str, str], Mapping[str, Mapping]],
                   schemes: Sequence[str]) -> dict[str, dict[str, dict]]:
    """metric -> scheme -> run id -> value (None where missing).

    Args:
        runs: run id ``(sequence, seed label)`` -> results.json's ``schemes`` (scheme ->
            metrics), in run order.
        schemes: the schemes to report.
    """
    values = {m: {s: {} for s in schemes} for m in METRICS + CALIBRATION}
    for rid, done in runs.items():
        for m in METRICS + CALIBRATION:
            for s in schemes:
                values[m][s][rid] = (done.get(s) or {}).get(m)
    return values


def per_sequence_stats(values: dict[str, dict[str, dict]]) -> dict:
    """sequence -> scheme -> metric -> mean/std/n over that sequence's seeds (JSON-safe)."""
    from slam.statistics import mean_std

    sequences = list(dict.fromkeys(rid[0] for per in values[METRICS[0]].values() for rid in per))
    out = {}
    for seq in sequences:
        out[seq] = {}
        for m in METRICS + CALIBRATION:
            stats = mean_std({s: {rid[1]: v for rid, v in runs.items() if rid[0] == seq}
                              for s, runs in values[m].items()})
            for s, ms in stats.items():
                out[seq].setdefault(s, {})[m] = ms.to_dict()
    return out


def overall_stats(values: dict[str, dict[str, dict]]) -> dict:
    """scheme -> metric -> mean/std/n over every run, sequences and seeds (JSON-safe)."""
    from slam.statistics import mean_std

    out: dict = {}
    for m in METRICS + CALIBRATION:
        for s, ms in mean_std(values[m]).items():
            out.setdefault(s, {})[m] = ms.to_dict()
    return out


def ratio_stats(values: dict[str, dict[str, dict]], *, reference: str, n_boot: int,
                confidence: float, method: str) -> dict:
    """metric -> scheme -> ratio summary to ``reference`` (``slam.statistics``) with the
    per-run ratios under ``per_run`` (keys ``sequence/seed``), for ``METRICS``."""
    from slam.statistics import paired_ratios, ratio_summary

    ratios = {}
    for m in METRICS:
        ratios[m] = {}
        for s, r in paired_ratios(values[m], reference).items():
            summary = ratio_summary(r, n_boot=n_boot, confidence=confidence, method=method)
            ratios[m][s] = {**summary.to_dict(),
                            "per_run": {"/".join(rid): v for rid, v in r.as_dict().items()}}
    return ratios


def aggregate(values: dict[str, dict[str, dict]], *, reference: str, n_boot: int,
              confidence: float, method: str) -> dict:
    """Per-sequence mean/std over seeds and per-scheme ratio summaries (JSON-safe)."""
    return {"per_sequence": per_sequence_stats(values),
            "ratios": ratio_stats(values, reference=reference, n_boot=n_boot,
                                  confidence=confidence, method=method)}


# ------------------------------------------------------------------ Markdown tables


def fmt(value, spec: str = ".4f") -> str:
    return "-" if value is None else format(value, spec)


def count(n: int, what: str) -> str:
    return f"{n} {what}{'' if n == 1 else 's'}"


def ratio_table_markdown(ratios: dict, schemes: Sequence[str]) -> list[str]:
    """Lines of the ratio table: per scheme the mean ratio [interval] of each metric, the
    geometric mean ATE ratio and the number of runs."""
    from slam.evaluation import COLUMNS

    heads = [COLUMNS[m].header.split(" (")[0] for m in METRICS]
    lines = ["| scheme | " + " | ".join(heads) + " | geo. mean ATE | runs |",
             "|---|" + "---:|" * (len(METRICS) + 2)]
    for s in schemes:
        cells = []
        for m in METRICS:
            r = ratios[m][s]
            cell = fmt(r["mean"], ".3f")
            if r["ci_low"] is not None:
                cell += f" [{r['ci_low']:.3f}, {r['ci_high']:.3f}]"
            cells.append(cell)
        ate = ratios[METRICS[0]][s]
        lines.append(f"| {s} | " + " | ".join(cells)
                     + f" | {fmt(ate['geometric_mean'], '.3f')} | {ate['n']} |")
    return lines


def shown_metrics(tables: Sequence[dict]) -> tuple[str, ...]:
    """``METRICS`` and the calibration metrics that any scheme -> metric table has."""
    return METRICS + tuple(m for m in CALIBRATION if any(
        m in per.get(s, {}) for per in tables for s in per))


def mean_std_table_markdown(per: dict, schemes: Sequence[str],
                            shown: Sequence[str]) -> list[str]:
    """Lines of a table of mean ± std per scheme (rows) and metric (columns ``shown``);
    ``per``: scheme -> metric -> ``{"mean", "std", "n"}``."""
    from slam.evaluation import COLUMNS

    lines = ["| scheme | " + " | ".join(COLUMNS[m].header for m in shown) + " | runs |",
             "|---|" + "---:|" * (len(shown) + 1)]
    for s in schemes:
        cells = []
        for m in shown:
            ms = per[s].get(m, {"mean": None, "std": None})
            cell = fmt(ms["mean"], COLUMNS[m].fmt)
            if ms["std"] is not None:
                cell += f" ± {ms['std']:{COLUMNS[m].fmt}}"
            cells.append(cell)
        lines.append(f"| {s} | " + " | ".join(cells) + f" | {per[s][METRICS[0]]['n']} |")
    return lines


CALIBRATION_NOTE = ("NEES/dof and the fraction inside the 95 % chi-square bound measure the "
                    "pose covariances (`slam.covariance`): 1 and 0.95 are calibrated.")
