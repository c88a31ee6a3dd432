"""TUM RGB-D sequences and trajectories (Sturm et al., IROS 2012).

A sequence folder holds ``rgb.txt`` and ``depth.txt`` (``timestamp filename`` per line),
optionally ``groundtruth.txt`` and ``camera.yaml``, and the PNGs they list. ``TumSequence``
associates rgb and depth exactly as the benchmark's ``associate.py`` does and reads images
only when a frame is asked for.

Trajectory files hold ``t tx ty tz qx qy qz qw`` per line (seconds, metres, Hamilton unit
quaternion, scalar last) for ``T_w_c``, camera-to-world with OpenCV camera axes; in memory
poses are (N, 4, 4) float64 matrices.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Iterator, Sequence
from pathlib import Path, PurePosixPath

import cv2
import numpy as np

from datasets.atomic_file import atomic_write_text
from datasets.camera import CameraIntrinsics, intrinsics_for_sequence, load_intrinsics
from datasets.errors import (
    AssociationError,
    DatasetError,
    DatasetFileNotFoundError,
    ImageError,
    ParseError,
    TimestampError,
)
from datasets.frame import Frame
from datasets.image_file import read_image_bytes

logger = logging.getLogger(__name__)

MAX_DIFFERENCE = 0.02  # s, TUM associate.py default
CAMERA_FILE = "camera.yaml"
TRAJECTORY_HEADER = "# timestamp tx ty tz qx qy qz qw"
_TIME_FORMAT = "%.6f"
_NUMBER_FORMAT = "%.9g"
_TIME_DECIMALS = 6
_QUAT_MIN_NORM = 1e-6
_ROTATION_TOL = 1e-6  # max |R^T R - I| accepted when writing poses


# --------------------------------------------------------------------------- list files


def _read_lines(path: Path) -> list[str]:
    """Text lines of ``path`` (UTF-8), with DatasetErrors for missing/undecodable files."""
    if not path.is_file():
        raise DatasetFileNotFoundError(f"file not found: {path}")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise DatasetFileNotFoundError(f"cannot read {path}: {exc}") from exc
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line_no = data[: exc.start].count(b"\n") + 1
        raise ParseError(path, line_no, f"not UTF-8 text ({exc.reason})") from None
    # associate.py splits on "\n" only; str.splitlines would also split on \x1c, \u2028, ...
    return text.split("\n")


def _tokens(line: str) -> list[str] | None:
    """Fields of one line as associate.py sees them (commas and any whitespace separate);
    None for blank lines and comments (first non-blank character '#')."""
    fields = line.replace(",", " ").split()
    if not fields or fields[0].startswith("#"):
        return None
    return fields


def _show(line: str, limit: int = 80) -> str:
    text = line.strip()
    return repr(text if len(text) <= limit else text[:limit] + "...")


def _parse_number(path: Path, line_no: int, line: str, token: str, what: str) -> float:
    try:
        value = float(token)
    except ValueError:
        raise ParseError(
            path, line_no, f"{what} {token!r} is not a number in {_show(line)}"
        ) from None
    if not np.isfinite(value):
        raise ParseError(path, line_no, f"{what} must be finite, got {token!r} in {_show(line)}")
    return value


def _check_increasing(path: Path, times: Sequence[float], line_nos: Sequence[int]) -> None:
    for k in range(1, len(times)):
        if times[k] == times[k - 1]:
            raise TimestampError(
                f"{path} line {line_nos[k]}: duplicate timestamp {times[k]!r} "
                f"(also on line {line_nos[k - 1]}); timestamps must be strictly increasing"
            )
        if times[k] < times[k - 1]:
            raise TimestampError(
                f"{path} line {line_nos[k]}: timestamp {times[k]!r} is earlier than "
                f"{times[k - 1]!r} on line {line_nos[k - 1]}; timestamps must be "
                "strictly increasing"
            )


def read_file_list(path: str | Path) -> tuple[np.ndarray, list[str]]:
    """Parse a TUM image list (``rgb.txt``, ``depth.txt``): ``timestamp filename`` per line.

    Fields may be separated by spaces, tabs or commas; blank lines and lines starting with
    ``#`` are skipped (as in TUM's ``associate.py``). A file name must be a relative path
    inside the list's folder: an absolute path or a ``..`` component is an error (a list
    naming ``/etc/passwd`` must not make the reader open it).

    Returns:
        timestamps: (N,) float64 seconds, strictly increasing.
        filenames: N strings, relative to the list's folder as written in the file.

    Raises:
        DatasetFileNotFoundError: no such file.
        ParseError: a line is not ``timestamp filename``, or its name leaves the folder
            (names file, line and text).
        TimestampError: timestamps are not strictly increasing (names file and line).
    """
    times, names, _ = _read_file_list(Path(path))
    return times, names


def _read_file_list(path: Path) -> tuple[np.ndarray, list[str], list[int]]:
    """``read_file_list`` and the line number of each entry."""
    times: list[float] = []
    names: list[str] = []
    line_nos: list[int] = []
    for line_no, line in enumerate(_read_lines(path), start=1):
        fields = _tokens(line)
        if fields is None:
            continue
        if len(fields) != 2:
            raise ParseError(
                path, line_no, f"expected 'timestamp filename', got {_show(line)}"
            )
        times.append(_parse_number(path, line_no, line, fields[0], "timestamp"))
        _check_relative_name(path, line_no, fields[1])
        names.append(fields[1])
        line_nos.append(line_no)
    _check_increasing(path, times, line_nos)
    return np.asarray(times, dtype=np.float64), names, line_nos


def _check_relative_name(path: Path, line_no: int, name: str) -> None:
    parts = PurePosixPath(name).parts
    if PurePosixPath(name).is_absolute() or ".." in parts:
        raise ParseError(path, line_no, f"file name {_show(name)} leaves the sequence folder; "
                         "names in a list must be relative paths inside it (no absolute "
                         "path, no '..')")


def check_inside(folder: Path, file: Path, list_file: Path, line_no: int) -> None:
    """``file`` (named on ``list_file``'s line ``line_no``) resolves inside ``folder``
    (symbolic links followed): nothing outside a sequence folder is read through its
    lists."""
    target = file.resolve()
    if not target.is_relative_to(folder.resolve()):
        raise ParseError(list_file, line_no, f"{file.name} resolves to {target}, outside the "
                         f"sequence folder {folder}; names in a list must resolve inside it "
                         "(copy the file in instead of linking it)")


# --------------------------------------------------------------------------- association


def associate(
    first: np.ndarray,
    second: np.ndarray,
    *,
    offset: float = 0.0,
    max_difference: float = MAX_DIFFERENCE,
) -> tuple[np.ndarray, np.ndarray]:
    """Match two time-stamp lists exactly as TUM's ``associate.py`` does.

    All candidate pairs (a, b) with ``|a - (b + offset)| < max_difference`` are sorted by
    (difference, a, b) -- Python's tuple order in associate.py -- and taken greedily when
    neither a nor b is used yet; the result is sorted by a. Candidates come from
    ``searchsorted`` windows, so memory and time are O(N + M + candidates), not O(N M).

    Args:
        first: (N,) float64 seconds, strictly increasing (e.g. rgb).
        second: (M,) float64 seconds, strictly increasing (e.g. depth).
        offset: seconds added to ``second`` before comparing.
        max_difference: seconds, strict upper bound on the difference.

    Returns:
        (i, j): (P,) int64 indices into ``first`` and ``second``, ``i`` increasing.
    """
    a = np.asarray(first, dtype=np.float64).reshape(-1)
    b = np.asarray(second, dtype=np.float64).reshape(-1)
    if not (np.isfinite(offset) and np.isfinite(max_difference)):
        raise DatasetError(
            f"offset and max_difference must be finite, got {offset!r}, {max_difference!r}"
        )
    empty = np.zeros(0, dtype=np.int64)
    if a.size == 0 or b.size == 0 or max_difference <= 0.0:
        return empty, empty
    shifted = b + offset  # the same float expression as associate.py's (b + offset)
    order = np.argsort(shifted, kind="stable")
    shifted_sorted = shifted[order]
    # Windows twice as wide as needed, so float rounding of a +- max_difference cannot drop
    # a pair; the exact predicate below decides.
    lo = np.searchsorted(shifted_sorted, a - 2.0 * max_difference, side="left")
    hi = np.searchsorted(shifted_sorted, a + 2.0 * max_difference, side="right")
    counts = hi - lo
    total = int(counts.sum())
    if total == 0:
        return empty, empty
    cand_i = np.repeat(np.arange(a.size), counts)
    run_start = np.repeat(np.cumsum(counts) - counts, counts)
    cand_j = order[np.repeat(lo, counts) + (np.arange(total) - run_start)]
    diff = np.abs(a[cand_i] - (b[cand_j] + offset))
    keep = diff < max_difference
    cand_i, cand_j, diff = cand_i[keep], cand_j[keep], diff[keep]
    ranked = np.lexsort((b[cand_j], a[cand_i], diff))
    used_i = np.zeros(a.size, dtype=bool)
    used_j = np.zeros(b.size, dtype=bool)
    match_i: list[int] = []
    match_j: list[int] = []
    for i, j in zip(cand_i[ranked].tolist(), cand_j[ranked].tolist()):
        if not used_i[i] and not used_j[j]:
            used_i[i] = used_j[j] = True
            match_i.append(i)
            match_j.append(j)
    i_arr = np.asarray(match_i, dtype=np.int64)
    j_arr = np.asarray(match_j, dtype=np.int64)
    by_first = np.argsort(a[i_arr], kind="stable")
    return i_arr[by_first], j_arr[by_first]


# --------------------------------------------------------------------------- trajectories


def _quat_to_matrix(t_xyz: np.ndarray, q_xyzw: np.ndarray) -> np.ndarray:
    # scipy.spatial.transform is imported where used: it takes ~0.5 s (scipy.spatial).
    from scipy.spatial.transform import Rotation

    T = np.tile(np.eye(4), (len(t_xyz), 1, 1))
    if len(t_xyz):
        T[:, :3, :3] = Rotation.from_quat(q_xyzw).as_matrix()
        T[:, :3, 3] = t_xyz
    return T


def read_trajectory(
    path: str | Path, *, duplicates: str = "error"
) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory: ``t tx ty tz qx qy qz qw`` per line (spaces, tabs or commas).

    Quaternions are normalised on reading; one with norm < 1e-6 is an error.
    ``duplicates="keep_last"`` accepts repeated time stamps and keeps the last pose of each,
    as TUM's evaluation tools do (some official ground-truth files, e.g. fr2_desk, repeat a
    few stamps); time stamps must still be non-decreasing. The default rejects them.

    Returns:
        timestamps: (N,) float64 seconds, strictly increasing.
        T_w_c: (N, 4, 4) float64 camera-to-world poses (N may be 0 for an empty file).

    Raises:
        DatasetFileNotFoundError, ParseError (not 8 finite numbers, degenerate quaternion;
        names file, line and text), TimestampError (not strictly increasing).
    """
    path = Path(path)
    if duplicates not in ("error", "keep_last"):
        raise DatasetError(f"duplicates must be 'error' or 'keep_last', got {duplicates!r}")
    rows: list[list[float]] = []
    line_nos: list[int] = []
    for line_no, line in enumerate(_read_lines(path), start=1):
        fields = _tokens(line)
        if fields is None:
            continue
        if len(fields) != 8:
            raise ParseError(
                path, line_no,
                f"expected 8 numbers 'timestamp tx ty tz qx qy qz qw', got {len(fields)} "
                f"fields in {_show(line)}",
            )
        row = [_parse_number(path, line_no, line, tok, "value") for tok in fields]
        q_norm = math.hypot(*row[4:])  # no overflow for components near 1e308
        if q_norm < _QUAT_MIN_NORM:
            raise ParseError(
                path, line_no, f"quaternion norm {q_norm:.3g} < {_QUAT_MIN_NORM:g} in {_show(line)}"
            )
        rows.append(row)
        line_nos.append(line_no)
    data = np.asarray(rows, dtype=np.float64).reshape(-1, 8)
    if duplicates == "keep_last" and len(data) > 1:
        t = data[:, 0]
        repeated = np.nonzero(t[1:] == t[:-1])[0]
        if repeated.size:
            logger.warning("%s: %d repeated time stamps; keeping the last pose of each",
                        path, repeated.size)
            keep = np.ones(len(t), dtype=bool)
            keep[repeated] = False
            data = data[keep]
            line_nos = [n for n, k in zip(line_nos, keep) if k]
    _check_increasing(path, data[:, 0].tolist(), line_nos)
    q = data[:, 4:] / np.abs(data[:, 4:]).max(axis=1, keepdims=True, initial=0.0)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return data[:, 0].copy(), _quat_to_matrix(data[:, 1:4], q)


def _validate_poses(timestamps, T_w_c, *, what: str) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    T = np.asarray(T_w_c, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or T.shape[0] != t.shape[0]:
        raise DatasetError(
            f"{what}: expected timestamps (N,) and T_w_c (N, 4, 4), got {t.shape} and {T.shape}"
        )
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(T))):
        raise DatasetError(f"{what}: timestamps and poses must be finite")
    R = T[:, :3, :3]
    ortho_err = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max(initial=0.0)
    bottom_err = np.abs(T[:, 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max(initial=0.0)
    if ortho_err > _ROTATION_TOL or bottom_err > 0.0 or np.any(np.linalg.det(R) <= 0.0):
        raise DatasetError(
            f"{what}: poses must be rigid transforms (R^T R = I within {_ROTATION_TOL:g}, "
            f"det R = +1, last row 0 0 0 1); max |R^T R - I| = {ortho_err:.3g}"
        )
    written = np.round(t, _TIME_DECIMALS)
    bad = np.flatnonzero(np.diff(written) <= 0.0)
    if bad.size:
        k = int(bad[0]) + 1
        raise TimestampError(
            f"{what}: timestamps must be strictly increasing at {_TIME_DECIMALS} decimals; "
            f"pose {k} has t={t[k]!r} after t={t[k - 1]!r}"
        )
    return t, T


def _format_lines(t: np.ndarray, T: np.ndarray) -> str:
    if len(t) == 0:
        return ""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(T[:, :3, :3]).as_quat()  # x, y, z, w
    q = np.where(q[:, 3:4] < 0.0, -q, q)  # q and -q are the same rotation; write qw >= 0
    n = _NUMBER_FORMAT
    fmt = " ".join([_TIME_FORMAT] + [n] * 7)
    return "".join(
        fmt % (ti, *Ti[:3, 3], *qi) + "\n" for ti, Ti, qi in zip(t.tolist(), T, q.tolist())
    )


def write_trajectory(path: str | Path, timestamps: np.ndarray, T_w_c: np.ndarray) -> None:
    """Write poses atomically as a TUM trajectory ``t tx ty tz qx qy qz qw``.

    Time is written with 6 decimals, other numbers with 9 significant digits; quaternions
    get qw >= 0. The file appears complete or not at all (temp file in the same folder,
    fsync, ``os.replace``).

    Args:
        path: output file; parent folders are created.
        timestamps: (N,) seconds, strictly increasing after rounding to 6 decimals.
        T_w_c: (N, 4, 4) camera-to-world rigid transforms.

    Raises:
        DatasetError: shapes, non-finite values or non-rigid poses; TimestampError: order.
    """
    path = Path(path)
    t, T = _validate_poses(timestamps, T_w_c, what=str(path))
    atomic_write_text(path, TRAJECTORY_HEADER + "\n" + _format_lines(t, T))


class TrajectoryWriter:
    """Incremental TUM trajectory writer; the file is a valid trajectory at every moment.

    The file is created atomically with its header; each ``append`` writes one complete
    line in one write and flushes it, so a reader (or a crash) never sees a partial pose.
    ``rewrite`` atomically replaces the whole file (e.g. after a loop closure).

    Example:
        >>> with TrajectoryWriter("est.txt") as w:  # doctest: +SKIP
        ...     w.append(0.0, np.eye(4))
    """

    def __init__(self, path: str | Path, *, fsync: bool = False):
        """Create (or truncate) ``path``. ``fsync``: also fsync after every append."""
        self.path = Path(path)
        self._fsync = fsync
        self._last_t: float | None = None
        self._count = 0
        atomic_write_text(self.path, TRAJECTORY_HEADER + "\n")
        self._file = open(self.path, "a", encoding="utf-8", newline="\n")  # noqa: SIM115

    @property
    def count(self) -> int:
        """Number of poses in the file."""
        return self._count

    def _require_open(self) -> None:
        if self._file is None or self._file.closed:
            raise DatasetError(f"{self.path}: trajectory writer is closed")

    def append(self, timestamp: float, T_w_c: np.ndarray) -> None:
        """Append one pose. ``timestamp`` seconds, later than the last one (at 6 decimals);
        ``T_w_c`` (4, 4) camera-to-world."""
        self._require_open()
        t, T = _validate_poses([timestamp], np.asarray(T_w_c)[None], what=str(self.path))
        if self._last_t is not None and round(t[0], _TIME_DECIMALS) <= self._last_t:
            raise TimestampError(
                f"{self.path}: timestamp {t[0]!r} is not after the last written "
                f"{self._last_t!r} (strictly increasing at {_TIME_DECIMALS} decimals)"
            )
        try:
            self._file.write(_format_lines(t, T))
            self._file.flush()
            if self._fsync:
                os.fsync(self._file.fileno())
        except OSError as exc:  # a full disk: name the file
            if exc.filename is not None or exc.errno is None:
                raise
            raise OSError(exc.errno, exc.strerror, str(self.path)) from exc
        self._last_t = round(float(t[0]), _TIME_DECIMALS)
        self._count += 1

    def flush(self) -> None:
        """Flush and fsync what has been appended."""
        self._require_open()
        self._file.flush()
        os.fsync(self._file.fileno())

    def rewrite(self, timestamps: np.ndarray, T_w_c: np.ndarray) -> None:
        """Atomically replace the file's poses with (N,) ``timestamps`` and (N, 4, 4)
        ``T_w_c``; later appends continue after the last of them."""
        self._require_open()
        t, T = _validate_poses(timestamps, T_w_c, what=str(self.path))
        atomic_write_text(self.path, TRAJECTORY_HEADER + "\n" + _format_lines(t, T))
        self._file.close()
        self._file = open(self.path, "a", encoding="utf-8", newline="\n")  # noqa: SIM115
        self._last_t = round(float(t[-1]), _TIME_DECIMALS) if len(t) else None
        self._count = len(t)

    def close(self) -> None:
        if self._file is not None and not self._file.closed:
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()

    def __enter__(self) -> TrajectoryWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --------------------------------------------------------------------------- interpolation


def interpolate_poses(
    gt_t: np.ndarray, gt_T: np.ndarray, query_t: np.ndarray, max_gap: float = 0.1
) -> tuple[np.ndarray, np.ndarray]:
    """Interpolate poses at query times: linear translation, slerp rotation.

    Rule: a query equal to a sample time returns that sample. Otherwise it needs samples
    ``gt_t[k] < t < gt_t[k + 1]`` with ``gt_t[k + 1] - gt_t[k] <= max_gap``; queries
    outside ``[gt_t[0], gt_t[-1]]`` or inside a longer gap are not ok. Rotation follows the
    geodesic ``R_k exp(alpha log(R_k^T R_k+1))``, which is slerp of the quaternions.

    Args:
        gt_t: (M,) float64 seconds, strictly increasing.
        gt_T: (M, 4, 4) float64 poses (e.g. ``T_w_c``).
        query_t: (Q,) float64 seconds, any order.
        max_gap: seconds, largest bracketing interval that may be interpolated.

    Returns:
        poses: (Q, 4, 4) float64; NaN where not ok.
        ok: (Q,) bool.
    """
    gt_t = np.asarray(gt_t, dtype=np.float64).reshape(-1)
    gt_T = np.asarray(gt_T, dtype=np.float64)
    q = np.asarray(query_t, dtype=np.float64).reshape(-1)
    if gt_T.shape != (gt_t.size, 4, 4):
        raise DatasetError(
            f"interpolate_poses: expected gt_t (M,) and gt_T (M, 4, 4), got {gt_t.shape} "
            f"and {gt_T.shape}"
        )
    if gt_t.size > 1 and np.any(np.diff(gt_t) <= 0.0):
        raise TimestampError("interpolate_poses: gt_t must be strictly increasing")
    poses = np.full((q.size, 4, 4), np.nan)
    ok = np.zeros(q.size, dtype=bool)
    if gt_t.size == 0 or q.size == 0:
        return poses, ok
    k = np.searchsorted(gt_t, q, side="left")  # gt_t[k-1] < q <= gt_t[k]
    exact = (k < gt_t.size) & (gt_t[np.minimum(k, gt_t.size - 1)] == q)
    poses[exact] = gt_T[k[exact]]
    ok[exact] = True
    inside = ~exact & (k > 0) & (k < gt_t.size) & np.isfinite(q)
    idx = np.flatnonzero(inside)
    k1 = k[idx]
    k0 = k1 - 1
    gap_ok = (gt_t[k1] - gt_t[k0]) <= max_gap
    idx, k0, k1 = idx[gap_ok], k0[gap_ok], k1[gap_ok]
    if idx.size:
        from scipy.spatial.transform import Rotation

        alpha = (q[idx] - gt_t[k0]) / (gt_t[k1] - gt_t[k0])
        R0, R1 = gt_T[k0, :3, :3], gt_T[k1, :3, :3]
        rel = Rotation.from_matrix(np.swapaxes(R0, 1, 2) @ R1).as_rotvec()
        R = R0 @ Rotation.from_rotvec(alpha[:, None] * rel).as_matrix()
        out = np.tile(np.eye(4), (idx.size, 1, 1))
        out[:, :3, :3] = R
        out[:, :3, 3] = (1.0 - alpha)[:, None] * gt_T[k0, :3, 3] + alpha[:, None] * gt_T[k1, :3, 3]
        poses[idx] = out
        ok[idx] = True
    return poses, ok


# --------------------------------------------------------------------------- sequence


def folder_name(path: str | Path) -> str:
    """The real name of a folder given as ``path``: ``.`` or ``seq/..`` name the folder
    they are (``os.path.abspath`` normalises them lexically; symbolic links keep the name
    they were given, so a link named after a Freiburg camera still selects it)."""
    return Path(os.path.abspath(path)).name


def check_selection(*, first_frame: int, stride: int, max_frames: int | None) -> None:
    """Check the frame-selection options shared by the sequence readers.

    Raises:
        DatasetError: ``first_frame`` < 0, ``stride`` < 1 or ``max_frames`` < 0.
    """
    for name, value in (("first_frame", first_frame), ("stride", stride)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise DatasetError(f"{name} must be an integer, got {value!r}")
    if int(first_frame) < 0:
        raise DatasetError(f"first_frame must be >= 0, got {first_frame}")
    if int(stride) < 1:
        raise DatasetError(f"stride must be >= 1, got {stride}")
    if max_frames is not None and int(max_frames) < 0:
        raise DatasetError(f"max_frames must be >= 0 or None, got {max_frames}")


def select_frames(
    count: int, *, first_frame: int = 0, stride: int = 1, max_frames: int | None = None,
    what: str = "sequence",
) -> np.ndarray:
    """Positions ``[first_frame::stride][:max_frames]`` of ``count`` frames.

    ``first_frame`` counts frames before the stride, so ``first_frame=700, stride=2``
    gives 700, 702, ...

    Returns:
        (P,) int64 positions into the full, time-ordered frame list.

    Raises:
        DatasetError: bad options, or ``first_frame`` is not one of the ``count`` frames.
    """
    check_selection(first_frame=first_frame, stride=stride, max_frames=max_frames)
    if int(first_frame) >= count:
        raise DatasetError(
            f"{what}: first_frame {first_frame} is past the last frame "
            f"(the sequence has {count} frames, 0..{count - 1})"
        )
    positions = np.arange(int(first_frame), count, int(stride), dtype=np.int64)
    return positions if max_frames is None else positions[: int(max_frames)]


def check_frame_index(index, count: int) -> int:
    """``index`` (negative counts from the end) as a position in ``range(count)``."""
    if isinstance(index, (bool, np.bool_)) or not isinstance(index, (int, np.integer)):
        raise TypeError(f"frame index must be an integer, got {type(index).__name__}")
    k = int(index) + count if index < 0 else int(index)
    if not 0 <= k < count:
        raise IndexError(f"frame index {index} out of range for {count} frames")
    return k


def read_image(
    path: Path, *, channels: int, dtype, what: str, size: tuple[int, int], hint: str = ""
) -> np.ndarray:
    """Read an image file unchanged (OpenCV: colour comes as BGR) and check it.

    Args:
        path: image file (PNG, JPEG, ...).
        channels: expected channel count (1 or 3).
        dtype: expected numpy dtype (``np.uint8`` colour, ``np.uint16`` depth).
        what: "rgb" or "depth", for messages.
        size: expected (width, height) in pixels.
        hint: appended to the dtype message (e.g. the format's depth encoding).

    Raises:
        DatasetFileNotFoundError: no such file. ImageError: undecodable, corrupt (PNG:
            ``datasets.image_file.check_image_bytes``), or the wrong channels, dtype or size
            (the message names the file; a wrong size is found from the header).
    """
    if not path.is_file():
        raise DatasetFileNotFoundError(f"{what} image not found: {path}")
    # The header's size is checked before decoding, and a PNG's integrity by us, so that a
    # file declaring 20000x20000 pixels costs nothing and libpng prints nothing of its own.
    data = read_image_bytes(path, what=what, size=size)
    try:
        image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as exc:
        raise ImageError(f"{path}: cannot decode {what} image: {exc}") from None
    if image is None:
        raise ImageError(f"{path}: cannot decode {what} image (corrupt or not an image)")
    got_channels = 1 if image.ndim == 2 else image.shape[2]
    if got_channels != channels:
        raise ImageError(
            f"{path}: {what} image must have {channels} channel(s), got {got_channels}"
        )
    if image.dtype != dtype:
        raise ImageError(
            f"{path}: {what} image must be {np.dtype(dtype).name}, got {image.dtype.name}"
            + (f" ({hint})" if hint else "")
        )
    h, w = image.shape[:2]
    if (w, h) != tuple(size):
        raise ImageError(f"{path}: {what} image is {w}x{h}, camera expects {size[0]}x{size[1]}")
    return image


class ImageReader:
    """Reads one camera's colour and depth images and brings them to the output camera.

    ``undistort`` remaps to the same pinhole K (rgb bilinear, depth nearest; pixels that
    fall outside the source become 0); ``resize=(width, height)`` then resizes (rgb
    INTER_AREA, depth nearest) and scales K (see ``CameraIntrinsics.scaled``). Shared by
    ``TumSequence`` and ``datasets.seven_scenes.SevenScenesSequence``.

    Attributes:
        raw_camera: intrinsics of the image files (distorted, full size).
        camera: intrinsics of the returned images.
    """

    def __init__(
        self,
        raw_camera: CameraIntrinsics,
        *,
        undistort: bool = False,
        resize: tuple[int, int] | None = None,
        invalid_depth: tuple[int, ...] = (),
        depth_hint: str = "",
    ):
        """``invalid_depth``: raw depth values that mean missing besides 0 (7-Scenes
        writes 65535); ``depth_hint``: the format's depth encoding, for messages."""
        self.raw_camera = raw_camera
        self.undistort = bool(undistort)
        camera = raw_camera.undistorted() if self.undistort else raw_camera
        self._resize = None
        if resize is not None:
            w, h = (int(x) for x in resize)
            if (w, h) != (camera.width, camera.height):
                self._resize = (w, h)
                camera = camera.scaled(w, h)
        self.camera: CameraIntrinsics = camera
        self._invalid = tuple(int(v) for v in invalid_depth)
        self._depth_hint = depth_hint
        self._maps = None
        if self.undistort and raw_camera.has_distortion:
            raw = raw_camera
            # Computed once; float maps keep sub-pixel accuracy (CV_16SC2 rounds to 1/32 px).
            self._maps = cv2.initUndistortRectifyMap(
                raw.K, np.asarray(raw.dist), None, raw.K, (raw.width, raw.height), cv2.CV_32FC1
            )

    def read(self, rgb_path: Path, depth_path: Path) -> tuple[np.ndarray, np.ndarray, float]:
        """Read one rgb/depth pair.

        Returns:
            rgb: (H, W, 3) uint8, RGB order, of ``camera``'s size.
            depth: (H, W) float32 metres (raw / ``raw_camera.depth_scale``), 0 = missing.
            valid_fraction: fraction of returned depth pixels > 0.
        """
        size = (self.raw_camera.width, self.raw_camera.height)
        bgr = read_image(rgb_path, channels=3, dtype=np.uint8, what="rgb", size=size)
        raw = read_image(depth_path, channels=1, dtype=np.uint16, what="depth", size=size,
                         hint=self._depth_hint)
        return self.convert(bgr, raw)

    def convert(self, bgr: np.ndarray, raw: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """Bring decoded images of ``raw_camera``'s size to the output camera (what ``read``
        does after decoding; ``datasets.rosbag`` feeds it images from bag messages).

        Args:
            bgr: (H, W, 3) uint8, OpenCV's BGR order.
            raw: (H, W) depth in ``raw_camera.depth_scale`` units per metre (uint16 from a
                PNG, or float32 with 0 = missing; no NaN).

        Returns:
            As ``read``.
        """
        raw = raw.copy() if self._invalid else raw
        for value in self._invalid:
            raw[raw == value] = 0
        if self._maps is not None:
            bgr = cv2.remap(bgr, *self._maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            raw = cv2.remap(raw, *self._maps, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
        if self._resize is not None:
            bgr = cv2.resize(bgr, self._resize, interpolation=cv2.INTER_AREA)
            # NEAREST_EXACT samples floor((u' + 0.5) s), the pixel under u''s centre; plain
            # INTER_NEAREST samples floor(u' s), off by up to a pixel from the K adjustment.
            raw = cv2.resize(raw, self._resize, interpolation=cv2.INTER_NEAREST_EXACT)
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        depth = np.divide(raw, np.float32(self.raw_camera.depth_scale), dtype=np.float32)
        return rgb, depth, float(np.count_nonzero(raw)) / raw.size


def _resolve_camera(path: Path, intrinsics) -> tuple[CameraIntrinsics, str]:
    """Raw (distorted, full-size) camera and where it came from, in precedence order:
    argument, override file, ``camera.yaml`` in the folder, folder name, TUM default."""
    if isinstance(intrinsics, CameraIntrinsics):
        return intrinsics, "argument"
    if intrinsics is not None:
        return load_intrinsics(intrinsics), str(intrinsics)
    camera_file = path / CAMERA_FILE
    if camera_file.is_file():
        return load_intrinsics(camera_file), str(camera_file)
    camera, known = intrinsics_for_sequence(folder_name(path))
    return camera, "folder name" if known else "TUM default"


class TimedFrames:
    """What a TUM-clocked sequence is the same for as a folder (``TumSequence``) and as a
    bag (``datasets.rosbag.BagSequence``): the frames' rgb and depth time stamps, the ground
    truth interpolated at the rgb times, the metadata properties, iteration and the
    ``Frame`` of an index. A subclass sets ``camera``, ``_rgb_t`` and ``_depth_t`` (read-only
    arrays) and calls ``_set_groundtruth`` (or leaves ``_gt`` / ``_T_w_c`` None)."""

    camera: CameraIntrinsics
    _rgb_t: np.ndarray
    _depth_t: np.ndarray
    _gt: tuple[np.ndarray, np.ndarray] | None = None
    _T_w_c: list[np.ndarray | None] | None = None

    def _set_groundtruth(self, gt_t: np.ndarray, gt_T: np.ndarray,
                         max_gap: float) -> np.ndarray:
        """Keep the ground truth (made read-only) and interpolate it at the rgb times
        (``interpolate_poses``); returns the (N,) bool mask of frames that got a pose."""
        gt_t.setflags(write=False)
        gt_T.setflags(write=False)
        self._gt = (gt_t, gt_T)
        poses, ok = interpolate_poses(gt_t, gt_T, self._rgb_t, max_gap=max_gap)
        self._T_w_c = [poses[k] if ok[k] else None for k in range(len(ok))]
        return ok

    @property
    def timestamps(self) -> np.ndarray:
        """(N,) float64 rgb time stamps, seconds, of the frames (read-only)."""
        return self._rgb_t

    @property
    def depth_timestamps(self) -> np.ndarray:
        """(N,) float64 time stamps, seconds, of the associated depth images (read-only)."""
        return self._depth_t

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 intrinsics of the frames as returned (after undistort/resize)."""
        return self.camera.K

    @property
    def has_groundtruth(self) -> bool:
        return self._gt is not None

    @property
    def groundtruth(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(timestamps (M,) float64 s, T_w_c (M, 4, 4) float64) of the ground truth, all of
        it (not cut to the frames), read-only; None without ground truth."""
        return self._gt

    def __iter__(self) -> Iterator[Frame]:
        for k in range(len(self)):
            yield self[k]

    def _frame(self, k: int, rgb: np.ndarray, depth: np.ndarray, valid_fraction: float,
               rgb_path: str, depth_path: str) -> Frame:
        """Frame ``k`` with these images: its time stamps and ground-truth pose."""
        T = None if self._T_w_c is None else self._T_w_c[k]
        return Frame(
            index=k,
            timestamp=float(self._rgb_t[k]),
            rgb=rgb,
            depth=depth,
            K=self.camera.K,
            T_w_c=None if T is None else T.copy(),
            depth_timestamp=float(self._depth_t[k]),
            rgb_path=rgb_path,
            depth_path=depth_path,
            depth_valid_fraction=valid_fraction,
        )


class TumSequence(TimedFrames):
    """Lazy, streaming reader of a TUM RGB-D sequence folder.

    Images are read when a frame is indexed and never cached, so memory does not grow with
    the number of frames read. Frame order: associated (rgb, depth) pairs sorted by rgb
    time, then ``[first_frame::stride][:max_frames]`` (``first_frame`` counts pairs before
    the stride).

    Camera: ``intrinsics`` (a ``CameraIntrinsics`` or an override file path), else
    ``camera.yaml`` in the folder, else the Freiburg camera the folder name names, else
    TUM's default with a warning. Images must have the camera's width and height.
    ``undistort`` and ``resize=(width, height)`` are applied by ``ImageReader``.

    Ground truth (``groundtruth.txt``, optional) is interpolated at each rgb time with
    ``interpolate_poses(max_gap=gt_max_gap)``; ``Frame.T_w_c`` is None where that is not ok.
    A ground truth without poses is ignored (with a warning); one with a single pose is a
    ``DatasetError`` naming the file (evaluation needs at least 2).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        intrinsics: CameraIntrinsics | str | Path | None = None,
        undistort: bool = False,
        resize: tuple[int, int] | None = None,
        max_frames: int | None = None,
        stride: int = 1,
        first_frame: int = 0,
        offset: float = 0.0,
        max_difference: float = MAX_DIFFERENCE,
        gt_max_gap: float = 0.1,
    ):
        self.path = Path(path)
        if not self.path.is_dir():
            raise DatasetFileNotFoundError(f"TUM sequence folder not found: {self.path}")
        check_selection(first_frame=first_frame, stride=stride, max_frames=max_frames)
        if not (np.isfinite(max_difference) and max_difference > 0.0):
            raise DatasetError(f"max_difference must be a positive number, got {max_difference}")

        raw_camera, camera_source = _resolve_camera(self.path, intrinsics)
        self._images = ImageReader(raw_camera, undistort=undistort, resize=resize,
                                   depth_hint="TUM depth is 16-bit PNG")
        self.raw_camera: CameraIntrinsics = raw_camera
        self.undistort = self._images.undistort
        self.camera: CameraIntrinsics = self._images.camera

        rgb_list, depth_list = self.path / "rgb.txt", self.path / "depth.txt"
        rgb_t, rgb_names, rgb_lines = _read_file_list(rgb_list)
        depth_t, depth_names, depth_lines = _read_file_list(depth_list)
        for lst, times in ((rgb_list, rgb_t), (depth_list, depth_t)):
            if times.size == 0:
                raise ParseError(lst, None, "lists no images")
        i, j = associate(rgb_t, depth_t, offset=offset, max_difference=max_difference)
        if i.size == 0:
            raise AssociationError(
                f"{self.path}: no rgb/depth pairs within {max_difference} s (offset {offset} s): "
                f"rgb.txt spans [{rgb_t[0]:.6f}, {rgb_t[-1]:.6f}] ({rgb_t.size} stamps), "
                f"depth.txt spans [{depth_t[0]:.6f}, {depth_t[-1]:.6f}] ({depth_t.size} stamps)"
            )
        keep = select_frames(i.size, first_frame=first_frame, stride=stride,
                             max_frames=max_frames, what=f"{self.path} (associated pairs)")
        i, j = i[keep], j[keep]
        self._rgb_t, self._depth_t = rgb_t[i], depth_t[j]
        self._rgb_files = [rgb_names[k] for k in i.tolist()]
        self._depth_files = [depth_names[k] for k in j.tolist()]
        self._list_lines = [(rgb_lines[a], depth_lines[b]) for a, b in zip(i.tolist(),
                                                                           j.tolist())]
        self._rgb_t.setflags(write=False)
        self._depth_t.setflags(write=False)

        gt_file = self.path / "groundtruth.txt"
        if gt_file.is_file():
            gt_t, gt_T = read_trajectory(gt_file, duplicates="keep_last")
            if gt_t.size == 0:
                logger.warning("%s has no poses; frames get no ground truth", gt_file)
            elif gt_t.size < 2:  # tracking still runs; there is nothing to evaluate against
                logger.warning("%s: %d pose; at least 2 are needed to evaluate, so frames get "
                               "no ground truth", gt_file, gt_t.size)
            else:
                self._set_groundtruth(gt_t, gt_T, gt_max_gap)
        logger.info(
            "%s: %d frames (of %d rgb, %d depth), camera from %s, ground truth: %s",
            self.name, len(self), rgb_t.size, depth_t.size, camera_source,
            "yes" if self._gt is not None else "no",
        )

    # -- metadata

    @property
    def name(self) -> str:
        """The folder's name, also for a path such as ``.`` (``folder_name``)."""
        return folder_name(self.path)

    def __len__(self) -> int:
        return len(self._rgb_files)

    def __repr__(self) -> str:
        return f"TumSequence({str(self.path)!r}, frames={len(self)}, camera={self.camera})"

    # -- frames

    def __getitem__(self, index: int) -> Frame:
        k = check_frame_index(index, len(self))
        rgb_path = self.path / self._rgb_files[k]
        depth_path = self.path / self._depth_files[k]
        rgb_line, depth_line = self._list_lines[k]
        check_inside(self.path, rgb_path, self.path / "rgb.txt", rgb_line)
        check_inside(self.path, depth_path, self.path / "depth.txt", depth_line)
        rgb, depth, valid_fraction = self._images.read(rgb_path, depth_path)
        if valid_fraction == 0.0:
            logger.warning("%s frame %d: depth %s has no valid pixel", self.name, k, depth_path)
        return self._frame(k, rgb, depth, valid_fraction, str(rgb_path), str(depth_path))
