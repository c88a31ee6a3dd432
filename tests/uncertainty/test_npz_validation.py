"""The ``npz`` predictor checks shapes, dtypes and values on load: a bad file is one clear
error naming the file, the key, the rule and how many valid pixels break it."""

from __future__ import annotations

import re

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from datasets.frame import Frame
from uncertainty import weights as W
from uncertainty.predictors import PredictorError, make_predictor

H, W_ = 6, 8
INDEX = 3
#: Pixels (flat indices) that the good file marks invalid: the first row.
INVALID = frozenset(range(W_))
VALID_PIXELS = sorted(set(range(H * W_)) - INVALID)
SETTINGS = settings(max_examples=30, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture])


def _frame(index=INDEX, timestamp=1.5):
    K = np.array([[500.0, 0.0, W_ / 2], [0.0, 500.0, H / 2], [0.0, 0.0, 1.0]])
    return Frame(index=index, timestamp=timestamp, rgb=np.zeros((H, W_, 3), np.uint8),
                 depth=np.ones((H, W_), np.float32), K=K)


def _good(seed=0):
    """Every key of the format, all values inside their rules at every pixel."""
    rng = np.random.default_rng(seed)
    points = rng.normal(scale=0.3, size=(H, W_, 3)).astype(np.float32)
    points[..., 2] = rng.uniform(0.5, 3.0, size=(H, W_))
    valid = np.ones((H, W_), bool)
    valid.flat[sorted(INVALID)] = False
    L = np.zeros((H, W_, 3, 3), np.float32)
    L[..., [0, 1, 2], [0, 1, 2]] = rng.uniform(0.005, 0.02, size=(H, W_, 3))
    L[..., [1, 2, 2], [0, 0, 1]] = rng.uniform(-0.005, 0.005, size=(H, W_, 3))
    A = rng.normal(scale=0.01, size=(H, W_, 3, 3))
    cov = (A @ np.swapaxes(A, -1, -2) + 1e-5 * np.eye(3)).astype(np.float32)
    return {
        "points": points, "valid": valid,
        "conf": rng.uniform(1.0, 5.0, size=(H, W_)).astype(np.float32),
        "kappa": rng.uniform(0.5, 5.0, size=(H, W_)).astype(np.float32),
        "nu": rng.uniform(4.5, 20.0, size=(H, W_)).astype(np.float32),
        "L": L, "cov": cov,
        "var": rng.uniform(1e-5, 1e-3, size=(H, W_)).astype(np.float32),
        "measured": valid.copy(),
    }


def _write(tmp_path, arrays, index=INDEX):
    folder = tmp_path / "pred"
    folder.mkdir(exist_ok=True)
    path = folder / f"frame_{index:06d}.npz"
    np.savez(path, **arrays)
    return folder, path


def _load(folder, index=INDEX):
    return make_predictor("npz", folder=folder).predict(_frame(index))


def _raises(folder, path, key, rule):
    with pytest.raises(PredictorError) as info:
        _load(folder)
    msg = str(info.value)
    assert msg.startswith(f"npz predictor: {path}: {key!r}: "), msg
    assert re.search(rule, msg), msg
    assert "\n" not in msg
    return msg


def test_a_good_file_loads_with_its_values(tmp_path):
    arrays = _good()
    arrays["L"][..., 0, 1] = 1e-9  # within the 1e-6 relative tolerance: accepted, zeroed
    folder, _ = _write(tmp_path, arrays)
    pred = _load(folder)
    np.testing.assert_array_equal(pred.valid, arrays["valid"])
    np.testing.assert_array_equal(pred.measured, arrays["measured"])
    for key in ("points", "conf", "kappa", "nu", "var"):
        np.testing.assert_array_equal(getattr(pred, key), arrays[key])
    assert (pred.L[..., [0, 0, 1], [1, 2, 2]] == 0).all()
    np.testing.assert_array_equal(pred.cov, np.swapaxes(pred.cov, -1, -2))
    assert pred.has_niw and pred.source == "npz"
    # what was accepted passes the weighting schemes' own domain checks at every valid pixel
    v, u = np.nonzero(pred.valid)
    assert W.validity_mask(pred.sample(v, u)).all()


