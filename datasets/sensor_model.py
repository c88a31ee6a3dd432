"""A Kinect v1 (structured-light) depth sensor model: ground-truth surfaces in, depth out.

Pure numpy; no I/O. The renderer (``datasets.synthetic_scene``) says what each pixel's
ray hits (:class:`SurfaceRender`); :func:`simulate_kinect_depth` turns that into the
depth image a Kinect would return, with the effects documented for the device:

- axial noise that grows with depth and incidence angle, Nguyen, Izadi & Lovell,
  "Modeling Kinect sensor noise for improved 3D reconstruction and tracking", 3DIMPVT
  2012, eq. (2): ``sigma_z = 0.0012 + 0.0019 (z - 0.4)^2 + 0.0001 / sqrt(z) *
  theta^2 / (pi/2 - theta)^2`` metres (z in metres, theta the incidence angle in rad);
  the alternative ``sigma_z = 1.425e-3 z^2`` of Khoshelham & Elberink, "Accuracy and
  resolution of Kinect depth data for indoor mapping applications", Sensors 2012, is
  available by name;
- lateral noise, a pixel shift with ``sigma_L = 0.8 + 0.035 theta / (pi/2 - theta)``
  pixels (Nguyen et al. 2012, eq. (1), for the 640 x 480 image);
- disparity quantisation: the device measures disparity ``d = f b / z`` in steps of 1/8
  pixel (f ~ 580 px, baseline b = 7.5 cm; Khoshelham & Elberink 2012, sec. 2), so depth
  steps grow as ``z^2 / (8 f b)``;
- missing depth at grazing incidence, outside the working range, on IR-absorbing
  (dark) materials, in projector shadows, and on transparent surfaces; spurious depth on
  glossy surfaces near their specular highlight; flying pixels at depth edges.

The Gaussian noise is added in disparity space with the quantisation's own variance
(``step^2 / 12``, Sheppard) taken out, so the measured depth's standard deviation matches
the published model (which was fitted to quantised device output).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from datasets.camera import TUM_DEFAULT_INTRINSICS
from datasets.errors import DatasetError

logger = logging.getLogger(__name__)

# The one source of the Kinect v1 constants: the simulator below, the sensor noise
# covariance of ``uncertainty.weights`` and the ``sensor`` predictor read them from here.
KINECT_BASELINE_M = 0.075  # IR projector to IR camera, metres (Khoshelham & Elberink 2012)
KINECT_IR_FOCAL_PX = 580.0  # IR camera focal length, pixels of the 640-wide image
KINECT_DISPARITY_STEP_PX = 1.0 / 8.0  # disparity resolution, pixels
KHOSHELHAM_AXIAL_COEFF = 1.425e-3  # 1/m: sigma_z = c z^2 (Khoshelham & Elberink 2012, eq. 9)
# Defaults of the Gaussian point covariance the SLAM side assumes for this sensor
# (``uncertainty.weights.sensor_covariance``): axial ``KHOSHELHAM_AXIAL_COEFF z^2`` with a
# floor, lateral the pixel noise back-projected with the registered depth's focal length.
KINECT_AXIAL_FLOOR_M = 1e-3  # added in quadrature so near points are not over-trusted
KINECT_LATERAL_SIGMA_PX = 0.5  # matching / quantisation noise of a depth pixel
KINECT_FOCAL_PX = TUM_DEFAULT_INTRINSICS.fx  # 525 px: depth registered to the colour camera


class UnknownSensorModelError(DatasetError, KeyError):
    """An axial-noise model name that is not registered; the message lists the valid ones."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])


def _as_float(x) -> np.ndarray | float:
    """float32 arrays stay float32 (images); Python scalars stay Python floats, so that
    they do not promote a float32 partner (NEP 50); anything else becomes float64."""
    if isinstance(x, (int, float)):
        return float(x)
    x = np.asarray(x)
    return x if x.dtype == np.float32 else x.astype(np.float64)


