"""Uncertainty room: NIW/NIG math, Trust3R heads and losses, metrics, predictors, weights.

Importing the package does not import torch; ``uncertainty.torch_dist``, ``uncertainty.heads``
and ``uncertainty.losses`` do.
"""
