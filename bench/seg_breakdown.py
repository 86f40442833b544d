"""Which instances the segmentation gets wrong: mask IoU by visible fraction, by size and by object.

For every visible GT instance of the validation frames, the post-processed mask of its class (the
labels' argmax with the checkpoint's background bias, median filter, dilation, largest component: the
mask inference poses from) is scored against the visible GT mask (full-resolution IoU,
``instance_mask_iou``, as validation scores masks). An instance is *bad* when its mask has IoU < 0.5 or
it got none (*not found*). The tables split the bad share by the instance's visible fraction
(occlusion), by its visible pixels (size at the frame's resolution) and by object, and say where the
GT pixels of the bad instances went (background, their own class, another object's class): a
segmentation that misses small objects wants another lever than one that confuses two objects. Every
component of each class mask (after the median filter and dilation) is scored too: how many bad
instances another component than the largest, which inference keeps, would have made good.

``--input-downsample D`` runs the trained segmentation on the frame pooled by D instead of its
``model.seg_input_downsample`` (no training; the mask post-processing at that grid): a probe of
whether the objects' scale in pixels is what limits it. A network trained at D = 2 run at D = 1 sees
every object twice as large as in its training: small objects gain if scale limits them, large ones
lose to the mismatch.

``--set model.KEY=VALUE …`` changes inference settings of the masks (the background logit bias, the
median filter, the dilation, the minimum pixels, test-time flip: the model keys that ``mpf6d export
--weights-only --set`` accepts) before scoring, so that a setting is weighed on the masks in a minute
before a pose validation (``bench/inference_settings.py``) spends ten on it.

    .venv/bin/python bench/seg_breakdown.py --checkpoint checkpoints/linemod_synth_small.pt \\
        --data runs/lm_ship_data --val-frames 120
    .venv/bin/python bench/seg_breakdown.py --checkpoint checkpoints/linemod_synth_small.pt \\
        --data runs/lm_ship_data --val-frames 120 --input-downsample 1
    .venv/bin/python bench/seg_breakdown.py --checkpoint checkpoints/linemod_synth_small.pt \\
        --data runs/lm_ship_data --val-frames 120 --set model.seg_background_logit_bias=1.0

Validation frames only: the frames that a run of the checkpoint's config on ``--data`` with
``--val-split heldout`` validates on (as ``bench/inference_settings.py``), or with ``--split SPLIT
--frames N`` the first N frames of another split (never a test split one means to report).
Instances with an empty visible mask (fully occluded) are left out, as validation does (:class:`~mpf6d.training.validation.Validator`).
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from mpf6d.checkpoint import INFERENCE_KEYS
from mpf6d.configtools import merge, parse_overrides
from mpf6d.config import config_from_dict
from mpf6d.data.open import open_dataset
from mpf6d.errors import ConfigError
from mpf6d.inference.network import load_network, model_config_of
from mpf6d.models import build_model
from mpf6d.models.mask_postprocess import connected_components, dilate_binary, median_filter_binary
from mpf6d.models.mpf6d import instance_mask_iou
from mpf6d.training.trainer import plan_run

VISIBLE_BINS = (0.0, 0.3, 0.5, 0.7, 0.9, 1.0001)
"""Visible-fraction bins (visib_fract: visible / projected pixels)."""
PIXEL_BINS = (0, 500, 1000, 2000, 4000, 10 ** 9)
"""Visible-pixel bins, full-resolution pixels."""


@dataclasses.dataclass
class InstanceScore:
    obj_id: int
    visib_fract: float
    pixels: int
    """Visible GT pixels (full resolution)."""
    iou: float | None
    """Mask IoU with the visible GT mask; None: no mask (not found)."""
    label_share: tuple[float, float, float]
    """Share of the visible GT pixels labelled background / its own class / another object's class."""
    components: int = 1
    """Connected components of its class's mask after the median filter and dilation, of at least
    ``mask_min_pixels`` (0: none)."""
    best_component_iou: float | None = None
    """The highest IoU of any of those components with the visible GT mask (an oracle's choice among
    them, against the largest one that inference keeps); None: no component."""

    @property
    def bad(self) -> bool:
        return self.iou is None or self.iou < 0.5


def bin_rows(values: Sequence[float], scores: Sequence[InstanceScore], edges: Sequence[float]
             ) -> list[tuple[float, float, int, int, int]]:
    """Per bin ``[lo, hi)`` of ``values``: (lo, hi, instances, bad ones, not found ones)."""
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        inside = [s for v, s in zip(values, scores) if lo <= v < hi]
        rows.append((lo, hi, len(inside), sum(s.bad for s in inside), sum(s.iou is None for s in inside)))
    return rows


