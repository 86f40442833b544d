"""Which instances the segmentation misses, and whether a lower per-class threshold would find them.

A GT instance is "not found" when the post-processed mask of its class (the labels' argmax, the
checkpoint's background bias, median filter, dilation, largest component) has fewer than
``model.mask_min_pixels`` pixels: `mpf6d eval` counts it as a failure, and no depth refinement can
mend it. This asks whether the network saw the object at all: for every such instance, the mask is
taken again as the pixels whose softmax probability of the class exceeds a threshold τ (the
detector's score threshold instead of the argmax), post-processed the same way, and scored against
the visible GT mask (full-resolution IoU, ``instance_mask_iou``, as validation scores masks).
Segmentation only: no pose, no ICP.

    .venv/bin/python bench/seg_recall.py --checkpoint checkpoints/demo_small.pt --data runs/ship_val --split test

Validation frames only (never a test split one means to report): this chooses inference settings.
Instances with an empty visible mask (fully occluded) are left out, as validation does (:class:`~mpf6d.training.validation.Validator`).
"""
from __future__ import annotations

import argparse

import numpy as np
import torch

from mpf6d.data.open import open_dataset
from mpf6d.inference.network import load_network
from mpf6d.models.mpf6d import instance_mask_iou

THRESHOLDS = (0.5, 0.4, 0.3, 0.2, 0.1, 0.05)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", required=True, help="a dataset with visible GT masks (validation frames)")
    p.add_argument("--split", default="test")
    p.add_argument("--frames", type=int, default=None, help="the first N frames (default: all)")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)

    model, ckpt = load_network(args.checkpoint)
    ds = open_dataset(args.data, args.split)
    class_of = {obj: i + 1 for i, obj in enumerate(ckpt.obj_ids)}
    stride = model.cfg.seg_input_downsample
    post = model.mask_postprocess
    instances, found_ious, missed = 0, [], []  # missed: (visible px, {τ: IoU or None})
    for i in range(len(ds) if args.frames is None else min(args.frames, len(ds))):
        frame = ds[i]
        rgb = torch.from_numpy(frame.rgb).permute(2, 0, 1).float()[None] / 255
        with torch.inference_mode():
            logits = model.segment(rgb, test_flip=bool(model.cfg.seg_test_flip))
            label = model.labels(logits)[0]
            prob = torch.softmax(model.label_logits(logits), 1)[0]
        for inst in frame.instances:
            if inst.mask is None or not inst.mask.any() or inst.obj_id not in class_of:
                continue
            c, instances = class_of[inst.obj_id], instances + 1
            gt = torch.from_numpy(inst.mask)[None]
            argmax = post((label == c)[None], stride)
            if bool(argmax.found[0]):
                found_ious.append(float(instance_mask_iou(argmax.masks, stride, gt)[0]))
                continue
            # every threshold's mask of this class in one post-processing call
            q = post(torch.stack([prob[c] > tau for tau in THRESHOLDS]), stride)
            ious = instance_mask_iou(q.masks, stride, gt.expand(len(THRESHOLDS), -1, -1))
            missed.append((int(inst.mask.sum()), {tau: float(ious[k]) if bool(q.found[k]) else None
                                                  for k, tau in enumerate(THRESHOLDS)}))

    print(f"{args.checkpoint} on {args.data} ({args.split}): {instances} visible instances, "
          f"{len(missed)} not found ({100 * len(missed) / max(instances, 1):.1f} %), "
          f"median IoU of the found masks {np.median(found_ious):.3f}")
    print("visible pixels of those not found:", sorted(px for px, _ in missed))
    print("\n| threshold τ on the class probability | masks found for them | of which IoU ≥ 0.5 | their IoUs |")
    print("|---|---|---|---|")
    for tau in THRESHOLDS:
        got = [d[tau] for _, d in missed if d[tau] is not None]
        print(f"| {tau} | {len(got)} of {len(missed)} | {sum(v >= 0.5 for v in got)} | "
              f"{', '.join(f'{v:.2f}' for v in sorted(got, reverse=True)) or '—'} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
