"""Frames our generator did not make: a foreign-domain test set of the six LineMOD meshes (issue #49).

The frames are rendered by Mitsuba 3 (a path tracer; it shares no code with ``mpf6d/render``) with its own
lights and materials, over real photographs that no training frame uses, with a depth-noise model other
than ours, and written in BOP layout, so that ``mpf6d eval`` scores them unchanged:

* **Objects**: 1–4 of the meshes per frame at random rotations 0.55–1.0 m away, either resting on a
  tilted support (a photograph as a lit table top) or floating; occlusions among them as they fall.
* **Look**: principled BSDF on the meshes' vertex colours with random roughness and specularity, one or
  two point lights and a dim environment, 16 samples a pixel; the background is a photograph as an
  emitting wall 1.2–2.5 m away (a random crop, flipped at random).
* **Depth**: the wall's depth is kept in half of the frames and removed (zero) in the others; noise is a
  Kinect-style axial term 1.2 mm + 1.9 mm · (z − 0.4 m)², 1 mm steps, holes on a band along depth edges
  and 0.5 % random dropouts (our generator's model: ``mpf6d.render.noise``).
* **Ground truth**: poses, visible and full masks from Mitsuba's shape-index pass (the full mask of each
  object rendered alone), visible fractions. The camera is LineMOD's with fy = fx (Mitsuba's pinhole has
  square pixels).

Photographs: those that matplotlib (``sample_data``) and scikit-learn (``sklearn.datasets.images``) ship,
plus any ``--photos``; skimage's are used in training and are refused. Parts: ``--split val --seed 901``
chooses levers, ``--split test --seed 902`` is scored once per shipped model. None of it may feed training.

    pip install mitsuba scikit-learn            # or: pip install -e '.[foreign]'
    .venv/bin/python bench/foreign_domain.py --out runs/foreign --split test --seed 902 --frames 100
    mpf6d eval --checkpoint checkpoints/linemod_synth_small.pt --data runs/foreign --split test --out runs/foreign_eval
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from mpf6d.data.dataset import mask_bbox  # the readers' box convention (not the renderer's code)

REPO = Path(__file__).resolve().parents[1]
DEFAULT_MODELS = REPO / ".." / "shared" / "data" / "linemod_models"
#: LineMOD's intrinsics with fy = fx (pixels), 640 × 480
FX, CX, CY, WIDTH, HEIGHT = 572.4114, 325.2611, 242.04899, 640, 480
DEPTH_SCALE_MM = 0.1  # depth PNG unit, millimetres (BOP's depth_scale)
# Mitsuba's perspective camera starts its rays on the near-clip plane: the depth pass's distances are
# counted from there, so this is added back to the optical-axis depth (metres)
NEAR_CLIP_M = 0.01


def shipped_photos() -> list[Path]:
    """Photographs the registries' packages ship (none of them skimage's, which training uses)."""
    found = []
    try:
        import matplotlib

        data = Path(matplotlib.get_data_path()) / "sample_data"
        found += [data / "grace_hopper.jpg", data / "Minduka_Present_Blue_Pack.png"]
    except ImportError:
        pass
    try:
        import sklearn

        images = Path(sklearn.__file__).parent / "datasets" / "images"
        found += [images / "china.jpg", images / "flower.jpg"]
    except ImportError:
        pass
    return [p for p in found if p.is_file()]


def write_ply(path: Path, vertices_m: np.ndarray, faces: np.ndarray, colors: np.ndarray) -> None:
    """A binary PLY with float vertex colours in [0, 1] (what Mitsuba's ``vertex_color`` expects)."""
    v = np.zeros(len(vertices_m), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                        ("r", "<f4"), ("g", "<f4"), ("b", "<f4")])
    v["x"], v["y"], v["z"] = vertices_m.T
    v["r"], v["g"], v["b"] = colors.T
    f = np.zeros(len(faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    f["n"], f["i"] = 3, faces
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(v)}\nproperty float x\nproperty float y\n"
              f"property float z\nproperty float r\nproperty float g\nproperty float b\nelement face {len(f)}\n"
              "property list uchar int vertex_indices\nend_header\n")
    with open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(v.tobytes())
        fh.write(f.tobytes())


