"""Random scene layouts: object and distractor poses, the camera, the backdrop and the light.

Everything is sampled from one ``numpy.random.Generator`` so that a frame is a pure function of its
seed. Poses are homogeneous 4×4 matrices in metres; the ones handed to the renderer are in the camera
frame (OpenCV axes: x right, y down, z forward).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mpf6d.render.config import SynthConfig
from mpf6d.render.renderer import Lighting

# Objects rest this far above the table plane: no coincident faces, so no z-fighting between them.
TABLE_CLEARANCE = 5e-4
CAMERA_ROLL_DEG = 15.0
CAMERA_TRIES = 30
PLACEMENT_TRIES = 60
# Object centres must project this far inside the image border (fraction of the image size).
VIEW_MARGIN = 0.05


@dataclass
class Geometry:
    """What placement needs to know about a mesh (metres): the radius of its footprint on the table
    (about the model z axis), the radius of its bounding sphere about the origin, its lowest z."""

    radius_xy: float
    radius: float
    min_z: float
    height: float

    @classmethod
    def of(cls, vertices: np.ndarray) -> "Geometry":
        v = np.asarray(vertices, dtype=np.float64)
        return cls(float(np.linalg.norm(v[:, :2], axis=1).max()), float(np.linalg.norm(v, axis=1).max()),
                   float(v[:, 2].min()), float(v[:, 2].max() - v[:, 2].min()))


@dataclass
class Placed:
    """A mesh instance: which mesh, its pose in the camera frame (4×4, may contain a uniform scale)."""

    index: int
    pose: np.ndarray
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)


@dataclass
class Scene:
    """One sampled scene.

    Attributes:
        objects: annotated objects (``index`` into the model list); poses camera-frame, no scale.
        distractors: unannotated clutter (``index`` into the distractor pool), scaled poses.
        backdrop: pose of the unit backdrop quad (scaled), or None (background image only).
        backdrop_uv_scale: texture repeats across the quad.
        cam_R_w2c, cam_t_w2c: the camera pose in the world (table) frame, metres.
        lighting: the light, camera frame.
        occluders: occluder panels of a sequence (``index`` into the renderer's panel meshes), scaled
            camera-frame poses; empty for still frames.
    """

    objects: list[Placed]
    distractors: list[Placed]
    backdrop: np.ndarray | None
    backdrop_uv_scale: float
    cam_R_w2c: np.ndarray
    cam_t_w2c: np.ndarray
    lighting: Lighting = field(default_factory=Lighting)
    occluders: list[Placed] = field(default_factory=list)


def _rz(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _pose(R: np.ndarray, t: np.ndarray, scale: float = 1.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R * scale
    T[:3, 3] = t
    return T


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random rotation (Shoemake's quaternion method)."""
    u1, u2, u3 = rng.random(3)
    q = np.array([np.sqrt(1 - u1) * np.sin(2 * np.pi * u2), np.sqrt(1 - u1) * np.cos(2 * np.pi * u2),
                  np.sqrt(u1) * np.sin(2 * np.pi * u3), np.sqrt(u1) * np.cos(2 * np.pi * u3)])
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray, roll: float) -> tuple[np.ndarray, np.ndarray]:
    """World→camera (R, t) of an OpenCV camera at ``eye`` looking at ``target`` (``up`` is image-up)."""
    f = target - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    if np.linalg.norm(r) < 1e-6:  # looking straight along up: any right vector will do
        r = np.cross(f, np.array([1.0, 0.0, 0.0]))
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    R = np.stack([r, d, f])
    c, s = np.cos(roll), np.sin(roll)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ R
    return R, -R @ eye


def _place_discs(rng: np.random.Generator, radii: list[float], fixed: list[tuple[np.ndarray, float]],
                 r_min: float, r_max: float) -> list[np.ndarray | None]:
    """Non-overlapping disc centres in the annulus [r_min, r_max] (grown when crowded); None when a
    disc does not fit after the tries."""
    out: list[np.ndarray | None] = []
    placed = list(fixed)
    for r in radii:
        pos = None
        lim = r_max
        for k in range(PLACEMENT_TRIES):
            rad = np.sqrt(rng.uniform(r_min ** 2, lim ** 2))
            ang = rng.uniform(0, 2 * np.pi)
            p = np.array([rad * np.cos(ang), rad * np.sin(ang)])
            if all(np.linalg.norm(p - q) >= r + rq for q, rq in placed):
                pos = p
                break
            lim *= 1.03
        if pos is not None:
            placed.append((pos, r))
        out.append(pos)
    return out


