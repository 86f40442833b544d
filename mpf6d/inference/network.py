"""A trained network from a checkpoint: its model config checked, its weights checked and loaded.

Shared by the estimator (:mod:`mpf6d.inference.estimator`) and the ONNX export
(:mod:`mpf6d.inference.export`), which both start from a checkpoint; neither imports the other for it.
"""
from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from torch import Tensor, nn

from mpf6d import __version__
from mpf6d.errors import ConfigError
from mpf6d.models.config import ModelConfig, resolve_background_bias


def model_config_of(config: dict, where: Path, written_by: str) -> ModelConfig:
    from mpf6d.configtools import from_dict

    try:
        mcfg = from_dict(ModelConfig, dict(config.get("model", {})), "model")
        return resolve_background_bias(mcfg, float(config.get("train", {}).get("seg_background_weight", 1.0)))
    except ConfigError as e:
        note = "" if written_by == __version__ else f" (written by mpf6d {written_by}; this is mpf6d {__version__})"
        raise ConfigError(f"its model config does not fit this mpf6d: {e}{note}", where) from None


def check_weights(model: nn.Module, state: Mapping[str, Tensor], where: Path, cfg_name: str, written_by: str) -> None:
    """Raise :class:`ConfigError` naming the first tensors that do not fit ``model``."""
    own = model.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    shapes = [f"{k} {tuple(state[k].shape)} vs {tuple(v.shape)}" for k, v in own.items()
              if k in state and tuple(state[k].shape) != tuple(v.shape)]
    if not (missing or unexpected or shapes):
        return
    parts = []
    if shapes:
        parts.append(f"{len(shapes)} tensors of another shape (checkpoint vs network), e.g. {'; '.join(shapes[:2])}")
    if missing:
        parts.append(f"{len(missing)} missing, e.g. {', '.join(missing[:2])}")
    if unexpected:
        parts.append(f"{len(unexpected)} unexpected, e.g. {', '.join(unexpected[:2])}")
    version = f"written by mpf6d {written_by}, this is mpf6d {__version__}"
    raise ConfigError(f"weights do not fit the network of its config '{cfg_name}' ({version}): " + "; ".join(parts),
                      where)


def load_network(path: str | Path, expect_config: dict | None = None, settings: Any = None) -> tuple[nn.Module, Any]:
    """The network of a checkpoint (any architecture, eval mode, CPU) and the loaded checkpoint.

    ``settings``: an :class:`~mpf6d.inference.settings.InferenceSettings` the network is built with (its
    model config is the checkpoint's with them; the checkpoint itself is returned as read).

    Raises :class:`ConfigError` naming what differs when the model config or the weights do not fit
    this version of mpf6d, or when ``expect_config`` differs from the checkpoint's config.
    """
    from mpf6d.checkpoint import load_checkpoint
    from mpf6d.config import check_config  # the experiment config: only to compare with one
    from mpf6d.models import build_model

    ckpt = load_checkpoint(path)
    if expect_config is not None:
        check_config(ckpt, expect_config)
    mcfg = model_config_of(ckpt.config, ckpt.path, ckpt.mpf6d_version)
    if settings is not None:
        mcfg = settings.apply_to(mcfg)
    if ckpt.num_classes < 1:
        raise ConfigError("checkpoint lists no objects (obj_ids is empty)", ckpt.path)
    model = build_model(mcfg, ckpt.num_classes)
    check_weights(model, ckpt.model_state, ckpt.path, str(ckpt.config.get("name", "?")), ckpt.mpf6d_version)
    model.load_state_dict(ckpt.model_state)
    return model.eval(), ckpt
