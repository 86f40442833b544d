"""Sensor models applied to rendered images: depth noise, quantisation and dropout; colour noise.

Per-pixel Gaussian noise is drawn as a random window of a pre-drawn noise field twice the image size
(drawing ~1 M normals per frame would cost more than rendering it); the window offset comes from the
frame's generator, so frames stay deterministic and independent of each other.
"""
from __future__ import annotations

import cv2
import numpy as np

from mpf6d.render.config import DepthNoise


# uint8 noise fields store 128 + BYTE_NOISE_SCALE · N(0, 1) (clipped at ±7.9 σ)
BYTE_NOISE_SCALE = 16.0


class NoiseField:
    """Unit Gaussian noise ``(2H, 2W, C)`` from which each frame takes a random ``(H, W, C)`` window;
    float32, or uint8 (``128 + 16 N(0, 1)``) for the colour image, which OpenCV adds in one pass."""

    def __init__(self, height: int, width: int, channels: int, seed: int, as_bytes: bool = False) -> None:
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 13, channels]))
        self.h, self.w = height, width
        field = rng.standard_normal((2 * height, 2 * width, channels), dtype=np.float32)
        if as_bytes:
            field = np.clip(np.rint(128 + BYTE_NOISE_SCALE * field), 0, 255).astype(np.uint8)
        self.field = field

    def window(self, rng: np.random.Generator) -> np.ndarray:
        y, x = int(rng.integers(self.h)), int(rng.integers(self.w))
        return self.field[y:y + self.h, x:x + self.w]


def depth_edges(depth: np.ndarray, threshold: float) -> np.ndarray:
    """Pixels ``(H, W)`` bool within one pixel of a depth jump larger than ``threshold`` metres (missing
    depth counts as a jump)."""
    kernel = np.ones((3, 3), np.uint8)
    far = np.where(depth > 0, depth, np.float32(1e3)).astype(np.float32)
    return cv2.subtract(cv2.dilate(far, kernel), cv2.erode(far, kernel)) > threshold


def _dropout(candidates: np.ndarray, prob: float, rng: np.random.Generator) -> np.ndarray:
    """A random subset (each with probability ``prob``) of the True pixels of ``candidates``."""
    idx = np.flatnonzero(candidates)
    out = np.zeros(candidates.size, dtype=bool)
    out[idx[rng.random(len(idx)) < prob]] = True
    return out.reshape(candidates.shape)


def apply_depth_noise(depth: np.ndarray, rgb: np.ndarray, model: DepthNoise, rng: np.random.Generator,
                      noise: NoiseField) -> np.ndarray:
    """Noisy depth ``(H, W)`` float32 metres (0 = missing) from the exact depth and the colour image.

    Gaussian noise with std ``sigma_base + sigma_z2 z²``, disparity quantisation (steps growing with z²),
    dropout at depth discontinuities and, optionally, on dark pixels and on specular highlights.
    """
    if not model.enabled:
        return depth
    valid = depth > 0
    z = depth.astype(np.float32, copy=False)
    # in-place float32 arithmetic: a handful of passes over the image, no temporaries
    noisy = z * z
    noisy *= np.float32(model.sigma_z2)
    noisy += np.float32(model.sigma_base)
    noisy *= noise.window(rng)[:, :, 0]
    noisy += z
    if model.disparity_step > 0:  # z -> 1/z in steps of disparity_step -> z
        inv_step = np.float32(1.0 / model.disparity_step)
        np.maximum(noisy, np.float32(1e-3), out=noisy)
        np.divide(inv_step, noisy, out=noisy)
        np.rint(noisy, out=noisy)
        np.maximum(noisy, np.float32(1.0), out=noisy)
        np.divide(inv_step, noisy, out=noisy)
    drop = ~valid
    if model.edge_dropout > 0:
        drop |= _dropout(depth_edges(depth, model.edge_threshold), model.edge_dropout, rng)
    if model.dark_dropout > 0 or model.specular_dropout > 0:
        luma = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        if model.dark_dropout > 0:
            drop |= _dropout(luma < model.dark_threshold, model.dark_dropout, rng)
        if model.specular_dropout > 0:
            drop |= _dropout(luma >= model.specular_threshold, model.specular_dropout, rng)
    noisy[drop] = 0.0
    return noisy


def apply_rgb_noise(rgb: np.ndarray, max_sigma: float, rng: np.random.Generator, noise: NoiseField) -> np.ndarray:
    """Colour image with a slight random blur (like optics) and Gaussian pixel noise of std up to
    ``max_sigma``; ``noise`` is a uint8 field (``NoiseField(..., as_bytes=True)``)."""
    out = rgb
    if rng.random() < 0.5:
        out = cv2.GaussianBlur(out, (3, 3), float(rng.uniform(0.3, 0.8)))
    if max_sigma > 0:
        beta = float(rng.uniform(0, max_sigma)) / BYTE_NOISE_SCALE
        # saturate(rgb + beta (n - 128)) with n = 128 + 16 N(0, 1): one pass, no float image
        out = cv2.addWeighted(out, 1.0, noise.window(rng), beta, -128.0 * beta, dtype=cv2.CV_8U)
    return out


def depth_to_png_units(depth: np.ndarray, depth_scale_mm: float) -> np.ndarray:
    """uint16 depth image with ``value * depth_scale_mm`` = depth in mm; out-of-range depth becomes 0."""
    units = np.rint(depth.astype(np.float64) * (1000.0 / depth_scale_mm))
    units[(units < 0) | (units > 65535)] = 0
    return units.astype(np.uint16)
