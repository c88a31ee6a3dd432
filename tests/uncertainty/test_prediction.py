"""``uncertainty.prediction``: the Prediction dataclass (construction, shape errors that
name the field, ``sample``) and ``value_violations`` against masks computed here from
the rules' definitions, and against the other consumers of the one NIW rule set."""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest

from uncertainty import niw
from uncertainty import weights as W
from uncertainty.errors import UncertaintyError
from uncertainty.prediction import (
    POINT_FIELDS,
    STRUCTURE_REL_TOL,
    Prediction,
    value_violations,
)

H, WD = 5, 7


def _fields(seed: int = 0) -> dict[str, np.ndarray]:
    """One valid float32 array per ``POINT_FIELDS`` entry, (H, W) + trailing shape."""
    rng = np.random.default_rng(seed)
    kappa, nu, L = niw.params_from_raw(rng.normal(size=(H, WD, 8)))
    A = rng.normal(size=(H, WD, 3, 3))
    return {
        "points": (rng.normal(scale=0.3, size=(H, WD, 3)) + [0.0, 0.0, 2.0]).astype(np.float32),
        "conf": (1.0 + rng.exponential(size=(H, WD))).astype(np.float32),
        "kappa": kappa.astype(np.float32),
        "nu": nu.astype(np.float32),
        "L": L.astype(np.float32),
        "cov": (A @ np.swapaxes(A, -1, -2) + 0.1 * np.eye(3)).astype(np.float32),
        "var": rng.uniform(1e-4, 1e-2, size=(H, WD)).astype(np.float32),
    }


def _prediction(**overrides) -> Prediction:
    kwargs = {**_fields(), "valid": np.ones((H, WD), dtype=bool), "source": "test"}
    kwargs.update(overrides)
    return Prediction(**kwargs)


# --------------------------------------------------------------------------- construction


def test_construction_keeps_the_arrays_and_reports_shape_and_niw():
    f = _fields()
    pred = _prediction()
    assert pred.shape == (H, WD) and pred.has_niw and pred.source == "test"
    for name in POINT_FIELDS:
        assert getattr(pred, name) is not None
        np.testing.assert_array_equal(getattr(pred, name), f[name])
    bare = Prediction(points=f["points"], valid=np.ones((H, WD), dtype=bool))
    assert not bare.has_niw and bare.conf is None and bare.measured is None
    assert not Prediction(points=f["points"], valid=bare.valid, kappa=f["kappa"],
                          nu=f["nu"]).has_niw  # L missing
    with pytest.raises(dataclasses.FrozenInstanceError):
        bare.points = f["points"]


def test_measured_valid_is_valid_and_measured_or_valid_when_unknown():
    valid = np.zeros((H, WD), dtype=bool)
    valid[:3] = True
    measured = np.zeros((H, WD), dtype=bool)
    measured[:, :4] = True
    np.testing.assert_array_equal(_prediction(valid=valid).measured_valid, valid)
    both = _prediction(valid=valid, measured=measured).measured_valid
    assert both.sum() == 3 * 4 and both[:3, :4].all()


@pytest.mark.parametrize("shape", [(H, WD), (H, WD, 2), (H, WD, 3, 1), (3,)])
def test_points_of_the_wrong_shape_are_an_error_naming_points(shape):
    with pytest.raises(UncertaintyError, match=r"Prediction\.points: expected \(H, W, 3\)"):
        Prediction(points=np.zeros(shape, np.float32), valid=np.ones(shape[:2], dtype=bool))


@pytest.mark.parametrize("name", ["valid", "measured"])
def test_masks_of_the_wrong_shape_are_an_error_naming_the_mask(name):
    kwargs = {"points": _fields()["points"], "valid": np.ones((H, WD), dtype=bool),
              name: np.ones((WD, H), dtype=bool)}
    with pytest.raises(UncertaintyError,
                       match=rf"Prediction\.{name}: expected \({H}, {WD}\), got \({WD}, {H}\)"):
        Prediction(**kwargs)


@pytest.mark.parametrize("name", [n for n in POINT_FIELDS if n != "points"])
def test_a_field_of_the_wrong_shape_is_an_error_naming_field_and_shapes(name):
    good = _fields()[name]
    bad = good[:, :-1]  # one column short
    expected = re.escape(f"Prediction.{name}: expected {good.shape}, got {bad.shape}")
    with pytest.raises(UncertaintyError, match=expected):
        _prediction(**{name: bad})


# --------------------------------------------------------------------------- sample


