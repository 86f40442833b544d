"""Reader of LineMOD in DenseFusion's ``Linemod_preprocessed`` layout.

Layout::

    ROOT/data/NN/rgb/XXXX.png, depth/XXXX.png (uint16 mm), mask/XXXX.png (object white)
    ROOT/data/NN/gt.yml      {frame: [{obj_id, cam_R_m2c (9, row-major), cam_t_m2c (mm), obj_bb [x,y,w,h]}]}
    ROOT/data/NN/train.txt, test.txt   frame names, one a line
    ROOT/models/obj_NN.ply (mm), models/models_info.yml {obj_id: {diameter (mm), min_*, size_*}}

Folder NN holds the frames of object NN (obj_id = NN). The frames of folder 02 list several objects in
``gt.yml``: only the entry of the folder's object is used (its masks show only that object). The camera
is fixed (:data:`LINEMOD_K`). Eggbox (10) and glue (11) are symmetric (scored with ADD-S).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from mpf6d.data.dataset import PoseDataset, choose_split, mask_bbox
from mpf6d.data.io import read_depth, read_lines, read_mask, read_rgb, read_yaml, require_dir
from mpf6d.data.names import LINEMOD_NAMES, default_name
from mpf6d.data.ply import read_ply_vertices
from mpf6d.data.types import Frame, Instance, ObjectModel
from mpf6d.data.units import check_extent_units, check_translation_units, model_diameter
from mpf6d.errors import DataError

MM = 1e-3
LINEMOD_K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
LINEMOD_SYMMETRIC = frozenset({10, 11})  # eggbox, glue


def linemod_root(path: Path) -> Path | None:
    """The ``Linemod_preprocessed`` folder at or directly under ``path``, or None."""
    for root in (path, path / "Linemod_preprocessed"):
        data = root / "data"
        if data.is_dir() and any((d / "gt.yml").is_file() for d in data.iterdir() if d.name.isdigit()):
            return root
    return None


class LinemodDataset(PoseDataset):
    """One split (``train`` or ``test`` list) of LineMOD in the ``Linemod_preprocessed`` layout.

    Args:
        path: the ``Linemod_preprocessed`` folder (or its parent).
        split: ``"train"`` or ``"test"`` (any ``data/NN/<split>.txt``); None = the only one.
        objects: keep only these objects' folders (default: every folder under ``data/``).
    """

    format = "linemod"

    def __init__(self, path: str | Path, split: str | None = None, objects: list[int] | None = None) -> None:
        given = require_dir(path, "dataset folder")
        root = linemod_root(given)
        if root is None:
            raise DataError("not a Linemod_preprocessed folder (no data/NN/gt.yml)", given)
        self._folders = sorted(
            int(d.name) for d in (root / "data").iterdir() if d.name.isdigit() and (d / "gt.yml").is_file()
        )
        if objects is not None:
            missing = sorted(set(objects) - set(self._folders))
            if missing:
                raise DataError(f"no data folder for object(s) {missing}", root / "data")
            self._folders = [f for f in self._folders if f in objects]
        split = choose_split(self._list_splits(root, self._folders), split, root / "data")
        super().__init__(root, split, objects)
        self.models_dir = require_dir(root / "models", "models folder")
        info_path = self.models_dir / "models_info.yml"
        raw = read_yaml(info_path) if info_path.is_file() else {}
        if not isinstance(raw, dict):
            raise DataError("models_info.yml must map obj_id to a record", info_path)
        self._info = {int(k): v for k, v in raw.items()}
        self._stems: list[str] = []
        for obj in self._folders:
            list_path = self._folder(obj) / f"{split}.txt"
            if not list_path.is_file():
                raise DataError(f"no {split}.txt for object {obj:02d}", list_path)
            for stem in read_lines(list_path, "split list"):
                if not stem.isdigit():
                    raise DataError(f"frame name '{stem}' is not a number", list_path)
                self._frames.append((obj, int(stem)))
                self._stems.append(stem)
        self._gt_cache: dict[int, dict[int, list[dict]]] = {}

    @staticmethod
    def _list_splits(root: Path, folders: list[int]) -> list[str]:
        names: set[str] = set()
        for obj in folders:
            names |= {p.stem for p in (root / "data" / f"{obj:02d}").glob("*.txt")}
        return sorted(names)

    @classmethod
    def available_splits(cls, path: Path) -> list[str]:
        root = linemod_root(Path(path))
        if root is None:
            return []
        folders = [int(d.name) for d in (root / "data").iterdir() if d.name.isdigit() and (d / "gt.yml").is_file()]
        return cls._list_splits(root, folders)

    def splits(self) -> list[str]:
        return self._list_splits(self.path, self._folders)

    def _folder(self, obj: int) -> Path:
        return self.path / "data" / f"{obj:02d}"

    # -- ground truth ---------------------------------------------------------------------------------
    def _gt(self, obj: int) -> dict[int, list[dict]]:
        if obj not in self._gt_cache:
            path = self._folder(obj) / "gt.yml"
            raw = read_yaml(path)
            if not isinstance(raw, dict):
                raise DataError("gt.yml must map frame numbers to lists of instances", path)
            self._gt_cache[obj] = {int(k): v for k, v in raw.items()}
        return self._gt_cache[obj]

    def _model_path(self, obj_id: int) -> Path:
        return self.models_dir / f"obj_{obj_id:02d}.ply"

    def _diameter(self, obj_id: int) -> float:
        info = self._info.get(obj_id, {})
        if "diameter" in info:
            return float(info["diameter"]) * MM
        return self.models[obj_id].diameter

    def _load_annotations(self, index: int) -> Frame:
        obj, im_id = self._frames[index]
        gt_path = self._folder(obj) / "gt.yml"
        entries = self._gt(obj).get(im_id)
        if not entries:
            raise DataError(f"frame {im_id} of the {self.split} list has no ground truth", gt_path)
        # Folder 02's frames list every object on the table; its masks show only object 02.
        matches = [(k, e) for k, e in enumerate(entries) if int(e.get("obj_id", -1)) == obj]
        if not matches:
            raise DataError(f"frame {im_id} has no entry for the folder's object {obj}", gt_path)
        gt_idx, e = matches[0]
        if not self._model_path(obj).is_file():
            raise DataError(f"frame {im_id} names obj_id {obj}, which has no model {self._model_path(obj).name}",
                            gt_path)
        try:
            R = np.asarray(e["cam_R_m2c"], dtype=np.float64).reshape(3, 3)
            t = np.asarray(e["cam_t_m2c"], dtype=np.float64).reshape(3) * MM
            bbox = tuple(int(v) for v in e["obj_bb"]) if "obj_bb" in e else None
        except (KeyError, TypeError, ValueError):
            raise DataError(f"malformed entry for frame {im_id} (needs cam_R_m2c[9], cam_t_m2c[3])", gt_path) from None
        check_translation_units(t, self._diameter(obj), obj, gt_path, "mm", "mm")
        inst = Instance(obj, R, t, None, bbox, None, gt_idx)
        return Frame(None, None, LINEMOD_K.copy(), [inst], obj, im_id)

    # -- images ---------------------------------------------------------------------------------------
    def _load_frame(self, index: int) -> Frame:
        frame = self._load_annotations(index)
        folder = self._folder(frame.scene_id)
        stem = self._stems[index]
        frame.rgb = read_rgb(folder / "rgb" / f"{stem}.png")
        shape = frame.rgb.shape[:2]
        frame.depth = read_depth(folder / "depth" / f"{stem}.png", MM, shape)
        inst = frame.instances[0]
        inst.mask = read_mask(folder / "mask" / f"{stem}.png", shape)
        inst.bbox = mask_bbox(inst.mask) if inst.bbox is None else inst.bbox
        return frame

    # -- models ---------------------------------------------------------------------------------------
    def _load_models(self) -> dict[int, ObjectModel]:
        ids = self._folders
        return {obj_id: self._load_model(obj_id) for obj_id in ids}

    def _load_model(self, obj_id: int) -> ObjectModel:
        ply = self._model_path(obj_id)
        verts = read_ply_vertices(ply)
        points = verts.points * MM
        info = self._info.get(obj_id, {})
        if {"size_x", "size_y", "size_z"} <= set(info):
            check_extent_units(points, np.array([info["size_x"], info["size_y"], info["size_z"]]) * MM, ply,
                               self.models_dir / "models_info.yml")
        return ObjectModel(
            obj_id=obj_id,
            name=LINEMOD_NAMES.get(obj_id, default_name(obj_id)),
            points=points,
            diameter=float(info["diameter"]) * MM if "diameter" in info else model_diameter(points),
            symmetric=obj_id in LINEMOD_SYMMETRIC,
            mesh_path=str(ply),
            colors=verts.colors,
        )
