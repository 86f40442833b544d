"""Image augmentations of training frames: colour jitter, sensor noise, procedural backgrounds and occluders.

All work on numpy ``(H, W, 3)`` uint8 RGB images with an explicit ``numpy.random.Generator`` so a
worker's stream is reproducible from its seed. Translation noise is not here: training applies it to
the point cloud and the target together.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

@dataclass
class ColorJitter:
    """torchvision-style colour jitter: brightness, contrast and saturation factors uniform in
    ``[1 − x, 1 + x]``, a hue shift uniform in ``[−h, h]`` turns, the four applied in random order.

    Defaults are DenseFusion's ``ColorJitter(0.2, 0.2, 0.2, 0.05)``. Computed on uint8 with lookup
    tables and saturating OpenCV arithmetic (~10x faster than float; each step rounds to uint8, which
    for an augmentation is immaterial). Brightness and contrast are per-value maps (contrast around the
    mean grey level, as torchvision); saturation blends with the grey image; hue turns the H channel of
    the full-range (0–255) HSV image.
    """

    brightness: float = 0.2
    contrast: float = 0.2
    saturation: float = 0.2
    hue: float = 0.05

    def __call__(self, rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Jittered copy of ``rgb`` ``(H, W, 3)`` uint8."""
        img = rgb
        levels = np.arange(256, dtype=np.float32)
        for op in rng.permutation(4):
            if op == 0 and self.brightness > 0:
                b = rng.uniform(1 - self.brightness, 1 + self.brightness)
                img = cv2.LUT(img, _to_lut(levels * b))
            elif op == 1 and self.contrast > 0:
                c = rng.uniform(1 - self.contrast, 1 + self.contrast)
                mean = float(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).mean())
                img = cv2.LUT(img, _to_lut((levels - mean) * c + mean))
            elif op == 2 and self.saturation > 0:
                s = rng.uniform(1 - self.saturation, 1 + self.saturation)
                gray = cv2.cvtColor(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), cv2.COLOR_GRAY2RGB)
                img = cv2.addWeighted(img, s, gray, 1 - s, 0)
            elif op == 3 and self.hue > 0:
                shift = int(round(rng.uniform(-self.hue, self.hue) * 256))
                if shift:
                    hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV_FULL)
                    hsv[..., 0] = ((np.arange(256) + shift) % 256).astype(np.uint8)[hsv[..., 0]]
                    img = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB_FULL)
        return img.copy() if img is rgb else img


