"""The joint training loop of MPF6D (one process or DDP under ``torchrun``).

One step: a batch of frames → the network (GT masks during the warm-up, predicted masks after) →
segmentation cross-entropy + per-point pose loss with confidence (+ refiner loss once the refiner has
started) → Adam. Translation noise (±``translation_noise`` m per axis) shifts each instance's cloud and
its target by the same vector. Each epoch ends with a validation (mean ADD(-S), ADD(-S) < 0.1 d per
object, segmentation mIoU and loss), which drives the warm-up and DenseFusion's margins (see
:class:`~mpf6d.training.config.TrainConfig`), and with the `last` (and possibly `best`) checkpoint.

Reproducibility: the batch order is a function of (seed, epoch) (:mod:`.sampler`), all sampling of a
step (cloud points, model points, translation noise) uses a generator seeded from (seed, step, chunk)
where chunk = rank × grad_accumulation + c,
the dataset's augmentation is told the epoch, and the global RNG states are saved in `last`; so a
resumed run continues with the same losses as an uninterrupted one.

Entry points: :func:`plan_run` (every check, before any work), :func:`train` (plan + run).
"""
from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import random
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import yaml
from torch import nn
from torch.utils.data import DataLoader

from mpf6d.checkpoint import Checkpoint, ObjectInfo, load_checkpoint, save_checkpoint
from mpf6d.config import (ExperimentConfig, config_differences, config_from_dict, config_mismatch, config_to_dict,
                          save_config, with_defaults)
from mpf6d.data.augment import SensorNoise
from mpf6d.data.batch import FrameBatch
from mpf6d.data.loader import worker_context
from mpf6d.errors import ConfigError, DataError, Mpf6dError
from mpf6d.geometry.icp import class_normal_table, class_point_table
from mpf6d.training.distributed import (
    DistContext,
    all_max,
    all_min,
    all_reduce_sum,
    all_true,
    barrier,
    broadcast_buffers,
    gather_to_main,
    setup_distributed,
    teardown_distributed,
)
from mpf6d.models.mask_postprocess import mask_boxes
from mpf6d.models.mpf6d import MPF6DOutput, depth_refine, icp_observed_points, instance_mask_iou
from mpf6d.training.losses import (
    ObjectTable,
    add_distance,
    iou_from_confusion,
    pose_loss,
    refiner_loss,
    segmentation_confusion,
    segmentation_loss,
)
from mpf6d.training.mask_perturbation import perturb_masks
from mpf6d.training.run_log import RunLogger
from mpf6d.training.seg_crops import segmentation_crops
from mpf6d.training.sampler import EpochIndexed, ShardedBatchSampler, epoch_seed, shard_evenly
from mpf6d.training.warm_start import check_init, load_init_weights
from mpf6d.training.warmup import MaskWarmup
from mpf6d.training.weight_average import WeightAverage

#: config keys that may change when resuming (run length and logistics, not the experiment itself)
RESUME_MUTABLE = ("train.epochs", "train.max_steps", "train.workers", "train.prefetch_factor", "train.log_every",
                  "train.ckpt_every", "train.progress", "train.val_every", "train.device", "train.max_minutes",
                  "train.val_every_steps", "train.cache_frames",
                  # only the validation's depth-refinement figures depend on these
                  "model.icp_iters", "model.icp_max_distance", "model.icp_trim",
                  "model.icp_num_points", "model.icp_starts", "model.icp_verify_distance", "model.icp_start_margin",
                  "model.icp_start_search_iters", "model.icp_metric")
# (not model.seg_test_flip: it changes the validation's masks, seg loss and mIoU, which decide the warm-up
# switch, `best` and the margins)
#: schedule events a resumed run may be given (a decision taken on the run's learning curves, e.g. starting
#: the refiner by epoch when the margin cannot be met from predicted masks); logged when they change
RESUME_SCHEDULE = ("train.decay_epoch", "train.refine_start_epoch")
LR_SCHEDULES = ("constant", "poly", "cosine", "wsd")
BEST_METRICS = ("distance", "accuracy")
LAST, BEST = "last.pt", "best.pt"
DEFAULT_VAL_SPLIT = "test"  # validation split when none is named (if the dataset has it)
HELDOUT = "heldout"  # val_split value: hold out train.val_holdout of the training frames
VAL_MODEL_POINTS = 500  # validation distances use at least this many model points, whatever the loss's M
PERF_WARMUP_STEPS = 2  # steps of a run left out of its throughput figures (allocator and worker start-up)


class TrainingDivergedError(Mpf6dError):
    """The loss or the gradients became NaN/inf; the last good checkpoint is left as it was."""


@dataclass
class RunPlan:
    """A checked training run: nothing in it has started any work yet.

    Attributes:
        config: the resolved config (``objects`` filled from the dataset when it was empty).
        train_ds, val_ds: the PoseDatasets; ``train_indices`` / ``val_indices`` the frames used.
        val_source: how the validation frames were chosen (for the log).
        run_dir: the output folder; resume: the `last` checkpoint to continue, or None.
    """

    config: ExperimentConfig
    train_ds: object
    train_indices: list[int]
    val_ds: object
    val_indices: list[int]
    val_source: str
    run_dir: Path
    resume: Checkpoint | None = None
    init: Path | None = None  # a new run's starting weights (mpf6d.training.warm_start)
    sources: dict = field(default_factory=dict)  # the frames trained and validated on (see data_sources)
    notes: list[str] = field(default_factory=list)  # lines for the run's log (e.g. a moved dataset)
    schedule_changes: list[str] = field(default_factory=list)  # RESUME_SCHEDULE keys a resume set


#: the parts of a training step whose time the trainer measures (``TrainResult.perf``, ``perf/phase_*``;
#: wall time on the CPU, the host's time on CUDA)
STEP_PHASES = (
    "data",          # waiting for the DataLoader's batch (decoding and augmentation run in its workers)
    "crops",         # translation noise and the segmentation's crops
    "seg_updates",   # the segmentation's own updates (train.seg_updates_per_step > 1): forward, backward, Adam
    "forward",       # the joint forward and the losses
    "backward",      # the joint backward
    "optimizer",     # gradient clipping, the finiteness check and the joint Adam step
    "ema",           # the weights' moving average (train.ema_decay)
)


@dataclass
class TrainResult:
    """What a finished (or max_steps-stopped) run produced.

    Attributes:
        metrics: the last validation figures (``val/...``); history: one dict per validation.
        perf: ``samples_per_s`` (global, frames), ``instances_per_s``, ``data_wait_frac`` (share of step
            time waiting for data), ``step_time_s``, and where a step's time goes, seconds per step:
            ``phase_<name>_s`` for each of :data:`STEP_PHASES`; measured over the run's steps after the
            first few.
    """

    run_dir: Path
    last: Path | None
    best: Path | None
    epochs_done: int
    step: int
    metrics: dict[str, float] = field(default_factory=dict)
    history: list[dict[str, float]] = field(default_factory=list)
    perf: dict[str, float] = field(default_factory=dict)


# ------------------------------------------------------------------------------------------------ planning
def _scan_objects(ds, indices: list[int]) -> dict[int, int]:
    """obj_id → number of annotated instances over ``indices`` (annotations only, no images)."""
    counts: dict[int, int] = {}
    for i in indices:
        for inst in ds.annotations(i).instances:
            counts[int(inst.obj_id)] = counts.get(int(inst.obj_id), 0) + 1
    return counts


def _describe(ds) -> str:
    return f"{ds.path} (split '{ds.split}')"


