"""Prediction sources: turn a ``Frame`` into a ``Prediction`` (numpy only).

Registered by name in ``PREDICTORS``:

- ``sensor``: the pointmap of the measured depth (pinhole unprojection with K), no confidence,
  covariance from the depth-camera noise model of ``uncertainty.weights.sensor_covariance``.
- ``npz``: predictions made elsewhere (e.g. MASt3R + Trust3R on a GPU), one ``.npz`` file per
  frame; see ``NpzPredictor`` for the file format.

Learned predictors (the embedded Trust3R network and its baselines) register themselves
with ``register_predictor`` from their own modules, so ``slam`` and ``run_tum.py`` resolve
them by name without importing torch until one is asked for.
"""

from __future__ import annotations

import importlib
import logging
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from datasets.camera import unproject
from datasets.frame import Frame
from uncertainty.errors import UncertaintyError, UnknownNameError
from uncertainty.prediction import POINT_FIELDS, Prediction

log = logging.getLogger(__name__)


class Predictor(Protocol):
    """Anything with a ``name`` and ``predict(frame) -> Prediction``."""

    name: str

    def predict(self, frame: Frame) -> Prediction: ...


class PredictorError(UncertaintyError):
    """A predictor could not produce a Prediction for a frame (missing file, bad array)."""


@dataclass(frozen=True)
class SensorPredictorConfig:
    min_depth: float = 0.3  # metres; closer readings are outside a Kinect v1's range
    max_depth: float = 6.0  # metres
    sigma_px: float = 0.5  # lateral std of the depth image in pixels
    edge_threshold: float = 0.0  # metres; >0 drops pixels whose 4-neighbour depth jump exceeds it
    # Materialise the per-pixel noise-model covariance in Prediction.cov. Off by default: the
    # `sensor` weighting scheme evaluates the same model at the matched points only, which
    # is ~10 ms/frame cheaper at 320x240; turn on for schemes that read `cov`.
    covariance: bool = False


def config_from_options(cls, config, options: dict, what: str):
    """A predictor's config: ``config`` itself, or ``cls(**options)``; not both.

    Raises:
        PredictorError: both given, or an option ``cls`` does not have (names ``what``).
    """
    if config is not None and options:
        raise PredictorError(f"{what}: pass either config or keyword options")
    try:
        return config or cls(**options)
    except TypeError as exc:
        raise PredictorError(f"{what}: {exc}") from None


class SensorPredictor:
    """Pointmap = unprojected measured depth; covariance from the depth noise model."""

    name = "sensor"

    def __init__(self, config: SensorPredictorConfig | None = None, **options):
        self.config = config_from_options(SensorPredictorConfig, config, options,
                                          "sensor predictor")

    def predict(self, frame: Frame) -> Prediction:
        """Prediction of ``frame`` at its own resolution (points float32, cov m^2)."""
        return _sensor_predict(self, frame)


def _sensor_predict(self: SensorPredictor, frame: Frame) -> Prediction:
    from uncertainty.weights import sensor_covariance

    cfg = self.config
    depth = np.nan_to_num(np.asarray(frame.depth, dtype=np.float32), nan=0.0)
    points = unproject(depth, frame.K)
    valid = (depth > cfg.min_depth) & (depth < cfg.max_depth)
    if cfg.edge_threshold > 0:
        jump = np.zeros_like(depth)
        jump[:, 1:] = np.maximum(jump[:, 1:], np.abs(np.diff(depth, axis=1)))
        jump[:, :-1] = np.maximum(jump[:, :-1], np.abs(np.diff(depth, axis=1)))
        jump[1:, :] = np.maximum(jump[1:, :], np.abs(np.diff(depth, axis=0)))
        jump[:-1, :] = np.maximum(jump[:-1, :], np.abs(np.diff(depth, axis=0)))
        valid &= jump < cfg.edge_threshold
    cov = None
    if cfg.covariance:
        cov = np.zeros(depth.shape + (3, 3), dtype=np.float32)
        if valid.any():
            cov[valid] = sensor_covariance(
                points[valid].astype(np.float64), f=float(frame.K[0, 0]), sigma_px=cfg.sigma_px
            ).astype(np.float32)
    return Prediction(points=points, valid=valid, cov=cov, source=self.name, measured=valid)


