"""Where frames come from: image pairs on disk, a dataset split, or any iterable (a camera loop).

A camera loop is three lines::

    est = Estimator.from_checkpoint("run/best.pt")
    for frame, poses in est.stream(camera, K=K, depth_scale=0.001):   # camera yields (rgb, depth)
        cv2.imshow("mpf6d", est.draw(frame, poses)[..., ::-1]); cv2.waitKey(1)

:func:`iter_frames` turns any supported source into :class:`InputFrame` objects: an
:class:`InputFrame`, a dataset :class:`~mpf6d.data.types.Frame`, a ``(rgb, depth)`` or
``(rgb, depth, K)`` tuple, or a dict with keys ``rgb``, ``depth`` and optionally ``K``,
``depth_scale``, ``name``.
"""
from __future__ import annotations

import json
import math
import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from mpf6d.data.units import check_depth_bits
from mpf6d.errors import Mpf6dError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
# Flat folders: "<stem><sep><role>.<ext>", e.g. 000001-color.png / 000001-depth.png, frame_rgb.png / frame_depth.png.
_FLAT_PATTERN = re.compile(r"^(?P<stem>.+?)[-_.](?P<role>color|colour|rgb|depth)$", re.IGNORECASE)


@dataclass
class Camera:
    """A pinhole camera: K ``(3, 3)`` in pixels and, when known, the depth scale in **metres per unit**."""

    K: np.ndarray
    depth_scale: float | None = None
    width: int | None = None
    height: int | None = None
    #: ``depth_scale`` was given for these frames (``--depth-scale``), not read from a camera file: it then
    #: applies to float depth images too (:func:`file_depth_scale`)
    depth_scale_given: bool = False


@dataclass
class InputFrame:
    """One frame as given by a source, before checking (see :mod:`mpf6d.inference.inputs`).

    Attributes:
        rgb: colour image (any accepted layout; files are read as RGB order).
        depth: depth image, metres (float) or integer units with ``depth_scale``.
        K: ``(3, 3)`` intrinsics, or ``None`` to use the stream's default camera.
        depth_scale: metres per depth unit, or ``None`` (float metres / stream default).
        name: a name for output files (image stem, or ``{scene_id:06d}_{im_id:06d}``).
        scene_id, im_id: BOP identifiers when the frame comes from a dataset, else ``None``.
    """

    rgb: Any
    depth: Any
    K: Any = None
    depth_scale: float | None = None
    name: str = "frame"
    scene_id: int | None = None
    im_id: int | None = None


def parse_K(text: str) -> np.ndarray:
    """``"fx,fy,cx,cy"`` (pixels) → ``(3, 3)`` K."""
    try:
        fx, fy, cx, cy = (float(v) for v in text.replace(" ", "").split(","))
    except ValueError:
        raise Mpf6dError(f"--K must be four numbers fx,fy,cx,cy, got '{text}'") from None
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def read_camera(path: str | Path) -> Camera:
    """A BOP ``camera.json`` (``fx, fy, cx, cy``, optional ``depth_scale`` in mm per unit, ``width``,
    ``height``); also accepts ``cam_K`` (9 values, row-major). The depth scale is returned in metres per unit."""
    path = Path(path)
    if not path.is_file():
        raise Mpf6dError("camera file not found", path)
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise Mpf6dError(f"malformed JSON at line {e.lineno}: {e.msg}", path) from None
    if not isinstance(data, dict):
        raise Mpf6dError("expected a JSON object with fx, fy, cx, cy", path)
    try:
        if "cam_K" in data:
            K = np.asarray(data["cam_K"], dtype=np.float64).reshape(3, 3)
        else:
            K = np.array([[data["fx"], 0.0, data["cx"]], [0.0, data["fy"], data["cy"]], [0.0, 0.0, 1.0]], dtype=np.float64)
    except KeyError as e:
        raise Mpf6dError(f"missing key {e.args[0]!r} (BOP camera.json needs fx, fy, cx, cy)", path) from None
    except (TypeError, ValueError):
        raise Mpf6dError("fx, fy, cx, cy (or cam_K) must be numbers", path) from None
    scale = data.get("depth_scale")
    size = {}
    for key in ("width", "height"):
        v = data.get(key)
        if v is not None and not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                                  and v > 0 and v == int(v)):
            raise Mpf6dError(f"{key} must be a positive whole number of pixels, got {v!r}", path)
        size[key] = None if v is None else int(v)
    return Camera(
        K=K,
        depth_scale=None if scale is None else float(scale) * 1e-3,  # BOP: mm per unit → metres per unit
        **size,
    )


def read_rgb(path: str | Path) -> np.ndarray:
    """A colour image file as RGB(A) or grayscale uint8 (channel order converted from OpenCV's BGR)."""
    path = Path(path)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise Mpf6dError("cannot read image (missing or not an image)", path)
    if img.dtype == np.uint16:
        img = (img // 257).astype(np.uint8)  # 16-bit colour → 8-bit
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    elif img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA)
    return img


