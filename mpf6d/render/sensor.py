"""Sensor models applied to rendered images: depth noise, quantisation and dropout; colour noise.

Per-pixel Gaussian noise is drawn as a random window of a pre-drawn noise field twice the image size
(drawing ~1 M normals per frame would cost more than rendering it); the window offset comes from the
frame's generator, so frames stay deterministic and independent of each other.
"""
from __future__ import annotations

import cv2
import numpy as np

from mpf6d.render.config import DepthNoise


class NoiseField:
    """Unit Gaussian noise ``(2H, 2W, C)`` float32 from which each frame takes a random ``(H, W, C)`` window."""

    def __init__(self, height: int, width: int, channels: int, seed: int) -> None:
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 13, channels]))
        self.h, self.w = height, width
        self.field = rng.standard_normal((2 * height, 2 * width, channels), dtype=np.float32)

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
    dropout at depth discontinuities and, optionally, on dark pixels.
    """
    if not model.enabled:
        return depth
    valid = depth > 0
    z = depth.astype(np.float32)
    sigma = np.float32(model.sigma_base) + np.float32(model.sigma_z2) * z * z
    noisy = z + sigma * noise.window(rng)[:, :, 0]
    if model.disparity_step > 0:
        step = np.float32(model.disparity_step)
        q = np.round(np.float32(1.0) / np.maximum(noisy, np.float32(1e-3)) / step) * step
        noisy = np.float32(1.0) / np.maximum(q, step)
    drop = ~valid
    if model.edge_dropout > 0:
        drop |= _dropout(depth_edges(depth, model.edge_threshold), model.edge_dropout, rng)
    if model.dark_dropout > 0:
        luma = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        drop |= _dropout(luma < model.dark_threshold, model.dark_dropout, rng)
    noisy[drop] = 0.0
    return noisy


def apply_rgb_noise(rgb: np.ndarray, max_sigma: float, rng: np.random.Generator, noise: NoiseField) -> np.ndarray:
    """Colour image with a slight random blur (like optics) and Gaussian pixel noise of std up to ``max_sigma``."""
    out = rgb
    if rng.random() < 0.5:
        out = cv2.GaussianBlur(out, (3, 3), float(rng.uniform(0.3, 0.8)))
    if max_sigma > 0:
        sigma = float(rng.uniform(0, max_sigma))
        out = cv2.scaleAdd(noise.window(rng), sigma, out.astype(np.float32))
        out = cv2.convertScaleAbs(np.maximum(out, 0))  # saturating conversion to uint8
    return out


def depth_to_png_units(depth: np.ndarray, depth_scale_mm: float) -> np.ndarray:
    """uint16 depth image with ``value * depth_scale_mm`` = depth in mm; out-of-range depth becomes 0."""
    units = np.rint(depth.astype(np.float64) * (1000.0 / depth_scale_mm))
    units[(units < 0) | (units > 65535)] = 0
    return units.astype(np.uint16)
