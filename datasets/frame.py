"""The ``Frame`` that travels from ``datasets`` to the predictors and the SLAM frontend."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Frame:
    """One associated RGB-D frame.

    Attributes:
        index: position of the frame in the (strided, cut) sequence, from 0.
        timestamp: seconds, the RGB image's time stamp (TUM's reference clock).
        rgb: (H, W, 3) uint8, RGB channel order (not OpenCV's BGR).
        depth: (H, W) float32, metres along the optical axis; 0 means missing.
        K: (3, 3) float64 pinhole intrinsics of ``rgb``/``depth`` after any resize or
            undistortion applied by the reader.
        T_w_c: (4, 4) float64 ground-truth camera-to-world pose interpolated at
            ``timestamp`` (OpenCV camera axes), or None when unavailable.
        depth_timestamp: seconds, time stamp of the associated depth image.
        rgb_path, depth_path: files the images were read from ("" for in-memory frames).
        depth_valid_fraction: fraction of pixels with depth > 0 (0.0 flags an all-invalid frame).
    """

    index: int
    timestamp: float
    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    T_w_c: np.ndarray | None = None
    depth_timestamp: float | None = None
    rgb_path: str = ""
    depth_path: str = ""
    depth_valid_fraction: float = field(default=-1.0)

    @property
    def height(self) -> int:
        return int(self.depth.shape[0])

    @property
    def width(self) -> int:
        return int(self.depth.shape[1])
