"""Per-correspondence weights and 3x3 information matrices for point-to-point residuals.

numpy only: no torch, no GTSAM, so any SLAM backend can import it.

Setting. N matched pairs: ``p`` (N, 3) in camera frame j and ``q`` (N, 3) in camera frame i,
metres, OpenCV frames; the current rotation ``R_i_j`` (3, 3) maps frame-j vectors into
frame i (``slam.geometry``). The residual in frame i is

    r = R_i_j p + t_i_j - q     (N, 3), metres.

If p and q carry covariances C_p (frame j) and C_q (frame i), first-order propagation gives
Cov[r] = R_i_j C_p R_i_j^T + C_q (``fuse_pair_covariance``); a scheme turns that, or a
cheaper proxy, into an information matrix ``info`` (N, 3, 3), m^-2, with the whitened cost
``r^T info r``. Rotating both frames leaves ``r^T info r`` unchanged for every scheme.

Inputs. ``pred_p`` / ``pred_q`` are Mappings of per-point fields, exactly what
``uncertainty.prediction.Prediction.sample`` returns, each with leading axis N:

- ``points`` (N, 3) float, metres, that frame's camera coordinates;
- ``valid``  (N,) bool, optional, False drops the pair;
- ``conf``   (N,) float >= 1, DUSt3R-style confidence (no variance semantics);
- ``kappa``  (N,) > 0, ``nu`` (N,) > 4, ``L`` (N, 3, 3) lower triangular (m): NIW
  parameters (``uncertainty.niw``);
- ``cov``    (N, 3, 3) symmetric positive definite, m^2, that frame's coordinates;
- ``var``    (N,) > 0, m^2, isotropic per-axis variance of a Gaussian head.

Output. ``compute`` returns a ``WeightResult``: ``info`` (N, 3, 3) float64 m^-2,
``weight = trace(info) / 3`` (N,) float64 m^-2 (the mean per-axis precision; for isotropic
schemes ``info = weight * I``), ``valid`` (N,) bool and ``sqrt_info`` (the upper-triangular
U with U^T U = info, ``slam.types.Correspondences`` convention). Pairs with invalid or
non-finite inputs, or whose fused covariance is not positive definite, get ``valid = False``
and exactly zero info and weight (never NaN). Global problems (shapes, a bad rotation, a
missing field, an unknown name or option) raise ``UncertaintyError``.

Schemes (``SCHEMES``, keyed by name; each object's docstring documents it):

- ``uniform``: ``I / sigma0^2`` (points only);
- ``conf``: MASt3R-SLAM's ``sqrt(c_p c_q) I / sigma0^2``, 0 below ``conf_min``;
- ``sensor``: the Kinect noise model (axial ``1.425e-3 z^2``, lateral ``z sigma_px / f``),
  fused ``(R C_p R^T + C_q)^-1``;
- ``sensor_adaptive``: ``sensor`` in absolute units with a per-frame noise scale fitted to
  the frame's residuals (``residual_frame_var``);
- ``niw_alea``, ``niw_epi``, ``niw_total``: isotropic ``3 I / (tr S_p + tr S_q)`` with the
  chosen Trust3R (NIW) readout;
- ``niw_full``: full ``(R Sigma_p R^T + Sigma_q)^-1`` of the NIW readout;
- ``student_t``: IRLS ``(nu_t + 3) / (nu_t + delta)`` times the inverse fused predictive
  scale;
- ``niw_axial``, ``student_t_axial``: ``niw_full`` / ``student_t`` with each covariance made
  ray-aligned (the NIW precision along the viewing ray, the ``sensor`` lateral variance);
- ``niw_anchored``: Trust3R's predictive Student-t scale, ray-aligned (for the
  sensor-anchored head: the Kinect model with a learned axial factor), absolute units,
  times the predicted per-frame noise scale ``frame_var`` when the prediction has one;
- ``niw_anchored_unscaled``: ``niw_anchored`` without the frame scale (the ablation);
- ``hetero``: a Gaussian head's ``(R C_p R^T + C_q)^-1`` (``cov`` or ``var``).

``supported_schemes(prediction)`` lists those a prediction's fields allow,
``default_scheme(prediction)`` names the one it is tracked with by default
(``DEFAULT_SCHEMES``) and ``standard_schemes(prediction)`` the standard comparison set
(``STANDARD_SCHEMES``: the default first, then the baselines); ``scheme_set(name,
prediction)`` resolves ``"all"`` or ``"standard"`` (``SCHEME_SETS``).

Split at the pose. What a scheme computes from one point alone (its covariance, a readout)
does not depend on ``R_i_j``: ``prepare(scheme, pred)`` checks one side's fields and computes
it once (``PreparedPoints``); ``compute_prepared(scheme, R_i_j, prepared_p, prepared_q)`` does
the rest on the matched rows (``PreparedPoints.take``) at each rotation -- the fused
``R C_p R^T + C_q``, the residual-dependent IRLS -- and returns ``PairWeights``: the pair
covariance whose inverse is the information, so a caller that adds a covariance (a tracker's
association noise) inverts once. ``compute`` is the two in one call, with the same numbers.

Implementation: symmetric matrices are handled internally *packed* as their 6 unique
entries in ``uncertainty.niw.SYM3_ORDER`` = (00, 11, 22, 01, 02, 12) and stored
component-first, as "rows" (6, N) (``uncertainty.niw.matrix_rows``), so every per-point
operation is a contiguous element-wise array expression: closed-form products, a cofactor
inverse, and R S R^T as one (6, 6) @ (6, N) product. No batched 3x3 matmul, no
``np.linalg.inv``.

Example::

    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> pts = rng.normal(size=(4, 3)) + [0, 0, 2]
    >>> res = compute("sensor", np.eye(3), {"points": pts}, {"points": pts})
    >>> res.info.shape, res.valid.all()
    ((4, 3, 3), np.True_)
"""

from __future__ import annotations

import inspect
import logging
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from functools import cached_property
from types import MappingProxyType

import numpy as np

from datasets.sensor_model import (
    KHOSHELHAM_AXIAL_COEFF,
    KINECT_AXIAL_FLOOR_M,
    KINECT_FOCAL_PX,
    KINECT_LATERAL_SIGMA_PX,
)
from uncertainty import niw
from uncertainty.errors import UncertaintyError, UnknownNameError
from uncertainty.prediction import POINT_FIELDS

logger = logging.getLogger(__name__)

#: Trailing shape of every per-point field a scheme may read.
#: ``frame_var`` is the frame's noise scale s^2 repeated per point (``Prediction.sample``).
FIELD_SHAPES: dict[str, tuple[int, ...]] = {**POINT_FIELDS, "valid": (), "frame_var": ()}
#: Modes of ``normalise_weights``.
NORMALISE_MODES: tuple[str, ...] = ("mean", "max", "median")
#: Default relative determinant guard of ``inv_sym3``: det > rel_tol (trace / 3)^3.
INV_REL_TOL = 1e-12
#: Pairs per chunk inside ``compute``.
_CHUNK = 1 << 14

#: A harmless stand-in per field (in the internal row layout), written where a pair is
#: invalid so that the vectorised math raises no warnings; those pairs are zeroed at the end.
_SAFE_ROWS = {
    "points": np.array([0.0, 0.0, 1.0]),
    "conf": 1.0,
    "kappa": 1.0,
    "nu": 5.0,
    "L": np.eye(3).ravel(),
    "cov": np.array([1.0, 1.0, 1.0, 0.0, 0.0, 0.0]),
    "var": 1.0,
    "frame_var": 1.0,
}


# --------------------------------------------------------------------------- packed rows algebra
# A "rows" array s has shape (6, N): s[k] is packed entry k (SYM3_ORDER) of all N matrices.


def _sym_rows(S: np.ndarray) -> np.ndarray:
    """(N, 3, 3) -> (6, N) packed rows (upper triangle)."""
    return niw.matrix_rows(S)[niw._FLAT_OF_PACKED]


def _rows_to_sym(s: np.ndarray) -> np.ndarray:
    """(6, N) packed rows -> (N, 3, 3) C-contiguous symmetric matrices."""
    return np.ascontiguousarray(s[niw._PACKED_OF_FLAT].T).reshape(-1, 3, 3)


# Row / column indices (a, b) of the packed entries, and which are off the diagonal.
_PACK_A, _PACK_B = (np.array(ix) for ix in zip(*niw.SYM3_ORDER))
_PACK_OFF = _PACK_A != _PACK_B


def _rotation_matrix_packed(R: np.ndarray) -> np.ndarray:
    """(6, 6) M with pack(R S R^T) = M @ pack(S) for symmetric S:
    ``M[k, m] = R[a, i] R[b, j] + R[a, j] R[b, i]`` (second term for i != j only) with
    (a, b), (i, j) the entries k, m of ``SYM3_ORDER``."""
    Ra, Rb = R[_PACK_A], R[_PACK_B]  # (6, 3): rows a, b of each packed entry k
    return Ra[:, _PACK_A] * Rb[:, _PACK_B] + np.where(_PACK_OFF, Ra[:, _PACK_B] * Rb[:, _PACK_A],
                                                      0.0)


