"""Every field of the pipeline config dataclasses is checked where the config is built."""

from __future__ import annotations

import dataclasses
import math

import pytest

from slam import config as slam_config
from slam.backend import FACTOR_KINDS, BackendConfig
from slam.config import (
    STAMP_CLOCKS,
    ConfigError,
    LoopConfig,
    PipelineConfig,
    config_from_dict,
    load_config,
)
from slam.errors import ConfigError as ErrorsConfigError
from slam.errors import ConfigNameError, SlamError
from slam.frontend import (
    HOLE_FILL_MODES,
    ROBUST_KERNELS,
    SPARSE_MODES,
    FrontendConfig,
    TrackingLevel,
)
from uncertainty import weights as uweights
from uncertainty.errors import UnknownNameError

NAN, INF = math.nan, math.inf
LEVEL = TrackingLevel(stride=4, max_dist=0.1, iterations=2)


def test_config_error_is_one_class_and_a_slam_error():
    assert ConfigError is ErrorsConfigError and slam_config.ConfigError is ConfigError
    assert issubclass(ConfigError, SlamError)
    assert issubclass(ConfigNameError, ConfigError) and issubclass(ConfigNameError, ValueError)


def test_defaults_and_legitimate_unusual_values_construct():
    PipelineConfig(), FrontendConfig(), BackendConfig(), LoopConfig()
    assert PipelineConfig().backend.info_scale == 0.034  # defaults untouched
    FrontendConfig(scheme="uniform", tangent_sigma=0.0, info_sigma_ref=0.0, min_inliers=50,
                   sparse="off", robust="none", levels=(TrackingLevel(16, 0.2, 4),))
    FrontendConfig(tangent_sigma=1, min_inlier_fraction=1, kf_min_overlap=0.0)  # ints ok
    FrontendConfig(scheme="uniform", scheme_options=(("sigma0", 0.05),))
    # An option of another scheme: run_tum.py --schemes niw_full with a config file of
    # {frontend: {scheme_options: {sigma_floor: X}}} over the default scheme (with_scheme).
    FrontendConfig(scheme="sensor", scheme_options=(("sigma_floor", 0.01),))
    BackendConfig(loop_robust=None, point_robust=None, isam_extra_iterations=0,
                  lm_relative_error_tol=0.0)
    LoopConfig(enabled=False, min_gap=2, max_dist=1.0, min_matches=0)
    PipelineConfig(prefetch=0, stamp="rgb", covariances=True)
    for kinds in (HOLE_FILL_MODES, ROBUST_KERNELS, SPARSE_MODES):
        assert isinstance(kinds, tuple)


def _raises(cls, field, value, **extra):
    with pytest.raises(ConfigError) as info:
        cls(**{field: value}, **extra)
    message = str(info.value)
    assert message.startswith(f"{cls.__name__}.{field}"), message
    assert "\n" not in message
    return message


@pytest.mark.parametrize("field, value", [
    ("stride", 0), ("stride", 2.0), ("stride", True), ("stride", "4"),
    ("max_dist", 0.0), ("max_dist", -0.1), ("max_dist", NAN), ("max_dist", INF),
    ("max_dist", "0.1"), ("iterations", 0), ("iterations", -1), ("iterations", 1.5),
])
def test_tracking_level_rejects(field, value):
    kwargs = {"stride": 4, "max_dist": 0.1, "iterations": 2}
    del kwargs[field]
    _raises(TrackingLevel, field, value, **kwargs)