def test_the_message_has_the_documented_form(tmp_path):
    arrays = _good()
    arrays["nu"].flat[VALID_PIXELS[:12]] = 3.0
    folder, path = _write(tmp_path, arrays)
    with pytest.raises(PredictorError) as info:
        _load(folder)
    assert str(info.value) == (
        f"npz predictor: {path}: 'nu': 12 valid pixels break the rule: "
        f"nu must be > d + 1 = 4")


def _set(key, component=None):
    def corrupt(arrays, flat, value):
        a = arrays[key].reshape((H * W_,) + arrays[key].shape[2:])
        if component is None:
            a[flat] = value
        else:
            a[(flat, *component)] = value
    return corrupt


def _add(key, component):
    def corrupt(arrays, flat, value):
        a = arrays[key].reshape((H * W_,) + arrays[key].shape[2:])
        a[(flat, *component)] += value
    return corrupt


_BELOW = st.floats(-10.0, 0.0)
_NONFINITE = st.sampled_from([np.nan, np.inf, -np.inf])
_UPPER_RULE = r"L must be lower triangular \(entries 01, 02, 12 zero, within 1e-06 relative\)"
#: key, how to corrupt a pixel, the bad values, the rule the message states.
BAD_VALUES = [
    ("points", _set("points", (0,)), _NONFINITE, r"points must be finite"),
    ("points", _set("points", (2,)), _BELOW, r"points z must be > 0"),
    ("conf", _set("conf"), st.floats(-10.0, 0.999), r"conf must be >= 1"),
    ("conf", _set("conf"), _NONFINITE, r"conf must be finite"),
    ("kappa", _set("kappa"), _BELOW, r"kappa must be > 0"),
    ("kappa", _set("kappa"), _NONFINITE, r"kappa must be finite"),
    ("nu", _set("nu"), st.floats(-10.0, 4.0), r"nu must be > d \+ 1 = 4"),
    ("nu", _set("nu"), _NONFINITE, r"nu must be finite"),
    ("L", _set("L", (0, 1)), st.floats(1e-4, 1.0), _UPPER_RULE),
    ("L", _set("L", (1, 2)), st.floats(-1.0, -1e-4), _UPPER_RULE),
    ("L", _set("L", (1, 1)), st.floats(-1.0, 0.0), r"L diagonal must be > 0"),
    ("L", _set("L", (2, 0)), _NONFINITE, r"L must be finite"),
    ("var", _set("var"), _BELOW, r"var must be > 0"),
    ("var", _set("var"), _NONFINITE, r"var must be finite"),
    ("cov", _add("cov", (0, 1)), st.floats(1e-4, 1.0),
     r"cov must be symmetric \(within 1e-06 relative\)"),
    ("cov", _set("cov", (2, 2)), _NONFINITE, r"cov must be finite"),
]


@pytest.mark.parametrize("key, corrupt, values, rule", BAD_VALUES,
                         ids=[f"{b[0]}-{i}" for i, b in enumerate(BAD_VALUES)])
@SETTINGS
@given(data=st.data())
def test_a_bad_value_at_valid_pixels_names_file_key_rule_and_count(
        tmp_path, key, corrupt, values, rule, data):
    pixels = data.draw(st.sets(st.sampled_from(VALID_PIXELS), min_size=1, max_size=12))
    value = data.draw(values)
    arrays = _good(seed=len(pixels))
    corrupt(arrays, sorted(pixels), value)
    folder, path = _write(tmp_path, arrays)
    n = len(pixels)
    _raises(folder, path, key, rf"^.*: {n} valid pixels? breaks? the rule: {rule}$")


@pytest.mark.parametrize("key, corrupt, values, rule", BAD_VALUES,
                         ids=[f"{b[0]}-{i}" for i, b in enumerate(BAD_VALUES)])
@SETTINGS
@given(data=st.data())
def test_bad_values_at_invalid_pixels_are_not_checked(tmp_path, key, corrupt, values, rule,
                                                      data):
    pixels = data.draw(st.sets(st.sampled_from(sorted(INVALID)), min_size=1))
    arrays = _good()
    corrupt(arrays, sorted(pixels), data.draw(values))
    folder, _ = _write(tmp_path, arrays)
    pred = _load(folder)
    np.testing.assert_array_equal(pred.valid, arrays["valid"])