def data_sources(train_ds, train_indices: list[int], val_ds, val_indices: list[int]) -> dict:
    """What a run trains and validates on, as its checkpoints record it (``train_state["data"]``): the
    datasets' paths and splits and the frames used, so that ``--resume`` can take them from the run
    and refuse other frames. Paths are absolute; frames are indices into the splits."""
    data, val = str(Path(train_ds.path).resolve()), str(Path(val_ds.path).resolve())
    return {"data": data, "split": train_ds.split, "num_train_frames": len(train_ds), "train_frames": len(train_indices),
            "val_data": None if val == data else val,  # None: a split of (or held out of) the training dataset
            "val_split": HELDOUT if val_ds is train_ds else val_ds.split, "val_indices": [int(i) for i in val_indices]}


def _resume_sources(record: dict | None, data, split, val_data, val_split):
    """Fill the data arguments a ``--resume`` left out from the run's record (older runs have none), each
    on its own (a recorded ``val_data`` None is the training dataset, wherever ``data`` now is)."""
    if record is None:
        if data is None:
            raise ConfigError("--resume: this run's checkpoint does not record its dataset (an older run); "
                              "pass --data (and --split, --val-data, --val-split as when it started)")
        return data, split, val_data, val_split
    if data is None:
        data = record["data"]
        if not Path(data).exists():
            raise DataError("the run's dataset (recorded in its checkpoint) is not there; pass --data if it moved",
                            data)
    if val_data is None and record["val_data"] is not None:
        val_data = record["val_data"]
        if not Path(val_data).exists():
            raise DataError("the run's validation dataset (recorded in its checkpoint) is not there; pass "
                            "--val-data if it moved", val_data)
    return data, split or record["split"], val_data, val_split or record["val_split"]


def _check_same_sources(record: dict, now: dict, last: Path) -> list[str]:
    """Refuse a resume on other frames than the run's; return notes (a dataset found at another path)."""
    keys = [("split", "training split"), ("num_train_frames", "frames in the training split"),
            ("train_frames", "training frames"), ("val_split", "validation split"),
            ("val_indices", "validation frames")]
    diffs = []
    for k, what in keys:
        a, b = record.get(k), now.get(k)
        if a != b:
            if k == "val_indices":  # lists: say how many, and whether only which ones changed
                a, b = f"{len(a or [])} frames", f"{len(b or [])} frames" + (" (others)" if len(a or []) == len(b or []) else "")
            diffs.append(f"{what} {a} -> {b}")
    if (record.get("val_data") is None) != (now.get("val_data") is None):
        diffs.append(f"validation dataset {record.get('val_data') or 'the training dataset'} -> "
                     f"{now.get('val_data') or 'the training dataset'}")
    if diffs:
        raise ConfigError("--resume on other frames than the run's (run -> now): " + "; ".join(diffs)
                          + "; leave out --data/--split/--val-data/--val-split to take the run's", last)
    return [f"the run's {what} was {record[k]}, now {now[k]} (same splits and frame counts)"
            for k, what in (("data", "dataset"), ("val_data", "validation dataset"))
            if record.get(k) is not None and record.get(k) != now.get(k)]


def plan_run(config: ExperimentConfig, data: str | Path | None, out: str | Path, *, split: str | None = None,
             val_data: str | Path | None = None, val_split: str | None = None, resume: bool = False,
             init: str | Path | None = None) -> RunPlan:
    """Check everything a run needs before any work starts; raise a one-line error otherwise.

    Validation frames: ``val_data``'s ``val_split``; without ``val_data``, ``data``'s ``val_split``; with
    neither named, ``data``'s ``test`` split when it has one, else a hold-out of ``train.val_holdout`` of
    the training frames (also forced by ``val_split="heldout"``).

    Checks: the run folder (a new run must not overwrite one; ``resume`` needs its `last` checkpoint),
    the datasets open, every annotated object is known to the config (``objects`` empty → the training
    dataset's objects), every config object has a model, and a resumed run has the same config and the
    same frames. A resume takes ``data``, ``split``, ``val_data`` and ``val_split`` left as None from the
    run's record (:func:`data_sources`); ``split`` None on a new run is ``train``.
    """
    from mpf6d.data import open_dataset

    init_path = check_init(init, resume)
    run_dir = Path(out)
    last = run_dir / LAST
    if resume and not last.is_file():
        if (run_dir / "config.yaml").is_file():
            raise ConfigError(f"--resume: the run in this folder stopped before its first checkpoint (no {LAST}; "
                              "train.ckpt_every steps or an epoch make one): nothing to resume; delete the folder "
                              "or choose a new --out and train again", run_dir)
        raise ConfigError(f"--resume: no {LAST} in the run folder", run_dir)
    if not resume and (last.is_file() or (run_dir / "config.yaml").is_file()):
        raise ConfigError("the run folder already holds a run; pass --resume to continue it or choose a new --out",
                          run_dir)
    ckpt = load_checkpoint(last) if resume else None
    if ckpt is not None and (ckpt.train_state is None or "optimizer" not in ckpt.train_state):
        raise ConfigError("checkpoint has no training state to resume from (a weights-only copy? start a new "
                          "run from it with --init)", last)
    record = (ckpt.train_state or {}).get("data") if ckpt is not None else None
    if ckpt is not None:
        data, split, val_data, val_split = _resume_sources(record, data, split, val_data, val_split)
    elif data is None:
        raise ConfigError("--data is required (the training dataset: BOP, LineMOD or YCB-Video layout)")
    split = split or "train"

    train_ds = open_dataset(data, split=split)
    if len(train_ds) == 0:
        raise DataError(f"split '{train_ds.split}' has no frames", train_ds.path)
    all_train = list(range(len(train_ds)))
    tcfg = config.train
    if val_data is not None and val_split != HELDOUT:
        val_ds = open_dataset(val_data, split=val_split)
        val_indices, val_source = list(range(len(val_ds))), _describe(val_ds)
        train_indices = all_train
    elif val_split not in (None, HELDOUT) or (val_split is None and DEFAULT_VAL_SPLIT in train_ds.splits()
                                                and train_ds.split != DEFAULT_VAL_SPLIT):
        val_ds = open_dataset(data, split=val_split or DEFAULT_VAL_SPLIT)
        val_indices, val_source = list(range(len(val_ds))), _describe(val_ds)
        train_indices = all_train
    else:
        # hold out evenly spaced frames (at least one; all of them for a 1-frame set)
        n_hold = max(1, int(round(tcfg.val_holdout * len(all_train))))
        hold = sorted(set(np.linspace(0, len(all_train) - 1, n_hold).round().astype(int).tolist()))
        val_ds = train_ds
        val_indices = hold
        train_indices = [i for i in all_train if i not in set(hold)] or all_train
        why = "--val-split heldout" if val_split == HELDOUT else f"no '{DEFAULT_VAL_SPLIT}' split"
        val_source = f"{len(hold)} frames held out of {_describe(train_ds)} ({why})"
    if tcfg.val_max_frames is not None and len(val_indices) > tcfg.val_max_frames:
        pick = np.linspace(0, len(val_indices) - 1, tcfg.val_max_frames).round().astype(int)
        val_indices = [val_indices[i] for i in sorted(set(pick.tolist()))]

    models = train_ds.models
    obj_ids = list(config.objects) or sorted(int(k) for k in models)
    if not obj_ids:
        raise DataError("the dataset has no object models", train_ds.path)
    if len(set(obj_ids)) != len(obj_ids):
        raise ConfigError(f"'objects' lists an obj_id twice: {obj_ids}")
    missing = [o for o in obj_ids if o not in models]
    if missing:
        raise DataError(f"config '{config.name}' lists objects {missing} that have no model in the dataset "
                        f"(models: {sorted(models)})", train_ds.path)
    for ds, idx in ((train_ds, train_indices), (val_ds, val_indices)):
        unknown = sorted(set(_scan_objects(ds, idx)) - set(obj_ids))
        if unknown:
            names = ", ".join(f"{o} ({ds.models[o].name})" if o in ds.models else str(o) for o in unknown)
            raise DataError(f"dataset has object(s) {names} that config '{config.name}' does not know "
                            f"(objects: {obj_ids}); add them to 'objects' or leave 'objects' empty to take "
                            f"the dataset's", ds.path)
    missing_val = [o for o in obj_ids if o not in val_ds.models]
    if missing_val:
        raise DataError(f"validation dataset has no model for objects {missing_val}", val_ds.path)
    resolved = config_from_dict({**config_to_dict(config), "objects": obj_ids}, "resolved config")

    if ckpt is not None:
        before, now = with_defaults(ckpt.config), config_to_dict(resolved)
        diffs = config_mismatch(before, now, ignore=RESUME_MUTABLE + RESUME_SCHEDULE)
        if diffs:
            shown = "; ".join(diffs[:4]) + (f"; and {len(diffs) - 4} more" if len(diffs) > 4 else "")
            raise ConfigError(f"--resume with a different config than the run's (run -> now): {shown}", last)
    sources = data_sources(train_ds, train_indices, val_ds, val_indices)
    notes = _check_same_sources(record, sources, last) if record is not None else []
    changes = []
    if ckpt is not None:
        differences = config_differences(before, now)
        changes = [c for c in differences if c[0] in RESUME_SCHEDULE]
        notes += [_schedule_note(key, a, b, ckpt.train_state or {}, resolved.train.refine) for key, a, b in changes]
        # run length and logistics may change on a resume: say so, also when a plain --resume (the run's
        # config.yaml, the first sitting's values) undoes what the last sitting was given
        notes += [f"resume: {key}: {a!r} (the checkpoint's sitting) -> {b!r} (now)" for key, a, b in differences
                  if key in RESUME_MUTABLE]
    return RunPlan(resolved, train_ds, train_indices, val_ds, val_indices, val_source, run_dir, ckpt, init_path,
                   sources, notes, [key for key, _, _ in changes])


