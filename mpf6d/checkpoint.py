"""Checkpoint files: written atomically, read without executing code.

A checkpoint is a ``torch.save`` of plain containers, tensors and numbers only, so
``torch.load(..., weights_only=True)`` can read it: a checkpoint is never a code-execution vector.
Writing goes to a temporary file in the same folder, fsync, then ``os.replace``: a crash leaves either
the old file or the new one, never a truncated one. A file that is not a checkpoint is refused with a
:class:`CheckpointError` that says what it is instead (text, pickled objects, a bare state_dict ...);
it never suggests ``weights_only=False``, PyTorch's unsafe way out.

Contents (``format_version`` 1)::

    format            "mpf6d-checkpoint"
    format_version    1
    mpf6d_version     "0.1.0"
    config            the resolved experiment config (dict: name, objects, model, train)
    obj_ids           [int]: class k+1 of the network is obj_ids[k]
    objects           [{obj_id, name, diameter (m), symmetric, points (P,3) float32 m, symmetries (S,4,4) m}]
                      enough for inference, scoring and overlays without the dataset; points: up to
                      OBJECT_POINTS on the mesh's surface (ObjectInfo.from_model; older files: 500 vertices)
    model             the network's state_dict (no 'module.' / '_orig_mod.' prefixes)
    epoch, step       epochs completed / optimiser steps done when written
    metrics           {name: float}, the last validation figures
    train_state       None in `best`; in `last`: optimiser, schedule, warm-up, RNG states, ..., and
                      `data` (the datasets' absolute paths, splits and validation frames, for
                      `--resume`); in a weights-only copy (`save_weights_only`): refining, elapsed_s,
                      history only (no paths)

This module sits below training and inference (it imports neither).
"""
from __future__ import annotations

import dataclasses
import os
import pickle
import re
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mpf6d import __version__
from mpf6d.data.surface import surface_points
from mpf6d.data.types import ObjectModel
from mpf6d.errors import ConfigError, Mpf6dError
from mpf6d.geometry.icp import MAX_MODEL_POINTS

FORMAT = "mpf6d-checkpoint"
FORMAT_VERSION = 1
_PREFIXES = ("module.", "_orig_mod.")
#: model points a checkpoint carries per object (:meth:`ObjectInfo.from_model`): as many as the depth
#: refinement registers to; 2,000 evenly spread points instead of 500 random vertices took
#: linemod_synth_small up 1.3 and 1.2 points on two validation sets, 0.7 on its test (2026-12-21, commit
#: bcc11f6; docs/benchmarks.md, "Depth refinement and inference settings"); both shipped checkpoints carry
#: them (their cards' export step, docs/models.md#demo_small, docs/models.md#linemod_synth_small)
OBJECT_POINTS = MAX_MODEL_POINTS


@dataclass
class ObjectInfo:
    """What inference needs to know about an object (lengths in metres).

    Attributes:
        points: ``(P, 3)`` float32, model points for the depth refinement, its verification and overlays:
            up to :data:`OBJECT_POINTS` spread evenly over the mesh's surface
            (:func:`~mpf6d.data.surface.surface_points`), or drawn from the vertices when there is no mesh
            (older checkpoints carry 500 vertices: ``mpf6d export --weights-only --objects-from``).
        symmetries: ``(S, 4, 4)`` float32 discrete symmetry transforms (identity not included).
    """

    obj_id: int
    name: str
    diameter: float
    symmetric: bool
    points: np.ndarray
    symmetries: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4), np.float32))

    @staticmethod
    def from_model(model: ObjectModel, num_points: int = OBJECT_POINTS, seed: int = 0) -> "ObjectInfo":
        """The object's info with up to ``num_points`` points on its mesh's surface (the vertices, drawn
        at random, when the model has no readable mesh)."""
        surface = surface_points(model, num_points, seed)
        pts = np.asarray(model.points if surface is None else surface, np.float32)
        if len(pts) > num_points:
            pts = pts[np.sort(np.random.default_rng(seed).choice(len(pts), num_points, replace=False))]
        return ObjectInfo(int(model.obj_id), str(model.name), float(model.diameter), bool(model.symmetric), pts,
                          np.asarray(model.symmetries, np.float32).reshape(-1, 4, 4))

    def to_dict(self) -> dict:
        return {"obj_id": self.obj_id, "name": self.name, "diameter": self.diameter, "symmetric": self.symmetric,
                "points": torch.from_numpy(np.ascontiguousarray(self.points, np.float32)),
                "symmetries": torch.from_numpy(np.ascontiguousarray(self.symmetries, np.float32))}

    @staticmethod
    def from_dict(d: dict) -> "ObjectInfo":
        return ObjectInfo(int(d["obj_id"]), str(d["name"]), float(d["diameter"]), bool(d["symmetric"]),
                          d["points"].numpy(), d["symmetries"].numpy())


