"""The Kinect v1 model of ``datasets.sensor_model`` against the published formulas it
cites (Nguyen, Izadi & Lovell, 3DIMPVT 2012, eqs. 1-2; Khoshelham & Elberink, Sensors 2012),
written out here independently, and the statistics of the simulated depth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from datasets.camera import TUM_DEFAULT_INTRINSICS
from datasets.errors import DatasetError
from datasets.sensor_model import (
    AXIAL_SIGMA_MODELS,
    KHOSHELHAM_AXIAL_COEFF,
    KINECT_BASELINE_M,
    KINECT_DISPARITY_STEP_PX,
    KINECT_FOCAL_PX,
    KINECT_IR_FOCAL_PX,
    KinectConfig,
    SurfaceRender,
    UnknownSensorModelError,
    axial_sigma_model,
    disparity_step_depth,
    khoshelham_axial_sigma,
    kinect_axial_sigma,
    kinect_lateral_sigma_px,
    simulate_kinect_depth,
)


def _nguyen_axial(z, theta):
    """Nguyen et al. 2012 eq. (2), metres."""
    return 0.0012 + 0.0019 * (z - 0.4) ** 2 + 0.0001 / np.sqrt(z) * theta**2 / (
        np.pi / 2 - theta) ** 2


# --------------------------------------------------------------------------- published numbers


def test_published_model_numbers():
    # Nguyen et al. 2012 eq. 2 at theta = 0, and the angle term's growth.
    assert kinect_axial_sigma(1.0) == pytest.approx(0.0012 + 0.0019 * 0.36)
    # At 80 deg: theta / (pi/2 - theta) = 8 exactly.
    assert kinect_axial_sigma(2.0, np.radians(80)) == pytest.approx(
        0.0012 + 0.0019 * 1.6**2 + 0.0001 / math.sqrt(2.0) * 64.0)
    np.testing.assert_allclose(kinect_axial_sigma(np.array([1.0, 3.0])),
                               [0.001884, 0.0012 + 0.0019 * 2.6**2])
    # Khoshelham & Elberink 2012: about 4 cm random error at the 5 m maximum range.
    assert khoshelham_axial_sigma(5.0) == pytest.approx(0.0356, abs=5e-4)
    assert kinect_lateral_sigma_px(0.0) == pytest.approx(0.8)
    # One 1/8-px disparity step at 2 m with f = 580 px, b = 7.5 cm: 4/(580*0.075)/8 m.
    assert disparity_step_depth(2.0) == pytest.approx(4.0 / (580 * 0.075) / 8)


def _surfaces(z, shape=(200, 250), **over) -> SurfaceRender:
    full = np.full(shape, z, np.float32)
    fields = dict(depth=full, cos_incidence=np.ones(shape, np.float32), depth_behind=full,
                  cos_behind=np.ones(shape, np.float32), projector_lit=np.ones(shape, bool),
                  ir_dropout_prob=np.zeros(shape, np.float32), glossy=np.zeros(shape, bool),
                  transparent=np.zeros(shape, bool))
    fields.update(over)
    return SurfaceRender(**fields)


@pytest.mark.parametrize("z", [0.8, 1.6, 2.4, 3.2, 4.0])
def test_fronto_parallel_plane_noise_matches_model_and_is_disparity_quantised(z):
    cfg = KinectConfig()
    d = simulate_kinect_depth(_surfaces(z), config=cfg, rng=np.random.default_rng(1))
    valid = d[d > 0].astype(np.float64)
    assert valid.size > 0.99 * d.size
    assert np.std(valid) == pytest.approx(kinect_axial_sigma(z), rel=0.08)
    assert abs(np.mean(valid) - z) < 0.2 * kinect_axial_sigma(z)
    steps = cfg.ir_focal_px * cfg.baseline_m / valid / cfg.disparity_step_px
    np.testing.assert_allclose(steps, np.rint(steps), atol=2e-3)


def test_sensor_holes_range_grazing_shadow_and_material_rates():
    cfg, rng = KinectConfig(), np.random.default_rng(2)
    for z in (0.3, 6.0):
        assert not simulate_kinect_depth(_surfaces(z), config=cfg, rng=rng).any()
    shape = (200, 250)
    grazing = np.full(shape, np.cos(np.radians(85)), np.float32)
    assert not simulate_kinect_depth(_surfaces(2.0, cos_incidence=grazing, cos_behind=grazing),
                                     config=cfg, rng=rng).any()
    shadow = np.zeros(shape, bool)
    assert not simulate_kinect_depth(_surfaces(2.0, projector_lit=shadow), config=cfg,
                                     rng=rng).any()
    dark = np.full(shape, 0.9, np.float32)
    d = simulate_kinect_depth(_surfaces(2.0, ir_dropout_prob=dark), config=cfg, rng=rng)
    assert (d > 0).mean() == pytest.approx(0.1, abs=0.02)
    glossy = np.ones(shape, bool)
    d = simulate_kinect_depth(_surfaces(2.0, glossy=glossy), config=cfg, rng=rng)
    corrupted = (d == 0) | (np.abs(d - 2.0) > 0.1)
    assert corrupted.mean() == pytest.approx(cfg.glossy_corrupt_prob, abs=0.03)
    # Glass at 1 m in front of a wall at 3 m (no flying pixels between the two returns).
    glass = _surfaces(1.0, depth_behind=np.full(shape, 3.0, np.float32),
                      transparent=np.ones(shape, bool))
    d = simulate_kinect_depth(glass, config=KinectConfig(flying_pixel_prob=0.0), rng=rng)
    assert np.mean(np.abs(d - 3.0) < 0.2) == pytest.approx(cfg.transparent_see_through_prob,
                                                           abs=0.03)
    assert np.mean(d == 0) == pytest.approx(cfg.transparent_hole_prob, abs=0.03)


def test_flying_pixels_lie_between_foreground_and_background():
    shape = (100, 100)
    z = np.full(shape, 3.0, np.float32)
    z[:, :50] = 1.0
    cfg = KinectConfig(lateral_noise=False)
    d = simulate_kinect_depth(_surfaces(0.0, shape, depth=z, depth_behind=z), config=cfg,
                              rng=np.random.default_rng(3))
    edge = d[:, 49:51]
    between = (edge > 1.1) & (edge < 2.9)
    assert 0.2 < between.mean() < 0.8
    assert not ((d[:, :45] > 1.1) & (d[:, :45] < 2.9)).any()


def test_unknown_noise_model_lists_valid_names():
    with pytest.raises(UnknownSensorModelError, match="khoshelham2012, nguyen2012"):
        KinectConfig(axial_model="kinect2")


# --------------------------------------------------------------------------- formulas


def test_axial_sigma_is_the_published_formula_on_a_grid():
    z, theta = np.meshgrid(np.linspace(0.5, 4.5, 9), np.radians([0, 10, 30, 50, 70, 85]))
    np.testing.assert_allclose(kinect_axial_sigma(z, theta), _nguyen_axial(z, theta),
                               rtol=1e-12)
    np.testing.assert_allclose(khoshelham_axial_sigma(z, theta), 1.425e-3 * z**2, rtol=1e-12)
    np.testing.assert_allclose(kinect_lateral_sigma_px(theta),
                               0.8 + 0.035 * theta / (np.pi / 2 - theta), rtol=1e-12)
    assert KHOSHELHAM_AXIAL_COEFF == 1.425e-3


def test_scalar_in_gives_float_out_and_float32_stays_float32():
    assert isinstance(kinect_axial_sigma(2.0), float)
    assert isinstance(khoshelham_axial_sigma(2.0), float)
    assert isinstance(disparity_step_depth(2.0), float)
    z32 = np.array([1.0, 2.0], np.float32)
    assert kinect_axial_sigma(z32).dtype == np.float32
    assert kinect_lateral_sigma_px(z32 * 0.1).dtype == np.float32
    assert kinect_axial_sigma(np.array([1.0, 2.0])).dtype == np.float64


def test_grazing_angles_are_clipped_below_ninety_degrees():
    # theta >= pi/2 would divide by zero: it is evaluated at pi/2 - 1e-3 instead.
    edge = _nguyen_axial(2.0, np.pi / 2 - 1e-3)
    assert kinect_axial_sigma(2.0, np.pi / 2) == pytest.approx(edge, rel=1e-12)
    assert kinect_axial_sigma(2.0, 3.0) == pytest.approx(edge, rel=1e-12)
    assert kinect_axial_sigma(2.0, -0.5) == pytest.approx(_nguyen_axial(2.0, 0.0))
    assert np.isfinite(kinect_lateral_sigma_px(np.pi / 2))


def test_noise_grows_with_depth_and_incidence():
    z = np.linspace(0.4, 5.0, 200)
    theta = np.radians(np.linspace(0.0, 85.0, 200))
    assert np.all(np.diff(kinect_axial_sigma(z)) > 0)  # the model's minimum is at 0.4 m
    assert np.all(np.diff(kinect_axial_sigma(2.0, theta)) > 0)
    assert np.all(np.diff(khoshelham_axial_sigma(z)) > 0)
    assert np.all(np.diff(kinect_lateral_sigma_px(theta)) > 0)
    assert np.all(np.diff(disparity_step_depth(z)) > 0)


@pytest.mark.parametrize("z", [0.6, 1.5, 3.0, 4.5])
def test_disparity_step_is_the_gap_between_neighbouring_disparity_levels(z):
    """d = f b / z is measured in steps q; the depths of levels n and n + 1 around z differ
    by z^2 q / (f b) to first order (the gap is exactly fb/(q n) - fb/(q (n + 1)))."""
    fb = KINECT_IR_FOCAL_PX * KINECT_BASELINE_M
    q = KINECT_DISPARITY_STEP_PX
    n = math.floor(fb / z / q)
    gap = fb / (q * n) - fb / (q * (n + 1))
    assert disparity_step_depth(z) == pytest.approx(gap, rel=2 * q * z / fb + 1e-3)
    # Quadratic in depth, inverse in focal length and baseline, linear in the step.
    assert disparity_step_depth(2 * z) == pytest.approx(4 * disparity_step_depth(z))
    assert disparity_step_depth(z, focal_px=2 * KINECT_IR_FOCAL_PX, baseline_m=0.05,
                                step_px=0.25) == pytest.approx(
        z**2 * 0.25 / (2 * KINECT_IR_FOCAL_PX * 0.05))


def test_constants_are_the_published_device_values():
    assert (KINECT_BASELINE_M, KINECT_IR_FOCAL_PX, KINECT_DISPARITY_STEP_PX) == (
        0.075, 580.0, 0.125)
    # The covariance side's focal length is the registered colour camera's (TUM default).
    assert KINECT_FOCAL_PX == TUM_DEFAULT_INTRINSICS.fx == 525.0
    cfg = KinectConfig()
    assert (cfg.ir_focal_px, cfg.baseline_m, cfg.disparity_step_px) == (
        KINECT_IR_FOCAL_PX, KINECT_BASELINE_M, KINECT_DISPARITY_STEP_PX)


def test_measured_sigma_follows_the_configured_model():
    assert KinectConfig().measured_sigma(2.0, 0.3) == pytest.approx(_nguyen_axial(2.0, 0.3))
    assert KinectConfig(axial_model="khoshelham2012").measured_sigma(2.0) == pytest.approx(
        1.425e-3 * 4.0)
    assert axial_sigma_model("nguyen2012") is kinect_axial_sigma
    assert set(AXIAL_SIGMA_MODELS) == {"nguyen2012", "khoshelham2012"}
    with pytest.raises(UnknownSensorModelError) as info:
        axial_sigma_model("kinect2")
    assert isinstance(info.value, DatasetError) and isinstance(info.value, KeyError)
    assert str(info.value).startswith("unknown axial noise model 'kinect2'")  # not quoted


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("options, field", [
    ({"min_range_m": 2.0, "max_range_m": 1.0}, "min_range_m"),
    ({"min_range_m": 0.0}, "min_range_m"),
    ({"grazing_start_deg": 85.0, "grazing_full_deg": 80.0}, "grazing_start_deg"),
    ({"grazing_full_deg": 95.0}, "grazing_full_deg"),
    ({"ir_focal_px": 0.0}, "ir_focal_px"),
    ({"baseline_m": -0.075}, "baseline_m"),
    ({"disparity_step_px": 0.0}, "disparity_step_px"),
    ({"transparent_see_through_prob": 0.9, "transparent_hole_prob": 0.2},
     "transparent_see_through_prob"),
    ({"dropout_block_px": 0}, "dropout_block_px"),
    ({"max_lateral_shift_px": -1}, "max_lateral_shift_px"),
])
def test_bad_config_is_a_dataset_error_naming_the_field(options, field):
    with pytest.raises(DatasetError, match=field):
        KinectConfig(**options)


def test_surface_render_shapes_must_agree_and_be_2d():
    with pytest.raises(DatasetError, match=r"SurfaceRender\.glossy: expected shape \(200, 250\)"):
        _surfaces(2.0, glossy=np.zeros((200, 249), bool))
    flat = np.ones(10, np.float32)
    with pytest.raises(DatasetError, match=r"SurfaceRender\.depth: expected \(H, W\)"):
        SurfaceRender(flat, flat, flat, flat, flat > 0, flat * 0, flat < 0, flat < 0)


def test_simulation_is_float32_deterministic_in_the_generator_and_zero_without_surface():
    surfaces = _surfaces(2.0, shape=(40, 50))
    a = simulate_kinect_depth(surfaces, config=KinectConfig(), rng=np.random.default_rng(7))
    b = simulate_kinect_depth(surfaces, config=KinectConfig(), rng=np.random.default_rng(7))
    c = simulate_kinect_depth(surfaces, config=KinectConfig(), rng=np.random.default_rng(8))
    assert a.dtype == np.float32 and a.shape == (40, 50)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    nothing = _surfaces(np.inf, shape=(40, 50))
    assert not simulate_kinect_depth(nothing, config=KinectConfig(),
                                     rng=np.random.default_rng(7)).any()
