"""Multi-start depth refinement: can ICP from several rotations fix the network's large rotation errors?

After the depth refinement (``model.icp_iters``) most failures of the shipped demo model are rotations
more than 30° off, which ICP's local minimum keeps. This runs, on the validation frames of a checkpoint
(the frames ``bench/inference_settings.py`` uses), ICP from K starting rotations per instance — the
network's rotation R composed in the object frame with each rotation G of a set, R·G, at the network's
translation — and reports ADD(-S) < 0.1 d:

* ``first``: the network's start alone (the checkpoint's own depth refinement: its ``model.icp_iters``
  and ``model.icp_num_points``, drawn with this script's seed);
* ``oracle``: any start ends within the threshold (the best a selection of these starts can reach);
* ``inlier X mm`` / ``truncated X mm``: the start whose refined pose puts the most observed points
  within X mm of the model, or has the lowest mean distance truncated at X mm (the usual depth
  verification of RGB-D pose hypotheses).
* ``visible X mm``: the start whose refined pose the whole depth image agrees with best
  (:func:`~mpf6d.geometry.multi_start_icp.depth_agreement`: model points the observed depth confirms
  within X mm, less those it contradicts — free space the model would fill), as ``model.icp_starts``
  chooses with ``model.icp_start_margin=0``;
* ``visible X mm, keep``: the same, but the network's start is kept unless another beats its score by
  more than ``--keep-margin`` (default: the checkpoint's ``model.icp_start_margin``), as inference chooses.

Sets: every start set but ``none`` (``mpf6d.geometry.multi_start_icp.START_SET_DESCRIPTIONS`` says what each
holds).
For the poses from GT masks and from the predicted masks of the same segmentation forward.

    .venv/bin/python bench/icp_hypotheses.py --checkpoint checkpoints/demo_small.pt --data runs/ship_data
"""
from __future__ import annotations

import argparse
import os
import tempfile

import torch
from torch import Tensor

from mpf6d.checkpoint import load_checkpoint, refiner_trained
from mpf6d.config import config_from_dict
from mpf6d.configtools import merge, parse_overrides
from mpf6d.geometry.icp import class_normal_table, class_point_table, icp_refine
from mpf6d.geometry.multi_start_icp import START_SETS, depth_agreement, start_rotations
from mpf6d.models.mpf6d import icp_observed_points
from mpf6d.models.mask_postprocess import mask_boxes
from mpf6d.training.losses import add_distance
from mpf6d.training.sampler import ShardedBatchSampler
from mpf6d.training.loaders import run_loader, worker_modules
from mpf6d.training.plan import plan_run
from mpf6d.training.validation import VAL_MODEL_POINTS, Validator, network_from_state

TAUS_M = (0.005, 0.01, 0.02)
VISIBLE_TAUS_M = (0.01, 0.02)


def start_sets(names: list[str] | None = None) -> dict[str, Tensor]:
    """Name → ``(K, 3, 3)`` object-frame rotations composed with the network's rotation (identity first), for
    ``names`` (default: every set but "none")."""
    return {name: start_rotations(name) for name in (names or [n for n in START_SETS if n != "none"])}