MASK_KEYS = ("seg_background_logit_bias", "mask_median_kernel", "mask_dilate_kernel", "mask_min_pixels",
             "seg_test_flip")
"""The inference keys (:data:`mpf6d.checkpoint.INFERENCE_KEYS`) that change the masks this bench scores."""
assert set(MASK_KEYS) <= set(INFERENCE_KEYS)


def with_mask_settings(model, ckpt, overrides: Sequence[str]):
    """``model`` rebuilt with ``model.KEY=VALUE`` overrides of :data:`MASK_KEYS` (its weights kept; the
    background bias is a buffer of the constructor, so the config alone cannot be swapped)."""
    if not overrides:
        return model
    given = parse_overrides(list(overrides))
    if set(given) != {"model"} or not set(given["model"]) <= set(MASK_KEYS):
        raise ConfigError(f"--set takes model.KEY=VALUE with KEY one of {', '.join(MASK_KEYS)} (settings "
                          f"of the masks, not of what the weights learnt); got {' '.join(overrides)}")
    mcfg = model_config_of(merge(ckpt.config, given), ckpt.path, ckpt.mpf6d_version)
    mcfg = dataclasses.replace(mcfg, seg_input_downsample=model.cfg.seg_input_downsample)
    rebuilt = build_model(mcfg, ckpt.num_classes)
    rebuilt.load_state_dict(ckpt.model_state)
    return rebuilt.eval()


def validation_frames(args, ckpt) -> tuple[object, list[int]]:
    """The dataset and frame indices scored: the held-out frames of a training run, or a split's first N."""
    if args.split != "heldout":
        ds = open_dataset(args.data, args.split)
        return ds, list(range(len(ds) if args.frames is None else min(args.frames, len(ds))))
    sets = [f"train.val_max_frames={args.val_frames}", "train.workers=0", f"train.seed={args.seed}"]
    cfg = config_from_dict(merge(ckpt.config, parse_overrides(sets)), f"{args.checkpoint} + {sets}")
    with tempfile.TemporaryDirectory(prefix="mpf6d-segbreak-") as tmp:
        plan = plan_run(cfg, args.data, os.path.join(tmp, "run"), split=args.train_split, val_split="heldout")
    return plan.val_ds, list(plan.val_indices)


def score_instances(model, ds, indices: Sequence[int], obj_ids: Sequence[int]) -> list[InstanceScore]:
    class_of = {obj: i + 1 for i, obj in enumerate(obj_ids)}
    d = model.cfg.seg_input_downsample
    scores = []
    for i in indices:
        frame = ds[i]
        rgb = torch.from_numpy(frame.rgb).permute(2, 0, 1).float()[None] / 255
        with torch.inference_mode():
            label = model.labels(model.segment(rgb, test_flip=bool(model.cfg.seg_test_flip)))[0]
        H, W = frame.rgb.shape[:2]
        full = label.repeat_interleave(d, 0).repeat_interleave(d, 1)[:H, :W]  # each frame pixel's label
        for inst in frame.instances:
            if inst.mask is None or not inst.mask.any() or inst.obj_id not in class_of:
                continue
            c = class_of[inst.obj_id]
            gt = torch.from_numpy(inst.mask)
            post = model.mask_postprocess((label == c)[None], d)
            iou = float(instance_mask_iou(post.masks, d, gt[None])[0]) if bool(post.found[0]) else None
            under = full[gt]
            n = max(len(under), 1)
            bg, own = float((under == 0).sum()) / n, float((under == c).sum()) / n
            k, best = component_ious(model.mask_postprocess, label == c, d, gt)
            scores.append(InstanceScore(inst.obj_id, float(inst.visib_fract), int(gt.sum()), iou,
                                        (bg, own, max(0.0, 1.0 - bg - own)), k, best))
    return scores


def component_ious(post, mask: Tensor, stride: int, gt: Tensor) -> tuple[int, float | None]:
    """(components, best IoU) of a class mask ``(h, w)`` bool on a grid of ``stride`` pixels after
    ``post``'s median filter and dilation (the components its largest-component rule chooses among;
    those of at least ``post.min_pixels`` full-resolution pixels, which it could keep), each scored
    against the full-resolution GT mask ``(H, W)`` bool; (0, None) where none is left."""
    m = dilate_binary(median_filter_binary(mask[None], post.median_kernel), post.dilate_kernel)
    labels = connected_components(m)[0]
    ids, pixels = labels.unique(return_counts=True)
    ids = ids[(ids > 0) & (pixels * stride * stride >= post.min_pixels)]
    if len(ids) == 0:
        return 0, None
    ious = instance_mask_iou(labels[None] == ids[:, None, None], stride, gt[None].expand(len(ids), -1, -1))
    return len(ids), float(ious.max())


