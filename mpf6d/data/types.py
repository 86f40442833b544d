"""The common in-memory sample and object model that every reader produces.

All lengths in metres. Images follow the OpenCV convention (row v, column u).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Instance:
    """One annotated object instance of a frame.

    Attributes:
        obj_id: the dataset's object id (BOP numbering; LineMOD/YCB-V readers map theirs to it).
        R: rotation model → camera, ``(3, 3)`` float64.
        t: translation model → camera in **metres**, ``(3,)`` float64.
        mask: visible mask ``(H, W)`` bool, or ``None`` when the dataset has none.
        bbox: visible box ``(x, y, w, h)`` in pixels (BOP ``bbox_visib``), or ``None``.
        visib_fract: visible fraction of the object's silhouette in [0, 1], or ``None`` when unknown.
        gt_index: index of the instance in the frame's ground-truth list (BOP ``gt_idx``).
    """

    obj_id: int
    R: np.ndarray
    t: np.ndarray
    mask: np.ndarray | None = None
    bbox: tuple[int, int, int, int] | None = None
    visib_fract: float | None = None
    gt_index: int = 0

    @property
    def pose(self) -> np.ndarray:
        """Homogeneous 4×4 pose (t in metres)."""
        from mpf6d.geometry.numpy import pose_to_matrix

        return pose_to_matrix(self.R, self.t)


@dataclass
class Frame:
    """One RGB-D frame with its camera and ground truth.

    Attributes:
        rgb: ``(H, W, 3)`` uint8, RGB order; ``None`` in ``PoseDataset.annotations(i)`` (no image decoded).
        depth: ``(H, W)`` float32 depth (z) in **metres**; 0 where missing; ``None`` in annotations.
        K: ``(3, 3)`` float64 intrinsics in pixels.
        instances: annotated instances (may be empty).
        scene_id, im_id: identifiers as in the BOP results CSV.
    """

    rgb: np.ndarray | None
    depth: np.ndarray | None
    K: np.ndarray
    instances: list[Instance] = field(default_factory=list)
    scene_id: int = 0
    im_id: int = 0

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def width(self) -> int:
        return int(self.rgb.shape[1])


@dataclass
class ObjectModel:
    """A known object: its points, size, symmetries and, optionally, its mesh.

    Attributes:
        obj_id: the dataset's object id.
        name: human-readable name ("ape", "002_master_chef_can", "obj_000001").
        points: model points ``(P, 3)`` float64 in **metres** (all mesh vertices, or points.xyz).
        diameter: largest distance between two model points, **metres**.
        symmetric: whether the field's protocol scores it with ADD-S (LineMOD eggbox/glue, the five
            YCB-V symmetric objects, any object with symmetries in ``models_info.json``).
        symmetries: discrete symmetry transforms ``(S, 4, 4)`` in metres (BOP ``symmetries_discrete``,
            converted), identity not included; empty ``(0, 4, 4)`` when none.
        continuous_symmetries: BOP ``symmetries_continuous`` entries as ``{"axis": (3,), "offset": (3,) m}``.
        mesh_path: the mesh file, when the dataset has one (for rendering and visualisation).
        colors: per-point RGB uint8 ``(P, 3)`` when the mesh has vertex colours, else ``None``.
    """

    obj_id: int
    name: str
    points: np.ndarray
    diameter: float
    symmetric: bool = False
    symmetries: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    continuous_symmetries: list[dict] = field(default_factory=list)
    mesh_path: str | None = None
    colors: np.ndarray | None = None

    @property
    def extent(self) -> np.ndarray:
        """Axis-aligned size ``(3,)`` in metres."""
        return self.points.max(0) - self.points.min(0)

    @property
    def bbox_corners(self) -> np.ndarray:
        """The 8 corners ``(8, 3)`` of the axis-aligned model box, metres."""
        lo, hi = self.points.min(0), self.points.max(0)
        return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