def read_depth(path: str | Path) -> np.ndarray:
    """A depth image file as stored (uint16 PNG units, or float for TIFF/EXR); an 8-bit image is refused
    with a :class:`~mpf6d.errors.DataError` (a picture of depth, not a depth map)."""
    path = Path(path)
    d = cv2.imread(str(path), cv2.IMREAD_ANYDEPTH | cv2.IMREAD_UNCHANGED)
    if d is None:
        raise Mpf6dError("cannot read depth image (missing or not an image)", path)
    if d.ndim == 3:
        raise Mpf6dError(f"depth image has {d.shape[2]} channels; expected a single-channel (16-bit) image", path)
    check_depth_bits(d, path)
    return d


def find_pairs(folder: str | Path) -> list[tuple[str, Path, Path]]:
    """``(name, rgb_path, depth_path)`` of the RGB-D pairs of a folder, sorted by name.

    Layouts: ``rgb/`` (or ``color/``) and ``depth/`` subfolders with the same file stems (BOP-like), or a
    flat folder of ``<stem>-color.png`` / ``<stem>-depth.png`` (also ``_rgb``, ``_depth``, ...).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise Mpf6dError("frames folder not found", folder)

    def images(d: Path) -> dict[str, Path]:
        return {p.stem: p for p in sorted(d.iterdir()) if p.suffix.lower() in IMAGE_SUFFIXES}

    rgb_dir = next((folder / n for n in ("rgb", "color", "colour") if (folder / n).is_dir()), None)
    if rgb_dir is not None and (folder / "depth").is_dir():
        rgbs, depths = images(rgb_dir), images(folder / "depth")
    else:
        rgbs, depths = {}, {}
        for stem, p in images(folder).items():
            m = _FLAT_PATTERN.match(stem)
            if m:
                (depths if m["role"].lower() == "depth" else rgbs)[m["stem"]] = p
    missing = sorted(set(rgbs) - set(depths))
    if missing:
        raise Mpf6dError(f"no depth image for colour image '{missing[0]}' ({len(missing)} unpaired)", folder)
    if not rgbs:
        raise Mpf6dError("no RGB-D pairs found (expected rgb/ + depth/ subfolders, or <name>-color.png + "
                         "<name>-depth.png)", folder)
    return [(n, rgbs[n], depths[n]) for n in sorted(rgbs)]


def check_camera_size(camera: Camera | None, image: np.ndarray, where: str | Path) -> None:
    """Mpf6dError when ``camera`` states a ``width`` or ``height`` (a BOP ``camera.json``'s) other than the
    image's: its K belongs to another resolution (a resized or cropped frame needs its K scaled too), and
    poses from it would be wrong without any other sign."""
    if camera is None:
        return
    h, w = image.shape[:2]
    for stated, actual, what in ((camera.width, w, "width"), (camera.height, h, "height")):
        if stated is not None and stated != actual:
            raise Mpf6dError(f"the camera's {what} is {stated} px but this image's is {actual} px ({w}x{h}): its K "
                             "does not apply (scale fx, cx by the width ratio and fy, cy by the height ratio for "
                             "a resized image, or give the K of this resolution)", where)


def file_depth_scale(depth: np.ndarray, camera: Camera | None) -> float | None:
    """The depth scale (metres per unit) of a depth image read from a file: the camera's for integer images,
    and for float ones (TIFF / EXR, metres) only when it was given for them (``Camera.depth_scale_given``,
    ``--depth-scale``): a camera file's ``depth_scale`` counts the units of integer PNGs, and applied to
    metres it would shrink the scene a thousandfold."""
    if camera is None:
        return None
    if hasattr(depth, "is_floating_point"):  # a torch tensor (the API takes them too)
        floating = bool(depth.is_floating_point())
    else:
        floating = np.issubdtype(np.asarray(depth).dtype, np.floating)
    if camera.depth_scale_given or not floating:
        return camera.depth_scale
    return None


@dataclass
class BadFrame:
    """A frame of a source that could not be read or checked: which (``name``) and why (``error``).
    Sources yield it instead of raising when asked to go on (``skip_bad=True``)."""

    name: str
    error: Mpf6dError


def frames_from_folder(folder: str | Path, camera: Camera | None = None,
                       skip_bad: bool = False) -> Iterator[InputFrame | BadFrame]:
    """The RGB-D pairs of a folder (see :func:`find_pairs`), read lazily one at a time; the camera's depth
    scale applies to integer depth images only (:func:`file_depth_scale`). A pair that cannot be read
    raises :class:`~mpf6d.errors.Mpf6dError`, or with ``skip_bad`` is yielded as a :class:`BadFrame`
    and the next one follows."""
    for name, rgb_path, depth_path in find_pairs(folder):
        try:
            depth = read_depth(depth_path)
            rgb = read_rgb(rgb_path)
            check_camera_size(camera, rgb, rgb_path)
        except Mpf6dError as e:
            if not skip_bad:
                raise
            yield BadFrame(name, e)
            continue
        yield InputFrame(
            rgb=rgb,
            depth=depth,
            K=None if camera is None else camera.K,
            depth_scale=file_depth_scale(depth, camera),
            name=name,
        )


def frames_from_dataset(dataset: Any, indices: Iterable[int] | None = None,
                        skip_bad: bool = False) -> Iterator[InputFrame | BadFrame]:
    """The frames of an :func:`mpf6d.data.open_dataset` split (depth already in metres, per-frame K); with
    ``skip_bad`` a frame whose images do not read comes as a :class:`BadFrame` instead of stopping."""
    for i in range(len(dataset)) if indices is None else indices:
        try:
            f = dataset[i]
        except Mpf6dError as e:
            if not skip_bad:
                raise
            scene_id, im_id = dataset.frame_id(i)
            yield BadFrame(f"{scene_id:06d}_{im_id:06d}", e)
            continue
        yield InputFrame(rgb=f.rgb, depth=f.depth, K=f.K, name=f"{f.scene_id:06d}_{f.im_id:06d}",
                         scene_id=f.scene_id, im_id=f.im_id)


def as_input_frame(item: Any, index: int = 0) -> InputFrame:
    """One item of a frame source (see the module docstring) as an :class:`InputFrame`."""
    if isinstance(item, InputFrame):
        return item
    if isinstance(item, dict):
        unknown = set(item) - {"rgb", "depth", "K", "depth_scale", "name", "scene_id", "im_id"}
        if unknown or "rgb" not in item or "depth" not in item:
            raise Mpf6dError(f"frame {index}: a dict frame needs keys rgb and depth "
                             f"(optional K, depth_scale, name); unknown: {sorted(unknown)}")
        item = dict(item)
        item.setdefault("name", f"frame_{index:06d}")
        return InputFrame(**item)
    if isinstance(item, (tuple, list)) and len(item) in (2, 3):
        return InputFrame(rgb=item[0], depth=item[1], K=item[2] if len(item) == 3 else None, name=f"frame_{index:06d}")
    if hasattr(item, "rgb") and hasattr(item, "depth") and hasattr(item, "K"):  # a dataset Frame
        scene_id, im_id = getattr(item, "scene_id", None), getattr(item, "im_id", None)
        name = f"{scene_id:06d}_{im_id:06d}" if scene_id is not None and im_id is not None else f"frame_{index:06d}"
        return InputFrame(rgb=item.rgb, depth=item.depth, K=item.K, name=name, scene_id=scene_id, im_id=im_id)
    raise Mpf6dError(f"frame {index}: expected (rgb, depth), (rgb, depth, K), a dict or a Frame, "
                     f"got {type(item).__name__}")


def iter_frames(source: Iterable[Any]) -> Iterator[InputFrame]:
    """Normalise any frame source (an iterable of the items :func:`as_input_frame` accepts); a
    :class:`BadFrame` (a source asked to go on past bad frames) raises its own error here."""
    for i, item in enumerate(source):
        if isinstance(item, BadFrame):
            raise item.error
        yield as_input_frame(item, i)


def prefetch(source: Iterable[Any], ahead: int = 2) -> Iterator[Any]:
    """``source``'s items in order, read in advance by a background thread (``ahead`` items queued and one
    more in hand), so that reading a stream from disk (PNG decoding releases the GIL) overlaps with posing
    the frame before; ``ahead`` < 1: no thread. An error of the source is raised here, at the item where
    it occurred; closing this generator (or leaving a loop over it) stops the thread and closes ``source``."""
    if ahead < 1:
        yield from source
        return
    import queue
    import threading

    q: queue.Queue = queue.Queue(maxsize=ahead)
    stop = threading.Event()
    done = object()

    def put(item: Any) -> bool:
        while not stop.is_set():
            try:
                q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def read() -> None:
        try:
            for item in source:
                if not put((item, None)):
                    return
        except BaseException as e:  # handed to the consumer, raised where the item was due
            put((done, e))
            return
        finally:
            close = getattr(source, "close", None)  # a generator's own clean-up, in the thread that ran it
            if close is not None:
                close()
        put((done, None))

    thread = threading.Thread(target=read, name="mpf6d-prefetch", daemon=True)
    thread.start()
    try:
        while True:
            item, error = q.get()
            if item is done:
                if error is not None:
                    raise error
                return
            yield item
    finally:
        stop.set()
        thread.join(timeout=5.0)
