"""Rendering one synthetic frame with its exact ground truth (BOP ``scene_gt``/``scene_gt_info`` fields).

A frame is a pure function of (config, models, seed, split, index): its random generator is seeded from
those, so frames do not depend on which process renders them or in which order.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from mpf6d.render import primitives as P
from mpf6d.render.backgrounds import BackgroundSource
from mpf6d.render.config import SynthConfig
from mpf6d.render.mesh import RenderMesh
from mpf6d.render.renderer import DrawItem, Renderer
from mpf6d.render.scene import Geometry, Scene, sample_scene
from mpf6d.render.sensor import NoiseField, apply_depth_noise, apply_rgb_noise

SPLIT_CODES = {"train": 0, "test": 1}
DISTRACTOR_POOL_SIZE = 14
DISTRACTOR_INST_ID = 65535  # in the id map: clutter, neither background nor an annotated object
TEXTURE_SIZE = 256


def frame_rng(seed: int, split: str, index: int) -> np.random.Generator:
    """The random generator of frame ``index`` of ``split``: independent streams per split and frame."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), SPLIT_CODES[split], int(index)]))


@dataclass
class InstanceGT:
    """Ground truth of one annotated object in a frame.

    ``R``/``t``: model → camera (t metres); masks ``(H, W)`` bool (full silhouette, visible part);
    boxes ``[x, y, w, h]`` (BOP; ``[-1, -1, -1, -1]`` when nothing is visible); pixel counts as in BOP
    (``px_count_all`` includes silhouette pixels outside the image).
    """

    obj_id: int
    R: np.ndarray
    t: np.ndarray
    mask: np.ndarray
    mask_visib: np.ndarray
    px_count_all: int
    px_count_valid: int
    px_count_visib: int
    visib_fract: float
    bbox_obj: list[int]
    bbox_visib: list[int]


@dataclass
class FrameResult:
    """rgb ``(H, W, 3)`` uint8; depth ``(H, W)`` float32 m after the sensor model (0 = missing);
    depth_exact: the rendered depth before noise; camera pose world → camera; per-stage CPU seconds
    of this process (robust to other load on the machine)."""

    rgb: np.ndarray
    depth: np.ndarray
    depth_exact: np.ndarray
    cam_R_w2c: np.ndarray
    cam_t_w2c: np.ndarray
    instances: list[InstanceGT]
    timings: dict[str, float] = field(default_factory=dict)


def _bbox(mask: np.ndarray, dx: int = 0, dy: int = 0) -> list[int]:
    rows = np.flatnonzero(mask.any(1))
    if len(rows) == 0:
        return [-1, -1, -1, -1]
    cols = np.flatnonzero(mask.any(0))
    return [int(cols[0] - dx), int(rows[0] - dy), int(cols[-1] - cols[0] + 1), int(rows[-1] - rows[0] + 1)]


def distractor_pool(seed: int) -> list[RenderMesh]:
    """Random clutter shapes (boxes, cylinders, cones, ellipsoids, tori) with patterns, from ``seed``."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 11]))
    pool = []
    for k in range(DISTRACTOR_POOL_SIZE):
        a, b = (tuple(float(x) for x in rng.uniform(0.2, 1.0, 3)) for _ in range(2))
        color = [P.solid(a), P.stripes(a, b, int(rng.integers(3)), float(rng.uniform(0.01, 0.05))),
                 P.checker(a, b, float(rng.uniform(0.01, 0.03))),
                 P.dots(a, b, float(rng.uniform(0.015, 0.03)), 0.005)][int(rng.integers(4))]
        kind = k % 5
        if kind == 0:
            part = P.box(tuple(rng.uniform(0.02, 0.12, 3)), color=color, step=0.01)
        elif kind == 1:
            part = P.merge(P.cylinder(float(rng.uniform(0.015, 0.05)), float(rng.uniform(0.03, 0.15)), color=color,
                                      step=0.01))
        elif kind == 2:
            part = P.merge(P.cylinder(float(rng.uniform(0.02, 0.05)), float(rng.uniform(0.04, 0.12)), color=color,
                                      radius_top=float(rng.uniform(0.0, 0.015)), step=0.01))
        elif kind == 3:
            part = P.ellipsoid(tuple(rng.uniform(0.015, 0.06, 3)), color=color, step=0.01)
        else:
            part = P.torus(float(rng.uniform(0.025, 0.05)), float(rng.uniform(0.007, 0.02)), color=color, axis="z",
                           step=0.01)
        pool.append(RenderMesh.from_part(part, f"distractor_{k}"))
    return pool


OCCLUDER_PANELS = 4


def occluder_panels(seed: int) -> list[RenderMesh]:
    """Patterned square panels (1 × 1 × 0.02, scaled when drawn) that pass in front of objects in
    sequences, from ``seed``."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 17]))
    panels = []
    for k in range(OCCLUDER_PANELS):
        a, b = (tuple(float(x) for x in rng.uniform(0.1, 1.0, 3)) for _ in range(2))
        color = [P.solid(a), P.stripes(a, b, int(rng.integers(2)), float(rng.uniform(0.1, 0.4))),
                 P.checker(a, b, float(rng.uniform(0.08, 0.25))), P.dots(a, b, float(rng.uniform(0.12, 0.25)), 0.04)][k]
        panels.append(RenderMesh.from_part(P.box((1.0, 1.0, 0.02), color=color, step=0.05), f"occluder_{k}"))
    return panels


