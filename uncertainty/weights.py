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
``uniform``, ``conf``, ``sensor``, ``niw_alea``, ``niw_epi``, ``niw_total``, ``niw_full``,
``student_t``, ``hetero``.

Symmetric matrices are handled internally *packed* as their 6 unique entries in
``uncertainty.niw.SYM3_ORDER`` = (00, 11, 22, 01, 02, 12), so that every per-point operation
is an element-wise array expression (no batched 3x3 matmul, no ``np.linalg.inv`` loop).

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
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from types import MappingProxyType

import numpy as np

from uncertainty import niw
from uncertainty.errors import UncertaintyError, UnknownNameError

logger = logging.getLogger(__name__)

#: Trailing shape of every per-point field a scheme may read.
FIELD_SHAPES: dict[str, tuple[int, ...]] = {
    "points": (3,),
    "valid": (),
    "conf": (),
    "kappa": (),
    "nu": (),
    "L": (3, 3),
    "cov": (3, 3),
    "var": (),
}
#: Modes of ``normalise_weights``.
NORMALISE_MODES: tuple[str, ...] = ("mean", "max", "median")
#: Default relative determinant guard of ``inv_sym3``: det > rel_tol (trace / 3)^3.
INV_REL_TOL = 1e-12

_EYE6 = np.array([1.0, 1.0, 1.0, 0.0, 0.0, 0.0])
#: A harmless stand-in value per field, written where a point is invalid so that the
#: vectorised math raises no warnings; those rows are zeroed at the end.
_SAFE = {
    "points": np.array([0.0, 0.0, 1.0]),
    "conf": 1.0,
    "kappa": 1.0,
    "nu": 5.0,
    "L": np.eye(3),
    "cov": np.eye(3),
    "var": 1.0,
}


# --------------------------------------------------------------------------- packed 3x3 algebra


def _rotation_matrix_packed(R: np.ndarray) -> np.ndarray:
    """(6, 6) M with pack(R S R^T) = M @ pack(S) for symmetric S."""
    M = np.empty((6, 6))
    for k, (a, b) in enumerate(niw.SYM3_ORDER):
        for m, (i, j) in enumerate(niw.SYM3_ORDER):
            M[k, m] = R[a, i] * R[b, j] + (R[a, j] * R[b, i] if i != j else 0.0)
    return M


def _rotate_packed(R: np.ndarray, s: np.ndarray) -> np.ndarray:
    """pack(R S R^T) for packed (N, 6) s: one (N, 6) x (6, 6) product."""
    return s @ _rotation_matrix_packed(R).T


def _inv_packed(s: np.ndarray, rel_tol: float = INV_REL_TOL) -> tuple[np.ndarray, np.ndarray]:
    """Adjugate inverse of packed SPD matrices; (inverse (N, 6), ok (N,) bool), zeros where not ok.

    ok requires finiteness and positive definiteness by Sylvester's criterion, with the
    determinant guard det > rel_tol (trace / 3)^3 against near-singular matrices.
    """
    a, b, c, d, e, f = (s[..., k] for k in range(6))
    cof = np.stack(
        [b * c - f * f, a * c - e * e, a * b - d * d, e * f - d * c, d * f - b * e, d * e - a * f],
        axis=-1,
    )
    det = a * cof[..., 0] + d * cof[..., 3] + e * cof[..., 4]
    scale = (a + b + c) / 3.0
    with np.errstate(invalid="ignore", over="ignore"):
        ok = np.all(np.isfinite(s), axis=-1) & (a > 0) & (cof[..., 2] > 0)
        ok &= det > rel_tol * scale**3
    safe_det = np.where(ok, det, 1.0)
    inv = np.where(ok[..., None], cof / safe_det[..., None], 0.0)
    return inv, ok