class NpzPredictor:
    """Predictions read from one ``.npz`` file per frame.

    File layout: a folder with one file per frame, named either ``<timestamp>.npz`` with the
    RGB time stamp printed as ``%.6f`` (e.g. ``1305031229.529071.npz``) or
    ``frame_<index:06d>.npz`` with the frame's index in the sequence as read. Arrays (the
    ``Prediction`` fields; H, W the frame's resolution):

    - ``points`` (H, W, 3) float32, metres, that frame's OpenCV camera coordinates (required)
    - ``valid`` (H, W) bool (optional; default: finite points with z > 0)
    - ``conf`` (H, W) float32 >= 1 (optional)
    - ``kappa`` (H, W), ``nu`` (H, W) and ``L`` (H, W, 3, 3) lower triangular (optional,
      all three or none: the NIW parameters of Trust3R)
    - ``cov`` (H, W, 3, 3) m^2 or ``var`` (H, W) m^2 (optional)
    - ``measured`` (H, W) bool (optional): pixels resting on a sensor depth measurement
      (the tracker leaves out valid points that are not, e.g. hole fills)

    Unknown keys are rejected so a misspelt field is not silently ignored.
    """

    name = "npz"

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise PredictorError(f"npz predictor: folder {self.folder} does not exist")

    def _path_for(self, frame: Frame) -> Path:
        for candidate in (
            self.folder / f"{frame.timestamp:.6f}.npz",
            self.folder / f"frame_{frame.index:06d}.npz",
        ):
            if candidate.is_file():
                return candidate
        raise PredictorError(
            f"npz predictor: no file for frame {frame.index} (t={frame.timestamp:.6f}) in "
            f"{self.folder}; expected {frame.timestamp:.6f}.npz or frame_{frame.index:06d}.npz"
        )

    def predict(self, frame: Frame) -> Prediction:
        path = self._path_for(frame)
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {k: np.asarray(data[k]) for k in data.files}
        except (OSError, ValueError, zipfile.BadZipFile) as exc:
            raise PredictorError(f"{path}: cannot read npz ({exc})") from exc
        allowed = set(POINT_FIELDS) | {"valid", "measured"}
        unknown = sorted(set(arrays) - allowed)
        if unknown:
            raise PredictorError(
                f"{path}: unknown keys {unknown}; allowed: {', '.join(sorted(allowed))}"
            )
        if "points" not in arrays:
            raise PredictorError(f"{path}: missing required key 'points'")
        niw = [k for k in ("kappa", "nu", "L") if k in arrays]
        if niw and len(niw) != 3:
            raise PredictorError(f"{path}: NIW needs kappa, nu and L together, got {niw}")
        points = arrays["points"].astype(np.float32)
        if points.shape[:2] != frame.depth.shape:
            raise PredictorError(
                f"{path}: points of shape {points.shape} do not match the frame's "
                f"{frame.depth.shape} resolution"
            )
        valid = arrays.get("valid")
        finite = np.isfinite(points).all(axis=-1) & (points[..., 2] > 0)
        valid = finite if valid is None else (valid.astype(bool) & finite)
        fields = {
            k: arrays[k].astype(np.float32) for k in POINT_FIELDS if k in arrays and k != "points"
        }
        measured = arrays.get("measured")
        if measured is not None:
            measured = measured.astype(bool)
        try:
            return Prediction(points=points, valid=valid, source=self.name, measured=measured,
                              **fields)
        except UncertaintyError as exc:
            raise PredictorError(f"{path}: {exc}") from exc


PredictorFactory = Callable[..., Predictor]

#: name -> factory(**options) -> Predictor. Lazy entries are "module:attribute" strings.
PREDICTORS: dict[str, PredictorFactory | str] = {
    "sensor": SensorPredictor,
    "npz": NpzPredictor,
    "trust3r": "uncertainty.trust3r_predictor:Trust3RPredictor",  # method=: baselines
}


def register_predictor(name: str, factory: PredictorFactory | str) -> None:
    """Register a predictor factory (or a lazy "module:attr" path) under ``name``."""
    PREDICTORS[name] = factory


def make_predictor(name: str, **options) -> Predictor:
    """Build the predictor registered as ``name`` with keyword ``options``.

    Raises ``UnknownNameError`` listing the valid names for an unknown one.
    """
    if name not in PREDICTORS:
        raise UnknownNameError("predictor", name, PREDICTORS)
    factory = PREDICTORS[name]
    if isinstance(factory, str):
        module, attr = factory.split(":")
        factory = getattr(importlib.import_module(module), attr)
    return factory(**options)
