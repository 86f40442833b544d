"""Overlays of estimated poses on the colour image (OpenCV drawing, RGB order in and out).

For each pose: the object's model points projected with the estimated pose as **green dots** (as in the
paper's qualitative figure; drawn last, on top), its 3D model box in the object's colour, its axes (x red,
y green, z blue, half the object's diameter long) and a label ``name 0.93`` (confidence).
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np

from mpf6d.errors import Mpf6dError

GREEN = (0, 255, 0)
AXIS_COLOURS = ((255, 0, 0), (0, 255, 0), (0, 0, 255))  # x, y, z in RGB
# Box/label colours, one per object (by obj_id); none is pure green so the model points stay readable.
PALETTE = ((255, 160, 0), (0, 200, 255), (255, 60, 200), (255, 255, 0), (160, 100, 255), (255, 90, 90),
           (0, 140, 255), (200, 200, 200))
# The 12 edges of a box whose corners are indexed 4*ix + 2*iy + iz (ObjectModel.bbox_corners' order).
BOX_EDGES = tuple((a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1)
_MIN_Z_M = 1e-3  # points closer than 1 mm to (or behind) the camera are not drawn


class PoseLike(Protocol):
    obj_id: int
    name: str
    R: np.ndarray
    t: np.ndarray
    confidence: float


def _project(points_m: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels ``(P, 2)`` of model points ``(P, 3)`` under pose (R, t), and which are in front of the camera."""
    cam = points_m @ np.asarray(R, dtype=np.float64).T + np.asarray(t, dtype=np.float64)
    front = cam[:, 2] > _MIN_Z_M
    uvw = cam @ np.asarray(K, dtype=np.float64).T
    uv = uvw[:, :2] / np.where(front, uvw[:, 2], 1.0)[:, None]
    return uv, front


def box_corners(points_m: np.ndarray) -> np.ndarray:
    """The 8 corners ``(8, 3)`` of the axis-aligned box of model points, metres (index 4*ix + 2*iy + iz)."""
    lo, hi = points_m.min(0), points_m.max(0)
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


def subsample_points(points_m: np.ndarray, max_points: int, seed: int = 0) -> np.ndarray:
    """At most ``max_points`` of the model points, a fixed-seed random subset (the same on every frame)."""
    if len(points_m) <= max_points:
        return points_m
    idx = np.random.default_rng(seed).choice(len(points_m), size=max_points, replace=False)
    return points_m[np.sort(idx)]


def draw_poses(
    rgb: np.ndarray,
    poses: Iterable[PoseLike],
    K: np.ndarray,
    models: Mapping[int, Any],
    max_points: int = 1000,
    show_box: bool = True,
    show_axes: bool = True,
    show_label: bool = True,
    mask_alpha: float = 0.0,
) -> np.ndarray:
    """The colour image ``(H, W, 3)`` uint8 with the poses drawn (a copy; ``rgb`` is not modified).

    Args:
        rgb: ``(H, W, 3)`` uint8 RGB.
        poses: estimates with ``obj_id, name, R (3, 3), t (3,) metres, confidence`` (and ``mask`` when
            ``mask_alpha > 0``).
        K: ``(3, 3)`` intrinsics in pixels.
        models: obj_id → object with ``points (P, 3)`` metres (e.g. :class:`~mpf6d.data.types.ObjectModel`);
            an estimate of an object without a model gets only its label at the projected origin.
        max_points: model points drawn per object (fixed subset).
        mask_alpha: opacity of the predicted mask tint (0 = no tint).
    """
    img = np.ascontiguousarray(rgb, dtype=np.uint8).copy()
    if img.ndim != 3 or img.shape[2] != 3:
        raise Mpf6dError(f"draw_poses needs an (H, W, 3) uint8 image, got shape {img.shape}")
    H, W = img.shape[:2]
    poses = list(poses)
    for p in poses:
        colour = PALETTE[int(p.obj_id) % len(PALETTE)]
        mask = getattr(p, "mask", None)
        if mask_alpha > 0 and mask is not None and mask.shape == (H, W):
            img[mask] = ((1 - mask_alpha) * img[mask] + mask_alpha * np.array(colour)).astype(np.uint8)
    for p in poses:
        colour = PALETTE[int(p.obj_id) % len(PALETTE)]
        model = models.get(int(p.obj_id))
        anchor = None
        if model is not None:
            pts = np.asarray(model.points, dtype=np.float64)
            corners_uv, corners_front = _project(box_corners(pts), p.R, p.t, K)
            if show_box and corners_front.all():
                c = np.round(corners_uv).astype(np.int64)
                for a, b in BOX_EDGES:
                    cv2.line(img, (int(c[a, 0]), int(c[a, 1])), (int(c[b, 0]), int(c[b, 1])), colour, 1, cv2.LINE_AA)
                anchor = (int(c[:, 0].min()), int(c[:, 1].min()))
            diameter = float(getattr(model, "diameter", 0.0) or np.linalg.norm(pts.max(0) - pts.min(0)))
            axis_len = 0.5 * diameter
        else:
            axis_len = 0.05
        if show_axes:
            ends = np.vstack([np.zeros(3), np.eye(3) * axis_len])
            ends_uv, ends_front = _project(ends, p.R, p.t, K)
            if ends_front.all():
                o = (int(round(ends_uv[0, 0])), int(round(ends_uv[0, 1])))
                for k in range(3):
                    e = (int(round(ends_uv[k + 1, 0])), int(round(ends_uv[k + 1, 1])))
                    cv2.line(img, o, e, AXIS_COLOURS[k], 2, cv2.LINE_AA)
                anchor = anchor or o
        if show_label and anchor is not None:
            label = f"{p.name} {float(p.confidence):.2f}"
            (tw, th), base = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)
            x = int(np.clip(anchor[0], 0, max(W - tw - 2, 0)))
            y = int(np.clip(anchor[1] - 4, th + 2, H - 2))
            cv2.rectangle(img, (x, y - th - 2), (x + tw + 2, y + base - 1), (0, 0, 0), -1)
            cv2.putText(img, label, (x + 1, y - 1), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, cv2.LINE_AA)
    # The model points last, on top of boxes, axes and labels: they are what shows the pose's quality.
    for p in poses:
        model = models.get(int(p.obj_id))
        if model is None:
            continue
        uv, front = _project(subsample_points(np.asarray(model.points, dtype=np.float64), max_points), p.R, p.t, K)
        ui = np.round(uv[front]).astype(np.int64)
        ui = ui[(ui[:, 0] >= 0) & (ui[:, 0] < W) & (ui[:, 1] >= 0) & (ui[:, 1] < H)]
        for du, dv in ((1, 0), (0, 1), (1, 1), (0, 0)):  # 2×2 dots, visible at 640×480
            img[np.clip(ui[:, 1] + dv, 0, H - 1), np.clip(ui[:, 0] + du, 0, W - 1)] = GREEN
    return img


def write_png(path: str | Path, rgb: np.ndarray) -> Path:
    """Write an RGB uint8 image as PNG (creating the folder); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR)):
        raise Mpf6dError("cannot write PNG", path)
    return path