@dataclass
class SensorNoise:
    """Another camera's noise on top of the renderer's (domain randomisation, every frame): each frame
    draws its own strength, so the network sees clean and noisy frames alike.

    * RGB: Gaussian pixel noise of std uniform in ``[0, rgb_std_max]`` (0–255 scale), and with
      probability ``blur_prob`` a Gaussian blur of sigma uniform in [0.5, 1.5] px (focus, motion,
      another renderer's anti-aliasing);
    * depth: Gaussian noise of std ``u · depth_z2_max · z²`` (metres, z in metres, u uniform in [0, 1];
      Kinect-like sensors are ~0.0015–0.003 m⁻¹) on the valid pixels, and a share uniform in
      ``[0, depth_dropout_max]`` of them dropped to 0 (missing depth).

    With every field 0 it is off and draws nothing from the random stream.
    """

    rgb_std_max: float = 0.0
    blur_prob: float = 0.0
    depth_z2_max: float = 0.0
    depth_dropout_max: float = 0.0

    def __post_init__(self) -> None:
        if min(self.rgb_std_max, self.depth_z2_max) < 0 or not (0 <= self.blur_prob <= 1
                                                                 and 0 <= self.depth_dropout_max <= 1):
            raise ValueError(f"SensorNoise: stds must be >= 0 and probabilities in [0, 1], got {self}")

    @property
    def enabled(self) -> bool:
        return bool(self.rgb_std_max or self.blur_prob or self.depth_z2_max or self.depth_dropout_max)

    def rgb(self, rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Noisy copy of ``rgb`` ``(H, W, 3)`` uint8."""
        img = rgb
        if self.blur_prob > 0 and rng.random() < self.blur_prob:
            img = cv2.GaussianBlur(img, (0, 0), float(rng.uniform(0.5, 1.5)))
        if self.rgb_std_max > 0:
            std = float(rng.uniform(0.0, self.rgb_std_max))
            noise = rng.standard_normal(img.shape, dtype=np.float32) * std
            img = np.clip(img.astype(np.float32) + noise, 0, 255).astype(np.uint8)
        return img.copy() if img is rgb else img

    def depth(self, depth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Noisy copy of ``depth`` ``(H, W)`` float32 metres (0 = missing stays missing)."""
        out = depth
        valid = depth > 0
        if self.depth_z2_max > 0:
            k = float(rng.uniform(0.0, self.depth_z2_max))
            noise = rng.standard_normal(depth.shape, dtype=np.float32) * (k * depth * depth)
            out = np.where(valid, np.maximum(depth + noise, 1e-3), 0.0).astype(np.float32)
        if self.depth_dropout_max > 0:
            drop = rng.random(depth.shape, dtype=np.float32) < rng.uniform(0.0, self.depth_dropout_max)
            out = np.where(drop, 0.0, out).astype(np.float32)
        return out.copy() if out is depth else out


def _to_lut(values: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(values), 0, 255).astype(np.uint8)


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
    img = colors[0] * 255 + t[..., None] * ((colors[1] - colors[0]) * 255)
    img += rng.standard_normal((h, w, 1), dtype=np.float32) * np.float32(rng.uniform(0.0, 20.0))
    img = np.clip(img, 0, 255).astype(np.uint8)
    return cv2.resize(img, (width, height), interpolation=cv2.INTER_LINEAR)


def random_occluder(rng: np.random.Generator, bbox: tuple[int, int, int, int], shape: tuple[int, int],
                    max_cover: float = 0.5) -> tuple[np.ndarray, tuple[int, int]]:
    """A random polygon over part of ``bbox`` (x, y, w, h), about up to ``max_cover`` of the box's area,
    centred inside the box (its corners may reach past the box's sides, as a real occluder does).

    Returns the polygon's mask ``(h, w)`` bool cropped to its bounding rectangle within the image
    ``shape`` (H, W), and that rectangle's top-left corner ``(x0, y0)``.
    """
    x, y, bw, bh = bbox
    cx = x + bw * rng.uniform(0.1, 0.9)
    cy = y + bh * rng.uniform(0.1, 0.9)
    r = np.sqrt(max_cover * bw * bh / np.pi) * rng.uniform(0.4, 1.0)
    k = int(rng.integers(5, 10))
    angles = np.sort(rng.uniform(0, 2 * np.pi, k))
    radii = r * rng.uniform(0.5, 1.3, k)
    pts = np.rint(np.stack([cx + radii * np.cos(angles), cy + radii * np.sin(angles)], axis=1)).astype(np.int32)
    x0, y0 = np.clip(pts.min(0), 0, [shape[1] - 1, shape[0] - 1])
    x1, y1 = np.clip(pts.max(0) + 1, 1, [shape[1], shape[0]])
    mask = np.zeros((max(int(y1 - y0), 1), max(int(x1 - x0), 1)), np.uint8)
    cv2.fillPoly(mask, [pts - [x0, y0]], 1)
    return mask.astype(bool), (int(x0), int(y0))


@dataclass
class PhotometricAugment:
    """The strong photometric augmentation of the BOP methods (CosyPose's and GDR-Net's kind), for models
    that must hold on frames of another renderer or a real camera: with probability ``prob`` a frame
    goes through a random subset of albumentations' colour, contrast, gamma, blur, noise, JPEG,
    sharpening and random-erasing ops (:meth:`pipeline` lists them with their own probabilities).

    Colours change but hues stay near their own (no channel shuffle): the segmentation still tells a
    brown ape from a green one. Erased patches keep their labels (as GDR-Net): they teach the network to
    see an object through a blemish, not to draw its outline. Reproducible: albumentations' stream is
    seeded from ``rng`` for every frame.
    """

    prob: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.prob <= 1.0:
            raise ValueError(f"PhotometricAugment: prob must be in [0, 1], got {self.prob}")
        self._compose = None

    @property
    def enabled(self) -> bool:
        return self.prob > 0

    @staticmethod
    def pipeline():
        """The albumentations ``Compose`` applied to a chosen frame."""
        import albumentations as A

        return A.Compose([
            A.RandomBrightnessContrast(brightness_limit=0.35, contrast_limit=0.4, p=0.6),
            A.HueSaturationValue(hue_shift_limit=8, sat_shift_limit=50, val_shift_limit=25, p=0.5),
            A.RandomGamma(gamma_limit=(60, 160), p=0.4),
            A.ToGray(p=0.05),
            A.CLAHE(clip_limit=(1, 3), p=0.1),
            A.OneOf([A.GaussianBlur(blur_limit=(3, 7)), A.MotionBlur(blur_limit=(3, 9))], p=0.3),
            A.Sharpen(alpha=(0.1, 0.4), p=0.15),
            A.OneOf([A.GaussNoise(std_range=(0.02, 0.12)), A.ISONoise(intensity=(0.1, 0.6))], p=0.5),
            A.ImageCompression(quality_range=(30, 95), p=0.3),
            A.CoarseDropout(num_holes_range=(1, 6), hole_height_range=(0.02, 0.08),
                            hole_width_range=(0.02, 0.08), fill="random_uniform", p=0.2),
        ])

    def __call__(self, rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Augmented copy of ``rgb`` ``(H, W, 3)`` uint8 (the image itself when the frame is not chosen)."""
        if self.prob <= 0 or rng.random() >= self.prob:
            return rgb
        if self._compose is None:
            self._compose = self.pipeline()
        _seed_each(self._compose, rng)
        return np.ascontiguousarray(self._compose(image=rgb)["image"])


def _seed_each(transform, rng: np.random.Generator) -> None:
    """Seed an albumentations transform and each of its children from ``rng``, every one its own seed:
    ``Compose.set_random_seed`` hands its one seed to every child, whose first draws then agree (the ops
    would fire together or not at all)."""
    transform.set_random_seed(int(rng.integers(2**31 - 1)))
    for child in getattr(transform, "transforms", ()):
        _seed_each(child, rng)


@dataclass
class ObjectColour:
    """Material randomisation after rendering: with probability ``prob`` per instance, the pixels of its
    visible mask get their own saturation (× U(0.3, 1.4)), gamma (U(0.6, 1.6)), brightness (× U(0.6, 1.4))
    and per-channel gains (× U(0.85, 1.15)) — another renderer's or camera's rendition of the same
    surface (washed-out vertex colours, another white balance, another tone curve) while the hue stays.
    """

    prob: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.prob <= 1.0:
            raise ValueError(f"ObjectColour: prob must be in [0, 1], got {self.prob}")

    def __call__(self, rgb: np.ndarray, masks: list[np.ndarray], rng: np.random.Generator) -> np.ndarray:
        """Copy of ``rgb`` ``(H, W, 3)`` uint8 with each chosen mask ``(H, W)`` bool recoloured; ``rgb``
        itself when none is chosen."""
        out = rgb
        levels = np.arange(256, dtype=np.float32) / 255.0
        for mask in masks:
            if self.prob <= 0 or rng.random() >= self.prob:
                continue
            sat, gamma = rng.uniform(0.3, 1.4), rng.uniform(0.6, 1.6)
            gains = rng.uniform(0.6, 1.4) * rng.uniform(0.85, 1.15, 3)
            if not mask.any():
                continue
            if out is rgb:
                out = rgb.copy()
            px = out[mask].astype(np.float32)  # (N, 3)
            grey = px.mean(1, keepdims=True)
            px = np.clip(grey + (px - grey) * sat, 0, 255)
            lut = np.clip((levels ** gamma) * 255.0, 0, 255)
            px = lut[np.clip(np.rint(px), 0, 255).astype(np.int64)] * gains
            out[mask] = np.clip(np.rint(px), 0, 255).astype(np.uint8)
        return out
