"""Dataset room: TUM RGB-D and 7-Scenes reading, TUM writing, the synthetic generator.

Importing this package is cheap: it does not import OpenCV or Open3D; the submodules
``datasets.tum``, ``datasets.seven_scenes`` and ``datasets.synthetic`` do, and
``open_sequence`` (``datasets.sequence``) is imported on first use.
"""

from datasets.errors import DatasetError, Trust3RError
from datasets.frame import Frame

__all__ = ["DatasetError", "Frame", "Trust3RError", "open_sequence"]


def __getattr__(name: str):
    # PEP 562: a lazy export keeps ``import datasets`` free of OpenCV.
    if name == "open_sequence":
        from datasets.sequence import open_sequence

        return open_sequence
    raise AttributeError(f"module 'datasets' has no attribute {name!r}")