def _lighting(rng: np.random.Generator) -> Lighting:
    d = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), -rng.uniform(0.3, 1.5)])
    intensity = rng.uniform(0.5, 1.0)
    color = intensity * rng.uniform(0.85, 1.15, 3)
    return Lighting(direction=tuple(d / np.linalg.norm(d)), color=tuple(color),
                    ambient=tuple(np.full(3, rng.uniform(0.15, 0.5)) * rng.uniform(0.9, 1.1, 3)),
                    specular=float(rng.uniform(0.0, 0.5)), shininess=float(rng.uniform(8, 64)))


def _in_view(points_cam: np.ndarray, cfg: SynthConfig) -> bool:
    cam = cfg.camera
    z = points_cam[:, 2]
    if (z <= 0.1).any():
        return False
    u = cam.fx * points_cam[:, 0] / z + cam.cx
    v = cam.fy * points_cam[:, 1] / z + cam.cy
    mu, mv = VIEW_MARGIN * cam.width, VIEW_MARGIN * cam.height
    return bool(((u >= mu) & (u <= cam.width - 1 - mu) & (v >= mv) & (v <= cam.height - 1 - mv)).all())


def sample_scene(rng: np.random.Generator, cfg: SynthConfig, models: list[Geometry],
                 distractor_pool: list[Geometry]) -> Scene:
    """Sample one scene: which objects (each at most once), their poses, clutter, camera, light."""
    n_obj = int(rng.integers(cfg.objects_per_frame[0], cfg.objects_per_frame[1] + 1))
    chosen = rng.permutation(len(models))[:min(n_obj, len(models))]
    n_dis = int(rng.integers(cfg.distractors[0], cfg.distractors[1] + 1)) if distractor_pool else 0
    dis_idx = rng.integers(0, len(distractor_pool), n_dis) if n_dis else np.zeros(0, int)
    dis_scale = rng.uniform(0.7, 1.3, n_dis)
    dis_tint = rng.uniform(0.35, 1.0, (n_dis, 3))
    if cfg.layout == "table":
        return _table_scene(rng, cfg, models, distractor_pool, chosen, dis_idx, dis_scale, dis_tint)
    return _float_scene(rng, cfg, models, distractor_pool, chosen, dis_idx, dis_scale, dis_tint)


