"""mpf6d — MPF6D (Masked Pyramid Fusion) 6D pose estimation from RGB-D images.

Conventions used everywhere in the package:

* lengths are in **metres** unless a name says otherwise (``*_mm``); BOP files store millimetres and
  are converted at the reader boundary;
* quaternions are unit quaternions in **(w, x, y, z)** order;
* poses map model coordinates to camera coordinates: ``x_cam = R @ x_model + t``;
* images follow the OpenCV convention: pixel (u, v) has its centre at integer coordinates.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

__version__ = "0.1.0"

__all__ = ["Estimator", "__version__"]

if TYPE_CHECKING:
    from mpf6d.inference.estimator import Estimator


def __getattr__(name: str):
    # Lazy: ``import mpf6d`` stays light (no torch) until the Estimator is asked for.
    if name == "Estimator":
        from mpf6d.inference.estimator import Estimator

        return Estimator
    raise AttributeError(f"module 'mpf6d' has no attribute {name!r}")