def _quad_packed(s: np.ndarray, r: np.ndarray) -> np.ndarray:
    """r^T S r for packed (N, 6) S and (N, 3) r."""
    x, y, z = r[..., 0], r[..., 1], r[..., 2]
    return (
        s[..., 0] * x * x
        + s[..., 1] * y * y
        + s[..., 2] * z * z
        + 2.0 * (s[..., 3] * x * y + s[..., 4] * x * z + s[..., 5] * y * z)
    )


def _pd_packed(s: np.ndarray) -> np.ndarray:
    """(N,) bool: finite and positive definite (Sylvester's criterion)."""
    a, b, c, d, e, f = (s[..., k] for k in range(6))
    with np.errstate(invalid="ignore", over="ignore"):
        m2 = a * b - d * d
        det = a * (b * c - f * f) - d * (d * c - e * f) + e * (d * f - b * e)
        return np.all(np.isfinite(s), axis=-1) & (a > 0) & (m2 > 0) & (det > 0)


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
    if err > 1e-6 or np.linalg.det(R) < 0:
        raise UncertaintyError(
            f"R_i_j: must be a rotation (R^T R = I, det = +1); max |R^T R - I| = {err:.3g}, "
            f"det = {np.linalg.det(R):.6g}"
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
    s = _rotate_packed(R, niw.pack_sym3(cov_p)) + niw.pack_sym3(cov_q)
    return niw.unpack_sym3(s)


def inv_sym3(S: np.ndarray, *, rel_tol: float = INV_REL_TOL) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of symmetric positive definite 3x3 matrices by cofactors (adjugate / det).

    Args:
        S: (*, 3, 3) symmetric (the upper triangle is read).
        rel_tol: determinant guard, the matrix counts as singular unless
            det > rel_tol (trace / 3)^3.

    Returns:
        inv (*, 3, 3) float64 and ok (*,) bool; where ok is False (non-finite, not positive
        definite, or near-singular) inv is exactly zero.
    """
    S = _check_sym("inv_sym3", S)
    inv, ok = _inv_packed(niw.pack_sym3(S), rel_tol)
    return niw.unpack_sym3(inv), ok


def _chol_upper_packed(s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form 3x3 Cholesky of packed A = L L^T; returns U = L^T (N, 3, 3) and ok (N,)."""
    a00, a11, a22, a01, a02, a12 = (s[..., k] for k in range(6))
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        l00 = np.sqrt(a00)
        l10 = a01 / l00
        l20 = a02 / l00
        p11 = a11 - l10 * l10
        l11 = np.sqrt(p11)
        l21 = (a12 - l20 * l10) / l11
        p22 = a22 - l20 * l20 - l21 * l21
        l22 = np.sqrt(p22)
        U = np.zeros(s.shape[:-1] + (3, 3))
        U[..., 0, 0], U[..., 0, 1], U[..., 0, 2] = l00, l10, l20
        U[..., 1, 1], U[..., 1, 2] = l11, l21
        U[..., 2, 2] = l22
        ok = (a00 > 0) & (p11 > 0) & (p22 > 0) & np.all(np.isfinite(U), axis=(-2, -1))
    return U, ok


def sqrt_information(info: np.ndarray) -> np.ndarray:
    """Upper-triangular square-root information U, ``U^T U = info``, (*, 3, 3) float64, 1/m.

    Positive definite rows use a closed-form 3x3 Cholesky (U = chol(info)^T). Positive
    semi-definite rank-deficient rows (e.g. a zero-info row) fall back to an eigen
    decomposition followed by QR, which still gives an upper-triangular U with
    U^T U = info (a zero row gives U = 0). Non-finite rows give U = 0.
    Whitened residual: ``e = U @ r``, ``|e|^2 = r^T info r``.
    """
    info = _check_sym("sqrt_information", info)
    s = niw.pack_sym3(info)
    U, ok = _chol_upper_packed(s)
    bad = ~ok
    if np.any(bad):
        A = info[bad]
        finite = np.all(np.isfinite(A), axis=(-2, -1))
        Ub = np.zeros_like(A)
        if np.any(finite):
            A = 0.5 * (A[finite] + np.swapaxes(A[finite], -1, -2))
            lam, Q = np.linalg.eigh(A)
            M = np.sqrt(np.clip(lam, 0.0, None))[..., :, None] * np.swapaxes(Q, -1, -2)
            Rf = np.linalg.qr(M, mode="r")
            # QR's R may have negative diagonal entries; flipping the row sign keeps R^T R.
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
        (N,) float64 dimensionless copy; all-zero input stays zero.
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


# --------------------------------------------------------------------------- sensor model


def _sensor_cov_packed(
    points: np.ndarray,
    f: float,
    sigma_px: float,
    axial_coeff: float,
    axial_floor: float,
) -> tuple[np.ndarray, np.ndarray]:
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        ok = np.all(np.isfinite(points), axis=-1) & (z > 0)
        zs = np.where(ok, z, 1.0)
        n = np.sqrt(x * x + y * y + zs * zs)
        rx, ry, rz = np.where(ok, x / n, 0.0), np.where(ok, y / n, 0.0), np.where(ok, zs / n, 1.0)
    var_axial = (axial_coeff * zs * zs) ** 2 + axial_floor**2
    var_lat = (zs * sigma_px / f) ** 2
    k = var_axial - var_lat
    s = np.stack(
        [var_lat + k * rx * rx, var_lat + k * ry * ry, var_lat + k * rz * rz,
         k * rx * ry, k * rx * rz, k * ry * rz],
        axis=-1,
    )
    return s, ok


def sensor_covariance(
    points: np.ndarray,
    *,
    f: float = 525.0,
    sigma_px: float = 0.5,
    axial_coeff: float = 1.425e-3,
    axial_floor: float = 1e-3,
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

    Returns:
        (*, 3, 3) float64 in the same camera frame; NaN where the point is non-finite or
        z <= 0 (no valid measurement), so downstream validity checks reject it.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim < 1 or pts.shape[-1] != 3:
        raise UncertaintyError(f"sensor_covariance: points must be (*, 3), got {pts.shape}")
    s, ok = _sensor_cov_packed(pts, f, sigma_px, axial_coeff, axial_floor)
    s[~ok] = np.nan
    return niw.unpack_sym3(s)


# --------------------------------------------------------------------------- schemes


@dataclass(frozen=True)
class Scheme:
    """A named weighting scheme.

    Attributes:
        name: registry key.
        fields: per-point fields it reads from both predictions; an entry that is a tuple
            means "one of these", the first present in both predictions is used.
        options: option name -> default value (keyword arguments of ``compute``).
        fn: ``fn(n, R, fp, fq, residual, **options) -> (info (n, 6) packed, ok (n,) bool)``;
            fp / fq hold the sanitised float64 fields, and its docstring, which is also
            this object's ``__doc__``, documents the scheme.
        uses_residual: whether the residual enters (student_t).
    """

    name: str
    fields: tuple
    options: Mapping[str, object]
    fn: Callable = field(repr=False)
    uses_residual: bool = False

    def __post_init__(self):
        object.__setattr__(self, "__doc__", inspect.getdoc(self.fn))

    def resolve_fields(self, pred_p: Mapping, pred_q: Mapping) -> tuple[str, ...]:
        """Concrete field names for this pair of predictions; a missing one raises."""
        names = []
        for entry in self.fields:
            alternatives = entry if isinstance(entry, tuple) else (entry,)
            for which, pred in (("pred_p", pred_p), ("pred_q", pred_q)):
                if not any(a in pred for a in alternatives):
                    wanted = " or ".join(repr(a) for a in alternatives)
                    raise UncertaintyError(
                        f"scheme {self.name!r} needs field {wanted} in {which}; "
                        f"it has {sorted(pred)}"
                    )
            chosen = next((a for a in alternatives if a in pred_p and a in pred_q), None)
            if chosen is None:
                raise UncertaintyError(
                    f"scheme {self.name!r}: pred_p and pred_q must carry the same one of "
                    f"{list(alternatives)}; pred_p has {sorted(pred_p)}, pred_q {sorted(pred_q)}"
                )
            names.append(chosen)
        return tuple(names)


def _iso(w: np.ndarray) -> np.ndarray:
    return w[..., None] * _EYE6


def _uniform(n, R, fp, fq, residual, *, sigma0):
    """Every pair the same isotropic information ``I / sigma0^2`` (sigma0 in m, default 0.01).

    Fields: none. The unweighted baseline; equals ``conf`` with c_p = c_q = 1.
    """
    return _iso(np.full(n, 1.0 / sigma0**2)), np.ones(n, dtype=bool)


def _conf(n, R, fp, fq, residual, *, conf_min, sigma0):
    """MASt3R-SLAM-style confidence weighting (Murai et al., CVPR 2025, tracker).

    Fields: ``conf``. ``w = sqrt(c_p c_q)`` (the geometric mean, like MASt3R-SLAM's match
    quality ``Qk = sqrt(Q_f Q_k)``), ``w = 0`` (and valid False) where ``w < conf_min``
    (default 1.5, MASt3R-SLAM's ``Q_conf``), ``info = w I / sigma0^2`` with sigma0 the
    per-axis noise of a unit-confidence pair (m, default 0.01). Confidence has no variance
    semantics, so sigma0 only sets the absolute scale.
    """
    w = np.sqrt(fp["conf"] * fq["conf"])
    ok = (fp["conf"] > 0) & (fq["conf"] > 0) & (w >= conf_min)
    return _iso(np.where(ok, w, 0.0) / sigma0**2), ok


def _sensor(n, R, fp, fq, residual, *, f, sigma_px, axial_coeff, axial_floor, use_cov):
    """Depth-sensor noise model: full ``info = (R C_p R^T + C_q)^-1``.

    Fields: ``points``. C from ``sensor_covariance`` (axial 1.425e-3 z^2 along the ray with
    a floor ``axial_floor``, lateral ``z sigma_px / f``; options f = 525 px, sigma_px = 0.5,
    axial_coeff, axial_floor = 1e-3 m). With ``use_cov=True`` and a ``cov`` field in both
    predictions, those covariances are used instead of recomputing (e.g. a sensor predictor
    with other parameters). Default False: a ``cov`` field may come from another source
    (a Gaussian head) and would silently change the meaning of the scheme.
    """
    if use_cov and "cov" in fp and "cov" in fq:
        sp, sq = niw.pack_sym3(fp["cov"]), niw.pack_sym3(fq["cov"])
        ok = _pd_packed(sp) & _pd_packed(sq)
    else:
        sp, okp = _sensor_cov_packed(fp["points"], f, sigma_px, axial_coeff, axial_floor)
        sq, okq = _sensor_cov_packed(fq["points"], f, sigma_px, axial_coeff, axial_floor)
        ok = okp & okq
    info, inv_ok = _inv_packed(_rotate_packed(R, sp) + sq)
    return info, ok & inv_ok


def _niw_decompositions(fp, fq, variant):
    dp = niw.decompose(fp["kappa"], fp["nu"], fp["L"], variant, check=False)
    dq = niw.decompose(fq["kappa"], fq["nu"], fq["L"], variant, check=False)
    return dp, dq


def _make_niw_isotropic(readout: str) -> Callable:
    def scheme(n, R, fp, fq, residual, *, variant):
        dp, dq = _niw_decompositions(fp, fq, variant)
        tr = dp.readout(readout) + dq.readout(readout)
        ok = np.isfinite(tr) & (tr > 0)
        return _iso(np.where(ok, 3.0 / np.where(ok, tr, 1.0), 0.0)), ok

    scheme.__doc__ = f"""Isotropic Trust3R weight from the NIW {readout} covariance.

    Fields: ``kappa``, ``nu``, ``L``. With S_p, S_q the {readout} covariances of the two
    points (``uncertainty.niw.decompose``, option ``variant`` = "paper" (default) or
    "public_code"), ``w = 1 / (tr S_p + tr S_q)`` -- the trace of the fused pair covariance
    R S_p R^T + S_q, which is rotation invariant -- and ``info = 3 w I`` (weight = 3 w).
    The factor 3 makes it equal to ``niw_full``'s inverse when both covariances are
    isotropic, so the two are on the same scale. The paper ranks by the epistemic trace
    (TRUST3R.md section 2), i.e. ``niw_epi``.
    """
    return scheme


def _niw_full(n, R, fp, fq, residual, *, readout, variant):
    """Full Trust3R information ``W = (R S_p R^T + S_q)^-1`` from NIW covariances.

    Fields: ``kappa``, ``nu``, ``L``. S = the chosen decomposition covariance, option
    ``readout`` in "aleatoric", "epistemic", "total" (default "total" = the Student-t
    predictive covariance Cov[x], the covariance a Gaussian factor should use), option
    ``variant`` "paper" (default) or "public_code" (diagonal).
    """
    dp, dq = _niw_decompositions(fp, fq, variant)
    fused = _rotate_packed(R, dp.packed(readout)) + dq.packed(readout)
    return _inv_packed(fused)


def _student_t(n, R, fp, fq, residual):
    """Student-t IRLS weights from the NIW predictives (Lange et al., JASA 1989).

    Fields: ``kappa``, ``nu``, ``L``. Per point the predictive is t(nu_t, m, Sigma_t)
    (``uncertainty.niw.predictive``). The pair is approximated by one t with scale
    ``Sigma = R Sigma_t,p R^T + Sigma_t,q`` (a sum of t's is not a t; this is the usual
    moment-free approximation) and dof ``nu_t = min(nu_t,p, nu_t,q)`` (the heavier tail
    dominates). With ``delta = r^T Sigma^-1 r`` for the given residual, the EM / IRLS weight
    is ``w = (nu_t + 3) / (nu_t + delta)`` and ``info = w Sigma^-1``. ``residual=None``
    means delta = 0, i.e. the weight at the mode, ``(nu_t + 3) / nu_t``. Pairs with a
    non-finite residual are invalid.
    """
    sp = niw.psi_packed(fp["L"]) * ((fp["kappa"] + 1) / (fp["kappa"] * (fp["nu"] - 2)))[:, None]
    sq = niw.psi_packed(fq["L"]) * ((fq["kappa"] + 1) / (fq["kappa"] * (fq["nu"] - 2)))[:, None]
    inv, ok = _inv_packed(_rotate_packed(R, sp) + sq)
    nu_t = np.minimum(fp["nu"], fq["nu"]) - 2.0
    if residual is None:
        delta = np.zeros_like(nu_t)
    else:
        r_ok = np.all(np.isfinite(residual), axis=-1)
        ok = ok & r_ok
        delta = _quad_packed(inv, np.where(r_ok[:, None], residual, 0.0))
    w = (nu_t + 3.0) / (nu_t + delta)
    return inv * w[:, None], ok


def _hetero(n, R, fp, fq, residual):
    """Heteroscedastic Gaussian head: info = (R C_p R^T + C_q)^-1.

    Fields: ``cov`` (N, 3, 3) or, if not both predictions carry it, ``var`` (N,) isotropic
    (then C = var I and info = I / (var_p + var_q) exactly).
    """
    if "cov" in fp:
        sp, sq = niw.pack_sym3(fp["cov"]), niw.pack_sym3(fq["cov"])
        info, ok = _inv_packed(_rotate_packed(R, sp) + sq)
        return info, ok & _pd_packed(sp) & _pd_packed(sq)
    tot = fp["var"] + fq["var"]
    ok = (fp["var"] > 0) & (fq["var"] > 0)
    return _iso(np.where(ok, 1.0 / np.where(ok, tot, 1.0), 0.0)), ok


_NIW = ("kappa", "nu", "L")
_VARIANT = {"variant": "paper"}
SCHEMES: Mapping[str, Scheme] = MappingProxyType(
    {
        s.name: s
        for s in (
            Scheme("uniform", (), {"sigma0": 0.01}, _uniform),
            Scheme("conf", ("conf",), {"conf_min": 1.5, "sigma0": 0.01}, _conf),
            Scheme(
                "sensor",
                ("points",),
                {"f": 525.0, "sigma_px": 0.5, "axial_coeff": 1.425e-3, "axial_floor": 1e-3,
                 "use_cov": False},
                _sensor,
            ),
            Scheme("niw_alea", _NIW, _VARIANT, _make_niw_isotropic("aleatoric")),
            Scheme("niw_epi", _NIW, _VARIANT, _make_niw_isotropic("epistemic")),
            Scheme("niw_total", _NIW, _VARIANT, _make_niw_isotropic("total")),
            Scheme("niw_full", _NIW, {"readout": "total", "variant": "paper"}, _niw_full),
            Scheme("student_t", _NIW, {}, _student_t, uses_residual=True),
            Scheme("hetero", (("cov", "var"),), {}, _hetero),
        )
    }
)


# --------------------------------------------------------------------------- validity


def _field_ok(name: str, value: np.ndarray) -> np.ndarray:
    """(N,) bool per-point domain check of one field."""
    with np.errstate(invalid="ignore"):
        if name == "valid":
            return value.astype(bool)
        finite = np.all(np.isfinite(value.reshape(value.shape[0], -1)), axis=-1)
        if name in ("conf", "kappa", "var"):
            return finite & (value > 0)
        if name == "nu":
            return finite & (value > niw.D + 1)
        if name == "L":
            diag = np.stack([value[:, 0, 0], value[:, 1, 1], value[:, 2, 2]], axis=-1)
            upper = np.stack([value[:, 0, 1], value[:, 0, 2], value[:, 1, 2]], axis=-1)
            return finite & np.all(diag > 0, axis=-1) & np.all(upper == 0, axis=-1)
        if name == "cov":
            sym = np.all(np.abs(value - np.swapaxes(value, -1, -2)) <=
                         1e-9 * np.abs(value).max(axis=(-2, -1), keepdims=True), axis=(-2, -1))
            return finite & sym & _pd_packed(niw.pack_sym3(value))
        return finite


def _gather(pred: Mapping, which: str, names) -> tuple[dict[str, np.ndarray], int]:
    """Float64 copies of the named fields with shape checks; returns (fields, N)."""
    out: dict[str, np.ndarray] = {}
    n = None
    for name in names:
        if name not in FIELD_SHAPES:
            raise UnknownNameError("per-point field", name, FIELD_SHAPES)
        value = np.asarray(pred[name], dtype=bool if name == "valid" else np.float64)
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

    Checks: finiteness of every field; conf, kappa, var > 0; nu > 4; L lower triangular
    with positive diagonal; cov symmetric positive definite. ``fields`` defaults to every
    known field present in ``pred``.
    """
    names = [k for k in FIELD_SHAPES if k in pred] if fields is None else list(fields)
    if "valid" in pred and "valid" not in names:
        names.append("valid")
    if not names:
        raise UncertaintyError("validity_mask: no per-point field to check")
    values, n = _gather(pred, "pred", names)
    ok = np.ones(n, dtype=bool)
    for name, value in values.items():
        ok &= _field_ok(name, value)
    return ok


# --------------------------------------------------------------------------- compute


@dataclass(frozen=True, eq=False)
class WeightResult:
    """Weights of N correspondences under one scheme.

    Attributes:
        info: (N, 3, 3) float64 information of r = R_i_j p + t - q, m^-2, frame i.
        weight: (N,) float64 ``trace(info) / 3`` (m^-2; dimensionless after ``normalise``).
        valid: (N,) bool, False where inputs were invalid (then info = 0, weight = 0).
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

    Args:
        scheme: a key of ``SCHEMES`` (unknown names raise ``UnknownNameError`` listing them).
        R_i_j: (3, 3) current rotation, frame j -> frame i.
        pred_p: fields of the frame-j points (module docstring), each (N, ...).
        pred_q: fields of the frame-i points, same N.
        residual: (N, 3) r = R_i_j p + t - q in metres, frame i; only ``student_t`` reads it.
        normalise: None, or a ``NORMALISE_MODES`` entry: divide info and weight by the
            mean / max / median weight of the valid pairs (relative weighting kept; the
            result is then dimensionless up to the residual's units).
        **options: the scheme's options (``SCHEMES[scheme].options`` lists them with their
            defaults); an unknown option raises.

    Returns:
        ``WeightResult``; invalid pairs have zero info and weight and ``valid`` False.
    """
    if scheme not in SCHEMES:
        raise UnknownNameError("weighting scheme", scheme, SCHEMES)
    sch = SCHEMES[scheme]
    unknown = set(options) - set(sch.options)
    if unknown:
        raise UncertaintyError(
            f"scheme {scheme!r}: unknown option(s) {sorted(unknown)}; valid: {sorted(sch.options)}"
        )
    if normalise is not None and normalise not in NORMALISE_MODES:
        raise UnknownNameError("normalisation mode", normalise, NORMALISE_MODES)
    opts = {**sch.options, **options}
    R = _check_rotation(R_i_j)

    needed = list(sch.resolve_fields(pred_p, pred_q))
    if scheme == "sensor" and opts["use_cov"] and "cov" in pred_p and "cov" in pred_q:
        needed.append("cov")
    extra = [k for k in ("points", "valid") if k not in needed]
    fields_p, n_p = _gather(pred_p, "pred_p", needed + [k for k in extra if k in pred_p])
    fields_q, n_q = _gather(pred_q, "pred_q", needed + [k for k in extra if k in pred_q])
    if n_p is None or n_q is None:
        raise UncertaintyError(
            f"scheme {scheme!r}: cannot tell the number of pairs, pred_p / pred_q carry no "
            f"per-point field (e.g. 'points')"
        )
    if n_p != n_q:
        raise UncertaintyError(f"pred_p has {n_p} points but pred_q has {n_q}")
    n = n_p
    if residual is not None:
        residual = np.asarray(residual, dtype=np.float64)
        if residual.shape != (n, 3):
            raise UncertaintyError(f"residual: expected shape ({n}, 3), got {residual.shape}")

    ok = np.ones(n, dtype=bool)
    for fields in (fields_p, fields_q):
        for name, value in fields.items():
            ok &= _field_ok(name, value)
    for fields in (fields_p, fields_q):
        for name in list(fields):
            if name == "valid":
                continue
            safe = np.broadcast_to(_SAFE[name], fields[name].shape[1:])
            fields[name] = np.where(
                ok.reshape((n,) + (1,) * (fields[name].ndim - 1)), fields[name], safe
            )

    with np.errstate(all="ignore"):
        info6, scheme_ok = sch.fn(
            n, R, fields_p, fields_q, residual if sch.uses_residual else None, **opts
        )
    ok &= scheme_ok & np.all(np.isfinite(info6), axis=-1)
    info6 = np.where(ok[:, None], info6, 0.0)
    weight = (info6[:, 0] + info6[:, 1] + info6[:, 2]) / 3.0
    if normalise is not None:
        ref = _reference_weight(weight, normalise, ok)
        info6, weight = info6 / ref, weight / ref
    n_bad = int(n - np.count_nonzero(ok))
    if n_bad:
        logger.debug("scheme %s: %d of %d pairs invalid (zero weight)", scheme, n_bad, n)
    return WeightResult(info=niw.unpack_sym3(info6), weight=weight, valid=ok, scheme=scheme)
