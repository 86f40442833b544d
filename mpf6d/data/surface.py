"""Points spread evenly over an object's surface, from its mesh (for the depth refinement and overlays).

A dataset's :attr:`~mpf6d.data.types.ObjectModel.points` are the mesh's vertices, and a scanned mesh's
vertices crowd where the scan had detail: the LineMOD meshes have 5,000–23,000 vertices, a few hundred
of them drawn at random leave large patches of the surface bare. ICP matches each observed depth point
to its nearest model point, so a bare patch pulls the pose towards the nearest crowded one; points
spread evenly by area (trimesh's Poisson-disk-like :func:`trimesh.sample.sample_surface_even`) do not
(docs/models.md, the ``linemod_synth_small`` card).
"""
from __future__ import annotations

import logging

import numpy as np

from mpf6d.data.types import ObjectModel


def surface_points(model: ObjectModel, count: int, seed: int = 0) -> np.ndarray | None:
    """Up to ``count`` points spread evenly by area over ``model``'s mesh, metres.

    Args:
        model: the object; its ``mesh_path`` is read (any format trimesh reads) when it has faces.
        count: points wanted (``sample_surface_even`` rejects samples closer than its radius, so it may
            return fewer, depending on the mesh's shape).
        seed: the sampling's seed (the same mesh and seed give the same points).
    Returns:
        ``(P, 3)`` float64 metres in the object frame (P ≤ ``count``), or ``None`` when the model has no
        mesh with faces or the mesh's box matches ``model.points``' in no unit (another frame, another
        object; then use the vertices).
    """
    if not model.mesh_path or count <= 0:
        return None
    import trimesh

    try:
        mesh = trimesh.load(model.mesh_path, process=False, force="mesh")
    except Exception:  # unreadable here: the caller keeps the vertices it already has
        return None
    if len(getattr(mesh, "faces", ())) == 0 or len(model.points) < 2:
        return None
    scale = _unit_scale(np.asarray(mesh.vertices, np.float64), np.asarray(model.points, np.float64))
    if scale is None:
        return None
    # fewer than asked is expected (see Args), and a point count is not a user's to mend: no warning of it
    sampler_log = logging.getLogger("trimesh.sample")
    level = sampler_log.level
    sampler_log.setLevel(max(level, logging.ERROR))
    try:
        samples, _ = trimesh.sample.sample_surface_even(mesh, int(count), seed=seed)
    finally:
        sampler_log.setLevel(level)
    if len(samples) < 4:
        return None
    return np.asarray(samples, np.float64) * scale


def _unit_scale(mesh_vertices: np.ndarray, points_m: np.ndarray) -> float | None:
    """The power of ten that takes the mesh file's unit to the model's metres (1e-3 for a BOP mesh in mm),
    from the two bounding boxes; ``None`` when the scaled box's corners are not within 2 % of the
    extent of the points' (``points`` are not this mesh's, or not in its frame)."""
    extent_file = float(np.ptp(mesh_vertices, axis=0).max())
    extent_m = float(np.ptp(points_m, axis=0).max())
    if extent_file <= 0 or extent_m <= 0:
        return None
    scale = 10.0 ** round(np.log10(extent_m / extent_file))
    corners = np.concatenate([mesh_vertices.min(0) * scale - points_m.min(0),
                              mesh_vertices.max(0) * scale - points_m.max(0)])
    return scale if np.abs(corners).max() < 0.02 * extent_m else None
