"""Tiny datasets in the BOP, LineMOD and YCB-Video layouts, written independently of mpf6d's readers.

Objects are boxes; their depth and masks are rendered exactly by ray casting (numpy), and their model
points are samples of the box surface, so a correct reader and a correct pose give a perfect fit.
Other test files import the writers from here; the tests below check the renderer itself.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import scipy.io
import yaml

# A 180° turn about z, the discrete symmetry of every box (row-major 4x4, translation in mm).
SYM_Z180 = [-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]


@dataclass
class Box:
    """A box object: half extents (m), a pose, an obj_id."""

    obj_id: int
    half: np.ndarray
    R: np.ndarray
    t: np.ndarray


def rotation(axis, angle_deg: float) -> np.ndarray:
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return cv2.Rodrigues(axis * np.deg2rad(angle_deg))[0]


def box_points(half: np.ndarray, n: int = 24) -> np.ndarray:
    """Points ``(6 n^2, 3)`` on the surface of the box with half extents ``half`` (a grid per face)."""
    g = (np.arange(n) + 0.5) / n * 2 - 1
    a, b = np.meshgrid(g, g, indexing="ij")
    a, b = a.ravel(), b.ravel()
    faces = []
    for axis in range(3):
        o = [i for i in range(3) if i != axis]
        for sign in (-1, 1):
            p = np.zeros((len(a), 3))
            p[:, axis] = sign
            p[:, o[0]], p[:, o[1]] = a, b
            faces.append(p)
    return np.concatenate(faces) * half


def render(boxes: list[Box], K: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """Exact depth ``(H, W)`` m (0 = background), visible instance index map ``(H, W)`` (-1 = none) and
    the full (unoccluded) silhouette of each box, by ray casting the pixel centres (within each box's
    projected bounding rectangle)."""
    depth = np.full((height, width), np.inf)
    index = np.full((height, width), -1)
    full = []
    for k, box in enumerate(boxes):
        corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * box.half @ box.R.T + box.t
        uv = corners[:, :2] / corners[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        u0, v0 = np.maximum(np.floor(uv.min(0)).astype(int) - 1, 0)
        u1, v1 = np.minimum(np.ceil(uv.max(0)).astype(int) + 2, [width, height])
        v, u = np.mgrid[v0:v1, u0:u1].astype(np.float64)
        rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
        o = -box.R.T @ box.t  # camera centre in the box frame
        d = rays @ box.R  # ray directions in the box frame (R^T d)
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (-box.half - o) / d
            t2 = (box.half - o) / d
        tmin = np.nanmax(np.minimum(t1, t2), axis=1).reshape(v.shape)
        tmax = np.nanmin(np.maximum(t1, t2), axis=1).reshape(v.shape)
        hit = (tmax >= tmin) & (tmin > 0)
        silhouette = np.zeros((height, width), bool)
        silhouette[v0:v1, u0:u1] = hit
        full.append(silhouette)
        region_depth, region_index = depth[v0:v1, u0:u1], index[v0:v1, u0:u1]
        closer = hit & (tmin < region_depth)
        region_depth[closer] = tmin[closer]  # the ray has z = 1, so the ray parameter is the depth
        region_index[closer] = k
    depth[~np.isfinite(depth)] = 0
    return depth, index, full


def shade(index: np.ndarray, seed: int) -> np.ndarray:
    """An RGB image: a colour per instance on a dark background, with noise."""
    rng = np.random.default_rng(seed)
    colors = np.array([[40, 40, 40], [200, 60, 50], [50, 180, 70], [60, 80, 210], [220, 200, 40]], np.uint8)
    rgb = colors[(index + 1) % len(colors)].astype(np.int16) + rng.integers(-10, 10, index.shape + (3,))
    return np.clip(rgb, 0, 255).astype(np.uint8)


def write_ply(path: Path, points_mm: np.ndarray, binary: bool = False, color=(200, 100, 50)) -> None:
    n = len(points_mm)
    header = (
        f"ply\nformat {'binary_little_endian' if binary else 'ascii'} 1.0\nelement vertex {n}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nelement face 0\n"
        "property list uchar int vertex_indices\nend_header\n"
    )
    if binary:
        rec = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")])
        rec["x"], rec["y"], rec["z"] = points_mm.T
        rec["r"], rec["g"], rec["b"] = color
        path.write_bytes(header.encode() + rec.tobytes())
    else:
        lines = [f"{x:.6f} {y:.6f} {z:.6f} {color[0]} {color[1]} {color[2]}" for x, y, z in points_mm]
        path.write_text(header + "\n".join(lines) + "\n")


def imwrite(path: Path, image: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    assert cv2.imwrite(str(path), image)


# Two objects: 1 is a plain box (not declared symmetric), 2 declares a 180° z symmetry.
HALVES = {1: np.array([0.05, 0.03, 0.02]), 2: np.array([0.04, 0.025, 0.03])}
SMALL_K = np.array([[200.0, 0, 80.0], [0, 200.0, 60.0], [0, 0, 1]])


def bop_scene_boxes(im_id: int, occluded: bool = False) -> list[Box]:
    """Deterministic poses of objects 1 and 2 for image ``im_id``: well separated, or (``occluded``)
    with object 1 in front of part of object 2."""
    x1, x2, z2 = (-0.02, 0.05, 0.75) if occluded else (-0.08, 0.08, 0.6)
    return [
        Box(1, HALVES[1], rotation([1, 2, 0.5], 50 + 17 * im_id), np.array([x1, 0.01 * im_id, 0.55])),
        Box(2, HALVES[2], rotation([0.3, -1, 1], 70 + 23 * im_id), np.array([x2, -0.02, z2 + 0.01 * im_id])),
    ]


def write_bop(root: Path, n_images: int = 3, split: str = "test", depth_scale: float = 0.1,
              transpose_R: bool = False, depth_scale_written: float | None = None, t_unit_mm: bool = True,
              binary_ply: bool = False, occluded: bool = False) -> dict:
    """A BOP dataset at ``root`` with one scene of ``n_images`` 160x120 frames of objects 1 and 2.

    Returns ``{im_id: [Box, ...]}`` (the true poses). ``transpose_R`` writes R column-major;
    ``depth_scale_written`` writes a different depth_scale than the one used to encode the PNGs;
    ``t_unit_mm=False`` writes translations in metres (a mm/m mix); ``occluded`` puts object 1 in front
    of part of object 2.
    """
    models = root / "models"
    models.mkdir(parents=True, exist_ok=True)
    info = {}
    for obj_id, half in HALVES.items():
        pts_mm = box_points(half) * 1000
        write_ply(models / f"obj_{obj_id:06d}.ply", pts_mm, binary=binary_ply)
        size = 2 * half * 1000
        info[str(obj_id)] = {
            "diameter": float(np.linalg.norm(size)), "min_x": -size[0] / 2, "min_y": -size[1] / 2,
            "min_z": -size[2] / 2, "size_x": size[0], "size_y": size[1], "size_z": size[2],
        }
    info["2"]["symmetries_discrete"] = [SYM_Z180[:3] + [0] + SYM_Z180[4:7] + [10.0] + SYM_Z180[8:]]
    (models / "models_info.json").write_text(json.dumps(info))
    (root / "camera.json").write_text(json.dumps(
        {"fx": 200.0, "fy": 200.0, "cx": 80.0, "cy": 60.0, "width": 160, "height": 120, "depth_scale": depth_scale}))
    scene = root / split / "000001"
    cams, gts, infos, truth = {}, {}, {}, {}
    for im_id in range(n_images):
        boxes = bop_scene_boxes(im_id, occluded)
        truth[im_id] = boxes
        depth, index, full = render(boxes, SMALL_K, 160, 120)
        stem = f"{im_id:06d}"
        imwrite(scene / "rgb" / f"{stem}.png", shade(index, im_id))
        imwrite(scene / "depth" / f"{stem}.png", np.rint(depth * 1000 / depth_scale).astype(np.uint16))
        cams[str(im_id)] = {"cam_K": SMALL_K.reshape(-1).tolist(),
                            "depth_scale": depth_scale if depth_scale_written is None else depth_scale_written}
        gts[str(im_id)], infos[str(im_id)] = [], []
        for k, box in enumerate(boxes):
            visible = index == k
            imwrite(scene / "mask_visib" / f"{stem}_{k:06d}.png", visible.astype(np.uint8) * 255)
            imwrite(scene / "mask" / f"{stem}_{k:06d}.png", full[k].astype(np.uint8) * 255)
            R = box.R.T if transpose_R else box.R
            gts[str(im_id)].append({"cam_R_m2c": R.reshape(-1).tolist(),
                                    "cam_t_m2c": (box.t * (1000 if t_unit_mm else 1)).tolist(),
                                    "obj_id": box.obj_id})
            ys, xs = np.nonzero(visible)
            infos[str(im_id)].append({
                "bbox_visib": [int(xs.min()), int(ys.min()), int(np.ptp(xs) + 1), int(np.ptp(ys) + 1)],
                "px_count_visib": int(visible.sum()), "visib_fract": float(visible.sum() / full[k].sum()),
            })
    (scene / "scene_camera.json").write_text(json.dumps(cams))
    (scene / "scene_gt.json").write_text(json.dumps(gts))
    (scene / "scene_gt_info.json").write_text(json.dumps(infos))
    return truth


LM_K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])


def linemod_boxes(folder: int, im_id: int) -> list[Box]:
    """Folder 1: object 1 alone. Folder 2: objects 1 and 2 (entry of 1 listed first, as on the LineMOD table)."""
    own = Box(folder, HALVES[folder], rotation([1, 1, 0.2], 40 + 30 * im_id), np.array([0.01, -0.02, 0.7 + 0.02 * im_id]))
    if folder == 1:
        return [own]
    other = Box(1, HALVES[1], rotation([0, 1, 1], 80), np.array([-0.15, 0.05, 0.8]))
    return [other, own]


def write_linemod(root: Path, mm_models: bool = True) -> dict:
    """``Linemod_preprocessed`` at ``root``: folders 01 (frames 0, 1) and 02 (frames 0, 1, multi-object).

    Frame 0 is in train.txt and frame 1 in test.txt of each folder. Returns ``{(folder, im_id): [Box]}``.
    """
    (root / "models").mkdir(parents=True, exist_ok=True)
    info = {}
    for obj_id, half in HALVES.items():
        scale = 1000 if mm_models else 1
        write_ply(root / "models" / f"obj_{obj_id:02d}.ply", box_points(half) * scale)
        size = 2 * half * 1000
        info[obj_id] = {"diameter": float(np.linalg.norm(size)), "min_x": float(-size[0] / 2),
                        "min_y": float(-size[1] / 2), "min_z": float(-size[2] / 2), "size_x": float(size[0]),
                        "size_y": float(size[1]), "size_z": float(size[2])}
    (root / "models" / "models_info.yml").write_text(yaml.safe_dump(info))
    truth = {}
    for folder in (1, 2):
        d = root / "data" / f"{folder:02d}"
        gt = {}
        for im_id in (0, 1):
            boxes = linemod_boxes(folder, im_id)
            truth[(folder, im_id)] = boxes
            depth, index, _ = render(boxes, LM_K, 640, 480)
            own = [k for k, b in enumerate(boxes) if b.obj_id == folder][0]
            stem = f"{im_id:04d}"
            imwrite(d / "rgb" / f"{stem}.png", shade(index, im_id))
            imwrite(d / "depth" / f"{stem}.png", np.rint(depth * 1000).astype(np.uint16))
            mask = np.repeat((index == own)[..., None], 3, axis=2).astype(np.uint8) * 255  # 3-channel, as LineMOD
            imwrite(d / "mask" / f"{stem}.png", mask)
            gt[im_id] = [{"cam_R_m2c": b.R.reshape(-1).tolist(), "cam_t_m2c": (b.t * 1000).tolist(),
                          "obj_bb": [10, 20, 30, 40], "obj_id": b.obj_id} for b in boxes]
        (d / "gt.yml").write_text(yaml.safe_dump(gt))
        (d / "train.txt").write_text("0000\n")
        (d / "test.txt").write_text("0001\n")
    return truth


YCB_CLASSES = ["002_master_chef_can", "024_bowl", "035_power_drill"]
YCB_HALVES = {1: np.array([0.05, 0.05, 0.07]), 2: np.array([0.08, 0.08, 0.03]), 3: np.array([0.09, 0.03, 0.1])}


def ycbv_boxes(video: int, frame: int) -> list[Box]:
    return [
        Box(2, YCB_HALVES[2], rotation([1, 0, 0.3], 30 + 10 * frame), np.array([-0.1, 0.0, 0.9])),
        Box(3, YCB_HALVES[3], rotation([0.2, 1, 0.4], 60 + 10 * video), np.array([0.12, 0.02, 1.0 + 0.01 * frame])),
    ]


def write_ycbv(root: Path, factor_depth: float = 10000.0, factor_written: float | None = None,
               mm_points: bool = False) -> dict:
    """Original YCB-Video layout at ``root``: video 0000 frames 1, 2 and video 0001 frame 1 (160x120).

    image_sets: train = 0000/000001, 0000/000002; keyframe = 0001/000001. Returns ``{(video, frame): [Box]}``.
    """
    (root / "image_sets").mkdir(parents=True, exist_ok=True)
    (root / "image_sets" / "classes.txt").write_text("\n".join(YCB_CLASSES) + "\n")
    for k, name in enumerate(YCB_CLASSES, start=1):
        (root / "models" / name).mkdir(parents=True, exist_ok=True)
        pts = box_points(YCB_HALVES[k], 12) * (1000 if mm_points else 1)
        np.savetxt(root / "models" / name / "points.xyz", pts, fmt="%.6f")
    truth = {}
    for video, frame in ((0, 1), (0, 2), (1, 1)):
        boxes = ycbv_boxes(video, frame)
        truth[(video, frame)] = boxes
        depth, index, _ = render(boxes, SMALL_K, 160, 120)
        prefix = root / "data" / f"{video:04d}" / f"{frame:06d}"
        imwrite(Path(f"{prefix}-color.png"), shade(index, frame))
        imwrite(Path(f"{prefix}-depth.png"), np.rint(depth * factor_depth).astype(np.uint16))
        label = np.zeros(index.shape, np.uint8)
        for k, b in enumerate(boxes):
            label[index == k] = b.obj_id
        imwrite(Path(f"{prefix}-label.png"), label)
        poses = np.stack([np.concatenate([b.R, b.t[:, None]], 1) for b in boxes], axis=2)
        scipy.io.savemat(f"{prefix}-meta.mat", {
            "poses": poses, "cls_indexes": np.array([[b.obj_id] for b in boxes], np.float64),
            "intrinsic_matrix": SMALL_K, "factor_depth": np.array([[factor_written or factor_depth]]),
            "vertmap": np.zeros((120, 160, 3), np.float32),
        })
    (root / "image_sets" / "train.txt").write_text("0000/000001\n0000/000002\n")
    (root / "image_sets" / "keyframe.txt").write_text("0001/000001\n")
    return truth


def test_render_box_depth_is_exact():
    box = Box(1, np.array([0.05, 0.05, 0.05]), np.eye(3), np.array([0.0, 0.0, 0.5]))
    depth, index, full = render([box], SMALL_K, 160, 120)
    assert depth[60, 80] == 0.45  # front face at z = 0.5 - 0.05
    assert index[60, 80] == 0 and index[0, 0] == -1 and depth[0, 0] == 0
    # The face spans |x| <= 0.05 at z = 0.45: u in 80 ± 22.2 px.
    assert full[0][60, 80 + 22] and not full[0][60, 80 + 23]


def test_render_occlusion_keeps_the_nearest():
    far = Box(1, np.array([0.05, 0.05, 0.05]), np.eye(3), np.array([0.0, 0.0, 0.8]))
    near = Box(2, np.array([0.02, 0.02, 0.02]), np.eye(3), np.array([0.0, 0.0, 0.4]))
    depth, index, full = render([far, near], SMALL_K, 160, 120)
    assert index[60, 80] == 1 and abs(depth[60, 80] - 0.38) < 1e-12
    assert full[0][60, 80]  # the far box's full silhouette includes the occluded centre
