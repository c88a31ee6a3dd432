"""Dataset room: TUM RGB-D reading/writing and the synthetic TUM-style generator.

Importing this package is cheap: it does not import OpenCV or Open3D; the submodules
``datasets.tum`` and ``datasets.synthetic`` do.
"""

from datasets.errors import DatasetError, Trust3RError
from datasets.frame import Frame

__all__ = ["DatasetError", "Frame", "Trust3RError"]
