"""A tiny BOP dataset for the training tests, written directly (no renderer needed).

One asymmetric object (three boxes, a distinct colour per face) rendered by splatting dense
surface samples into a z-buffer: exact GT, depth, visible masks. Small frames (``H × W`` ~ 96 × 128)
keep the network fast on 2 cores.
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

FACE_COLOURS = np.array([[230, 40, 40], [40, 200, 60], [40, 80, 230], [230, 210, 40], [200, 60, 200],
                         [40, 210, 210]], np.float64)


def _box_surface(size, centre, n, rng, colour_offset):
    """Random points on a box surface (metres) with a colour per face."""
    size, centre = np.asarray(size, float), np.asarray(centre, float)
    areas = np.array([size[1] * size[2], size[1] * size[2], size[0] * size[2], size[0] * size[2],
                      size[0] * size[1], size[0] * size[1]])
    face = rng.choice(6, n, p=areas / areas.sum())
    u = rng.uniform(-0.5, 0.5, (n, 3)) * size
    axis, sign = face // 2, np.where(face % 2 == 0, -1.0, 1.0)
    u[np.arange(n), axis] = sign * size[axis] / 2
    normals = np.zeros((n, 3))
    normals[np.arange(n), axis] = sign
    colours = FACE_COLOURS[(face + colour_offset) % 6]
    return u + centre, normals, colours


def asym_object(n: int = 60000, seed: int = 0):
    """Points (m), normals and colours of the test object, centred at its bounding-box centre: three
    arms of different lengths along x, y and z (10, 5 and 3.5 cm) from two different ends, so that no
    rotation maps it close to itself (a near-symmetric shape would make ADD ambiguous)."""
    rng = np.random.default_rng(seed)
    parts = [_box_surface((0.10, 0.025, 0.025), (0.0, 0.0, 0.0), n // 2, rng, 0),
             _box_surface((0.025, 0.05, 0.025), (-0.0375, 0.0375, 0.0), n // 4, rng, 2),
             _box_surface((0.025, 0.025, 0.035), (0.0375, 0.0, 0.03), n - n // 2 - n // 4, rng, 4)]
    pts, nrm, col = (np.concatenate(x) for x in zip(*parts))
    pts -= (pts.max(0) + pts.min(0)) / 2
    return pts, nrm, col


def _random_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def render(points, normals, colours, R, t, K, hw):
    """z-buffer splat → rgb (H, W, 3) uint8, depth (H, W) m, mask (H, W) bool."""
    H, W = hw
    cam = points @ R.T + t
    nrm = normals @ R.T
    facing = (nrm * -cam).sum(1) > 0
    cam, nrm, col = cam[facing], nrm[facing], colours[facing]
    uv = cam[:, :2] / cam[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    u, v = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    ok = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    u, v, z, nrm, col = u[ok], v[ok], cam[ok, 2], nrm[ok], col[ok]
    order = np.lexsort((z, v * W + u))  # per pixel, nearest first
    pix = (v * W + u)[order]
    first = np.ones(len(pix), bool)
    first[1:] = pix[1:] != pix[:-1]
    sel = order[first]
    depth = np.zeros(H * W)
    rgb = np.zeros((H * W, 3))
    depth[(v * W + u)[sel]] = z[sel]
    view = -cam[ok][sel] / np.linalg.norm(cam[ok][sel], axis=1, keepdims=True)
    shade = 0.45 + 0.55 * np.clip((nrm[sel] * view).sum(1), 0, 1)
    rgb[(v * W + u)[sel]] = col[sel] * shade[:, None]
    depth = depth.reshape(H, W)
    mask = depth > 0
    # close one-pixel splat holes (median of the 3x3 neighbourhood) inside the silhouette
    closed = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)).astype(bool)
    holes = closed & ~mask
    if holes.any():
        d_med = cv2.medianBlur(depth.astype(np.float32), 3)
        depth[holes] = d_med[holes]
        rgb_img = rgb.reshape(H, W, 3).astype(np.uint8)
        rgb_med = cv2.medianBlur(rgb_img, 3)
        rgb = rgb_img.reshape(-1, 3).astype(float)
        rgb[holes.reshape(-1)] = rgb_med.reshape(-1, 3)[holes.reshape(-1)]
        mask = depth > 0
    return rgb.reshape(H, W, 3).clip(0, 255).astype(np.uint8), depth, mask


def _write_ply_mm(path: Path, points_m: np.ndarray) -> None:
    with open(path, "w") as f:
        f.write(f"ply\nformat ascii 1.0\nelement vertex {len(points_m)}\nproperty float x\nproperty float y\n"
                "property float z\nend_header\n")
        np.savetxt(f, points_m * 1000.0, fmt="%.4f")


def write_bop(root: str | Path, num_frames: int = 4, split: str = "train", hw=(96, 128), seed: int = 0,
              obj_id: int = 1, distance: float = 0.35, extra_split: str | None = None) -> Path:
    """Write a BOP dataset at ``root`` (models/, SPLIT/000000/) with ``num_frames`` frames of one object."""
    root = Path(root)
    pts, nrm, col = asym_object()
    models = root / "models"
    models.mkdir(parents=True, exist_ok=True)
    model_pts = pts[np.random.default_rng(1).choice(len(pts), 3000, replace=False)]
    _write_ply_mm(models / f"obj_{obj_id:06d}.ply", model_pts)
    d = model_pts[:, None] - model_pts[None, ::5]
    diameter = float(np.sqrt((d ** 2).sum(-1)).max())
    ext = model_pts.max(0) - model_pts.min(0)
    (models / "models_info.json").write_text(json.dumps({str(obj_id): {
        "diameter": diameter * 1000, "min_x": float(model_pts[:, 0].min() * 1000),
        "min_y": float(model_pts[:, 1].min() * 1000), "min_z": float(model_pts[:, 2].min() * 1000),
        "size_x": float(ext[0] * 1000), "size_y": float(ext[1] * 1000), "size_z": float(ext[2] * 1000)}}))
    H, W = hw
    K = np.array([[220.0, 0, W / 2 - 0.5], [0, 220.0, H / 2 - 0.5], [0, 0, 1]])
    for s_i, sp in enumerate([split] + ([extra_split] if extra_split else [])):
        rng = np.random.default_rng(seed + 100 * s_i)
        scene = root / sp / "000000"
        for sub in ("rgb", "depth", "mask_visib"):
            (scene / sub).mkdir(parents=True, exist_ok=True)
        cams, gts, infos = {}, {}, {}
        for im in range(num_frames):
            R = _random_rotation(rng)
            t = np.array([rng.uniform(-0.03, 0.03), rng.uniform(-0.02, 0.02), distance + rng.uniform(-0.03, 0.03)])
            rgb, depth, mask = render(pts, nrm, col, R, t, K, hw)
            bg = rng.integers(20, 60, 3)
            rgb[~mask] = bg
            cv2.imwrite(str(scene / "rgb" / f"{im:06d}.png"), rgb[:, :, ::-1])
            cv2.imwrite(str(scene / "depth" / f"{im:06d}.png"), np.round(depth * 10000).astype(np.uint16))
            cv2.imwrite(str(scene / "mask_visib" / f"{im:06d}_000000.png"), mask.astype(np.uint8) * 255)
            cams[str(im)] = {"cam_K": K.reshape(-1).tolist(), "depth_scale": 0.1}
            gts[str(im)] = [{"cam_R_m2c": R.reshape(-1).tolist(), "cam_t_m2c": (t * 1000).tolist(), "obj_id": obj_id}]
            ys, xs = np.nonzero(mask)
            bb = [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]
            infos[str(im)] = [{"bbox_obj": bb, "bbox_visib": bb, "px_count_visib": int(mask.sum()),
                               "visib_fract": 1.0}]
        (scene / "scene_camera.json").write_text(json.dumps(cams))
        (scene / "scene_gt.json").write_text(json.dumps(gts))
        (scene / "scene_gt_info.json").write_text(json.dumps(infos))
    return root
