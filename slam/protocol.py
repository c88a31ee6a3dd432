"""The protocol: a paired comparison of weighting schemes over sequences and seeds.

A single SLAM run proves little about which scheme is better (orderings flip with tiny
numerical differences). A *run* here is one (sequence, seed) pair: the predictor for seed k
is ``make_predictor(NAME, seed=k)`` (which head-training seed's checkpoint to load), and
every scheme of a run tracks the same frames with the same predictions
(``slam.experiment.run_comparison``). Schemes are then compared run by run as ratios to
the reference scheme (``slam.statistics``), with a bootstrap interval over runs that
resamples sequences, then seeds within them.

A predictor without a ``seed`` option (e.g. ``sensor``) ignores the seeds: one run per
sequence, stored under seed ``none`` (the outputs say so). Sequence entries are
``slam.comparison.parse_spec``'s (``PATH``, ``PATH@FIRST:STOP``, ``synthetic:SEED:FRAMES``).

Output of ``run_protocol`` (resumable: a task whose results.json already lists every
requested scheme, made by the same task, is skipped)::

    DIR/<sequence>/<seed>/   run_comparison's output (results.json, trajectories, plots)
    DIR/compare.json         runs, per-sequence mean/std, per-scheme ratio summaries
    DIR/compare.md           the same as Markdown tables, the command line at the top
    DIR/ratios.png           per-scheme mean ratio with its interval, one panel per metric

Command lines: ``trust3r-compare`` (``trust3r_cli.main_compare``) and the benchmark script
``benchmarks/compare_schemes.py``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from datasets import defaults
from slam.comparison import (
    CALIBRATION_NOTE,
    METRICS,
    NO_SEED,
    SequenceSpec,
    aggregate,
    check_options,
    collect_values,
    count,
    frame_range,
    make_seeded_predictor,
    mean_std_table_markdown,
    open_spec,
    parse_resolution,
    parse_spec,
    ratio_table_markdown,
    results_done,
    sequence_name,
    shown_metrics,
    synthetic_folder,
)
from slam.errors import SlamError

log = logging.getLogger(__name__)

BOOTSTRAP_METHODS = ("auto", "plain", "cluster")


def parse_seeds(text: str) -> list[int]:
    """``"0,1,2"`` -> ``[0, 1, 2]`` (distinct integers)."""
    try:
        seeds = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise SlamError(f"--seeds: expected comma-separated integers like 0,1,2, got {text!r}") \
            from None
    if not seeds or len(set(seeds)) != len(seeds):
        raise SlamError(f"--seeds: expected distinct integers like 0,1,2, got {text!r}")
    return seeds


def parse_option(text: str) -> tuple[str, str | int | float | bool]:
    """``"KEY=VALUE"`` -> ``(KEY, VALUE)`` (a predictor option). VALUE is an int when it
    reads as one (``seed=1``), a float when it reads as one (``min_depth=0.3``), a bool for
    ``true`` / ``false``, else the string (``checkpoint_dir=DIR``)."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise SlamError(f"--predictor-option {text!r}: expected KEY=VALUE")
    key = key.strip()
    if not key.isidentifier():
        raise SlamError(f"--predictor-option {text!r}: KEY must be an option name")
    if value.lower() in ("true", "false"):
        return key, value.lower() == "true"
    if len(value) <= 20:  # no 4300-digit integers: those stay strings and fail as such
        for kind in (int, float):
            try:
                number = kind(value)
            except ValueError:
                continue
            if kind is float and not math.isfinite(number):
                break
            return key, number
    return key, value


@dataclass(frozen=True)
class Task:
    """One run of the protocol.

    Attributes:
        sequence: name, also the folder under the output folder.
        spec: the parsed sequence entry.
        folder: the sequence folder (a synthetic one in the cache).
        seed: the predictor's seed, None when the predictor has no seeds.
        out: the run's ``run_comparison`` folder.
    """

    sequence: str
    spec: SequenceSpec
    folder: Path
    seed: int | None
    out: Path

    @property
    def seed_label(self) -> str:
        return NO_SEED if self.seed is None else str(self.seed)

    @property
    def run_id(self) -> tuple[str, str]:
        return (self.sequence, self.seed_label)


def task_metadata(task: Task, *, max_frames: int | None, predictor: str,
                  predictor_options: Mapping[str, object], resolution: str,
                  config_path: str | Path | None) -> dict:
    """What identifies a task's results: a results.json with other values is not ours."""
    first, stop = frame_range(task.spec, max_frames)
    return {"sequence": task.sequence, "folder": str(task.folder.resolve()),
            "frames": [first, stop], "seed": task.seed, "predictor": predictor,
            "predictor_options": sorted(f"{k}={v}" for k, v in predictor_options.items()),
            "resolution": resolution,
            "config": str(Path(config_path).resolve()) if config_path else None}


