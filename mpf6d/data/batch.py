"""A batch of training frames (:class:`FrameBatch`) and the collate function that builds it."""
from __future__ import annotations

from dataclasses import dataclass, fields

import torch
from torch import Tensor
from torch.utils.data import default_collate

from mpf6d.errors import DataError


@dataclass
class FrameBatch:
    """B frames and their I instances, as tensors. Lengths in metres.

    Attributes:
        rgb: ``(B, 3, H, W)`` float32 in [0, 1].
        depth: ``(B, H, W)`` float32 metres, 0 = missing.
        K: ``(B, 3, 3)`` float32 intrinsics (pixels).
        label: ``(B, H, W)`` int64 semantic labels: 0 background, k + 1 for ``obj_ids[k]``.
        inst_frame: ``(I,)`` int64 index of each instance's frame in the batch.
        inst_class: ``(I,)`` int64 class index in 1..C.
        inst_obj_id: ``(I,)`` int64 dataset obj_id.
        inst_mask: ``(I, H, W)`` bool visible mask.
        inst_R: ``(I, 3, 3)`` float32 rotation model → camera.
        inst_t: ``(I, 3)`` float32 translation model → camera, metres.
        scene_id, im_id: ``(B,)`` int64 frame identifiers; index: ``(B,)`` int64 dataset index.
    """

    rgb: Tensor
    depth: Tensor
    K: Tensor
    label: Tensor
    inst_frame: Tensor
    inst_class: Tensor
    inst_obj_id: Tensor
    inst_mask: Tensor
    inst_R: Tensor
    inst_t: Tensor
    scene_id: Tensor
    im_id: Tensor
    index: Tensor

    @property
    def batch_size(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def num_instances(self) -> int:
        return int(self.inst_frame.shape[0])

    def _map(self, fn) -> "FrameBatch":
        return FrameBatch(**{f.name: fn(getattr(self, f.name)) for f in fields(self)})

    def to(self, device: torch.device | str, non_blocking: bool = False) -> "FrameBatch":
        """The batch on ``device`` (use ``non_blocking=True`` with a pinned batch)."""
        return self._map(lambda t: t.to(device, non_blocking=non_blocking))

    def pin_memory(self) -> "FrameBatch":
        """The batch in page-locked memory (called by ``DataLoader(pin_memory=True)``)."""
        return self._map(lambda t: t.pin_memory())


# Per-frame keys of TrainingDataset samples, by how they are batched.
FRAME_KEYS = ("rgb", "depth", "K", "label")
INSTANCE_KEYS = ("inst_class", "inst_obj_id", "inst_mask", "inst_R", "inst_t")


def collate_frames(samples: list[dict]) -> FrameBatch:
    """Stack per-frame sample dicts (from :class:`mpf6d.data.TrainingDataset`) into a :class:`FrameBatch`.

    Frames are stacked; instances are concatenated with ``inst_frame`` telling their frame.

    Raises:
        DataError: the frames do not all have the same H×W.
    """
    if not samples:
        raise DataError("cannot collate an empty list of frames")
    size = tuple(samples[0]["depth"].shape)
    for s in samples[1:]:
        if tuple(s["depth"].shape) != size:
            raise DataError(
                f"frames of one batch must have the same size: frame (scene {int(s['scene_id'])}, image "
                f"{int(s['im_id'])}) is {s['depth'].shape[1]}x{s['depth'].shape[0]}, the first is {size[1]}x{size[0]}"
            )
    # default_collate stacks straight into shared memory inside a DataLoader worker (one copy less).
    out = {k: default_collate([s[k] for s in samples]) for k in FRAME_KEYS}
    for k in INSTANCE_KEYS:
        out[k] = torch.cat([s[k] for s in samples])
    out["inst_frame"] = torch.cat(
        [torch.full((len(s["inst_class"]),), b, dtype=torch.int64) for b, s in enumerate(samples)]
    )
    for k in ("scene_id", "im_id", "index"):
        out[k] = torch.tensor([int(s[k]) for s in samples], dtype=torch.int64)
    return FrameBatch(**out)
