"""Procedural mesh primitives (boxes, cylinders, ellipsoids, tori) with per-vertex colours.

Used by the embedded default objects and by the distractor shapes of the synthetic generator. Every
primitive is tessellated finely enough (``step`` metres between vertices) for vertex-colour patterns to
show, and flat faces get their own vertices so that they are shaded flat. Lengths in metres.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

# colour function: (points (N, 3) metres, normals (N, 3)) -> RGB (N, 3) in [0, 1]
ColorFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass
class Part:
    """A piece of triangle mesh: vertices ``(V, 3)`` m, faces ``(F, 3)``, normals ``(V, 3)``, colours ``(V, 3)``."""

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    colors: np.ndarray


def solid(rgb: tuple[float, float, float]) -> ColorFn:
    """A uniform colour."""
    c = np.asarray(rgb, dtype=np.float64)
    return lambda p, n: np.broadcast_to(c, p.shape).copy()


def stripes(a: tuple, b: tuple, axis: int, period: float, offset: float = 0.0) -> ColorFn:
    """Bands of colours ``a``/``b`` across model axis ``axis``, ``period`` metres per pair."""
    ca, cb = np.asarray(a, float), np.asarray(b, float)
    return lambda p, n: np.where((np.floor((p[:, axis:axis + 1] - offset) / (period / 2)) % 2) == 0, ca, cb)


def checker(a: tuple, b: tuple, size: float) -> ColorFn:
    """A 3-D checkerboard of ``size`` metres cells."""
    ca, cb = np.asarray(a, float), np.asarray(b, float)
    return lambda p, n: np.where((np.floor(p / size).sum(1, keepdims=True) % 2) == 0, ca, cb)


def dots(base: tuple, dot: tuple, spacing: float, radius: float) -> ColorFn:
    """Round dots of colour ``dot`` on a 3-D lattice of ``spacing`` metres."""
    cb, cd = np.asarray(base, float), np.asarray(dot, float)

    def fn(p: np.ndarray, n: np.ndarray) -> np.ndarray:
        q = p - spacing * np.round(p / spacing)
        # distance to the lattice point, ignoring the component along the normal (dots lie on the surface)
        q = q - (q * n).sum(1, keepdims=True) * n
        return np.where(np.linalg.norm(q, axis=1, keepdims=True) < radius, cd, cb)

    return fn


def patch(base: ColorFn, color: tuple, center: tuple, radius: float) -> ColorFn:
    """``base`` with a disc-like patch of ``color`` (points within ``radius`` of ``center``)."""
    c, ctr = np.asarray(color, float), np.asarray(center, float)
    return lambda p, n: np.where(np.linalg.norm(p - ctr, axis=1, keepdims=True) < radius, c, base(p, n))


def _part(v: np.ndarray, f: np.ndarray, n: np.ndarray, color: ColorFn) -> Part:
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return Part(v.astype(np.float64), f.astype(np.int64), n, np.clip(color(v, n), 0.0, 1.0))


def _grid_faces(nu: int, nv: int, offset: int = 0) -> np.ndarray:
    """Two triangles per cell of a (nu+1)×(nv+1) vertex grid stored u-major."""
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    a = (i * (nv + 1) + j).ravel()
    b = a + nv + 1
    return np.concatenate([np.stack([a, b, a + 1], -1), np.stack([b, b + 1, a + 1], -1)]) + offset


def box(size: tuple[float, float, float], center: tuple = (0, 0, 0), color: ColorFn = solid((0.7, 0.7, 0.7)),
        step: float = 0.008) -> Part:
    """An axis-aligned box of ``size`` (m) centred at ``center``, six flat subdivided faces."""
    size, center = np.asarray(size, float), np.asarray(center, float)
    verts, faces, norms = [], [], []
    count = 0
    for axis in range(3):
        for sign in (-1.0, 1.0):
            u_ax, v_ax = [a for a in range(3) if a != axis]
            if sign < 0:  # keep faces counter-clockwise seen from outside
                u_ax, v_ax = v_ax, u_ax
            nu = max(1, int(np.ceil(size[u_ax] / step)))
            nv = max(1, int(np.ceil(size[v_ax] / step)))
            gu, gv = np.meshgrid(np.linspace(-0.5, 0.5, nu + 1), np.linspace(-0.5, 0.5, nv + 1), indexing="ij")
            p = np.zeros(((nu + 1) * (nv + 1), 3))
            p[:, u_ax] = gu.ravel() * size[u_ax]
            p[:, v_ax] = gv.ravel() * size[v_ax]
            p[:, axis] = sign * size[axis] / 2
            n = np.zeros_like(p)
            n[:, axis] = sign
            verts.append(p + center)
            norms.append(n)
            faces.append(_grid_faces(nu, nv, count))
            count += len(p)
    v, n = np.concatenate(verts), np.concatenate(norms)
    return _part(v, np.concatenate(faces), n, color)


def _revolve(profile_r: np.ndarray, profile_z: np.ndarray, prof_nr: np.ndarray, prof_nz: np.ndarray,
             segments: int, center: np.ndarray, color: ColorFn) -> Part:
    """Surface of revolution about z of a profile (r_k, z_k) with per-profile-vertex normals (nr, nz)."""
    ang = np.linspace(0, 2 * np.pi, segments + 1)  # seam vertices duplicated: keeps the grid simple
    ca, sa = np.cos(ang)[:, None], np.sin(ang)[:, None]
    x = ca * profile_r[None]
    y = sa * profile_r[None]
    z = np.broadcast_to(profile_z[None], x.shape)
    v = np.stack([x, y, z], -1).reshape(-1, 3) + center
    n = np.stack([ca * prof_nr[None], sa * prof_nr[None], np.broadcast_to(prof_nz[None], x.shape)], -1).reshape(-1, 3)
    nv = len(profile_r) - 1
    return _part(v, _grid_faces(segments, nv), n, color)


def cylinder(radius: float, height: float, center: tuple = (0, 0, 0), color: ColorFn = solid((0.7, 0.7, 0.7)),
             radius_top: float | None = None, step: float = 0.008, caps: bool = True,
             cap_colors: tuple[ColorFn | None, ColorFn | None] = (None, None)) -> list[Part]:
    """A z-aligned cylinder (or frustum when ``radius_top`` differs) centred at ``center``, with flat caps."""
    r1 = radius if radius_top is None else radius_top
    center = np.asarray(center, float)
    seg = max(12, int(np.ceil(2 * np.pi * max(radius, r1) / step)))
    nh = max(1, int(np.ceil(height / step)))
    z = np.linspace(-height / 2, height / 2, nh + 1)
    r = np.linspace(radius, r1, nh + 1)
    slope = (radius - r1) / height  # outward normal of a frustum side: (1, slope) normalised
    parts = [_revolve(r, z, np.ones_like(z), np.full_like(z, slope), seg, center, color)]
    if caps:
        for sign, rc, cfn in ((-1.0, radius, cap_colors[0]), (1.0, r1, cap_colors[1])):
            if rc <= 0:
                continue
            nr = max(1, int(np.ceil(rc / step)))
            rr = np.linspace(rc, 0.0, nr + 1) if sign > 0 else np.linspace(0.0, rc, nr + 1)
            zz = np.full_like(rr, sign * height / 2)
            parts.append(_revolve(rr, zz, np.zeros_like(rr), np.full_like(rr, sign), seg, center, cfn or color))
    return parts


def ellipsoid(radii: tuple[float, float, float], center: tuple = (0, 0, 0),
              color: ColorFn = solid((0.7, 0.7, 0.7)), step: float = 0.008) -> Part:
    """An axis-aligned ellipsoid with smooth normals."""
    radii, center = np.asarray(radii, float), np.asarray(center, float)
    seg = max(16, int(np.ceil(2 * np.pi * radii[:2].max() / step)))
    rings = max(8, int(np.ceil(np.pi * radii.max() / step)))
    theta = np.linspace(0, np.pi, rings + 1)  # from the bottom pole (-z) to the top pole
    unit_r, unit_z = np.sin(theta), -np.cos(theta)
    part = _revolve(unit_r, unit_z, unit_r, unit_z, seg, np.zeros(3), solid((0, 0, 0)))
    v = part.vertices * radii + center
    n = part.normals / radii  # normal of an ellipsoid: gradient of sum((x/r)^2)
    return _part(v, part.faces, n, color)


def torus(major: float, minor: float, center: tuple = (0, 0, 0), color: ColorFn = solid((0.7, 0.7, 0.7)),
          axis: str = "y", step: float = 0.006) -> Part:
    """A torus of radii ``major``/``minor`` whose symmetry axis is ``axis`` ("x", "y" or "z")."""
    seg = max(16, int(np.ceil(2 * np.pi * (major + minor) / step)))
    tube = max(8, int(np.ceil(2 * np.pi * minor / step)))
    phi = np.linspace(0, 2 * np.pi, tube + 1)
    prof_r, prof_z = major + minor * np.cos(phi), minor * np.sin(phi)
    part = _revolve(prof_r, prof_z, np.cos(phi), np.sin(phi), seg, np.zeros(3), solid((0, 0, 0)))
    perm = {"z": [0, 1, 2], "y": [0, 2, 1], "x": [2, 1, 0]}[axis]
    v, n = part.vertices[:, perm], part.normals[:, perm]
    return _part(v + np.asarray(center, float), part.faces, n, color)


def transform(part: Part, R: np.ndarray, t: tuple = (0, 0, 0)) -> Part:
    """``part`` rotated by ``R`` (3×3) about the origin, then moved by ``t`` (m); colours kept."""
    return Part(part.vertices @ R.T + np.asarray(t, float), part.faces, part.normals @ R.T, part.colors)


def rot(axis: str, degrees: float) -> np.ndarray:
    """Rotation matrix about a model axis."""
    a = np.deg2rad(degrees)
    c, s = np.cos(a), np.sin(a)
    i = "xyz".index(axis)
    j, k = [(1, 2), (2, 0), (0, 1)][i]
    R = np.eye(3)
    R[j, j], R[j, k], R[k, j], R[k, k] = c, -s, s, c
    return R


def merge(parts: list[Part]) -> Part:
    """One part from several (faces re-indexed)."""
    offs = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
    return Part(
        np.concatenate([p.vertices for p in parts]),
        np.concatenate([p.faces + o for p, o in zip(parts, offs)]),
        np.concatenate([p.normals for p in parts]),
        np.concatenate([p.colors for p in parts]),
    )