def _clip_theta(theta):
    """Incidence angle clipped to [0, pi/2 - 1e-3] rad (the models divide by pi/2 - theta)."""
    theta = _as_float(theta)
    if isinstance(theta, float):
        return min(max(theta, 0.0), np.pi / 2 - 1e-3)
    return np.clip(theta, 0.0, np.pi / 2 - 1e-3)


def kinect_axial_sigma(z, theta=0.0):
    """Axial (along-ray depth) standard deviation of a Kinect v1, Nguyen et al. 2012 eq. (2).

    Args:
        z: depth, metres (array-like or float), the model's range is about 0.5-3.5 m.
        theta: incidence angle between the ray and the surface normal, radians, in
            [0, pi/2); broadcast against ``z``.

    Returns:
        sigma_z in metres with the broadcast shape of ``z`` and ``theta``: float32 for
        float32 arrays, else float64 (a Python float for scalar inputs).

    Example:
        >>> round(kinect_axial_sigma(2.0), 6)  # 0.0012 + 0.0019 * 1.6**2
        0.006064
    """
    z, theta = np.asarray(_as_float(z)), _clip_theta(theta)
    grazing = theta**2 / (np.pi / 2 - theta) ** 2
    sigma = 0.0012 + 0.0019 * (z - 0.4) ** 2 + 0.0001 / np.sqrt(np.maximum(z, 1e-6)) * grazing
    return float(sigma) if sigma.ndim == 0 else sigma


def khoshelham_axial_sigma(z, theta=0.0):
    """Axial standard deviation ``1.425e-3 z^2`` m of Khoshelham & Elberink 2012 (eq. 9).

    ``theta`` is accepted for a common signature and ignored (the model has no angle term).
    """
    z = np.asarray(z, dtype=np.float64)
    sigma = KHOSHELHAM_AXIAL_COEFF * z**2 + 0.0 * np.asarray(theta, dtype=np.float64)
    return float(sigma) if sigma.ndim == 0 else sigma


def kinect_lateral_sigma_px(theta):
    """Lateral (image-plane) standard deviation in pixels of a 640 x 480 Kinect image.

    Nguyen et al. 2012 eq. (1): ``sigma_L = 0.8 + 0.035 theta / (pi/2 - theta)`` px,
    theta in radians (their fit is for 10-60 degrees; it is used here up to the grazing
    cut-off).
    """
    theta = _clip_theta(theta)
    sigma = 0.8 + 0.035 * theta / (np.pi / 2 - theta)
    return float(sigma) if np.ndim(sigma) == 0 else sigma


def disparity_step_depth(z, *, focal_px=KINECT_IR_FOCAL_PX, baseline_m=KINECT_BASELINE_M,
                         step_px=KINECT_DISPARITY_STEP_PX):
    """Depth step (metres) of one disparity quantum at depth ``z``: ``z^2 step / (f b)``."""
    z = np.asarray(z, dtype=np.float64)
    out = z**2 * step_px / (focal_px * baseline_m)
    return float(out) if out.ndim == 0 else out


AXIAL_SIGMA_MODELS: dict[str, Callable] = {
    "nguyen2012": kinect_axial_sigma,
    "khoshelham2012": khoshelham_axial_sigma,
}


def axial_sigma_model(name: str) -> Callable:
    """The axial-noise function registered as ``name`` (see ``AXIAL_SIGMA_MODELS``)."""
    try:
        return AXIAL_SIGMA_MODELS[name]
    except KeyError:
        valid = ", ".join(sorted(AXIAL_SIGMA_MODELS))
        raise UnknownSensorModelError(
            f"unknown axial noise model {name!r}; valid names: {valid}"
        ) from None