def load_meshes(models: Path, tmp: Path) -> dict[int, dict]:
    """obj_id → mesh in metres, its binary PLY for Mitsuba, and its vertices."""
    out = {}
    for ply in sorted(models.glob("obj_*.ply")):
        obj_id = int(ply.stem.split("_")[1])
        mesh = trimesh.load(ply, process=False)
        colors = np.asarray(mesh.visual.vertex_colors, dtype=np.float64)[:, :3] / 255.0
        path = tmp / f"obj_{obj_id:06d}.ply"
        write_ply(path, np.asarray(mesh.vertices) * 0.001, np.asarray(mesh.faces), colors)
        out[obj_id] = {"ply": path, "vertices": np.asarray(mesh.vertices) * 0.001}
    if not out:
        raise SystemExit(f"no obj_*.ply meshes in {models}")
    return out


def matrix(R: np.ndarray, t: np.ndarray):
    import mitsuba as mi

    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return mi.ScalarTransform4f(T.tolist())


def sensor(spp: int) -> dict:
    """Mitsuba's pinhole as the OpenCV camera (x right, y down, z forward): its own frame turned 180° about z."""
    import mitsuba as mi

    fov = float(np.degrees(2 * np.arctan(WIDTH / 2 / FX)))
    return {"type": "perspective", "fov": fov, "fov_axis": "x", "near_clip": NEAR_CLIP_M,
            # Mitsuba's pixel i spans [i, i + 1]; OpenCV's is centred on i: the principal point half a pixel on
            "principal_point_offset_x": -(CX + 0.5 - WIDTH / 2) / WIDTH,
            "principal_point_offset_y": -(CY + 0.5 - HEIGHT / 2) / HEIGHT,
            "to_world": mi.ScalarTransform4f.scale([-1.0, -1.0, 1.0]),
            "film": {"type": "hdrfilm", "width": WIDTH, "height": HEIGHT, "rfilter": {"type": "box"},
                     "pixel_format": "rgb"},
            "sampler": {"type": "independent", "sample_count": spp}}


def photo_crop(photo: np.ndarray, rng: np.random.Generator, size: tuple[int, int], out: Path) -> Path:
    """A random crop (half to all of the photograph's shorter side), flipped at random, saved to ``out``."""
    h, w = photo.shape[:2]
    s = int(rng.uniform(0.5, 1.0) * min(h, w))
    y, x = rng.integers(0, h - s + 1), rng.integers(0, w - s + 1)
    crop = photo[y:y + s, x:x + s]
    if rng.random() < 0.5:
        crop = crop[:, ::-1]
    cv2.imwrite(str(out), cv2.resize(np.ascontiguousarray(crop), size, interpolation=cv2.INTER_AREA))
    return out


def place_objects(meshes: dict, rng: np.random.Generator, k: int, support: bool
                  ) -> tuple[list[tuple[int, np.ndarray, np.ndarray]], tuple[np.ndarray, float] | None]:
    """``k`` distinct objects' (obj_id, R, t) in the camera frame (metres), and the support plane
    (unit normal towards the camera's up side, offset: n · p = offset on it) when they rest on one."""
    ids = rng.choice(sorted(meshes), size=k, replace=False)
    z0 = rng.uniform(0.6, 0.95)
    poses = []
    for o in ids:
        R = Rotation.random(random_state=int(rng.integers(2 ** 31))).as_matrix()
        z = z0 + rng.uniform(-0.08, 0.08)
        x, y = rng.uniform(-0.28, 0.28) * z, rng.uniform(-0.2, 0.2) * z
        poses.append([int(o), R, np.array([x, y, z])])
    plane = None
    if support:
        tilt = np.radians(rng.uniform(20.0, 70.0))  # the table top seen from above at this angle
        n = np.array([0.0, -np.cos(tilt), -np.sin(tilt)])  # up (−y in the image) and towards the camera
        offset = None
        for p in poses:  # each object rests on the plane: its lowest point along n on it
            o, R, t = p
            low = float((meshes[o]["vertices"] @ R.T @ n).min())
            offset = float(n @ t + low) if offset is None else min(offset, float(n @ t + low))
        for p in poses:
            o, R, t = p
            low = float((meshes[o]["vertices"] @ R.T @ n).min())
            p[2] = t - (float(n @ t) + low - offset) * n
        plane = (n, offset)
    return [tuple(p) for p in poses], plane


