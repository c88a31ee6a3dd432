"""Sweeps: many (sequence, predictor, seed) tasks on Ray, compared with paired statistics.

    trust3r-sweep SPEC.yaml --out DIR [--address ADDRESS] [--workers N]
                  [--reference conf] [--n-boot N] [--cache DIR] [--no-progress]

(``python -m slam.sweep`` is the same command; its command line lives in
``trust3r_cli.main_sweep``.)

One *task* is one (sequence, predictor, seed): ``slam.experiment.run_comparison`` runs every
scheme of the task in lockstep on the same predictions (the predictor runs once per frame),
and writes ``DIR/<sequence>/<predictor>/<seed>/`` (``<scheme>/trajectory.txt`` as
``run_tum.py`` writes it, ``results.json``, plots). Tasks are independent Ray tasks
(``num_cpus=1``, one thread each): without ``--address`` (and no ``RAY_ADDRESS``) a local
Ray instance with ``--workers`` CPUs (default: the machine's cores) runs them; with one, the
driver joins that cluster as it is. Workers write to DIR directly, so on a cluster DIR (and
the data, and the synthetic cache) must be on a file system every node sees at the same
absolute path (``docs/SWEEP.md``).

Resumable: a task whose ``results.json`` lists every scheme and was made by the same task
(its ``task`` header) is skipped; results made by another task are an error before any
work. A task that fails is reported with its error (one line) and the others go on.

SPEC (YAML; unknown keys and wrong types are errors naming the file and the key)::

    sequences:            # TUM / 7-Scenes folders, PATH@FIRST:STOP, synthetic:SEED:FRAMES
      - /data/tum/rgbd_dataset_freiburg1_desk
      - /data/7scenes/redkitchen_first1000@700:1000
      - synthetic:7:660
    predictors: [trust3r, sensor]    # or {name: trust3r, options: {...}, label: t3r}
    schemes: all          # or a list; all = every scheme the predictor supports,
                          # standard = the standard comparison (weights.standard_schemes)
    seeds: [0, 1, 2]      # head-training seeds (default [0]); unseeded predictors run once
    max_frames: 300       # at most N frames of each sequence (after the stride)
    stride: 1             # every K-th frame
    resolution: 320x240   # tracking resolution WxH
    config:               # PipelineConfig overrides, as in run_tum.py --config
      loops: {enabled: false}

Relative sequence paths are relative to the current directory (as for ``run_tum.py``);
the driver resolves them before sending tasks.

Output: ``DIR/sweep.json`` (one row per task and scheme with its metrics or the task's
error, the tasks, and per predictor the aggregates) and ``DIR/sweep.md``. Ctrl-C cancels
the running tasks and writes both for what finished. Exit code 0; 1 for a bad spec (one
line ``error: ...``, nothing run) or when any task failed; 130 when interrupted.

The sequence entries, the statistics (``collect_values``, ``aggregate``, ``overall_stats``)
and the Markdown tables are ``slam.comparison``'s, shared with the protocol
(``slam.protocol``, ``benchmarks/compare_schemes.py``): one implementation; they are
re-exported here for existing callers.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import re
import sys
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from datasets import defaults
from datasets.errors import Trust3RError
from slam.comparison import (
    CALIBRATION_NOTE,
    METRICS,
    NO_SEED,
    SequenceSpec,
    check_options,
    collect_values,
    count,
    frame_range,
    make_seeded_predictor,
    mean_std_table_markdown,
    open_spec,
    overall_stats,
    parse_resolution,
    parse_spec,
    per_sequence_stats,
    ratio_stats,
    ratio_table_markdown,
    results_done,
    sequence_name,
    shown_metrics,
    synthetic_folder,
)
from slam.errors import ConfigError, SlamError

log = logging.getLogger(__name__)

REPO = Path(__file__).resolve().parents[1]
#: Thread pools pinned to one thread in every worker, so N workers use N cores.
THREAD_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
RAY_REQUIREMENT = "ray>=2.40,<2.62"


# ------------------------------------------------------------------ the spec file


@dataclass(frozen=True)
class PredictorSpec:
    """One ``predictors`` entry.

    Attributes:
        name: registered predictor name (``uncertainty.predictors.PREDICTORS``).
        options: keyword options of its factory (JSON types), e.g. ``checkpoint_dir``.
        label: folder name under ``DIR/<sequence>/`` (default: ``name``).
    """

    name: str
    options: tuple[tuple[str, object], ...] = ()
    label: str = ""

    @property
    def folder(self) -> str:
        return self.label or self.name


@dataclass(frozen=True)
class SweepSpec:
    """A sweep spec file (see the module docstring); every field has been checked.

    Attributes:
        path: the file it was read from ('' when built from a mapping).
        sequences: sequence entries (``parse_spec`` syntax), relative paths as given.
        predictors: the predictors, labels distinct.
        schemes: scheme names, or None for the set ``scheme_set``.
        scheme_set: with ``schemes`` None, the scheme set each predictor runs
            (``uncertainty.weights.SCHEME_SETS``): "all" it supports, or "standard".
        seeds: head-training seeds (distinct).
        max_frames: at most this many frames per sequence (after the stride), or None.
        stride: every stride-th frame.
        resolution: tracking resolution "WxH", pixels.
        config: ``PipelineConfig`` overrides (nested mapping, ``slam.config`` format).
    """

    sequences: tuple[str, ...]
    predictors: tuple[PredictorSpec, ...]
    schemes: tuple[str, ...] | None = None
    scheme_set: str = "all"
    seeds: tuple[int, ...] = (0,)
    max_frames: int | None = None
    stride: int = 1
    resolution: str = "320x240"
    config: Mapping = field(default_factory=dict)
    path: str = ""

    def pipeline_config(self):
        """The ``PipelineConfig`` with ``config`` applied (as ``run_tum.py --config``)."""
        from slam.config import PipelineConfig, config_from_dict

        try:
            return config_from_dict(dict(self.config), base=PipelineConfig())
        except ConfigError as exc:
            raise ConfigError(f"{self.path or 'spec'}: {exc}") from exc


SPEC_KEYS = ("sequences", "predictors", "schemes", "seeds", "max_frames", "stride",
             "resolution", "config")
_PREDICTOR_KEYS = ("name", "options", "label")
_LABEL = re.compile(r"^[A-Za-z0-9._-]+$")


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _reject_unknown(data: dict, valid: Sequence[str], where: str) -> None:
    unknown = [k for k in data if k not in valid]
    if unknown:
        keys = ", ".join(repr(k) for k in unknown)
        raise ConfigError(f"{where}: unknown key{'s' if len(unknown) > 1 else ''} {keys} "
                          f"(valid: {', '.join(valid)})")


def _str_list(value, where: str, what: str) -> tuple[str, ...]:
    if not isinstance(value, list) or not value or not all(isinstance(v, str) and v.strip()
                                                           for v in value):
        raise ConfigError(f"{where}: expected a non-empty list of {what}, got {value!r}")
    if len(set(value)) != len(value):
        raise ConfigError(f"{where}: {what} are repeated in {value!r}")
    return tuple(v.strip() for v in value)


def _predictor_spec(entry, where: str) -> PredictorSpec:
    if isinstance(entry, str) and entry.strip():
        return PredictorSpec(entry.strip())
    if not isinstance(entry, dict):
        raise ConfigError(f"{where}: expected a predictor name or a mapping with keys "
                          f"{', '.join(_PREDICTOR_KEYS)}, got {entry!r}")
    _reject_unknown(entry, _PREDICTOR_KEYS, where)
    name, options, label = entry.get("name"), entry.get("options", {}), entry.get("label", "")
    if not isinstance(name, str) or not name.strip():
        raise ConfigError(f"{where}.name: expected a predictor name, got {name!r}")
    if not isinstance(options, dict) or not all(isinstance(k, str) for k in options):
        raise ConfigError(f"{where}.options: expected a mapping of option names, got "
                          f"{options!r}")
    if not isinstance(label, str) or (label and not _LABEL.match(label)):
        raise ConfigError(f"{where}.label: expected a folder-safe name (letters, digits, "
                          f"'.', '_', '-'), got {label!r}")
    return PredictorSpec(name.strip(), tuple(sorted(options.items())), label)


def spec_from_dict(data, where: str = "spec") -> SweepSpec:
    """A ``SweepSpec`` from the parsed YAML mapping; ``where`` prefixes every error."""
    from uncertainty import weights

    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping with keys {', '.join(SPEC_KEYS)}, "
                          f"got {type(data).__name__}")
    _reject_unknown(data, SPEC_KEYS, where)
    for key in ("sequences", "predictors"):
        if key not in data:
            raise ConfigError(f"{where}: missing key {key!r}")
    sequences = _str_list(data["sequences"], f"{where}: sequences", "sequence entries")
    for text in sequences:
        try:
            parse_spec(text)
        except SlamError as exc:
            raise ConfigError(f"{where}: sequences: {exc}") from None
    raw = data["predictors"]
    if not isinstance(raw, list) or not raw:
        raise ConfigError(f"{where}: predictors: expected a non-empty list, got {raw!r}")
    predictors = tuple(_predictor_spec(e, f"{where}: predictors[{k}]") for k, e in enumerate(raw))
    labels = [p.folder for p in predictors]
    if len(set(labels)) != len(labels):
        raise ConfigError(f"{where}: predictors: the folder names {labels} repeat; give the "
                          "entries distinct labels")
    schemes, scheme_set = data.get("schemes", "all"), "all"
    if isinstance(schemes, str) and schemes in weights.SCHEME_SETS:
        schemes, scheme_set = None, schemes
    else:
        sets = " or ".join(repr(k) for k in weights.SCHEME_SETS)
        schemes = _str_list(schemes, f"{where}: schemes", f"scheme names (or {sets})")
        for s in schemes:
            try:
                weights.scheme_fields(s)
            except Trust3RError as exc:
                raise ConfigError(f"{where}: schemes: {exc}") from None
    seeds = data.get("seeds", [0])
    if not isinstance(seeds, list) or not seeds or not all(_is_int(s) for s in seeds) \
            or len(set(seeds)) != len(seeds):
        raise ConfigError(f"{where}: seeds: expected a list of distinct integers like "
                          f"[0, 1, 2], got {seeds!r}")
    max_frames = data.get("max_frames")
    if max_frames is not None and not (_is_int(max_frames) and max_frames >= 1):
        raise ConfigError(f"{where}: max_frames: expected an integer >= 1 (or null), got "
                          f"{max_frames!r}")
    stride = data.get("stride", 1)
    if not (_is_int(stride) and stride >= 1):
        raise ConfigError(f"{where}: stride: expected an integer >= 1, got {stride!r}")
    resolution = data.get("resolution", "320x240")
    if not isinstance(resolution, str):
        raise ConfigError(f"{where}: resolution: expected WxH like 320x240, got {resolution!r}")
    try:
        parse_resolution(resolution, what="resolution")
    except SlamError as exc:
        raise ConfigError(f"{where}: {exc}") from None
    config = data.get("config") or {}
    if not isinstance(config, dict):
        raise ConfigError(f"{where}: config: expected a mapping of PipelineConfig sections, "
                          f"got {config!r}")
    spec = SweepSpec(sequences=sequences, predictors=predictors, schemes=schemes,
                     scheme_set=scheme_set,
                     seeds=tuple(seeds), max_frames=max_frames, stride=stride,
                     resolution=resolution, config=config, path=where)
    spec.pipeline_config()  # unknown or badly typed config keys fail here
    return spec


def load_spec(path: str | Path) -> SweepSpec:
    """Read and check a sweep spec file (YAML or JSON; read by
    ``datasets.config_file.load_mapping``: duplicate keys, a non-mapping top level, deep
    nesting and integers outside int64 are errors naming the file and line)."""
    from datasets.config_file import load_mapping

    path = Path(path)
    data = load_mapping(path, error=ConfigError, what="sweep spec")
    return spec_from_dict(data, str(path))


# ------------------------------------------------------------------ tasks


@dataclass(frozen=True)
class SweepTask:
    """One (sequence, predictor, seed): every scheme in lockstep (``run_comparison``).

    Attributes:
        sequence: the sequence's name (folder under DIR).
        spec: its parsed entry.
        folder: absolute sequence folder (a synthetic one in the cache).
        predictor: the predictor.
        seed: head-training seed, or None for a predictor without seeds.
        schemes: the schemes run, in order.
        out: absolute ``run_comparison`` folder ``DIR/<sequence>/<predictor>/<seed>``.
        max_frames, stride, resolution: the frame selection (``open_spec``).
        config: the resolved ``PipelineConfig``.
        metadata: what identifies the task (JSON types), results.json's ``task`` header.
    """

    sequence: str
    spec: SequenceSpec
    folder: Path
    predictor: PredictorSpec
    seed: int | None
    schemes: tuple[str, ...]
    out: Path
    max_frames: int | None
    stride: int
    resolution: tuple[int, int]
    config: object
    metadata: dict

    @property
    def seed_label(self) -> str:
        return NO_SEED if self.seed is None else str(self.seed)

    @property
    def key(self) -> str:
        return f"{self.sequence}/{self.predictor.folder}/{self.seed_label}"


@dataclass(frozen=True)
class TaskOutcome:
    """What a task left: status "done", "skipped", "failed", "interrupted" or "pending"
    (not started), its error (one line) if any, wall and CPU seconds in the worker (the
    worker process's CPU time, all its threads), and the schemes' metrics (results.json's
    ``schemes``; partial for a failed task)."""

    status: str
    error: str | None = None
    seconds: float | None = None
    schemes: dict = field(default_factory=dict)
    cpu_seconds: float | None = None


def one_line(exc: BaseException) -> str:
    """``Type: first line of the message``."""
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}".rstrip(": ")


def _read_schemes(out: Path) -> dict:
    try:
        return json.loads((Path(out) / "results.json").read_text()).get("schemes", {})
    except (OSError, json.JSONDecodeError):
        return {}


def _limit_threads(n: int) -> None:
    # slam does not import torch: pin its pool only where the predictor brought it in.
    torch = sys.modules.get("torch")
    if torch is not None and torch.get_num_threads() != n:
        torch.set_num_threads(n)
    cv2 = sys.modules.get("cv2")
    if cv2 is not None:
        cv2.setNumThreads(n)


def run_task(task: SweepTask, *, counter=None, threads: int | None = None) -> TaskOutcome:
    """Run one task in this process: open its frames, build its predictor, run every scheme
    (``run_comparison``, writing ``task.out``). Any exception becomes a "failed" outcome
    with its one-line error, so one bad task does not stop a sweep.

    Args:
        task: the task.
        counter: a ``FrameCounter`` actor handle, told about tracked frames; or None.
        threads: pin torch's and OpenCV's thread pools to this many threads (None: leave
            them; Ray workers pass 1).
    """
    from slam.experiment import run_comparison
    from uncertainty.predictors import make_predictor

    t0, c0 = time.perf_counter(), time.process_time()
    try:
        sequence = open_spec(task.spec, folder=task.folder, max_frames=task.max_frames,
                             resolution=task.resolution, stride=task.stride)
        options = dict(task.predictor.options)
        if task.seed is None:
            predictor = make_predictor(task.predictor.name, **options)
        else:
            predictor = make_predictor(task.predictor.name, seed=task.seed, **options)
        if threads is not None:
            _limit_threads(threads)
        run_comparison(sequence, predictor, task.schemes, task.out, config=task.config,
                       progress_factory=_counter_factory(counter) if counter else None,
                       sequence_name=task.sequence,
                       metadata={"task": task.metadata})
    except Exception as exc:
        log.warning("%s failed: %s", task.key, one_line(exc))
        return TaskOutcome("failed", one_line(exc), time.perf_counter() - t0,
                           _read_schemes(task.out), time.process_time() - c0)
    return TaskOutcome("done", None, time.perf_counter() - t0, _read_schemes(task.out),
                       time.process_time() - c0)


def _counter_factory(counter, every: int = 10):
    """``run_comparison``'s progress factory feeding ``counter`` with the frames tracked,
    summed over the schemes (they run in lockstep: each frame counts once per scheme)."""
    def factory(schemes, total):
        sent = [0]
        k = len(schemes)

        def progress(n, step):
            if n - sent[0] >= every or n == total:
                counter.add.remote(k * (n - sent[0]))
                sent[0] = n

        return progress

    return factory


class FrameCounter:
    """Frames tracked so far over the whole sweep (a Ray actor; workers add to it)."""

    def __init__(self):
        self.frames = 0

    def add(self, n: int) -> None:
        self.frames += int(n)

    def total(self) -> int:
        return self.frames


def _task_metadata(sequence: str, spec: SequenceSpec, folder: Path, predictor: PredictorSpec,
                   seed: int | None, sweep: SweepSpec) -> dict:
    first, stop = frame_range(spec, sweep.max_frames, sweep.stride)
    meta = {"sequence": sequence, "folder": str(folder), "frames": [first, stop],
            "stride": sweep.stride, "seed": seed, "predictor": predictor.name,
            "predictor_options": [list(kv) for kv in predictor.options],
            "resolution": sweep.resolution, "config": dict(sweep.config)}
    return json.loads(json.dumps(meta))  # as results.json gives it back


@dataclass(frozen=True)
class PredictorPlan:
    """A predictor as the sweep runs it: whether it has seeds, the seeds it runs (labels)
    and its schemes."""

    spec: PredictorSpec
    seeded: bool
    seeds: tuple[str, ...]
    schemes: tuple[str, ...]


def plan_sweep(sweep: SweepSpec, out: Path, *, cache: Path, progress: bool = False
               ) -> tuple[list[SweepTask], dict[str, PredictorPlan]]:
    """Every task of ``sweep``, checked before any run: each sequence is opened (a bad entry
    fails here, before hours of work; synthetic ones are generated into ``cache``), each
    predictor is built once and predicts one frame, to learn whether it takes a seed and
    which schemes it supports (``schemes: all`` or ``standard``, or the listed ones it
    supports).

    Returns:
        (tasks in run order: sequence-major, then predictor, then seed;
        predictor folder -> ``PredictorPlan``).
    """
    from slam.experiment import compatible_schemes
    from uncertainty import weights

    resolution = parse_resolution(sweep.resolution, what="resolution")
    config = sweep.pipeline_config()
    out = Path(out).resolve()
    opened = {}
    for text in sweep.sequences:
        spec = parse_spec(text)
        if spec.path is None:
            folder = synthetic_folder(Path(cache), spec.synthetic_seed, spec.synthetic_frames,
                                      progress=progress)
        else:
            folder = spec.path
            spec = dataclasses.replace(spec, path=spec.path.resolve())
        folder = Path(folder).resolve()
        name = sequence_name(spec, folder, sweep.max_frames, sweep.stride)
        if name in opened:
            raise SlamError(f"sequences {opened[name][0].text!r} and {text!r} have the same "
                            f"name {name!r}")
        opened[name] = (spec, folder, open_spec(spec, folder=folder, max_frames=sweep.max_frames,
                                                resolution=resolution, stride=sweep.stride))
    plans = {}
    for p in sweep.predictors:
        predictor, seeded = make_seeded_predictor(p.name, sweep.seeds[0], dict(p.options))
        probe = _probe(predictor, [s for _, _, s in opened.values()])
        supported = compatible_schemes(probe)
        if sweep.schemes is None:
            schemes = tuple(weights.scheme_set(sweep.scheme_set, probe))
        else:
            schemes = tuple(s for s in sweep.schemes if s in supported)
            if not schemes:
                raise SlamError(f"predictor {p.folder!r} supports none of the schemes "
                                f"{', '.join(sweep.schemes)}; it supports {', '.join(supported)}")
            left = [s for s in sweep.schemes if s not in schemes]
            if left:
                log.info("predictor %s: schemes %s not supported, not run", p.folder,
                         ",".join(left))
        seeds = tuple(str(s) for s in sweep.seeds) if seeded else (NO_SEED,)
        if not seeded and len(sweep.seeds) > 1:
            log.warning("predictor %s has no seed option: seeds ignored, one run per sequence",
                        p.folder)
        plans[p.folder] = PredictorPlan(p, seeded, seeds, schemes)
    if sweep.schemes is not None:
        unused = [s for s in sweep.schemes
                  if not any(s in plan.schemes for plan in plans.values())]
        if unused:
            raise SlamError(f"schemes {', '.join(unused)}: no predictor of the sweep supports "
                            "them")
    tasks = []
    for name, (spec, folder, _) in opened.items():
        for label, plan in plans.items():
            for seed in (sweep.seeds if plan.seeded else (None,)):
                seed_label = NO_SEED if seed is None else str(seed)
                tasks.append(SweepTask(
                    sequence=name, spec=spec, folder=folder, predictor=plan.spec, seed=seed,
                    schemes=plan.schemes, out=out / name / label / seed_label,
                    max_frames=sweep.max_frames, stride=sweep.stride, resolution=resolution,
                    config=config,
                    metadata=_task_metadata(name, spec, folder, plan.spec, seed, sweep)))
    return tasks, plans


def _probe(predictor, sequences):
    # One frame is enough to know the prediction's fields; a sequence whose first frame
    # cannot be read is left to its task to fail (and be reported).
    error = None
    for sequence in sequences:
        try:
            frame = sequence[0]
        except Trust3RError as exc:
            error = error or exc
            continue
        return predictor.predict(frame)
    raise error


# ------------------------------------------------------------------ Ray


def _ray():
    try:
        import ray
    except ImportError:
        raise SlamError(f"sweeps run on Ray, which is not installed: pip install "
                        f"'{RAY_REQUIREMENT}'") from None
    return ray


def init_ray(address: str | None = None, workers: int | None = None) -> bool:
    """Connect to Ray: the cluster at ``address`` (or ``RAY_ADDRESS``) as it is, else a new
    local instance with ``workers`` CPUs (default ``os.cpu_count()``). Every worker of the
    job gets ``THREAD_ENV``. Returns False when Ray was already initialised (left as is)."""
    ray = _ray()
    if ray.is_initialized():
        return False
    runtime_env = {"env_vars": dict(THREAD_ENV)}
    address = address or os.environ.get("RAY_ADDRESS") or None
    if address:
        ray.init(address=address, runtime_env=runtime_env, logging_level=logging.WARNING)
    else:
        # "local": a new instance even when another one runs on this machine.
        ray.init(address="local", num_cpus=int(workers or os.cpu_count() or 1),
                 include_dashboard=False, runtime_env=runtime_env,
                 logging_level=logging.WARNING)
    return True


def _remote_task(task: SweepTask, counter) -> TaskOutcome:
    outcome = run_task(task, counter=counter, threads=1)
    # Calls from one caller to an actor run in order: once this returns, every frame the
    # task reported is counted, before its result reaches the driver.
    try:
        _ray().get(counter.total.remote(), timeout=10)
    except Exception:  # progress only
        pass
    return outcome


#: The reference scheme of the ratios when none is named, and the schemes tried in this
#: order when no predictor of the sweep runs it (every predictor runs ``uniform``, unless
#: the spec's ``schemes`` leave it out).
DEFAULT_REFERENCE = "conf"
REFERENCE_FALLBACKS = ("uniform", "sensor")


def choose_reference(plans: Mapping[str, PredictorPlan]) -> str:
    """``DEFAULT_REFERENCE`` if some predictor runs it, else the first scheme of
    ``REFERENCE_FALLBACKS`` (then of the first predictor's schemes) that one runs; a
    fallback is said in a log line."""
    run = [s for plan in plans.values() for s in plan.schemes]
    if DEFAULT_REFERENCE in run:
        return DEFAULT_REFERENCE
    choice = next((s for s in REFERENCE_FALLBACKS if s in run), run[0])
    log.warning("no predictor of the sweep runs the default reference %r; ratios are to %r "
                "(pass --reference to choose)", DEFAULT_REFERENCE, choice)
    return choice


class SweepInterrupted(KeyboardInterrupt):
    """Ctrl-C in the driver; ``report`` is what finished (already written to sweep.json)."""

    def __init__(self, report: dict):
        super().__init__("sweep interrupted")
        self.report = report


def run_sweep(sweep: SweepSpec, out: str | Path, *, address: str | None = None,
              workers: int | None = None, reference: str | None = None,
              cache: str | Path | None = None, n_boot: int = 10000, confidence: float = 0.95,
              command: str = "",
              progress: Callable[[int, int, int], None] | None = None,
              plan_progress: bool = False) -> dict:
    """Plan ``sweep``, run its unfinished tasks on Ray and write ``out/sweep.json`` and
    ``out/sweep.md``.

    Args:
        sweep: the checked spec (``load_spec``).
        out: DIR; on a cluster a folder every node writes to at the same path.
        address: Ray cluster address (None: ``RAY_ADDRESS``, else a local instance); an
            already initialised Ray is used as it is.
        workers: at most this many tasks at once (default: the CPUs of the local instance
            or of the cluster).
        reference: scheme the others are divided by, per predictor that has it; None:
            ``DEFAULT_REFERENCE`` when some predictor runs it, else the first of
            ``REFERENCE_FALLBACKS`` that one runs (said in a log line). A named reference
            that no predictor runs is an error.
        cache: folder of the synthetic sequences (default: ``run_tum``'s cache).
        n_boot, confidence: bootstrap resamples and interval coverage.
        command: the command line, written at the top of sweep.md.
        progress: ``(finished tasks, tasks, frames tracked)`` called as the sweep goes.
        plan_progress: progress bar while generating synthetic sequences.

    Returns:
        The report (the content of sweep.json).

    Raises:
        SlamError / ConfigError: a bad spec, before any task runs.
        SweepInterrupted: Ctrl-C; sweep.json then holds what finished.
    """
    out = Path(out).resolve()
    cache = Path(cache) if cache is not None else defaults.DEFAULT_CACHE
    check_options(out, workers=workers, n_boot=n_boot, confidence=confidence)
    tasks, plans = plan_sweep(sweep, out, cache=cache, progress=plan_progress)
    if reference is None:
        reference = choose_reference(plans)
    if not any(reference in plan.schemes for plan in plans.values()):
        runs = "; ".join(f"{k}: {', '.join(p.schemes)}" for k, p in plans.items())
        raise SlamError(f"--reference {reference!r} is run by no predictor of the sweep "
                        f"({runs}); pass one of those schemes")
    outcomes: dict[str, TaskOutcome] = {}
    todo = []
    for task in tasks:
        if results_done(task.out, task.schemes, task.metadata):
            outcomes[task.key] = TaskOutcome("skipped", schemes=_read_schemes(task.out))
        else:
            todo.append(task)
    log.info("%d tasks, %d done before, %d to run", len(tasks), len(outcomes), len(todo))
    out.mkdir(parents=True, exist_ok=True)

    def report() -> dict:
        return sweep_report(sweep, tasks, plans, outcomes, reference=reference, n_boot=n_boot,
                            confidence=confidence, command=command)

    try:
        if todo:
            _run_on_ray(todo, outcomes, address=address, workers=workers,
                        progress=(lambda done, frames: progress(done, len(tasks), frames))
                        if progress else None, n_done=len(outcomes))
        elif progress:
            progress(len(outcomes), len(tasks), 0)
    except KeyboardInterrupt:
        for task in todo:
            outcomes.setdefault(task.key, TaskOutcome("pending", schemes=_read_schemes(task.out)))
        rep = report()
        write_sweep(out, rep)
        raise SweepInterrupted(rep) from None
    rep = report()
    write_sweep(out, rep)
    return rep


def _run_on_ray(todo: list[SweepTask], outcomes: dict, *, address, workers, progress,
                n_done: int) -> None:
    ray = _ray()
    started = init_ray(address, workers)
    inflight: dict = {}
    try:
        window = int(workers or ray.cluster_resources().get("CPU", 1) or 1)
        remote = ray.remote(num_cpus=1, max_retries=0)(_remote_task)
        counter = ray.remote(num_cpus=0)(FrameCounter).remote()
        pending = deque(todo)
        frames, polled = 0, 0.0
        while pending or inflight:
            while pending and len(inflight) < window:
                task = pending.popleft()
                inflight[remote.remote(task, counter)] = task
            ready, _ = ray.wait(list(inflight), num_returns=1, timeout=0.5)
            for ref in ready:
                task = inflight.pop(ref)
                try:
                    outcome = ray.get(ref)
                except ray.exceptions.RayError as exc:  # the worker died, was cancelled, ...
                    outcome = TaskOutcome("failed", one_line(exc), None, _read_schemes(task.out))
                outcomes[task.key] = outcome
                n_done += 1
                if outcome.status == "failed":
                    log.warning("%s failed: %s", task.key, outcome.error)
            if progress is not None and (ready or time.monotonic() - polled > 1.0):
                polled = time.monotonic()
                try:
                    frames = ray.get(counter.total.remote(), timeout=5)
                except ray.exceptions.RayError:  # progress only: never fail the sweep
                    pass
                progress(n_done, frames)
        if not started:
            ray.kill(counter)
    except KeyboardInterrupt:
        for ref, task in inflight.items():
            ray.cancel(ref)
            outcomes[task.key] = TaskOutcome("interrupted", "interrupted (Ctrl-C)", None,
                                             _read_schemes(task.out))
        raise
    finally:
        if started:
            ray.shutdown()


# ------------------------------------------------------------------ report


def sweep_report(sweep: SweepSpec, tasks: list[SweepTask], plans: dict[str, PredictorPlan],
                 outcomes: dict[str, TaskOutcome], *, reference: str, n_boot: int,
                 confidence: float, command: str = "") -> dict:
    """The content of sweep.json: tasks, one row per task and scheme, and per predictor
    the statistics over the runs that have results (JSON-safe)."""
    rows, task_rows = [], []
    for task in tasks:
        o = outcomes.get(task.key, TaskOutcome("pending"))
        where = {"sequence": task.sequence, "predictor": task.predictor.folder,
                 "seed": task.seed_label}
        rel = str(task.out.relative_to(task.out.parents[2]))
        task_rows.append({**where, "dir": rel, "status": o.status, "error": o.error,
                          "seconds": o.seconds, "cpu_seconds": o.cpu_seconds})
        for s in task.schemes:
            row = {**where, "scheme": s, "status": o.status}
            if s in o.schemes:
                row["metrics"] = o.schemes[s]
            else:
                row["error"] = o.error or ("not run" if o.status in ("pending", "interrupted")
                                           else "scheme missing from results.json")
            rows.append(row)
    predictors = {}
    for label, plan in plans.items():
        runs = {(t.sequence, t.seed_label): outcomes[t.key].schemes for t in tasks
                if t.predictor.folder == label and t.key in outcomes
                and outcomes[t.key].schemes}
        entry = {"name": plan.spec.name, "options": dict(plan.spec.options),
                 "seeded": plan.seeded, "seeds": list(plan.seeds), "schemes": list(plan.schemes),
                 "runs": len(runs), "reference": None, "overall": {}, "per_sequence": {},
                 "ratios": None}
        if runs:
            values = collect_values(runs, plan.schemes)
            entry["overall"] = overall_stats(values)
            entry["per_sequence"] = per_sequence_stats(values)
            if reference in plan.schemes:
                entry["reference"] = reference
                entry["ratios"] = ratio_stats(values, reference=reference, n_boot=n_boot,
                                              confidence=confidence, method="auto")
        predictors[label] = entry
    counts = {}
    for t in task_rows:
        counts[t["status"]] = counts.get(t["status"], 0) + 1
    return {"command": command, "spec": sweep.path,
            "sweep": {"sequences": list(sweep.sequences),
                      "predictors": [{"name": p.name, "options": dict(p.options),
                                      "label": p.folder} for p in sweep.predictors],
                      "schemes": sweep.scheme_set if sweep.schemes is None
                      else list(sweep.schemes),
                      "seeds": list(sweep.seeds), "max_frames": sweep.max_frames,
                      "stride": sweep.stride, "resolution": sweep.resolution,
                      "config": dict(sweep.config)},
            "reference": reference, "metrics": list(METRICS), "confidence": confidence,
            "n_boot": n_boot, "bootstrap": "cluster (sequences, then seeds within them)",
            "counts": counts, "tasks": task_rows, "rows": rows, "predictors": predictors,
            "pipeline_config": _config_dict(tasks[0].config) if tasks else None}


def _config_dict(config) -> dict:
    from slam.config import config_to_dict

    return config_to_dict(config)


def sweep_markdown(report: dict) -> str:
    """sweep.md: counts and failures, then per predictor the mean ± std over sequences and
    seeds, the ratios to the reference with intervals, and the per-sequence tables."""
    conf = report["confidence"]
    lines = ["# Sweep", ""]
    if report["command"]:
        lines += [f"`{report['command']}`", ""]
    counts = ", ".join(f"{n} {k}" for k, n in report["counts"].items())
    lines += [f"{count(len(report['tasks']), 'task')} (one per sequence, predictor and seed; "
              f"every scheme of a task tracks the same predictions): {counts}.", ""]
    bad = [t for t in report["tasks"] if t["error"]]
    if bad:
        lines += ["## Tasks without results", ""]
        lines += [f"- `{t['dir']}`: {t['error']}" for t in bad]
        lines.append("")
    for label, p in report["predictors"].items():
        schemes = p["schemes"]
        seeds = (f"seeds {', '.join(p['seeds'])}" if p["seeded"]
                 else "no seeds (one run per sequence)")
        lines += [f"## Predictor `{label}`", "",
                  f"`{p['name']}`, {seeds}; {count(p['runs'], 'run')} with results; schemes "
                  f"{', '.join(f'`{s}`' for s in schemes)}.", ""]
        if not p["runs"]:
            lines += ["No results.", ""]
            continue
        per_seq = p["per_sequence"]
        shown = shown_metrics([p["overall"], *per_seq.values()])
        lines += ["### Mean ± std over sequences and seeds", ""]
        lines += mean_std_table_markdown(p["overall"], schemes, shown) + [""]
        if p["ratios"] is None:
            lines += [f"No ratios: the predictor does not run `{report['reference']}`.", ""]
        else:
            ref = p["reference"]
            n_runs = p["ratios"][METRICS[0]][ref]["n"]
            lines += [f"### Ratio to `{ref}` (mean over runs [{conf:.0%} interval]; < 1 is "
                      "better)", "",
                      f"Percentile bootstrap of the mean per-run ratio ({report['n_boot']} "
                      "resamples; cluster = sequences, then seeds within them)"
                      + ("; one run gives no interval." if n_runs < 2 else "."), ""]
            lines += ratio_table_markdown(p["ratios"], schemes) + [""]
        lines += ["### Per sequence (mean ± std over seeds)", "", CALIBRATION_NOTE, ""]
        for seq, per in per_seq.items():
            lines += [f"#### {seq}", ""] + mean_std_table_markdown(per, schemes, shown) + [""]
    return "\n".join(lines)


def write_sweep(out: Path, report: dict) -> None:
    """``out/sweep.json`` and ``out/sweep.md`` (atomic)."""
    from slam.results_io import write_json_atomic, write_text_atomic

    write_json_atomic(Path(out) / "sweep.json", report)
    write_text_atomic(Path(out) / "sweep.md", sweep_markdown(report))


if __name__ == "__main__":
    # ``python -m slam.sweep``: the command line's home is trust3r_cli.main_sweep. It calls
    # this module as ``slam.sweep`` (Ray pickles what ``__main__`` defines by value, what
    # ``slam.sweep`` defines by reference: the workers import it).
    from trust3r_cli.main_sweep import main as _main

    sys.exit(_main(prog="python -m slam.sweep"))
