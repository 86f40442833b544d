"""Backgrounds: procedural textures (the default), images from a folder, or real photographs.

A background is used twice per frame: as the texture of the table or backdrop plane, and behind it
where the camera sees past the plane. All images are RGB uint8 ``(size, size, 3)``.

Real photographs as backgrounds are the domain randomisation that lets a network trained on rendered
frames hold on camera frames. :data:`SKIMAGE_PHOTOS` names the photographs that scikit-image ships inside
its wheel (``skimage/data``, no download): ``--backgrounds skimage`` uses them. With ``photo_share`` < 1
each background is a photograph with that probability and a procedural texture otherwise, so that the
network sees both kinds of surface.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from mpf6d.errors import DataError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
SKIMAGE = "skimage"  # the --backgrounds value that names scikit-image's photographs
# Photographs and photographic textures in scikit-image's wheel (colour and grey; no logos, drawings,
# binary silhouettes or synthetic test patterns, which the procedural textures already cover).
SKIMAGE_PHOTOS = ("astronaut.png", "brick.png", "camera.png", "chelsea.png", "clock_motion.png", "coffee.png",
                  "coins.png", "grass.png", "gravel.png", "hubble_deep_field.jpg", "ihc.png", "moon.png",
                  "motorcycle_left.png", "motorcycle_right.png", "page.png", "retina.jpg", "rocket.jpg", "text.png")


def skimage_photos() -> list[Path]:
    """The files of :data:`SKIMAGE_PHOTOS` in the installed scikit-image (DataError when it is missing)."""
    try:
        import skimage.data
    except ImportError as e:
        raise DataError("--backgrounds skimage needs scikit-image (pip install scikit-image)") from e
    root = Path(skimage.data.__file__).parent
    files = [root / name for name in SKIMAGE_PHOTOS if (root / name).is_file()]
    if not files:
        raise DataError("scikit-image's bundled photographs are missing from its data folder", root)
    return files


def background_files(folder: str | Path | None) -> list[Path]:
    """The image files that ``folder`` names: ``"skimage"`` (:data:`SKIMAGE_PHOTOS`), a folder of images
    (png/jpg/bmp/tif, searched recursively), or None (none: procedural textures). DataError for a folder
    that is missing or holds no image."""
    if folder is None:
        return []
    if str(folder) == SKIMAGE:
        return skimage_photos()
    folder = Path(folder)
    if not folder.is_dir():
        raise DataError("background folder does not exist", folder)
    files = sorted(p for p in folder.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise DataError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in the background folder", folder)
    return files


def _palette(rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` random colours (float RGB in [0, 1]) of moderate saturation, like real surfaces."""
    hsv = np.stack([rng.uniform(0, 180, n), rng.uniform(0, 200, n), rng.uniform(40, 255, n)], -1)
    return cv2.cvtColor(hsv.astype(np.uint8)[None], cv2.COLOR_HSV2RGB)[0].astype(np.float32) / 255.0


def _noise(rng: np.random.Generator, size: int, octaves: tuple[int, ...]) -> np.ndarray:
    """Smooth value noise ``(size, size)`` in [0, 1] from random grids of the given resolutions."""
    out = np.zeros((size, size), np.float32)
    total = 0.0
    for k, res in enumerate(octaves):
        w = 0.5 ** k
        out += w * cv2.resize(rng.random((res, res), dtype=np.float32), (size, size), interpolation=cv2.INTER_CUBIC)
        total += w
    out /= total
    lo, hi = out.min(), out.max()
    return (out - lo) / max(hi - lo, 1e-6)