def _rotate_rows(R: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Rows of R S R^T: one (6, 6) @ (6, N) product."""
    return _rotation_matrix_packed(R) @ s


def _inv_rows(s: np.ndarray, rel_tol: float = INV_REL_TOL) -> tuple[np.ndarray, np.ndarray]:
    """Cofactor inverse of packed SPD rows; (inverse (6, N), ok (N,)), zeros where not ok.

    ok requires finiteness and positive definiteness by Sylvester's criterion, with the
    determinant guard det > rel_tol (trace / 3)^3 against near-singular matrices.
    """
    a, b, c, d, e, f = s
    cof = np.empty_like(s)
    cof[0] = b * c - f * f
    cof[1] = a * c - e * e
    cof[2] = a * b - d * d
    cof[3] = e * f - d * c
    cof[4] = d * f - b * e
    cof[5] = d * e - a * f
    det = a * cof[0] + d * cof[3] + e * cof[4]
    ok = _inv_guard(a, b, c, cof[2], det, rel_tol)
    inv_det = np.divide(1.0, det, out=np.zeros_like(det), where=ok)
    cof *= inv_det
    return cof, ok


def _inv_guard(a, b, c, cof2, det, rel_tol):
    """The ``ok`` of ``_inv_rows`` from its diagonal rows a, b, c, cofactor 2 and det."""
    with np.errstate(invalid="ignore", over="ignore"):
        scale = (a + b + c) * (1.0 / 3.0)
        return np.isfinite(det) & (a > 0) & (cof2 > 0) & (det > rel_tol * scale**3)


def _invertible_rows(s: np.ndarray, rel_tol: float = INV_REL_TOL) -> np.ndarray:
    """(N,) bool: the ``ok`` of ``_inv_rows(s)`` (the same expressions) without the inverse."""
    a, b, c, d, e, f = s
    with np.errstate(invalid="ignore", over="ignore"):
        det = a * (b * c - f * f) + d * (e * f - d * c) + e * (d * f - b * e)
        return _inv_guard(a, b, c, a * b - d * d, det, rel_tol)


def _det_rows(s: np.ndarray) -> np.ndarray:
    """(N,) determinants of packed rows (6, N) (cofactor expansion along the first row)."""
    a, b, c, d, e, f = s
    return a * (b * c - f * f) + d * (e * f - d * c) + e * (d * f - b * e)


def _matvec_rows(s: np.ndarray, r: np.ndarray) -> np.ndarray:
    """S r as rows (3, N) for packed rows s (6, N) and vector rows r (3, N)."""
    a, b, c, d, e, f = s
    x, y, z = r
    out = np.empty((3,) + a.shape)
    out[0] = a * x + d * y + e * z
    out[1] = d * x + b * y + f * z
    out[2] = e * x + f * y + c * z
    return out


def _quad_rows(s: np.ndarray, r: np.ndarray) -> np.ndarray:
    """r^T S r for packed rows s (6, N) and residual rows r (3, N)."""
    x, y, z = r
    return (
        s[0] * x * x
        + s[1] * y * y
        + s[2] * z * z
        + 2.0 * (s[3] * x * y + s[4] * x * z + s[5] * y * z)
    )


def _pd_rows(s: np.ndarray) -> np.ndarray:
    """(N,) bool: finite and positive definite (Sylvester's criterion) for packed rows."""
    a, b, c, d, e, f = s
    with np.errstate(invalid="ignore", over="ignore"):
        det = a * (b * c - f * f) - d * (d * c - e * f) + e * (d * f - b * e)
        return np.isfinite(det) & (a > 0) & (a * b - d * d > 0) & (det > 0)


def _iso_rows(w: np.ndarray) -> np.ndarray:
    """Rows of w I."""
    out = np.zeros((6,) + w.shape)
    out[0] = out[1] = out[2] = w
    return out


#: The packed-row algebra, public for callers that keep per-pair matrices as rows (6, N)
#: in a hot loop (``slam.frontend``'s tracker): no (N, 3, 3) temporaries.
sym_rows = _sym_rows
rows_to_sym = _rows_to_sym
rotate_rows = _rotate_rows
rotation_matrix_rows = _rotation_matrix_packed
inv_rows = _inv_rows
quad_rows = _quad_rows
matvec_rows = _matvec_rows
det_rows = _det_rows


def _check_sym(name: str, S: np.ndarray) -> np.ndarray:
    S = np.asarray(S, dtype=np.float64)
    if S.ndim < 2 or S.shape[-2:] != (3, 3):
        raise UncertaintyError(f"{name}: expected shape (*, 3, 3), got {S.shape}")
    return S


def _check_rotation(R_i_j: np.ndarray) -> np.ndarray:
    R = np.asarray(R_i_j, dtype=np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise UncertaintyError(f"R_i_j: expected a finite (3, 3) rotation, got shape {R.shape}")
    err = float(np.max(np.abs(R.T @ R - np.eye(3))))
    det = float(np.linalg.det(R))
    if err > 1e-6 or det < 0:
        raise UncertaintyError(
            f"R_i_j: must be a rotation (R^T R = I, det = +1); max |R^T R - I| = {err:.3g}, "
            f"det = {det:.6g}"
        )
    return R


def fuse_pair_covariance(R_i_j: np.ndarray, cov_p: np.ndarray, cov_q: np.ndarray) -> np.ndarray:
    """Covariance of r = R_i_j p + t - q: ``R_i_j cov_p R_i_j^T + cov_q``, (*, 3, 3) m^2.

    Args:
        R_i_j: (3, 3) rotation from frame j to frame i.
        cov_p: (*, 3, 3) symmetric, m^2, frame j.  cov_q: (*, 3, 3) symmetric, m^2, frame i.
    """
    R = _check_rotation(R_i_j)
    cov_p = _check_sym("cov_p", cov_p)
    cov_q = _check_sym("cov_q", cov_q)
    if cov_p.shape != cov_q.shape:
        raise UncertaintyError(f"cov_p {cov_p.shape} and cov_q {cov_q.shape} differ in shape")
    batch = cov_p.shape[:-2]
    s = _rotate_rows(R, _sym_rows(cov_p.reshape(-1, 3, 3))) + _sym_rows(cov_q.reshape(-1, 3, 3))
    return _rows_to_sym(s).reshape(batch + (3, 3))


def inv_sym3(S: np.ndarray, *, rel_tol: float = INV_REL_TOL) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of symmetric positive definite 3x3 matrices by cofactors (adjugate / det).

    Args:
        S: (*, 3, 3) symmetric (the upper triangle is read), any units u.
        rel_tol: determinant guard; a matrix counts as singular unless
            det > rel_tol (trace / 3)^3.

    Returns:
        inv (*, 3, 3) float64 (units 1/u) and ok (*,) bool; where ok is False
        (non-finite, not positive definite, or near-singular) inv is exactly zero.
    """
    S = _check_sym("inv_sym3", S)
    batch = S.shape[:-2]
    inv, ok = _inv_rows(_sym_rows(S.reshape(-1, 3, 3)), rel_tol)
    return _rows_to_sym(inv).reshape(batch + (3, 3)), ok.reshape(batch)


def _chol_upper_rows(s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form 3x3 Cholesky A = L L^T of packed rows; U = L^T as (N, 3, 3), and ok (N,)."""
    a00, a11, a22, a01, a02, a12 = s
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        u = np.zeros((9,) + a00.shape)
        u[0] = np.sqrt(a00)
        u[1] = a01 / u[0]
        u[2] = a02 / u[0]
        p11 = a11 - u[1] * u[1]
        u[4] = np.sqrt(p11)
        u[5] = (a12 - u[2] * u[1]) / u[4]
        p22 = a22 - u[2] * u[2] - u[5] * u[5]
        u[8] = np.sqrt(p22)
        ok = (a00 > 0) & (p11 > 0) & (p22 > 0) & np.isfinite(u[1] + u[2] + u[5] + u[8])
    return np.ascontiguousarray(u.T).reshape(-1, 3, 3), ok


def sqrt_information(info: np.ndarray) -> np.ndarray:
    """Upper-triangular square-root information U, ``U^T U = info``, (*, 3, 3) float64, 1/m.

    Positive definite matrices use a closed-form 3x3 Cholesky (U = chol(info)^T, positive
    diagonal). Positive semi-definite rank-deficient ones (a zero info included) fall
    back to an eigen decomposition followed by QR, which still gives an upper-triangular
    U with U^T U = info (zero info gives U = 0). Non-finite matrices give U = 0.
    Whitened residual: ``e = U @ r``, ``|e|^2 = r^T info r`` (``slam.types``).
    """
    info = _check_sym("sqrt_information", info)
    batch = info.shape[:-2]
    flat = info.reshape(-1, 3, 3)
    return _sqrt_information(_sym_rows(flat), flat).reshape(batch + (3, 3))


def sqrt_information_rows(info_rows: np.ndarray) -> np.ndarray:
    """``sqrt_information`` of packed rows (6, N) (``SYM3_ORDER``, m^-2): (N, 3, 3), 1/m.

    The same U as ``sqrt_information(rows_to_sym(info_rows))``, without the (N, 3, 3) round
    trip for the positive definite rows.
    """
    return _sqrt_information(info_rows, None)


def _sqrt_information(s: np.ndarray, flat: np.ndarray | None) -> np.ndarray:
    """U (N, 3, 3) of packed rows s (6, N); ``flat`` (N, 3, 3) the same matrices (or None:
    built from s where needed)."""
    U, ok = _chol_upper_rows(s)
    bad = ~ok
    if np.any(bad):
        A = flat[bad] if flat is not None else _rows_to_sym(s[:, bad])
        finite = np.all(np.isfinite(A), axis=(-2, -1))
        Ub = np.zeros_like(A)
        if np.any(finite):
            A = 0.5 * (A[finite] + np.swapaxes(A[finite], -1, -2))
            lam, Q = np.linalg.eigh(A)
            M = np.sqrt(np.clip(lam, 0.0, None))[..., :, None] * np.swapaxes(Q, -1, -2)
            Rf = np.linalg.qr(M, mode="r")
            # QR's R may have negative diagonal entries; flipping a row's sign keeps R^T R.
            sign = np.where(np.diagonal(Rf, axis1=-2, axis2=-1) < 0, -1.0, 1.0)
            Ub[finite] = Rf * sign[..., :, None]
        U[bad] = Ub
    return U


def normalise_weights(
    weight: np.ndarray, mode: str = "mean", valid: np.ndarray | None = None
) -> np.ndarray:
    """Divide weights by their mean, max or median over valid, positive entries.

    Args:
        weight: (N,) >= 0.  mode: one of ``NORMALISE_MODES``.
        valid: (N,) bool, optional; default ``weight > 0``.

    Returns:
        (N,) float64 dimensionless copy; an input with no positive valid entry is returned
        unchanged (as float64).
    """
    w = np.asarray(weight, dtype=np.float64)
    return w / _reference_weight(w, mode, valid)


def _reference_weight(w: np.ndarray, mode: str, valid: np.ndarray | None) -> float:
    """Mean / max / median of the valid positive weights; 1.0 if there are none."""
    if mode not in NORMALISE_MODES:
        raise UnknownNameError("normalisation mode", mode, NORMALISE_MODES)
    use = (w > 0) if valid is None else (np.asarray(valid, dtype=bool) & (w > 0))
    if not np.any(use):
        return 1.0
    return float({"mean": np.mean, "max": np.max, "median": np.median}[mode](w[use]))


def information_scale(info: np.ndarray, valid: np.ndarray | None = None, *,
                      sigma_ref: float) -> float:
    """Scalar s that puts a set of 3x3 informations on a shared absolute scale.

    Schemes differ wildly in absolute scale (a confidence has no unit; NIW readouts of one
    model can be 3x apart), and any fixed covariance added to theirs (association noise,
    a loop prior) then weighs differently per scheme. ``s info`` has a median geometric-mean
    per-axis precision ``det(s info)^(1/3)`` of exactly ``sigma_ref^-2``: the scheme keeps
    its relative weighting between points (and between axes), its absolute level is the
    shared, documented choice ``sigma_ref``. The determinant's cube root is orientation-free
    and scale-equivariant, so an anisotropic (ray-aligned) information is not judged by its
    largest axis as the trace would.

    Args:
        info: (N, 3, 3) symmetric positive semi-definite, m^-2.
        valid: (N,) bool, rows to use (default: every row with det > 0).
        sigma_ref: metres > 0, the reference per-axis standard deviation.

    Returns:
        s > 0 (m^2 m^-2, dimensionless); 1.0 when no row qualifies.
    """
    if not np.isfinite(sigma_ref) or sigma_ref <= 0:
        raise UncertaintyError(f"information_scale: sigma_ref must be > 0 m, got {sigma_ref!r}")
    info = np.asarray(info, dtype=np.float64)
    if info.ndim != 3 or info.shape[1:] != (3, 3):
        raise UncertaintyError(f"information_scale: info must be (N, 3, 3), got {info.shape}")
    a = info
    det = (a[:, 0, 0] * (a[:, 1, 1] * a[:, 2, 2] - a[:, 1, 2] * a[:, 2, 1])
           - a[:, 0, 1] * (a[:, 1, 0] * a[:, 2, 2] - a[:, 1, 2] * a[:, 2, 0])
           + a[:, 0, 2] * (a[:, 1, 0] * a[:, 2, 1] - a[:, 1, 1] * a[:, 2, 0]))
    use = np.isfinite(det) & (det > 0)
    if valid is not None:
        use &= np.asarray(valid, dtype=bool)
    if not use.any():
        return 1.0
    level = float(np.median(np.cbrt(det[use])))
    return 1.0 / (sigma_ref**2 * level)


def information_scale_cov(cov_rows: np.ndarray, valid: np.ndarray | None = None, *,
                          sigma_ref: float, det: np.ndarray | None = None) -> float:
    """``information_scale`` of the informations ``C^-1`` given the packed rows (6, N) of
    their covariances C (m^2), without inverting them: ``det(C^-1) = 1 / det(C)``.

    Multiply the informations by the result, or divide the covariances by it. Equal to
    ``information_scale(rows_to_sym(inv_rows(cov_rows)[0]), valid, sigma_ref=sigma_ref)``
    up to rounding. ``det``: (N,) ``det_rows(cov_rows)`` when the caller has it already.
    """
    if not np.isfinite(sigma_ref) or sigma_ref <= 0:
        raise UncertaintyError(f"information_scale: sigma_ref must be > 0 m, got {sigma_ref!r}")
    if det is None:
        det = _det_rows(np.asarray(cov_rows, dtype=np.float64))
    with np.errstate(invalid="ignore", over="ignore"):
        use = np.isfinite(det) & (det > 0)
    if valid is not None:
        use &= np.asarray(valid, dtype=bool)
    if not use.any():
        return 1.0
    # median(cbrt(1 / det)) from the middle determinant(s) alone: cbrt(1 / x) is monotone,
    # so the middle values are those of the middle determinants (np.median's numbers).
    d = det[use]
    mid = sorted({(len(d) - 1) // 2, len(d) // 2})
    level = float(np.mean(np.cbrt(1.0 / np.partition(d, mid)[mid])))
    return 1.0 / (sigma_ref**2 * level)


# --------------------------------------------------------------------------- sensor model


def _sensor_cov_rows(
    pts: np.ndarray, f: float, sigma_px: float, axial_coeff: float, axial_floor: float
) -> tuple[np.ndarray, np.ndarray]:
    """Packed rows (6, N) of ``sensor_covariance`` from point rows (3, N), and ok (N,)."""
    x, y, z, inv_n2, ok = _point_rows(pts)
    var_lat = (z * (sigma_px / f)) ** 2
    var_axial = (axial_coeff * z * z) ** 2 + axial_floor**2
    return _ray_aligned_rows(x, y, z, inv_n2, var_axial, var_lat), ok


def _point_rows(pts: np.ndarray):
    """Point rows (3, N) -> x, y, z (invalid points replaced by (0, 0, 1)), 1 / |p|^2 and
    ok (N,): finite with z > 0."""
    x, y, z = pts
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        ok = np.isfinite(x + y + z) & (z > 0)
        if not np.all(ok):
            x, y, z = np.where(ok, x, 0.0), np.where(ok, y, 0.0), np.where(ok, z, 1.0)
        inv_n2 = 1.0 / (x * x + y * y + z * z)
    return x, y, z, inv_n2, ok


def _ray_aligned_rows(x, y, z, inv_n2, var_axial, var_lat) -> np.ndarray:
    """Packed rows (6, N) of ``var_axial d d^T + var_lat (I - d d^T)``, d = p / |p|."""
    k = (var_axial - var_lat) * inv_n2  # (sigma_axial^2 - sigma_lat^2) / |p|^2
    s = np.empty((6,) + np.shape(x))
    s[0] = var_lat + k * x * x
    s[1] = var_lat + k * y * y
    s[2] = var_lat + k * z * z
    s[3] = k * x * y
    s[4] = k * x * z
    s[5] = k * y * z
    return s


def _axial_rows(points: np.ndarray, cov: np.ndarray, *, sigma_floor: float, f: float,
                sigma_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Ray-aligned packed rows (6, N) from NIW covariance rows ``cov`` (6, N) at ``points``
    (3, N): axial variance ``1 / (d^T (S + floor^2 I)^-1 d)`` -- the precision along the ray,
    the part of S that same-pixel labels identify -- and the ``sensor`` scheme's lateral
    variance ``(z sigma_px / f)^2 + floor^2``."""
    x, y, z, inv_n2, ok = _point_rows(points)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        reg = np.array(cov, dtype=np.float64, copy=True)
        reg[:3] += sigma_floor**2
        inv, inv_ok = _inv_rows(reg)
        prec = _quad_rows(inv, np.stack([x, y, z])) * inv_n2
        ok &= inv_ok & np.isfinite(prec) & (prec > 0)
        var_axial = np.divide(1.0, prec, out=np.ones_like(prec), where=ok)
    var_lat = (z * (sigma_px / f)) ** 2 + sigma_floor**2
    return _ray_aligned_rows(x, y, z, inv_n2, var_axial, var_lat), ok


def sensor_covariance(
    points: np.ndarray,
    *,
    f: float = KINECT_FOCAL_PX,
    sigma_px: float = KINECT_LATERAL_SIGMA_PX,
    axial_coeff: float = KHOSHELHAM_AXIAL_COEFF,
    axial_floor: float = KINECT_AXIAL_FLOOR_M,
) -> np.ndarray:
    """Depth-camera (Kinect-like) noise covariance of back-projected points, (*, 3, 3) m^2.

    Axial noise along the viewing ray grows with depth squared (Khoshelham & Elberink,
    "Accuracy and resolution of Kinect depth data", Sensors 2012):
    ``sigma_axial = sqrt((axial_coeff z^2)^2 + axial_floor^2)`` with z in metres; lateral
    noise is the pixel noise back-projected, ``sigma_lat = z sigma_px / f``. With r the
    unit ray from the camera centre to the point,

        C = sigma_lat^2 I + (sigma_axial^2 - sigma_lat^2) r r^T.

    Args:
        points: (*, 3) metres, camera frame (z forward).
        f: focal length, pixels (TUM default 525).
        sigma_px: lateral (matching / quantisation) noise, pixels.
        axial_coeff: 1/m, Khoshelham & Elberink's 1.425e-3.
        axial_floor: metres, added in quadrature so near points are not over-trusted.
        The defaults are the Kinect constants of ``datasets.sensor_model`` (one source).

    Returns:
        (*, 3, 3) float64 in the same camera frame; NaN where the point is non-finite or
        z <= 0 (no valid measurement), so downstream validity checks reject it.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim < 1 or pts.shape[-1] != 3:
        raise UncertaintyError(f"sensor_covariance: points must be (*, 3), got {pts.shape}")
    batch = pts.shape[:-1]
    s, ok = _sensor_cov_rows(
        np.ascontiguousarray(pts.reshape(-1, 3).T), f, sigma_px, axial_coeff, axial_floor
    )
    s[:, ~ok] = np.nan
    return _rows_to_sym(s).reshape(batch + (3, 3))


# --------------------------------------------------------------------------- schemes


class FrameScale(StrEnum):
    """``Scheme.frame_scale``: where a scheme's frame-level noise scale s^2 comes from."""

    NONE = "none"  # no frame-level scale
    RESIDUAL = "residual"  # from the alignment's residuals (``residual_frame_var``)
    PREDICTED = "predicted"  # the predictions' ``frame_var`` (Trust3R's frame scale)


#: Median of the chi-square distribution with one degree of freedom
#: (``scipy.stats.chi2.ppf(0.5, 1)``): the median of (r / sigma)^2 for Gaussian r.
MEDIAN_CHI2_1 = 0.45493642311957283
#: Range ``residual_frame_var`` clips its estimate to (dimensionless): a frame whose
#: residuals are 10x (or 0.1x) the model's standard deviation is already extreme.
FRAME_VAR_RANGE = (0.01, 100.0)


def residual_frame_var(r_n: np.ndarray, var_n: np.ndarray,
                       valid: np.ndarray | None = None) -> float:
    """Frame-level noise scale s^2 of one alignment estimated from its own residuals.

    The robust ratio of the residuals to the modelled noise, ``median((r_n)^2 / var_n) /
    MEDIAN_CHI2_1``: for Gaussian residuals with variance ``s^2 var_n`` it is a consistent
    estimate of s^2 that ignores up to half of the pairs being outliers. Use the residual
    component that the pair actually constrains (point-to-plane: the component along the
    surface normal, with its modelled variance ``n^T C_pair n``). The ``sensor_adaptive``
    scheme's tracker divides the information by it (``slam.frontend``).

    Args:
        r_n: (N,) residuals, metres.  var_n: (N,) their modelled variances, m^2, > 0.
        valid: (N,) bool, pairs to use (default: every finite pair with var_n > 0).

    Returns:
        s^2 (dimensionless) clipped to ``FRAME_VAR_RANGE``; 1.0 when no pair qualifies.
    """
    r_n = np.asarray(r_n, dtype=np.float64)
    var_n = np.asarray(var_n, dtype=np.float64)
    if r_n.shape != var_n.shape or r_n.ndim != 1:
        raise UncertaintyError(f"residual_frame_var: r_n {r_n.shape} and var_n {var_n.shape} "
                               "must be equal (N,) shapes")
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        use = np.isfinite(r_n) & np.isfinite(var_n) & (var_n > 0)
        if valid is not None:
            use &= np.asarray(valid, dtype=bool)
        if not use.any():
            return 1.0
        ratio = float(np.median(r_n[use] ** 2 / var_n[use])) / MEDIAN_CHI2_1
    return float(np.clip(ratio, *FRAME_VAR_RANGE))


@dataclass(frozen=True)
class Scheme:
    """A named weighting scheme; ``SCHEMES[name].__doc__`` documents that scheme.

    A scheme is split at the pose: ``point`` computes one prediction's pose-independent
    per-point quantities (a point's covariance, a readout), once per frame (``prepare``);
    ``pair`` combines two sides' prepared rows at the current rotation (``compute_prepared``).
    ``compute`` runs both.

    Attributes:
        name: registry key.
        fields: per-point fields it reads from both predictions; an entry that is a tuple
            means "one of these", the first present in both predictions is used.
        options: option name -> default value (keyword arguments of ``compute``).
        pair: ``pair(n, R, dp, dq, residual, **options) -> (cov, info, ok)``: ``dp``, ``dq``
            the two sides' ``point`` rows plus the sanitised optional / alternative fields
            that both carry (``cov`` packed (6, n), scalars (n,)); residual rows (3, n) or
            None. ``cov`` (6, n) packed rows of the pair covariance C whose inverse is the
            information; ``info`` the information rows when the scheme computes them itself
            (isotropic and IRLS schemes; then ``C = info^-1`` up to rounding), None when
            the information is ``C^-1`` (the caller inverts once); ``ok`` (n,) bool.
        point: ``point(fields, **options) -> dict`` of rows (trailing axis n): one side's
            pose-independent quantities from its sanitised float64 base fields in the
            internal row layout (points (3, n), L (9, n), scalars (n,)); None: none.
        uses_residual: whether the residual enters (student_t).
        optional: fields read when both predictions carry them (``frame_var``).
        absolute: the information is in calibrated physical units (m^-2) and meant to be
            used as it is; a tracker does not renormalise it per frame
            (``slam.frontend.FrontendConfig.info_sigma_ref``).
        frame_scale: where the frame-level noise scale s^2 comes from (``FrameScale``):
            "none"; "residual", estimated by the caller from the alignment's own residuals
            (``residual_frame_var``); "predicted", the predictions' ``frame_var``.
    """

    name: str
    fields: tuple
    options: Mapping[str, object]
    pair: Callable = field(repr=False)
    point: Callable | None = field(default=None, repr=False)
    uses_residual: bool = False
    optional: tuple = ()
    absolute: bool = False
    frame_scale: str = "none"

    def __post_init__(self):
        object.__setattr__(self, "__doc__", inspect.getdoc(self.pair))

    def resolve_fields(self, pred_p: Mapping, pred_q: Mapping) -> tuple[str, ...]:
        """Concrete field names for this pair of predictions; a missing one raises."""
        names = []
        for entry in self.fields:
            alternatives = entry if isinstance(entry, tuple) else (entry,)
            for which, pred in (("pred_p", pred_p), ("pred_q", pred_q)):
                if not any(a in pred for a in alternatives):
                    raise _missing_field(self.name, alternatives, which, pred)
            chosen = next((a for a in alternatives if a in pred_p and a in pred_q), None)
            if chosen is None:
                raise UncertaintyError(
                    f"scheme {self.name!r}: pred_p and pred_q must carry the same one of "
                    f"{list(alternatives)}; pred_p has {sorted(pred_p)}, pred_q {sorted(pred_q)}"
                )
            names.append(chosen)
        return tuple(names)


def _missing_field(scheme: str, alternatives, which: str, pred) -> UncertaintyError:
    wanted = " or ".join(repr(a) for a in alternatives)
    return UncertaintyError(f"scheme {scheme!r} needs field {wanted} in {which}; "
                            f"it has {sorted(pred)}")


def _optional_fields(sch: Scheme, opts: Mapping) -> tuple[str, ...]:
    """Fields ``sch`` reads when both sides carry them, with these options."""
    if sch.name == "sensor" and opts["use_cov"]:
        return (*sch.optional, "cov")
    return tuple(sch.optional)


def _passed_fields(sch: Scheme, opts: Mapping) -> frozenset[str]:
    """Fields that reach ``sch.pair`` as they are (sanitised rows): the alternatives and the
    optional fields; the others are ``sch.point``'s input."""
    alternatives = (a for entry in sch.fields if isinstance(entry, tuple) for a in entry)
    return frozenset((*alternatives, *_optional_fields(sch, opts)))


def _iso_pair(info_w: np.ndarray, ok: np.ndarray):
    """(cov, info, ok) of ``info = info_w I``: ``cov = I / info_w`` (0 where not ok)."""
    with np.errstate(divide="ignore"):
        cov_w = np.where(ok, 1.0 / info_w, 0.0)
    return _iso_rows(cov_w), _iso_rows(info_w), ok


def _uniform(n, R, dp, dq, residual, *, sigma0):
    """Every pair the same isotropic information ``I / sigma0^2`` (sigma0 in m, default 0.01).

    Fields: none. The unweighted baseline; equals ``conf`` with c_p = c_q = 1.
    """
    ok = np.ones(n, dtype=bool)
    return _iso_rows(np.full(n, sigma0**2)), _iso_rows(np.full(n, 1.0 / sigma0**2)), ok


def _conf_point(fp, **_):
    return {"conf": fp["conf"]}


def _conf(n, R, dp, dq, residual, *, conf_min, sigma0):
    """MASt3R-SLAM-style confidence weighting (Murai et al., CVPR 2025, tracker).

    Fields: ``conf``. ``w = sqrt(c_p c_q)`` (the geometric mean, like MASt3R-SLAM's match
    quality ``Qk = sqrt(Q_f Q_k)``); pairs with ``w < conf_min`` (default 1.5,
    MASt3R-SLAM's ``Q_conf``) get zero weight and valid False; ``info = w I / sigma0^2``
    with sigma0 the per-axis noise of a unit-confidence pair (m, default 0.01).
    Confidence has no variance semantics, so sigma0 only sets the absolute scale.
    """
    w = np.sqrt(dp["conf"] * dq["conf"])
    ok = w >= conf_min
    return _iso_pair(np.where(ok, w, 0.0) * (1.0 / sigma0**2), ok)


def _sensor_point(fp, *, f, sigma_px, axial_coeff, axial_floor, **_):
    cov, ok = _sensor_cov_rows(fp["points"], f, sigma_px, axial_coeff, axial_floor)
    return {"sensor_cov": cov, "sensor_ok": ok}


def _sensor(n, R, dp, dq, residual, *, use_cov, **_):
    """Depth-sensor noise model: full ``info = (R C_p R^T + C_q)^-1``.

    Fields: ``points``. C from ``sensor_covariance`` (axial 1.425e-3 z^2 along the ray with
    a floor, lateral ``z sigma_px / f``; options f = 525 px, sigma_px = 0.5 px,
    axial_coeff = 1.425e-3 1/m, axial_floor = 1e-3 m). With ``use_cov=True`` and a ``cov``
    field in both predictions, those covariances are used instead of recomputing (e.g. a
    sensor predictor with other parameters). The default is False because a ``cov`` field
    may come from another source (a Gaussian head) and would silently change the scheme.
    """
    if use_cov and "cov" in dp and "cov" in dq:
        return _rotate_rows(R, dp["cov"]) + dq["cov"], None, np.ones(n, dtype=bool)
    ok = dp["sensor_ok"] & dq["sensor_ok"]
    return _rotate_rows(R, dp["sensor_cov"]) + dq["sensor_cov"], None, ok


def _niw_decomposition(fp, variant):
    if variant not in niw.VARIANTS:
        raise UnknownNameError("NIW decomposition variant", variant, niw.VARIANTS)
    return niw._decompose_rows(fp["kappa"], fp["nu"], fp["L"], variant)


def _check_readout(readout):
    if readout not in niw.READOUTS:
        raise UnknownNameError("NIW readout", readout, niw.READOUTS)


def _make_niw_isotropic(readout: str) -> tuple[Callable, Callable]:
    def point(fp, *, variant, **_):
        return {"tr": _niw_decomposition(fp, variant).readout(readout)}

    def scheme(n, R, dp, dq, residual, *, sigma_floor, **_):
        tr = dp["tr"] + dq["tr"] + 6.0 * sigma_floor**2
        ok = np.isfinite(tr) & (tr > 0)
        cov = _iso_rows(np.where(ok, tr / 3.0, 0.0))
        return cov, _iso_rows(np.divide(3.0, tr, out=np.zeros_like(tr), where=ok)), ok

    scheme.__doc__ = f"""Isotropic Trust3R weight from the NIW {readout} covariance.

    Fields: ``kappa``, ``nu``, ``L``. With S_p, S_q the {readout} covariances of the two
    points (``uncertainty.niw.decompose``; option ``variant`` = "paper" (default) or
    "public_code"), ``w = 1 / (tr S_p + tr S_q)`` -- the trace of the fused pair covariance
    R S_p R^T + S_q, which is rotation invariant -- and ``info = 3 w I`` (so weight = 3 w).
    Option ``sigma_floor`` (metres, default 0) adds ``sigma_floor^2 I`` to each point's
    covariance, a noise floor that bounds how much one point can outweigh another.
    The factor 3 makes it equal to ``niw_full``'s inverse when both covariances are
    isotropic, so the two are on the same scale. The paper ranks by the epistemic trace
    (TRUST3R.md section 2), i.e. ``niw_epi``.
    """
    return point, scheme


def _niw_full_point(fp, *, readout, variant, **_):
    _check_readout(readout)
    return {"S": np.moveaxis(_niw_decomposition(fp, variant).packed(readout), -1, 0)}


def _niw_full(n, R, dp, dq, residual, *, sigma_floor, **_):
    """Full Trust3R information ``W = (R S_p R^T + S_q)^-1`` from NIW covariances.

    Fields: ``kappa``, ``nu``, ``L``. S = the chosen decomposition covariance: option
    ``readout`` in "aleatoric", "epistemic", "total" (default "total" = the Student-t
    predictive covariance Cov[x] under the paper variant, the covariance a Gaussian factor
    should use); option ``variant`` "paper" (default) or "public_code" (diagonal S);
    option ``sigma_floor`` (metres, default 0) adds ``sigma_floor^2 I`` to each S.
    """
    fused = _rotate_rows(R, dp["S"]) + dq["S"]
    fused[:3] += 2.0 * sigma_floor**2  # packed rows 0-2 are the diagonal
    return fused, None, np.ones(n, dtype=bool)


def _niw_axial_point(fp, *, readout, variant, sigma_floor, f, sigma_px):
    _check_readout(readout)
    S = np.moveaxis(_niw_decomposition(fp, variant).packed(readout), -1, 0)
    A, ok = _axial_rows(fp["points"], S, sigma_floor=sigma_floor, f=f, sigma_px=sigma_px)
    return {"A": A, "A_ok": ok}


def _niw_axial(n, R, dp, dq, residual, **_):
    """Trust3R information with a ray-aligned covariance: ``W = (R A_p R^T + A_q)^-1``.

    Fields: ``points``, ``kappa``, ``nu``, ``L``. A point's A has the NIW readout's
    precision along its viewing ray d (axial variance ``1 / (d^T S^-1 d)``, S the
    ``readout`` covariance as in ``niw_full``, regularised by ``sigma_floor^2 I``) and the
    ``sensor`` scheme's lateral variance ``(z sigma_px / f)^2`` (+ ``sigma_floor^2``).
    Why: the heads learn from same-pixel labels, whose error lies along the ray, so only
    the axial part of S is identified; the learned lateral part is near-degenerate, and
    inverting it (``niw_full``) over-trusts its thin directions.
    """
    return _rotate_rows(R, dp["A"]) + dq["A"], None, dp["A_ok"] & dq["A_ok"]


def _student_t_rows(fields) -> np.ndarray:
    """Packed predictive scale rows (6, N) of the NIW Student-t, Psi (kappa+1)/(kappa nu_t)."""
    nu_t = fields["nu"] - (niw.D - 1)
    return niw.psi_rows(fields["L"]) * ((fields["kappa"] + 1.0) / (fields["kappa"] * nu_t))


def _student_t_irls(fused, inv, ok, dp, dq, residual):
    """(cov, info, ok): ``inv`` (the inverse pair scale ``fused^-1``) scaled by the
    Student-t IRLS weight w, and the covariance ``fused / w`` it inverts."""
    nu_t = np.minimum(dp["nu"], dq["nu"]) - (niw.D - 1)
    if residual is None:
        delta = 0.0
    else:
        r_ok = np.isfinite(residual[0] + residual[1] + residual[2])
        ok = ok & r_ok
        delta = _quad_rows(inv, np.where(r_ok, residual, 0.0))
    w = (nu_t + 3.0) / (nu_t + delta)
    inv *= w
    return np.where(ok, fused / w, 0.0), inv, ok


def _student_t_point(fp, **_):
    return {"S": _student_t_rows(fp), "nu": fp["nu"]}


def _student_t_axial_point(fp, *, sigma_floor, f, sigma_px):
    A, ok = _axial_rows(fp["points"], _student_t_rows(fp), sigma_floor=sigma_floor, f=f,
                        sigma_px=sigma_px)
    return {"A": A, "A_ok": ok, "nu": fp["nu"]}


def _student_t_axial(n, R, dp, dq, residual, **_):
    """``student_t`` with each point's scale matrix made ray-aligned as in ``niw_axial``.

    Fields: ``points``, ``kappa``, ``nu``, ``L``. Options as ``niw_axial``'s (no readout:
    the predictive scale matrix is used).
    """
    fused = _rotate_rows(R, dp["A"]) + dq["A"]
    inv, ok = _inv_rows(fused)
    return _student_t_irls(fused, inv, ok & dp["A_ok"] & dq["A_ok"], dp, dq, residual)


def _student_t(n, R, dp, dq, residual, *, sigma_floor):
    """Student-t IRLS weights from the NIW predictives (Lange et al., JASA 1989).

    Fields: ``kappa``, ``nu``, ``L``. Per point the predictive is t(nu_t, m, Sigma_t)
    (``uncertainty.niw.predictive``, Sigma_t the scale matrix). The pair is approximated
    by one t with scale ``Sigma = R Sigma_t,p R^T + Sigma_t,q`` (a sum of t's is not a t;
    this is the usual approximation) and dof ``nu_t = min(nu_t,p, nu_t,q)`` (the heavier
    tail dominates). With ``delta = r^T Sigma^-1 r`` for the given residual r, the EM /
    IRLS weight is ``w = (nu_t + 3) / (nu_t + delta)`` and ``info = w Sigma^-1``.
    ``residual=None`` means delta = 0, i.e. the weight at the mode, ``(nu_t + 3) / nu_t``.
    Pairs with a non-finite residual are invalid. Option ``sigma_floor`` (metres, default
    0) adds ``sigma_floor^2 I`` to each point's scale matrix, as for ``niw_full``.
    """
    fused = _rotate_rows(R, dp["S"]) + dq["S"]
    fused[:3] += 2.0 * sigma_floor**2  # packed rows 0-2 are the diagonal
    inv, ok = _inv_rows(fused)
    return _student_t_irls(fused, inv, ok, dp, dq, residual)


def _sensor_adaptive(n, R, dp, dq, residual, **_):
    """The ``sensor`` noise model in absolute units with a frame-level scale from the
    alignment's residuals: ``info = (R C_p R^T + C_q)^-1 / s^2``.

    Fields: ``points``. C as in ``sensor`` (same options). The returned information is the
    unscaled ``(R C_p R^T + C_q)^-1`` in m^-2; the caller estimates s^2 from the residuals
    along the normals (``residual_frame_var``) and divides (``slam.frontend`` does, at every
    Gauss-Newton iteration). The fair, non-learned rival of Trust3R's predicted frame scale
    (``niw_anchored``): the same absolute units and motion prior, a scale from the data.
    """
    return _sensor(n, R, dp, dq, residual, use_cov=False)


def _niw_anchored_point(fp, *, f, sigma_px, **_):
    A, ok = _axial_rows(fp["points"], _student_t_rows(fp), sigma_floor=0.0, f=f,
                        sigma_px=sigma_px)
    return {"A": A, "A_ok": ok}


def _niw_anchored(n, R, dp, dq, residual, *, frame_scale, **_):
    """Trust3R's predictive Student-t scale, ray-aligned, in absolute units, with the frame's
    predicted noise scale: ``W = (s_p^2 R A_p R^T + s_q^2 A_q)^-1``.

    Fields: ``points``, ``kappa``, ``nu``, ``L``; optional ``frame_var`` (s^2, from
    ``Prediction.frame_var``; used with option ``frame_scale=True``, the default). A point's
    A has the precision along its viewing ray d of the NIW predictive's scale matrix
    ``S = Sigma_t = (kappa + 1) / (kappa nu_t) Psi`` (axial ``1 / (d^T S^-1 d)``; the scale,
    not the covariance ``nu_t / (nu_t - 2) S``, which follows the tails) and the ``sensor``
    scheme's lateral variance ``(z sigma_px / f)^2`` (options f, sigma_px), with no noise
    floor. For the sensor-anchored head (``heads.AnchoredNIWHead``, ``uncertainty.anchored``:
    S is the Kinect model's ray-aligned covariance with a learned axial exp(g)) the axial
    part is exactly the model's ``exp(g) var_axial(z)`` times a kappa / nu factor, so with
    g = 0 at the initial kappa, nu and s^2 = 1 this is the ``sensor`` scheme's information.
    Meant to be used unnormalised (``Scheme.absolute``).
    """
    ap, aq = dp["A"], dq["A"]
    if frame_scale and "frame_var" in dp and "frame_var" in dq:
        ap = ap * dp["frame_var"]
        aq = aq * dq["frame_var"]
    return _rotate_rows(R, ap) + aq, None, dp["A_ok"] & dq["A_ok"]


def _hetero(n, R, dp, dq, residual):
    """Heteroscedastic Gaussian head: ``info = (R C_p R^T + C_q)^-1``.

    Fields: ``cov`` (N, 3, 3), or, if not both predictions carry it, ``var`` (N,) isotropic
    (then C = var I and info = I / (var_p + var_q) exactly).
    """
    if "cov" in dp:
        return _rotate_rows(R, dp["cov"]) + dq["cov"], None, np.ones(n, dtype=bool)
    tot = dp["var"] + dq["var"]
    ok = np.isfinite(tot) & (tot > 0)
    info = np.divide(1.0, tot, out=np.zeros_like(tot), where=ok)
    return _iso_rows(np.where(ok, tot, 0.0)), _iso_rows(info), ok


_NIW = ("kappa", "nu", "L")
_NIW_OPTIONS = {"variant": "paper", "sigma_floor": 0.0}
#: Default noise floor (metres) of the full-covariance schemes (``niw_full``, ``student_t``).
#: The embedded heads' covariances are nearly rank-deficient (same-pixel labels constrain
#: the error along the ray only), and inverting them over-trusts their thin directions; a
#: floor of 0.01 m had the lowest mean ATE of {0, 0.001, 0.003, 0.01} on the 7-Scenes
#: training range (``benchmarks/tuning/sigma_floor.md``). The isotropic schemes keep 0.
FULL_SIGMA_FLOOR = 0.01
#: Options of the ray-aligned schemes: the ``sensor`` scheme's lateral model (f, sigma_px)
#: and a 1 mm regularising floor (not tuned).
_AXIAL_OPTIONS = {"sigma_floor": 0.001, "f": KINECT_FOCAL_PX, "sigma_px": KINECT_LATERAL_SIGMA_PX}
_SENSOR_OPTIONS = {"f": KINECT_FOCAL_PX, "sigma_px": KINECT_LATERAL_SIGMA_PX,
                   "axial_coeff": KHOSHELHAM_AXIAL_COEFF, "axial_floor": KINECT_AXIAL_FLOOR_M}


def _isotropic(readout: str, name: str) -> Scheme:
    point, pair = _make_niw_isotropic(readout)
    return Scheme(name, _NIW, _NIW_OPTIONS, pair, point)


SCHEMES: Mapping[str, Scheme] = MappingProxyType(
    {
        s.name: s
        for s in (
            Scheme("uniform", (), {"sigma0": 0.01}, _uniform),
            Scheme("conf", ("conf",), {"conf_min": 1.5, "sigma0": 0.01}, _conf, _conf_point),
            Scheme("sensor", ("points",), {**_SENSOR_OPTIONS, "use_cov": False}, _sensor,
                   _sensor_point),
            _isotropic("aleatoric", "niw_alea"),
            _isotropic("epistemic", "niw_epi"),
            _isotropic("total", "niw_total"),
            Scheme("niw_full", _NIW, {"readout": "total", **_NIW_OPTIONS,
                                      "sigma_floor": FULL_SIGMA_FLOOR}, _niw_full,
                   _niw_full_point),
            Scheme("student_t", _NIW, {"sigma_floor": FULL_SIGMA_FLOOR}, _student_t,
                   _student_t_point, uses_residual=True),
            Scheme("niw_axial", ("points",) + _NIW,
                   {"readout": "total", "variant": "paper", **_AXIAL_OPTIONS}, _niw_axial,
                   _niw_axial_point),
            Scheme("student_t_axial", ("points",) + _NIW, dict(_AXIAL_OPTIONS),
                   _student_t_axial, _student_t_axial_point, uses_residual=True),
            Scheme("hetero", (("cov", "var"),), {}, _hetero),
            Scheme("sensor_adaptive", ("points",), dict(_SENSOR_OPTIONS), _sensor_adaptive,
                   _sensor_point, absolute=True, frame_scale=FrameScale.RESIDUAL),
            Scheme("niw_anchored", ("points",) + _NIW,
                   {"f": KINECT_FOCAL_PX, "sigma_px": KINECT_LATERAL_SIGMA_PX,
                    "frame_scale": True},
                   _niw_anchored, _niw_anchored_point, optional=("frame_var",),
                   absolute=True, frame_scale=FrameScale.PREDICTED),
            # The ablation without the predicted frame scale (per-point part, absolute
            # units and the tracker's motion prior only).
            Scheme("niw_anchored_unscaled", ("points",) + _NIW,
                   {"f": KINECT_FOCAL_PX, "sigma_px": KINECT_LATERAL_SIGMA_PX,
                    "frame_scale": False},
                   _niw_anchored, _niw_anchored_point, absolute=True),
        )
    }
)


#: The scheme a prediction is tracked with when the user names none, by the fields it
#: carries (first match wins), chosen on training data only, by a rule stated before the
#: runs: the lowest geometric mean over the training sequences of the ATE ratio to
#: ``sensor`` (each sequence weighs once). For the anchored Trust3R predictions (those with
#: a frame noise scale): ``niw_anchored_unscaled`` (the learned per-point scale in absolute
#: units with the motion prior), 0.935 over 8 training sequences (7-Scenes redkitchen
#: 0-299, 300-599; synthetic training seeds 1000-1005; head seeds 0-2), against ``sensor``
#: 1.000, ``niw_anchored`` 1.026, ``sensor_adaptive`` 1.078
#: (``benchmarks/protocol/train_select_more/RULE.md``). For plain points:
#: ``sensor_adaptive``, 0.930 against ``sensor`` on the ``sensor`` predictor's points of the
#: same 8 sequences (``benchmarks/protocol/train_select_more_sensor``). A first selection on
#: 3 of those sequences had picked ``sensor_adaptive`` for both
#: (``benchmarks/protocol/train_select_anchored``); the larger one replaced it after the
#: test runs had shown its ATE gain did not hold (``benchmarks/RESULTS.md``, "Five more
#: synthetic test sequences"; no test run entered either selection). On the test sequences
#: neither default has a lower ATE than ``sensor``; both have a lower per-frame RPE.
#: ``niw_axial`` for other NIW predictions (the earlier heads) was chosen the same way
#: against ``conf`` (``benchmarks/protocol/train_select/compare.md``).
DEFAULT_SCHEMES: tuple[tuple[tuple[str, ...], str], ...] = (
    (("points",) + _NIW + ("frame_var",), "niw_anchored_unscaled"),
    (("points",) + _NIW, "niw_axial"),
    (("cov",), "hetero"),
    (("var",), "hetero"),
    (("conf",), "conf"),
    ((), "sensor_adaptive"),
)


def present_fields(prediction) -> frozenset[str]:
    """The ``POINT_FIELDS`` (and ``frame_var``) that ``prediction`` (an object such as
    ``Prediction``, or a mapping) provides, i.e. has and are not None."""
    def value(name):
        return (prediction.get(name) if isinstance(prediction, Mapping)
                else getattr(prediction, name, None))

    return frozenset(k for k in (*POINT_FIELDS, "frame_var") if value(k) is not None)


def scheme_fields(name: str) -> tuple:
    """Per-point prediction fields the weighting scheme ``name`` needs (an entry that is a
    tuple means "one of these"); an unknown name raises ``UnknownNameError``."""
    if name not in SCHEMES:
        raise UnknownNameError("weighting scheme", name, SCHEMES)
    return tuple(SCHEMES[name].fields)


def supported_schemes(prediction) -> list[str]:
    """Names of the schemes whose required fields ``prediction`` provides, in
    ``SCHEMES`` order."""
    present = present_fields(prediction)

    def provided(entry) -> bool:
        return any(a in present for a in (entry if isinstance(entry, tuple) else (entry,)))

    return [name for name in SCHEMES if all(map(provided, scheme_fields(name)))]


def default_scheme(prediction) -> str:
    """The default weighting scheme of ``prediction`` (see ``present_fields``); see
    ``DEFAULT_SCHEMES``."""
    present = present_fields(prediction)
    for fields, scheme in DEFAULT_SCHEMES:
        if present.issuperset(fields):
            return scheme
    raise AssertionError("unreachable: the last rule needs no field")


#: The standard comparison after the prediction's default scheme (``default_scheme``): the
#: Kinect noise model with and without its frame scale, the anchored Trust3R head's learned
#: scale with its predicted frame scale, the confidence and uniform baselines, and one
#: isotropic NIW readout (the paper's epistemic trace). ``run_tum.py`` runs this set unless
#: ``--schemes`` says otherwise; a sweep spec says ``schemes: standard``.
STANDARD_SCHEMES: tuple[str, ...] = ("sensor", "sensor_adaptive", "niw_anchored", "conf",
                                     "uniform", "niw_epi")


def standard_schemes(prediction) -> list[str]:
    """The standard comparison set for ``prediction``: ``default_scheme(prediction)``, then
    the ``STANDARD_SCHEMES`` that it supports (``supported_schemes``), in that order, each
    once."""
    supported = supported_schemes(prediction)
    names = [default_scheme(prediction), *(s for s in STANDARD_SCHEMES if s in supported)]
    return list(dict.fromkeys(names))


#: Named scheme sets (``scheme_set``): every supported scheme, or the standard comparison.
SCHEME_SETS: Mapping[str, Callable[[object], list[str]]] = MappingProxyType(
    {"all": supported_schemes, "standard": standard_schemes})


def scheme_set(name: str, prediction) -> list[str]:
    """The schemes of the set ``name`` (``"all"`` or ``"standard"``, ``SCHEME_SETS``) for
    ``prediction``; an unknown name raises ``UnknownNameError``."""
    if name not in SCHEME_SETS:
        raise UnknownNameError("scheme set", name, SCHEME_SETS)
    return SCHEME_SETS[name](prediction)


# --------------------------------------------------------------------------- validity


def _to_rows(name: str, value: np.ndarray) -> np.ndarray:
    """A checked (N, ...) field as float64 (``valid``: bool) in the internal layout: points
    (3, N), L (9, N), cov (9, N), scalars (N,). One cast-and-transpose pass (~10x faster
    for float32 fields than casting and transposing in turn)."""
    if name == "points":
        return np.ascontiguousarray(np.asarray(value).T, dtype=np.float64)
    if name in ("L", "cov"):
        value = np.asarray(value)
        return np.ascontiguousarray(value.reshape(value.shape[0], 9).T, dtype=np.float64)
    return _as_dtype(name, value)


def _rows_ok(name: str, v: np.ndarray) -> np.ndarray:
    """(N,) bool per-point domain check of one field in the row layout (``_to_rows``)."""
    with np.errstate(invalid="ignore", over="ignore"):
        if name == "valid":
            return v
        if name in niw.NIW_FIELDS:  # kappa, nu (N,) and L rows (9, N): the NIW rules
            ok = np.ones(v.shape[-1], dtype=bool)
            for violation in niw.violations(name, v):
                ok &= ~violation.bad
            return ok
        if name in ("conf", "var", "frame_var"):
            return np.isfinite(v) & (v > 0)
        if name == "points":
            return np.isfinite(v[0] + v[1] + v[2])
        if name == "cov":
            tol = 1e-9 * (np.abs(v[0]) + np.abs(v[4]) + np.abs(v[8]))
            sym = (
                (np.abs(v[1] - v[3]) <= tol)
                & (np.abs(v[2] - v[6]) <= tol)
                & (np.abs(v[5] - v[7]) <= tol)
            )
            return sym & _pd_rows(v[niw._FLAT_OF_PACKED])
    raise UnknownNameError("per-point field", name, FIELD_SHAPES)


def _real_array(value, where: str, *, integral: bool = False) -> np.ndarray:
    """``value`` as an array of real numbers (bool or int for ``integral``), dtype kept.

    Complex values would lose their imaginary part with only a numpy ``ComplexWarning``,
    strings be parsed as numbers, objects fail deep in the math: all are refused here.
    """
    try:
        array = np.asarray(value)
    except (TypeError, ValueError) as exc:  # ragged nested lists
        raise UncertaintyError(f"{where}: expected an array of real numbers ({exc})") from None
    kinds = "biu" if integral else "biuf"
    if array.dtype.kind not in kinds:
        raise UncertaintyError(f"{where}: expected {'bool or integer' if integral else 'real'} "
                               f"values, got dtype {array.dtype}")
    return array


#: Bytes of ``compute``'s result per pair: info (3, 3) float64, weight, valid.
_RESULT_BYTES_PER_PAIR = 9 * 8 + 8 + 1


def _check_result_memory(scheme: str, n: int) -> None:
    """Refuse ``n`` pairs whose result alone exceeds the machine's memory (broadcast
    inputs can declare 10^9 pairs in a few bytes), before allocating."""
    try:
        total = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, ValueError, OSError):  # not POSIX: left to the allocation
        return
    need = n * _RESULT_BYTES_PER_PAIR
    if total > 0 and need > total:
        raise UncertaintyError(f"scheme {scheme!r}: {n} pairs need {need / 2**30:.1f} GiB for "
                               f"the result, more than this machine's memory "
                               f"({total / 2**30:.1f} GiB); pass fewer pairs per call")


def _gather(pred: Mapping, which: str, names) -> tuple[dict[str, np.ndarray], int | None]:
    """Shape-checked arrays of the named fields (dtype untouched); returns (fields, N)."""
    out: dict[str, np.ndarray] = {}
    n = None
    for name in names:
        if name not in FIELD_SHAPES:
            raise UnknownNameError("per-point field", name, FIELD_SHAPES)
        value = _real_array(pred[name], f"{which}[{name!r}]", integral=name == "valid")
        tail = FIELD_SHAPES[name]
        if value.ndim != 1 + len(tail) or value.shape[1:] != tail:
            expected = "(N, " + ", ".join(map(str, tail)) + ")" if tail else "(N,)"
            raise UncertaintyError(
                f"{which}[{name!r}]: expected shape {expected}, got {value.shape}"
            )
        if n is None:
            n = value.shape[0]
        elif value.shape[0] != n:
            raise UncertaintyError(
                f"{which}[{name!r}]: has {value.shape[0]} points, other fields have {n}"
            )
        out[name] = value
    return out, n


def validity_mask(pred: Mapping, fields=None) -> np.ndarray:
    """(N,) bool: the ``valid`` flag (if present) and per-point domain checks of ``fields``.

    Checks: every field finite; conf, var > 0; kappa, nu and L by the NIW rules of
    ``uncertainty.niw.RULES`` (kappa > 0, nu > 4, L lower triangular with a positive
    diagonal); cov symmetric (to 1e-9 relative) positive definite. ``fields``
    defaults to every known field present in ``pred``.
    """
    names = [k for k in FIELD_SHAPES if k in pred] if fields is None else list(fields)
    if "valid" in pred and "valid" not in names:
        names.append("valid")
    if not names:
        raise UncertaintyError("validity_mask: no per-point field to check")
    values, n = _gather(pred, "pred", names)
    ok = np.ones(n, dtype=bool)
    for name, value in values.items():
        ok &= _rows_ok(name, _to_rows(name, _as_dtype(name, value)))
    return ok


def _as_dtype(name: str, value: np.ndarray) -> np.ndarray:
    return np.asarray(value, dtype=bool if name == "valid" else np.float64)


# --------------------------------------------------------------------------- compute


@dataclass(frozen=True, eq=False)
class WeightResult:
    """Weights of N correspondences under one scheme.

    Attributes:
        info: (N, 3, 3) float64 information of r = R_i_j p + t - q, m^-2, frame i.
        weight: (N,) float64 ``trace(info) / 3`` (m^-2; dimensionless after ``normalise``).
        valid: (N,) bool, False where inputs were invalid (then info = 0 and weight = 0).
        scheme: the scheme's name.
    """

    info: np.ndarray
    weight: np.ndarray
    valid: np.ndarray
    scheme: str = ""

    @cached_property
    def sqrt_info(self) -> np.ndarray:
        """(N, 3, 3) upper-triangular U with U^T U = info (``sqrt_information``), 1/m."""
        return sqrt_information(self.info)

    def __len__(self) -> int:
        return int(self.weight.shape[0])


#: Numeric scheme options that must be > 0 and >= 0 (every numeric option must be finite).
_POSITIVE_OPTIONS = frozenset({"sigma0", "f", "sigma_px"})
_NON_NEGATIVE_OPTIONS = frozenset({"sigma_floor", "axial_floor", "axial_coeff", "conf_min"})


def _check_options(scheme: str, defaults: Mapping[str, object], options: Mapping) -> None:
    """Type and range of the caller's ``options`` of ``scheme`` (names already known).

    String options (``readout``, ``variant``) are left to the scheme, which lists the
    valid names; boolean ones must be booleans; numeric ones finite real numbers, with
    ``_POSITIVE_OPTIONS`` > 0 and ``_NON_NEGATIVE_OPTIONS`` >= 0.
    """
    for name, value in options.items():
        default = defaults[name]
        where = f"scheme {scheme!r}: option {name!r}"
        if isinstance(default, str):
            continue
        if isinstance(default, bool):
            if not isinstance(value, (bool, np.bool_)):
                raise UncertaintyError(f"{where} must be True or False, got {value!r}")
            continue
        number = None
        if not isinstance(value, (str, bytes, bool, np.bool_)) and np.ndim(value) == 0:
            try:
                number = float(value)
            except (TypeError, ValueError):
                number = None
        if number is None:
            raise UncertaintyError(f"{where} must be a real number, got {value!r}")
        if not np.isfinite(number):
            raise UncertaintyError(f"{where} must be finite, got {number!r}")
        if name in _POSITIVE_OPTIONS and not number > 0:
            raise UncertaintyError(f"{where} = {number!r} (must be > 0)")
        if name in _NON_NEGATIVE_OPTIONS and not number >= 0:
            raise UncertaintyError(f"{where} = {number!r} (must be >= 0)")


def _resolve_scheme(scheme: str, options: Mapping) -> tuple[Scheme, dict]:
    """The registered scheme and its full options (defaults + ``options``, checked)."""
    if not isinstance(scheme, str):
        raise UncertaintyError(f"scheme: expected a scheme name (str), got "
                               f"{type(scheme).__name__}; valid: {', '.join(sorted(SCHEMES))}")
    if scheme not in SCHEMES:
        raise UnknownNameError("weighting scheme", scheme, SCHEMES)
    sch = SCHEMES[scheme]
    unknown = set(options) - set(sch.options)
    if unknown:
        raise UncertaintyError(
            f"scheme {scheme!r}: unknown option(s) {sorted(unknown)}; valid: {sorted(sch.options)}"
        )
    try:
        _check_options(scheme, sch.options, options)
    except OverflowError:  # float() of an integer beyond 1e308
        raise UncertaintyError(f"scheme {scheme!r}: an option is an integer too large for "
                               "a float") from None
    return sch, {**sch.options, **options}


def _check_mapping(which: str, pred) -> None:
    if not isinstance(pred, Mapping):
        raise UncertaintyError(
            f"{which}: expected a mapping of per-point fields (e.g. "
            f"Prediction.sample(v, u)), got {type(pred).__name__}"
        )


def _rotation(R_i_j) -> np.ndarray:
    try:
        R = np.asarray(R_i_j)
        if R.dtype.kind not in "biuf":  # complex would drop its imaginary part
            raise TypeError
        R = np.asarray(R, dtype=np.float64)
    except (TypeError, ValueError):
        got = (f"dtype {R.dtype}" if isinstance(R_i_j, np.ndarray)
               else type(R_i_j).__name__)
        raise UncertaintyError(f"R_i_j: expected a finite (3, 3) rotation, got {got}") from None
    return _check_rotation(R)


def compute(
    scheme: str,
    R_i_j: np.ndarray,
    pred_p: Mapping[str, np.ndarray],
    pred_q: Mapping[str, np.ndarray],
    residual: np.ndarray | None = None,
    *,
    normalise: str | None = None,
    **options,
) -> WeightResult:
    """Information matrices of N matched pairs under the named scheme.

    ``prepare`` + ``compute_prepared`` in one call (the same numbers): use those two when the
    same points meet several rotations (the iterations of an alignment).

    Args:
        scheme: a key of ``SCHEMES`` (unknown names raise ``UnknownNameError`` listing them).
        R_i_j: (3, 3) current rotation, frame j -> frame i.
        pred_p: fields of the frame-j points (module docstring), each (N, ...).
        pred_q: fields of the frame-i points, same N.
        residual: (N, 3) r = R_i_j p + t - q, metres, frame i; only ``student_t`` reads it.
        normalise: None, or a ``NORMALISE_MODES`` entry: divide info and weight by the
            mean / max / median weight of the valid pairs (relative weighting kept).
        **options: the scheme's options (``SCHEMES[scheme].options`` lists them with their
            defaults); an unknown option raises, so does a numeric one that is not finite or
            out of range (sigma0, f, sigma_px > 0; sigma_floor, axial_floor, axial_coeff,
            conf_min >= 0).

    Returns:
        ``WeightResult``; invalid pairs have zero info and weight and ``valid`` False.
    """
    sch, opts = _resolve_scheme(scheme, options)
    if normalise is not None and (not isinstance(normalise, str)
                                  or normalise not in NORMALISE_MODES):
        raise UnknownNameError("normalisation mode", normalise, NORMALISE_MODES)
    for which, pred in (("pred_p", pred_p), ("pred_q", pred_q)):
        _check_mapping(which, pred)
    R = _rotation(R_i_j)

    needed = list(sch.resolve_fields(pred_p, pred_q))
    needed += [k for k in _optional_fields(sch, opts)
               if k in pred_p and k in pred_q and k not in needed]
    gathered, ns = [], []
    for which, pred in (("pred_p", pred_p), ("pred_q", pred_q)):
        names = needed + [k for k in ("points", "valid") if k in pred and k not in needed]
        fields, n = _gather(pred, which, names)
        gathered.append(fields)
        ns.append(n)
    if ns[0] is None or ns[1] is None:
        raise UncertaintyError(
            f"scheme {scheme!r}: cannot tell the number of pairs, pred_p / pred_q carry no "
            f"per-point field (e.g. 'points')"
        )
    if ns[0] != ns[1]:
        raise UncertaintyError(f"pred_p has {ns[0]} points but pred_q has {ns[1]}")
    n = ns[0]
    residual = _check_residual(residual, n)
    use_residual = residual is not None and sch.uses_residual

    _check_result_memory(scheme, n)
    try:
        info = np.empty((n, 3, 3))
        weight = np.empty(n)
        ok = np.empty(n, dtype=bool)
    except MemoryError:
        raise UncertaintyError(f"scheme {scheme!r}: {n} pairs: not enough memory for the "
                               f"result ({n * _RESULT_BYTES_PER_PAIR / 2**30:.1f} GiB)") from None
    # Chunks keep every intermediate array cache-resident (about 2x faster for N ~ 3e5).
    for start in range(0, n, _CHUNK):
        sl = slice(start, min(start + _CHUNK, n))
        (dp, ok_p, _), (dq, ok_q, _) = (
            _prepare_chunk(sch, opts, {k: v[sl] for k, v in fields.items()}, list(fields), ())
            for fields in gathered
        )
        r_rows = _residual_rows(residual[sl]) if use_residual else None
        with np.errstate(all="ignore"):
            _, info_rows, ok[sl] = _pair_chunk(sch, R, dp, dq, r_rows, opts, ok_p & ok_q)
        weight[sl] = (info_rows[0] + info_rows[1] + info_rows[2]) * (1.0 / 3.0)
        info[sl] = _rows_to_sym(info_rows)
    if normalise is not None:
        ref = _reference_weight(weight, normalise, ok)
        info /= ref
        weight /= ref
    n_bad = int(n - np.count_nonzero(ok))
    if n_bad:
        logger.debug("scheme %s: %d of %d pairs invalid (zero weight)", scheme, n_bad, n)
    return WeightResult(info=info, weight=weight, valid=ok, scheme=scheme)


def _check_residual(residual, n: int) -> np.ndarray | None:
    if residual is None:
        return None
    residual = _real_array(residual, "residual")
    if residual.shape != (n, 3):
        raise UncertaintyError(f"residual: expected shape ({n}, 3), got {residual.shape}")
    return residual


def _residual_rows(residual: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(residual, dtype=np.float64).T)


def _prepare_chunk(sch: Scheme, opts: Mapping, fields: Mapping, base, extra):
    """One chunk of one side: validity, sanitising, the scheme's ``point``.

    ``fields``: raw (c, ...) arrays by name; ``base``: the names whose checks every pair
    needs (``valid`` included), ``extra``: fields checked on their own (``field_ok``: the
    optional / alternative fields of ``prepare``). Returns (rows, ok (c,), field_ok): the
    ``point`` rows and the sanitised optional / alternative fields (``_passed_fields``).
    """
    rows = {name: _to_rows(name, value) for name, value in fields.items()}
    c = next(iter(rows.values())).shape[-1]
    ok = np.ones(c, dtype=bool)
    for name in base:
        ok &= _rows_ok(name, rows[name])
    field_ok = {name: _rows_ok(name, rows[name]) for name in extra}
    rows.pop("valid", None)
    if "cov" in rows:
        rows["cov"] = rows["cov"][niw._FLAT_OF_PACKED]
    for name, value in rows.items():
        use = field_ok[name] & ok if name in field_ok else ok
        if not np.all(use):
            safe = _SAFE_ROWS[name]
            rows[name] = np.where(use, value, safe[:, None] if np.ndim(safe) else safe)
    passed = _passed_fields(sch, opts)
    out = {name: value for name, value in rows.items() if name in passed}
    if sch.point is not None:
        with np.errstate(all="ignore"):
            out.update(sch.point({k: v for k, v in rows.items() if k not in passed}, **opts))
    return out, ok, field_ok


def _pair_chunk(sch: Scheme, R, dp, dq, r_rows, opts, ok):
    """The scheme's pose-dependent part on prepared rows: (cov, info, ok) with the
    information always filled in (inverted here when the scheme leaves it to the caller);
    info is zero where not ok. Call inside ``np.errstate(all="ignore")``."""
    n = ok.shape[0]
    cov, info, scheme_ok = sch.pair(n, R, dp, dq, r_rows, **opts)
    if info is None:
        info, inv_ok = _inv_rows(cov)
        scheme_ok = scheme_ok & inv_ok
    ok = ok & scheme_ok & np.isfinite(info[0] + info[1] + info[2] + info[3] + info[4] + info[5])
    if not np.all(ok):
        info = np.where(ok, info, 0.0)
    return cov, info, ok


# --------------------------------------------------------------------------- prepared points


@dataclass(frozen=True, eq=False)
class PreparedPoints:
    """One prediction's pose-independent per-point quantities under one scheme (``prepare``).

    What a scheme computes from one point alone (its covariance, a readout) does not change
    with the pose; prepare it once per frame, gather rows with ``take`` and combine two sides
    at each rotation with ``compute_prepared``.

    Attributes:
        scheme: the scheme's name.  options: its full options (defaults included).
        ok: (N,) bool, the point's base fields are valid (``valid`` flag, finite, in domain).
        rows: name -> float64 (or bool) rows with trailing axis N: the scheme's ``point``
            quantities (e.g. a packed covariance (6, N)) and its optional / alternative
            fields (sanitised where not valid).
        field_ok: name -> (N,) bool validity of each optional / alternative field.
    """

    scheme: str
    options: Mapping[str, object]
    ok: np.ndarray
    rows: Mapping[str, np.ndarray]
    field_ok: Mapping[str, np.ndarray]

    def __len__(self) -> int:
        return int(self.ok.shape[0])

    def take(self, idx: np.ndarray) -> PreparedPoints:
        """The points ``idx`` ((K,) int indices) as a new ``PreparedPoints`` of K points."""
        return PreparedPoints(
            scheme=self.scheme, options=self.options, ok=self.ok[idx],
            rows={k: np.take(v, idx, axis=-1) for k, v in self.rows.items()},
            field_ok={k: v[idx] for k, v in self.field_ok.items()})


def prepare(scheme: str, pred: Mapping[str, np.ndarray], **options) -> PreparedPoints:
    """The pose-independent part of ``scheme`` for one side's points, checked once.

    Args:
        scheme: a key of ``SCHEMES``; options: its options (as ``compute``).
        pred: fields of the points (module docstring), each (N, ...): the scheme's fields
            (every alternative present, e.g. ``cov`` and ``var`` for ``hetero``), its
            optional ones, ``points`` and ``valid`` when present; others are ignored.

    Returns:
        ``PreparedPoints``. Shapes, the scheme, its options and its required fields are
        checked here (``UncertaintyError``, as ``compute``); per-point domain violations
        make the point invalid.

    Example::

        >>> pts = np.array([[0.1, 0.0, 1.0], [0.0, 0.2, 2.0]])
        >>> p = prepare("sensor", {"points": pts})
        >>> res = compute_prepared("sensor", np.eye(3), p, p)
        >>> np.allclose(res.info, compute("sensor", np.eye(3), {"points": pts},
        ...                               {"points": pts}).info)
        True
    """
    sch, opts = _resolve_scheme(scheme, options)
    _check_mapping("pred", pred)
    base, extra = [], []
    for entry in sch.fields:
        if isinstance(entry, tuple):
            present = [a for a in entry if a in pred]
            if not present:
                raise _missing_field(sch.name, entry, "pred", pred)
            extra += present
        elif entry not in pred:
            raise _missing_field(sch.name, (entry,), "pred", pred)
        else:
            base.append(entry)
    extra += [k for k in _optional_fields(sch, opts) if k in pred and k not in extra + base]
    base += [k for k in ("points", "valid") if k in pred and k not in base + extra]
    fields, n = _gather(pred, "pred", base + extra)
    if n is None:
        raise UncertaintyError(f"scheme {scheme!r}: cannot tell the number of points, pred "
                               "carries no per-point field (e.g. 'points')")
    parts = [_prepare_chunk(sch, opts, {k: v[start:start + _CHUNK] for k, v in fields.items()},
                            base, extra)
             for start in range(0, max(n, 1), _CHUNK)]
    if len(parts) == 1:
        rows, ok, field_ok = parts[0]
    else:
        rows = {k: np.concatenate([p[0][k] for p in parts], axis=-1) for k in parts[0][0]}
        ok = np.concatenate([p[1] for p in parts])
        field_ok = {k: np.concatenate([p[2][k] for p in parts]) for k in parts[0][2]}
    return PreparedPoints(scheme=scheme, options=opts, ok=ok, rows=rows, field_ok=field_ok)


@dataclass(frozen=True, eq=False)
class PairWeights:
    """The pose-dependent part of a scheme on N prepared pairs (``compute_prepared``).

    Attributes:
        cov: (6, N) float64 packed rows (``SYM3_ORDER``) of the pair covariance C of
            r = R_i_j p + t - q, m^2, frame i, whose inverse is the scheme's information:
            the fused ``R C_p R^T + C_q`` for the covariance schemes (info = C^-1 exactly),
            ``info^-1`` (to rounding) for the isotropic and IRLS ones; zeros where not valid.
            Adding a covariance to C and inverting once replaces inverting the information
            back (``slam.frontend``'s association covariance).
        valid: (N,) bool, inputs valid and C positive definite with the determinant guard
            of ``inv_sym3``.
        scheme: the scheme's name.
        direct_info: (6, N) information rows the scheme computed itself, or None (C^-1).

    ``info_rows`` / ``info`` / ``weight`` are the information as ``compute`` returns it
    (zero where not valid), computed on first access.
    """

    cov: np.ndarray
    valid: np.ndarray
    scheme: str = ""
    direct_info: np.ndarray | None = field(default=None, repr=False)

    @cached_property
    def info_rows(self) -> np.ndarray:
        """(6, N) float64 packed information, m^-2; zero where not valid."""
        if self.direct_info is None:
            info, ok = _inv_rows(self.cov)
            ok &= self.valid
        else:
            info, ok = self.direct_info, self.valid.copy()
        with np.errstate(invalid="ignore", over="ignore"):
            ok &= np.isfinite(info[0] + info[1] + info[2] + info[3] + info[4] + info[5])
        return np.where(ok, info, 0.0)

    @cached_property
    def info(self) -> np.ndarray:
        """(N, 3, 3) float64 information, m^-2 (``WeightResult.info``)."""
        return _rows_to_sym(self.info_rows)

    @cached_property
    def weight(self) -> np.ndarray:
        """(N,) float64 ``trace(info) / 3``, m^-2."""
        s = self.info_rows
        return (s[0] + s[1] + s[2]) * (1.0 / 3.0)

    def __len__(self) -> int:
        return int(self.valid.shape[0])


def compute_prepared(
    scheme: str,
    R_i_j: np.ndarray,
    prepared_p: PreparedPoints,
    prepared_q: PreparedPoints,
    residual: np.ndarray | None = None,
    *,
    check: bool = True,
) -> PairWeights:
    """The pose-dependent part of ``scheme`` on pairs of prepared points (``prepare``).

    Pair k is ``prepared_p`` point k with ``prepared_q`` point k (``take`` the matched rows
    first). Only what depends on the rotation (``R C_p R^T + C_q``) or the residual (IRLS)
    is computed; the information of valid pairs equals ``compute``'s for the same fields.

    Args:
        scheme: the scheme both sides were prepared with.
        R_i_j: (3, 3) current rotation, frame j -> frame i.
        prepared_p, prepared_q: the frame-j and frame-i points, prepared with the same
            scheme and options, same length N.
        residual: (N, 3) r = R_i_j p + t - q, metres, frame i (read by ``uses_residual``
            schemes only).
        check: validate the scheme, the two sides' compatibility, the rotation and the
            residual's shape; False skips these checks for a caller that guarantees them
            (a tracker's Gauss-Newton iterations: orthonormalised rotations, points
            prepared by itself), the per-point checks were done by ``prepare``.

    Returns:
        ``PairWeights`` (pair covariance rows, validity; the information on demand).
    """
    if check:
        if scheme not in SCHEMES:
            raise UnknownNameError("weighting scheme", scheme, SCHEMES)
        for which, prep in (("prepared_p", prepared_p), ("prepared_q", prepared_q)):
            if not isinstance(prep, PreparedPoints):
                raise UncertaintyError(f"{which}: expected PreparedPoints (weights.prepare), "
                                       f"got {type(prep).__name__}")
            if prep.scheme != scheme:
                raise UncertaintyError(f"{which}: prepared for scheme {prep.scheme!r}, "
                                       f"not {scheme!r}")
        if prepared_p.options != prepared_q.options:
            raise UncertaintyError(f"prepared_p and prepared_q were prepared with different "
                                   f"options: {dict(prepared_p.options)} vs "
                                   f"{dict(prepared_q.options)}")
        if len(prepared_p) != len(prepared_q):
            raise UncertaintyError(f"prepared_p has {len(prepared_p)} points but prepared_q "
                                   f"has {len(prepared_q)}")
        R = _rotation(R_i_j)
        residual = _check_residual(residual, len(prepared_p))
    else:
        R = R_i_j
    sch, opts = SCHEMES[scheme], prepared_p.options
    ok = prepared_p.ok & prepared_q.ok
    dp, dq = dict(prepared_p.rows), dict(prepared_q.rows)
    # Alternatives and optional fields: used when both sides carry them (as ``compute``).
    chosen = set()
    for entry in sch.fields:
        if isinstance(entry, tuple):
            pick = next((a for a in entry if a in dp and a in dq), None)
            if pick is None:
                raise UncertaintyError(
                    f"scheme {scheme!r}: prepared_p and prepared_q must carry the same one of "
                    f"{list(entry)}; prepared_p has {sorted(dp)}, prepared_q {sorted(dq)}")
            chosen.add(pick)
    chosen.update(k for k in _optional_fields(sch, opts) if k in dp and k in dq)
    for side, prep in ((dp, prepared_p), (dq, prepared_q)):
        for name in prep.field_ok:
            if name not in chosen:
                del side[name]
    for name in chosen:
        ok = ok & prepared_p.field_ok[name] & prepared_q.field_ok[name]
    r_rows = (_residual_rows(residual) if residual is not None and sch.uses_residual
              else None)
    n = ok.shape[0]
    if n <= _CHUNK:
        return _pair_weights(sch, R, dp, dq, r_rows, opts, ok)
    # The chunks of ``compute`` (the same numbers; cache-resident intermediates).
    parts = [_pair_weights(sch, R, {k: v[..., sl] for k, v in dp.items()},
                           {k: v[..., sl] for k, v in dq.items()},
                           None if r_rows is None else r_rows[:, sl], opts, ok[sl])
             for sl in (slice(a, min(a + _CHUNK, n)) for a in range(0, n, _CHUNK))]
    direct = [p.direct_info for p in parts]
    return PairWeights(cov=np.concatenate([p.cov for p in parts], axis=1),
                       valid=np.concatenate([p.valid for p in parts]), scheme=scheme,
                       direct_info=None if direct[0] is None else np.concatenate(direct, 1))


def _pair_weights(sch: Scheme, R, dp, dq, r_rows, opts, ok) -> PairWeights:
    with np.errstate(all="ignore"):
        cov, info, scheme_ok = sch.pair(ok.shape[0], R, dp, dq, r_rows, **opts)
        ok = ok & scheme_ok & _invertible_rows(cov)
    if not np.all(ok):
        cov = np.where(ok, cov, 0.0)
    return PairWeights(cov=cov, valid=ok, scheme=sch.name, direct_info=info)