@dataclass
class Checkpoint:
    """A loaded checkpoint (see the module docstring for the fields)."""

    path: Path
    config: dict
    obj_ids: list[int]
    objects: dict[int, ObjectInfo]
    model_state: dict[str, torch.Tensor]
    epoch: int
    step: int
    metrics: dict[str, float]
    train_state: dict | None
    format_version: int = FORMAT_VERSION
    mpf6d_version: str = __version__

    @property
    def num_classes(self) -> int:
        """Object classes of the network (background excluded)."""
        return len(self.obj_ids)


def strip_prefixes(state_dict: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The state dict without DDP's ``module.`` / torch.compile's ``_orig_mod.`` key prefixes."""
    out = {}
    for k, v in state_dict.items():
        changed = True
        while changed:
            changed = False
            for p in _PREFIXES:
                if k.startswith(p):
                    k, changed = k[len(p):], True
        out[k] = v
    return out


def save_checkpoint(path: str | Path, *, model_state: dict[str, torch.Tensor], config: dict, obj_ids: list[int],
                    objects: list[ObjectInfo], epoch: int, step: int, metrics: dict[str, float] | None = None,
                    train_state: dict | None = None, mpf6d_version: str = __version__) -> Path:
    """Write a checkpoint atomically (temporary file + fsync + ``os.replace``). Returns the path.
    ``mpf6d_version``: the version that trained the weights (a copy keeps its source's)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "mpf6d_version": mpf6d_version,
        "config": config,
        "obj_ids": [int(o) for o in obj_ids],
        "objects": [o.to_dict() for o in objects],
        "model": {k: v.detach().cpu() for k, v in strip_prefixes(model_state).items()},
        "epoch": int(epoch),
        "step": int(step),
        "metrics": {k: float(v) for k, v in (metrics or {}).items()},
        "train_state": train_state,
    }
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


#: what a weights-only copy keeps of ``train_state``: whether the refiner had started (inference skips an
#: untrained one), the training time and the validation history, for model cards
WEIGHTS_ONLY_STATE = ("refining", "refiner_steps", "elapsed_s", "history")


#: model-config keys that only change how the trained weights are used, never what they learnt: a
#: weights-only copy may set them (`mpf6d export --weights-only --set model.KEY=VALUE`)
INFERENCE_KEYS = ("translation_vote", "seg_background_logit_bias", "mask_median_kernel", "mask_dilate_kernel",
                  "mask_min_pixels", "mask_components", "refine_iters_eval", "icp_iters", "icp_max_distance",
                  "icp_trim", "icp_num_points", "icp_starts", "icp_verify_distance", "icp_start_margin",
                  "icp_start_search_iters", "icp_metric", "seg_test_flip", "mask_min_prob", "min_depth_agreement")


def save_weights_only(src: str | Path, dest: str | Path, inference: dict[str, Any] | None = None,
                      models: Mapping[int, ObjectModel] | None = None) -> Path:
    """Copy checkpoint ``src`` to ``dest`` without its optimiser moments and RNG states (about two thirds
    of a ``last.pt``), as a shipped model is committed: the weights, config, objects, step, last
    validation figures, writer's version and :data:`WEIGHTS_ONLY_STATE` stay, so inference, ``mpf6d
    eval`` and ``train --init`` work from it; ``--resume`` needs the run folder's ``last.pt``.
    ``inference``: new values of :data:`INFERENCE_KEYS` for the copy's model config (e.g. a translation
    vote chosen on validation frames after training). ``models``: object models (a dataset's) whose
    points replace the carried ones of the same obj_id (:meth:`ObjectInfo.from_model`: the surface
    points of a checkpoint written before they existed); names, sizes and symmetries stay. Returns
    ``dest`` (which may be ``src``)."""
    ck = load_checkpoint(src)
    objects = [ck.objects[o] for o in ck.obj_ids]
    if models is not None:
        objects = [_points_from(obj, models.get(obj.obj_id), src) for obj in objects]
    config = ck.config
    if inference:
        bad = sorted(set(inference) - set(INFERENCE_KEYS))
        if bad:
            raise ConfigError(f"only inference settings can change in a copy of trained weights "
                              f"({', '.join(INFERENCE_KEYS)}); not {', '.join(bad)}")
        config = {**config, "model": {**config.get("model", {}), **inference}}
        from mpf6d.configtools import from_dict  # checked as a model config would be
        from mpf6d.models.config import ModelConfig

        from_dict(ModelConfig, dict(config["model"]), "model")
    state = None
    if ck.train_state is not None:
        state = {k: ck.train_state[k] for k in WEIGHTS_ONLY_STATE if k in ck.train_state}
        state["weights_only"] = True
    return save_checkpoint(dest, model_state=ck.model_state, config=config, obj_ids=ck.obj_ids,
                           objects=objects, epoch=ck.epoch, step=ck.step,
                           metrics=ck.metrics, train_state=state, mpf6d_version=ck.mpf6d_version)


def _points_from(obj: ObjectInfo, model: ObjectModel | None, src: str | Path) -> ObjectInfo:
    """``obj`` with up to :data:`OBJECT_POINTS` points on ``model``'s surface, checked to be the same object."""
    if model is None:
        raise ConfigError(f"the models given have no obj_id {obj.obj_id} ({obj.name}), which {src} carries")
    if abs(model.diameter - obj.diameter) > 0.02 * obj.diameter:
        raise ConfigError(f"obj_id {obj.obj_id} ({obj.name}) of the models given is not the one {src} was trained "
                          f"on: diameter {model.diameter * 1000:.1f} mm, the checkpoint's {obj.diameter * 1000:.1f} mm")
    points = surface_points(model, OBJECT_POINTS)
    if points is None:  # re-drawing from the vertices would not be what was asked
        raise ConfigError(f"obj_id {obj.obj_id} ({obj.name}): no surface points from its mesh "
                          f"'{model.mesh_path}' (missing, no faces, or its extent matches none of the model's units)")
    return dataclasses.replace(obj, points=points.astype(np.float32))


class CheckpointError(Mpf6dError):
    """A file that is not an mpf6d checkpoint, or one that cannot be read (missing, truncated)."""


_ZIP_MAGIC = b"PK\x03\x04"  # torch.save's format since PyTorch 1.6
_PICKLE_PROTO = 0x80  # first byte of a pickle of protocol ≥ 2
# torch.save's legacy format: a pickle (protocol 2) that starts with torch's magic number
_LEGACY_MAGIC = b"\x8a\x0a" + (0x1950A86A20F9469CFC6C).to_bytes(10, "little")
_NO_OBJECTS = ("mpf6d never unpickles objects, since that can run code from the file (an mpf6d checkpoint is "
               "written by `mpf6d train`)")
_GLOBAL = re.compile(r"GLOBAL (\S+) was not an allowed global")


def _sniff(path: Path) -> str | None:
    """What the file is when it cannot be a torch.save file at all (empty, text, a plain pickle, other
    binary), else None."""
    with open(path, "rb") as f:
        head = f.read(512)
    if not head:
        return "the file is empty"
    if head.startswith(_ZIP_MAGIC) or head[0] == _PICKLE_PROTO and head[2:14] == _LEGACY_MAGIC:
        return None
    if head[0] == _PICKLE_PROTO:
        return f"it is a plain Python pickle, not a file of torch.save; {_NO_OBJECTS}"
    text = head.decode("utf-8", errors="replace")  # (512 bytes may end inside a character)
    if "\x00" in text or sum(c.isprintable() or c.isspace() for c in text) < 0.95 * len(text):
        return f"it is not a PyTorch file (it starts with the bytes {head[:8].hex(' ')})"
    first = text.strip().splitlines()[0][:60] if text.strip() else ""
    return f"it is a text file (it starts with {first!r})"


def _unreadable(e: Exception) -> str:
    """Why ``torch.load(weights_only=True)`` refused a torch/pickle file, in our words: PyTorch's own
    message suggests ``weights_only=False``, which would run whatever code the file holds."""
    text = str(e)
    if isinstance(e, pickle.UnpicklingError) or "weights only" in text.lower():
        m = _GLOBAL.search(text)
        held = f" (e.g. {m.group(1)})" if m else ""
        return (f"not an mpf6d checkpoint: it holds pickled Python objects{held}, not only tensors, numbers "
                f"and strings; {_NO_OBJECTS}")
    first = re.split(r"(?<=\.)\s", text.strip())[0][:200] if text.strip() else type(e).__name__
    if "weights_only" in first:  # never pass on a hint to load unsafely
        first = type(e).__name__
    return f"not a readable mpf6d checkpoint: the file is truncated or corrupt ({first})"


def _describe(d: Any) -> str:
    """What a loaded object that is not a checkpoint holds."""
    if isinstance(d, torch.Tensor):
        return f"it holds a single tensor of shape {tuple(d.shape)}"
    if isinstance(d, dict):
        keys = [str(k) for k in list(d)[:3]]
        if d and all(isinstance(v, torch.Tensor) for v in d.values()):
            return (f"it holds a bare state_dict of {len(d)} tensor{'s' if len(d) > 1 else ''} (e.g. "
                    f"{', '.join(keys)}), without the config and objects that a checkpoint of `mpf6d train` carries")
        more = ", ..." if len(d) > 3 else ""
        return f"it holds a dict (keys {', '.join(keys) or 'none'}{more}) without the entry 'format: {FORMAT}'"
    return f"it holds a {type(d).__name__}"


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> Checkpoint:
    """Read a checkpoint with ``torch.load(weights_only=True)``.

    Raises:
        CheckpointError: the file is missing or not an mpf6d checkpoint (the message says what it is:
            text, another binary, pickled objects, a bare state_dict ...), or truncated.
        Mpf6dError: a checkpoint of a newer format.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError("checkpoint not found", path)
    sniffed = _sniff(path)
    if sniffed is not None:
        raise CheckpointError(f"not an mpf6d checkpoint: {sniffed}", path)
    try:
        with warnings.catch_warnings():  # (a plain pickle of protocol 4/5 makes torch warn before refusing it)
            warnings.filterwarnings("ignore", message="Detected pickle protocol")
            d = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # noqa: BLE001 - whatever fails to parse, the file is at fault
        raise CheckpointError(_unreadable(e), path) from None
    if not isinstance(d, dict) or d.get("format") != FORMAT:
        raise CheckpointError(f"not an mpf6d checkpoint: {_describe(d)}", path)
    version = int(d.get("format_version", -1))
    if version > FORMAT_VERSION:
        raise Mpf6dError(f"checkpoint format version {version} is newer than this mpf6d supports "
                         f"({FORMAT_VERSION}); upgrade mpf6d", path)
    objects = {int(o["obj_id"]): ObjectInfo.from_dict(o) for o in d["objects"]}
    return Checkpoint(path=path, config=d["config"], obj_ids=[int(o) for o in d["obj_ids"]], objects=objects,
                      model_state=strip_prefixes(d["model"]), epoch=int(d["epoch"]), step=int(d["step"]),
                      metrics=dict(d.get("metrics") or {}), train_state=d.get("train_state"),
                      format_version=version, mpf6d_version=str(d.get("mpf6d_version", "?")))


def refiner_trained(ckpt: Checkpoint) -> bool:
    """Whether the run that wrote checkpoint ``ckpt`` had trained its refiner by then: its training state
    counts refiner steps (``refiner_steps`` > 0; a refiner started by the very validation before the
    checkpoint has none, so its random weights are not applied), or, for a run written before that count,
    says the refiner had started (``refining``); else its last validation ran refined (``val/refined``;
    a ``last.pt`` written before the first validation has none yet). A checkpoint without any such record
    (not written by ``mpf6d train``) counts as trained."""
    state = ckpt.train_state or {}
    if "refiner_steps" in state:
        return int(state["refiner_steps"]) > 0
    if "refining" in state:
        return bool(state["refining"])
    refined = (ckpt.metrics or {}).get("val/refined")
    return refined is None or float(refined) > 0


def load_model(path: str | Path, device: str | torch.device = "cpu") -> tuple[torch.nn.Module, Checkpoint]:
    """Build the network of a checkpoint, load its weights, put it in eval mode on ``device``.

    Returns ``(model, checkpoint)``; ``checkpoint.obj_ids[k]`` is the obj_id of class k+1.
    """
    from mpf6d.configtools import from_dict  # the models package is only needed here
    from mpf6d.models import build_model
    from mpf6d.models.config import ModelConfig

    ckpt = load_checkpoint(path)
    try:
        mcfg = from_dict(ModelConfig, dict(ckpt.config.get("model", {})), "model")
    except ConfigError as e:
        raise ConfigError(f"{e} (model config stored in the checkpoint)", ckpt.path) from None
    model = build_model(mcfg, num_classes=ckpt.num_classes)
    missing, unexpected = model.load_state_dict(ckpt.model_state, strict=False)
    if missing or unexpected:
        raise ConfigError(f"weights do not fit the network of its config ({len(missing)} missing, e.g. "
                          f"{missing[:2]}; {len(unexpected)} unexpected, e.g. {unexpected[:2]})", ckpt.path)
    return model.to(device).eval(), ckpt