def procedural_texture(rng: np.random.Generator, size: int = 512) -> np.ndarray:
    """A random texture: coloured noise, tiles, wood-like stripes or random shapes."""
    kind = int(rng.integers(4))
    pal = _palette(rng, 3)
    if kind == 0:  # coloured multi-scale noise (stone, fabric, carpet)
        n = _noise(rng, size, (4, 16, 64, 128))[..., None]
        img = pal[0] * (1 - n) + pal[1] * n
    elif kind == 1:  # tiles with grout
        cells = int(rng.integers(3, 16))
        idx = rng.integers(0, 2, (cells, cells))
        grid = cv2.resize(idx.astype(np.uint8), (size, size), interpolation=cv2.INTER_NEAREST)
        img = np.where(grid[..., None] > 0, pal[0], pal[1])
        step = size / cells
        lw = max(1, int(rng.integers(1, 6)))
        for k in range(cells + 1):
            p = int(k * step)
            img[max(0, p - lw):p + lw] = pal[2]
            img[:, max(0, p - lw):p + lw] = pal[2]
        img = img * (0.85 + 0.3 * _noise(rng, size, (32, 128))[..., None])
    elif kind == 2:  # wood-like stripes
        y = np.linspace(0, 1, size, dtype=np.float32)[:, None]
        freq = rng.uniform(5, 40)
        warp = _noise(rng, size, (4, 8)) * rng.uniform(0.5, 3)
        s = 0.5 + 0.5 * np.sin(2 * np.pi * (freq * y + warp))
        img = pal[0] * (1 - s[..., None]) + pal[1] * s[..., None]
        if rng.random() < 0.5:
            img = np.ascontiguousarray(np.transpose(img, (1, 0, 2)))
    else:  # random shapes on a noisy base
        base = _noise(rng, size, (8, 32))[..., None]
        img = np.ascontiguousarray(pal[0] * (0.7 + 0.3 * base))
        for _ in range(int(rng.integers(5, 30))):
            c = tuple(float(x) for x in _palette(rng, 1)[0])
            p = tuple(int(v) for v in rng.integers(0, size, 2))
            if rng.random() < 0.5:
                q = tuple(int(v) for v in rng.integers(0, size, 2))
                cv2.rectangle(img, p, q, c, -1)
            else:
                cv2.circle(img, p, int(rng.integers(5, size // 4)), c, -1)
    return np.clip(img * 255, 0, 255).astype(np.uint8)


def _vary(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A cheap random variant of a texture: a brightness/contrast change per channel (the backdrop's
    random rotation provides the geometric variation)."""
    gain = rng.uniform(0.7, 1.3, 3)
    bias = rng.uniform(-20, 20)
    lut = np.clip(np.arange(256)[:, None] * gain[None] + bias, 0, 255).astype(np.uint8)  # (256, 3)
    return cv2.LUT(np.ascontiguousarray(img), lut[None])


class BackgroundSource:
    """Backgrounds for frames: procedural, or random crops of images (a folder, or scikit-image's photos).

    Procedural textures cost tens of milliseconds each, so a bank of ``bank_size`` textures is built
    lazily (texture k from the seed (seed, k), so any process builds the same one) and each frame draws
    a random variant of one of them.

    Args:
        folder: a folder of images (png/jpg/bmp/tif), ``"skimage"`` for :data:`SKIMAGE_PHOTOS`, or None
            for procedural textures.
        seed: seed of the procedural bank.
        photo_share: with images, the probability that a background is one of them (else procedural).
    """

    def __init__(self, folder: str | Path | None = None, seed: int = 0, bank_size: int = 48,
                 size: int = 512, photo_share: float = 1.0) -> None:
        self.files: list[Path] = []
        self.seed, self.bank_size, self.size = seed, bank_size, size
        if not 0.0 <= photo_share <= 1.0:
            raise DataError(f"background photo share {photo_share}: a probability in [0, 1]")
        self.photo_share = float(photo_share)
        self._bank: dict[int, np.ndarray] = {}
        self._photos: dict[int, np.ndarray] = {}
        self.files = background_files(folder)

    def fingerprint(self) -> list[list]:
        """Names and sizes of the images (part of the dataset identity)."""
        return [[str(p.name), p.stat().st_size] for p in self.files]

    def _texture(self, k: int) -> np.ndarray:
        if k not in self._bank:
            rng = np.random.default_rng(np.random.SeedSequence([self.seed, 7, k]))
            self._bank[k] = procedural_texture(rng, self.size)
        return self._bank[k]

    def _photo(self, k: int) -> np.ndarray:
        if k not in self._photos:
            # Pillow (a dependency of matplotlib and scikit-image), not OpenCV: libpng warns on stderr about
            # the ICC profiles of some photographs (skimage's page.png) in every render process
            from PIL import Image

            try:
                with Image.open(self.files[k]) as im:
                    img = np.asarray(im.convert("RGB"))  # grey and palette files become RGB
            except (OSError, ValueError) as e:
                raise DataError(f"cannot read background image ({e})", self.files[k]) from None
            if len(self._photos) > 64:  # bound the memory of the image cache
                self._photos.pop(next(iter(self._photos)))
            self._photos[k] = np.ascontiguousarray(img)
        return self._photos[k]

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        """One background ``(size, size, 3)`` uint8 RGB."""
        # photo_share == 1 draws nothing extra, so datasets rendered before the share existed stay the same
        if not self.files or (self.photo_share < 1.0 and rng.random() >= self.photo_share):
            return _vary(self._texture(int(rng.integers(self.bank_size))), rng)
        img = self._photo(int(rng.integers(len(self.files))))
        h, w = img.shape[:2]
        side = max(1, int(min(h, w) * rng.uniform(0.5, 1.0)))
        y0, x0 = int(rng.integers(0, h - side + 1)), int(rng.integers(0, w - side + 1))
        crop = np.ascontiguousarray(img[y0:y0 + side, x0:x0 + side])
        return cv2.resize(crop, (self.size, self.size), interpolation=cv2.INTER_AREA)