def print_tables(scores: Sequence[InstanceScore], names: dict[int, str]) -> None:
    n = max(len(scores), 1)
    bad = [s for s in scores if s.bad]
    print(f"{len(scores)} visible instances: {100 * len(bad) / n:.1f} % bad (mask IoU < 0.5 or none), "
          f"{100 * sum(s.iou is None for s in scores) / n:.1f} % not found")

    def table(title: str, rows, fmt) -> None:
        print(f"\n| {title} | instances | bad % | not found % |\n|---|---|---|---|")
        for lo, hi, k, b, lost in rows:
            print(f"| {fmt(lo, hi)} | {k} | {100 * b / max(k, 1):.1f} | {100 * lost / max(k, 1):.1f} |")

    table("visible fraction", bin_rows([s.visib_fract for s in scores], scores, VISIBLE_BINS),
          lambda lo, hi: f"{lo:.1f}–{min(hi, 1.0):.1f}")
    table("visible pixels", bin_rows([s.pixels for s in scores], scores, PIXEL_BINS),
          lambda lo, hi: f"{lo}–{hi}" if hi < 10 ** 9 else f"≥ {lo}")
    print("\n| object | instances | bad % | not found % | mean IoU of the found |\n|---|---|---|---|---|")
    for obj in sorted({s.obj_id for s in scores}):
        mine = [s for s in scores if s.obj_id == obj]
        found = [s.iou for s in mine if s.iou is not None]
        print(f"| {names.get(obj, obj)} | {len(mine)} | {100 * sum(s.bad for s in mine) / len(mine):.1f} | "
              f"{100 * sum(s.iou is None for s in mine) / len(mine):.1f} | "
              f"{np.mean(found) if found else float('nan'):.3f} |")
    rescued = [s for s in bad if s.best_component_iou is not None and s.best_component_iou >= 0.5]
    print(f"\ncomponents of the class mask (median, dilation): {np.mean([s.components for s in scores]):.2f} a "
          f"mask, {100 * np.mean([s.components > 1 for s in scores]):.1f} % with more than one; bad instances "
          f"that another component would make good (IoU ≥ 0.5, the largest-component rule's misses): "
          f"{len(rescued)} ({100 * len(rescued) / n:.1f} % of the instances)")
    for what, group in (("bad", bad), ("the others", [s for s in scores if not s.bad])):
        if group:
            share = np.mean([s.label_share for s in group], axis=0)
            print(f"\nvisible GT pixels of {what} ({len(group)}): background {100 * share[0]:.0f} %, own class "
                  f"{100 * share[1]:.0f} %, another object {100 * share[2]:.0f} %")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--split", default="heldout",
                   help="'heldout' (default): the hold-out a --val-split heldout run of --data validates on; "
                        "else a split of --data, its first --frames frames")
    p.add_argument("--train-split", default="train", help="with --split heldout: the split the run trains on")
    p.add_argument("--val-frames", type=int, default=120, help="with --split heldout: train.val_max_frames")
    p.add_argument("--frames", type=int, default=None, help="with another --split: its first N frames")
    p.add_argument("--seed", type=int, default=0, help="train.seed of the hold-out pick (default 0)")
    p.add_argument("--input-downsample", type=int, default=None, metavar="D",
                   help="run the segmentation on the frame pooled by D instead of the checkpoint's own")
    p.add_argument("--set", dest="overrides", nargs="+", default=[], metavar="model.KEY=VALUE",
                   help=f"mask settings before scoring, KEY one of {', '.join(MASK_KEYS)}")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    model, ckpt = load_network(args.checkpoint)
    if args.input_downsample is not None:
        if args.input_downsample < 1:
            p.error("--input-downsample must be an integer ≥ 1")
        model.cfg = dataclasses.replace(model.cfg, seg_input_downsample=args.input_downsample)
    try:
        model = with_mask_settings(model, ckpt, args.overrides)
    except ConfigError as e:
        p.error(str(e))
    ds, indices = validation_frames(args, ckpt)
    print(f"{args.checkpoint} on {args.data} ({args.split}, {len(indices)} frames), segmentation input pooled by "
          f"{model.cfg.seg_input_downsample}" + (f", {' '.join(args.overrides)}" if args.overrides else ""))
    names = {obj: m.name for obj, m in ds.models.items()}
    print_tables(score_instances(model, ds, indices, ckpt.obj_ids), names)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
