"""Inference settings of one trained checkpoint, compared on validation frames (no training).

The settings that do not change what the weights learnt (``mpf6d export --weights-only --set`` accepts
them: translation vote, background logit bias, mask post-processing, refiner iterations) are chosen on
held-out frames of the training data, never on a test split. This runs the training validation (:class:`~mpf6d.training.validation.Validator`) of the
checkpoint once per variant on the same frames and prints one row per variant: mIoU, the found rate
(predicted mask IoU ≥ 0.5), the share not found (no predicted mask at all, as ``mpf6d eval`` counts it; ``val/gap_lost``),
ADD(-S) < 0.1 d from GT and from predicted masks, and the predicted-mask error split into translation
alone and rotation alone (metres); with ``model.icp_iters`` > 0, the same after the depth refinement
(a dash where a variant has none). The last four columns say where the predicted masks' failures go
(with ICP where it runs; the not-found share is the fifth kind): instances that the GT mask poses right
and a predicted mask of IoU < 0.5, 0.5–0.8 or ≥ 0.8 with the visible one does not, and those that fail
from GT masks too (``val/gap_*``, :func:`mpf6d.training.validation.mask_gap_counts`); with the
predicted-mask pass rate they sum to 100 %.

    .venv/bin/python bench/inference_settings.py --checkpoint runs/ship_demo/best.pt --data runs/ship_data \\
        --val-frames 60 --variant base: --variant no-dilation:model.mask_dilate_kernel=1 \\
        --variant mean:model.translation_vote=mean

A variant is ``NAME:KEY=VALUE,KEY=VALUE`` (``NAME:`` alone: the checkpoint's own settings). ``--set``
applies to every variant. The frames are those that a run of the checkpoint's config on ``--data`` with
``--val-split heldout`` validates on (the same hold-out, the same ``train.val_max_frames`` pick), or
with ``--val-data DIR --val-split SPLIT`` those of another dataset (as ``mpf6d train --val-data``).

Every row validates with ``train.seed`` = ``--seed`` (default 0), whatever seed the checkpoint was
trained with: the validation's point draws and the model points its ADD(-S) uses follow that seed, so
two checkpoints are compared on the same draws (before 2026-12-19 each row took its checkpoint's seed,
which moved, for instance, the GT-mask column of two checkpoints with the same pose weights by two
instances of 719).

``--training-frames`` validates instead on that many training frames, evenly spaced over the frames the
run trains on: beside the held-out row, the generalization gap (a model far better on the frames it
trained on than on held-out ones wants more or more varied data, not more passes over the same):

    .venv/bin/python bench/inference_settings.py --checkpoint checkpoints/demo_small.pt --data runs/ship_data
    .venv/bin/python bench/inference_settings.py --checkpoint checkpoints/demo_small.pt --data runs/ship_data \
        --training-frames 60
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import re
import tempfile

import numpy as np
import torch

from mpf6d.checkpoint import INFERENCE_KEYS, load_checkpoint, refiner_trained
from mpf6d.config import config_from_dict
from mpf6d.configtools import merge, parse_overrides
from mpf6d.errors import ConfigError
from mpf6d.training.plan import plan_run
from mpf6d.training.validation import Validator, network_from_state

COLUMNS = (("val/miou", "mIoU", 1.0, ".3f"), ("val/found", "found %", 100.0, ".1f"),
           ("val/gap_lost", "not found %", 100.0, ".1f"),
           ("val/acc_gt", "GT masks %", 100.0, ".1f"), ("val/acc_pred", "predicted masks %", 100.0, ".1f"),
           ("val/terr_pred", "translation error mm", 1000.0, ".1f"), ("val/radd_pred", "rotation alone mm", 1000.0, ".1f"),
           ("val/acc_gt_icp", "GT masks + ICP %", 100.0, ".1f"), ("val/acc_pred_icp", "predicted masks + ICP %", 100.0, ".1f"),
           ("val/terr_pred_icp", "translation error + ICP mm", 1000.0, ".1f"),
           ("val/gap_wrong_mask", "fail: mask IoU < 0.5 %", 100.0, ".1f"),
           ("val/gap_loose_mask", "fail: mask IoU 0.5-0.8 %", 100.0, ".1f"),
           ("val/gap_good_mask", "fail: mask IoU ≥ 0.8 %", 100.0, ".1f"),
           ("val/gap_gt_fails", "fail from GT masks too %", 100.0, ".1f"))


def parse_variant(text: str) -> tuple[str, list[str]]:
    """``"name:a=1,b=2"`` → ("name", ["a=1", "b=2"]); only inference settings are accepted."""
    name, _, sets = text.partition(":")
    overrides = [s for s in re.split(r",(?=\s*[\w.]+=)", sets) if s.strip()]  # a list value keeps its commas
    for o in overrides:
        key = o.split("=", 1)[0].strip()
        if key.removeprefix("model.") not in INFERENCE_KEYS or not key.startswith("model."):
            raise ConfigError(f"--variant {text!r}: {key} is not an inference setting "
                              f"(model.{', model.'.join(INFERENCE_KEYS)})")
    return name or "variant", overrides


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", required=True, help="the dataset the checkpoint was trained on")
    p.add_argument("--split", default="train")
    p.add_argument("--val-frames", type=int, default=60, help="train.val_max_frames (default 60)")
    p.add_argument("--val-data", help="validate on this dataset's --val-split instead of --data's hold-out")
    p.add_argument("--val-split", help="with --val-data: its split (default: test)")
    p.add_argument("--training-frames", type=int, metavar="N",
                   help="validate on N training frames (evenly spaced) instead: the generalization gap")
    p.add_argument("--variant", action="append", default=[], help="NAME:KEY=VALUE,... (repeatable)")
    p.add_argument("--set", dest="overrides", nargs="+", default=[], help="inference settings for every variant")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0,
                   help="train.seed of every row (default 0): validation's point draws and model-point pool "
                        "follow it, so checkpoints trained with other seeds are compared on the same draws")
    args = p.parse_args(argv)
    if args.val_split and not args.val_data:
        p.error("--val-split needs --val-data (without it the frames are --data's hold-out)")
    if args.val_data and args.val_split == "heldout":
        p.error("--val-split heldout takes --data's hold-out: leave --val-data out")
    if args.training_frames is not None and args.val_data:
        p.error("--training-frames takes the frames a --val-split heldout run of --data trains on: "
                "leave --val-data out")
    if args.training_frames is not None and args.training_frames < 1:
        p.error(f"--training-frames must be ≥ 1, got {args.training_frames}")
    torch.set_num_threads(args.threads)
    ckpt = load_checkpoint(args.checkpoint)
    variants = [parse_variant(v) for v in (args.variant or ["checkpoint's settings:"])]
    common = parse_variant("common:" + ",".join(args.overrides))[1]
    frames = (f"{args.data} training frames, {args.training_frames} evenly spaced" if args.training_frames
              else f"{args.val_data} '{args.val_split or 'test'}' frames, at most {args.val_frames}" if args.val_data
              else f"{args.data} held-out frames, at most {args.val_frames}")
    print(f"{args.checkpoint} (epoch {ckpt.epoch}, step {ckpt.step}) on {frames}, {args.threads} threads, "
          f"draws of seed {args.seed}; refiner "
          + ("trained: model.refine_iters_eval iterations" if refiner_trained(ckpt) else "not trained: none"))
    print("| variant | " + " | ".join(c[1] for c in COLUMNS) + " |")
    print("|---|" + "---|" * len(COLUMNS))
    for name, overrides in variants:
        sets = common + overrides + [f"train.val_max_frames={args.val_frames}", "train.workers=0",
                                     f"train.seed={args.seed}"]
        cfg = config_from_dict(merge(ckpt.config, parse_overrides(sets)), f"{args.checkpoint} + {sets}")
        with tempfile.TemporaryDirectory(prefix="mpf6d-settings-") as tmp:
            if args.val_data:
                plan = plan_run(cfg, args.data, os.path.join(tmp, "run"), split=args.split, val_data=args.val_data,
                                val_split=args.val_split or "test")
            else:
                plan = plan_run(cfg, args.data, os.path.join(tmp, "run"), split=args.split, val_split="heldout")
            if args.training_frames:
                pick = np.linspace(0, len(plan.train_indices) - 1, args.training_frames).round().astype(int)
                chosen = sorted({plan.train_indices[i] for i in pick})
                plan = dataclasses.replace(plan, val_ds=plan.train_ds, val_indices=chosen,
                                           val_source=f"{len(chosen)} training frames, evenly spaced",
                                           sources={**plan.sources, "val_indices": chosen})
            validator = Validator.for_plan(plan)
            model = network_from_state(plan.config, len(plan.config.objects), ckpt.model_state)
            # the refiner as inference runs it: model.refine_iters_eval iterations once it was trained
            m = validator(model, cfg.model.refine_iters_eval if refiner_trained(ckpt) else 0, use_gt_masks=False)
        cells = " | ".join(f"{m[k] * scale:{fmt}}" if k in m else "–" for k, _, scale, fmt in COLUMNS)
        print(f"| {name} | {cells} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