def scene_dict(meshes: dict, poses, plane, wall: Path, table: Path | None, wall_z: float,
               rng: np.random.Generator, integrator: dict, spp: int, only: int | None = None) -> dict:
    """The Mitsuba scene of one frame; ``only``: that object alone (its full mask)."""
    import mitsuba as mi

    d = {"type": "scene", "integrator": integrator, "sensor": sensor(spp)}
    for i, (o, R, t) in enumerate(poses):
        if only is not None and i != only:
            continue
        d[f"obj{i}"] = {"type": "ply", "filename": str(meshes[o]["ply"]), "to_world": matrix(R, t),
                        "bsdf": {"type": "principled",
                                 "base_color": {"type": "mesh_attribute", "name": "vertex_color"},
                                 "roughness": float(rng.uniform(0.2, 0.8)), "specular": float(rng.uniform(0.2, 0.8))}}
    if only is not None:
        return d
    half_w = wall_z * (WIDTH / 2) / FX * 1.3
    # a rectangle emits along its +z normal: turned half about y to face the camera
    d["wall"] = {"type": "rectangle", "to_world": mi.ScalarTransform4f.translate([0.0, 0.0, wall_z])
                 @ mi.ScalarTransform4f.rotate([0.0, 1.0, 0.0], 180.0) @ mi.ScalarTransform4f.scale([half_w, half_w, 1.0]),
                 "bsdf": {"type": "diffuse", "reflectance": 0.0},
                 "emitter": {"type": "area", "radiance": {"type": "bitmap", "filename": str(wall)}}}
    if plane is not None and table is not None:
        n, offset = plane
        # the rectangle's z axis onto n, centred under the objects
        centre = np.mean([t for _, _, t in poses], axis=0)
        centre = centre - (float(n @ centre) - offset) * n
        z = n
        x = np.cross([0.0, 1.0, 0.0], z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z], axis=1) * 0.45
        d["table"] = {"type": "rectangle", "to_world": matrix(R, centre),
                      "bsdf": {"type": "diffuse", "reflectance": {"type": "bitmap", "filename": str(table)}}}
    for j in range(int(rng.integers(1, 3))):
        pos = [float(rng.uniform(-0.8, 0.8)), float(rng.uniform(-1.0, -0.3)), float(rng.uniform(-0.2, 0.6))]
        d[f"light{j}"] = {"type": "point", "position": pos,
                          "intensity": {"type": "rgb", "value": (rng.uniform(0.6, 1.6, 3) * rng.uniform(0.3, 0.9)).tolist()}}
    d["ambient"] = {"type": "constant", "radiance": {"type": "rgb", "value": float(rng.uniform(0.05, 0.25))}}
    return d


def ray_z(dist: np.ndarray) -> np.ndarray:
    """Mitsuba's depth pass (the distance along each pixel's ray from the near-clip plane, metres; 0: no
    surface) → depth along the optical axis from the camera's centre (metres; 0 stays 0)."""
    v, u = np.mgrid[0:HEIGHT, 0:WIDTH]
    z = dist / np.sqrt(((u - CX) / FX) ** 2 + ((v - CY) / FX) ** 2 + 1.0)
    return np.where(dist > 0, z + NEAR_CLIP_M, 0.0)