def test_without_valid_the_default_validity_decides_which_pixels_are_checked(tmp_path):
    arrays = _good()
    del arrays["valid"]
    arrays["points"][0, :3] = np.nan  # invalid by default: their nu is not read
    arrays["points"][1, :2, 2] = -1.0
    arrays["nu"][0, :3] = arrays["nu"][1, :2] = 0.0
    folder, path = _write(tmp_path, arrays)
    pred = _load(folder)
    assert pred.valid.sum() == H * W_ - 5
    assert not pred.valid[0, :3].any() and not pred.valid[1, :2].any()
    arrays["nu"][2, 5] = 4.0  # a valid-by-default pixel
    _write(tmp_path, arrays)
    _raises(folder, path, "nu", r": 1 valid pixel breaks the rule: nu must be > d \+ 1 = 4$")


#: key, a wrong array, what the message says.
BAD_ARRAYS = [
    ("points", np.ones((H, W_, 2), np.float32), r"expected shape \(6, 8, 3\).*got \(6, 8, 2\)"),
    ("points", np.ones((H - 1, W_, 3), np.float32), r"expected shape \(6, 8, 3\)"),
    ("points", np.ones((H, W_), np.float32), r"expected shape \(6, 8, 3\).*got \(6, 8\)"),
    ("L", np.ones((H, W_, 3), np.float32), r"expected shape \(6, 8, 3, 3\)"),
    ("L", np.ones((H, W_, 3, 2), np.float32), r"expected shape \(6, 8, 3, 3\)"),
    ("cov", np.ones((H, W_, 9), np.float32), r"expected shape \(6, 8, 3, 3\)"),
    ("conf", np.ones((H, W_, 1), np.float32), r"expected shape \(6, 8\), got \(6, 8, 1\)"),
    ("var", np.ones((W_, H), np.float32), r"expected shape \(6, 8\)"),
    ("kappa", np.full((H, W_), "2.0"), r"expected a real-valued array, got dtype <U3"),
    ("nu", np.ones((H, W_), np.complex64), r"expected a real-valued array"),
    ("valid", np.ones((H, W_, 1), bool), r"expected shape \(6, 8\), got \(6, 8, 1\)"),
    ("valid", np.full((H, W_), 0.5, np.float32), r"expected a bool array"),
    ("measured", np.ones((H - 1, W_), bool), r"expected shape \(6, 8\)"),
]


@pytest.mark.parametrize("key, value, what", BAD_ARRAYS,
                         ids=[f"{b[0]}-{i}" for i, b in enumerate(BAD_ARRAYS)])
def test_a_wrong_shape_or_dtype_names_file_and_key(tmp_path, key, value, what):
    arrays = _good()
    arrays[key] = value
    folder, path = _write(tmp_path, arrays)
    _raises(folder, path, key, what)


def test_integer_masks_of_zeros_and_ones_are_accepted(tmp_path):
    arrays = _good()
    arrays["valid"] = arrays["valid"].astype(np.uint8)
    arrays["measured"] = np.ones((H, W_), np.int64)
    folder, _ = _write(tmp_path, arrays)
    pred = _load(folder)
    assert pred.valid.dtype == bool and pred.valid.sum() == len(VALID_PIXELS)
    assert pred.measured.dtype == bool and pred.measured.all()


def test_structural_errors_carry_the_predictor_and_file(tmp_path):
    arrays = _good()
    del arrays["nu"]
    folder, path = _write(tmp_path, arrays)
    with pytest.raises(PredictorError, match=re.escape(f"npz predictor: {path}: NIW needs")):
        _load(folder)
    del arrays["points"]
    _write(tmp_path, arrays)
    with pytest.raises(PredictorError, match=re.escape(f"{path}: missing required key")):
        _load(folder)
    path.write_bytes(b"not a zip")
    with pytest.raises(PredictorError, match=re.escape(f"{path}: cannot read npz")):
        _load(folder)


# ------------------------------------------------ broken and hostile files (issue 21)


def _zip_with(members: dict[str, bytes]) -> bytes:
    import io
    import zipfile

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as archive:
        for name, data in members.items():
            archive.writestr(name, data)
    return buf.getvalue()


def _npy(array=None, header=None) -> bytes:
    """An .npy member: ``array`` saved, or only a ``header`` dict with a few data bytes."""
    import io

    buf = io.BytesIO()
    if header is None:
        np.lib.format.write_array(buf, array)
    else:
        np.lib.format.write_array_header_1_0(buf, header)
        buf.write(b"\0" * 64)
    return buf.getvalue()