def fit_scores(points: Tensor, model_points: Tensor, R: Tensor, t: Tensor, tau: float) -> tuple[Tensor, Tensor]:
    """Depth fit of poses: share of the observed points ``(I, N, 3)`` within ``tau`` metres of the model
    points ``(I, M, 3)`` placed at (R, t), and their mean distance truncated at ``tau`` (metres)."""
    d = torch.cdist((points - t[:, None, :]) @ R, model_points).min(dim=2).values
    return (d < tau).double().mean(1), d.clamp(max=tau).double().mean(1)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", required=True, help="the dataset the checkpoint was trained on (its hold-out)")
    p.add_argument("--val-frames", type=int, default=60)
    p.add_argument("--val-data", help="pose this dataset's --val-split instead of --data's hold-out")
    p.add_argument("--val-split", default="test", help="with --val-data: its split (default: test)")
    p.add_argument("--sets", nargs="+", choices=[n for n in START_SETS if n != "none"], default=None,
                   help="the start sets to try (default: all; each costs its starts' ICP)")
    p.add_argument("--masks", choices=("both", "gt", "predicted"), default="both",
                   help="pose from GT masks, the predicted ones, or both (default)")
    p.add_argument("--keep-margin", type=float, default=None, metavar="SHARE",
                   help="the 'keep' columns' margin, a share of the model points (default: the checkpoint's "
                        "model.icp_start_margin)")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    ckpt = load_checkpoint(args.checkpoint)
    cfg = config_from_dict(merge(ckpt.config, parse_overrides([f"train.val_max_frames={args.val_frames}",
                                                                "train.workers=0"])), args.checkpoint)
    m = cfg.model
    iters = max(1, m.icp_iters)
    keep_margin = m.icp_start_margin if args.keep_margin is None else args.keep_margin
    sets = start_sets(args.sets)
    mask_kinds = {"both": ("GT masks", "predicted masks"), "gt": ("GT masks",), "predicted": ("predicted masks",)}[
        args.masks]
    hits: dict[tuple[str, str, str], float] = {}
    n_total = 0
    with tempfile.TemporaryDirectory(prefix="mpf6d-icp-starts-") as tmp:
        run = os.path.join(tmp, "run")
        plan = (plan_run(cfg, args.data, run, val_data=args.val_data, val_split=args.val_split) if args.val_data
                else plan_run(cfg, args.data, run, val_split="heldout"))
        # the validation's frames, object table and checkpoint records, without a trainer
        val = Validator.for_plan(plan)
        device = val.device
        model = network_from_state(plan.config, len(plan.config.objects), ckpt.model_state, device)
        table = class_point_table([i.points for i in val.objects])[0].to(device)
        normals = (class_normal_table([i.points for i in val.objects]).to(device)
                   if m.icp_metric == "plane" else None)  # the checkpoint's ICP step, as inference takes it
        refine = m.refine_iters_eval if refiner_trained(ckpt) else 0  # as inference runs it
        loader = run_loader(val.val_set, ShardedBatchSampler(plan.val_indices, 8, shuffle=False, pad=False),
                            plan.config.train, device, worker_modules(val.val_set))
        gen = torch.Generator(device=device).manual_seed(0)
        icp_gen = torch.Generator(device=device).manual_seed(1)
        with torch.inference_mode():
            for batch in loader:
                batch = batch.to(device)
                cls, fr = batch.inst_class, batch.inst_frame
                if len(cls) == 0:
                    continue
                n_total += len(cls)
                seg_logits = model.segment(batch.rgb, model.cfg.seg_test_flip).float()
                gt_masks = batch.inst_mask.bool()
                gt_boxes, gt_found = mask_boxes(gt_masks)
                pred = model.predict_masks(seg_logits, fr, cls, model.labels(seg_logits))
                x = val.table.sample_points(cls, VAL_MODEL_POINTS, None)
                sym, diam = val.table.symmetric[cls], val.table.diameter[cls]
                for masks_name, (masks, stride, boxes, found) in {
                        "GT masks": (gt_masks, 1, gt_boxes, gt_found),
                        "predicted masks": (pred.masks, pred.stride, pred.boxes, pred.found)}.items():
                    if masks_name not in mask_kinds:
                        continue
                    out = model.estimate_poses(seg_logits, batch.rgb, batch.depth, batch.K, fr, cls, masks, stride,
                                               boxes, found, refine, gen)
                    R_net, t_net = out.refined[-1] if refine > 0 else (out.R, out.t)
                    # ICP's observed cloud, as the checkpoint's model.icp_num_points asks
                    observed = icp_observed_points(out, batch.rgb, batch.depth, batch.K, fr, m, icp_gen)
                    I = len(cls)
                    for set_name, G in sets.items():
                        K = G.shape[0]
                        rep = lambda a: a.repeat_interleave(K, 0)  # noqa: E731  (I, ...) → (I·K, ...)
                        R0 = (R_net.float()[:, None] @ G.to(device)[None]).reshape(-1, 3, 3)
                        P, X = rep(observed.float()), rep(table[cls])
                        R, t = icp_refine(P, X, R0, rep(t_net.float()), iters, tuple(m.icp_max_distance),
                                          m.icp_trim, rep(out.valid), None if normals is None else rep(normals[cls]))
                        d = add_distance(R, t, rep(batch.inst_R), rep(batch.inst_t), rep(x), rep(sym)).view(I, K)
                        ok = (d < 0.1 * diam[:, None]) & out.valid[:, None]
                        rows = {"first": ok[:, 0], "oracle": ok.any(1)}
                        for tau in TAUS_M:
                            inl, trunc = (s.view(I, K) for s in fit_scores(P, X, R, t, tau))
                            ar = torch.arange(I)
                            rows[f"inlier {tau * 1000:.0f} mm"] = ok[ar, inl.argmax(1)]
                            rows[f"truncated {tau * 1000:.0f} mm"] = ok[ar, trunc.argmin(1)]
                        for tau in VISIBLE_TAUS_M:
                            vis = depth_agreement(batch.depth, batch.K, rep(fr), X, R, t, tau).view(I, K)
                            ar = torch.arange(I)
                            best = vis.argmax(1)
                            rows[f"visible {tau * 1000:.0f} mm"] = ok[ar, best]
                            keep = vis[ar, best] <= vis[:, 0] + keep_margin  # as multi_start_icp: ties keep
                            rows[f"visible {tau * 1000:.0f} mm, keep"] = ok[ar, torch.where(keep, 0, best)]
                        for rule, v in rows.items():
                            key = (masks_name, set_name, rule)
                            hits[key] = hits.get(key, 0.0) + float(v.sum())
    rules = (["first", "oracle"] + [f"{r} {tau * 1000:.0f} mm" for tau in TAUS_M for r in ("inlier", "truncated")]
             + [f"visible {tau * 1000:.0f} mm{k}" for tau in VISIBLE_TAUS_M for k in ("", ", keep")])
    frames = (f"{args.val_data} '{args.val_split}' frames" if args.val_data else f"{args.data} held-out frames")
    print(f"{args.checkpoint} on {frames} (at most {args.val_frames}, {n_total} instances), "
          f"{iters} ICP iterations per start from {m.icp_num_points or m.num_points} observed points, 'keep' "
          f"margin {keep_margin:g}; "
          f"ADD(-S) < 0.1 d, %")
    print("| masks | starts | " + " | ".join(rules) + " |")
    print("|---|---|" + "---|" * len(rules))
    for masks_name in mask_kinds:
        for set_name, G in sets.items():
            cells = " | ".join(f"{100 * hits[(masks_name, set_name, r)] / max(1, n_total):.1f}" for r in rules)
            print(f"| {masks_name} | {set_name} ({G.shape[0]}) | {cells} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