def kinect_noise(z: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Axial noise 1.2 mm + 1.9 mm (z − 0.4)², 1 mm steps, holes along depth edges and 0.5 % dropouts."""
    valid = z > 0
    sigma = 0.0012 + 0.0019 * (z - 0.4) ** 2
    out = np.where(valid, z + rng.normal(size=z.shape) * sigma, 0.0)
    out = np.round(out * 1000.0) / 1000.0
    gy, gx = np.gradient(np.where(valid, z, 0.0))
    edge = cv2.dilate(((np.abs(gx) + np.abs(gy)) > 0.02).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    out[edge & (rng.random(z.shape) < 0.5)] = 0.0
    out[rng.random(z.shape) < 0.005] = 0.0
    return out


def render_frame(meshes, photos, rng, spp: int, tmp: Path, index: int) -> dict:
    import mitsuba as mi

    k = int(rng.integers(1, 5))
    support = bool(rng.random() < 0.5)
    keep_wall_depth = bool(rng.random() < 0.5)
    poses, plane = place_objects(meshes, rng, k, support)
    wall = photo_crop(photos[int(rng.integers(len(photos)))], rng, (1024, 1024), tmp / f"wall_{index}.png")
    table = photo_crop(photos[int(rng.integers(len(photos)))], rng, (512, 512), tmp / f"table_{index}.png")
    wall_z = float(rng.uniform(1.2, 2.5))
    look = np.random.default_rng(int(rng.integers(2 ** 31)))  # the same materials in every pass
    state = look.bit_generator.state

    def scene(integrator, passes_spp, only=None):
        look.bit_generator.state = state
        return mi.load_dict(scene_dict(meshes, poses, plane, wall, table, wall_z, look, integrator, passes_spp, only))

    rgb = np.array(mi.render(scene({"type": "path", "max_depth": 4}, spp)))
    rgb = np.clip(np.where(rgb <= 0.0031308, 12.92 * rgb, 1.055 * np.power(np.maximum(rgb, 0), 1 / 2.4) - 0.055), 0, 1)
    aov = {"type": "aov", "aovs": "dd:depth,si:shape_index"}
    sc = scene(aov, 1)
    out = np.array(mi.render(sc, spp=1))
    ids = [s.id() for s in sc.shapes()]
    index_map = np.rint(out[..., 1]).astype(int) - 1  # the pass gives index + 1 (0: no shape)
    dist = out[..., 0]
    label = np.full((HEIGHT, WIDTH), -1)
    for s, name in enumerate(ids):
        if name.startswith("obj"):
            label[(index_map == s) & (dist > 0)] = int(name[3:])
    z = ray_z(dist)
    if not keep_wall_depth:
        wall_idx = ids.index("wall")
        z[(index_map == wall_idx)] = 0.0
    z[dist <= 0] = 0.0
    full = []
    for i in range(len(poses)):
        alone = np.array(mi.render(scene(aov, 1, only=i), spp=1))
        full.append(alone[..., 0] > 0)
    return {"rgb": (rgb * 255 + 0.5).astype(np.uint8), "depth": kinect_noise(z, rng), "label": label,
            "full": full, "poses": poses, "support": support, "wall_depth": keep_wall_depth}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="dataset root (BOP layout)")
    p.add_argument("--split", default="test", help="split folder (val or test)")
    p.add_argument("--seed", type=int, default=902, help="val: 901, test: 902 (no training set uses them)")
    p.add_argument("--frames", type=int, default=100)
    p.add_argument("--spp", type=int, default=16, help="path-tracing samples a pixel")
    p.add_argument("--models", default=str(DEFAULT_MODELS))
    p.add_argument("--photos", nargs="*", default=[], help="more background photographs (not skimage's)")
    args = p.parse_args(argv)
    try:
        import mitsuba as mi
    except ImportError:
        print("bench/foreign_domain.py needs Mitsuba 3: pip install mitsuba (or pip install -e '.[foreign]')",
              file=sys.stderr)
        return 2
    mi.set_variant("scalar_rgb")
    photos_paths = shipped_photos() + [Path(x) for x in args.photos]
    if any("skimage" in str(x) for x in photos_paths):
        print("skimage's photographs are training backgrounds: not for this set", file=sys.stderr)
        return 2
    if not photos_paths:
        print("no photographs: pip install matplotlib scikit-learn, or give --photos", file=sys.stderr)
        return 2
    photos = [cv2.imread(str(x), cv2.IMREAD_COLOR) for x in photos_paths]
    out = Path(args.out)
    scene_dir = out / args.split / "000000"
    for sub in ("rgb", "depth", "mask", "mask_visib"):
        (scene_dir / sub).mkdir(parents=True, exist_ok=True)
    models = Path(args.models)
    (out / "models").mkdir(parents=True, exist_ok=True)
    for f in [*models.glob("obj_*.ply"), models / "models_info.json"]:
        if not (out / "models" / f.name).exists():
            shutil.copy(f, out / "models" / f.name)
    (out / "camera.json").write_text(json.dumps({"cx": CX, "cy": CY, "depth_scale": DEPTH_SCALE_MM, "fx": FX,
                                                 "fy": FX, "height": HEIGHT, "width": WIDTH}, indent=2) + "\n")
    rng = np.random.default_rng(args.seed)
    gt, cam, info = {}, {}, {}
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        meshes = load_meshes(models, tmp)
        for im in range(args.frames):
            fr = render_frame(meshes, photos, rng, args.spp, tmp, im)
            cv2.imwrite(str(scene_dir / "rgb" / f"{im:06d}.png"), cv2.cvtColor(fr["rgb"], cv2.COLOR_RGB2BGR))
            cv2.imwrite(str(scene_dir / "depth" / f"{im:06d}.png"),
                        np.round(fr["depth"] * 1000.0 / DEPTH_SCALE_MM).astype(np.uint16))
            gt[str(im)], info[str(im)] = [], []
            for i, (o, R, t) in enumerate(fr["poses"]):
                visib, full = fr["label"] == i, fr["full"][i]
                cv2.imwrite(str(scene_dir / "mask_visib" / f"{im:06d}_{i:06d}.png"), visib.astype(np.uint8) * 255)
                cv2.imwrite(str(scene_dir / "mask" / f"{im:06d}_{i:06d}.png"), full.astype(np.uint8) * 255)
                gt[str(im)].append({"cam_R_m2c": R.reshape(-1).tolist(), "cam_t_m2c": (t * 1000.0).tolist(),
                                    "obj_id": o})
                n_all, n_vis = int(full.sum()), int(visib.sum())
                info[str(im)].append({"bbox_obj": list(mask_bbox(full)), "bbox_visib": list(mask_bbox(visib)), "px_count_all": n_all,
                                      "px_count_visib": n_vis,
                                      "px_count_valid": int((visib & (fr["depth"] > 0)).sum()),
                                      "visib_fract": n_vis / n_all if n_all else 0.0})
            cam[str(im)] = {"cam_K": [FX, 0.0, CX, 0.0, FX, CY, 0.0, 0.0, 1.0], "depth_scale": DEPTH_SCALE_MM}
            print(f"frame {im + 1}/{args.frames}: {len(fr['poses'])} objects, "
                  f"{'support' if fr['support'] else 'floating'}, wall depth {'kept' if fr['wall_depth'] else 'removed'}"
                  f" ({time.perf_counter() - t0:.0f} s)", flush=True)
    for name, d in (("scene_gt.json", gt), ("scene_camera.json", cam), ("scene_gt_info.json", info)):
        (scene_dir / name).write_text(json.dumps(d, indent=1) + "\n")
    (out / "foreign_domain.json").write_text(json.dumps({
        "renderer": f"mitsuba {mi.__version__} scalar_rgb, path tracer, {args.spp} spp", "seed": args.seed,
        "split": args.split, "frames": args.frames, "photos": [str(x) for x in photos_paths],
        "command": sys.argv}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