def _good_bytes() -> bytes:
    import io

    buf = io.BytesIO()
    np.savez(buf, **_good())
    return buf.getvalue()


BROKEN = [
    ("0 bytes", b"", r"empty file \(0 bytes\), not an npz archive"),
    ("truncated", _good_bytes()[:-100], r"cannot read npz \(corrupt or truncated: "),
    ("not a zip", b"\x93NUMPY" + b"\0" * 100, r"cannot read npz \(corrupt or truncated: "),
    ("header declares 10^6 x 10^6 x 3",
     _zip_with({"points.npy": _npy(header={"descr": "<f4", "fortran_order": False,
                                           "shape": (10**6, 10**6, 3)})}),
     r"'points': expected shape \(6, 8, 3\), got \(1000000, 1000000, 3\)"),
    ("object dtype", _zip_with({"points.npy": _npy(header={"descr": "|O", "fortran_order":
                                                           False, "shape": (6, 8, 3)})}),
     r"'points': expected a real-valued array, got dtype object"),
    ("a member that is no array", _zip_with({"points.npy": _npy(np.ones((6, 8, 3), np.float32)),
                                             "notes.txt": b"hi"}),
     r"member 'notes.txt' is not an .npy array"),
    ("npy version 9", _zip_with({"points.npy": b"\x93NUMPY\x09\x00" + b"\0" * 80}),
     r"'points': .npy format version \(9, 0\) is not read"),
    ("data shorter than declared",
     _zip_with({"points.npy": _npy(np.ones((6, 8, 3), np.float32))[:-20]}),
     r"cannot read npz \(corrupt or truncated: "),
]


@pytest.mark.parametrize("case, data, rule", BROKEN, ids=[b[0] for b in BROKEN])
def test_broken_files_are_one_predictor_error_naming_the_file(tmp_path, case, data, rule):
    folder = tmp_path / "pred"
    folder.mkdir()
    path = folder / f"frame_{INDEX:06d}.npz"
    path.write_bytes(data)
    with pytest.raises(PredictorError) as info:
        _load(folder)
    msg = str(info.value)
    assert msg.startswith(f"npz predictor: {path}: ") and "\n" not in msg, msg
    assert re.search(rule, msg), msg


def test_an_unknown_key_is_refused_from_the_archive_list_before_its_data(tmp_path):
    import tracemalloc

    folder = tmp_path / "pred"
    folder.mkdir()
    big = np.zeros(25_000_000, np.float32)  # 100 MB under a misspelt key
    np.savez(folder / f"frame_{INDEX:06d}.npz", points=_good()["points"], pionts=big)
    del big
    tracemalloc.start()
    with pytest.raises(PredictorError, match=r"unknown keys \['pionts'\]; allowed: "):
        _load(folder)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 5_000_000, peak  # the 100 MB array was never read


@SETTINGS
@given(data=st.data())
def test_damaged_files_load_or_fail_in_one_line(tmp_path, data):
    raw = bytearray(_good_bytes())
    for _ in range(data.draw(st.integers(1, 3), label="edits")):
        at = data.draw(st.integers(0, max(len(raw) - 1, 0)), label="at")
        kind = data.draw(st.sampled_from(["flip", "cut"]))
        if kind == "flip" and raw:
            raw[at] ^= data.draw(st.integers(1, 255), label="mask")
        else:
            del raw[at:]
    folder = tmp_path / "pred"
    folder.mkdir(exist_ok=True)
    (folder / f"frame_{INDEX:06d}.npz").write_bytes(bytes(raw))
    try:
        pred = _load(folder)
    except PredictorError as exc:
        assert "\n" not in str(exc)
    else:
        assert pred.points.shape == (H, W_, 3)


def test_a_frame_noise_scale_is_read_and_checked(tmp_path):
    arrays = {**_good(), "frame_var": np.float64(1.7)}
    folder, path = _write(tmp_path, arrays)
    pred = _load(folder)
    assert pred.frame_var == 1.7
    assert W.default_scheme(pred) == "niw_anchored_unscaled"
    for bad in (np.float64(0.0), np.float64(np.nan), np.ones(2), np.array("x")):
        folder, path = _write(tmp_path, {**_good(), "frame_var": bad})
        with pytest.raises(PredictorError, match="'frame_var'"):
            _load(folder)
