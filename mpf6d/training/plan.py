"""Run planning: every check a training run needs before any work starts, and what a resume may change.

:func:`plan_run` opens the datasets, chooses the validation frames, resolves the config's objects and, for
``--resume``, checks that the run continues with the same config and frames (:data:`RESUME_MUTABLE` and
:data:`RESUME_SCHEDULE` list what may change); the result is a :class:`RunPlan`, which
:class:`~mpf6d.training.trainer.Trainer` runs. Nothing here starts a process group, a network or a loader.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from mpf6d.checkpoint import Checkpoint, load_checkpoint
from mpf6d.config import (ExperimentConfig, config_differences, config_from_dict, config_mismatch, config_to_dict,
                          with_defaults)
from mpf6d.errors import ConfigError, DataError
from mpf6d.training.warm_start import check_init

#: config keys that may change when resuming (run length and logistics, not the experiment itself)
RESUME_MUTABLE = ("train.epochs", "train.max_steps", "train.workers", "train.prefetch_factor", "train.log_every",
                  "train.ckpt_every", "train.progress", "train.val_every", "train.device", "train.max_minutes",
                  "train.val_every_steps", "train.cache_frames",
                  # only the validation's depth-refinement figures depend on these
                  "model.icp_iters", "model.icp_max_distance", "model.icp_trim",
                  "model.icp_num_points", "model.icp_starts", "model.icp_verify_distance", "model.icp_start_margin",
                  "model.icp_start_search_iters", "model.icp_metric", "model.mask_min_prob",
                  "model.min_depth_agreement")
# (not model.seg_test_flip: it changes the validation's masks, seg loss and mIoU, which decide the warm-up
# switch, `best` and the margins)
#: schedule events a resumed run may be given (a decision taken on the run's learning curves, e.g. starting
#: the refiner by epoch when the margin cannot be met from predicted masks); logged when they change
RESUME_SCHEDULE = ("train.decay_epoch", "train.refine_start_epoch")
LAST, BEST = "last.pt", "best.pt"
DEFAULT_VAL_SPLIT = "test"  # validation split when none is named (if the dataset has it)
HELDOUT = "heldout"  # val_split value: hold out train.val_holdout of the training frames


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




def _scan_objects(ds, indices: list[int]) -> dict[int, int]:
    """obj_id → number of annotated instances over ``indices`` (annotations only, no images)."""
    counts: dict[int, int] = {}
    for i in indices:
        for inst in ds.annotations(i).instances:
            counts[int(inst.obj_id)] = counts.get(int(inst.obj_id), 0) + 1
    return counts


def describe_dataset(ds) -> str:
    """How the log names a dataset split."""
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
        val_indices, val_source = list(range(len(val_ds))), describe_dataset(val_ds)
        train_indices = all_train
    elif val_split not in (None, HELDOUT) or (val_split is None and DEFAULT_VAL_SPLIT in train_ds.splits()
                                                and train_ds.split != DEFAULT_VAL_SPLIT):
        val_ds = open_dataset(data, split=val_split or DEFAULT_VAL_SPLIT)
        val_indices, val_source = list(range(len(val_ds))), describe_dataset(val_ds)
        train_indices = all_train
    else:
        # hold out evenly spaced frames (at least one; all of them for a 1-frame set)
        n_hold = max(1, int(round(tcfg.val_holdout * len(all_train))))
        hold = sorted(set(np.linspace(0, len(all_train) - 1, n_hold).round().astype(int).tolist()))
        val_ds = train_ds
        val_indices = hold
        train_indices = [i for i in all_train if i not in set(hold)] or all_train
        why = "--val-split heldout" if val_split == HELDOUT else f"no '{DEFAULT_VAL_SPLIT}' split"
        val_source = f"{len(hold)} frames held out of {describe_dataset(train_ds)} ({why})"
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
        # config.yaml, the values it started with) undoes what the last part was given
        notes += [f"resume: {key}: {a!r} (the checkpoint's part of the run) -> {b!r} (now)" for key, a, b in differences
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


def record_schedule(path: Path, cfg: ExperimentConfig, keys: list[str]) -> None:
    """Write the schedule keys a resume set into the run's config.yaml, leaving its other values (run
    length and logistics stay those the run started with, so a later plain ``--resume`` behaves as before)."""
    doc = yaml.safe_load(path.read_text()) if path.is_file() else config_to_dict(cfg)
    now = config_to_dict(cfg)
    for key in keys:
        section, name = key.split(".")
        doc.setdefault(section, {})[name] = now[section][name]
    tmp = path.with_suffix(".yaml.tmp")
    tmp.write_text(yaml.safe_dump(doc, sort_keys=False))
    os.replace(tmp, path)