def _camera(rng: np.random.Generator, cfg: SynthConfig, target: np.ndarray, centres_w: np.ndarray,
            up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A camera pose around ``target`` whose view contains every object centre (the last try otherwise)."""
    for _ in range(CAMERA_TRIES):
        dist = rng.uniform(*cfg.distance)
        el = np.deg2rad(rng.uniform(*cfg.elevation))
        az = rng.uniform(0, 2 * np.pi)
        eye = target + dist * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        roll = np.deg2rad(rng.uniform(-CAMERA_ROLL_DEG, CAMERA_ROLL_DEG))
        R, t = look_at(eye, target, up, roll)
        if _in_view(centres_w @ R.T + t, cfg):
            break
    return R, t


def _table_scene(rng, cfg, models, pool, chosen, dis_idx, dis_scale, dis_tint) -> Scene:
    radii = [models[i].radius_xy for i in chosen]
    spread = 1.2 * np.sqrt(np.sum(np.square(radii))) + 0.02
    pos = _place_discs(rng, radii, [], 0.0, spread)
    objs_w = []
    for i, p in zip(chosen, pos):
        if p is None:  # did not fit: leave the object out of this frame
            continue
        R = _rz(rng.uniform(0, 2 * np.pi))
        objs_w.append((int(i), _pose(R, np.array([p[0], p[1], TABLE_CLEARANCE - models[i].min_z]))))
    fixed = [(T[:2, 3], models[i].radius_xy) for i, T in objs_w]
    d_radii = [pool[k].radius_xy * s for k, s in zip(dis_idx, dis_scale)]
    d_pos = _place_discs(rng, d_radii, fixed, 0.3 * spread, 1.6 * spread + 0.05)
    dis_w = []
    for k, s, tint, p in zip(dis_idx, dis_scale, dis_tint, d_pos):
        if p is None:
            continue
        R = _rz(rng.uniform(0, 2 * np.pi))
        dis_w.append((int(k), _pose(R, np.array([p[0], p[1], TABLE_CLEARANCE - s * pool[k].min_z]), s),
                      tuple(tint)))
    mean_h = np.mean([models[i].height for i, _ in objs_w]) if objs_w else 0.05
    target = np.array([0.0, 0.0, 0.5 * mean_h]) + rng.normal(0, 0.01, 3)
    centres = np.array([T[:3, 3] for _, T in objs_w]) if objs_w else target[None]
    R, t = _camera(rng, cfg, target, centres, np.array([0.0, 0.0, 1.0]))
    W2C = _pose(R, t)
    table_size = 2 * cfg.distance[1] + 4 * spread + 1.0
    backdrop = W2C @ _pose(_rz(rng.uniform(0, 2 * np.pi)), np.zeros(3), table_size)  # turned texture
    scene = Scene([], [], backdrop, table_size / rng.uniform(0.3, 1.5), R, t, _lighting(rng))
    scene.objects = [Placed(i, W2C @ T) for i, T in objs_w]
    scene.distractors = [Placed(k, W2C @ T, tint) for k, T, tint in dis_w]
    _add_occluder(rng, cfg, scene, models, pool)
    return scene


def _float_scene(rng, cfg, models, pool, chosen, dis_idx, dis_scale, dis_tint) -> Scene:
    radii = [models[i].radius for i in chosen]
    spread = 1.1 * np.cbrt(np.sum(np.power(radii, 3))) + 0.02
    objs_w, spheres = [], []
    for i, r in zip(chosen, radii):
        for _ in range(PLACEMENT_TRIES):
            p = rng.normal(0, 1, 3)
            p *= spread * rng.random() ** (1 / 3) / np.linalg.norm(p)
            if all(np.linalg.norm(p - q) >= r + rq for q, rq in spheres):
                spheres.append((p, r))
                objs_w.append((int(i), _pose(random_rotation(rng), p)))
                break
        spread *= 1.05
    dis_w = []
    for k, s, tint in zip(dis_idx, dis_scale, dis_tint):
        r = pool[k].radius * s
        for _ in range(PLACEMENT_TRIES):
            p = rng.normal(0, 1, 3)
            p *= (spread + r) * rng.uniform(0.6, 1.5) / np.linalg.norm(p)
            if all(np.linalg.norm(p - q) >= r + rq for q, rq in spheres):
                spheres.append((p, r))
                dis_w.append((int(k), _pose(random_rotation(rng), p, s), tuple(tint)))
                break
    target = rng.normal(0, 0.01, 3)
    centres = np.array([T[:3, 3] for _, T in objs_w]) if objs_w else target[None]
    R, t = _camera(rng, cfg, target, centres, random_rotation(rng)[:, 2])
    W2C = _pose(R, t)
    scene = Scene([Placed(i, W2C @ T) for i, T in objs_w],
                  [Placed(k, W2C @ T, tint) for k, T, tint in dis_w], None, 1.0, R, t, _lighting(rng))
    # backdrop plane facing the camera (tilted up to 25°), behind every bounding sphere
    n = np.array([0.0, 0.0, -1.0]) + np.append(rng.uniform(-0.45, 0.45, 2), 0.0)
    n /= np.linalg.norm(n)
    cam_spheres = [(W2C[:3, :3] @ p + W2C[:3, 3], r) for p, r in spheres]
    D = max(r - n @ c for c, r in cam_spheres) + rng.uniform(0.02, 0.4)
    depth_on_axis = -D / n[2]
    half = depth_on_axis * max(cfg.camera.width / cfg.camera.fx, cfg.camera.height / cfg.camera.fy) * 2.0
    z_axis = -n  # the quad's +z normal points away from the camera: any orthonormal frame works
    x_axis = np.cross([0.0, 1.0, 0.0], z_axis)
    x_axis /= np.linalg.norm(x_axis)
    Rq = np.stack([x_axis, np.cross(z_axis, x_axis), z_axis], axis=1)
    if rng.random() < 0.75:
        scene.backdrop = _pose(Rq @ _rz(rng.uniform(0, 2 * np.pi)), np.array([0.0, 0.0, depth_on_axis]), 2 * half)
        scene.backdrop_uv_scale = 2 * half / rng.uniform(0.3, 1.5)
    _add_occluder(rng, cfg, scene, models, pool)
    return scene


def _add_occluder(rng: np.random.Generator, cfg: SynthConfig, scene: Scene, models: list[Geometry],
                  pool: list[Geometry]) -> None:
    """With probability ``cfg.occluder_prob``, a distractor floating between the camera and an object."""
    if not pool or not scene.objects or rng.random() >= cfg.occluder_prob:
        return
    target = scene.objects[int(rng.integers(len(scene.objects)))]
    c = target.pose[:3, 3]
    frac = rng.uniform(0.35, 0.75)
    k = int(rng.integers(len(pool)))
    s = rng.uniform(0.5, 1.0)
    r = pool[k].radius * s
    lateral = np.append(rng.normal(0, 1, 2), 0.0)
    lateral *= models[target.index].radius * frac * rng.random() / max(np.linalg.norm(lateral), 1e-9)
    p = c * frac + lateral
    if p[2] - r < 0.15:
        return
    others = [(o.pose[:3, 3], models[o.index].radius) for o in scene.objects]
    if any(np.linalg.norm(p - q) < r + rq for q, rq in others):
        return
    scene.distractors.append(Placed(k, _pose(random_rotation(rng), p, s), tuple(rng.uniform(0.35, 1.0, 3))))
