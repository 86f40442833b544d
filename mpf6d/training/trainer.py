"""The joint training loop of MPF6D (one process or DDP under ``torchrun``).

One step (:mod:`.step`): a batch of frames → the network (GT masks during the warm-up, predicted masks
after) → segmentation cross-entropy + per-point pose loss with confidence (+ refiner loss once the refiner
has started) → Adam. Each epoch ends with a validation (:mod:`.validation`: mean ADD(-S), ADD(-S) < 0.1 d
per object, segmentation mIoU and loss), which drives the warm-up and DenseFusion's margins (the schedule's
events, :mod:`.schedule`), and with the `last` (and possibly `best`) checkpoint.

The parts, each in its own file: run planning and resume checks (:mod:`.plan`), the schedule and the time
budget (:mod:`.schedule`), the step (:mod:`.step`), validation (:mod:`.validation`), the random streams of a
resume (:mod:`.train_state`), step metering and the logged scalars (:mod:`.metering`), the loaders
(:mod:`.loaders`). :class:`Trainer` owns the run's state and the loop's order.

Reproducibility: the batch order is a function of (seed, epoch) (:mod:`.sampler`), all sampling of a
step (cloud points, model points, translation noise) uses a generator seeded from (seed, step, chunk)
where chunk = rank × grad_accumulation + c,
the dataset's augmentation is told the epoch, and the global RNG states are saved in `last`; so a
resumed run continues with the same losses as an uninterrupted one.

Entry points: :func:`~mpf6d.training.plan.plan_run` (every check, before any work), :func:`train` (plan + run).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn
from torch.utils.data import DataLoader

from mpf6d.checkpoint import Checkpoint, ObjectInfo, save_checkpoint
from mpf6d.config import ExperimentConfig, config_to_dict, save_config
from mpf6d.data.augment import ObjectColour, PhotometricAugment, SensorNoise
from mpf6d.errors import ConfigError, Mpf6dError
from mpf6d.render.backgrounds import background_files
from mpf6d.training.config import check_train_config
from mpf6d.training.distributed import (DistContext, barrier, gather_to_main, setup_distributed,
                                        teardown_distributed)
from mpf6d.training.loaders import run_loader, worker_modules
from mpf6d.training.metering import STEP_PHASES, StepMeter
from mpf6d.training.plan import BEST, LAST, RunPlan, describe_dataset, plan_run, record_schedule
from mpf6d.training.run_log import RunLogger
from mpf6d.training.sampler import ShardedBatchSampler
from mpf6d.training.schedule import Schedule, ScheduleEvent, TrainClock
from mpf6d.training.step import TrainStep, keep_first_instances, split_frames
from mpf6d.training.train_state import rank_stream_seed, restore_rng, rng_record, rng_state
from mpf6d.training.validation import (MASK_GAP, VAL_MODEL_POINTS, Validator, class_names, mask_gap_counts,
                                       object_table)
from mpf6d.training.warm_start import load_init_weights
from mpf6d.training.warmup import MaskWarmup
from mpf6d.training.weight_average import WeightAverage

# the names this module has always offered, now defined by its parts
__all__ = ["BEST", "CHANNELS_LAST_CRASH", "LAST", "MASK_GAP", "STEP_PHASES", "VAL_MODEL_POINTS", "RunPlan",
           "TrainResult", "Trainer", "TrainingDivergedError", "channels_last_training_crashes",
           "keep_first_instances", "mask_gap_counts", "plan_run", "split_frames", "train"]


class TrainingDivergedError(Mpf6dError):
    """The loss or the gradients became NaN/inf; the last good checkpoint is left as it was."""


@dataclass
class TrainResult:
    """What a finished (or max_steps-stopped) run produced.

    Attributes:
        metrics: the last validation figures (``val/...``); history: one dict per validation.
        perf: ``samples_per_s`` (global, frames), ``instances_per_s``, ``data_wait_frac`` (share of step
            time waiting for data), ``step_time_s``, and where a step's time goes, seconds per step:
            ``phase_<name>_s`` for each of :data:`STEP_PHASES`; measured over the run's steps after the
            first few (:class:`~mpf6d.training.metering.StepMeter`).
    """

    run_dir: Path
    last: Path | None
    best: Path | None
    epochs_done: int
    step: int
    metrics: dict[str, float] = field(default_factory=dict)
    history: list[dict[str, float]] = field(default_factory=list)
    perf: dict[str, float] = field(default_factory=dict)


def _freeze_batchnorm(model: nn.Module) -> None:
    for m in model.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            m.eval()


#: Why ``train.channels_last`` is refused where :func:`channels_last_training_crashes` says so.
CHANNELS_LAST_CRASH = ("PyTorch 2.14's oneDNN convolution backward corrupts the heap with channels-last weights "
                       "on AVX-512 CPUs: the run dies with a segmentation fault in its first step")


def channels_last_training_crashes(device: torch.device) -> bool:
    """Whether channels-last training is known to crash on ``device``: a CPU whose ATen kernels use
    AVX-512 (``torch.backends.cpu.get_cpu_capability()``) under PyTorch 2.14, where
    ``mkldnn_convolution_backward_weights`` frees a corrupted buffer in the first step of `small`
    (seen 2026-12-21 on an AMD EPYC with AVX-512; the same run with AVX2 kernels, or contiguous
    weights, trains). Inference in channels-last (no backward) is not affected."""
    if device.type != "cpu" or not torch.__version__.startswith("2.14."):
        return False
    return torch.backends.cpu.get_cpu_capability().startswith("AVX512")


class Trainer:
    """Runs a :class:`RunPlan` in this process (one rank of a DDP group, or alone).

    It owns the run's state — the network and its weights' average, the optimiser, the warm-up, the
    :class:`~mpf6d.training.schedule.Schedule`, the position (epoch, batch within it, step) and `best` —
    and the loop's order (:meth:`run`); the step, validation, metering and loaders are parts it calls.
    """

    def __init__(self, plan: RunPlan, ctx: DistContext) -> None:
        from mpf6d.data.training_dataset import TrainingDataset
        from mpf6d.models import build_model

        self.plan, self.ctx = plan, ctx
        self.cfg = plan.config
        self.tcfg = t = self.cfg.train
        check_train_config(t)
        self.obj_ids = list(self.cfg.objects)
        self.device = ctx.device
        # (plan_run has checked the objects of every frame used)
        try:
            noise = SensorNoise(t.augment_rgb_noise, t.augment_blur_prob, t.augment_depth_noise, t.augment_depth_dropout)
            photometric, colour = PhotometricAugment(t.augment_photometric), ObjectColour(t.augment_object_colour)
        except ValueError as e:
            raise ConfigError(f"train.augment_*: {e}") from None
        self.train_set = TrainingDataset(plan.train_ds, self.obj_ids, augment=t.augment, seed=t.seed, validate=False,
                                         cache_frames=t.cache_frames, sensor_noise=noise, photometric=photometric,
                                         object_colour=colour, background_replace=t.augment_background_replace,
                                         background_images=background_files(t.augment_backgrounds))
        self.val_set = TrainingDataset(plan.val_ds, self.obj_ids, augment=False, seed=t.seed, validate=False,
                                       cache_frames=t.cache_frames)
        models = plan.train_ds.models
        self.table = object_table(self.cfg, models, self.obj_ids, self.device)
        self.object_infos = [ObjectInfo.from_model(models[o]) for o in self.obj_ids]
        self.class_names = class_names(models, self.obj_ids)

        torch.manual_seed(t.seed)  # same initial weights on every rank (DDP also broadcasts them)
        self.module: nn.Module = build_model(self.cfg.model, num_classes=len(self.obj_ids)).to(self.device)
        self.init_report = (load_init_weights(self.module, plan.init, self.obj_ids,
                                              {i.obj_id: i.name for i in self.object_infos})
                            if plan.init is not None and plan.resume is None else None)
        if t.sync_batchnorm and ctx.distributed and self.device.type == "cuda":
            self.module = nn.SyncBatchNorm.convert_sync_batchnorm(self.module)
        # before the optimiser and the average take their references
        self.channels_last_refused = t.channels_last and channels_last_training_crashes(self.device)
        if t.channels_last and not self.channels_last_refused:
            self.module.to(memory_format=torch.channels_last)
        self.clock = TrainClock(t.max_minutes, ctx)
        self.schedule = Schedule(t, self.clock)
        self.optimizer = self._make_optimizer()
        # the weights' moving average: what validation, `best` and the checkpoints' weights are
        self.ema = WeightAverage(self.module, t.ema_decay) if t.ema_decay is not None else None
        self.warmup = MaskWarmup.from_config(t)
        self.epoch, self.batch_in_epoch, self.step = 0, 0, 0
        self.best_score = (math.inf, math.inf)  # `best`'s (criterion, tie-break) in the current mask mode
        self.best_any = math.inf  # over the run (DenseFusion's margins)
        self.history: list[dict[str, float]] = []
        self.metrics: dict[str, float] = {}
        self.best_path: Path | None = None
        self.last_path: Path | None = None
        self._saved_step: int | None = None
        torch.manual_seed(rank_stream_seed(t.seed, 0, ctx.rank))  # per-rank global stream for anything stochastic
        if plan.resume is not None:
            self._restore(plan.resume)
        self.logger = RunLogger(plan.run_dir if ctx.is_main else None,
                                resume_step=self.step if plan.resume is not None else None)
        self._log_start_notes()
        self.meter = StepMeter(ctx, self.device, first_step=self.step)
        self.step_fn = TrainStep(self.cfg, self.module, self.optimizer, self.ema, self.table, self.schedule,
                                 self.warmup, ctx, self.meter, self._diverged)
        self.step_fn.model = self._wrap()
        self.validator = Validator(self.cfg, self.val_set, plan.val_indices, self.table, self.object_infos,
                                   self.class_names, ctx, self.device)
        self._train_loader: DataLoader | None = None
        self._train_sampler: ShardedBatchSampler | None = None

    def _log_start_notes(self) -> None:
        plan, ctx = self.plan, self.ctx
        if self.init_report is not None:
            self.logger.info(self.init_report.message())
        was = int((plan.resume.train_state or {}).get("world_size", 1)) if plan.resume is not None else None
        if was is not None and was != ctx.world_size:
            self.logger.info(f"note: resuming on {ctx.world_size} process(es) a run trained on {was}: the global "
                             "batch, the frames' order within the epoch and the random streams change from here "
                             "(a continuation, not the same run as on one world size throughout)")
        elif was is not None and was > 1 and "rng_ranks" not in plan.resume.train_state:
            self.logger.info("note: this checkpoint holds rank 0's random streams only (written before every "
                             "rank's were kept): the other ranks draw fresh ones from here (dropout differs from "
                             "the uninterrupted run)")
        if self.channels_last_refused:
            self.logger.info(f"note: train.channels_last is ignored on this CPU ({CHANNELS_LAST_CRASH}): the weights "
                             "stay contiguous (the same training within rounding)")

    # -- set-up
    def _make_optimizer(self) -> torch.optim.Optimizer:
        params: list = [p for p in self.module.parameters() if p.requires_grad]
        if self.schedule.pose_group:  # segmentation at lr, the rest (pose branch, refiner) scaled
            seg = {id(p) for p in self.module.segmentation.parameters()}
            params = [{"params": [p for p in params if id(p) in seg], "lr_scale": 1.0},
                      {"params": [p for p in params if id(p) not in seg], "lr_scale": self.tcfg.pose_lr_scale}]
        if self.tcfg.optimizer == "sgd":
            return torch.optim.SGD(params, lr=self.tcfg.lr, weight_decay=self.tcfg.weight_decay)
        return torch.optim.Adam(params, lr=self.tcfg.lr, weight_decay=self.tcfg.weight_decay)

    def _wrap(self) -> nn.Module:
        if not self.ctx.distributed:
            return self.module
        from torch.nn.parallel import DistributedDataParallel as DDP

        ids = [self.device.index] if self.device.type == "cuda" else None
        # the refiner (before it starts) and the seg-mask path (during warm-up) leave parameters unused
        return DDP(self.module, device_ids=ids, find_unused_parameters=True)

    def _restore(self, ckpt: Checkpoint) -> None:
        s = ckpt.train_state
        # with the weights' average on, the checkpoint's weights are the average, the trained ones in its state
        self.module.load_state_dict(s.get("train_model", ckpt.model_state))
        if self.ema is not None and "ema" in s:
            self.ema.load_state_dict(s["ema"], ckpt.model_state)
        self.schedule.load_state_dict(s)
        if self.schedule.refining and self.tcfg.freeze_estimator_when_refining:
            self._freeze_estimator()
        self.optimizer.load_state_dict(s["optimizer"])
        self.warmup.load_state_dict(s["warmup"])
        self.epoch, self.batch_in_epoch, self.step = int(s["epoch"]), int(s["batch_in_epoch"]), int(s["step"])
        # runs written before train.best_metric kept the distance, the only criterion then
        self.best_score = (tuple(float(v) for v in s["best_score"]) if "best_score" in s
                           else (float(s["best_distance"]),) * 2)
        self.best_any = float(s["best_any"])
        self.history = list(s.get("history", []))
        self.clock.elapsed_before = float(s.get("elapsed_s", 0.0))
        self.schedule.apply_lr(self.optimizer.param_groups, self.step)
        self._saved_step = self.step
        self.metrics = dict(ckpt.metrics)
        if (self.plan.run_dir / BEST).is_file():
            self.best_path = self.plan.run_dir / BEST
        restore_rng(s, self.ctx, self.tcfg.seed)

    def load_weights(self, state: dict[str, torch.Tensor]) -> None:
        """Load a checkpoint's weights (``Checkpoint.model_state``) into the network, and into the weights'
        average too, so that :meth:`validate` scores exactly these weights."""
        self.module.load_state_dict(state)
        if self.ema is not None:
            self.ema.module.load_state_dict(state)

    @property
    def eval_module(self) -> nn.Module:
        """The network validation scores and checkpoints keep: the weights' average with
        ``train.ema_decay``, else the trained network."""
        return self.ema.module if self.ema is not None else self.module

    @property
    def refining(self) -> bool:
        """Whether the refiner trains (the schedule's state)."""
        return self.schedule.refining

    def elapsed_s(self) -> float:
        """Seconds of training so far over every part of this run, validations left out."""
        return self.clock.elapsed_s()

    def _set_train_modes(self) -> None:
        """Train mode, except BatchNorm under ``train.freeze_batchnorm``, and every layer but the refiner's
        once the refiner trains on a frozen estimator (DenseFusion's ``estimator.eval()``: the poses it
        learns to correct are then those inference gives, and BatchNorm statistics stay as trained)."""
        self.module.train()
        if self.tcfg.freeze_batchnorm:
            _freeze_batchnorm(self.module)
        if self.step_fn.estimator_frozen:
            self.module.eval()
            self.module.refiner.train()

    def _freeze_estimator(self) -> None:
        refiner = getattr(self.module, "refiner", None)
        if refiner is None:
            raise ConfigError("train.freeze_estimator_when_refining=true but the network has no 'refiner'")
        keep = {id(p) for p in refiner.parameters()}
        for p in self.module.parameters():
            p.requires_grad_(id(p) in keep)

    # -- the schedule's decisions, applied
    def _apply(self, events: list[ScheduleEvent]) -> None:
        for event in events:
            if event.kind == "decay":
                self.schedule.decay()
                self.schedule.apply_lr(self.optimizer.param_groups, self.step)
                self.logger.info(f"schedule: {event.why} -> lr {self.schedule.lr:.3g}, w {self.schedule.w:.3g}")
            else:
                self._start_refiner(event.why)

    def _start_refiner(self, why: str) -> None:
        self.schedule.refining = True
        if self.tcfg.freeze_estimator_when_refining:
            self._freeze_estimator()
            self.step_fn.model = self._wrap()
            self._set_train_modes()
        self.logger.info(f"schedule: {why} -> refiner starts (model.refine_iters_train = "
                         f"{self.cfg.model.refine_iters_train} iterations)")

    def _epoch_events(self) -> None:
        line = self.warmup.fixed_switch(self.epoch) if self.tcfg.warmup else None
        if line:
            self.logger.info(line)
            self.best_score = (math.inf, math.inf)
        self._apply(self.schedule.epoch_events(self.epoch))

    def steps_per_epoch(self) -> int:
        return ShardedBatchSampler.batches_per_epoch(len(self.plan.train_indices), self.tcfg.batch_size,
                                                     self.ctx.world_size)

    # -- validation
    def validate(self, refine_iters: int | None = None) -> dict[str, float]:
        """The validation metrics (:class:`~mpf6d.training.validation.Validator`) of :attr:`eval_module`,
        with ``refine_iters`` refiner iterations (default: ``model.refine_iters_train`` once the refiner
        trains, else none), the masks of the warm-up's state picking ``val/acc``."""
        iters = (self.cfg.model.refine_iters_train if self.refining else 0) if refine_iters is None else refine_iters
        m = self.validator(self.eval_module, iters, self.warmup.use_gt_masks)
        self._set_train_modes()
        return m

    def _end_of_epoch_validation(self, epoch_end: bool = True) -> None:
        """Validate, log, keep `best`; at an epoch's end also the warm-up decision and the margins."""
        t0 = time.perf_counter()
        m = self.validate()
        self.clock.val_time += time.perf_counter() - t0
        m["val/elapsed_s"] = self.elapsed_s()
        was_gt = self.warmup.use_gt_masks
        self.metrics = m
        d = m["val/add_mean"]
        # lower is better; accuracy ties (common on small validation sets) go to the lower distance, distance
        # ties (inf: every instance lost) to the higher accuracy, so that after the switch to predicted masks
        # `best` is a predicted-mask checkpoint even when all of them lose an instance
        score = (d, 1.0 - m["val/acc"]) if self.tcfg.best_metric == "distance" else (1.0 - m["val/acc"], d)
        improved = score < self.best_score
        if improved:
            self.best_score = score
            self.best_path = self._save(BEST, with_state=False) or self.plan.run_dir / BEST
        self.logger.scalars(m, self.step, self.epoch)
        self.logger.info(self._validation_line(m, d, was_gt, improved, epoch_end))
        self.history.append({"epoch": float(self.epoch), "step": float(self.step), **m})
        if not epoch_end:
            return
        # the margins see epoch-end validations only (DenseFusion's): a run cut into parts, or validated
        # more often, decays and starts its refiner when the uninterrupted run does
        self.best_any = min(self.best_any, d)
        if self.tcfg.warmup:
            line = self.warmup.update(self.epoch, m["val/seg_loss"], m["val/miou"])
            self.logger.info(line)
            if was_gt and not self.warmup.use_gt_masks:
                self.best_score = (math.inf, math.inf)  # `best` now compares predicted-mask results only
        self.logger.scalars({"train/gt_masks": float(self.warmup.use_gt_masks)}, self.step, self.epoch)
        self._apply(self.schedule.margin_events(self.best_any))

    def _validation_line(self, m: dict[str, float], d: float, was_gt: bool, improved: bool, epoch_end: bool) -> str:
        per_obj = " ".join(f"{k.split('/')[-1]}={v * 100:.1f}%" for k, v in m.items() if k.startswith("val/acc/"))
        where = f"epoch {self.epoch}" if epoch_end else f"step {self.step} (epoch {self.epoch + 1})"
        return (
            f"{where}: val mean ADD(-S) {d * 1000:.2f} mm, acc<{self.tcfg.accuracy_threshold}d "
            f"{m['val/acc'] * 100:.1f}% ({per_obj}), lost {int(m['val/lost'])}, mIoU {m['val/miou']:.3f}, "
            f"seg loss {m['val/seg_loss']:.4f}, {'GT' if was_gt else 'predicted'} masks"
            + (", refined" if self.refining else "") + (" [best]" if improved else "")
            + f"; GT masks {m['val/acc_gt'] * 100:.1f}%, predicted masks {m['val/acc_pred'] * 100:.1f}%, "
              f"found {m['val/found'] * 100:.1f}%"
            + (f"; unrefined: GT masks {m['val/acc_gt_unrefined'] * 100:.1f}%, predicted masks "
               f"{m['val/acc_pred_unrefined'] * 100:.1f}%" if "val/acc_pred_unrefined" in m else "")
            + (f"; after ICP: GT masks {m['val/acc_gt_icp'] * 100:.1f}%, predicted masks "
               f"{m['val/acc_pred_icp'] * 100:.1f}%" if "val/acc_pred_icp" in m else ""))

    # -- checkpoints
    def _train_state(self, rng_ranks: list[dict] | None = None) -> dict:
        """What a resume needs; ``rng_ranks``: every rank's random streams (:func:`gather_to_main`), under DDP."""
        return {"optimizer": self.optimizer.state_dict(), "epoch": self.epoch, "batch_in_epoch": self.batch_in_epoch,
                "step": self.step, **self.schedule.state_dict(), "warmup": self.warmup.state_dict(),
                "best_score": list(self.best_score), "best_any": self.best_any,
                "history": self.history, **rng_record(rng_ranks), "world_size": self.ctx.world_size,
                "elapsed_s": self.elapsed_s(), "data": self.plan.sources,
                **({"ema": self.ema.state_dict(), "train_model": self.module.state_dict()} if self.ema is not None
                   else {})}

    def _save(self, name: str, with_state: bool) -> Path | None:
        if name == LAST:
            self._saved_step = self.step
        # every rank's streams, so that each resumes its own (a collective: before rank 0 alone goes on)
        rng_ranks = gather_to_main(rng_state(), self.ctx) if with_state and self.ctx.distributed else None
        if not self.ctx.is_main:
            return None
        return save_checkpoint(self.plan.run_dir / name, model_state=self.eval_module.state_dict(),
                               config=config_to_dict(self.cfg), obj_ids=self.obj_ids, objects=self.object_infos,
                               epoch=self.epoch, step=self.step, metrics=self.metrics,
                               train_state=self._train_state(rng_ranks) if with_state else None)

    def _diverged(self, losses: dict[str, torch.Tensor], grad_norm: float) -> TrainingDivergedError:
        self.logger.close()
        parts = ", ".join(f"{k} {float(v):.4g}" for k, v in losses.items())
        last = self.plan.run_dir / LAST
        where = (f"the last good checkpoint {last} (step {self._saved_step}) is intact"
                 if self._saved_step is not None else "no checkpoint had been written yet")
        return TrainingDivergedError(
            f"training diverged at step {self.step + 1} (epoch {self.epoch + 1}): non-finite loss or gradient "
            f"({parts}, grad norm {grad_norm:.4g}); {where}; lower train.lr or set train.grad_clip_norm")

    # -- the loop
    def run(self) -> TrainResult:
        t = self.tcfg
        if self.ctx.is_main and self.plan.resume is None:
            self.plan.run_dir.mkdir(parents=True, exist_ok=True)
            save_config(self.cfg, self.plan.run_dir / "config.yaml")
        elif self.ctx.is_main and self.plan.schedule_changes:
            record_schedule(self.plan.run_dir / "config.yaml", self.cfg, self.plan.schedule_changes)
        spe = self.steps_per_epoch()
        total_steps = spe * t.epochs if t.max_steps is None else min(t.max_steps, spe * t.epochs)
        self.schedule.total_steps = total_steps
        self.clock.start()
        self.logger.info(self._start_line(spe))
        for note in self.plan.notes:
            self.logger.info(f"note: {note}")
        self._set_train_modes()
        stopped = False
        try:
            while self.epoch < t.epochs and not stopped:
                stopped = self._run_epoch(spe, total_steps)
                if stopped:
                    break
                self.epoch += 1
                self.batch_in_epoch = 0
                if self.epoch % t.val_every == 0 or self.epoch == t.epochs:
                    self._end_of_epoch_validation()
                self.last_path = self._save(LAST, with_state=True)
                if (t.max_steps is not None and self.step >= t.max_steps) or self.clock.out_of_time():
                    break
        finally:
            self.logger.close()
            self._train_loader = None  # stops the persistent workers
            self.validator.close()
        return TrainResult(self.plan.run_dir, self.plan.run_dir / LAST, self.best_path, self.epoch, self.step,
                           dict(self.metrics), list(self.history), self.meter.summary())

    def _start_line(self, spe: int) -> str:
        t, plan = self.tcfg, self.plan
        return (f"{'resuming' if plan.resume is not None else 'training'} '{self.cfg.name}' on "
                f"{describe_dataset(plan.train_ds)}: {len(plan.train_indices)} frames, {len(self.obj_ids)} objects "
                f"{self.obj_ids}, {spe} steps/epoch x {t.epochs} epochs, batch {t.batch_size} x "
                f"{self.ctx.world_size} process(es) on {self.device}; validation: {plan.val_source}, "
                f"{len(plan.val_indices)} frames"
                + (f"; from epoch {self.epoch}, step {self.step}" if plan.resume is not None else ""))

    def _loader(self) -> DataLoader:
        if self._train_loader is None:
            t = self.tcfg
            self._train_sampler = ShardedBatchSampler(self.plan.train_indices, t.batch_size, self.ctx.rank,
                                                      self.ctx.world_size, t.seed)
            self._train_loader = run_loader(self.train_set, self._train_sampler, t, self.device,
                                            worker_modules(self.train_set, self.val_set))
        self._train_sampler.epoch, self._train_sampler.start_batch = self.epoch, self.batch_in_epoch
        return self._train_loader

    def _run_epoch(self, spe: int, total_steps: int) -> bool:
        """Train the rest of the current epoch; True when max_steps (or max_minutes) stopped it early."""
        from tqdm import tqdm

        t, ctx, meter = self.tcfg, self.ctx, self.meter
        self._epoch_events()
        loader = self._loader()
        bar = tqdm(total=spe, initial=self.batch_in_epoch, desc=f"epoch {self.epoch + 1}/{t.epochs}",
                   disable=not (ctx.is_main and t.progress), dynamic_ncols=True, leave=False)
        meter.new_window()
        it = iter(loader)
        try:
            while True:
                if t.max_steps is not None and self.step >= t.max_steps and self.batch_in_epoch < spe:
                    return True  # a run resumed at its budget takes no further step
                t0 = time.perf_counter()
                try:
                    batch = next(it)
                except StopIteration:
                    break
                batch = batch.to(self.device)
                t_data = time.perf_counter() - t0
                self.clock.sync()
                losses = self.step_fn(batch, self.step)
                if self.device.type == "cuda":
                    torch.cuda.synchronize(self.device)
                self.step += 1
                self.schedule.refiner_steps += int(self.refining)
                self.batch_in_epoch += 1
                meter.end_step(self.step, time.perf_counter() - t0, t_data, batch.rgb.shape[0] * ctx.world_size,
                               int(batch.inst_class.shape[0]) * ctx.world_size, losses)
                bar.set_postfix(loss=f"{float(losses['loss']):.4f}", samples_s=f"{meter.samples_per_s():.1f}",
                                eta=meter.eta(total_steps - self.step))
                bar.update(1)
                if self.step % t.log_every == 0:
                    self.logger.scalars(meter.window_scalars(self.optimizer, self.schedule.w), self.step, self.epoch)
                if t.val_every_steps and self.step % t.val_every_steps == 0 and self.batch_in_epoch < spe:
                    self._end_of_epoch_validation(epoch_end=False)
                stop = ((t.max_steps is not None and self.step >= t.max_steps) or self.clock.out_of_time()) \
                    and self.batch_in_epoch < spe
                if stop and (not self.history or self.history[-1]["step"] != self.step):
                    # the weights the budget ends on are validated (the learning curve's last point),
                    # before last.pt is written so that its metrics and `best` state include it
                    self._end_of_epoch_validation(epoch_end=False)
                if stop or (self.step % t.ckpt_every == 0 and self.batch_in_epoch < spe):
                    self.last_path = self._save(LAST, with_state=True)
                if stop:
                    why = (f"max_steps={t.max_steps}" if not self.clock.out_of_time()
                           else f"max_minutes={t.max_minutes}")
                    self.logger.info(f"stopping at {why} (step {self.step}, epoch {self.epoch + 1}, "
                                     f"batch {self.batch_in_epoch}/{spe}); resume with --resume")
                    return True
        finally:
            bar.close()
            del it
        return False


def train(config: ExperimentConfig, data: str | Path | None, out: str | Path, *, split: str | None = None,
          val_data: str | Path | None = None, val_split: str | None = None, resume: bool = False,
          init: str | Path | None = None) -> TrainResult:
    """Train MPF6D jointly (segmentation + pose + refiner) and write the run folder.

    Runs as one process, or as one rank of a DDP group when started by ``torchrun`` (or any launcher that
    sets RANK / WORLD_SIZE / MASTER_ADDR / MASTER_PORT). Every input is checked before any work starts
    (:func:`plan_run`). The run folder gets ``config.yaml`` (resolved), ``last.pt``, ``best.pt``,
    ``metrics.csv``, ``train.log`` and ``tb/`` (TensorBoard).

    Args:
        config: the experiment (e.g. from :func:`mpf6d.config.load_config`).
        data: training dataset path (any format :func:`mpf6d.data.open_dataset` reads); split its split
            (default ``train``). With ``resume``, None takes the run's (recorded in its checkpoint).
        out: the run folder.
        val_data, val_split: validation frames (see :func:`plan_run`: by default ``data``'s ``test``
            split, else a hold-out of the training frames; ``val_split="heldout"`` forces the hold-out;
            with ``resume``, both None take the run's).
        resume: continue the run in ``out`` from its ``last.pt`` exactly where it stopped, on the same
            frames (other frames raise ConfigError).
        init: start a new run from this checkpoint's weights (objects matched by obj_id; new optimiser and
            schedule; see :mod:`mpf6d.training.warm_start`); not with ``resume``.

    Raises:
        ConfigError, DataError: bad input (before any work). TrainingDivergedError: NaN/inf loss.
    """
    ctx = setup_distributed(config.train.device)
    try:
        plan = plan_run(config, data, out, split=split, val_data=val_data, val_split=val_split, resume=resume,
                        init=init)
        barrier(ctx)  # every rank has checked the run folder before rank 0 writes into it
        return Trainer(plan, ctx).run()
    finally:
        teardown_distributed(ctx)