def _schedule_note(key: str, before, now, state: dict, refine: bool) -> str:
    """The log line of a schedule event set on resume; an event that has happened is not undone."""
    line = f"schedule changed on resume: {key}: {before!r} -> {now!r}"
    if key == "train.refine_start_epoch" and (state.get("refining") or not refine):
        line += " (no effect: " + ("the refiner already trains)" if refine else "train.refine is false)")
    if key == "train.decay_epoch" and state.get("decayed"):
        line += " (no effect: the lr has already decayed)"
    return line


# ------------------------------------------------------------------------------------------------ helpers
def _record_schedule(path: Path, cfg: ExperimentConfig, keys: list[str]) -> None:
    """Write the schedule keys a resume set into the run's config.yaml, leaving its other values (run
    length and logistics stay the first sitting's, so a later plain ``--resume`` behaves as before)."""
    doc = yaml.safe_load(path.read_text()) if path.is_file() else config_to_dict(cfg)
    now = config_to_dict(cfg)
    for key in keys:
        section, name = key.split(".")
        doc.setdefault(section, {})[name] = now[section][name]
    tmp = path.with_suffix(".yaml.tmp")
    tmp.write_text(yaml.safe_dump(doc, sort_keys=False))
    os.replace(tmp, path)


def _step_seed(seed: int, step: int, stream: int) -> int:
    return (int(seed) * 2_654_435_761 + int(step) * 40_503 + int(stream) * 9_973 + 1) % (2**63 - 1)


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


def _rng_state() -> dict:
    np_state = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "cuda": [s for s in torch.cuda.get_rng_state_all()] if torch.cuda.is_available() else [],
        "numpy": {"name": np_state[0], "keys": torch.from_numpy(np_state[1].astype(np.int64)),
                  "pos": int(np_state[2]), "has_gauss": int(np_state[3]), "cached": float(np_state[4])},
        "python": random.getstate(),
    }


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    if state.get("cuda") and torch.cuda.is_available() and len(state["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(state["cuda"])
    n = state["numpy"]
    np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))


def _freeze_batchnorm(model: nn.Module) -> None:
    for m in model.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            m.eval()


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


def _worker_init(worker_id: int) -> None:
    # the workers are the parallelism: one thread each (OpenCV / torch would start one per core)
    import cv2

    cv2.setNumThreads(1)  # (torch already runs one thread per DataLoader worker)


def _tag(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in name)


