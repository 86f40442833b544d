"""Checking and normalising a user's RGB-D frame and camera before the network sees them.

Accepted inputs (numpy arrays or torch tensors, any device):

* **RGB**: ``(H, W, 3)`` uint8 in RGB order, or float in [0, 1]; a torch ``(3, H, W)`` tensor is also
  accepted. **Grayscale** ``(H, W)`` or ``(H, W, 1)`` is converted by repeating the channel (the
  network was trained on colour: expect lower accuracy). **RGBA** ``(H, W, 4)`` has its alpha channel
  dropped (alpha is not used for masking).
* **Depth**: ``(H, W)`` (or ``(H, W, 1)``) of the RGB's size. Float depth is in **metres**; integer
  depth (uint16 PNGs) needs ``depth_scale`` = **metres per stored unit** (0.001 for millimetre PNGs;
  for a BOP ``camera.json`` that is its ``depth_scale`` × 0.001). A float depth with ``depth_scale``
  is multiplied by it too. With ``depth_scale`` the scaled depth's median must lie in
  :data:`~mpf6d.data.units.PLAUSIBLE_DEPTH_M` (0.05–30 m; checked once 1 % of the pixels have depth),
  without it a float depth's below 20 m: else a :class:`~mpf6d.errors.Mpf6dError` names the unit slip.
  0, NaN, inf and negative values mean "no depth". 8-bit depth is refused (a
  :class:`~mpf6d.errors.DataError`): it is a picture of depth, not a depth map.
* **K**: ``(3, 3)`` intrinsics in pixels, or ``(fx, fy, cx, cy)``; all finite, fx, fy > 0.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from mpf6d.data.units import PLAUSIBLE_DEPTH_M, check_depth_bits
from mpf6d.errors import Mpf6dError

# A float depth whose median valid value exceeds this is almost surely millimetres, not metres.
_MAX_PLAUSIBLE_MEDIAN_DEPTH_M = 20.0
# The share of valid depth pixels from which a scaled depth's median is checked against PLAUSIBLE_DEPTH_M.
MIN_VALID_SHARE_FOR_UNIT_CHECK = 0.01


class InputWarning(UserWarning):
    """An input that is usable but probably not what the user meant (all-zero depth, grayscale RGB)."""


@dataclass
class PreparedFrame:
    """One frame in the network's units.

    Attributes:
        rgb: ``(H, W, 3)`` uint8, RGB order.
        depth: ``(H, W)`` float32 metres, 0 where missing.
        K: ``(3, 3)`` float64 pixels.
    """

    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray

    @property
    def has_depth(self) -> bool:
        return bool((self.depth > 0).any())


def _to_numpy(x: Any, what: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    if isinstance(x, np.ndarray):
        return x
    try:
        return np.asarray(x)
    except Exception as e:  # noqa: BLE001 - any conversion failure is a user input error
        raise Mpf6dError(f"{what} must be a numpy array or torch tensor, got {type(x).__name__} ({e})") from None


def prepare_rgb(rgb: Any) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB from the accepted layouts (see the module docstring)."""
    is_torch = isinstance(rgb, torch.Tensor)
    a = _to_numpy(rgb, "rgb")
    if a.ndim == 3 and is_torch and a.shape[0] in (1, 3, 4) and a.shape[-1] not in (1, 3, 4):
        a = np.moveaxis(a, 0, -1)  # torch CHW -> HWC
    if a.ndim == 3 and a.shape[-1] == 1:
        a = a[..., 0]
    if a.ndim == 2:
        warnings.warn("grayscale image: repeating it into 3 channels (the network expects colour)", InputWarning,
                      stacklevel=3)
        a = np.repeat(a[..., None], 3, axis=-1)
    elif a.ndim == 3 and a.shape[-1] == 4:
        a = a[..., :3]  # RGBA: drop alpha
    if a.ndim != 3 or a.shape[-1] != 3:
        raise Mpf6dError(f"rgb must be (H, W, 3) (or grayscale (H, W), RGBA (H, W, 4)), got shape {tuple(a.shape)}")
    if a.shape[0] < 8 or a.shape[1] < 8:
        raise Mpf6dError(f"rgb is too small: {a.shape[1]}x{a.shape[0]} pixels")
    if a.dtype == np.uint8:
        return np.ascontiguousarray(a)
    if np.issubdtype(a.dtype, np.floating):
        if not np.isfinite(a).all():
            raise Mpf6dError("rgb has NaN or infinite values")
        if a.min() < 0.0 or a.max() > 1.0 + 1e-6:
            raise Mpf6dError(f"float rgb must be in [0, 1], got values in [{a.min():.3g}, {a.max():.3g}] "
                             "(pass uint8 for 0..255 images)")
        return np.ascontiguousarray(np.round(a * 255.0).astype(np.uint8))
    if np.issubdtype(a.dtype, np.integer):
        if a.min() < 0 or a.max() > 255:
            raise Mpf6dError(f"integer rgb must be in 0..255, got values in [{a.min()}, {a.max()}]")
        return np.ascontiguousarray(a.astype(np.uint8))
    raise Mpf6dError(f"rgb has unsupported dtype {a.dtype}")


