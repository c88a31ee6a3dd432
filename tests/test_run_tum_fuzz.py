"""Hostile input end to end: ``run_tum.main`` on random configuration files and random
``.npz`` prediction folders either runs (exit 0) or stops with exactly one line
``error: ...`` (exit 1), never a traceback, whatever the values."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

SETTINGS = settings(max_examples=25, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.function_scoped_fixture,
                                           HealthCheck.too_slow])

#: Values a user might write anywhere in a configuration file.
HOSTILE = st.one_of(
    st.none(), st.booleans(), st.integers(-10**9, 10**9), st.sampled_from([0, -1, 1, 2**40]),
    st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([-0.0, 1e-300, 1e300]),
    st.text(max_size=12), st.sampled_from(["auto", "none", "huber", "cauchy", "mask", ""]),
    st.lists(st.integers(-3, 3), max_size=3), st.dictionaries(st.text(max_size=5),
                                                              st.integers(), max_size=2),
)


def _leaves(node, path=()):
    """Every (path, value) of a nested dict / list configuration."""
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _leaves(v, (*path, k))
    elif isinstance(node, list) and node and isinstance(node[0], dict):
        for i, v in enumerate(node):
            yield from _leaves(v, (*path, i))
    else:
        yield path, node


def _set(node, path, value):
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value


def _last_error_line(err: str) -> str:
    errors = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, err[-3000:]
    assert err.strip().splitlines()[-1] == errors[0], err[-3000:]
    return errors[0]


@pytest.fixture(scope="module")
def base_config():
    from slam.config import PipelineConfig, config_to_dict

    return config_to_dict(PipelineConfig())


@pytest.fixture(scope="module")
def paths(base_config):
    return [p for p, _ in _leaves(base_config)]


@SETTINGS
@given(data=st.data())
def test_random_configuration_files_run_or_fail_in_one_line(data, base_config, paths,
                                                             synthetic_small, tmp_path_factory,
                                                             capsys):
    import run_tum

    cfg = copy.deepcopy(base_config)
    for _ in range(data.draw(st.integers(1, 3), label="edits")):
        kind = data.draw(st.sampled_from(["leaf", "leaf", "leaf", "unknown", "drop"]))
        path = data.draw(st.sampled_from(paths), label="path")
        if kind == "leaf":
            _set(cfg, path, data.draw(HOSTILE, label=f"value of {path}"))
        elif kind == "unknown":
            parent = cfg
            for key in path[:-1]:
                parent = parent[key]
            parent[data.draw(st.text(min_size=1, max_size=8), label="new key")] = 1
        else:  # a whole section replaced by a scalar or removed
            section = path[0]
            if data.draw(st.booleans()):
                cfg[section] = data.draw(HOSTILE, label=f"section {section}")
            else:
                cfg.pop(section, None)
    tmp = tmp_path_factory.mktemp("fuzz_cfg")
    config_path = tmp / "config.yaml"
    config_path.write_text(yaml.safe_dump(cfg, allow_unicode=True), encoding="utf-8")
    capsys.readouterr()
    rc = run_tum.main([str(synthetic_small), "--config", str(config_path), "--predictor",
                       "sensor", "--schemes", "uniform", "--max-frames", "3", "--out",
                       str(tmp / "out"), "--no-progress"])
    err = capsys.readouterr().err
    assert "Traceback" not in err, err[-3000:]
    assert rc in (0, 1), (rc, err[-3000:])
    if rc == 1:
        _last_error_line(err)
    _seen.append(rc)


_seen: list[int] = []


def test_the_random_configurations_reached_both_outcomes():
    """Guard against a generator that only ever makes one kind of file (runs after the
    property test in file order)."""
    if not _seen:
        pytest.skip("the configuration property test did not run")
    assert 0 in _seen and 1 in _seen, _seen


def _npz_frames(folder, sequence, rng):
    """Valid ``.npz`` predictions of the sequence's first frames (sensor-like NIW fields)."""
    from uncertainty.predictors import make_predictor

    sensor = make_predictor("sensor")
    for i in range(3):
        frame = sequence[i]
        p = sensor.predict(frame)
        H, W = p.valid.shape
        L = np.zeros((H, W, 3, 3), np.float32)
        L[..., [0, 1, 2], [0, 1, 2]] = 0.01
        arrays = {"points": np.nan_to_num(p.points).astype(np.float32), "valid": p.valid,
                  "conf": np.full((H, W), 2.0, np.float32),
                  "kappa": np.full((H, W), 2.0, np.float32),
                  "nu": np.full((H, W), 8.0, np.float32), "L": L}
        np.savez(folder / f"frame_{frame.index:06d}.npz", **arrays)
    return arrays


@SETTINGS
@given(data=st.data())
def test_random_npz_predictions_run_or_fail_in_one_line(data, synthetic_small,
                                                         tmp_path_factory, capsys):
    import run_tum
    from datasets.tum import TumSequence

    seq = TumSequence(synthetic_small, max_frames=3, resize=(320, 240))
    tmp = tmp_path_factory.mktemp("fuzz_npz")
    folder = tmp / "pred"
    folder.mkdir()
    arrays = _npz_frames(folder, seq, np.random.default_rng(0))
    index = data.draw(st.integers(0, 2), label="frame")
    path = folder / f"frame_{index:06d}.npz"
    target = dict(np.load(path))
    key = data.draw(st.sampled_from([*arrays, "extra"]), label="key")
    how = data.draw(st.sampled_from(["values", "shape", "dtype", "drop", "scalar"]),
                    label="how")
    if key == "extra":
        target["extra"] = np.zeros(3)
    elif how == "drop":
        target.pop(key)
    elif how == "shape":
        target[key] = np.zeros((data.draw(st.integers(1, 9)), 3), np.float32)
    elif how == "dtype":
        target[key] = target[key].astype(data.draw(st.sampled_from(["U3", "complex64",
                                                                    "int8", "bool"])))
    elif how == "scalar":
        target[key] = np.float32(data.draw(st.floats(allow_nan=True, allow_infinity=True)))
    else:
        bad = data.draw(st.sampled_from([math.nan, math.inf, -math.inf, -1.0, 0.0, 1e30,
                                         -1e-6, 3.0]), label="value")
        arr = np.array(target[key], dtype=np.float64 if target[key].dtype != bool else bool)
        count = data.draw(st.integers(1, arr.size), label="pixels")
        flat = arr.reshape(-1)
        idx = np.random.default_rng(count).choice(flat.size, size=count, replace=False)
        flat[idx] = bool(bad) if arr.dtype == bool else bad
        target[key] = arr.astype(target[key].dtype) if arr.dtype != bool else arr
    np.savez(path, **target)
    capsys.readouterr()
    rc = run_tum.main([str(synthetic_small), "--predictor", "npz", "--npz-dir", str(folder),
                       "--schemes", "uniform", "--max-frames", "3", "--out", str(tmp / "out"),
                       "--no-progress"])
    err = capsys.readouterr().err
    assert "Traceback" not in err, err[-3000:]
    assert rc in (0, 1), (rc, err[-3000:])
    if rc == 1:
        line = _last_error_line(err)
        assert "frame_" in line or "--" in line or "npz" in line, line
    _npz_seen.append(rc)


_npz_seen: list[int] = []


def test_the_random_npz_folders_reached_both_outcomes():
    if not _npz_seen:
        pytest.skip("the npz property test did not run")
    assert 0 in _npz_seen and 1 in _npz_seen, _npz_seen
