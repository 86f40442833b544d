"""One joint training step: a batch of frames → the network → the losses → the optimiser.

The batch is cut into ``train.grad_accumulation`` chunks of frames; each chunk draws, in this order from
its own generator seeded from (seed, step, chunk): translation noise (±``translation_noise`` m per axis,
shifting an instance's cloud and its target by the same vector), the segmentation's crops, then the
forward's point sampling. Chunk c of rank r is global chunk r·k + c, so that K ranks × k chunks sample
exactly like 1 rank × K·k. The network sees GT masks during the warm-up and its own predicted masks after;
the loss is the segmentation cross-entropy + the per-point pose loss with confidence (+ the refiner's
once it trains).
"""
from __future__ import annotations

import contextlib
import dataclasses
import math
from collections.abc import Callable

import numpy as np
import torch
from torch import nn

from mpf6d.config import ExperimentConfig
from mpf6d.data.batch import FrameBatch
from mpf6d.models.mpf6d import instance_mask_iou
from mpf6d.training.distributed import DistContext, all_min, all_reduce_sum, all_true
from mpf6d.training.losses import ObjectTable, pose_loss, refiner_loss, segmentation_loss
from mpf6d.training.mask_perturbation import perturb_masks
from mpf6d.training.metering import StepMeter
from mpf6d.training.schedule import Schedule
from mpf6d.training.seg_crops import segmentation_crops
from mpf6d.training.train_state import step_seed
from mpf6d.training.warmup import MaskWarmup
from mpf6d.training.weight_average import WeightAverage


def split_frames(batch: FrameBatch, chunks: int) -> list[FrameBatch]:
    """``batch`` cut into ``chunks`` contiguous groups of frames (sizes differ by at most one), each with
    its own instances (``inst_frame`` renumbered)."""
    if chunks <= 1:
        return [batch]
    B = batch.batch_size
    bounds = np.linspace(0, B, chunks + 1).round().astype(int)
    out = []
    for a, b in zip(bounds[:-1], bounds[1:]):
        if b <= a:
            continue
        sel = (batch.inst_frame >= a) & (batch.inst_frame < b)
        out.append(FrameBatch(
            rgb=batch.rgb[a:b], depth=batch.depth[a:b], K=batch.K[a:b], label=batch.label[a:b],
            inst_frame=batch.inst_frame[sel] - int(a), inst_class=batch.inst_class[sel],
            inst_obj_id=batch.inst_obj_id[sel], inst_mask=batch.inst_mask[sel], inst_R=batch.inst_R[sel],
            inst_t=batch.inst_t[sel], scene_id=batch.scene_id[a:b], im_id=batch.im_id[a:b],
            index=batch.index[a:b]))
    return out


def keep_first_instances(batch: FrameBatch, n: int | None) -> FrameBatch:
    """``batch`` with only its first ``n`` instances (all frames kept; None: unchanged)."""
    if n is None or n >= batch.num_instances:
        return batch
    return dataclasses.replace(batch, inst_frame=batch.inst_frame[:n], inst_class=batch.inst_class[:n],
                               inst_obj_id=batch.inst_obj_id[:n], inst_mask=batch.inst_mask[:n],
                               inst_R=batch.inst_R[:n], inst_t=batch.inst_t[:n])


