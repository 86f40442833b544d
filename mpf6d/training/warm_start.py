"""Warm start (``mpf6d train --init CKPT``): a new run that starts from another checkpoint's weights.

Only the weights are taken; the optimiser, the schedule and the GT-mask warm-up start anew. Objects are
matched by obj_id. The tensors whose first dimension is laid out per class (the segmentation
classifier, the pose heads' and the refiner's last layers, see :func:`class_indexed_tensors`) are
copied row group by row group for the obj_ids the checkpoint and the run share, wherever each sits in
either list; the groups of new obj_ids keep their fresh initialisation, and the segmentation's
background row is copied. Every other tensor is loaded when the checkpoint has one of the same name and
shape, and keeps its fresh initialisation otherwise (a different architecture or width). A refiner
the checkpoint never trained (:func:`~mpf6d.checkpoint.refiner_trained`) is not loaded: its weights are
its own random init, and the run's (``model.refiner_identity_init``, for one) is kept instead.

A segmentation built wider than the checkpoint's (a larger ``model.seg_width`` or
``model.seg_aspp_channels``, the same blocks) starts from the checkpoint's, widened so that it computes
the same masks (:func:`~mpf6d.models.widen.widen_state`); its classifier then loads class by class.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn

from mpf6d.checkpoint import Checkpoint, load_checkpoint, refiner_trained, strip_prefixes
from mpf6d.errors import ConfigError
from mpf6d.models.heads import PoseHeads
from mpf6d.models.refiner import PoseRefiner
from mpf6d.models.segmentation import SemanticSegmentation
from mpf6d.models.widen import WIDEN_NOISE, widen_state

_SHOWN = 4  # names listed in the message before "and N more"


@dataclass(frozen=True)
class ClassRows:
    """How a class-indexed tensor lays out its first dimension: ``lead`` rows shared by every class
    (the segmentation's background), then ``per_class`` rows for each class in class order."""

    per_class: int
    lead: int = 0

    def rows(self, num_classes: int) -> int:
        return self.lead + self.per_class * num_classes


@dataclass
class WarmStartReport:
    """What :func:`load_init_weights` did.

    Attributes:
        loaded: tensors copied whole; by_class: class-indexed tensors copied row group by row group;
        widened: tensors of a wider segmentation made from the checkpoint's narrower one (also in
        ``loaded`` or ``by_class``);
        reinitialised: tensors of the network the checkpoint has no fitting tensor for (kept fresh);
        untrained: the refiner's tensors, kept fresh because the checkpoint never trained its refiner;
        unused: checkpoint tensors the network has no place for.
        matched: obj_ids of both the checkpoint and the run (their class rows were copied);
        new: obj_ids of the run only (fresh class rows); dropped: obj_ids of the checkpoint only.
        names: obj_id → name, for the message (the run's names, else the checkpoint's).
        renamed: obj_id → (checkpoint name, run name) where a matched obj_id's two names differ.
    """

    path: Path
    total: int
    loaded: list[str] = field(default_factory=list)
    by_class: list[str] = field(default_factory=list)
    widened: list[str] = field(default_factory=list)
    reinitialised: list[str] = field(default_factory=list)
    untrained: list[str] = field(default_factory=list)
    unused: list[str] = field(default_factory=list)
    matched: list[int] = field(default_factory=list)
    new: list[int] = field(default_factory=list)
    dropped: list[int] = field(default_factory=list)
    names: dict[int, str] = field(default_factory=dict)
    renamed: dict[int, tuple[str, str]] = field(default_factory=dict)

    def message(self) -> str:
        """One line for the run log, e.g. ``init from X: loaded 412/420 tensors (...); classes matched by
        obj_id: drill, mug (2 of 3); re-initialised for new objects: cat``."""
        n_run = len(self.matched) + len(self.new)
        parts = [f"init from {self.path}: loaded {len(self.loaded) + len(self.by_class)}/{self.total} tensors "
                 f"({len(self.by_class)} class-indexed ones row by row for the matched objects)",
                 f"classes matched by obj_id: {self._names(self.matched)} ({len(self.matched)} of {n_run})",
                 f"re-initialised for new objects: {self._names(self.new)}"]
        if self.widened:
            parts.append(f"segmentation widened from the checkpoint's narrower one (its masks, "
                         f"{WIDEN_NOISE:.0%} symmetry-breaking noise): {len(self.widened)} tensors")
        if self.reinitialised:
            parts.append(f"re-initialised (no tensor of that name and shape in the checkpoint): "
                         f"{_listing(self.reinitialised)}")
        if self.untrained:
            parts.append(f"refiner kept fresh (the checkpoint never trained it): {len(self.untrained)} tensors")
        if self.dropped:
            parts.append(f"checkpoint objects not in this run: {self._names(self.dropped)}")
        if self.unused:
            parts.append(f"checkpoint tensors not used: {_listing(self.unused)}")
        for o, (was, now) in sorted(self.renamed.items()):
            parts.append(f"note: obj_id {o} is '{was}' in the checkpoint but '{now}' here (matched by obj_id)")
        return "; ".join(parts)

    def _names(self, obj_ids: Sequence[int]) -> str:
        return ", ".join(self.names.get(o, f"obj_id {o}") for o in obj_ids) or "none"


def _listing(names: Sequence[str]) -> str:
    more = f" and {len(names) - _SHOWN} more" if len(names) > _SHOWN else ""
    return ", ".join(names[:_SHOWN]) + more


def class_indexed_tensors(module: nn.Module) -> dict[str, ClassRows]:
    """The tensors of ``module``'s state dict whose first dimension is laid out per object class, by
    name (without DDP / torch.compile prefixes)."""
    layers: dict[str, ClassRows] = {}
    for name, m in module.named_modules():
        p = f"{name}." if name else ""
        if isinstance(m, SemanticSegmentation):
            # the 1x1 classifier over background (row 0) + one row per object
            layers[f"{p}head.{len(m.head) - 1}"] = ClassRows(1, lead=1)
        elif isinstance(m, (PoseHeads, PoseRefiner)):
            for head, k in m.CLASS_GROUPS.items():
                layers[f"{p}{head}.{len(getattr(m, head)) - 1}"] = ClassRows(k)
    layers = strip_prefixes(layers)
    return {k: layers[k.rsplit(".", 1)[0]] for k in strip_prefixes(module.state_dict())
            if k.rsplit(".", 1)[0] in layers}


def widened_segmentation(module: nn.Module, state: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The checkpoint tensors ``state`` of each :class:`SemanticSegmentation` in ``module`` that is a
    wider build of the checkpoint's (same tensor names, some shapes larger), widened to ``module``'s
    shapes; {} where none is. Names without DDP / torch.compile prefixes."""
    out: dict[str, torch.Tensor] = {}
    for name, m in strip_prefixes(dict(module.named_modules())).items():
        if not isinstance(m, SemanticSegmentation):
            continue
        p = f"{name}." if name else ""
        new = m.state_dict()
        if not all(p + k in state for k in new) or all(state[p + k].shape == v.shape for k, v in new.items()):
            continue
        old = {k: state[p + k] for k in new}
        aspp = m.head[0]
        try:
            wide = widen_state(old, new, fixed_out={f"head.{len(m.head) - 1}"},
                               concat_in={"head.0.project.0": len(aspp.branches) + 1})
        except ValueError:
            continue  # another architecture: its tensors are re-initialised as any other misfit
        out.update({p + k: v for k, v in wide.items() if v.shape != old[k].shape})
    return out


def refiner_tensors(module: nn.Module) -> set[str]:
    """Names (without DDP / torch.compile prefixes) of the state-dict tensors of ``module``'s refiners."""
    prefixes = tuple(f"{name}." for name, m in strip_prefixes(dict(module.named_modules())).items()
                     if isinstance(m, PoseRefiner))
    return {k for k in strip_prefixes(module.state_dict()) if k.startswith(prefixes)}


def load_init_weights(module: nn.Module, checkpoint: str | Path | Checkpoint, obj_ids: Sequence[int],
                      names: Mapping[int, str] | None = None) -> WarmStartReport:
    """Copy a checkpoint's weights into ``module`` (built for ``obj_ids``: class k+1 is ``obj_ids[k]``),
    in place, matching objects by obj_id (see the module docstring).

    Args:
        checkpoint: the checkpoint file (read with ``weights_only``), or an already loaded one.
        names: obj_id → name of the run's objects, for the report.

    Raises:
        Mpf6dError: the file is not a readable mpf6d checkpoint. ConfigError: no tensor of it fits.
    """
    ckpt = checkpoint if isinstance(checkpoint, Checkpoint) else load_checkpoint(checkpoint)
    obj_ids = [int(o) for o in obj_ids]
    own = module.state_dict()  # shares storage with the parameters and buffers
    keys = dict(zip(strip_prefixes(own), own))  # stripped name → module's own name
    layouts = class_indexed_tensors(module)
    untrained = set() if refiner_trained(ckpt) else refiner_tensors(module)
    src_class = {o: i for i, o in enumerate(ckpt.obj_ids)}
    pairs = [(j, src_class[o]) for j, o in enumerate(obj_ids) if o in src_class]  # (run class, ckpt class)
    run_names = dict(names or {})
    ckpt_names = {o: info.name for o, info in ckpt.objects.items()}
    report = WarmStartReport(
        Path(ckpt.path), len(own), matched=[o for o in obj_ids if o in src_class],
        new=[o for o in obj_ids if o not in src_class], dropped=[o for o in ckpt.obj_ids if o not in set(obj_ids)],
        names={**ckpt_names, **run_names},
        renamed={o: (ckpt_names[o], run_names[o]) for o in obj_ids
                 if o in src_class and o in ckpt_names and o in run_names and ckpt_names[o] != run_names[o]})
    widened = widened_segmentation(module, ckpt.model_state)
    report.widened = sorted(widened)
    source = {**ckpt.model_state, **widened}
    with torch.no_grad():
        for name, own_name in keys.items():
            dst, src, layout = own[own_name], source.get(name), layouts.get(name)
            if name in untrained and src is not None:
                report.untrained.append(name)
            elif src is None:
                report.reinitialised.append(name)
            elif layout is not None and (src.shape[1:] == dst.shape[1:]
                                         and src.shape[0] == layout.rows(len(ckpt.obj_ids))
                                         and dst.shape[0] == layout.rows(len(obj_ids))):
                k, lead = layout.per_class, layout.lead
                dst[:lead].copy_(src[:lead])
                for j, i in pairs:
                    dst[lead + j * k:lead + (j + 1) * k].copy_(src[lead + i * k:lead + (i + 1) * k])
                report.by_class.append(name)
            elif layout is None and src.shape == dst.shape:
                dst.copy_(src)
                report.loaded.append(name)
            else:
                report.reinitialised.append(name)
    report.unused = sorted(set(ckpt.model_state) - set(keys))
    if not report.loaded and not report.by_class:
        raise ConfigError(f"--init: no tensor of the checkpoint fits this network (its model config "
                          f"'{ckpt.config.get('name', '?')}' is another architecture)", ckpt.path)
    return report


def check_init(init: str | Path | None, resume: bool) -> Path | None:
    """The ``--init`` checkpoint path, checked before a run starts: it exists and ``resume`` is off."""
    if init is None:
        return None
    if resume:
        raise ConfigError("--init and --resume exclude each other: --resume continues the run in --out with its "
                          "own weights, optimiser and schedule; --init starts a new run from another "
                          "checkpoint's weights (give a new --out)")
    path = Path(init)
    if not path.is_file():
        raise ConfigError("--init: checkpoint not found", path)
    return path