@pytest.mark.parametrize("field, value", [
    ("scheme", "no_such_scheme"), ("scheme", None), ("scheme", 3),
    ("scheme_options", {"sigma0": 0.1}), ("scheme_options", (("no_option", 1),)),
    ("scheme_options", (("axial_floor", -1.0),)), ("scheme_options", (("f", NAN),)),
    ("levels", ()), ("levels", [LEVEL]), ("levels", (LEVEL, (4, 0.1, 2))), ("levels", None),
    ("max_normal_angle_deg", 0.0), ("max_normal_angle_deg", 181.0),
    ("max_normal_angle_deg", NAN), ("interpolate", 1), ("interpolate", "yes"),
    ("interp_max_jump", -0.01), ("interp_max_jump", INF),
    ("tangent_sigma", NAN), ("tangent_sigma", INF), ("tangent_sigma", -0.1),
    ("tangent_sigma", "0.1"), ("tangent_sigma", True),
    ("info_sigma_ref", -1e-3), ("info_sigma_ref", NAN),
    ("hole_fills", "fill"), ("hole_fills", None),
    ("robust", "tukey"), ("robust", None), ("robust_k", 0.0), ("robust_k", NAN),
    ("min_depth", -0.1), ("min_depth", NAN),
    ("min_inliers", 0), ("min_inliers", 150.0), ("min_inlier_fraction", 1.5),
    ("min_inlier_fraction", -0.1), ("min_inlier_fraction", NAN),
    ("max_condition", 0.5), ("max_condition", INF), ("convergence_eps", -1e-5),
    ("convergence_eps", NAN), ("kf_min_overlap", 1.01), ("kf_min_overlap", NAN),
    ("kf_max_translation", -0.1), ("kf_max_translation", INF),
    ("kf_max_rotation_deg", -1.0), ("kf_max_rotation_deg", NAN),
    ("orb_features", 0), ("orb_features", 500.5), ("pnp_reprojection_px", 0.0),
    ("pnp_reprojection_px", NAN), ("pnp_min_inliers", 0), ("pnp_min_inliers", "25"),
    ("sparse", "sometimes"), ("sparse", False),
    ("sparse_trigger_m", -0.01), ("sparse_trigger_m", NAN), ("sparse_trigger_deg", INF),
    ("sparse_disagreement_m", -1.0), ("sparse_disagreement_deg", NAN),
])
def test_frontend_config_rejects(field, value):
    _raises(FrontendConfig, field, value)


@pytest.mark.parametrize("field, value", [
    ("factor", "sparse"), ("factor", None), ("loop_robust", "tukey"), ("loop_robust", 1),
    ("point_robust", "l2"), ("loop_robust_k", 0.0), ("loop_robust_k", NAN),
    ("point_robust_k", -1.0), ("point_robust_k", INF), ("info_scale", 0.0),
    ("info_scale", NAN), ("info_scale", "1"), ("isam_relinearize_threshold", 0.0),
    ("isam_relinearize_threshold", INF), ("relinearize_skip", 0), ("relinearize_skip", 1.0),
    ("isam_extra_iterations", -1), ("isam_extra_iterations", 2.5), ("final_batch", "true"),
    ("final_batch", 0), ("lm_max_iterations", 0), ("lm_max_iterations", True),
    ("lm_relative_error_tol", -1e-10), ("lm_relative_error_tol", NAN),
    ("prior_sigmas", (1e-6,)), ("prior_sigmas", (1e-6, 0.0)), ("prior_sigmas", (NAN, 1e-6)),
    ("prior_sigmas", [1e-6, 1e-6]), ("prior_sigmas", (1e-6, "1e-6")),
    ("max_points_per_edge", 0), ("max_points_per_edge", 2000.0),
])
def test_backend_config_rejects(field, value):
    _raises(BackendConfig, field, value)


@pytest.mark.parametrize("field, value", [
    ("enabled", "yes"), ("enabled", 1), ("max_dist", 0.0), ("max_dist", NAN),
    ("max_angle_deg", 0.0), ("max_angle_deg", 200.0), ("max_angle_deg", INF),
    ("min_gap", 0), ("min_gap", 6.0), ("every", 0), ("every", None), ("max_candidates", 0),
    ("min_matches", -1), ("min_matches", 40.5), ("min_inlier_fraction", 2.0),
    ("min_inlier_fraction", NAN), ("max_rmse", 0.0), ("max_rmse", -0.03), ("max_rmse", NAN),
    ("levels", ()), ("levels", [LEVEL]), ("levels", ("coarse",)),
])
def test_loop_config_rejects(field, value):
    _raises(LoopConfig, field, value)


@pytest.mark.parametrize("field, value", [
    ("frontend", None), ("frontend", {"scheme": "uniform"}), ("backend", FrontendConfig()),
    ("loops", None), ("lost_sigma_rot", 0.0), ("lost_sigma_rot", NAN),
    ("lost_sigma_trans", -0.05), ("lost_sigma_trans", INF), ("track_memory", "no"),
    ("stamp", "exposure"), ("stamp", None), ("prefetch", -1), ("prefetch", 2.0),
    ("prefetch", True), ("covariances", None),
])
def test_pipeline_config_rejects(field, value):
    _raises(PipelineConfig, field, value)


def test_message_names_value_and_rule():
    assert _raises(FrontendConfig, "tangent_sigma", NAN) == (
        "FrontendConfig.tangent_sigma: nan (must be a finite number >= 0)")
    assert _raises(FrontendConfig, "min_inlier_fraction", 1.5) == (
        "FrontendConfig.min_inlier_fraction: 1.5 (must be a finite number in [0, 1])")
    assert _raises(PipelineConfig, "prefetch", -1) == (
        "PipelineConfig.prefetch: -1 (must be an integer >= 0)")
    assert _raises(TrackingLevel, "max_dist", INF, stride=4, iterations=2) == (
        "TrackingLevel.max_dist: inf (must be a finite number > 0)")