class TrainStep:
    """The joint step of a run: ``step(batch, step_index)`` → the step's losses (means over chunks, plus
    ``grad_norm``), the optimiser and the weights' average updated.

    It reads the schedule (the rate, ``w``, whether the refiner trains) and the warm-up (GT or predicted
    masks) as they stand; the trainer owns and changes them. ``model`` is the network as the forward runs
    it (the DDP wrapper under DDP; the trainer replaces it when it re-wraps), ``module`` the network itself.

    Args:
        diverged: builds the error to raise when the loss or the gradient is not finite (gets the losses
            and the gradient norm; called on every rank).
    """

    def __init__(self, cfg: ExperimentConfig, module: nn.Module, optimizer: torch.optim.Optimizer,
                 ema: WeightAverage | None, table: ObjectTable, schedule: Schedule, warmup: MaskWarmup,
                 ctx: DistContext, meter: StepMeter,
                 diverged: Callable[[dict[str, torch.Tensor], float], Exception]) -> None:
        self.cfg, self.t = cfg, cfg.train
        self.module = self.model = module
        self.optimizer, self.ema, self.table = optimizer, ema, table
        self.schedule, self.warmup = schedule, warmup
        self.ctx, self.device = ctx, ctx.device
        self.meter, self.diverged = meter, diverged
        self.step = 0  # the step being taken (seeds its draws and its learning rate)

    @property
    def estimator_frozen(self) -> bool:
        return self.schedule.refining and self.t.freeze_estimator_when_refining

    def autocast(self) -> torch.autocast:
        """bfloat16 autocast where ``train.amp`` asks for it and the device is CUDA; a no-op otherwise."""
        amp = self.t.amp and self.device.type == "cuda"
        return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16, enabled=amp)

    def generator(self, stream: int) -> torch.Generator:
        return torch.Generator(device=self.device).manual_seed(step_seed(self.t.seed, self.step, stream))

    def noise(self, n: int, gen: torch.Generator) -> torch.Tensor | None:
        """Translation noise ``(n, 3)`` m, uniform in ±``train.translation_noise`` per axis (None: off)."""
        a = self.t.translation_noise
        if a <= 0 or n == 0:
            return None
        return (torch.rand(n, 3, generator=gen, device=self.device) * 2 - 1) * a

    def forward(self, model: nn.Module, batch: FrameBatch, gen: torch.Generator, noise: torch.Tensor | None,
                seg_rgb: torch.Tensor | None = None):
        inst_mask = None
        if self.warmup.use_gt_masks:
            inst_mask = perturb_masks(batch.inst_mask, self.t.gt_mask_perturb_px, gen)
        kwargs = {"inst_mask": inst_mask,
                  "refine_iters": self.cfg.model.refine_iters_train if self.schedule.refining else 0,
                  "generator": gen}
        if noise is not None:
            kwargs["cloud_shift"] = noise
        if seg_rgb is not None:
            kwargs["seg_rgb"] = seg_rgb
        with self.autocast():
            return model(batch.rgb, batch.depth, batch.K, batch.inst_frame, batch.inst_class, **kwargs)

    def segmentation_loss(self, seg_logits: torch.Tensor, label: torch.Tensor) -> torch.Tensor:
        """The training's segmentation loss (cross-entropy with the background weight and the instance-size
        weights, + Dice if set)."""
        t = self.t
        return segmentation_loss(seg_logits.float(), label, t.seg_loss_full_resolution, t.seg_background_weight,
                                 t.seg_dice_weight, t.seg_instance_size_power)

    def losses(self, out, batch: FrameBatch, gen: torch.Generator | None, noise: torch.Tensor | None,
               seg_label: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        t = self.t
        cls = batch.inst_class
        target_t = batch.inst_t if noise is None else batch.inst_t + noise
        x = self.table.sample_points(cls, t.num_model_points, gen if t.resample_model_points else None)
        mode, syms = self.table.mode[cls], self.table.symmetries[cls]
        seg = self.segmentation_loss(out.seg_logits, batch.label if seg_label is None else seg_label)
        valid = out.valid
        if t.pose_min_mask_iou > 0 and not self.warmup.use_gt_masks:
            iou = instance_mask_iou(out.masks, out.mask_stride, batch.inst_mask.bool())
            valid = valid & (iou >= t.pose_min_mask_iou)
        pl = pose_loss(out.quat.float(), out.trans.float(), out.conf.float(), valid, batch.inst_R, target_t, x,
                       mode, syms, self.schedule.w, t.nn_chunk_elements)
        total = t.seg_loss_weight * seg + t.pose_loss_weight * pl.loss
        # the same keys on every rank and step (they are all-reduced); distances over found instances
        found = bool(valid.any())
        res = {"seg_loss": seg.detach(), "pose_loss": pl.loss.detach(),
               "distance": torch.nanmean(pl.distance) if found else seg.new_zeros(())}
        if t.pose_min_mask_iou > 0:  # counts (their ratio, averaged over chunks and ranks, is the share kept)
            res["pose_instances"] = seg.new_tensor(float(len(valid)))
            res["pose_instances_kept"] = valid.float().sum()
        if self.schedule.refining:
            refined = [(R.float(), tt.float()) for R, tt in out.refined]
            rl, rd = refiner_loss(refined, valid, batch.inst_R, target_t, x, mode, syms, t.nn_chunk_elements)
            total = total + t.refine_loss_weight * rl
            res["refine_loss"] = rl.detach()
            res["refine_distance"] = torch.nanmean(rd) if found else seg.new_zeros(())
        res["loss"] = total
        return res

    def __call__(self, batch: FrameBatch, step: int) -> dict[str, torch.Tensor]:
        t, meter = self.t, self.meter
        self.step = step
        meter.begin_step()
        k = max(1, min(t.grad_accumulation, batch.batch_size))
        chunks = split_frames(batch, k)
        full_chunks = chunks
        if t.pose_max_instances is not None:
            per_chunk = math.ceil(t.pose_max_instances / len(chunks))
            chunks = [keep_first_instances(ch, per_chunk) for ch in chunks]
        plans: list[list] = []  # per chunk: generator, noise, segmentation images and labels
        with meter.timed("crops"):
            for c, chunk in enumerate(chunks):
                gen = self.generator(self.ctx.rank * k + c)
                noise = self.noise(chunk.num_instances, gen)
                seg_rgb = seg_label = None
                # the crops come from every frame of the chunk (before the pose budget); a frozen
                # segmentation is not trained, its loss is the frames' (one forward for loss and masks)
                if t.seg_crop_size and not self.estimator_frozen:
                    full = full_chunks[c]
                    seg_rgb, seg_label = segmentation_crops(full.rgb, full.label, full.inst_frame, full.inst_mask,
                                                            t.seg_crop_size, t.seg_crops_per_frame,
                                                            t.seg_crop_object_prob, gen)
                plans.append([gen, noise, seg_rgb, seg_label])
        if t.seg_updates_per_step > 1 and not self.estimator_frozen:
            with meter.timed("seg_updates"):
                self._segmentation_updates(plans, full_chunks)
        self.optimizer.zero_grad(set_to_none=True)
        total: dict[str, torch.Tensor] = {}
        for c, (chunk, (gen, noise, seg_rgb, seg_label)) in enumerate(zip(chunks, plans)):
            sync = c == len(chunks) - 1 or not self.ctx.distributed
            with contextlib.nullcontext() if sync else self.model.no_sync():
                with meter.timed("forward"):
                    out = self.forward(self.model, chunk, gen, noise, seg_rgb)
                    losses = self.losses(out, chunk, gen, noise, seg_label)
                with meter.timed("backward"):
                    (losses["loss"] / len(chunks)).backward()
            for name, v in losses.items():
                total[name] = total.get(name, 0.0) + v.detach() / len(chunks)
        with meter.timed("optimizer"):
            grad_norm = self._optimizer_step([p for p in self.module.parameters() if p.grad is not None],
                                             float(total["loss"]), total)
        if self.ema is not None:
            with meter.timed("ema"):
                self.ema.update(self.module)
        total["grad_norm"] = torch.tensor(grad_norm)
        return total

    def _optimizer_step(self, params: list[nn.Parameter], loss: float, losses: dict[str, torch.Tensor]) -> float:
        """Clip ``params``' gradients (``train.grad_clip_norm``), stop the run on every rank if ``loss`` or
        the gradient is not finite (``losses`` go in the message), else apply the lr and take the optimiser
        step. Returns the gradient norm before clipping."""
        t = self.t
        max_norm = t.grad_clip_norm if t.grad_clip_norm is not None else math.inf
        grad_norm = float(torch.nn.utils.clip_grad_norm_(params, max_norm)) if params else 0.0
        if not all_true(math.isfinite(loss) and math.isfinite(grad_norm), self.ctx):
            raise self.diverged(losses, grad_norm)
        self.schedule.apply_lr(self.optimizer.param_groups, self.step)
        self.optimizer.step()
        return grad_norm

    def _segmentation_updates(self, plans: list[list], full_chunks: list[FrameBatch]) -> None:
        """The first k − 1 of the segmentation's ``seg_updates_per_step`` = k optimiser steps of this
        training step, the segmentation alone: each chunk's segmentation images (its crops, or its frames)
        are split into k parts, step i trains on part i of every chunk, and the last part is left in
        ``plans`` for the joint step. Only the segmentation has gradients, so Adam moves only its weights
        (under DDP they are averaged over ranks by hand: the segmentation runs outside the DDP wrapper)."""
        t = self.t
        images = [(p[2], p[3]) if p[2] is not None else (f.rgb, f.label) for p, f in zip(plans, full_chunks)]
        n = all_min(min([t.seg_updates_per_step] + [len(rgb) for rgb, _ in images]), self.ctx)
        if n < 2:
            return
        parts = [list(zip(torch.tensor_split(rgb, n), torch.tensor_split(label, n))) for rgb, label in images]
        for plan, chunk_parts in zip(plans, parts):
            plan[2], plan[3] = chunk_parts[-1]
        seg_params = [p for p in self.module.segmentation.parameters() if p.requires_grad]
        for i in range(n - 1):
            self.optimizer.zero_grad(set_to_none=True)
            loss = 0.0
            for chunk_parts in parts:
                rgb, label = chunk_parts[i]
                with self.autocast():
                    logits = self.module.segment(rgb)
                chunk_loss = t.seg_loss_weight * self.segmentation_loss(logits, label) / len(parts)
                chunk_loss.backward()
                loss += float(chunk_loss.detach())
            grads = [p for p in seg_params if p.grad is not None]
            if self.ctx.distributed:
                for p in grads:
                    all_reduce_sum(p.grad, self.ctx).div_(self.ctx.world_size)
            self._optimizer_step(grads, loss, {"seg_loss": torch.tensor(loss)})