def _backdrop_quad() -> RenderMesh:
    v = np.array([[-0.5, -0.5, 0], [0.5, -0.5, 0], [0.5, 0.5, 0], [-0.5, 0.5, 0]], np.float32)
    n = np.tile(np.array([0, 0, 1], np.float32), (4, 1))
    uv = (v[:, :2] + 0.5).astype(np.float32)
    return RenderMesh(v, np.array([[0, 1, 2], [0, 2, 3]]), n, np.ones((4, 3), np.float32), uv, None, "backdrop")


class FrameRenderer:
    """Renders frames of one dataset (one GL context; create one per process).

    Args:
        meshes: the annotated objects' meshes (metres).
        obj_ids: their BOP object ids, same order.
        cfg: the generator settings.
    """

    def __init__(self, meshes: list[RenderMesh], obj_ids: list[int], cfg: SynthConfig) -> None:
        cam = cfg.camera
        self.cfg = cfg
        self.obj_ids = list(obj_ids)
        self.renderer = Renderer(cam.width, cam.height, cam.K, near=0.05, far=2 * cfg.distance[1] + 50.0)
        self.meshes = meshes
        self.handles = [self.renderer.add_mesh(m) for m in meshes]
        self.geometry = [Geometry.of(m.vertices) for m in meshes]
        self.pool = distractor_pool(cfg.seed)
        self.pool_handles = [self.renderer.add_mesh(m) for m in self.pool]
        self.pool_geometry = [Geometry.of(m.vertices) for m in self.pool]
        self.backdrop = self.renderer.add_mesh(_backdrop_quad(), textured=True)
        self.backdrop_tex = self.renderer.add_texture(np.zeros((TEXTURE_SIZE, TEXTURE_SIZE, 3), np.uint8))
        self.backgrounds = BackgroundSource(cfg.backgrounds, seed=cfg.seed, size=TEXTURE_SIZE,
                                            photo_share=cfg.background_photo_share)
        self.rgb_noise = NoiseField(cam.height, cam.width, 3, cfg.seed, as_bytes=True)
        self.depth_noise = NoiseField(cam.height, cam.width, 1, cfg.seed)
        self.panel_handles: list[int] = []  # occluder panels, uploaded with the first sequence frame
        self._plans: dict[int, object] = {}

    def _project_bbox(self, vertices: np.ndarray, pose: np.ndarray) -> np.ndarray:
        """Conservative pixel box (u0, v0, u1, v1) of a mesh under ``pose`` (all vertices in front)."""
        p = vertices @ pose[:3, :3].T.astype(np.float32) + pose[:3, 3].astype(np.float32)
        K = self.cfg.camera.K
        z = np.maximum(p[:, 2], 1e-6)
        u = K[0, 0] * p[:, 0] / z + K[0, 1] * p[:, 1] / z + K[0, 2]
        v = K[1, 1] * p[:, 1] / z + K[1, 2]
        return np.array([u.min(), v.min(), u.max(), v.max()])

    def render(self, split: str, index: int) -> FrameResult:
        """Render frame ``index`` of ``split`` (still frames) with its ground truth."""
        cfg, cam = self.cfg, self.cfg.camera
        t0 = time.process_time()
        rng = frame_rng(cfg.seed, split, index)
        scene: Scene = sample_scene(rng, cfg, self.geometry, self.pool_geometry)
        backdrop_img = self.backgrounds.sample(rng)
        far_img = self.backgrounds.sample(rng)

        def far(empty: np.ndarray) -> np.ndarray:
            import cv2

            return cv2.resize(far_img, (cam.width, cam.height), interpolation=cv2.INTER_LINEAR)

        return self._draw(scene, backdrop_img, far, rng, t0)

    def sequence_plan(self, k: int):
        """The :class:`~mpf6d.render.sequence.SequencePlan` of sequence ``k`` (cached: frames of a
        sequence are rendered one after another)."""
        from mpf6d.render.sequence import SequencePlan

        if k not in self._plans:
            if len(self._plans) >= 4:
                self._plans.pop(next(iter(self._plans)))
            self._plans[k] = SequencePlan(self.cfg, k, self.geometry, self.pool_geometry, self.backgrounds,
                                          OCCLUDER_PANELS)
        return self._plans[k]

    def render_sequence(self, k: int, frame: int) -> FrameResult:
        """Render frame ``frame`` of sequence ``k`` with its ground truth: a pure function of (seed, k,
        frame) and the settings."""
        from mpf6d.render.sequence import frame_noise_rng

        t0 = time.process_time()
        if not self.panel_handles:
            self.panel_handles = [self.renderer.add_mesh(m) for m in occluder_panels(self.cfg.seed)]
        plan = self.sequence_plan(k)
        state = plan.frame(frame)
        rng = frame_noise_rng(self.cfg.seed, k, frame)
        return self._draw(state.scene, plan.backdrop_img,
                          lambda empty: plan.far_background(state.scene.cam_R_w2c, empty), rng, t0)

    def _draw(self, scene: Scene, backdrop_img: np.ndarray, far, rng: np.random.Generator, t0: float) -> FrameResult:
        """Render ``scene``: ``far(empty)`` gives the far background ``(H, W, 3)`` (used where ``empty``),
        ``rng`` draws the sensor noise."""
        cfg, cam = self.cfg, self.cfg.camera
        W, H = cam.width, cam.height
        t1 = time.process_time()

        items = [DrawItem(self.handles[o.index], o.pose, k + 1) for k, o in enumerate(scene.objects)]
        items += [DrawItem(self.pool_handles[d.index], d.pose, DISTRACTOR_INST_ID, d.tint) for d in scene.distractors]
        items += [DrawItem(self.panel_handles[o.index], o.pose, DISTRACTOR_INST_ID, o.tint) for o in scene.occluders]
        if scene.backdrop is not None:
            self.renderer.replace_texture(self.backdrop_tex, backdrop_img, flip=False)
            items.append(DrawItem(self.backdrop, scene.backdrop, 0, texture=self.backdrop_tex,
                                  uv_scale=scene.backdrop_uv_scale))
        res = self.renderer.render(items, scene.lighting)

        # Unoccluded silhouettes (BOP mask/): rendered only when needed. Whatever hides part of an object
        # shows its own id there (the table/backdrop is behind every object), so an object whose box holds
        # no pixel of another instance is unoccluded and its visible mask is its silhouette. Objects
        # leaving the image are rendered on a larger canvas to count their pixels outside it (BOP).
        instances = []
        for k, o in enumerate(scene.objects):
            visib = res.inst_id == k + 1
            b = self._project_bbox(self.meshes[o.index].vertices, o.pose)
            mx = int(np.clip(np.ceil(max(-b[0], b[2] - (W - 1), 0)) + 1, 0, W)) if b[0] < 0 or b[2] > W - 1 else 0
            my = int(np.clip(np.ceil(max(-b[1], b[3] - (H - 1), 0)) + 1, 0, H)) if b[1] < 0 or b[3] > H - 1 else 0
            u0, v0 = int(np.clip(np.floor(b[0]), 0, W - 1)), int(np.clip(np.floor(b[1]), 0, H - 1))
            u1, v1 = int(np.clip(np.ceil(b[2]), 0, W - 1)), int(np.clip(np.ceil(b[3]), 0, H - 1))
            region = res.inst_id[v0:v1 + 1, u0:u1 + 1]
            foreign = (region != 0) & (region != k + 1)
            if mx or my:
                big = self.renderer.silhouette(self.handles[o.index], o.pose, (mx, my))
                # the larger canvas is another rasterisation: a visible edge pixel it rounds away stays in
                # the silhouette (mask_visib ⊆ mask, as BOP has it)
                big[my:my + H, mx:mx + W] |= visib
                full = big[my:my + H, mx:mx + W]
                px_all = int(big.sum())
                bbox_obj = _bbox(big, mx, my)
            else:
                full = visib
                if foreign.any():
                    # only where other instances show can the silhouette differ from the visible mask
                    fx, fy, fw, fh = _bbox(foreign)
                    box = (u0 + fx, v0 + fy, u0 + fx + fw - 1, v0 + fy + fh - 1)
                    part = self.renderer.silhouette(self.handles[o.index], o.pose, region=box)
                    full = visib.copy()
                    full[box[1]:box[3] + 1, box[0]:box[2] + 1] |= part
                px_all, bbox_obj = int(full.sum()), _bbox(full)
            instances.append((o, full, visib, px_all, bbox_obj))
        t2 = time.process_time()

        # Composite the far background where nothing was drawn.
        rgb = res.rgb
        empty = res.depth == 0
        if empty.any():
            rgb = np.where(empty[:, :, None], far(empty), rgb)
        rgb = apply_rgb_noise(rgb, cfg.rgb_noise, rng, self.rgb_noise)
        depth = apply_depth_noise(res.depth, rgb, cfg.depth_noise, rng, self.depth_noise)
        t3 = time.process_time()

        gts = []
        for o, full, visib, px_all, bbox_obj in instances:
            px_visib = int(visib.sum())
            gts.append(InstanceGT(
                obj_id=self.obj_ids[o.index], R=o.pose[:3, :3].copy(), t=o.pose[:3, 3].copy(), mask=full,
                mask_visib=visib, px_count_all=px_all, px_count_valid=int((depth[full] > 0).sum()),
                px_count_visib=px_visib, visib_fract=float(px_visib / px_all) if px_all > 0 else 0.0,
                bbox_obj=bbox_obj if px_visib > 0 else [-1, -1, -1, -1], bbox_visib=_bbox(visib)))
        timings = {"scene": t1 - t0, "render": t2 - t1, "noise": t3 - t2}
        return FrameResult(rgb, depth, res.depth, scene.cam_R_w2c, scene.cam_t_w2c, gts, timings)

    def release(self) -> None:
        self.renderer.release()