@pytest.mark.parametrize("cls, field, value, valid", [
    (FrontendConfig, "scheme", "no_such_scheme", tuple(sorted(uweights.SCHEMES))),
    (FrontendConfig, "hole_fills", "fill", HOLE_FILL_MODES),
    (FrontendConfig, "robust", "tukey", ROBUST_KERNELS),
    (FrontendConfig, "sparse", "never", SPARSE_MODES),
    (BackendConfig, "factor", "sparse", FACTOR_KINDS),
    (BackendConfig, "loop_robust", "tukey", ("huber", "cauchy")),
    (PipelineConfig, "stamp", "exposure", STAMP_CLOCKS),
])
def test_unknown_names_list_the_valid_values(cls, field, value, valid):
    with pytest.raises(ConfigNameError) as info:
        cls(**{field: value})
    message = str(info.value)
    assert message.startswith(f"{cls.__name__}.{field}: unknown {value!r}; valid: ")
    for name in valid:
        assert repr(name) in message
    assert isinstance(info.value, UnknownNameError)  # what the consumers raise too


def test_nested_configs_are_checked_through_replace():
    base = PipelineConfig()
    with pytest.raises(ConfigError, match=r"FrontendConfig.tangent_sigma: nan"):
        dataclasses.replace(base.frontend, tangent_sigma=NAN)
    with pytest.raises(ConfigError, match=r"LoopConfig.every: 0"):
        dataclasses.replace(base.loops, every=0)


@pytest.mark.parametrize("text, message", [
    ("frontend:\n  tangent_sigma: .nan\n", r"FrontendConfig.tangent_sigma: nan"),
    ("frontend:\n  tangent_sigma: -0.1\n", r"FrontendConfig.tangent_sigma: -0.1"),
    ("frontend:\n  robust: tukey\n", r"FrontendConfig.robust: unknown 'tukey'; valid: "),
    ("frontend:\n  min_inliers: .inf\n", r"config.frontend.min_inliers: expected an integer"),
    ("frontend:\n  levels:\n    - {stride: 0, max_dist: 0.2, iterations: 4}\n",
     r"TrackingLevel.stride: 0"),
    ("frontend:\n  levels:\n    - {stride: 8}\n",
     r"config.frontend.levels\[0\]: missing key\(s\) \['iterations', 'max_dist'\]"),
    ("backend:\n  prior_sigmas: [0.0, 1.0e-6]\n", r"BackendConfig.prior_sigmas"),
    ("loops:\n  max_rmse: 0\n", r"LoopConfig.max_rmse: 0"),
    ("stamp: exposure\n", r"PipelineConfig.stamp: unknown 'exposure'"),
    ("prefetch: -2\n", r"PipelineConfig.prefetch: -2"),
])
def test_bad_value_in_a_file_names_the_file_and_field(tmp_path, text, message):
    path = tmp_path / "run.yaml"
    path.write_text(text)
    for base in (None, PipelineConfig()):
        with pytest.raises(ConfigError, match="run.yaml: .*" + message):
            load_config(path, base=base)


def test_scheme_options_file_over_the_default_scheme_loads(tmp_path):
    path = tmp_path / "floor.yaml"
    path.write_text("frontend:\n  scheme_options: {sigma_floor: 0.003}\n")
    cfg = load_config(path, base=PipelineConfig())
    assert cfg.frontend.scheme_options == (("sigma_floor", 0.003),)
    path.write_text("frontend:\n  scheme_options: {sigma_floor: -1}\n")
    with pytest.raises(ConfigError, match=r"floor.yaml: FrontendConfig.scheme_options: .*"
                                          r"'sigma_floor' = -1.0 \(must be >= 0\)"):
        load_config(path, base=PipelineConfig())


def test_bad_value_in_a_mapping_is_a_config_error():
    with pytest.raises(ConfigError, match=r"LoopConfig.min_gap: -1"):
        config_from_dict({"loops": {"min_gap": -1}}, base=PipelineConfig())


def test_non_utf8_file_is_a_config_error(tmp_path):
    path = tmp_path / "latin1.yaml"
    path.write_bytes("frontend:\n  scheme: s\xe9nsor\n".encode("latin-1"))
    with pytest.raises(ConfigError, match=r"latin1.yaml: not valid UTF-8"):
        load_config(path)
