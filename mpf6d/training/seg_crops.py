"""Training crops for the segmentation head: square windows of the frames, most of them on an object.

Objects cover a few per cent of a LineMOD frame, so a segmentation network trained from random weights
on whole frames sees mostly background and sits for thousands of frames on the all-background answer.
DeepLab and every segmentation recipe since train on random crops; here the crops are also centred on
an annotated instance with probability ``object_prob`` (else anywhere), which balances the classes and
costs a fraction of a whole frame's forward. The network is fully convolutional, so it is still run
on whole frames at inference (and in validation).
"""
from __future__ import annotations

import torch
from torch import Tensor

from mpf6d.models.mask_postprocess import mask_boxes


def segmentation_crops(rgb: Tensor, label: Tensor, inst_frame: Tensor, inst_mask: Tensor, size: int,
                       per_frame: int, object_prob: float, generator: torch.Generator | None = None,
                       ) -> tuple[Tensor, Tensor]:
    """``per_frame`` crops of ``size × size`` pixels from each frame (windows inside the frame).

    A crop is centred on a random instance of its frame (box centre plus a uniform shift of up to a
    quarter of the crop side) with probability ``object_prob``, else on a uniform random pixel.

    Args:
        rgb: ``(B, 3, H, W)`` frames; label: ``(B, H, W)`` int64 semantic labels.
        inst_frame: ``(I,)`` frame of each instance; inst_mask: ``(I, H, W)`` bool visible masks.
        size: crop side in pixels (frames smaller than that give crops of their shorter side).

    Returns:
        (crops ``(B·per_frame, 3, s, s)``, labels ``(B·per_frame, s, s)``), s = min(size, H, W).
    """
    B, _, H, W = rgb.shape
    size = min(size, H, W)  # frames smaller than the crop: squares of their shorter side
    boxes, found = mask_boxes(inst_mask.bool()) if inst_mask.shape[0] else (rgb.new_zeros(0, 4), None)
    centres = ((boxes[:, :2] + boxes[:, 2:]) / 2).cpu()
    frames = inst_frame.cpu()
    ok = found.cpu() if found is not None else torch.zeros(0, dtype=torch.bool)
    u = torch.rand(B, per_frame, 4, generator=generator, device=rgb.device).cpu()
    crops, labels = [], []
    for b in range(B):
        mine = torch.nonzero((frames == b) & ok).flatten()
        for k in range(per_frame):
            r = u[b, k]
            if len(mine) and float(r[0]) < object_prob:
                c = centres[mine[min(int(float(r[1]) * len(mine)), len(mine) - 1)]]
                cx = float(c[0]) + (float(r[2]) - 0.5) * size / 2
                cy = float(c[1]) + (float(r[3]) - 0.5) * size / 2
            else:
                cx, cy = float(r[2]) * W, float(r[3]) * H
            x0 = int(round(min(max(cx - size / 2, 0), W - size)))
            y0 = int(round(min(max(cy - size / 2, 0), H - size)))
            crops.append(rgb[b, :, y0 : y0 + size, x0 : x0 + size])
            labels.append(label[b, y0 : y0 + size, x0 : x0 + size])
    return torch.stack(crops), torch.stack(labels)
