"""``open_dataset``: detect a dataset's layout and open one of its splits."""
from __future__ import annotations

from pathlib import Path

from mpf6d.data.bop import BopDataset, find_splits, is_bop_root
from mpf6d.data.dataset import PoseDataset
from mpf6d.data.linemod import LinemodDataset, linemod_root
from mpf6d.data.ycbv import YcbvDataset, is_ycbv_root
from mpf6d.errors import DataError

READERS: dict[str, type[PoseDataset]] = {"bop": BopDataset, "linemod": LinemodDataset, "ycbv": YcbvDataset}


def detect_format(path: str | Path) -> str:
    """The layout of the dataset at ``path``: ``"bop"``, ``"linemod"`` or ``"ycbv"``.

    A BOP split folder (``lm/test``) is recognised as BOP too (see :func:`open_dataset`).
    """
    path = Path(path)
    if not path.exists():
        raise DataError("dataset folder not found", path)
    if not path.is_dir():
        raise DataError("dataset path is not a folder", path)
    if is_bop_root(path) or is_bop_root(path.parent) and path.name in find_splits(path.parent):
        return "bop"
    if linemod_root(path) is not None:
        return "linemod"
    if is_ycbv_root(path):
        return "ycbv"
    raise DataError(
        "no dataset layout recognised (BOP: models/ + split folders of scenes with scene_camera.json; "
        "LineMOD: data/NN/gt.yml + models/; YCB-Video: data/VVVV/*-meta.mat + image_sets/)",
        path,
    )


def list_splits(path: str | Path, format: str | None = None) -> list[str]:
    """The split names of the dataset at ``path`` (for a BOP split folder: that split only)."""
    path = Path(path)
    format = format or detect_format(path)
    if format not in READERS:
        raise DataError(f"unknown dataset format '{format}' (known: {', '.join(READERS)})")
    if format == "bop" and not is_bop_root(path) and is_bop_root(path.parent):
        return [path.name]
    names = READERS[format].available_splits(path)
    if not names:
        raise DataError("no split found", path)
    return names


def open_dataset(
    path: str | Path, split: str | None = None, format: str | None = None, objects: list[int] | None = None
) -> PoseDataset:
    """Open one split of the dataset at ``path``.

    Args:
        path: the dataset root (a BOP dataset, ``Linemod_preprocessed`` or ``YCB_Video_Dataset``), or a
            BOP split folder (then the split is that folder).
        split: the layout's own split name (BOP split folder; LineMOD ``train``/``test``; YCB-V
            ``image_sets`` stem). None opens the only split and is an error when there are several.
        format: ``"bop"``, ``"linemod"`` or ``"ycbv"`` to skip detection.
        objects: keep only these obj_ids (their instances and models; for LineMOD, their folders).

    Raises:
        DataError: the folder is missing, its layout is unknown, the split does not exist, or the data
            are inconsistent.
    """
    path = Path(path)
    if format is None:
        format = detect_format(path)
    elif format not in READERS:
        raise DataError(f"unknown dataset format '{format}' (known: {', '.join(READERS)})")
    elif not path.is_dir():
        raise DataError("dataset folder not found" if not path.exists() else "dataset path is not a folder", path)
    if format == "bop" and not is_bop_root(path) and is_bop_root(path.parent):
        if split is not None and split != path.name:
            raise DataError(f"path is the split folder '{path.name}' but split='{split}' was asked", path)
        path, split = path.parent, path.name
    return READERS[format](path, split, objects=objects)