def task_done(task: Task, schemes, meta: dict) -> bool:
    """True when ``task.out/results.json`` lists every scheme in ``schemes`` for this task
    (``slam.comparison.results_done``; results of another task are a ``SlamError``)."""
    return results_done(task.out, schemes, meta)


def collect(tasks: list[Task], schemes) -> dict[str, dict[str, dict]]:
    """metric -> scheme -> run id -> value, read from every task's results.json."""
    return collect_values({task.run_id: json.loads((task.out / "results.json").read_text())
                           ["schemes"] for task in tasks}, schemes)


# ------------------------------------------------------------------ the run


def run_protocol(*, sequences: Sequence[str], schemes: Sequence[str], reference: str,
                 out: str | Path, seeds: Sequence[int] = (0,), predictor: str = "trust3r",
                 predictor_options: Mapping[str, object] | None = None,
                 max_frames: int | None = None, resolution: str = "320x240",
                 config_path: str | Path | None = None, n_boot: int = 10000,
                 confidence: float = 0.95, bootstrap: str = "auto",
                 cache: str | Path | None = None, command: str = "",
                 generate_progress: bool = False,
                 task_progress: Callable[[Task], Callable | None] | None = None,
                 on_plan: Callable[[list[Task]], None] | None = None,
                 on_task: Callable[[Task, bool], None] | None = None) -> dict:
    """Run (or resume) the protocol and write ``compare.json``, ``compare.md`` and
    ``ratios.png`` into ``out``.

    Args:
        sequences: sequence entries (``slam.comparison.parse_spec``).
        schemes: the schemes every run tracks (repeats dropped).
        reference: the scheme the others are divided by (one of ``schemes``).
        out: output folder.
        seeds: predictor seeds (ignored by a predictor without seeds).
        predictor: registered predictor name; ``predictor_options`` its factory's options.
        max_frames: at most this many frames of each sequence.
        resolution: tracking resolution ``"WxH"``.
        config_path: a YAML/JSON ``PipelineConfig`` file (unknown keys rejected), or None.
        n_boot, confidence, bootstrap: the interval (``slam.statistics.ratio_summary``;
            bootstrap ``auto``, ``plain`` or ``cluster``).
        cache: folder of the synthetic sequences (default ``datasets.defaults.DEFAULT_CACHE``).
        command: the command line recorded at the top of compare.md.
        generate_progress: draw a bar while a synthetic sequence is generated.
        task_progress: ``task -> run_comparison progress factory`` (or None) for each run.
        on_plan: called once with every task, before the first run.
        on_task: called after each task with (task, skipped).

    Returns:
        The report (the content of compare.json).
    """
    from slam.config import PipelineConfig, load_config
    from slam.experiment import run_comparison, scheme_fields

    schemes = list(dict.fromkeys(s.strip() for s in schemes if s.strip()))
    for s in schemes:
        scheme_fields(s)  # unknown name -> error listing the valid ones
    if reference not in schemes:
        raise SlamError(f"--reference {reference!r} is not among --schemes {','.join(schemes)}")
    if max_frames is not None and max_frames < 1:
        raise SlamError(f"--max-frames must be >= 1, got {max_frames}")
    if bootstrap not in BOOTSTRAP_METHODS:
        raise SlamError(f"bootstrap must be one of {', '.join(BOOTSTRAP_METHODS)}, got "
                        f"{bootstrap!r}")
    seeds = list(seeds)
    if not seeds or len(set(seeds)) != len(seeds):
        raise SlamError(f"seeds: expected distinct integers, got {seeds}")
    size = parse_resolution(resolution)
    config = load_config(config_path, base=PipelineConfig()) if config_path else PipelineConfig()
    out = Path(out)
    check_options(out.resolve(), workers=None, n_boot=n_boot,
                  confidence=confidence)  # --out a file: refused before any run
    cache = Path(cache) if cache is not None else defaults.DEFAULT_CACHE
    options = dict(predictor_options or {})

    # Plan: open every sequence first, so a bad entry fails before hours of runs.
    opened = {}
    for text in sequences:
        spec = parse_spec(text)
        folder = spec.path
        if folder is None:
            folder = synthetic_folder(cache, spec.synthetic_seed, spec.synthetic_frames,
                                      progress=generate_progress)
        name = sequence_name(spec, folder, max_frames)
        if name in opened:
            raise SlamError(f"sequences {opened[name][0].text!r} and {text!r} have the same "
                            f"name {name!r}")
        opened[name] = (spec, folder, open_spec(spec, folder=folder, max_frames=max_frames,
                                                resolution=size))
    model, seeded = make_seeded_predictor(predictor, seeds[0], options)
    if not seeded:
        log.warning("predictor %s has no seed option: --seeds ignored, one run per sequence",
                    predictor)
    tasks = [Task(name, spec, folder, seed, out / name / (str(seed) if seeded else NO_SEED))
             for seed in (seeds if seeded else [None])
             for name, (spec, folder, _) in opened.items()]

    if on_plan is not None:
        on_plan(tasks)
    runs, current_seed = [], seeds[0] if seeded else None
    for task in tasks:
        meta = task_metadata(task, max_frames=max_frames, predictor=predictor,
                             predictor_options=options, resolution=resolution,
                             config_path=config_path)
        skipped = task_done(task, schemes, meta)
        if not skipped:
            if task.seed != current_seed:
                model, _ = make_seeded_predictor(predictor, task.seed, options)
                current_seed = task.seed
            run_comparison(opened[task.sequence][2], model, schemes, task.out, config=config,
                           progress_factory=task_progress(task) if task_progress else None,
                           sequence_name=task.sequence, metadata={"task": meta})
        else:
            log.info("%s/%s: done before, skipped", task.sequence, task.seed_label)
        runs.append({"sequence": task.sequence, "seed": task.seed_label,
                     "dir": str(task.out.relative_to(out)), "skipped": skipped})
        if on_task is not None:
            on_task(task, skipped)

    stats = aggregate(collect(tasks, schemes), reference=reference, n_boot=n_boot,
                      confidence=confidence, method=bootstrap)
    method = "plain" if bootstrap == "plain" else "cluster"
    report = {"command": command, "predictor": predictor, "seeded": seeded,
              "seeds": seeds, "reference": reference, "schemes": schemes,
              "metrics": list(METRICS), "confidence": confidence, "n_boot": n_boot,
              "bootstrap": method,
              "sequences": {name: spec.text for name, (spec, _, _) in opened.items()},
              "runs": runs, **stats, "pipeline_config": dataclasses.asdict(config)}
    if not seeded:
        report["note"] = (f"predictor {predictor!r} has no seeds: one run per sequence; "
                          "--seeds ignored")
    write_report(out, report)
    return report


