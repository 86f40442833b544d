"""Frames of a split grouped into sequences: a BOP scene whose images are the frames of one stream in time
order (``mpf6d synth --sequences``, YCB-Video, BOP's video sets)."""
from __future__ import annotations

from pathlib import Path

from mpf6d.data.dataset import PoseDataset
from mpf6d.errors import DataError


def sequences(dataset: PoseDataset | str | Path, split: str | None = None) -> dict[int, list[int]]:
    """``{scene_id: [dataset indices in frame order]}`` of a split, scenes in increasing order.

    Args:
        dataset: an open split (a :class:`PoseDataset`), or a dataset folder to open with
            :func:`mpf6d.data.open_dataset`.
        split: the split to open when ``dataset`` is a folder (None: the only one); for an open split,
            its own name or None.

    Iterate one sequence's frames in order with ``for i in sequences(ds)[k]: frame = ds[i]``; the frame
    order is the im_id order (``ds.frame_id(i)`` gives ``(scene_id, im_id)``).
    """
    if not isinstance(dataset, PoseDataset):
        from mpf6d.data.open import open_dataset

        dataset = open_dataset(dataset, split)
    elif split is not None and split != dataset.split:
        raise DataError(f"the dataset is open on split '{dataset.split}', not '{split}'", dataset.path)
    by_scene: dict[int, list[tuple[int, int]]] = {}
    for index in range(len(dataset)):
        scene_id, im_id = dataset.frame_id(index)
        by_scene.setdefault(int(scene_id), []).append((int(im_id), index))
    return {scene: [index for _, index in sorted(frames)] for scene, frames in sorted(by_scene.items())}