def prepare_depth(depth: Any, depth_scale: float | None, size_hw: tuple[int, int]) -> np.ndarray:
    """``(H, W)`` float32 depth in metres (0 = missing) from metres or scaled integer units."""
    a = _to_numpy(depth, "depth")
    if a.ndim == 3 and a.shape[-1] == 1:
        a = a[..., 0]
    if a.ndim == 3 and a.shape[0] == 1:
        a = a[0]
    if a.ndim != 2:
        raise Mpf6dError(f"depth must be (H, W), got shape {tuple(a.shape)}")
    if tuple(a.shape) != tuple(size_hw):
        raise Mpf6dError(f"depth is {a.shape[1]}x{a.shape[0]} but rgb is {size_hw[1]}x{size_hw[0]} "
                         "(register depth to the colour camera first)")
    if depth_scale is not None:
        if not (isinstance(depth_scale, (int, float)) and math.isfinite(depth_scale) and depth_scale > 0):
            raise Mpf6dError(f"depth_scale must be a positive number of metres per depth unit, got {depth_scale!r}")
    check_depth_bits(a, what="depth")
    if np.issubdtype(a.dtype, np.integer) or a.dtype == bool:
        if depth_scale is None:
            raise Mpf6dError(f"depth has integer type {a.dtype}: pass depth_scale in metres per unit "
                             "(0.001 for millimetre PNGs), or give float depth in metres")
        d = a.astype(np.float32) * np.float32(depth_scale)
    elif np.issubdtype(a.dtype, np.floating):
        d = a.astype(np.float32, copy=True)
        if depth_scale is not None:
            d *= np.float32(depth_scale)
    else:
        raise Mpf6dError(f"depth has unsupported dtype {a.dtype}")
    d[~np.isfinite(d) | (d < 0)] = 0.0
    sample = d[::7, ::7]  # the unit check needs a rough median only (a full one costs ~5 ms at 640×480)
    valid = sample > 0
    if valid.any():
        med = float(np.median(sample[valid]))
        if depth_scale is None and med > _MAX_PLAUSIBLE_MEDIAN_DEPTH_M:
            raise Mpf6dError(f"float depth has median {med:.1f}: that looks like millimetres, but float depth must "
                             "be in metres (divide by 1000, or pass depth_scale=0.001)")
        lo, hi = PLAUSIBLE_DEPTH_M
        # (a frame with hardly any valid depth says nothing of the unit: a few noisy pixels of a live
        # camera must not stop a stream)
        if (depth_scale is not None and not lo <= med <= hi
                and np.count_nonzero(d) >= MIN_VALID_SHARE_FOR_UNIT_CHECK * d.size):
            # the two classic slips: a scale given to depth already in metres, and BOP's depth_scale (mm per
            # unit) passed as metres per unit
            raise Mpf6dError(
                f"depth × depth_scale {depth_scale:g} has median {med:.4g} m, outside {lo}–{hi:g} m: a wrong depth "
                "unit. depth_scale is metres per stored unit (0.001 for millimetre PNGs; a BOP camera.json's "
                "depth_scale is millimetres per unit, so × 0.001); float depth already in metres needs none")
    return d


def prepare_K(K: Any) -> np.ndarray:
    """``(3, 3)`` float64 intrinsics from a 3×3 matrix or ``(fx, fy, cx, cy)``; checked finite and positive."""
    a = _to_numpy(K, "K").astype(np.float64)
    if a.shape == (4,):
        fx, fy, cx, cy = a
        a = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    elif a.shape == (9,):
        a = a.reshape(3, 3)
    if a.shape != (3, 3):
        raise Mpf6dError(f"K must be 3x3 or (fx, fy, cx, cy), got shape {tuple(a.shape)}")
    if not np.isfinite(a).all():
        raise Mpf6dError(f"K has non-finite values: {a.tolist()}")
    if a[0, 0] <= 0 or a[1, 1] <= 0:
        raise Mpf6dError(f"K must have positive focal lengths, got fx={a[0, 0]}, fy={a[1, 1]}")
    if not np.allclose(a[2], [0.0, 0.0, 1.0]):
        # MATLAB's IntrinsicMatrix (and some calibration files) store Kᵀ: cx, cy in the last row
        hint = " (K looks transposed: pass K.T)" if np.allclose(a[:, 2], [0.0, 0.0, 1.0]) else ""
        raise Mpf6dError(f"K's last row must be [0, 0, 1], got {a[2].tolist()}{hint}")
    return a


def prepare_frame(rgb: Any, depth: Any, K: Any, depth_scale: float | None = None) -> PreparedFrame:
    """Check and convert one frame; warns (:class:`InputWarning`) when the depth has no valid pixel, and
    when K's principal point lies outside the image (K of another resolution: every crop would be off)."""
    rgb_u8 = prepare_rgb(rgb)
    d = prepare_depth(depth, depth_scale, rgb_u8.shape[:2])
    frame = PreparedFrame(rgb=rgb_u8, depth=d, K=prepare_K(K))
    H, W = rgb_u8.shape[:2]
    cx, cy = frame.K[0, 2], frame.K[1, 2]
    if not (0.0 <= cx <= W and 0.0 <= cy <= H):
        warnings.warn(f"K's principal point ({cx:g}, {cy:g}) lies outside the {W}x{H} image: K of another "
                      "resolution? (scale fx, fy, cx, cy with the image)", InputWarning, stacklevel=3)
    if not frame.has_depth:
        warnings.warn("depth has no valid pixel (all zero or missing): no object can be posed in this frame",
                      InputWarning, stacklevel=3)
    return frame
