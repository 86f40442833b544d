"""Validation: a network scored on validation frames, as training scores it (``val/*``).

:class:`Validator` needs no trainer: the trainer calls it on its network (the weights' average where
there is one) at each validation, and a benchmark calls it on a checkpoint's weights with other inference
settings (:meth:`Validator.for_plan`, :func:`network_from_state`). Every instance is posed twice, from
its ground-truth visible mask and from the network's own predicted mask, on the same segmentation forward;
see :meth:`Validator.__call__` for the keys.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from mpf6d.checkpoint import ObjectInfo
from mpf6d.config import ExperimentConfig
from mpf6d.data.batch import FrameBatch
from mpf6d.geometry.icp import class_normal_table, class_point_table
from mpf6d.models.mask_postprocess import mask_boxes
from mpf6d.models.mpf6d import MPF6DOutput, depth_refine, icp_observed_points, instance_mask_iou
from mpf6d.training.distributed import DistContext, all_reduce_sum, broadcast_buffers
from mpf6d.training.loaders import run_loader, worker_modules
from mpf6d.training.losses import ObjectTable, add_distance, iou_from_confusion, segmentation_confusion, segmentation_loss
from mpf6d.training.sampler import ShardedBatchSampler, shard_evenly
from mpf6d.training.train_state import step_seed

VAL_MODEL_POINTS = 500  # validation distances use at least this many model points, whatever the loss's M

#: the kinds of failure from predicted masks (:func:`mask_gap_counts`), in the order of its counts
MASK_GAP = ("lost", "wrong_mask", "loose_mask", "good_mask", "gt_fails")


def mask_gap_counts(ok_gt: torch.Tensor, ok_pred: torch.Tensor, found: torch.Tensor, iou: torch.Tensor
                    ) -> torch.Tensor:
    """Counts ``(5,)`` of the instances that fail from predicted masks, by why (:data:`MASK_GAP`): no
    predicted mask to pose from (``lost``, as ``val/lost_pred``); the GT mask poses it right and the
    predicted one has IoU < 0.5 with it (``wrong_mask``), 0.5–0.8 (``loose_mask``) or ≥ 0.8
    (``good_mask``); the GT mask fails too (``gt_fails``). Inputs ``(I,)``: the passes from GT and
    from predicted masks, whether the instance was posed from a predicted mask, and that mask's IoU
    with the visible GT mask."""
    fail = ~ok_pred
    lost = fail & ~found
    gt_fails = fail & found & ~ok_gt
    mask = fail & found & ok_gt
    kinds = (lost, mask & (iou < 0.5), mask & (iou >= 0.5) & (iou < 0.8), mask & (iou >= 0.8), gt_fails)
    return torch.stack([k.sum() for k in kinds]).double()


def object_tag(name: str) -> str:
    """An object's name as a metric key may hold it (``val/acc/<obj_id>_<tag>``)."""
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in name)


def class_names(models: dict, obj_ids: list[int]) -> list[str]:
    """The per-object metric keys of the classes 1..C: ``<obj_id:02d>_<tag>`` (``val/acc/01_ape``)."""
    return [f"{o:02d}_{object_tag(models[o].name)}" for o in obj_ids]


def object_table(cfg: ExperimentConfig, models: dict, obj_ids: list[int], device: torch.device) -> ObjectTable:
    """The per-object model points, symmetries and diameters that the losses and validation share."""
    t = cfg.train
    return ObjectTable.from_models(models, obj_ids, pool_size=max(2000, t.num_model_points),
                                   symmetric_loss=t.symmetric_loss, seed=t.seed,
                                   continuous_steps=t.continuous_symmetry_steps).to(device)


def network_from_state(cfg: ExperimentConfig, num_classes: int, state: dict[str, torch.Tensor],
                       device: torch.device | str = "cpu") -> nn.Module:
    """The network of ``cfg`` with a checkpoint's weights (``Checkpoint.model_state``), in eval mode."""
    from mpf6d.models import build_model

    module = build_model(cfg.model, num_classes=num_classes).to(device)
    module.load_state_dict(state)
    return module.eval()


