"""The network of a :class:`ModelConfig`: :class:`MPF6D` or the DenseFusion baseline.

Its own module so that ``mpf6d.py`` and ``densefusion.py`` (which subclasses MPF6D) import one way.
"""
from __future__ import annotations

from mpf6d.models.config import ModelConfig
from mpf6d.models.densefusion import DenseFusion
from mpf6d.models.mpf6d import MPF6D


def build_model(cfg: ModelConfig, num_classes: int) -> MPF6D:
    """The network of ``cfg.architecture`` ("mpf6d" or "densefusion") for ``num_classes`` objects."""
    if cfg.architecture == "densefusion":
        return DenseFusion(cfg, num_classes)
    return MPF6D(cfg, num_classes)