@dataclass(frozen=True)
class KinectConfig:
    """Parameters of the simulated Kinect v1. Angles in degrees, lengths in metres.

    Probabilities are per pixel. Defaults follow the papers cited in the module docstring
    where they give a number; the failure rates of materials are chosen to look like
    Kinect v1 footage (the papers do not quantify them).
    """

    axial_model: str = "nguyen2012"  # key of AXIAL_SIGMA_MODELS
    ir_focal_px: float = KINECT_IR_FOCAL_PX
    baseline_m: float = KINECT_BASELINE_M
    disparity_step_px: float = KINECT_DISPARITY_STEP_PX
    min_range_m: float = 0.5
    max_range_m: float = 5.0
    lateral_noise: bool = True
    max_lateral_shift_px: int = 3  # clip of the lateral shift (in 640-wide pixels)
    grazing_start_deg: float = 72.0  # dropout probability ramps from 0 here ...
    grazing_full_deg: float = 80.0  # ... to 1 here
    dropout_block_px: int = 2  # IR-absorption holes come in square blocks of this size
    glossy_lobe_exponent: float = 60.0  # cos(theta)^n: projector highlight on glossy surfaces
    glossy_corrupt_prob: float = 0.9  # at the highlight's peak
    glossy_wrong_depth_fraction: float = 0.5  # of corrupted pixels; the rest are holes
    transparent_see_through_prob: float = 0.75  # sensor returns the surface behind
    transparent_hole_prob: float = 0.2  # no return; otherwise the transparent surface
    edge_jump_abs_m: float = 0.04  # a depth edge: neighbour jump > abs + rel * z
    edge_jump_rel: float = 0.03
    flying_pixel_prob: float = 0.5  # on an edge pixel: depth mixes the two sides

    def __post_init__(self) -> None:
        axial_sigma_model(self.axial_model)
        if not 0.0 < self.min_range_m < self.max_range_m:
            raise DatasetError(
                f"KinectConfig: need 0 < min_range_m < max_range_m, got "
                f"{self.min_range_m} and {self.max_range_m}"
            )
        if not 0.0 < self.grazing_start_deg <= self.grazing_full_deg <= 90.0:
            raise DatasetError(
                "KinectConfig: need 0 < grazing_start_deg <= grazing_full_deg <= 90, got "
                f"{self.grazing_start_deg} and {self.grazing_full_deg}"
            )
        for name in ("ir_focal_px", "baseline_m", "disparity_step_px"):
            if getattr(self, name) <= 0.0:
                raise DatasetError(f"KinectConfig: {name} must be > 0, got {getattr(self, name)}")
        if self.transparent_see_through_prob + self.transparent_hole_prob > 1.0:
            raise DatasetError(
                "KinectConfig: transparent_see_through_prob + transparent_hole_prob must be "
                f"<= 1, got {self.transparent_see_through_prob} + {self.transparent_hole_prob}"
            )
        if self.dropout_block_px < 1 or self.max_lateral_shift_px < 0:
            raise DatasetError(
                "KinectConfig: dropout_block_px must be >= 1 and max_lateral_shift_px >= 0, "
                f"got {self.dropout_block_px} and {self.max_lateral_shift_px}"
            )

    def measured_sigma(self, z, theta=0.0):
        """Standard deviation (m) of measured depth the simulation targets at (z, theta)."""
        return axial_sigma_model(self.axial_model)(z, theta)


@dataclass(frozen=True)
class SurfaceRender:
    """What each ray of the depth camera hits; every field is (H, W).

    Attributes:
        depth: float32 metres along the optical axis to the first surface, transparent
            ones included (the ground-truth depth); ``inf`` where nothing is hit.
        cos_incidence: float32 |cos| of the angle between the ray and that surface's normal.
        depth_behind: float32 metres to the first *opaque* surface (equals ``depth`` on
            opaque pixels): what the IR sensor sees through a transparent surface.
        cos_behind: float32, incidence cosine of that opaque surface.
        projector_lit: bool, the opaque surface point is visible from the IR projector.
        ir_dropout_prob: float32 in [0, 1], probability of no IR return from the opaque
            surface's material (dark, IR-absorbing materials are near 1).
        glossy: bool, the opaque surface is glossy (specular IR reflection).
        transparent: bool, the first surface is transparent.
    """

    depth: np.ndarray
    cos_incidence: np.ndarray
    depth_behind: np.ndarray
    cos_behind: np.ndarray
    projector_lit: np.ndarray
    ir_dropout_prob: np.ndarray
    glossy: np.ndarray
    transparent: np.ndarray

    def __post_init__(self) -> None:
        shape = np.shape(self.depth)
        for name in ("cos_incidence", "depth_behind", "cos_behind", "projector_lit",
                     "ir_dropout_prob", "glossy", "transparent"):
            if np.shape(getattr(self, name)) != shape:
                raise DatasetError(
                    f"SurfaceRender.{name}: expected shape {shape} like depth, "
                    f"got {np.shape(getattr(self, name))}"
                )
        if len(shape) != 2:
            raise DatasetError(f"SurfaceRender.depth: expected (H, W), got shape {shape}")