# ------------------------------------------------------------------------------------------------ trainer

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
    """Runs a :class:`RunPlan` in this process (one rank of a DDP group, or alone)."""

    def __init__(self, plan: RunPlan, ctx: DistContext) -> None:
        from mpf6d.data.batch import collate_frames
        from mpf6d.data.training_dataset import TrainingDataset
        from mpf6d.models import build_model

        self.plan, self.ctx = plan, ctx
        self.cfg = plan.config
        self.tcfg = self.cfg.train
        t = self.tcfg
        if t.optimizer not in ("adam", "sgd"):
            raise ConfigError(f"train.optimizer must be adam or sgd, got '{t.optimizer}'")
        if t.lr_schedule not in LR_SCHEDULES:
            raise ConfigError(f"train.lr_schedule must be one of {', '.join(LR_SCHEDULES)}, got '{t.lr_schedule}'")
        if t.pose_lr_schedule is not None and t.pose_lr_schedule not in LR_SCHEDULES:
            raise ConfigError(f"train.pose_lr_schedule must be one of {', '.join(LR_SCHEDULES)} or null (the "
                              f"segmentation's), got '{t.pose_lr_schedule}'")
        if not 0.0 < t.lr_decay_share <= 1.0:
            raise ConfigError(f"train.lr_decay_share must be in (0, 1], got {t.lr_decay_share}")
        if not 0 <= t.seg_instance_size_power <= 1:
            raise ConfigError(f"train.seg_instance_size_power must be in [0, 1] (0: plain cross-entropy, 1: every "
                              f"instance weighs the same), got {t.seg_instance_size_power}")
        if not t.seg_dice_weight >= 0:
            raise ConfigError(f"train.seg_dice_weight must be ≥ 0 (0: cross-entropy alone), "
                              f"got {t.seg_dice_weight}")
        if not t.pose_lr_scale > 0:
            raise ConfigError(f"train.pose_lr_scale must be > 0 (1: one rate for the whole network), got {t.pose_lr_scale}")
        if t.seg_updates_per_step < 1:
            raise ConfigError(f"train.seg_updates_per_step must be ≥ 1 (1: the segmentation steps with the pose "
                              f"branch only), got {t.seg_updates_per_step}")
        if t.best_metric not in BEST_METRICS:
            raise ConfigError(f"train.best_metric must be one of {', '.join(BEST_METRICS)}, got '{t.best_metric}'")
        if t.gt_mask_perturb_px < 0:
            raise ConfigError(f"train.gt_mask_perturb_px must be ≥ 0 (0: the GT masks as they are), "
                              f"got {t.gt_mask_perturb_px}")
        if not 0.0 <= t.pose_min_mask_iou <= 1.0:
            raise ConfigError(f"train.pose_min_mask_iou must be in [0, 1] (0: every found instance), "
                              f"got {t.pose_min_mask_iou}")
        if int(t.seed) < 0:  # numpy's per-frame augmentation streams take non-negative seeds only
            raise ConfigError(f"train.seed must be ≥ 0, got {t.seed}")
        for key in ("batch_size", "log_every", "ckpt_every", "val_every"):
            if int(getattr(t, key)) < 1:
                raise ConfigError(f"train.{key} must be ≥ 1, got {getattr(t, key)}")
        if t.val_max_frames is not None and t.val_max_frames < 1:
            raise ConfigError(f"train.val_max_frames must be ≥ 1 or null (every validation frame), "
                              f"got {t.val_max_frames}")
        self.obj_ids = list(self.cfg.objects)
        self.device = ctx.device
        self.collate = collate_frames
        # (plan_run has checked the objects of every frame used)
        try:
            noise = SensorNoise(t.augment_rgb_noise, t.augment_blur_prob, t.augment_depth_noise, t.augment_depth_dropout)
        except ValueError as e:
            raise ConfigError(f"train.augment_*: {e}") from None
        self.train_set = TrainingDataset(plan.train_ds, self.obj_ids, augment=t.augment, seed=t.seed, validate=False,
                                         cache_frames=t.cache_frames, sensor_noise=noise)
        self.val_set = TrainingDataset(plan.val_ds, self.obj_ids, augment=False, seed=t.seed, validate=False,
                                       cache_frames=t.cache_frames)
        models = plan.train_ds.models
        self.table = ObjectTable.from_models(models, self.obj_ids, pool_size=max(2000, t.num_model_points),
                                             symmetric_loss=t.symmetric_loss, seed=t.seed,
                                             continuous_steps=t.continuous_symmetry_steps).to(self.device)
        self.object_infos = [ObjectInfo.from_model(models[o]) for o in self.obj_ids]
        self.class_names = [f"{o:02d}_{_tag(models[o].name)}" for o in self.obj_ids]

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
        self.optimizer = self._make_optimizer()
        # the weights' moving average: what validation, `best` and the checkpoints' weights are
        self.ema = WeightAverage(self.module, t.ema_decay) if t.ema_decay is not None else None
        self.warmup = MaskWarmup.from_config(t)
        # schedule state
        self.lr, self.w = t.lr, t.w
        self.decayed = False
        self.refining = False
        self.refiner_steps = 0  # optimiser steps taken with the refiner training (checkpoint.refiner_trained)
        self.epoch, self.batch_in_epoch, self.step = 0, 0, 0
        self.best_score = (math.inf, math.inf)  # `best`'s (criterion, tie-break) in the current mask mode
        self.best_any = math.inf  # over the run (DenseFusion's margins)
        self.history: list[dict[str, float]] = []
        self.metrics: dict[str, float] = {}
        self.best_path: Path | None = None
        self.last_path: Path | None = None
        self._saved_step: int | None = None
        self._elapsed_before = 0.0  # seconds of training in earlier sittings (resumes), for max_minutes
        self._budget_clock: float | None = None  # under DDP: the ranks' agreed elapsed_s (_sync_budget_clock)
        self._t_start = time.perf_counter()
        self._val_time = 0.0
        self._total_steps = 0
        torch.manual_seed(_step_seed(t.seed, 0, 10_000 + ctx.rank))  # per-rank global stream for anything stochastic
        if plan.resume is not None:
            self._restore(plan.resume)
        self.model = self._wrap()
        self.logger = RunLogger(plan.run_dir if ctx.is_main else None,
                                resume_step=self.step if plan.resume is not None else None)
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
        self._perf = {"steps": 0, "time": 0.0, "wait": 0.0, "samples": 0, "instances": 0,
                      **{f"phase_{k}": 0.0 for k in STEP_PHASES}}
        self._phase: dict[str, float] = {}  # seconds per phase of the current step
        self._perf_start = self.step
        self._train_loader: DataLoader | None = None
        self._train_sampler: ShardedBatchSampler | None = None
        self._val_loader: DataLoader | None = None
        self._icp_points: torch.Tensor | None = None  # (C+1, P, 3) m: the checkpoint's model points per class
        self._icp_normals: torch.Tensor | None = None  # (C+1, P, 3): their normals (point-to-plane ICP)

    # -- set-up
    def _make_optimizer(self) -> torch.optim.Optimizer:
        params: list = [p for p in self.module.parameters() if p.requires_grad]
        if self._pose_group():  # segmentation at lr, the rest (pose branch, refiner) scaled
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
        self.lr, self.w = float(s["lr"]), float(s["w"])
        self.decayed, self.refining = bool(s["decayed"]), bool(s["refining"])
        # (a run written before the count: a started refiner counts as trained, as it did then)
        self.refiner_steps = int(s.get("refiner_steps", 1 if self.refining else 0))
        if self.refining and self.tcfg.freeze_estimator_when_refining:
            self._freeze_estimator()
        self.optimizer.load_state_dict(s["optimizer"])
        self._set_lr(self.lr)
        self.warmup.load_state_dict(s["warmup"])
        self.epoch, self.batch_in_epoch, self.step = int(s["epoch"]), int(s["batch_in_epoch"]), int(s["step"])
        # runs written before train.best_metric kept the distance, the only criterion then
        self.best_score = (tuple(float(v) for v in s["best_score"]) if "best_score" in s
                           else (float(s["best_distance"]),) * 2)
        self.best_any = float(s["best_any"])
        self.history = list(s.get("history", []))
        self._elapsed_before = float(s.get("elapsed_s", 0.0))
        self._saved_step = self.step
        self.metrics = dict(ckpt.metrics)
        if (self.plan.run_dir / BEST).is_file():
            self.best_path = self.plan.run_dir / BEST
        same_world = int(s.get("world_size", 1)) == self.ctx.world_size
        if same_world and "rng_ranks" in s:  # each rank's own streams (dropout draws from them)
            _set_rng_state(s["rng_ranks"][self.ctx.rank])
        elif same_world and self.ctx.is_main:
            _set_rng_state(s["rng"])
        else:  # another world size (or a checkpoint of rank 0's streams only): a fresh deterministic stream
            torch.manual_seed(_step_seed(self.tcfg.seed, self.step, 10_000 + self.ctx.rank))

    def load_weights(self, state: dict[str, torch.Tensor]) -> None:
        """Load a checkpoint's weights (``Checkpoint.model_state``) into the network, and into the weights'
        average too, so that :meth:`validate` scores exactly these weights (benches re-validating a
        checkpoint with other inference settings)."""
        self.module.load_state_dict(state)
        if self.ema is not None:
            self.ema.module.load_state_dict(state)

    @property
    def eval_module(self) -> nn.Module:
        """The network validation scores and checkpoints keep: the weights' average with
        ``train.ema_decay``, else the trained network."""
        return self.ema.module if self.ema is not None else self.module

    def _set_lr(self, lr: float) -> None:
        """Set the base learning rate (DenseFusion's margin decays act on it); the schedule scales it."""
        self.lr = lr
        self._apply_lr()

    def elapsed_s(self) -> float:
        """Seconds of training so far over every sitting of this run, validations left out (so that a
        time budget buys the same training whatever the validation frequency)."""
        return self._elapsed_before + time.perf_counter() - self._t_start - self._val_time

    def _budget_s(self) -> float:
        """:meth:`elapsed_s` as ``train.max_minutes`` reads it: under DDP the slowest rank's, agreed at the
        start of each step (:meth:`_sync_budget_clock`), so that every rank takes the same learning rate
        and stops on the same step (a rank stopping alone would hang the others' collectives)."""
        return self._budget_clock if self.ctx.distributed and self._budget_clock is not None else self.elapsed_s()

    def _sync_budget_clock(self) -> None:
        if self.ctx.distributed and self.tcfg.max_minutes is not None:
            self._budget_clock = all_max(self.elapsed_s(), self.ctx)

    def _pose_group(self) -> bool:
        """Whether the pose branch and refiner are an optimiser parameter group of their own (group 1)."""
        t = self.tcfg
        return t.pose_lr_scale != 1.0 or (t.pose_lr_schedule is not None and t.pose_lr_schedule != t.lr_schedule)

    def lr_factor(self, schedule: str | None = None) -> float:
        """Warm-up × schedule factor of the base learning rate at the current step (see TrainConfig), for
        ``schedule`` (default: ``train.lr_schedule``, the segmentation's)."""
        t = self.tcfg
        schedule = schedule or t.lr_schedule
        f = 1.0
        if t.lr_warmup_steps > 0 and self.step < t.lr_warmup_steps:
            f = (self.step + 1) / t.lr_warmup_steps
        if schedule == "constant":
            return f
        p = self.step / max(1, self._total_steps)
        if t.max_minutes is not None:
            p = max(p, self._budget_s() / (60.0 * t.max_minutes))
        p = min(max(p, 0.0), 1.0)
        if schedule == "poly":
            return f * (1.0 - p) ** t.lr_poly_power
        if schedule == "wsd":
            return f * min(1.0, (1.0 - p) / t.lr_decay_share)
        return f * 0.5 * (1.0 + math.cos(math.pi * p))

    def _apply_lr(self) -> None:
        t = self.tcfg
        split = self._pose_group()  # the same fact that split the groups in _make_optimizer
        for i, g in enumerate(self.optimizer.param_groups):
            pose = split and i == 1
            g["lr"] = self.lr * self.lr_factor(t.pose_lr_schedule if pose else None) * g.get("lr_scale", 1.0)

    def _out_of_time(self) -> bool:
        return self.tcfg.max_minutes is not None and self._budget_s() >= 60.0 * self.tcfg.max_minutes

    def _estimator_frozen(self) -> bool:
        return self.refining and self.tcfg.freeze_estimator_when_refining

    def _set_train_modes(self) -> None:
        """Train mode, except BatchNorm under ``train.freeze_batchnorm``, and every layer but the refiner's
        once the refiner trains on a frozen estimator (DenseFusion's ``estimator.eval()``: the poses it
        learns to correct are then those inference gives, and BatchNorm statistics stay as trained)."""
        self.module.train()
        if self.tcfg.freeze_batchnorm:
            _freeze_batchnorm(self.module)
        if self._estimator_frozen():
            self.module.eval()
            self.module.refiner.train()

    def _freeze_estimator(self) -> None:
        refiner = getattr(self.module, "refiner", None)
        if refiner is None:
            raise ConfigError("train.freeze_estimator_when_refining=true but the network has no 'refiner'")
        keep = {id(p) for p in refiner.parameters()}
        for p in self.module.parameters():
            p.requires_grad_(id(p) in keep)

    # -- schedule
    def _decay(self, why: str) -> None:
        self.decayed = True
        self._set_lr(self.lr * self.tcfg.lr_decay)
        self.w *= self.tcfg.w_decay
        self.logger.info(f"schedule: {why} -> lr {self.lr:.3g}, w {self.w:.3g}")

    def _start_refiner(self, why: str) -> None:
        self.refining = True
        if self.tcfg.freeze_estimator_when_refining:
            self._freeze_estimator()
            self.model = self._wrap()
            self._set_train_modes()
        self.logger.info(f"schedule: {why} -> refiner starts (model.refine_iters_train = "
                         f"{self.cfg.model.refine_iters_train} iterations)")

    def _epoch_events(self) -> None:
        t = self.tcfg
        line = self.warmup.fixed_switch(self.epoch) if t.warmup else None
        if line:
            self.logger.info(line)
            self.best_score = (math.inf, math.inf)
        if not self.decayed and t.decay_epoch is not None and self.epoch >= t.decay_epoch:
            self._decay(f"epoch {self.epoch} reached decay_epoch={t.decay_epoch}")
        if t.refine and not self.refining and t.refine_start_epoch is not None and self.epoch >= t.refine_start_epoch:
            self._start_refiner(f"epoch {self.epoch} reached refine_start_epoch={t.refine_start_epoch}")

    def _margin_events(self) -> None:
        t = self.tcfg
        if not self.decayed and t.decay_margin is not None and self.best_any < t.decay_margin:
            self._decay(f"best val distance {self.best_any * 1000:.2f} mm < decay_margin "
                        f"{t.decay_margin * 1000:.1f} mm")
        if t.refine and not self.refining and t.refine_margin is not None and self.best_any < t.refine_margin:
            self._start_refiner(f"best val distance {self.best_any * 1000:.2f} mm < refine_margin "
                                f"{t.refine_margin * 1000:.1f} mm")

    # -- one forward
    def _autocast(self) -> torch.autocast:
        """bfloat16 autocast where ``train.amp`` asks for it and the device is CUDA; a no-op otherwise."""
        amp = self.tcfg.amp and self.device.type == "cuda"
        return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16, enabled=amp)

    def _forward(self, model: nn.Module, batch, gen: torch.Generator, noise: torch.Tensor | None,
                 seg_rgb: torch.Tensor | None = None):
        inst_mask = None
        if self.warmup.use_gt_masks:
            inst_mask = perturb_masks(batch.inst_mask, self.tcfg.gt_mask_perturb_px, gen)
        kwargs = {"inst_mask": inst_mask,
                  "refine_iters": self.cfg.model.refine_iters_train if self.refining else 0, "generator": gen}
        if noise is not None:
            kwargs["cloud_shift"] = noise
        if seg_rgb is not None:
            kwargs["seg_rgb"] = seg_rgb
        with self._autocast():
            return model(batch.rgb, batch.depth, batch.K, batch.inst_frame, batch.inst_class, **kwargs)

    def _segmentation_loss(self, seg_logits: torch.Tensor, label: torch.Tensor) -> torch.Tensor:
        """The training's segmentation loss (cross-entropy with the background weight and the instance-size
        weights, + Dice if set)."""
        t = self.tcfg
        return segmentation_loss(seg_logits.float(), label, t.seg_loss_full_resolution, t.seg_background_weight,
                                 t.seg_dice_weight, t.seg_instance_size_power)

    def _losses(self, out, batch, gen: torch.Generator | None, noise: torch.Tensor | None,
                seg_label: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        t = self.tcfg
        cls = batch.inst_class
        target_t = batch.inst_t if noise is None else batch.inst_t + noise
        x = self.table.sample_points(cls, t.num_model_points, gen if t.resample_model_points else None)
        mode, syms = self.table.mode[cls], self.table.symmetries[cls]
        seg = self._segmentation_loss(out.seg_logits, batch.label if seg_label is None else seg_label)
        valid = out.valid
        if t.pose_min_mask_iou > 0 and not self.warmup.use_gt_masks:
            iou = instance_mask_iou(out.masks, out.mask_stride, batch.inst_mask.bool())
            valid = valid & (iou >= t.pose_min_mask_iou)
        pl = pose_loss(out.quat.float(), out.trans.float(), out.conf.float(), valid, batch.inst_R, target_t, x,
                       mode, syms, self.w, t.nn_chunk_elements)
        total = t.seg_loss_weight * seg + t.pose_loss_weight * pl.loss
        # the same keys on every rank and step (they are all-reduced); distances over found instances
        found = bool(valid.any())
        res = {"seg_loss": seg.detach(), "pose_loss": pl.loss.detach(),
               "distance": torch.nanmean(pl.distance) if found else seg.new_zeros(())}
        if t.pose_min_mask_iou > 0:  # counts (their ratio, averaged over chunks and ranks, is the share kept)
            res["pose_instances"] = seg.new_tensor(float(len(valid)))
            res["pose_instances_kept"] = valid.float().sum()
        if self.refining:
            refined = [(R.float(), tt.float()) for R, tt in out.refined]
            rl, rd = refiner_loss(refined, valid, batch.inst_R, target_t, x, mode, syms, t.nn_chunk_elements)
            total = total + t.refine_loss_weight * rl
            res["refine_loss"] = rl.detach()
            res["refine_distance"] = torch.nanmean(rd) if found else seg.new_zeros(())
        res["loss"] = total
        return res

    def _noise(self, n: int, gen: torch.Generator) -> torch.Tensor | None:
        a = self.tcfg.translation_noise
        if a <= 0 or n == 0:
            return None
        return (torch.rand(n, 3, generator=gen, device=self.device) * 2 - 1) * a

    def _generator(self, step: int, stream: int) -> torch.Generator:
        return torch.Generator(device=self.device).manual_seed(_step_seed(self.tcfg.seed, step, stream))

    # -- loaders
    def _worker_modules(self) -> list[str]:
        """Modules of everything the loaders' workers unpickle, the validation loader's included (it
        starts at the first validation, after the fork server): the server imports them once."""
        objs = [EpochIndexed, self.collate, _worker_init, self.train_set, self.val_set]
        mods = [o.__module__ for o in objs if o is not None]  # an instance's is its class's
        # and every mpf6d module this process has: a worker started from a console script re-runs the
        # script (`from mpf6d.cli.main import main`) before it unpickles anything
        return mods + sorted(m for m in sys.modules if m == "mpf6d" or m.startswith("mpf6d."))

    def _loader(self, dataset, batch_sampler: ShardedBatchSampler) -> DataLoader:
        """A DataLoader whose workers live for the whole run (the sampler's epoch / start batch are
        updated in place between passes; the epoch reaches the workers with each index)."""
        w = self.tcfg.workers
        return DataLoader(EpochIndexed(dataset), batch_sampler=batch_sampler, collate_fn=self.collate,
                          num_workers=w, worker_init_fn=_worker_init if w > 0 else None,
                          # fork from a process whose OpenCV/OpenMP pools ran can deadlock a worker
                          multiprocessing_context=worker_context("forkserver", self._worker_modules())
                          if w > 0 else None,
                          persistent_workers=w > 0, pin_memory=self.device.type == "cuda",
                          prefetch_factor=self.tcfg.prefetch_factor if w > 0 else None,
                          generator=torch.Generator().manual_seed(epoch_seed(self.tcfg.seed, 0)))

    def steps_per_epoch(self) -> int:
        return ShardedBatchSampler.batches_per_epoch(len(self.plan.train_indices), self.tcfg.batch_size,
                                                     self.ctx.world_size)

    # -- validation
    def _final_pose(self, out, refined: bool) -> tuple[torch.Tensor, torch.Tensor]:
        return out.refined[-1] if (refined and out.refined) else (out.R, out.t)

    def _icp_pose(self, out, refined: bool, batch: FrameBatch, generator: torch.Generator
                  ) -> tuple[torch.Tensor, torch.Tensor]:
        """The poses of the batch's instances after ``model.icp_iters`` iterations of depth refinement of
        this validation's final poses (refined with its own refiner iterations), to the model points the
        checkpoint carries, from ``model.icp_num_points`` observed points drawn with ``generator`` (0: the
        network's), as inference registers them — from ``model.icp_starts``' rotations, as inference does."""
        m = self.cfg.model
        if self._icp_points is None:
            self._icp_points = class_point_table([i.points for i in self.object_infos])[0].to(self.device)
        R, tt = self._final_pose(out, refined)
        if m.icp_metric == "plane" and self._icp_normals is None:
            self._icp_normals = class_normal_table([i.points for i in self.object_infos]).to(self.device)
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
        t, cls = self.tcfg, batch.inst_class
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
        C1 = len(self.obj_ids) + 1
        return torch.zeros(C1, 6, dtype=torch.float64, device=self.device).index_add_(0, cls, upd), ok, found

    @torch.no_grad()
    def validate(self, refine_iters: int | None = None) -> dict[str, float]:
        """Validation metrics (all-reduced over ranks), with ``refine_iters`` refiner iterations (default:
        ``model.refine_iters_train`` once the refiner trains, else none).

        Every instance is posed twice, from its ground-truth visible mask and from the network's own
        post-processed predicted mask, on the same segmentation forward:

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
        model = self.eval_module
        broadcast_buffers(model, self.ctx)  # one network on every rank's shard: rank 0's statistics
        model.eval()
        C1 = len(self.obj_ids) + 1
        t = self.tcfg
        iters = (self.cfg.model.refine_iters_train if self.refining else 0) if refine_iters is None else refine_iters
        icp = self.cfg.model.icp_iters > 0
        modes = (("gt", "pred") + (("gt_unrefined", "pred_unrefined") if iters > 0 else ())
                 + (("gt_icp", "pred_icp") if icp else ()))
        stats = {k: torch.zeros(C1, 6, dtype=torch.float64, device=self.device) for k in modes}
        found_iou = torch.zeros(2, dtype=torch.float64, device=self.device)  # n IoU ≥ 0.5, n
        confusion = torch.zeros(C1, C1, dtype=torch.int64, device=self.device)
        seg = torch.zeros(2, dtype=torch.float64, device=self.device)  # loss sum over frames, frames
        gap = torch.zeros(len(MASK_GAP), dtype=torch.float64, device=self.device)  # see mask_gap_counts
        idx = shard_evenly(self.plan.val_indices, self.ctx.rank, self.ctx.world_size)
        if idx:
            if self._val_loader is None:
                self._val_loader = self._loader(self.val_set, ShardedBatchSampler(idx, t.batch_size, shuffle=False,
                                                                                  pad=False))
            gen = torch.Generator(device=self.device).manual_seed(_step_seed(t.seed, 0, 0) + 7)
            # the depth refinement's own draws, so that its settings leave the network's figures alone
            icp_gen = torch.Generator(device=self.device).manual_seed(_step_seed(t.seed, 0, 0) + 11)
            for batch in self._val_loader:
                batch = batch.to(self.device)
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
                                          device=self.device)
        for tensor in (*stats.values(), found_iou, confusion, seg, gap):
            all_reduce_sum(tensor, self.ctx)
        self._set_train_modes()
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
        mode = "gt" if self.warmup.use_gt_masks else "pred"
        n, found, dsum, ok = per_mode[mode]
        m.update({
            "val/add_mean": m[f"val/add_{mode}"],
            "val/acc": m[f"val/acc_{mode}"],
            "val/lost": m[f"val/lost_{mode}"],
            "val/instances": float(n.sum()),
            "val/gt_masks": float(self.warmup.use_gt_masks),
            "val/refined": float(iters > 0),
        })
        m.update({f"val/gap_{k}": float(v) / max(float(n.sum()), 1.0) for k, v in zip(MASK_GAP, gap.tolist())})
        for k, name in enumerate(self.class_names, start=1):
            if n[k] > 0:
                m[f"val/acc/{name}"] = float(ok[k] / n[k])
                m[f"val/add/{name}"] = float(dsum[k] / found[k]) if found[k] > 0 else math.inf
                m[f"val/iou/{name}"] = float(iou[k]) if math.isfinite(float(iou[k])) else 0.0
        return m

    # -- checkpoints
    def _train_state(self, rng_ranks: list[dict] | None = None) -> dict:
        """What a resume needs; ``rng_ranks``: every rank's random streams (:func:`gather_to_main`), under DDP."""
        rng = {"rng": rng_ranks[0], "rng_ranks": rng_ranks} if rng_ranks and len(rng_ranks) > 1 else {
            "rng": _rng_state()}
        return {"optimizer": self.optimizer.state_dict(), "epoch": self.epoch, "batch_in_epoch": self.batch_in_epoch,
                "step": self.step, "lr": self.lr, "w": self.w, "decayed": self.decayed, "refining": self.refining,
                "refiner_steps": self.refiner_steps, "warmup": self.warmup.state_dict(),
                "best_score": list(self.best_score), "best_any": self.best_any,
                "history": self.history, **rng, "world_size": self.ctx.world_size,
                "elapsed_s": self.elapsed_s(), "data": self.plan.sources,
                **({"ema": self.ema.state_dict(), "train_model": self.module.state_dict()} if self.ema is not None
                   else {})}

    def _save(self, name: str, with_state: bool) -> Path | None:
        if name == LAST:
            self._saved_step = self.step
        # every rank's streams, so that each resumes its own (a collective: before rank 0 alone goes on)
        rng_ranks = gather_to_main(_rng_state(), self.ctx) if with_state and self.ctx.distributed else None
        if not self.ctx.is_main:
            return None
        epochs_done = self.epoch
        return save_checkpoint(self.plan.run_dir / name, model_state=self.eval_module.state_dict(),
                               config=config_to_dict(self.cfg), obj_ids=self.obj_ids, objects=self.object_infos,
                               epoch=epochs_done, step=self.step, metrics=self.metrics,
                               train_state=self._train_state(rng_ranks) if with_state else None)

    def _diverged(self, losses: dict[str, torch.Tensor], grad_norm: float) -> TrainingDivergedError:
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
        ctx = self.ctx
        if ctx.is_main and self.plan.resume is None:
            self.plan.run_dir.mkdir(parents=True, exist_ok=True)
            save_config(self.cfg, self.plan.run_dir / "config.yaml")
        elif ctx.is_main and self.plan.schedule_changes:
            _record_schedule(self.plan.run_dir / "config.yaml", self.cfg, self.plan.schedule_changes)
        spe = self.steps_per_epoch()
        total_steps = spe * t.epochs if t.max_steps is None else min(t.max_steps, spe * t.epochs)
        self._total_steps = total_steps
        self._t_start = time.perf_counter()
        self.logger.info(
            f"{'resuming' if self.plan.resume is not None else 'training'} '{self.cfg.name}' on "
            f"{_describe(self.plan.train_ds)}: {len(self.plan.train_indices)} frames, {len(self.obj_ids)} objects "
            f"{self.obj_ids}, {spe} steps/epoch x {t.epochs} epochs, batch {t.batch_size} x {ctx.world_size} "
            f"process(es) on {self.device}; validation: {self.plan.val_source}, {len(self.plan.val_indices)} frames"
            + (f"; from epoch {self.epoch}, step {self.step}" if self.plan.resume is not None else ""))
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
                if (t.max_steps is not None and self.step >= t.max_steps) or self._out_of_time():
                    break
        finally:
            self.logger.close()
            self._train_loader = self._val_loader = None  # stops the persistent workers
        perf = self._perf_summary()
        return TrainResult(self.plan.run_dir, self.plan.run_dir / LAST, self.best_path, self.epoch, self.step,
                           dict(self.metrics), list(self.history), perf)

    def _end_of_epoch_validation(self, epoch_end: bool = True) -> None:
        """Validate, log, keep `best`; at an epoch's end also the warm-up decision and the margins."""
        t0 = time.perf_counter()
        m = self.validate()
        self._val_time += time.perf_counter() - t0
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
        per_obj = " ".join(f"{k.split('/')[-1]}={v * 100:.1f}%" for k, v in m.items() if k.startswith("val/acc/"))
        where = f"epoch {self.epoch}" if epoch_end else f"step {self.step} (epoch {self.epoch + 1})"
        self.logger.info(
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
        self.history.append({"epoch": float(self.epoch), "step": float(self.step), **m})
        if not epoch_end:
            return
        # the margins see epoch-end validations only (DenseFusion's): a run cut into sittings, or validated
        # more often, decays and starts its refiner when the uninterrupted run does
        self.best_any = min(self.best_any, d)
        if self.tcfg.warmup:
            line = self.warmup.update(self.epoch, m["val/seg_loss"], m["val/miou"])
            self.logger.info(line)
            if was_gt and not self.warmup.use_gt_masks:
                self.best_score = (math.inf, math.inf)  # `best` now compares predicted-mask results only
        self.logger.scalars({"train/gt_masks": float(self.warmup.use_gt_masks)}, self.step, self.epoch)
        self._margin_events()

    def _run_epoch(self, spe: int, total_steps: int) -> bool:
        """Train the rest of the current epoch; True when max_steps stopped it early."""
        from tqdm import tqdm

        t, ctx = self.tcfg, self.ctx
        self._epoch_events()
        if self._train_loader is None:
            self._train_sampler = ShardedBatchSampler(self.plan.train_indices, t.batch_size, ctx.rank,
                                                      ctx.world_size, t.seed)
            self._train_loader = self._loader(self.train_set, self._train_sampler)
        self._train_sampler.epoch, self._train_sampler.start_batch = self.epoch, self.batch_in_epoch
        loader = self._train_loader
        bar = tqdm(total=spe, initial=self.batch_in_epoch, desc=f"epoch {self.epoch + 1}/{t.epochs}",
                   disable=not (ctx.is_main and t.progress), dynamic_ncols=True, leave=False)
        acc: dict[str, float] = {}
        acc_n = 0
        window = {"time": 0.0, "wait": 0.0, "samples": 0, "instances": 0}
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
                self._sync_budget_clock()
                losses = self._train_step(batch)
                if self.device.type == "cuda":
                    torch.cuda.synchronize(self.device)
                dt = time.perf_counter() - t0
                B = batch.rgb.shape[0] * ctx.world_size
                n_inst = int(batch.inst_class.shape[0]) * ctx.world_size
                self.step += 1
                self.refiner_steps += int(self.refining)
                self.batch_in_epoch += 1
                for k, v in losses.items():
                    acc[k] = acc.get(k, 0.0) + float(v)
                acc_n += 1
                window["time"] += dt
                window["wait"] += t_data
                window["samples"] += B
                window["instances"] += n_inst
                if self.step > self._perf_start + PERF_WARMUP_STEPS:  # the first steps include start-up costs
                    self._perf["steps"] += 1
                    self._perf["time"] += dt
                    self._perf["wait"] += t_data
                    self._perf["samples"] += B
                    self._perf["instances"] += n_inst
                    self._perf["phase_data"] += t_data
                    for name, sec in self._phase.items():
                        self._perf[f"phase_{name}"] += sec
                for name, sec in {"data": t_data, **self._phase}.items():
                    window[f"phase_{name}"] = window.get(f"phase_{name}", 0.0) + sec
                sps = window["samples"] / max(window["time"], 1e-9)
                remaining = total_steps - self.step
                bar.set_postfix(loss=f"{float(losses['loss']):.4f}", samples_s=f"{sps:.1f}",
                                eta=_fmt_eta(remaining * window["time"] / max(1, acc_n)))
                bar.update(1)
                if self.step % t.log_every == 0:
                    self._log_train(acc, acc_n, window)
                    acc, acc_n = {}, 0
                    window = {"time": 0.0, "wait": 0.0, "samples": 0, "instances": 0}
                if t.val_every_steps and self.step % t.val_every_steps == 0 and self.batch_in_epoch < spe:
                    self._end_of_epoch_validation(epoch_end=False)
                stop = ((t.max_steps is not None and self.step >= t.max_steps) or self._out_of_time()) \
                    and self.batch_in_epoch < spe
                if stop and (not self.history or self.history[-1]["step"] != self.step):
                    # the weights the budget ends on are validated (the learning curve's last point),
                    # before last.pt is written so that its metrics and `best` state include it
                    self._end_of_epoch_validation(epoch_end=False)
                if stop or (self.step % t.ckpt_every == 0 and self.batch_in_epoch < spe):
                    self.last_path = self._save(LAST, with_state=True)
                if stop:
                    why = f"max_steps={t.max_steps}" if not self._out_of_time() else f"max_minutes={t.max_minutes}"
                    self.logger.info(f"stopping at {why} (step {self.step}, epoch {self.epoch + 1}, "
                                     f"batch {self.batch_in_epoch}/{spe}); resume with --resume")
                    return True
        finally:
            bar.close()
            del it
        return False

    @contextlib.contextmanager
    def _timed(self, phase: str):
        """Add the block's wall time to the current step's ``phase`` (one of :data:`STEP_PHASES`). On CUDA
        it is the host's time (kernels run asynchronously; no synchronisation is added to the step, which
        is synchronised once at its end): use ``torch.profiler`` there."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self._phase[phase] = self._phase.get(phase, 0.0) + time.perf_counter() - t0

    def _train_step(self, batch) -> dict[str, torch.Tensor]:
        t = self.tcfg
        self._phase = {}
        k = max(1, min(t.grad_accumulation, batch.batch_size))
        chunks = split_frames(batch, k)
        full_chunks = chunks
        if t.pose_max_instances is not None:
            per_chunk = math.ceil(t.pose_max_instances / len(chunks))
            chunks = [keep_first_instances(ch, per_chunk) for ch in chunks]
        # each chunk's random draws, in this order from its own generator: translation noise, segmentation
        # crops, then the forward's point sampling. Chunk c of rank r is global chunk r·k + c: K ranks ×
        # k chunks sample exactly like 1 rank × K·k
        plans: list[list] = []
        with self._timed("crops"):
            for c, chunk in enumerate(chunks):
                gen = self._generator(self.step, self.ctx.rank * k + c)
                noise = self._noise(chunk.num_instances, gen)
                seg_rgb = seg_label = None
                # the crops come from every frame of the chunk (before the pose budget); a frozen
                # segmentation is not trained, its loss is the frames' (one forward for loss and masks)
                if t.seg_crop_size and not self._estimator_frozen():
                    full = full_chunks[c]
                    seg_rgb, seg_label = segmentation_crops(full.rgb, full.label, full.inst_frame, full.inst_mask,
                                                            t.seg_crop_size, t.seg_crops_per_frame,
                                                            t.seg_crop_object_prob, gen)
                plans.append([gen, noise, seg_rgb, seg_label])
        if t.seg_updates_per_step > 1 and not self._estimator_frozen():
            with self._timed("seg_updates"):
                self._segmentation_updates(plans, full_chunks)
        self.optimizer.zero_grad(set_to_none=True)
        total: dict[str, torch.Tensor] = {}
        for c, (chunk, (gen, noise, seg_rgb, seg_label)) in enumerate(zip(chunks, plans)):
            sync = c == len(chunks) - 1 or not self.ctx.distributed
            with contextlib.nullcontext() if sync else self.model.no_sync():
                with self._timed("forward"):
                    out = self._forward(self.model, chunk, gen, noise, seg_rgb)
                    losses = self._losses(out, chunk, gen, noise, seg_label)
                with self._timed("backward"):
                    (losses["loss"] / len(chunks)).backward()
            for name, v in losses.items():
                total[name] = total.get(name, 0.0) + v.detach() / len(chunks)
        with self._timed("optimizer"):
            grad_norm = self._optimizer_step([p for p in self.module.parameters() if p.grad is not None],
                                             float(total["loss"]), total)
        if self.ema is not None:
            with self._timed("ema"):
                self.ema.update(self.module)
        total["grad_norm"] = torch.tensor(grad_norm)
        return total

    def _optimizer_step(self, params: list[nn.Parameter], loss: float, losses: dict[str, torch.Tensor]) -> float:
        """Clip ``params``' gradients (``train.grad_clip_norm``), stop the run on every rank if ``loss`` or
        the gradient is not finite (``losses`` go in the message), else apply the lr and take the optimiser
        step. Returns the gradient norm before clipping."""
        t = self.tcfg
        max_norm = t.grad_clip_norm if t.grad_clip_norm is not None else math.inf
        grad_norm = float(torch.nn.utils.clip_grad_norm_(params, max_norm)) if params else 0.0
        if not all_true(math.isfinite(loss) and math.isfinite(grad_norm), self.ctx):
            self.logger.close()
            raise self._diverged(losses, grad_norm)
        self._apply_lr()
        self.optimizer.step()
        return grad_norm

    def _segmentation_updates(self, plans: list[list], full_chunks: list[FrameBatch]) -> None:
        """The first k − 1 of the segmentation's ``seg_updates_per_step`` = k optimiser steps of this
        training step, the segmentation alone: each chunk's segmentation images (its crops, or its frames)
        are split into k parts, step i trains on part i of every chunk, and the last part is left in
        ``plans`` for the joint step. Only the segmentation has gradients, so Adam moves only its weights
        (under DDP they are averaged over ranks by hand: the segmentation runs outside the DDP wrapper)."""
        t = self.tcfg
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
                with self._autocast():
                    logits = self.module.segment(rgb)
                chunk_loss = t.seg_loss_weight * self._segmentation_loss(logits, label) / len(parts)
                chunk_loss.backward()
                loss += float(chunk_loss.detach())
            grads = [p for p in seg_params if p.grad is not None]
            if self.ctx.distributed:
                for p in grads:
                    all_reduce_sum(p.grad, self.ctx).div_(self.ctx.world_size)
            self._optimizer_step(grads, loss, {"seg_loss": torch.tensor(loss)})

    def _log_train(self, acc: dict[str, float], n: int, window: dict) -> None:
        keys = sorted(acc)
        vals = torch.tensor([acc[k] / n for k in keys] + [window["wait"], window["time"]], dtype=torch.float64,
                            device=self.device)
        all_reduce_sum(vals, self.ctx)
        W = self.ctx.world_size
        scalars = {f"train/{k}": float(vals[i]) / W for i, k in enumerate(keys)}
        wait, total = float(vals[-2]), float(vals[-1])
        scalars["train/lr"] = float(self.optimizer.param_groups[0]["lr"])  # what the last step used
        if len(self.optimizer.param_groups) > 1:
            scalars["train/lr_pose"] = float(self.optimizer.param_groups[1]["lr"])
        scalars["train/w"] = self.w
        scalars["perf/samples_per_s"] = window["samples"] / max(total / W, 1e-9)
        scalars["perf/instances_per_s"] = window["instances"] / max(total / W, 1e-9)
        scalars["perf/data_wait_frac"] = wait / max(total, 1e-9)
        steps = max(n, 1)  # this rank's phases, seconds per step (the data wait above is all ranks')
        scalars.update({f"perf/{k}_s": v / steps for k, v in window.items() if k.startswith("phase_")})
        self.logger.scalars(scalars, self.step, self.epoch)

    def _perf_summary(self) -> dict[str, float]:
        p = self._perf
        if p["steps"] == 0:
            return {}
        return {"samples_per_s": p["samples"] / p["time"], "instances_per_s": p["instances"] / p["time"],
                "data_wait_frac": p["wait"] / p["time"],
                "step_time_s": p["time"] / p["steps"], "steps_measured": float(p["steps"]),
                **{f"phase_{k}_s": p[f"phase_{k}"] / p["steps"] for k in STEP_PHASES}}


def _fmt_eta(seconds: float) -> str:
    s = int(max(0, seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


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
