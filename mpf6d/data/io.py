"""Reading the files of a dataset, with one-line :class:`DataError` messages that name the file.

Images are read as bytes and decoded with ``cv2.imdecode``: a truncated PNG or JPEG is detected from
its missing end marker *before* decoding, so libpng never prints its own error on stderr and the user
sees exactly one line.
"""
from __future__ import annotations

import json
import zlib
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from mpf6d.data.units import check_depth_bits
from mpf6d.errors import DataError

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_JPEG_START = b"\xff\xd8"
_JPEG_END = b"\xff\xd9"

# libyaml's C loader is ~10x faster than the pure-Python one on LineMOD's gt.yml files.
_YAML_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def _read_bytes(path: Path, what: str) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise DataError(f"{what} not found", path) from None
    except IsADirectoryError:
        raise DataError(f"expected a {what} file, found a folder", path) from None
    except OSError as e:
        raise DataError(f"cannot read {what}: {e.strerror}", path) from None


def _check_png_chunks(data: bytes, path: Path, what: str) -> None:
    """Walk the PNG chunks and verify their CRCs (~1 ms for a 640x480 image), so that a truncated or
    corrupt file gets a precise one-line error instead of libpng's own message on stderr."""
    pos, first = len(_PNG_SIGNATURE), True
    while pos + 12 <= len(data):
        length = int.from_bytes(data[pos : pos + 4], "big")
        kind = data[pos + 4 : pos + 8]
        end = pos + 12 + length
        if first and kind != b"IHDR":
            raise DataError(f"cannot decode {what} (malformed PNG: the first chunk is not IHDR)", path)
        if end > len(data):
            break
        if zlib.crc32(data[pos + 4 : pos + 8 + length]) != int.from_bytes(data[end - 4 : end], "big"):
            raise DataError(f"corrupt PNG {what} (CRC error in the {kind.decode('latin-1')} chunk at byte {pos})", path)
        if kind == b"IEND":
            return
        pos, first = end, False
    raise DataError(f"truncated PNG {what} ({len(data)} bytes, the file ends before its IEND chunk)", path)


def _decode_image(path: Path, what: str, flags: int) -> np.ndarray:
    data = _read_bytes(path, what)
    if data.startswith(_PNG_SIGNATURE):
        _check_png_chunks(data, path, what)
    elif data.startswith(_JPEG_START):
        if _JPEG_END not in data[-16:]:
            raise DataError(f"truncated JPEG {what} ({len(data)} bytes, no end marker)", path)
    elif len(data) == 0:
        raise DataError(f"empty {what} file", path)
    # OpenCV logs its own warnings on stderr for broken files; the DataError below says it in one line.
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    try:
        image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags)
    finally:
        cv2.utils.logging.setLogLevel(level)
    if image is None:
        raise DataError(f"cannot decode {what} (not a valid PNG/JPEG image)", path)
    return image


def read_rgb(path: str | Path) -> np.ndarray:
    """An RGB image ``(H, W, 3)`` uint8 (RGB order; grey images are replicated to 3 channels)."""
    path = Path(path)
    image = _decode_image(path, "RGB image", cv2.IMREAD_UNCHANGED)
    if image.dtype != np.uint8:
        # 16-bit colour (rare): keep the 8 most significant bits.
        image = (image >> 8).astype(np.uint8) if image.dtype == np.uint16 else image.astype(np.uint8)
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def read_depth(
    path: str | Path, metres_per_unit: float, shape: tuple[int, int] | None = None
) -> np.ndarray:
    """A depth image ``(H, W)`` float32 in metres: stored value × ``metres_per_unit``; 0 stays missing.

    Args:
        path: a 16-bit (or 32-bit) single-channel image; an 8-bit one is refused (:func:`check_depth_bits`).
        metres_per_unit: metres per stored unit (BOP: ``depth_scale / 1000``; YCB-V: ``1 / factor_depth``).
        shape: the expected ``(H, W)`` (the RGB image's); a different size raises :class:`DataError`.
    """
    path = Path(path)
    depth = _decode_image(path, "depth image", cv2.IMREAD_UNCHANGED)
    if depth.ndim == 3:
        raise DataError(f"depth image has {depth.shape[2]} channels, expected 1", path)
    check_depth_bits(depth, path)
    if shape is not None and depth.shape[:2] != tuple(shape):
        raise DataError(
            f"depth image is {depth.shape[1]}x{depth.shape[0]} but the RGB image is {shape[1]}x{shape[0]}", path
        )
    return depth.astype(np.float32) * np.float32(metres_per_unit)


def read_label_image(path: str | Path, shape: tuple[int, int] | None = None, what: str = "mask") -> np.ndarray:
    """A single-channel label or mask image ``(H, W)`` (its stored integer values; 3-channel → first channel)."""
    path = Path(path)
    image = _decode_image(path, what, cv2.IMREAD_UNCHANGED)
    if image.ndim == 3:
        image = image[..., 0]
    if shape is not None and image.shape[:2] != tuple(shape):
        raise DataError(
            f"{what} is {image.shape[1]}x{image.shape[0]} but the RGB image is {shape[1]}x{shape[0]}", path
        )
    return image


def read_mask(path: str | Path, shape: tuple[int, int] | None = None) -> np.ndarray:
    """A binary mask ``(H, W)`` bool: any non-zero pixel is inside (BOP/LineMOD masks are 0/255)."""
    return read_label_image(path, shape, "mask") > 0


def read_json(path: str | Path) -> Any:
    """Parsed JSON, with a one-line :class:`DataError` for a missing or malformed file."""
    path = Path(path)
    text = _read_bytes(path, "JSON file")
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise DataError(f"malformed JSON at line {e.lineno} column {e.colno}: {e.msg}", path) from None
    except UnicodeDecodeError:
        raise DataError("malformed JSON: not UTF-8 text", path) from None


def read_yaml(path: str | Path) -> Any:
    """Parsed YAML, with a one-line :class:`DataError` for a missing or malformed file."""
    path = Path(path)
    text = _read_bytes(path, "YAML file")
    try:
        return yaml.load(text, Loader=_YAML_LOADER)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        problem = str(getattr(e, "problem", None) or e).replace("\n", " ")
        raise DataError(f"malformed YAML{where}: {problem}", path) from None


def read_lines(path: str | Path, what: str = "list file") -> list[str]:
    """Non-empty, stripped lines of a text file (split lists, classes.txt)."""
    path = Path(path)
    text = _read_bytes(path, what)
    try:
        lines = text.decode("utf-8").splitlines()
    except UnicodeDecodeError:
        raise DataError(f"{what} is not UTF-8 text", path) from None
    return [s.strip() for s in lines if s.strip()]


def require_dir(path: str | Path, what: str) -> Path:
    """``path`` as a Path, or a :class:`DataError` when it is not an existing folder."""
    path = Path(path)
    if not path.is_dir():
        raise DataError(f"{what} not found" if not path.exists() else f"{what} is not a folder", path)
    return path
