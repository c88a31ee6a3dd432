"""Configuration files for the pipeline: YAML/JSON mapped onto the frozen dataclasses.

A file holds any subset of the ``PipelineConfig`` fields, nested by section::

    frontend:
      tangent_sigma: 0.16
      levels:
        - {stride: 8, max_dist: 0.2, iterations: 8}
        - {stride: 2, max_dist: 0.04, iterations: 4}
    backend:
      factor: dense
    loops:
      enabled: false

Unknown keys are an error naming the key, its section and the valid keys.
``config_to_dict`` / ``dump_config`` write the complete resolved configuration in the same
form, so that ``run_tum.py --config DIR/config.yaml`` reproduces a run.
"""

from __future__ import annotations

import dataclasses
import json
import math
import typing
from pathlib import Path

import yaml

from slam.errors import ConfigError
from slam.frontend import TrackingLevel
from slam.pipeline import PipelineConfig

# ConfigError lives in slam.errors (the config dataclasses raise it from __post_init__,
# and slam.pipeline cannot import this module); re-exported here for existing callers.
__all__ = ["ConfigError", "config_from_dict", "config_to_dict", "dump_config", "load_config"]


def _build(cls, data, where: str):
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; valid: {', '.join(sorted(fields))}")
    missing = sorted(n for n, f in fields.items() if n not in data
                     and f.default is dataclasses.MISSING
                     and f.default_factory is dataclasses.MISSING)
    if missing:
        raise ConfigError(f"{where}: missing key(s) {missing}")
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for name, value in data.items():
        hint = hints[name]
        default = getattr(cls(), name) if _has_defaults(cls) else None
        if dataclasses.is_dataclass(default):
            kwargs[name] = _build(type(default), value, f"{where}.{name}")
        elif name == "levels" or (hint is not None and "TrackingLevel" in str(hint)):
            if not isinstance(value, list) or not value:
                raise ConfigError(f"{where}.levels: expected a non-empty list of levels")
            kwargs[name] = tuple(
                _build(TrackingLevel, v, f"{where}.levels[{k}]") for k, v in enumerate(value)
            )
        elif name == "scheme_options":
            if not isinstance(value, dict):
                raise ConfigError(f"{where}.scheme_options: expected a mapping")
            kwargs[name] = tuple(sorted(value.items()))
        else:
            kwargs[name] = _coerce(value, hint, f"{where}.{name}")
    return cls(**kwargs)


def _has_defaults(cls) -> bool:
    return all(
        f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
        for f in dataclasses.fields(cls)
    )


def _coerce(value, hint, where: str):
    origin = typing.get_origin(hint)
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if hint in (int, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        if hint is int and not (math.isfinite(value) and float(value) == int(value)):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return hint(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if origin is tuple and isinstance(value, list):
        return tuple(value)
    return value


def config_from_dict(data: dict, base: PipelineConfig | None = None) -> PipelineConfig:
    """A ``PipelineConfig`` from a nested mapping (unknown keys rejected)."""
    cfg = _build(PipelineConfig, data, "config")
    if base is None:
        return cfg
    merged = {}
    for f in dataclasses.fields(PipelineConfig):
        if f.name in data and dataclasses.is_dataclass(getattr(base, f.name)):
            sub = getattr(base, f.name)
            merged[f.name] = dataclasses.replace(
                sub, **{k: getattr(getattr(cfg, f.name), k) for k in data[f.name]})
        elif f.name in data:
            merged[f.name] = getattr(cfg, f.name)
    return dataclasses.replace(base, **merged)


def load_config(path: str | Path, base: PipelineConfig | None = None) -> PipelineConfig:
    """Read a YAML or JSON config file (see module docstring)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not valid UTF-8 text (byte {exc.start}: "
                          f"{exc.object[exc.start:exc.start + 1]!r})") from None
    try:
        data = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError) as exc:
        raise ConfigError(f"{path}: cannot parse ({exc})") from exc
    data = data or {}
    try:
        return config_from_dict(data, base)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from exc


def _plain(value):
    if dataclasses.is_dataclass(value):
        return {f.name: (dict(getattr(value, f.name)) if f.name == "scheme_options"
                         else _plain(getattr(value, f.name)))
                for f in dataclasses.fields(value)}
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


def config_to_dict(config: PipelineConfig) -> dict:
    """Every field of ``config`` as plain YAML/JSON types, in the file format above
    (``config_from_dict(config_to_dict(c)) == c``)."""
    return _plain(config)


def dump_config(config: PipelineConfig, path: str | Path) -> Path:
    """Write the resolved ``config`` as YAML to ``path`` (atomically); returns the path."""
    from slam.results_io import write_text_atomic

    path = Path(path)
    text = ("# Resolved pipeline configuration; `run_tum.py --config` reads it back.\n"
            + yaml.safe_dump(config_to_dict(config), sort_keys=False))
    write_text_atomic(path, text)
    return path
