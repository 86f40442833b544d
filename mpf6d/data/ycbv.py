"""Reader of YCB-Video in its original layout (PoseCNN / DenseFusion).

Layout::

    ROOT/data/VVVV/FFFFFF-color.png, -depth.png (uint16, m = png / factor_depth), -label.png (class index),
                    -meta.mat (poses 3x4xn object→camera in m, cls_indexes 1-based, intrinsic_matrix,
                    factor_depth), -box.txt (optional: "<class name> x1 y1 x2 y2" per line)
    ROOT/data_syn/FFFFFF-*                          synthetic frames (listed as "data_syn/FFFFFF")
    ROOT/image_sets/{train,val,keyframe,...}.txt    "VVVV/FFFFFF" per line
    ROOT/image_sets/classes.txt (or ROOT/classes.txt)  one class name a line; line k ↔ obj_id k (1-based)
    ROOT/models/<name>/points.xyz (m), textured.obj

Symmetric objects follow the PoseCNN/DenseFusion convention (:data:`YCBV_SYMMETRIC`). Note that BOP's
ycbv models are re-centred and in mm: use the BOP reader for BOP ycbv, this one for the original data —
the two frames are never mixed (the unit check below catches mm models with metre poses).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import scipy.io

from mpf6d.data.dataset import PoseDataset, choose_split, mask_bbox
from mpf6d.data.io import read_depth, read_label_image, read_lines, read_rgb, require_dir
from mpf6d.data.types import Frame, Instance, ObjectModel
from mpf6d.data.units import check_translation_units, model_diameter
from mpf6d.errors import DataError

YCBV_SYMMETRIC = frozenset({"024_bowl", "036_wood_block", "051_large_clamp", "052_extra_large_clamp", "061_foam_brick"})
SYNTHETIC_SCENE_ID = -1  # scene_id of data_syn frames (they belong to no video)
_META_KEYS = ["poses", "cls_indexes", "intrinsic_matrix", "factor_depth"]


def is_ycbv_root(path: Path) -> bool:
    """Whether ``path`` looks like the original YCB-Video layout."""
    return (path / "image_sets").is_dir() and ((path / "data").is_dir() or (path / "data_syn").is_dir())


def _classes_path(root: Path) -> Path:
    for p in (root / "image_sets" / "classes.txt", root / "classes.txt"):
        if p.is_file():
            return p
    raise DataError("classes.txt not found (looked in image_sets/ and the root)", root)


class YcbvDataset(PoseDataset):
    """One image set of YCB-Video (original layout).

    Args:
        path: the ``YCB_Video_Dataset`` folder.
        split: an ``image_sets/*.txt`` stem (``train``, ``val``, ``keyframe``, …); None = the only one.
        objects: keep only instances (and models) of these obj_ids (class indices).
    """

    format = "ycbv"

    def __init__(self, path: str | Path, split: str | None = None, objects: list[int] | None = None) -> None:
        root = require_dir(path, "dataset folder")
        require_dir(root / "image_sets", "image_sets folder")
        split = choose_split(self.available_splits(root), split, root / "image_sets")
        super().__init__(root, split, objects)
        classes_path = _classes_path(root)
        self.classes = read_lines(classes_path, "classes file")
        self._classes_path = classes_path
        list_path = root / "image_sets" / f"{split}.txt"
        self._prefixes: list[Path] = []
        for line in read_lines(list_path, "image set"):
            rel = line.strip("/")
            if not (rel.startswith("data/") or rel.startswith("data_syn/")):
                rel = "data/" + rel
            parts = rel.split("/")
            try:
                scene_id = SYNTHETIC_SCENE_ID if parts[0] == "data_syn" else int(parts[1])
                im_id = int(parts[-1])
            except (IndexError, ValueError):
                raise DataError(f"line '{line}' is not VVVV/FFFFFF", list_path) from None
            self._frames.append((scene_id, im_id))
            self._prefixes.append(root / rel)
        self._diameters: dict[int, float] = {}

    @classmethod
    def available_splits(cls, path: Path) -> list[str]:
        return sorted(p.stem for p in (Path(path) / "image_sets").glob("*.txt") if p.stem != "classes")

    def is_synthetic(self, index: int) -> bool:
        return self._frames[index][0] == SYNTHETIC_SCENE_ID

    def _file(self, index: int, suffix: str) -> Path:
        prefix = self._prefixes[index]
        return prefix.with_name(f"{prefix.name}-{suffix}")

    # -- ground truth ---------------------------------------------------------------------------------
    def _read_meta(self, index: int) -> dict:
        path = self._file(index, "meta.mat")
        if not path.is_file():
            raise DataError("meta.mat not found", path)
        try:
            # Only the needed variables: vertmap/center are large and skipped unread.
            meta = scipy.io.loadmat(str(path), variable_names=_META_KEYS)
        except Exception as e:  # scipy raises ValueError/TypeError/OSError on corrupt files
            raise DataError(f"cannot read meta.mat: {e}", path) from None
        missing = [k for k in _META_KEYS if k not in meta]
        if missing:
            raise DataError(f"meta.mat lacks {', '.join(missing)}", path)
        return meta

    def _diameter(self, obj_id: int) -> float:
        if obj_id not in self._diameters:
            model = self._models[obj_id] if self._models and obj_id in self._models else self._load_model(obj_id)
            self._diameters[obj_id] = model.diameter
        return self._diameters[obj_id]

    def _load_annotations(self, index: int) -> Frame:
        return self._annotations_from_meta(index, self._read_meta(index))

    def _annotations_from_meta(self, index: int, meta: dict) -> Frame:
        scene_id, im_id = self._frames[index]
        path = self._file(index, "meta.mat")
        try:
            cls = np.asarray(meta["cls_indexes"]).astype(np.int64).reshape(-1)
            poses = np.asarray(meta["poses"], dtype=np.float64)
            if poses.ndim == 2:  # MATLAB drops the trailing singleton axis of a single pose
                poses = poses[:, :, None]
            K = np.asarray(meta["intrinsic_matrix"], dtype=np.float64).reshape(3, 3)
        except (TypeError, ValueError):
            raise DataError("malformed poses/cls_indexes/intrinsic_matrix", path) from None
        if poses.shape[:2] != (3, 4) or poses.shape[2] != len(cls):
            raise DataError(f"poses has shape {poses.shape}, expected 3x4x{len(cls)}", path)
        boxes = self._read_boxes(index)
        insts = []
        for k, obj_id in enumerate(cls):
            if not 1 <= obj_id <= len(self.classes):
                raise DataError(f"cls_indexes names obj_id {obj_id}, but {self._classes_path} lists "
                                f"{len(self.classes)} classes", path)
            R, t = poses[:, :3, k].copy(), poses[:, 3, k].copy()
            check_translation_units(t, self._diameter(int(obj_id)), int(obj_id), path, "m", "m")
            insts.append(Instance(int(obj_id), R, t, None, boxes.get(int(obj_id)), None, k))
        return Frame(None, None, K, insts, scene_id, im_id)

    def _read_boxes(self, index: int) -> dict[int, tuple[int, int, int, int]]:
        path = self._file(index, "box.txt")
        if not path.is_file():
            return {}
        ids = {name: k + 1 for k, name in enumerate(self.classes)}
        out = {}
        for line in read_lines(path, "box file"):
            words = line.split()
            try:
                x1, y1, x2, y2 = (float(v) for v in words[1:5])
            except ValueError:
                raise DataError(f"malformed line '{line}' (expected: name x1 y1 x2 y2)", path) from None
            if words[0] in ids:
                u1, v1, u2, v2 = (int(round(c)) for c in (x1, y1, x2, y2))
                out[ids[words[0]]] = (u1, v1, u2 - u1, v2 - v1)
        return out

    # -- images ---------------------------------------------------------------------------------------
    def _load_frame(self, index: int) -> Frame:
        meta = self._read_meta(index)
        frame = self._annotations_from_meta(index, meta)
        try:
            factor = float(np.asarray(meta["factor_depth"]).reshape(-1)[0])
        except (TypeError, ValueError, IndexError):
            raise DataError("malformed factor_depth", self._file(index, "meta.mat")) from None
        if factor <= 0:
            raise DataError(f"factor_depth is {factor}, must be positive", self._file(index, "meta.mat"))
        frame.rgb = read_rgb(self._file(index, "color.png"))
        shape = frame.rgb.shape[:2]
        frame.depth = read_depth(self._file(index, "depth.png"), 1.0 / factor, shape)
        label = read_label_image(self._file(index, "label.png"), shape, "label image")
        for inst in frame.instances:
            inst.mask = label == inst.obj_id
            if inst.bbox is None:
                inst.bbox = mask_bbox(inst.mask)
        return frame

    # -- models ---------------------------------------------------------------------------------------
    def _load_models(self) -> dict[int, ObjectModel]:
        ids = range(1, len(self.classes) + 1)
        return {k: self._load_model(k) for k in ids if self.objects is None or k in self.objects}

    def _load_model(self, obj_id: int) -> ObjectModel:
        name = self.classes[obj_id - 1]
        folder = self.path / "models" / name
        xyz = folder / "points.xyz"
        if not xyz.is_file():
            raise DataError(f"no model for obj_id {obj_id} ({name})", xyz)
        try:
            points = np.loadtxt(xyz, dtype=np.float64, usecols=(0, 1, 2), ndmin=2)
        except ValueError as e:
            raise DataError(f"malformed points.xyz: {e}", xyz) from None
        if points.shape[0] == 0:
            raise DataError("points.xyz is empty", xyz)
        mesh = folder / "textured.obj"
        return ObjectModel(
            obj_id=obj_id,
            name=name,
            points=points,
            diameter=model_diameter(points),
            symmetric=name in YCBV_SYMMETRIC,
            mesh_path=str(mesh) if mesh.is_file() else None,
        )
