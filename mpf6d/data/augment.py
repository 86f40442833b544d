"""Image augmentations of training frames: colour jitter, procedural backgrounds and occluders.

All work on numpy ``(H, W, 3)`` uint8 RGB images with an explicit ``numpy.random.Generator`` so a
worker's stream is reproducible from its seed. Translation noise is not here: training applies it to
the point cloud and the target together.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

# Rec. 601 luma weights, as torchvision's rgb_to_grayscale.
_LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32)


@dataclass
class ColorJitter:
    """torchvision-style colour jitter (factors uniform in ``[1 − x, 1 + x]``, hue shift in ``[−h, h]`` turns),
    the four operations applied in random order, clamping to [0, 1] after each (as torchvision does).

    Defaults are DenseFusion's ``ColorJitter(0.2, 0.2, 0.2, 0.05)``.
    """

    brightness: float = 0.2
    contrast: float = 0.2
    saturation: float = 0.2
    hue: float = 0.05

    def __call__(self, rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Jittered copy of ``rgb`` ``(H, W, 3)`` uint8."""
        img = rgb.astype(np.float32) * np.float32(1 / 255)
        for op in rng.permutation(4):
            if op == 0 and self.brightness > 0:
                img *= np.float32(rng.uniform(1 - self.brightness, 1 + self.brightness))
            elif op == 1 and self.contrast > 0:
                c = np.float32(rng.uniform(1 - self.contrast, 1 + self.contrast))
                mean = np.float32((img @ _LUMA).mean())
                img = (img - mean) * c + mean
            elif op == 2 and self.saturation > 0:
                s = np.float32(rng.uniform(1 - self.saturation, 1 + self.saturation))
                gray = (img @ _LUMA)[..., None]
                img = gray + (img - gray) * s
            elif op == 3 and self.hue > 0:
                hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)  # float32: H in degrees [0, 360)
                hsv[..., 0] = (hsv[..., 0] + np.float32(rng.uniform(-self.hue, self.hue) * 360.0)) % 360.0
                img = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
            np.clip(img, 0.0, 1.0, out=img)
        return (img * 255.0 + 0.5).astype(np.uint8)


def procedural_texture(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """A random texture ``(H, W, 3)`` uint8: multi-scale colour noise, stripes or checkers, or a gradient
    with blobs, blended with fine noise. Generated at half resolution and upscaled (it is a background)."""
    h, w = max(1, (height + 1) // 2), max(1, (width + 1) // 2)
    kind = int(rng.integers(3))
    colors = rng.uniform(0, 1, (2, 3)).astype(np.float32)
    if kind == 0:
        t = np.zeros((h, w), np.float32)
        for octave in range(int(rng.integers(2, 5))):
            cells = int(rng.integers(2, 6)) * 2**octave
            grid = rng.uniform(0, 1, (cells, cells)).astype(np.float32)
            t += cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC) / 2**octave
        t = (t - t.min()) / max(float(t.max() - t.min()), 1e-6)
    elif kind == 1:
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        angle = rng.uniform(0, np.pi)
        freq = rng.uniform(0.02, 0.3)
        s = np.sin((xx * np.cos(angle) + yy * np.sin(angle)) * freq)
        if rng.random() < 0.5:  # checkers
            s = s * np.sin((-xx * np.sin(angle) + yy * np.cos(angle)) * freq)
        t = (s > 0).astype(np.float32) if rng.random() < 0.5 else s * 0.5 + 0.5
    else:
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        angle = rng.uniform(0, 2 * np.pi)
        t = xx * np.cos(angle) + yy * np.sin(angle)
        t = (t - t.min()) / max(float(t.max() - t.min()), 1e-6)
        for _ in range(int(rng.integers(3, 12))):
            c = (int(rng.integers(w)), int(rng.integers(h)))
            axes = (int(rng.integers(3, max(4, w // 4))), int(rng.integers(3, max(4, h // 4))))
            cv2.ellipse(t, c, axes, float(rng.uniform(0, 180)), 0, 360, float(rng.uniform(0, 1)), -1)
    img = colors[0] + t[..., None] * (colors[1] - colors[0])
    img += rng.normal(0, rng.uniform(0.0, 0.08), (h, w, 1)).astype(np.float32)
    img = cv2.resize(np.clip(img, 0, 1), (width, height), interpolation=cv2.INTER_LINEAR)
    return (img * 255).astype(np.uint8)


def random_occluder(rng: np.random.Generator, bbox: tuple[int, int, int, int], shape: tuple[int, int],
                    max_cover: float = 0.5) -> np.ndarray:
    """A random polygon mask ``(H, W)`` bool over part of ``bbox`` (x, y, w, h), about up to ``max_cover``
    of the box's area, entering it from a random side (as a real occluder does)."""
    x, y, bw, bh = bbox
    mask = np.zeros(shape, np.uint8)
    cx = x + bw * rng.uniform(-0.1, 1.1)
    cy = y + bh * rng.uniform(-0.1, 1.1)
    r = np.sqrt(max_cover * bw * bh / np.pi) * rng.uniform(0.4, 1.0)
    k = int(rng.integers(5, 10))
    angles = np.sort(rng.uniform(0, 2 * np.pi, k))
    radii = r * rng.uniform(0.5, 1.3, k)
    pts = np.stack([cx + radii * np.cos(angles), cy + radii * np.sin(angles)], axis=1)
    cv2.fillPoly(mask, [np.rint(pts).astype(np.int32)], 1)
    return mask.astype(bool)