# ------------------------------------------------------------------ report


def report_markdown(report: dict) -> str:
    """compare.md: the command, the ratio table and the per-sequence tables."""
    ref, conf = report["reference"], report["confidence"]
    lines = ["# Paired comparison of weighting schemes", "", f"`{report['command']}`", ""]
    seeds = (f"seeds {', '.join(map(str, report['seeds']))}" if report["seeded"] else
             f"predictor has no seeds: one run per sequence (--seeds "
             f"{','.join(map(str, report['seeds']))} ignored)")
    n_runs, n_seq = len(report["runs"]), len(report["per_sequence"])
    lines += [f"Predictor `{report['predictor']}`, {seeds}; {count(n_runs, 'run')} over "
              f"{count(n_seq, 'sequence')}; reference `{ref}`. Intervals: "
              f"{conf:.0%} percentile bootstrap of the mean per-run ratio "
              f"({report['bootstrap']}, {report['n_boot']} resamples; cluster = sequences, "
              "then seeds within them)"
              + ("; one run gives no interval." if n_runs < 2 else "."), ""]
    lines += [f"## Ratio to `{ref}` (mean over runs [{conf:.0%} interval]; < 1 is better)", ""]
    lines += ratio_table_markdown(report["ratios"], report["schemes"])
    shown = shown_metrics(list(report["per_sequence"].values()))
    lines += ["", "## Per sequence (mean ± std over seeds)", "", CALIBRATION_NOTE, ""]
    for seq, per in report["per_sequence"].items():
        lines += [f"### {seq}", ""] + mean_std_table_markdown(per, report["schemes"], shown)
        lines.append("")
    return "\n".join(lines)


def write_report(out: Path, report: dict) -> None:
    """``out/compare.json``, ``out/compare.md`` (atomic) and ``out/ratios.png``."""
    from slam import plotting
    from slam.results_io import write_json_atomic, write_text_atomic

    write_json_atomic(out / "compare.json", report)
    write_text_atomic(out / "compare.md", report_markdown(report))
    intervals = {m: {s: (r["mean"], r["ci_low"], r["ci_high"]) for s, r in per.items()}
                 for m, per in report["ratios"].items()}
    plotting.plot_ratio_intervals(out / "ratios.png", intervals, reference=report["reference"],
                                  title=f"ratio to {report['reference']} over "
                                        f"{len(report['runs'])} runs")
