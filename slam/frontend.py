"""Frame-to-keyframe tracking with per-point uncertainty weights.

The frontend estimates ``T_i_j`` (frame j's points into keyframe i) by weighted Gauss-Newton
on point-to-point residuals ``r = T_i_j p_j - q_i`` found by dense projective data association
(project frame j's points with the current estimate into keyframe i, take i's point at that
pixel, reject by distance and normal compatibility), coarse to fine on a pixel subsample. The
per-pair 3x3 information comes from a scheme of ``uncertainty.weights`` chosen by name: what
does not depend on the pose (each point's covariance, a readout) is prepared once per level of
a frame and once per keyframe (``weights.prepare``); each iteration gathers the matched rows
and combines them at the current rotation (``weights.compute_prepared``). A sparse ORB match
with PnP-RANSAC (OpenCV) initialises large motions and recovers from tracking loss.

Association covariance. Projective association pairs a point with the keyframe point that
happens to fall on the same pixel, not with the same surface point: the correspondence error
lies in the keyframe surface's tangent plane and is of the order of the inter-frame motion,
independent of the weighting scheme. The frontend models it as an extra covariance
``tangent_sigma^2 (I - n n^T)`` (n: the keyframe normal) added to the scheme's pair
covariance, ``W = (info_scheme^-1 + tangent_sigma^2 (I - n n^T))^-1``; the scheme hands back
that pair covariance ``info_scheme^-1`` itself, so W costs one inversion. With
``tangent_sigma = 0`` this is the plain point-to-point problem; as it grows, the residual's
tangential part is discounted and the problem tends to point-to-plane ICP (Chen & Medioni
1992). It is applied identically for every scheme, so comparisons between schemes stay fair.

Tangent vectors follow GTSAM: ``xi = [omega, v]``, right perturbation ``T <- T exp(xi)``, so
``d r / d xi = R_i_j [-[p_j]_x, I]`` and the returned 6x6 information is in GTSAM's order.
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from datasets.pointmap import compute_normals, normals_at
from slam.errors import (
    ConfigError,
    ConfigNameError,
    check_bool,
    check_enum,
    check_int,
    check_real,
)
from slam.geometry import orthonormalize, pose_distance, se3_exp, se3_inv, se3_log
from slam.types import Correspondences
from uncertainty import niw
from uncertainty import weights as uweights
from uncertainty.errors import UncertaintyError
from uncertainty.prediction import POINT_FIELDS, Prediction
from uncertainty.robust import RobustKernel, robust_weight

log = logging.getLogger(__name__)


class HoleFills(enum.StrEnum):
    """``FrontendConfig.hole_fills``: what tracking does with points a learned predictor put
    into sensor depth holes (valid but not measured)."""

    MASK = "mask"  # left out of tracking and keypoint lifting
    USE = "use"  # kept


class SparseMode(enum.StrEnum):
    """``FrontendConfig.sparse``: when the ORB + PnP-RANSAC initialisation runs."""

    AUTO = "auto"  # after a failed or unexpectedly large dense alignment
    ALWAYS = "always"  # on every frame
    OFF = "off"


#: Values of ``FrontendConfig.hole_fills``.
HOLE_FILL_MODES: tuple[str, ...] = tuple(m.value for m in HoleFills)
#: Values of ``FrontendConfig.robust`` (IRLS kernel of the dense alignment).
ROBUST_KERNELS: tuple[str, ...] = tuple(m.value for m in RobustKernel)
#: Values of ``FrontendConfig.sparse`` (when the ORB + PnP initialisation runs).
SPARSE_MODES: tuple[str, ...] = tuple(m.value for m in SparseMode)


@dataclass(frozen=True)
class TrackingLevel:
    stride: int  # pixel subsample step at the tracking resolution
    max_dist: float  # metres; association gate on ||T p - q||
    iterations: int

    def __post_init__(self) -> None:
        check_int(self, "stride", ge=1)
        check_real(self, "max_dist", gt=0)
        check_int(self, "iterations", ge=1)


def check_levels(obj, name: str) -> None:
    """``obj.name`` is a non-empty tuple of ``TrackingLevel`` (coarse to fine)."""
    value = getattr(obj, name)
    where = f"{type(obj).__name__}.{name}"
    if not isinstance(value, tuple) or not value:
        raise ConfigError(f"{where}: {value!r} (must be a non-empty tuple of TrackingLevel)")
    for k, level in enumerate(value):
        if not isinstance(level, TrackingLevel):
            raise ConfigError(f"{where}[{k}]: {type(level).__name__} value {level!r} "
                              "(must be a TrackingLevel)")


@dataclass(frozen=True)
class FrontendConfig:
    scheme: str = "sensor"  # weighting scheme name, see uncertainty.weights.SCHEMES
    scheme_options: tuple[tuple[str, object], ...] = ()  # extra keyword options of the scheme
    # Iteration caps; a level stops early once the update is below ``convergence_eps``.
    levels: tuple[TrackingLevel, ...] = (
        TrackingLevel(stride=8, max_dist=0.20, iterations=4),
        TrackingLevel(stride=4, max_dist=0.08, iterations=3),
        TrackingLevel(stride=4, max_dist=0.04, iterations=2),
    )
    max_normal_angle_deg: float = 60.0  # association gate on normal compatibility
    interpolate: bool = True  # bilinear keyframe lookup at the sub-pixel projection
    interp_max_jump: float = 0.05  # relative depth spread of the 4 neighbours (edge test)
    # metres; association covariance in the tangent plane (0: off). Chosen on the 7-Scenes
    # training range (benchmarks/tuning/tracking.md): lowest mean ATE of 0.005-0.32 m.
    tangent_sigma: float = 0.16
    # Shared absolute scale of every scheme's information (uncertainty.weights.
    # information_scale): the median per-axis precision of a frame's pairs is put at
    # info_sigma_ref^-2, so schemes differ only in relative weighting; 0 keeps each scheme's
    # own scale.
    info_sigma_ref: float = 0.01  # metres (uniform's sigma0; tangent_sigma is relative to it)
    # Schemes whose information is absolute (uncertainty.weights.Scheme.absolute: calibrated
    # m^-2, e.g. sensor_adaptive, niw_anchored) are used as they are, with their frame-level
    # noise scale; True renormalises them like the others (compare relative weights alone).
    normalise_absolute: bool = False
    # Constant-velocity motion prior inside the alignment, for absolute schemes only (a prior
    # can only be weighed against information in physical units): per-frame sigmas of the
    # deviation from constant velocity at the frame interval ``motion_prior_dt`` (scaled by
    # dt / motion_prior_dt for other intervals); the frame's data information is deflated
    # against it by PipelineConfig.frame_info_scale_absolute (the sum over correlated points
    # is over-confident). Fitted on training data: benchmarks/tuning/motion_prior.md.
    motion_prior: bool = True
    motion_sigma_rot_deg: float = 1.0
    motion_sigma_trans: float = 0.01  # metres
    motion_prior_dt: float = 1.0 / 30.0  # seconds
    # Points a learned predictor put into sensor depth holes (valid but not measured):
    # "mask" leaves them out of tracking and keypoint lifting, "use" keeps them.
    hole_fills: HoleFills = HoleFills.MASK
    # IRLS kernel on the whitened residual norm ("huber" | "cauchy" | "none")
    robust: RobustKernel = RobustKernel.HUBER
    robust_k: float = 1.345  # in units of the robust (MAD) scale of the whitened norms
    min_depth: float = 0.3  # metres
    min_inliers: int = 150  # fewer associated inliers means tracking failure
    min_inlier_fraction: float = 0.35  # of the valid samples at the finest level
    max_condition: float = 1e7  # of the 6x6 Hessian (translation part scaled to metres)
    convergence_eps: float = 1e-5  # stop a level when ||xi|| (rad, m) falls below this
    # keyframe selection
    kf_min_overlap: float = 0.85  # new keyframe when the geometric overlap drops below this
    kf_max_translation: float = 0.15  # metres
    kf_max_rotation_deg: float = 12.0
    # sparse initialisation / recovery (ORB + PnP-RANSAC)
    orb_features: int = 500
    pnp_reprojection_px: float = 3.0
    pnp_min_inliers: int = 25
    sparse: SparseMode = SparseMode.AUTO  # "auto" | "always" (PnP on every frame) | "off"
    sparse_trigger_m: float = 0.01  # dense moved further from the motion model: check PnP
    sparse_trigger_deg: float = 1.0
    sparse_disagreement_m: float = 0.005  # sparse vs dense poses further apart: try both
    sparse_disagreement_deg: float = 0.5

    def __post_init__(self) -> None:
        if not isinstance(self.scheme, str) or self.scheme not in uweights.SCHEMES:
            raise ConfigNameError("FrontendConfig.scheme", self.scheme,
                                  tuple(sorted(uweights.SCHEMES)))
        self._check_scheme_options()
        check_levels(self, "levels")
        check_real(self, "max_normal_angle_deg", gt=0, le=180)
        check_bool(self, "interpolate")
        check_bool(self, "normalise_absolute")
        check_bool(self, "motion_prior")
        for name in ("motion_sigma_rot_deg", "motion_sigma_trans", "motion_prior_dt"):
            check_real(self, name, gt=0)
        for name in ("interp_max_jump", "tangent_sigma", "info_sigma_ref", "min_depth",
                     "convergence_eps", "kf_max_translation", "kf_max_rotation_deg",
                     "sparse_trigger_m", "sparse_trigger_deg", "sparse_disagreement_m",
                     "sparse_disagreement_deg"):
            check_real(self, name, ge=0)
        # String options become their Enum members (plain strings are accepted).
        check_enum(self, "hole_fills", HoleFills)
        check_enum(self, "robust", RobustKernel)
        check_real(self, "robust_k", gt=0)
        check_int(self, "min_inliers", ge=1)
        for name in ("min_inlier_fraction", "kf_min_overlap"):
            check_real(self, name, ge=0, le=1)
        check_real(self, "max_condition", ge=1)  # a condition number is >= 1
        check_int(self, "orb_features", ge=1)
        check_real(self, "pnp_reprojection_px", gt=0)
        check_int(self, "pnp_min_inliers", ge=1)
        check_enum(self, "sparse", SparseMode)

    def _check_scheme_options(self) -> None:
        """``scheme_options``: a tuple of (name, value) pairs, each name an option of some
        scheme in ``uncertainty.weights.SCHEMES`` (not necessarily of ``scheme``:
        ``slam.pipeline.with_scheme`` may switch the scheme of a loaded config; the scheme
        in use rejects options it does not know when it computes), each value checked by
        ``uncertainty.weights`` (type, finite, range)."""
        where = "FrontendConfig.scheme_options"
        opts = self.scheme_options
        if not isinstance(opts, tuple) or not all(
                isinstance(p, tuple) and len(p) == 2 and isinstance(p[0], str) for p in opts):
            raise ConfigError(f"{where}: {opts!r} (must be a tuple of (name, value) pairs)")
        for name, value in opts:
            owners = [s for s in uweights.SCHEMES.values() if name in s.options]
            if not owners:
                valid = sorted({o for s in uweights.SCHEMES.values() for o in s.options})
                raise ConfigError(f"{where}: unknown option {name!r}; valid: {', '.join(valid)}")
            scheme = next((s for s in owners if s is uweights.SCHEMES[self.scheme]), owners[0])
            try:
                uweights._check_options(scheme.name, scheme.options, {name: value})
            except UncertaintyError as exc:
                raise ConfigError(f"{where}: {exc}") from None


@dataclass
class Keyframe:
    """A keyframe's data needed for tracking against it and for loop verification.

    Attributes:
        kf_id: keyframe id (the backend's key index).
        frame_index, timestamp: the frame it was made from.
        pred: its Prediction at the tracking resolution (own camera frame).
        normals: (H, W, 3) float32 unit normals facing the camera, 0 where undefined.
        K: (3, 3) intrinsics at the tracking resolution.
        kp_uv: (M, 2) float64 pixel positions of ORB keypoints with depth.
        kp_xyz: (M, 3) float64 3D points (own camera frame) of those keypoints.
        kp_desc: (M, 32) uint8 ORB descriptors of those keypoints.

    Made from those (flat pixel index ``v W + u``): ``points_rows`` (3, H*W) float64,
    ``normals_rows`` (3, H*W) float32 and ``valid_flat`` (H*W,) bool; ``points_flat`` and
    ``normals_flat`` are (H*W, 3) views of the rows.
    """

    kf_id: int
    frame_index: int
    timestamp: float
    pred: Prediction
    normals: np.ndarray
    K: np.ndarray
    kp_uv: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    kp_xyz: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    kp_desc: np.ndarray = field(default_factory=lambda: np.zeros((0, 32), np.uint8))

    def __post_init__(self):
        # Component rows (3, H*W) for the per-iteration gathers of the tracker: ``np.take``
        # along the last axis of contiguous rows is ~8x faster than fancy-indexing (H*W, 3)
        # rows. Points (four bilinear gathers per iteration) are a float64 copy (1.8 MB at
        # 320x240), normals (one gather) stay float32. ``points_flat`` / ``normals_flat``
        # are (H*W, 3) views of the same memory.
        H, W = self.pred.valid.shape
        self.width = W
        self.points_rows = np.ascontiguousarray(
            np.asarray(self.pred.points, np.float64).reshape(H * W, 3).T)
        self.valid_flat = np.ascontiguousarray(self.pred.valid).reshape(H * W)
        self.normals_rows = np.ascontiguousarray(np.asarray(self.normals).reshape(H * W, 3).T)
        self.points_flat = self.points_rows.T
        self.normals_flat = self.normals_rows.T


@dataclass(frozen=True)
class TrackResult:
    """Outcome of aligning a frame j to a keyframe i.

    Attributes:
        T_i_j: (4, 4) float64 estimate (frame-j points into keyframe i).
        info: (6, 6) Gauss-Newton information of ``T_i_j`` in GTSAM order [omega, v].
        corr: final inlier correspondences with their square-root information.
        n_inliers: number of inlier pairs at the finest level.
        inlier_fraction: inliers / valid samples at the finest level (tracking quality).
        condition: condition number of the 6x6 Hessian (metres/radians scaled).
        rmse: metres, RMS point-to-point residual of the inliers.
        ok: passed the tracking-quality tests.
        used_sparse: the ORB/PnP initialiser provided the starting point.
        overlap: fraction of valid samples that project into the keyframe onto valid
            depth (geometric overlap, used for keyframe selection).
        frame_var: the frame-level noise scale s^2 the information was divided by at the
            finest level (1 for schemes without one; ``uncertainty.weights.FrameScale``).
        prior: whether a motion prior entered the alignment.
    """

    T_i_j: np.ndarray
    info: np.ndarray
    corr: Correspondences | None
    n_inliers: int
    inlier_fraction: float
    condition: float
    rmse: float
    ok: bool
    used_sparse: bool = False
    overlap: float = 0.0
    frame_var: float = 1.0
    prior: bool = False


# ----------------------------------------------------- one Gauss-Newton step of the tracker
# ``Tracker._linearise`` = ``_associate`` (pairs) -> ``_weigh`` (information) -> ``_solve``.
# Per-pair arrays are component rows, (3, K) vectors and (6, K) packed symmetric matrices
# (``uncertainty.weights``' row algebra): every per-pair expression is a contiguous array
# operation, no (K, 3, 3) temporaries. What does not depend on the pose is prepared once:
# the samples of a level (``LevelSamples``, per frame) and the keyframe's pixels
# (``Tracker._keyframe_points``, per keyframe).


@dataclass(frozen=True)
class LevelSamples:
    """Frame-j pixels of one pyramid level (fixed over the level's iterations).

    Attributes:
        v, u: (N,) int64 pixel rows and columns at the tracking resolution.
        p: (N, 3) float64 points, metres, frame j.
        n: (N, 3) float64 unit normals facing the camera, frame j; 0 where undefined.
        has_n: (N,) bool, the normal is defined.
        fields: the Prediction's per-point fields at the pixels (``Prediction.sample``).
        p_rows, n_rows: (3, N) float64 ``p`` and ``n`` as component rows.
        prepared: the scheme's pose-independent quantities of the samples
            (``uncertainty.weights.prepare``: checked, sanitised, each point's covariance).
    """

    v: np.ndarray
    u: np.ndarray
    p: np.ndarray
    n: np.ndarray
    has_n: np.ndarray
    fields: dict
    p_rows: np.ndarray
    n_rows: np.ndarray
    prepared: uweights.PreparedPoints


@dataclass(frozen=True)
class Association:
    """The K samples that passed the association gates at one pose estimate.

    Attributes:
        idx: (K,) int64 indices into the level's ``LevelSamples``.
        p_rows: (3, K) float64 frame-j points, metres.
        y_rows: (3, K) float64 ``T_i_j p``, metres, keyframe frame.
        r_rows: (3, K) float64 residuals ``y - q`` (q: the keyframe point looked up), metres.
        n_rows: (3, K) float64 keyframe unit normals at the pairs.
        pix_i: (K,) int64 keyframe pixel of each pair (nearest to the projection), as the
            flat index ``v W + u``.
        n_samples: N, samples of the level (valid, in front of ``min_depth``).
        overlap: fraction of the N samples projecting onto valid keyframe depth.
    """

    idx: np.ndarray
    p_rows: np.ndarray
    y_rows: np.ndarray
    r_rows: np.ndarray
    n_rows: np.ndarray
    pix_i: np.ndarray
    n_samples: int
    overlap: float


@dataclass(frozen=True)
class WeightedPairs:
    """The K' pairs with a usable information matrix, robust weights applied.

    Attributes:
        p_rows, y_rows, r_rows: (3, K') float64 as in ``Association``.
        info_rows: (6, K') float64 packed information of ``r`` (``SYM3_ORDER``), m^-2,
            IRLS weight included.
        info_r_rows: (3, K') float64 ``info @ r``, 1/m.
        frame_var: the frame-level noise scale s^2 that ``info`` includes (1: none).

    ``p``, ``y``, ``r`` ((K', 3)), ``info`` ((K', 3, 3)) and ``info_r`` ((K', 3)) are the
    same data pair-first.
    """

    p_rows: np.ndarray
    y_rows: np.ndarray
    r_rows: np.ndarray
    info_rows: np.ndarray
    info_r_rows: np.ndarray
    frame_var: float = 1.0

    @property
    def p(self) -> np.ndarray:
        return self.p_rows.T

    @property
    def y(self) -> np.ndarray:
        return self.y_rows.T

    @property
    def r(self) -> np.ndarray:
        return self.r_rows.T

    @property
    def info(self) -> np.ndarray:
        return uweights.rows_to_sym(self.info_rows)

    @property
    def info_r(self) -> np.ndarray:
        return self.info_r_rows.T


@dataclass(frozen=True)
class LinearSystem:
    """Gauss-Newton normal equations of the alignment at one pose estimate.

    Attributes:
        H: (6, 6) float64 ``sum J^T W J``, GTSAM order [omega (rad), v (m)].
        b: (6,) float64 ``sum J^T W r``.
        xi: (6,) step ``-(H + 1e-9 I)^-1 b`` for ``T_i_j <- T_i_j exp(xi)``; None if singular.
        n_inliers: pairs in the system.
        inlier_fraction: ``n_inliers`` / samples of the level.
        overlap: as in ``Association``.
        rmse: metres, RMS point-to-point residual of the pairs.
        corr: the pairs as ``Correspondences`` (only when asked for, else None).
    """

    H: np.ndarray
    b: np.ndarray
    xi: np.ndarray | None
    n_inliers: int
    inlier_fraction: float
    overlap: float
    rmse: float
    corr: Correspondences | None = None
    frame_var: float = 1.0


@dataclass(frozen=True)
class MotionPrior:
    """A Gaussian prior on the alignment's ``T_i_j`` (constant-velocity motion model).

    Attributes:
        T_i_j: (4, 4) float64 predicted pose (the prior's mean).
        info: (6, 6) float64 information of ``Log(T_i_j^-1 T)``, GTSAM order [omega, v].
        data_scale: deflation of the alignment's data information against the prior (> 0).
    """

    T_i_j: np.ndarray
    info: np.ndarray
    data_scale: float


def motion_prior(config: FrontendConfig, T_i_j: np.ndarray, dt: float | None,
                 data_scale: float) -> MotionPrior | None:
    """The constant-velocity prior of ``config`` at predicted ``T_i_j`` for a frame ``dt``
    seconds after the previous one (None: the configured interval), against data deflated by
    ``data_scale``; None when the prior is off."""
    if not config.motion_prior:
        return None
    k = 1.0 if dt is None or not np.isfinite(dt) or dt <= 0 else dt / config.motion_prior_dt
    sr = np.radians(config.motion_sigma_rot_deg) * k
    st = config.motion_sigma_trans * k
    info = np.diag([1.0 / sr**2] * 3 + [1.0 / st**2] * 3)
    return MotionPrior(T_i_j=np.asarray(T_i_j, np.float64), info=info, data_scale=data_scale)


def _gray(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)


class SparseMatcher:
    """ORB features (OpenCV) lifted to 3D with the pointmap, matched by Hamming distance."""

    def __init__(self, n_features: int = 800):
        self.orb = cv2.ORB_create(nfeatures=n_features, scaleFactor=1.2, nlevels=6,
                                  edgeThreshold=15, patchSize=15, fastThreshold=10)
        self.matcher = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)

    def detect(self, rgb: np.ndarray, pred: Prediction):
        """Keypoints with valid 3D points. Returns (uv (M,2), xyz (M,3), desc (M,32))."""
        kps, desc = self.orb.detectAndCompute(_gray(rgb), None)
        if desc is None or len(kps) == 0:
            return np.zeros((0, 2)), np.zeros((0, 3)), np.zeros((0, 32), np.uint8)
        uv = np.array([kp.pt for kp in kps], dtype=np.float64)
        H, W = pred.valid.shape
        ui = np.clip(np.round(uv[:, 0]).astype(int), 0, W - 1)
        vi = np.clip(np.round(uv[:, 1]).astype(int), 0, H - 1)
        ok = pred.valid[vi, ui]
        xyz = pred.points[vi, ui].astype(np.float64)
        return uv[ok], xyz[ok], desc[ok]

    def match(self, desc_a: np.ndarray, desc_b: np.ndarray) -> np.ndarray:
        """(K, 2) index pairs (a, b) of cross-checked matches."""
        if len(desc_a) < 2 or len(desc_b) < 2:
            return np.zeros((0, 2), dtype=int)
        matches = self.matcher.match(desc_a, desc_b)
        return np.array([(m.queryIdx, m.trainIdx) for m in matches], dtype=int).reshape(-1, 2)

    def pnp(self, kf: Keyframe, uv_j: np.ndarray, desc_j: np.ndarray, K: np.ndarray,
            reprojection_px: float, min_inliers: int) -> tuple[np.ndarray | None, int]:
        """PnP-RANSAC of keyframe 3D points against frame-j pixels -> (T_i_j or None, inliers)."""
        pairs = self.match(kf.kp_desc, desc_j)
        if len(pairs) < max(min_inliers, 6):
            return None, 0
        obj = kf.kp_xyz[pairs[:, 0]].astype(np.float64)
        img = uv_j[pairs[:, 1]].astype(np.float64)
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            obj, img, K.astype(np.float64), None, iterationsCount=200,
            reprojectionError=reprojection_px, confidence=0.999, flags=cv2.SOLVEPNP_EPNP,
        )
        n_in = 0 if inliers is None else len(inliers)
        if not ok or n_in < min_inliers:
            return None, n_in
        idx = inliers[:, 0]
        rvec, tvec = cv2.solvePnPRefineLM(obj[idx], img[idx], K.astype(np.float64), None,
                                          rvec, tvec)
        T_j_i = np.eye(4)
        T_j_i[:3, :3] = cv2.Rodrigues(rvec)[0]
        T_j_i[:3, 3] = tvec.ravel()
        return se3_inv(T_j_i), n_in


class Tracker:
    """Weighted projective ICP of frames against keyframes (see module docstring)."""

    def __init__(self, config: FrontendConfig | None = None):
        self.config = config or FrontendConfig()
        self.sparse = SparseMatcher(self.config.orb_features)
        # scheme, hole_fills, ...: FrontendConfig validates itself when it is built.
        scheme = uweights.SCHEMES[self.config.scheme]
        #: The scheme's information is used in its own (absolute) units, not renormalised.
        self.absolute = scheme.absolute and not self.config.normalise_absolute
        #: Where the frame-level noise scale comes from (none when renormalised: a scalar
        #: per frame is exactly what the per-frame normalisation removes).
        self.frame_scale = (uweights.FrameScale(scheme.frame_scale) if self.absolute
                            else uweights.FrameScale.NONE)
        self._scheme_options = dict(self.config.scheme_options)
        # The prepared pixels of the last two keyframes aligned against, (keyframe, points):
        # the tracked one and a loop candidate; bounded, so compacted keyframes kept for loop
        # verification hold no per-pixel copies.
        self._kf_points: list[tuple[Keyframe, uweights.PreparedPoints]] = []

    @property
    def uses_prior(self) -> bool:
        """Whether ``track`` weighs a motion prior (absolute schemes with the prior on)."""
        return self.absolute and self.config.motion_prior

    def prepare(self, pred: Prediction) -> Prediction:
        """The prediction as tracking sees it: hole fills left out with ``hole_fills="mask"``.

        Call once per frame before ``track``/``make_keyframe``; returns a new Prediction
        (the arrays are shared, only ``valid`` is new).
        """
        if self.config.hole_fills is HoleFills.USE or pred.measured is None:
            return pred
        return replace(pred, valid=pred.measured_valid)

    # -- keyframes -------------------------------------------------------------------------
    def make_keyframe(self, kf_id: int, frame_index: int, timestamp: float, rgb: np.ndarray,
                      pred: Prediction, K: np.ndarray) -> Keyframe:
        normals = compute_normals(pred.points, pred.valid)
        uv, xyz, desc = self.sparse.detect(rgb, pred)
        return Keyframe(kf_id=kf_id, frame_index=frame_index, timestamp=timestamp, pred=pred,
                        normals=normals, K=np.asarray(K, np.float64), kp_uv=uv, kp_xyz=xyz,
                        kp_desc=desc)

    def needs_keyframe(self, result: TrackResult) -> bool:
        c = self.config
        t = float(np.linalg.norm(result.T_i_j[:3, 3]))
        angle = np.degrees(np.arccos(np.clip((np.trace(result.T_i_j[:3, :3]) - 1) / 2, -1, 1)))
        return (not result.ok or result.overlap < c.kf_min_overlap
                or t > c.kf_max_translation or angle > c.kf_max_rotation_deg)

    # -- tracking --------------------------------------------------------------------------
    def track(self, kf: Keyframe, pred_j: Prediction, rgb_j: np.ndarray,
              T_i_j_init: np.ndarray, prior: MotionPrior | None = None) -> TrackResult:
        """Align frame j (``pred_j``, ``rgb_j``) to keyframe ``kf`` from ``T_i_j_init``.

        The dense alignment runs from the motion-model guess first. The ORB/PnP-RANSAC
        initialiser then runs when that result fails the quality tests or moved further than
        ``sparse_trigger_*`` from the guess (a large or unexpected motion), or on every frame
        with ``sparse="always"``; when its pose disagrees with the dense one by more than
        ``sparse_disagreement_*``, the dense alignment also runs from the sparse pose and the
        result with more inliers at the finest level wins. Projective ICP has local minima
        for motions of a few degrees that look plausible by residual alone; the inlier count
        separates them.

        ``prior``: a motion prior on ``T_i_j`` (``motion_prior``), weighed against the data
        when the scheme's information is absolute (``uses_prior``), ignored otherwise.
        """
        c = self.config
        if not self.uses_prior:
            prior = None
        samples: dict[int, LevelSamples | None] = {}  # frame j's levels, shared by both runs
        best = self._align(kf, pred_j, None, T_i_j_init, c.levels, prior, samples)
        if c.sparse is SparseMode.OFF:
            return best
        moved_t, moved_r = pose_distance(T_i_j_init, best.T_i_j)
        large = moved_t > c.sparse_trigger_m or np.degrees(moved_r) > c.sparse_trigger_deg
        if best.ok and not large and c.sparse is not SparseMode.ALWAYS:
            return best
        uv, _, desc = self.sparse.detect(rgb_j, pred_j)
        T_sparse, _ = self.sparse.pnp(kf, uv, desc, kf.K, c.pnp_reprojection_px,
                                      c.pnp_min_inliers)
        if T_sparse is None:
            return best
        dt, dr = pose_distance(T_sparse, best.T_i_j)
        agree = dt <= c.sparse_disagreement_m and np.degrees(dr) <= c.sparse_disagreement_deg
        if best.ok and agree:
            return best
        alt = self._align(kf, pred_j, None, T_sparse, c.levels, prior, samples)
        alt = TrackResult(**{**alt.__dict__, "used_sparse": True})
        if (alt.ok and not best.ok) or (alt.ok == best.ok and alt.n_inliers > best.n_inliers):
            return alt
        return best

    def align(self, kf: Keyframe, pred_j: Prediction, normals_j: np.ndarray | None,
              T_i_j_init: np.ndarray,
              levels: tuple[TrackingLevel, ...] | None = None,
              prior: MotionPrior | None = None) -> TrackResult:
        """Coarse-to-fine weighted Gauss-Newton from ``T_i_j_init`` (no fallback).

        ``normals_j``: (H, W, 3) normals of frame j, or None to compute them at the sampled
        pixels only. ``prior``: a motion prior added to every step's normal equations
        (``with_prior``); the returned ``info`` is the data's alone.
        """
        return self._align(kf, pred_j, normals_j, T_i_j_init, levels or self.config.levels,
                           prior, {})

    def _align(self, kf: Keyframe, pred_j: Prediction, normals_j: np.ndarray | None,
               T_i_j_init: np.ndarray, levels: tuple[TrackingLevel, ...],
               prior: MotionPrior | None, cache: dict[int, LevelSamples | None]
               ) -> TrackResult:
        """``align`` with ``cache``: stride -> ``_samples`` of ``pred_j`` (filled here)."""
        c = self.config
        T = np.array(T_i_j_init, dtype=np.float64)
        for level in levels:
            if level.stride not in cache:
                cache[level.stride] = self._samples(pred_j, normals_j, level)
            for _ in range(level.iterations):
                system = self._linearise(kf, pred_j, normals_j, T, level,
                                         samples=cache[level.stride])
                if system is None:
                    break
                xi = system.xi if prior is None else with_prior(system, T, prior)
                if xi is None:
                    break
                T = orthonormalize(T @ se3_exp(xi))
                if np.linalg.norm(xi) < c.convergence_eps:
                    break
        last = self._linearise(kf, pred_j, normals_j, T, levels[-1], keep_corr=True,
                               samples=cache.get(levels[-1].stride))
        if last is None:
            return TrackResult(T_i_j=T, info=np.zeros((6, 6)), corr=None, n_inliers=0,
                               inlier_fraction=0.0, condition=np.inf, rmse=np.inf, ok=False)
        H = last.H
        # Condition with translation in metres and rotation in radians over a ~1 m lever arm.
        eig = np.linalg.eigvalsh(0.5 * (H + H.T))
        condition = float(eig[-1] / max(eig[0], 1e-300)) if eig[-1] > 0 else np.inf
        n_in = last.n_inliers
        frac = last.inlier_fraction
        ok = n_in >= c.min_inliers and frac >= c.min_inlier_fraction and condition < c.max_condition
        return TrackResult(T_i_j=T, info=0.5 * (H + H.T), corr=last.corr, n_inliers=n_in,
                           inlier_fraction=frac, condition=condition, rmse=last.rmse,
                           ok=bool(ok), overlap=last.overlap, frame_var=last.frame_var,
                           prior=prior is not None)

    def _samples(self, pred_j: Prediction, normals_j: np.ndarray | None,
                 level: TrackingLevel) -> LevelSamples | None:
        """Frame-j data of one pyramid level: fixed over its iterations, computed once
        (the scheme's per-point quantities included)."""
        c = self.config
        Hh, Ww = pred_j.valid.shape
        s = level.stride
        vv, uu = np.mgrid[s // 2:Hh:s, s // 2:Ww:s]
        vv, uu = vv.ravel(), uu.ravel()
        sel = pred_j.valid[vv, uu] & (pred_j.points[vv, uu, 2] > c.min_depth)
        vv, uu = vv[sel], uu[sel]
        if len(vv) < 6:
            return None
        if normals_j is None:
            n = normals_at(pred_j.points, pred_j.valid, vv, uu)
        else:
            n = normals_j[vv, uu].astype(np.float64)
        has_n = np.abs(n).sum(1) > 0
        fields = pred_j.sample(vv, uu)
        p = pred_j.points[vv, uu].astype(np.float64)
        return LevelSamples(v=vv, u=uu, p=p, n=n, has_n=has_n, fields=fields,
                            p_rows=np.ascontiguousarray(p.T), n_rows=np.ascontiguousarray(n.T),
                            prepared=uweights.prepare(c.scheme, fields, **self._scheme_options))

    def _keyframe_points(self, kf: Keyframe) -> tuple[uweights.PreparedPoints, np.ndarray]:
        """The scheme's pose-independent quantities of the valid pixels of ``kf`` and the
        (H*W,) int64 map from a flat pixel index ``v W + u`` to their row (``_pixel_fields``);
        prepared on the first alignment against ``kf`` and kept while it is one of the last
        two keyframes aligned against."""
        for k, (entry, prepared) in enumerate(self._kf_points):
            if entry is kf:
                if k == 0 and len(self._kf_points) == 2:  # most recently used last
                    self._kf_points.reverse()
                return prepared
        fields, row_of_pixel = _pixel_fields(kf)
        prepared = (uweights.prepare(self.config.scheme, fields, **self._scheme_options),
                    row_of_pixel)
        self._kf_points = [*self._kf_points[-1:], (kf, prepared)]
        return prepared

    def _linearise(self, kf: Keyframe, pred_j: Prediction, normals_j: np.ndarray | None,
                   T_i_j: np.ndarray, level: TrackingLevel, keep_corr: bool = False,
                   samples: LevelSamples | None = None) -> LinearSystem | None:
        """One Gauss-Newton step at ``T_i_j``: associate, weigh, solve (None: too few pairs).

        ``samples``: the level's ``_samples`` (computed here when None).
        """
        if samples is None:
            samples = self._samples(pred_j, normals_j, level)
        if samples is None:
            return None
        pairs = self._associate(kf, samples, T_i_j, level)
        if pairs is None:
            return None
        weighed = self._weigh(kf, samples, pairs, T_i_j[:3, :3])
        if weighed is None:
            return None
        return _solve(pairs, weighed, T_i_j[:3, :3], keep_corr)

    def _associate(self, kf: Keyframe, samples: LevelSamples, T_i_j: np.ndarray,
                   level: TrackingLevel) -> Association | None:
        """Projective data association of the samples into ``kf`` at ``T_i_j`` (4, 4), gated by
        distance (``level.max_dist``) and normal compatibility; None below 6 pairs."""
        c = self.config
        p = samples.p_rows
        n_samples = p.shape[1]
        R, t = T_i_j[:3, :3], T_i_j[:3, 3]
        y = R @ p + t[:, None]
        K = kf.K
        z = y[2]
        front = z > c.min_depth
        zs = np.where(front, z, 1.0)
        uf = K[0, 0] * y[0] / zs + K[0, 2]
        vf = K[1, 1] * y[1] / zs + K[1, 2]
        Hk, Wk = kf.pred.valid.shape
        P, V = kf.points_rows, kf.valid_flat
        if c.interpolate:
            # Bilinear lookup of the keyframe pointmap at the sub-pixel projection: the
            # residual becomes continuous in the pose, so Gauss-Newton converges instead of
            # chattering between pixel-rounded associations.
            u0 = np.floor(uf).astype(np.int64)
            v0 = np.floor(vf).astype(np.int64)
            inside = front & (u0 >= 0) & (u0 < Wk - 1) & (v0 >= 0) & (v0 < Hk - 1)
            u0, v0 = np.where(inside, u0, 0), np.where(inside, v0, 0)
            au, av = uf - u0, vf - v0
            bu = 1 - au
            i00 = v0 * Wk + u0
            q00, q01 = np.take(P, i00, axis=1), np.take(P, i00 + 1, axis=1)
            q10, q11 = np.take(P, i00 + Wk, axis=1), np.take(P, i00 + Wk + 1, axis=1)
            q = (1 - av) * (bu * q00 + au * q01) + av * (bu * q10 + au * q11)
            all_valid = V[i00] & V[i00 + 1] & V[i00 + Wk] & V[i00 + Wk + 1]
            z00, z01, z10, z11 = q00[2], q01[2], q10[2], q11[2]
            zmin = np.minimum(np.minimum(z00, z01), np.minimum(z10, z11))
            zmax = np.maximum(np.maximum(z00, z01), np.maximum(z10, z11))
            smooth = (zmax - zmin) < c.interp_max_jump * zmin
            ui = np.where(au < 0.5, u0, u0 + 1)
            vi = np.where(av < 0.5, v0, v0 + 1)
            pix = vi * Wk + ui
            kf_valid = all_valid & smooth
        else:
            ui = np.round(uf).astype(np.int64)
            vi = np.round(vf).astype(np.int64)
            inside = front & (ui >= 0) & (ui < Wk) & (vi >= 0) & (vi < Hk)
            ui, vi = np.where(inside, ui, 0), np.where(inside, vi, 0)
            pix = vi * Wk + ui
            q = np.take(P, pix, axis=1)
            kf_valid = V[pix]
        n_i = np.take(kf.normals_rows, pix, axis=1).astype(np.float64)
        n_j = R @ samples.n_rows
        r = y - q
        dist = np.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])
        cos_max = np.cos(np.radians(c.max_normal_angle_deg))
        has_n = (np.abs(n_i[0]) + np.abs(n_i[1]) + np.abs(n_i[2]) > 0) & samples.has_n
        overlap = float(np.count_nonzero(inside & kf_valid)) / n_samples
        m = inside & kf_valid & (dist < level.max_dist) & has_n
        m &= n_i[0] * n_j[0] + n_i[1] * n_j[1] + n_i[2] * n_j[2] > cos_max
        idx = np.nonzero(m)[0]
        if len(idx) < 6:
            return None
        return Association(idx=idx, p_rows=np.take(p, idx, axis=1),
                           y_rows=np.take(y, idx, axis=1), r_rows=np.take(r, idx, axis=1),
                           n_rows=np.take(n_i, idx, axis=1), pix_i=pix[idx],
                           n_samples=n_samples, overlap=overlap)

    def _weigh(self, kf: Keyframe, samples: LevelSamples, pairs: Association,
               R_i_j: np.ndarray) -> WeightedPairs | None:
        """Per-pair information: the scheme's pair covariance, on the shared scale, plus the
        association covariance, inverted once, times the IRLS weight of the robust kernel;
        None below 6 usable pairs."""
        c = self.config
        # R_i_j is orthonormalised and the points were checked by prepare: no checks here.
        kf_points, row_of_pixel = self._keyframe_points(kf)
        pair = uweights.compute_prepared(
            c.scheme, R_i_j, samples.prepared.take(pairs.idx),
            kf_points.take(row_of_pixel[pairs.pix_i]), residual=pairs.r_rows.T, check=False)
        cov, good = pair.cov, pair.valid  # (6, K) m^2, the scheme's information is cov^-1
        det, adj_trace = _det_adj_trace(cov)
        # Pairs whose information is near-singular (km^2 along some direction: an NIW point
        # without evidence) were dropped when the information was inverted back into a
        # covariance; they still are, so results do not change.
        invertible = good & _information_invertible(det, adj_trace)
        if c.info_sigma_ref > 0 and not self.absolute:
            cov = cov / uweights.information_scale_cov(cov, good, sigma_ref=c.info_sigma_ref,
                                                       det=det)
        frame_var = 1.0
        if self.frame_scale is uweights.FrameScale.RESIDUAL:
            frame_var = _residual_frame_var(cov, pairs.r_rows, pairs.n_rows, invertible)
            cov = cov * frame_var  # the information divided by s^2
        elif self.frame_scale is uweights.FrameScale.PREDICTED:
            frame_var = float(samples.fields.get("frame_var", np.ones(1))[0])
        keep = np.nonzero(invertible if c.tangent_sigma > 0 else good)[0]
        cov = np.take(cov, keep, axis=1)
        if c.tangent_sigma > 0:
            cov = _add_tangent_covariance(cov, np.take(pairs.n_rows, keep, axis=1),
                                          c.tangent_sigma)
        W, ok = uweights.inv_rows(cov)  # the one inversion of the hot path
        if not ok.all():
            keep, W = keep[ok], W[:, ok]
        if len(keep) < 6:
            return None
        r_in, p_in, y_in = (np.take(a, keep, axis=1)
                            for a in (pairs.r_rows, pairs.p_rows, pairs.y_rows))
        # IRLS on the whitened (Mahalanobis) residual norm with a robust MAD scale
        # (``uncertainty.robust.information_norm``, in rows).
        Wr = uweights.matvec_rows(W, r_in)
        e = np.sqrt(np.maximum(r_in[0] * Wr[0] + r_in[1] * Wr[1] + r_in[2] * Wr[2], 0.0))
        if c.robust is not RobustKernel.NONE:
            scale = 1.4826 * np.median(e) + 1e-12
            w_rob = robust_weight(c.robust, e, c.robust_k * scale)
            W = W * w_rob
            Wr = Wr * w_rob
        return WeightedPairs(p_rows=p_in, y_rows=y_in, r_rows=r_in, info_rows=W,
                             info_r_rows=Wr, frame_var=frame_var)


def _pixel_fields(kf: Keyframe) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The per-pixel fields of ``kf.pred`` at its valid pixels (what ``Prediction.sample``
    gives there; dtypes kept, ``weights.prepare`` converts), plus one invalid stand-in row
    last, and the (H*W,) int64 row of each flat pixel index ``v W + u`` (the stand-in for
    invalid pixels, which association never pairs). Invalid pixels are a third of a
    typical frame: preparing them would be wasted."""
    pred = kf.pred
    n_pixels = kf.valid_flat.shape[0]
    pixels = np.flatnonzero(kf.valid_flat)
    n = len(pixels)
    row_of_pixel = np.full(n_pixels, n, dtype=np.int64)
    row_of_pixel[pixels] = np.arange(n)
    pixels = np.append(pixels, 0)  # the stand-in: pixel 0's values, flagged invalid
    valid = np.ones(n + 1, dtype=bool)
    valid[n] = False
    out = {"valid": valid, "points": np.take(kf.points_rows, pixels, axis=1).T}
    for name, tail in POINT_FIELDS.items():
        value = getattr(pred, name)
        if value is not None and name != "points":
            flat = np.asarray(value).reshape((n_pixels, int(np.prod(tail, dtype=int))))
            out[name] = np.take(flat, pixels, axis=0).reshape((n + 1,) + tail)
    if pred.frame_var is not None:
        out["frame_var"] = np.full(n + 1, float(pred.frame_var))
    return out, row_of_pixel


def _hessian_map() -> np.ndarray:
    """(36, 60) constant matrix of ``H = sum_k J_k^T W_k J_k`` with ``J_k = R [-[p_k]x, I]``.

    ``J_k^T W_k J_k = J'^T W' J'`` with ``W' = R^T W_k R`` and ``J' = [-[p]x, I]``, whose
    entries are linear in the monomials (1, x, y, z) of p. So every entry of H is a fixed
    combination of ``G[s, u] = sum_k W'_k[s] m_k[u]``: the 6 packed entries of W' times the
    10 monomials m = (1, x, y, z, xx, yy, zz, xy, xz, yz); ``H.ravel() = map @ G.ravel()``.
    """
    C = np.zeros((4, 3, 6))  # J'[a, i] = sum_m C[m, a, i] (1, x, y, z)[m]
    C[0, [0, 1, 2], [3, 4, 5]] = 1.0  # I
    for m, a, i, sign in ((3, 0, 1, 1), (2, 0, 2, -1), (3, 1, 0, -1), (1, 1, 2, 1),
                          (2, 2, 0, 1), (1, 2, 1, -1)):  # -[p]x = [[0, z, -y], [-z, 0, x], ...]
        C[m, a, i] = sign
    pack = {}
    for k, (a, b) in enumerate(niw.SYM3_ORDER):
        pack[a, b] = pack[b, a] = k
    mono = {}
    for k, (a, b) in enumerate(((0, 0), (0, 1), (0, 2), (0, 3), (1, 1), (2, 2), (3, 3),
                                (1, 2), (1, 3), (2, 3))):
        mono[a, b] = mono[b, a] = k
    out = np.zeros((6, 6, 6, 10))
    for m in range(4):
        for n in range(4):
            for a in range(3):
                for b in range(3):
                    out[:, :, pack[a, b], mono[m, n]] += np.outer(C[m, a], C[n, b])
    return out.reshape(36, 60)


_HESSIAN_MAP = _hessian_map()


def _solve(pairs: Association, weighed: WeightedPairs, R_i_j: np.ndarray,
           keep_corr: bool) -> LinearSystem:
    """Normal equations ``H = sum J^T W J``, ``b = sum J^T W r`` with ``J = R [-[p]x, I]``
    (GTSAM order [omega, v]) and their Gauss-Newton step ``xi = -(H + 1e-9 I)^-1 b``.

    From packed rows in one (9, K) @ (K, 10) product: the rows of ``W' = R^T W R`` and
    ``g = R^T W r`` against the monomials m of p; H is ``_HESSIAN_MAP`` of the W' part and
    ``b = [sum p x g, sum g]`` comes from the g part's first four monomials (1, x, y, z).
    """
    p, W = weighed.p_rows, weighed.info_rows
    n_in = p.shape[1]
    x, y, z = p
    mono = np.empty((10, n_in))
    mono[0] = 1.0
    mono[1:4] = p
    np.multiply(x, x, out=mono[4])
    np.multiply(y, y, out=mono[5])
    np.multiply(z, z, out=mono[6])
    np.multiply(x, y, out=mono[7])
    np.multiply(x, z, out=mono[8])
    np.multiply(y, z, out=mono[9])
    Z = np.empty((9, n_in))
    np.matmul(uweights.rotation_matrix_rows(R_i_j.T), W, out=Z[:6])  # W', frame j
    np.matmul(R_i_j.T, weighed.info_r_rows, out=Z[6:])  # g
    G = Z @ mono.T
    H = (_HESSIAN_MAP @ G[:6].ravel()).reshape(6, 6)
    B = G[6:, :4]  # B[c, 0] = sum g_c, B[c, 1 + a] = sum p_a g_c
    b = np.array([B[2, 2] - B[1, 3], B[0, 3] - B[2, 1], B[1, 1] - B[0, 2],
                  B[0, 0], B[1, 0], B[2, 0]])
    try:
        xi = -np.linalg.solve(H + 1e-9 * np.eye(6), b)
    except np.linalg.LinAlgError:
        xi = None
    corr = None
    if keep_corr:
        corr = Correspondences(p_j=np.ascontiguousarray(p.T),
                               q_i=np.ascontiguousarray((weighed.y_rows - weighed.r_rows).T),
                               sqrt_info=uweights.sqrt_information_rows(W))
    r = weighed.r_rows.ravel()
    return LinearSystem(H=H, b=b, xi=xi, n_inliers=n_in,
                        inlier_fraction=n_in / pairs.n_samples, overlap=pairs.overlap,
                        rmse=float(np.sqrt(np.dot(r, r) / n_in)), corr=corr,
                        frame_var=weighed.frame_var)


def with_prior(system: LinearSystem, T_i_j: np.ndarray, prior: MotionPrior
               ) -> np.ndarray | None:
    """Gauss-Newton step of the data plus a motion prior at ``T_i_j``.

    Minimises ``data_scale * data(T exp(xi)) + |Log(T_prior^-1 T exp(xi))|^2_info``; with
    ``e0 = Log(T_prior^-1 T)`` and the first-order ``Log(T_prior^-1 T exp(xi)) ~ e0 + xi``
    (right perturbation, small e0): ``xi = -(s H + P)^-1 (s b + P e0)``. None if singular.
    """
    e0 = se3_log(se3_inv(prior.T_i_j) @ T_i_j)
    s = prior.data_scale
    H = s * system.H + prior.info
    b = s * system.b + prior.info @ e0
    try:
        return -np.linalg.solve(H + 1e-9 * np.eye(6), b)
    except np.linalg.LinAlgError:
        return None


def _residual_frame_var(cov: np.ndarray, r: np.ndarray, n: np.ndarray,
                        good: np.ndarray) -> float:
    """The residual-based frame scale s^2 (``uncertainty.weights.residual_frame_var``) of
    pairs with pair covariance rows ``cov`` (6, K): residual rows ``r`` (3, K) along the
    keyframe normal rows ``n`` (3, K) against its modelled variance ``n^T cov n``."""
    cov, r, n = cov[:, good], r[:, good], n[:, good]
    var_n = uweights.quad_rows(cov, n)
    r_n = r[0] * n[0] + r[1] * n[1] + r[2] * n[2]
    return uweights.residual_frame_var(r_n, var_n)


def _det_adj_trace(cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(K,) determinants (``weights.det_rows``) and adjugate traces
    ``tr(adj C) = det(C) tr(C^-1)`` of packed rows (6, K)."""
    a, b, c, d, e, f = cov
    return uweights.det_rows(cov), (b * c - f * f) + (a * c - e * e) + (a * b - d * d)


def _information_invertible(det: np.ndarray, adj_trace: np.ndarray) -> np.ndarray:
    """(K,) bool: the information ``C^-1`` of a positive definite C (``_det_adj_trace``)
    passes ``inv_sym3``'s determinant guard itself, ``det(C^-1) > rel_tol (tr(C^-1) / 3)^3``,
    i.e. ``det(C)^2 > rel_tol (tr(adj C) / 3)^3`` (scale-free; no inversion)."""
    with np.errstate(invalid="ignore", over="ignore"):
        scale = adj_trace * (1.0 / 3.0)
        return (det > 0) & (det * det > uweights.INV_REL_TOL * scale**3)


def _add_tangent_covariance(cov: np.ndarray, n: np.ndarray, sigma: float) -> np.ndarray:
    """``cov + sigma^2 (I - n n^T)`` of packed covariance rows (6, K) (m^2) and unit normal
    rows (3, K): the association covariance in the keyframe surface's tangent plane."""
    s2 = sigma**2
    out = np.empty_like(cov)
    for k, (a, b) in enumerate(niw.SYM3_ORDER):
        out[k] = cov[k] + s2 * ((1.0 if a == b else 0.0) - n[a] * n[b])
    return out
