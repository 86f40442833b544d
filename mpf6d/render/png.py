"""A fast PNG encoder for the generator's images (8-bit grey/RGB, 16-bit grey).

Encoding, not rendering, is what limits a synthetic data generator on a CPU: OpenCV's encoder spends
most of its time choosing row filters, and the system zlib compresses at ~60 MB/s. Here each kind of
image gets one fixed row filter that suits it (colour: "Up"; depth and masks: none) and the deflate
stream comes from ISA-L (the ``isal`` package, ~4× faster than zlib at level 1 for similar sizes)
when it is installed and the level is ≤ 3, else from zlib. The files are standard PNGs.
"""
from __future__ import annotations

import struct
import zlib

import numpy as np

try:  # optional fast deflate; the output is a standard zlib stream either way
    from isal import isal_zlib as _isal
except ImportError:  # pragma: no cover - depends on the environment
    _isal = None

_SIGNATURE = b"\x89PNG\r\n\x1a\n"
FILTER_NONE, FILTER_UP = 0, 2


def _chunk(tag: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)


def encode_png(img: np.ndarray, level: int = 1, row_filter: int = FILTER_NONE, rle: bool = False) -> bytes:
    """PNG bytes of ``img``: ``(H, W)`` uint8/uint16 or ``(H, W, 3)`` uint8 **RGB**.

    Args:
        level: compression level 0–9 (ISA-L is used for 0–3 when available).
        row_filter: FILTER_NONE or FILTER_UP (difference to the row above, good for photos).
        rle: zlib's run-length strategy when zlib is used (fast; good for masks and filtered photos).
    """
    if img.ndim == 2:
        colour_type = 0
    elif img.ndim == 3 and img.shape[2] == 3:
        colour_type = 2
    else:
        raise ValueError(f"encode_png: unsupported shape {img.shape}")
    if img.dtype == np.uint8:
        bit_depth, raw = 8, np.ascontiguousarray(img)
    elif img.dtype == np.uint16:
        bit_depth, raw = 16, np.ascontiguousarray(img.astype(">u2"))  # PNG samples are big-endian
    else:
        raise ValueError(f"encode_png: unsupported dtype {img.dtype}")
    h, w = img.shape[:2]
    rows = raw.view(np.uint8).reshape(h, -1)
    out = np.empty((h, rows.shape[1] + 1), np.uint8)
    out[:, 0] = row_filter
    if row_filter == FILTER_UP:
        out[0, 1:] = rows[0]
        np.subtract(rows[1:], rows[:-1], out=out[1:, 1:])  # modulo 256, as the PNG filter is defined
    else:
        out[:, 1:] = rows
    if _isal is not None and level <= 3:
        data = _isal.compress(out.data, level)
    else:
        comp = zlib.compressobj(level, zlib.DEFLATED, 15, 9, zlib.Z_RLE if rle else zlib.Z_DEFAULT_STRATEGY)
        data = comp.compress(out.data) + comp.flush()
    header = struct.pack(">IIBBBBB", w, h, bit_depth, colour_type, 0, 0, 0)
    return _SIGNATURE + _chunk(b"IHDR", header) + _chunk(b"IDAT", data) + _chunk(b"IEND", b"")


def encode_rgb(rgb: np.ndarray, level: int = 1) -> bytes:
    """Colour image (RGB order) → PNG."""
    return encode_png(rgb, level, FILTER_UP, rle=True)


def encode_depth(depth_units: np.ndarray, level: int = 1) -> bytes:
    """uint16 depth image → PNG."""
    return encode_png(depth_units, level, FILTER_NONE, rle=False)


def encode_mask(mask: np.ndarray, level: int = 1) -> bytes:
    """bool mask → 0/255 8-bit PNG (the BOP convention)."""
    return encode_png(mask.view(np.uint8) * np.uint8(255), level, FILTER_NONE, rle=True)