def test_sample_gathers_each_present_field_as_float64_rows():
    f = _fields(3)
    valid = np.ones((H, WD), dtype=bool)
    valid[1, 2] = False
    pred = Prediction(points=f["points"], valid=valid, kappa=f["kappa"], nu=f["nu"], L=f["L"])
    v, u = np.array([1, 4, 0, 1]), np.array([2, 6, 0, 2])
    out = pred.sample(v, u)
    assert set(out) == {"valid", "points", "kappa", "nu", "L"}
    assert out["valid"].dtype == bool and out["valid"].tolist() == [False, True, True, False]
    for name in ("points", "kappa", "nu", "L"):
        assert out[name].dtype == np.float64
        assert out[name].shape == (4,) + POINT_FIELDS[name]
        for k in range(4):  # row k is pixel (v[k], u[k]), widened exactly
            np.testing.assert_array_equal(out[name][k], f[name][v[k], u[k]].astype(np.float64))
    # The layout is the one the weighting schemes read.
    np.testing.assert_array_equal(W.validity_mask(out), out["valid"])


# --------------------------------------------------------------------------- value rules


def test_each_rule_marks_exactly_the_pixels_that_break_it():
    f = _fields(4)
    f["points"][0, 0, 1] = np.nan
    f["points"][0, 1, 2] = -0.5
    f["conf"][1, 1] = 0.99
    f["var"][2, 2] = 0.0
    f["cov"][3, 3, 0, 1] += 1e-3
    expected = {  # pixel -> the rule text it breaks, derived independently below
        "points": {(0, 0): "points must be finite", (0, 1): "points z must be > 0"},
        "conf": {(1, 1): "conf must be >= 1"},
        "var": {(2, 2): "var must be > 0"},
        "cov": {(3, 3): f"cov must be symmetric (within {STRUCTURE_REL_TOL:g} relative)"},
    }
    for name, where in expected.items():
        marked = {}
        for bad, what in value_violations(name, f[name]):
            for pix in zip(*np.nonzero(bad)):
                marked[tuple(int(i) for i in pix)] = what
        assert marked == where, name


def test_niw_fields_follow_the_niw_rule_set_with_the_structure_tolerance():
    f = _fields(5)
    f["kappa"][0, 0] = 0.0
    f["nu"][0, 1] = 4.0
    f["nu"][0, 2] = np.inf
    L = f["L"].astype(np.float64)
    scale = np.abs(L[..., np.tril_indices(3)[0], np.tril_indices(3)[1]]).max(axis=-1)
    L[1, 0, 0, 2] = 0.5 * STRUCTURE_REL_TOL * scale[1, 0]  # rounding noise: accepted
    L[1, 1, 0, 1] = 2.0 * STRUCTURE_REL_TOL * scale[1, 1]  # not lower triangular
    L[1, 2, 2, 2] = -1e-3
    rules = {
        "kappa": {(0, 0): "kappa must be > 0"},
        "nu": {(0, 1): "nu must be > d + 1 = 4", (0, 2): "nu must be finite"},
        "L": {(1, 1): f"L must be lower triangular (entries 01, 02, 12 zero, within "
                      f"{STRUCTURE_REL_TOL:g} relative)",
              (1, 2): "L diagonal must be > 0"},
    }
    f["L"] = L
    for name, where in rules.items():
        marked = {}
        for bad, what in value_violations(name, f[name]):
            for pix in zip(*np.nonzero(bad)):
                marked[tuple(int(i) for i in pix)] = what
        assert marked == where, name
    # The texts are niw's rules, prefixed by the field: one definition, not a copy.
    assert [w for _, w in value_violations("nu", f["nu"])] == [f"nu {r}" for r in niw.RULES["nu"]]


def test_the_three_consumers_of_the_niw_rules_agree():
    """niw.valid_mask, Prediction's value rules and the weights' per-pair mask mark the
    same points on randomly corrupted NIW parameters (exact zeros above L's diagonal)."""
    rng = np.random.default_rng(6)
    n = 400
    kappa, nu, L = niw.params_from_raw(rng.normal(size=(n, 8)))
    pick = rng.integers(0, 8, size=n)  # 0-1: fine; 2-7: one corruption each
    kappa[pick == 2] = -rng.uniform(0, 1, (pick == 2).sum())
    nu[pick == 3] = rng.uniform(2, 4, (pick == 3).sum())
    L[pick == 4, 0, 1] = 0.2
    L[pick == 5, 1, 1] = -0.1
    L[pick == 6, 2, 0] = np.nan
    kappa[pick == 7] = np.inf
    expected = pick < 2
    np.testing.assert_array_equal(niw.valid_mask(kappa, nu, L), expected)
    grid = {"kappa": kappa.reshape(20, 20), "nu": nu.reshape(20, 20),
            "L": L.reshape(20, 20, 3, 3)}
    bad = np.zeros((20, 20), dtype=bool)
    for name, value in grid.items():
        for b, _ in value_violations(name, value):
            bad |= b
    np.testing.assert_array_equal(~bad.ravel(), expected)
    np.testing.assert_array_equal(W.validity_mask({"kappa": kappa, "nu": nu, "L": L}), expected)


def test_rules_after_finiteness_skip_non_finite_pixels():
    nu = np.full((2, 2), 5.0)
    nu[0, 0] = np.nan
    finite, above = value_violations("nu", nu)
    assert finite[0][0, 0] and not above[0][0, 0]
    assert finite[0].sum() == 1 and above[0].sum() == 0