def _block_uniform(rng: np.random.Generator, shape: tuple[int, int], block: int) -> np.ndarray:
    """Uniform [0, 1) noise constant over ``block`` x ``block`` pixel squares."""
    h, w = shape
    coarse = rng.random((-(-h // block), -(-w // block)), dtype=np.float32)
    return np.repeat(np.repeat(coarse, block, axis=0), block, axis=1)[:h, :w]


def _flying_pixels(z: np.ndarray, config: KinectConfig, rng: np.random.Generator) -> np.ndarray:
    """Mix depths across depth edges: on an edge pixel ``z -> z + u (z_nb - z)``, u ~ U(0, 1).

    ``z_nb`` is the 4-neighbour with the largest jump; an edge is a jump larger than
    ``edge_jump_abs_m + edge_jump_rel z``. ``z`` is (H, W) float32 with 0 for no surface.
    """
    zp = np.pad(z, 1, mode="edge")
    best = np.zeros_like(z)
    for nb in (zp[1:-1, 2:], zp[1:-1, :-2], zp[2:, 1:-1], zp[:-2, 1:-1]):
        cand = nb - z
        np.copyto(best, cand, where=(np.abs(cand) > np.abs(best)) & (nb > 0.0))
    edge = (np.abs(best) > config.edge_jump_abs_m + config.edge_jump_rel * z) & (z > 0.0)
    u = rng.random(z.shape, dtype=np.float32)
    # One uniform decides (u < p) and, rescaled, the mixing weight: both stay U(0, 1).
    fly = edge & (u < config.flying_pixel_prob)
    weight = u / np.float32(max(config.flying_pixel_prob, 1e-9))
    return np.where(fly, z + weight * best, z)


def simulate_kinect_depth(
    surfaces: SurfaceRender,
    *,
    config: KinectConfig,
    rng: np.random.Generator,
    pixel_scale: float = 1.0,
) -> np.ndarray:
    """Depth image a Kinect v1 returns for the rendered surfaces.

    Order of effects: what the IR camera ranges (glass: the surface behind, a hole, or the
    glass), lateral pixel shift, flying pixels at edges, axial noise and disparity
    quantisation, then holes (glossy highlight, grazing angle, IR absorption, projector
    shadow, range).

    Args:
        surfaces: per-pixel render of the depth camera's rays (see :class:`SurfaceRender`).
        config: sensor parameters.
        rng: source of all randomness (one generator per frame keeps frames independent).
        pixel_scale: image width / 640; lateral noise (given in pixels of the 640-wide
            device image) is scaled by it.

    Returns:
        (H, W) float32 depth in metres along the optical axis; 0 where the sensor returns
        nothing.
    """
    h, w = surfaces.depth.shape
    n = h * w
    transparent = surfaces.transparent.ravel().astype(bool)
    u_tr = rng.random(n, dtype=np.float32)
    see_through = transparent & (u_tr < config.transparent_see_through_prob)
    hole = transparent & ~see_through & (
        u_tr < config.transparent_see_through_prob + config.transparent_hole_prob
    )
    # The IR camera ranges the opaque surface behind, unless the glass itself returns the
    # pattern (transparent, neither seen through nor a hole).
    glass_return = transparent & ~see_through & ~hole
    z = np.where(glass_return, surfaces.depth.ravel(), surfaces.depth_behind.ravel())
    cos = np.where(glass_return, surfaces.cos_incidence.ravel(), surfaces.cos_behind.ravel())
    lit = surfaces.projector_lit.ravel() | glass_return
    dropout_p = np.where(glass_return, 0.0, surfaces.ir_dropout_prob.ravel())
    glossy = surfaces.glossy.ravel() & ~glass_return
    z = np.where(np.isfinite(z), z, 0.0).astype(np.float32)
    cos = np.clip(cos, 0.0, 1.0).astype(np.float32)
    theta = np.arccos(cos)

    if config.lateral_noise:
        sigma_l = (kinect_lateral_sigma_px(theta) * pixel_scale).astype(np.float32)
        max_shift = max(1, round(config.max_lateral_shift_px * pixel_scale))
        shift = rng.standard_normal((2, n), dtype=np.float32) * sigma_l
        shift = np.clip(np.rint(shift), -max_shift, max_shift).astype(np.int64)
        rows = np.clip(np.arange(n) // w + shift[0], 0, h - 1)
        cols = np.clip(np.arange(n) % w + shift[1], 0, w - 1)
        src = rows * w + cols
        z, cos, theta, lit = z[src], cos[src], theta[src], lit[src]
        dropout_p, glossy, hole = dropout_p[src], glossy[src], hole[src]

    z = _flying_pixels(z.reshape(h, w), config, rng).ravel()
    ranged = z > 0.0
    z_safe = np.where(ranged, z, np.float32(1.0))

    # Axial noise in disparity space, with the quantisation's share of variance removed.
    fb = np.float32(config.ir_focal_px * config.baseline_m)
    q = np.float32(config.disparity_step_px)
    disparity = fb / z_safe
    sigma_d = config.measured_sigma(z_safe, theta).astype(np.float32) * disparity / z_safe
    sigma_n = np.sqrt(np.maximum(sigma_d * sigma_d - q * q / 12.0, 0.0))
    disparity += rng.standard_normal(n, dtype=np.float32) * sigma_n
    measured = fb / (np.maximum(np.rint(disparity / q), 1.0) * q)

    # Glossy surfaces: the projector's specular highlight saturates or misleads the camera.
    u = rng.random((3, n), dtype=np.float32)
    p_corrupt = np.float32(config.glossy_corrupt_prob) * cos ** np.float32(
        config.glossy_lobe_exponent)
    corrupt = glossy & (u[0] < p_corrupt)
    wrong = corrupt & (u[0] < p_corrupt * np.float32(config.glossy_wrong_depth_fraction))
    lo = np.float32(config.min_range_m)
    measured = np.where(wrong, lo + u[1] * np.maximum(z_safe - lo, 0.0), measured)
    hole |= corrupt & ~wrong

    start, full = np.deg2rad([config.grazing_start_deg, config.grazing_full_deg])
    p_grazing = np.clip((theta - start) / max(full - start, 1e-9), 0.0, 1.0)
    hole |= u[2] < p_grazing
    hole |= _block_uniform(rng, (h, w), config.dropout_block_px).ravel() < dropout_p
    hole |= ~lit | ~ranged
    hole |= (measured < config.min_range_m) | (measured > config.max_range_m)
    measured[hole] = 0.0
    return measured.reshape(h, w).astype(np.float32, copy=False)


__all__ = [
    "AXIAL_SIGMA_MODELS",
    "KHOSHELHAM_AXIAL_COEFF",
    "KINECT_AXIAL_FLOOR_M",
    "KINECT_BASELINE_M",
    "KINECT_DISPARITY_STEP_PX",
    "KINECT_FOCAL_PX",
    "KINECT_IR_FOCAL_PX",
    "KINECT_LATERAL_SIGMA_PX",
    "KinectConfig",
    "SurfaceRender",
    "UnknownSensorModelError",
    "axial_sigma_model",
    "disparity_step_depth",
    "khoshelham_axial_sigma",
    "kinect_axial_sigma",
    "kinect_lateral_sigma_px",
    "simulate_kinect_depth",
]