class Validator:
    """Scores a network on validation frames (all-reduced over the ranks of ``ctx``, each its shard).

    Args:
        cfg: the experiment; its ``train`` settings (accuracy threshold, loss settings for ``val/seg_loss``,
            batch size, workers, seed of the draws) and ``model`` inference settings (``icp_*``,
            ``mask_components``) are those validation uses.
        val_set: a :class:`~mpf6d.data.training_dataset.TrainingDataset` of the validation frames
            (without augmentation); ``indices``: the frames of it to score.
        table: the objects' points (:func:`object_table`); ``objects``: the checkpoint's object records
            (their points are what the depth refinement registers to); ``class_names``: metric keys per
            class (``<obj_id:02d>_<tag>``).
        ctx, device: the process group (default: one process) and the device (default: the group's).
    """

    def __init__(self, cfg: ExperimentConfig, val_set, indices: list[int], table: ObjectTable,
                 objects: list[ObjectInfo], class_names: list[str], ctx: DistContext | None = None,
                 device: torch.device | None = None) -> None:
        self.cfg, self.val_set, self.indices = cfg, val_set, list(indices)
        self.table, self.objects, self.class_names = table, objects, class_names
        self.ctx = ctx or DistContext()
        self.device = device or self.ctx.device
        self._loader = None
        self._icp_points: torch.Tensor | None = None  # (C+1, P, 3) m: the checkpoint's model points per class
        self._icp_normals: torch.Tensor | None = None  # (C+1, P, 3): their normals (point-to-plane ICP)

    @classmethod
    def for_plan(cls, plan, ctx: DistContext | None = None) -> Validator:
        """The validator of a :class:`~mpf6d.training.plan.RunPlan`'s validation frames, with the plan's
        config (a benchmark re-validating a checkpoint: ``plan_run`` of its config, then this)."""
        from mpf6d.data.training_dataset import TrainingDataset

        cfg, ctx = plan.config, ctx or DistContext()
        obj_ids = list(cfg.objects)
        models = plan.train_ds.models
        val_set = TrainingDataset(plan.val_ds, obj_ids, augment=False, seed=cfg.train.seed, validate=False,
                                  cache_frames=cfg.train.cache_frames)
        return cls(cfg, val_set, plan.val_indices, object_table(cfg, models, obj_ids, ctx.device),
                   [ObjectInfo.from_model(models[o]) for o in obj_ids],
                   class_names(models, obj_ids), ctx)

    def close(self) -> None:
        """Stop the loader's persistent workers (a later call starts new ones)."""
        self._loader = None

    def _batches(self, idx: list[int]):
        if self._loader is None:
            t = self.cfg.train
            self._loader = run_loader(self.val_set, ShardedBatchSampler(idx, t.batch_size, shuffle=False, pad=False),
                                      t, self.device, worker_modules(self.val_set))
        return self._loader

    @staticmethod
    def _final_pose(out, refined: bool) -> tuple[torch.Tensor, torch.Tensor]:
        return out.refined[-1] if (refined and out.refined) else (out.R, out.t)

    def _icp_pose(self, out, refined: bool, batch: FrameBatch, generator: torch.Generator
                  ) -> tuple[torch.Tensor, torch.Tensor]:
        """The poses of the batch's instances after ``model.icp_iters`` iterations of depth refinement of
        this validation's final poses (refined with its own refiner iterations), to the model points the
        checkpoint carries, from ``model.icp_num_points`` observed points drawn with ``generator`` (0: the
        network's), as inference registers them — from ``model.icp_starts``' rotations, as inference does."""
        m = self.cfg.model
        if self._icp_points is None:
            self._icp_points = class_point_table([i.points for i in self.objects])[0].to(self.device)
        R, tt = self._final_pose(out, refined)
        if m.icp_metric == "plane" and self._icp_normals is None:
            self._icp_normals = class_normal_table([i.points for i in self.objects]).to(self.device)
        normals = self._icp_normals[batch.inst_class] if m.icp_metric == "plane" else None
        observed = icp_observed_points(out, batch.rgb, batch.depth, batch.K, batch.inst_frame, m, generator)
        return depth_refine(m, observed, self._icp_points[batch.inst_class], R, tt, out.valid, batch.depth, batch.K,
                            batch.inst_frame, model_normals=normals)

    def _pose_stats(self, out, batch, refined: bool, pose: tuple[torch.Tensor, torch.Tensor] | None = None
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Per-class sums ``(C+1, 6)`` of one validation forward: n, n_found, ADD(-S) sum (m), n_ok, and
        the two halves of the error: translation error ‖t̂ − t‖ sum (m) and the ADD(-S) of (R̂, t) —
        the estimated rotation at the true translation — sum (m); and per instance ``(I,)`` bool: its
        pass, and whether it was posed at all. ``pose``: (R, t) instead of the network's (refined or
        not)."""
        t, cls = self.cfg.train, batch.inst_class
        R, tt = pose if pose is not None else self._final_pose(out, refined)
        x = self.table.sample_points(cls, max(t.num_model_points, VAL_MODEL_POINTS), None)
        sym = self.table.symmetric[cls]
        d = add_distance(R.float(), tt.float(), batch.inst_R, batch.inst_t, x, sym, t.nn_chunk_elements).double()
        d_rot = add_distance(R.float(), batch.inst_t, batch.inst_R, batch.inst_t, x, sym, t.nn_chunk_elements).double()
        d_t = (tt.float() - batch.inst_t).norm(dim=-1).double()
        found = out.valid & torch.isfinite(d)
        ok = found & (d < t.accuracy_threshold * self.table.diameter[cls].double())
        upd = torch.stack([torch.ones_like(d), found.double(), torch.where(found, d, 0.0), ok.double(),
                           torch.where(found, d_t, 0.0), torch.where(found, d_rot, 0.0)], 1)
        C1 = len(self.class_names) + 1
        return torch.zeros(C1, 6, dtype=torch.float64, device=self.device).index_add_(0, cls, upd), ok, found

    @torch.no_grad()
    def __call__(self, model: nn.Module, refine_iters: int, use_gt_masks: bool) -> dict[str, float]:
        """Validation metrics of ``model`` (left in eval mode) with ``refine_iters`` refiner iterations;
        ``use_gt_masks``: whether the masks training uses now are the GT ones (the warm-up), which picks
        the figures of ``val/acc``, ``val/add_mean`` and ``val/lost``.

        * ``val/acc_gt`` / ``val/acc_pred``: ADD(-S) < threshold·d with GT / predicted masks (a lost
          instance is a failure); ``val/add_gt`` / ``val/add_pred`` mean ADD(-S) in m over found instances;
        * with the refiner (``refine_iters`` > 0), each of the keys above (``acc``, ``add``, ``terr``,
          ``radd``, ``lost``) again with the suffix ``_unrefined`` (``val/acc_pred_unrefined``, ...): the
          same poses before the refiner, so that what it buys is read off one validation;
        * with ``model.icp_iters`` > 0, the same keys suffixed ``_icp``: this validation's final poses after
          the depth refinement (:func:`~mpf6d.geometry.icp.icp_refine`); the unsuffixed keys,
          which drive ``best`` and the margins, stay the network's;
        * with ``model.mask_components`` = K > 1 the predicted-mask poses are those of each instance's
          kept hypothesis among its class mask's K largest components (:meth:`MPF6D.estimate_hypotheses`;
          the GT-mask figures and every draw of the largest components are K = 1's);
        * ``val/found``: share of instances whose predicted mask (the argmax of its class, before
          post-processing) has IoU ≥ 0.5 with the visible GT mask; ``val/lost_pred``: instances the
          predicted masks lose (no component);
        * ``val/terr_gt`` / ``val/terr_pred``: mean translation error ‖t̂ − t‖ in m, and ``val/radd_gt`` /
          ``val/radd_pred``: mean ADD(-S) in m of the estimated rotation at the true translation (which
          half of the pose the error comes from);
        * ``val/acc``, ``val/add_mean``, ``val/lost``: those of the masks training uses now (GT during the
          warm-up), which drive `best`, the warm-up and the margins;
        * ``val/gap_<kind>``: where the instances that fail from predicted masks but not (or also) from
          GT masks go, as shares of all instances (:data:`MASK_GAP`, with ICP where it runs);
        * ``val/seg_loss`` (the training cross-entropy), ``val/miou`` (object classes), per object
          ``val/acc/<obj>``, ``val/add/<obj>``, ``val/iou/<obj>``.
        """
        ctx, dev = self.ctx, self.device
        broadcast_buffers(model, ctx)  # one network on every rank's shard: rank 0's statistics
        model.eval()
        C1 = len(self.class_names) + 1
        t = self.cfg.train
        iters = refine_iters
        icp = self.cfg.model.icp_iters > 0
        modes = (("gt", "pred") + (("gt_unrefined", "pred_unrefined") if iters > 0 else ())
                 + (("gt_icp", "pred_icp") if icp else ()))
        stats = {k: torch.zeros(C1, 6, dtype=torch.float64, device=dev) for k in modes}
        found_iou = torch.zeros(2, dtype=torch.float64, device=dev)  # n IoU ≥ 0.5, n
        confusion = torch.zeros(C1, C1, dtype=torch.int64, device=dev)
        seg = torch.zeros(2, dtype=torch.float64, device=dev)  # loss sum over frames, frames
        gap = torch.zeros(len(MASK_GAP), dtype=torch.float64, device=dev)  # see mask_gap_counts
        idx = shard_evenly(self.indices, ctx.rank, ctx.world_size)
        if idx:
            gen = torch.Generator(device=dev).manual_seed(step_seed(t.seed, 0, 0) + 7)
            # the depth refinement's own draws, so that its settings leave the network's figures alone
            icp_gen = torch.Generator(device=dev).manual_seed(step_seed(t.seed, 0, 0) + 11)
            for batch in self._batches(idx):
                batch = batch.to(dev)
                seg_logits = model.segment(batch.rgb, model.cfg.seg_test_flip).float()  # as inference segments
                B = batch.rgb.shape[0]
                seg[0] += float(segmentation_loss(seg_logits, batch.label, t.seg_loss_full_resolution,
                                                  t.seg_background_weight)) * B
                seg[1] += B
                confusion += segmentation_confusion(model.label_logits(seg_logits), batch.label)
                cls, fr = batch.inst_class, batch.inst_frame
                if len(cls) == 0:
                    continue
                gt_masks = batch.inst_mask.bool()
                gt_boxes, gt_found = mask_boxes(gt_masks)
                label = model.labels(seg_logits)  # once, for the masks and the found rate
                # with mask hypotheses (model.mask_components > 1) several components an instance, one kept
                k = model.cfg.mask_components
                pred = model.predict_masks(seg_logits, fr, cls, label, k)
                args = (batch.rgb, batch.depth, batch.K, fr, cls)
                passed: dict[str, list[torch.Tensor]] = {}  # mode → each instance's [pass, posed]
                outs: dict[str, MPF6DOutput] = {
                    "gt": model.estimate_poses(seg_logits, *args, gt_masks, 1, gt_boxes, gt_found, iters, gen),
                    "pred": model.estimate_hypotheses(seg_logits, *args, pred, k, iters, gen,
                                                      unfound_largest=True)[0]}
                for key, out in outs.items():
                    s_, *passed[key] = self._pose_stats(out, batch, iters > 0)
                    stats[key] += s_
                    if iters > 0:  # the same poses before the refiner: what it buys
                        stats[f"{key}_unrefined"] += self._pose_stats(out, batch, False)[0]
                    if icp:  # and after the depth refinement inference runs
                        s_, *passed[f"{key}_icp"] = self._pose_stats(out, batch, iters > 0,
                                                                   self._icp_pose(out, iters > 0, batch, icp_gen))
                        stats[f"{key}_icp"] += s_
                final = "_icp" if icp else ""  # the poses inference returns
                (ok_gt, _), (ok_pred, posed) = passed[f"gt{final}"], passed[f"pred{final}"]
                gap += mask_gap_counts(ok_gt, ok_pred, posed, instance_mask_iou(outs["pred"].masks, pred.stride,
                                                                                gt_masks))
                # found: the raw predicted mask of the instance's class vs its visible GT mask
                iou = instance_mask_iou(label[fr] == cls[:, None, None], self.cfg.model.seg_input_downsample,
                                        gt_masks)
                found_iou += torch.tensor([float((iou >= 0.5).sum()), float(len(cls))], dtype=torch.float64,
                                          device=dev)
        for tensor in (*stats.values(), found_iou, confusion, seg, gap):
            all_reduce_sum(tensor, ctx)
        return self._metrics(stats, found_iou, confusion, seg, gap, iters, use_gt_masks)

    def _metrics(self, stats: dict[str, torch.Tensor], found_iou: torch.Tensor, confusion: torch.Tensor,
                 seg: torch.Tensor, gap: torch.Tensor, iters: int, use_gt_masks: bool) -> dict[str, float]:
        iou = iou_from_confusion(confusion.cpu())
        obj_iou = iou[1:]
        m: dict[str, float] = {
            "val/seg_loss": float(seg[0] / seg[1].clamp_min(1)),
            "val/miou": float(torch.nanmean(obj_iou)) if bool(torch.isfinite(obj_iou).any()) else 0.0,
            "val/iou_background": float(iou[0]) if math.isfinite(float(iou[0])) else 0.0,
            "val/found": float(found_iou[0] / found_iou[1]) if found_iou[1] > 0 else 0.0,
        }
        per_mode = {}
        for key, st in stats.items():
            s_ = st.cpu()
            n, found, dsum, ok = s_[:, 0], s_[:, 1], s_[:, 2], s_[:, 3]
            per_mode[key] = (n, found, dsum, ok)
            m[f"val/acc_{key}"] = float(ok.sum() / n.sum()) if n.sum() > 0 else 0.0
            m[f"val/add_{key}"] = float(dsum.sum() / found.sum()) if found.sum() > 0 else math.inf
            # where the error is: translation alone (m), and the rotation alone (ADD(-S) at the true t, m)
            m[f"val/terr_{key}"] = float(s_[:, 4].sum() / found.sum()) if found.sum() > 0 else math.inf
            m[f"val/radd_{key}"] = float(s_[:, 5].sum() / found.sum()) if found.sum() > 0 else math.inf
            m[f"val/lost_{key}"] = float(n.sum() - found.sum())
        mode = "gt" if use_gt_masks else "pred"
        n, found, dsum, ok = per_mode[mode]
        m.update({
            "val/add_mean": m[f"val/add_{mode}"],
            "val/acc": m[f"val/acc_{mode}"],
            "val/lost": m[f"val/lost_{mode}"],
            "val/instances": float(n.sum()),
            "val/gt_masks": float(use_gt_masks),
            "val/refined": float(iters > 0),
        })
        m.update({f"val/gap_{k}": float(v) / max(float(n.sum()), 1.0) for k, v in zip(MASK_GAP, gap.tolist())})
        for k, name in enumerate(self.class_names, start=1):
            if n[k] > 0:
                m[f"val/acc/{name}"] = float(ok[k] / n[k])
                m[f"val/add/{name}"] = float(dsum[k] / found[k]) if found[k] > 0 else math.inf
                m[f"val/iou/{name}"] = float(iou[k]) if math.isfinite(float(iou[k])) else 0.0
        return m
