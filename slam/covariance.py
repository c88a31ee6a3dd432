"""Pose covariances of every frame and their calibration (NEES against ground truth).

Convention (the README's): a pose ``T_w_c`` (camera-to-world) with covariance ``P`` means
``T_w_c = T_hat Exp(xi)``, ``xi ~ N(0, P)``, xi in GTSAM's Pose3 tangent order
``[rotation (rad), translation (m)]`` (right perturbation; this GTSAM build's Pose3 chart is
the exponential map, so GTSAM's marginals are in exactly this convention).

How a frame's covariance is made
--------------------------------
A keyframe's is its GTSAM marginal. A frame ``c`` tracked against keyframe ``k`` has the
pose ``T_w_c = T_w_k T_k_c``; with ``T_w_k = T_hat_w_k Exp(xi_k)`` and
``T_k_c = T_hat_k_c Exp(xi_t)`` (the tracking estimate, covariance the inverse of its
Gauss-Newton information deflated by the same ``info_scale`` as the graph's edges),

    T_w_c = T_hat_w_c Exp(Ad(T_hat_k_c^-1) xi_k) Exp(xi_t)
    P_c   = Ad(T_k_c^-1) P_k Ad(T_k_c^-1)^T + P_t                       (first order)

with xi_k and xi_t independent (the frame's own tracking is not in the graph).

Relative covariance (for the NEES of relative pose errors)
----------------------------------------------------------
For frames a (keyframe ka) and b (keyframe kb), ``T_a_b = T_w_a^-1 T_w_b`` and, to first
order, ``T_a_b = T_hat_a_b Exp(eta_b - Ad(T_hat_a_b^-1) eta_a)`` with
``eta_x = Ad(T_k_x^-1) xi_kx + xi_tx``. The keyframe parts use the *joint* marginal of
(ka, kb) from GTSAM (their cross-covariance matters: when ka == kb the shared keyframe
cancels exactly); the two tracking parts add independently.

NEES
----
Error of an interval ``e = Log(T_gt_a_b^-1 T_hat_a_b)`` (right perturbation, same order),
``NEES = e^T P_a_b^-1 e``; a calibrated estimator has NEES ~ chi-square with 6 degrees of
freedom: mean NEES / 6 = 1, and 95 % of intervals below ``chi2.ppf(0.95, 6)`` = 12.59.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import gtsam
import numpy as np

from slam.errors import SlamError
from slam.geometry import se3_inv

__all__ = [
    "COVARIANCE_HEADER", "CovarianceWriter", "NEESReport", "RelativeCovariance",
    "adjoint", "compose_frame_covariance", "covariance_from_information",
    "fit_information_scale", "interval_pairs", "nees",
    "nees_report", "read_covariances", "relative_covariance", "relative_error",
    "upper_triangle", "from_upper_triangle", "write_covariances",
]

DOF = 6
#: First line of ``covariances.txt``.
COVARIANCE_HEADER = (
    "# timestamp c00 c01 c02 c03 c04 c05 c11 c12 ... c55: upper triangle (21 values, "
    "row-major) of the 6x6 covariance of T_w_c = T_hat Exp(xi), xi = [rotation rad, "
    "translation m] (GTSAM Pose3 tangent, right perturbation); nan: undefined"
)
_IU = np.triu_indices(DOF)


def adjoint(T: np.ndarray) -> np.ndarray:
    """(6, 6) adjoint of an SE(3) pose in GTSAM's [rotation, translation] order:
    ``T Exp(xi) T^-1 = Exp(Ad(T) xi)``."""
    return gtsam.Pose3(np.asarray(T, dtype=np.float64)).AdjointMap()


def _sym(P: np.ndarray) -> np.ndarray:
    return 0.5 * (P + P.T)


def covariance_from_information(info: np.ndarray, info_scale: float = 1.0) -> np.ndarray:
    """(6, 6) covariance of a Gauss-Newton information deflated by ``info_scale``; all-NaN
    when the information is not positive definite (a degenerate or failed alignment)."""
    W = info_scale * _sym(np.asarray(info, dtype=np.float64))
    if W.shape != (DOF, DOF) or not np.all(np.isfinite(W)):
        return np.full((DOF, DOF), np.nan)
    try:
        L = np.linalg.cholesky(W)
    except np.linalg.LinAlgError:
        return np.full((DOF, DOF), np.nan)
    Linv = np.linalg.inv(L)
    return Linv.T @ Linv


def compose_frame_covariance(T_k_c: np.ndarray, P_k: np.ndarray, P_t: np.ndarray
                             ) -> np.ndarray:
    """Covariance of ``T_w_c = T_w_k T_k_c``: ``Ad(T_k_c^-1) P_k Ad^T + P_t`` (module
    docstring); P_k of the keyframe, P_t of the tracking estimate ``T_k_c``."""
    A = adjoint(se3_inv(T_k_c))
    return _sym(A @ np.asarray(P_k, dtype=np.float64) @ A.T + np.asarray(P_t, np.float64))


@dataclass(frozen=True)
class RelativeCovariance:
    """Predicted covariance of the relative pose between frames ``a`` and ``b``.

    Attributes:
        a, b: frame indices (positions in the run's frame list), a < b.
        t_a, t_b: their time stamps (seconds), as written in the trajectory.
        T_a_b: (4, 4) estimated relative pose ``T_w_a^-1 T_w_b``.
        P: (6, 6) its covariance in the module's convention (NaN if undefined).
    """

    a: int
    b: int
    t_a: float
    t_b: float
    T_a_b: np.ndarray
    P: np.ndarray


def relative_covariance(T_ka_a: np.ndarray, T_kb_b: np.ndarray, T_a_b: np.ndarray,
                        P_keys: np.ndarray, P_ta: np.ndarray, P_tb: np.ndarray, *,
                        same_keyframe: bool) -> np.ndarray:
    """(6, 6) covariance of ``T_a_b`` (module docstring).

    Args:
        T_ka_a, T_kb_b: (4, 4) each frame's pose in its keyframe.
        T_a_b: (4, 4) estimated relative pose.
        P_keys: the keyframes' joint marginal, (12, 12) [ka, kb] or (6, 6) when
            ``same_keyframe``.
        P_ta, P_tb: (6, 6) covariances of the two tracking estimates (zeros for a keyframe).
    """
    A_ab = adjoint(se3_inv(T_a_b))
    Ja = -A_ab @ adjoint(se3_inv(T_ka_a))
    Jb = adjoint(se3_inv(T_kb_b))
    J = Ja + Jb if same_keyframe else np.hstack([Ja, Jb])
    P = J @ np.asarray(P_keys, dtype=np.float64) @ J.T
    P = P + A_ab @ np.asarray(P_ta, np.float64) @ A_ab.T + np.asarray(P_tb, np.float64)
    return _sym(P)


def relative_error(T_gt_a_b: np.ndarray, T_est_a_b: np.ndarray) -> np.ndarray:
    """(6,) ``Log(T_gt_a_b^-1 T_est_a_b)`` in [rotation, translation] order."""
    return gtsam.Pose3.Logmap(gtsam.Pose3(se3_inv(T_gt_a_b)
                                          @ np.asarray(T_est_a_b, np.float64)))


def nees(error: np.ndarray, P: np.ndarray) -> float:
    """``e^T P^-1 e`` (NaN when P is not positive definite or not finite)."""
    P = _sym(np.asarray(P, dtype=np.float64))
    e = np.asarray(error, dtype=np.float64)
    if not (np.all(np.isfinite(P)) and np.all(np.isfinite(e))):
        return float("nan")
    try:
        L = np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        return float("nan")
    z = np.linalg.solve(L, e)
    return float(z @ z)


@dataclass(frozen=True)
class NEESReport:
    """NEES of relative pose errors over one interval length.

    Attributes:
        interval: "frame" (consecutive frames) or the interval in seconds as text ("1s").
        t: (n,) end time of each interval, seconds; nees: (n,) its NEES (6 DoF, not divided).
        n_skipped: intervals without ground truth at both ends or with an undefined
            covariance.
    """

    interval: str
    t: np.ndarray
    nees: np.ndarray
    n_skipped: int

    def summary(self) -> dict[str, float | int | None]:
        """``nees_mean`` (mean NEES / 6), ``nees_median`` (median NEES / 6), the fraction of
        intervals inside the 95 % chi-square bound (None without intervals) and counts."""
        v = self.nees[np.isfinite(self.nees)]
        if v.size == 0:  # None, not NaN: the summary goes into results.json
            return {"nees_mean": None, "nees_median": None, "nees_inside_95": None,
                    "nees_intervals": 0, "nees_skipped": int(self.n_skipped)}
        from scipy.stats import chi2  # here, not at import: scipy.stats takes ~0.5 s

        bound = float(chi2.ppf(0.95, DOF))
        return {"nees_mean": float(v.mean() / DOF), "nees_median": float(np.median(v) / DOF),
                "nees_inside_95": float(np.mean(v <= bound)), "nees_intervals": int(v.size),
                "nees_skipped": int(self.n_skipped)}


def nees_report(pairs: Sequence[RelativeCovariance], gt_t: np.ndarray, gt_T: np.ndarray,
                interval: str, *, max_gap: float = 0.1) -> NEESReport:
    """NEES of every pair against ground truth interpolated at the pairs' time stamps
    (``datasets.tum.interpolate_poses``: slerp, linear translation, gaps <= ``max_gap``)."""
    from datasets.tum import interpolate_poses

    if not pairs:
        return NEESReport(interval, np.zeros(0), np.zeros(0), 0)
    ta = np.array([p.t_a for p in pairs])
    tb = np.array([p.t_b for p in pairs])
    Ga, ok_a = interpolate_poses(gt_t, gt_T, ta, max_gap=max_gap)
    Gb, ok_b = interpolate_poses(gt_t, gt_T, tb, max_gap=max_gap)
    t_out, values = [], []
    skipped = 0
    for p, A, B, ok in zip(pairs, Ga, Gb, ok_a & ok_b):
        value = nees(relative_error(se3_inv(A) @ B, p.T_a_b), p.P) if ok else float("nan")
        if not math.isfinite(value):
            skipped += 1
            continue
        t_out.append(p.t_b)
        values.append(value)
    return NEESReport(interval, np.asarray(t_out), np.asarray(values), skipped)


def interval_pairs(stamps: np.ndarray, interval: float | None) -> list[tuple[int, int]]:
    """Frame pairs (a, b): consecutive frames (``interval`` None), else for each a the first
    b with ``t_b - t_a >= interval`` (intervals more than 10 % longer are dropped)."""
    t = np.asarray(stamps, dtype=np.float64)
    if interval is None:
        return [(i, i + 1) for i in range(t.size - 1)]
    b = np.searchsorted(t, t + interval - 1e-9, side="left")
    return [(a, int(j)) for a, j in enumerate(b)
            if j < t.size and t[j] - t[a] <= 1.1 * interval]


def fit_information_scale(nees_values: np.ndarray, scale: float, *,
                          quantile: float = 0.95) -> float:
    """The information scale that calibrates NEES values measured at ``scale``.

    A covariance is proportional to 1 / scale, so a NEES is proportional to scale: the
    result puts the ``quantile`` of ``nees_values`` (finite ones) at the chi-square(6)
    ``quantile`` (``benchmarks/calibrate_covariance.py`` uses it per block)."""
    from scipy.stats import chi2

    v = np.asarray(nees_values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0 or not np.percentile(v, 100 * quantile) > 0:
        raise SlamError("fit_information_scale: no positive finite NEES value")
    return float(scale * chi2.ppf(quantile, DOF) / np.percentile(v, 100 * quantile))


# --------------------------------------------------------------------------- files


def upper_triangle(P: np.ndarray) -> np.ndarray:
    """(21,) upper triangle of a (6, 6) matrix, row-major."""
    return np.asarray(P, dtype=np.float64)[_IU]


def from_upper_triangle(v: np.ndarray) -> np.ndarray:
    """(6, 6) symmetric matrix from its 21 upper-triangle entries (row-major)."""
    P = np.zeros((DOF, DOF))
    P[_IU] = v
    return P + np.triu(P, 1).T


def _format(stamps: np.ndarray, covs: np.ndarray) -> str:
    lines = []
    for t, P in zip(stamps, covs):
        values = " ".join(f"{x:.9g}" for x in upper_triangle(P))
        lines.append(f"{float(t):.6f} {values}\n")
    return "".join(lines)


def _atomic_write(path: Path, text: str) -> None:
    from datasets.atomic_file import atomic_write_text

    atomic_write_text(path, text)


def write_covariances(path: str | Path, stamps: np.ndarray, covs: np.ndarray) -> None:
    """Atomically write ``covariances.txt`` ((N,) stamps, (N, 6, 6) covariances)."""
    covs = np.asarray(covs, dtype=np.float64)
    if covs.shape != (len(stamps), DOF, DOF):
        raise SlamError(f"{path}: expected (N, 6, 6) covariances for {len(stamps)} stamps, "
                        f"got {covs.shape}")
    _atomic_write(Path(path), COVARIANCE_HEADER + "\n" + _format(np.asarray(stamps), covs))


class CovarianceWriter:
    """Incremental ``covariances.txt`` writer, the twin of ``datasets.tum.TrajectoryWriter``:
    created atomically with its header, one complete flushed line per ``append``, and
    ``rewrite`` atomically replaces the file (the final covariances after the batch solve)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        _atomic_write(self.path, COVARIANCE_HEADER + "\n")
        self._file = open(self.path, "a", encoding="utf-8", newline="\n")  # noqa: SIM115

    def append(self, stamp: float, P: np.ndarray) -> None:
        P = np.asarray(P, dtype=np.float64)
        if P.shape != (DOF, DOF):
            raise SlamError(f"{self.path}: a covariance must be (6, 6), got {P.shape}")
        self._file.write(_format(np.array([stamp]), P[None]))
        self._file.flush()

    def rewrite(self, stamps: np.ndarray, covs: np.ndarray) -> None:
        self._file.close()
        write_covariances(self.path, stamps, covs)
        self._file = open(self.path, "a", encoding="utf-8", newline="\n")  # noqa: SIM115

    def close(self) -> None:
        if not self._file.closed:
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()


def read_covariances(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(N,) stamps and (N, 6, 6) covariances of a ``covariances.txt``; a malformed line is a
    ``SlamError`` naming the file, the line and the rule."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SlamError(f"{path}: cannot read ({exc})") from None
    stamps, covs = [], []
    for no, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        if len(parts) != 22:
            raise SlamError(f"{path}:{no}: expected a time stamp and 21 values, got "
                            f"{len(parts)} fields")
        try:
            values = [float(x) for x in parts]
        except ValueError:
            raise SlamError(f"{path}:{no}: not a number in {s[:60]!r}") from None
        stamps.append(values[0])
        covs.append(from_upper_triangle(np.array(values[1:])))
    return np.asarray(stamps), np.asarray(covs).reshape(-1, DOF, DOF)
