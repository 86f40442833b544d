"""Experiment configs: ``name``, ``objects``, ``model:`` and ``train:``, with ``base:`` inheritance.

A config is named (``small`` → ``mpf6d/configs/small.yaml``, shipped with the package), a YAML path, or a
checkpoint (``.pt``), whose stored config is the one its last training ran with (plus any inference setting a
weights-only copy changed): a shipped model's recipe, to fine-tune with or to start from.
``base: NAME_OR_PATH`` inherits another config (a relative path is relative to the file that names it);
the child's keys win, nested sections merge. Command-line overrides (``train.lr=5e-5``) are applied last.
Every key must exist in the dataclasses: a typo is a :class:`ConfigError`, never silently ignored.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING

import yaml

from mpf6d.configtools import from_dict, merge, parse_overrides, read_yaml, to_dict
from mpf6d.errors import ConfigError
from mpf6d.models.config import ModelConfig, resolve_background_bias
from mpf6d.training.config import TrainConfig

if TYPE_CHECKING:
    from mpf6d.checkpoint import Checkpoint


@dataclass
class ExperimentConfig:
    """Everything that defines a training run.

    Attributes:
        name: the config's name (the shipped file's stem unless the YAML says otherwise).
        objects: dataset obj_ids the network knows, in class order (class k+1 = objects[k]); empty =
            take the training dataset's objects (sorted) when training starts.
        model: network architecture.
        train: training schedule and knobs.
    """

    name: str = "custom"
    objects: list[int] = field(default_factory=list)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)


CHECKPOINT_SUFFIXES = (".pt", ".pth")  # a config path with these suffixes is read from the checkpoint


def configs_dir() -> Path:
    """Folder of the shipped configs (``mpf6d/configs``)."""
    return Path(str(resources.files("mpf6d") / "configs"))


def available_configs() -> list[str]:
    """Names of the shipped configs."""
    return sorted(p.stem for p in configs_dir().glob("*.yaml"))


def _locate(name_or_path: str | Path, relative_to: Path | None = None) -> Path:
    """The file (YAML, or a checkpoint) of a config name or path."""
    text = str(name_or_path)
    candidates = []
    if text.lower().endswith((".yaml", ".yml", *CHECKPOINT_SUFFIXES)) or "/" in text or Path(text).is_file():
        p = Path(text).expanduser()
        if not p.is_absolute() and relative_to is not None:
            candidates.append(relative_to / p)
        candidates.append(p)
    else:
        candidates.append(configs_dir() / f"{text}.yaml")
    for c in candidates:
        if c.is_file():
            return c
    known = ", ".join(available_configs()) or "none"
    raise ConfigError(f"config '{text}' not found (shipped configs: {known}; or give a YAML path or a checkpoint)")


def _resolve_file(path: Path, chain: tuple[Path, ...] = ()) -> dict:
    """The merged dict of ``path`` and its ``base:`` ancestors (``base`` removed)."""
    path = path.resolve()
    if path in chain:
        cycle = " -> ".join(p.name for p in (*chain, path))
        raise ConfigError(f"config inheritance cycle: {cycle}", path)
    data = _read_checkpoint_config(path) if path.suffix.lower() in CHECKPOINT_SUFFIXES else read_yaml(path)
    base = data.pop("base", None)
    if base is None:
        return data
    if not isinstance(base, str):
        raise ConfigError(f"'base' must be a config name or path, got {base!r}", path)
    parent = _resolve_file(_locate(base, path.parent), (*chain, path))
    parent.pop("name", None)
    return merge(parent, data)


def _read_checkpoint_config(path: Path) -> dict:
    """The resolved config a checkpoint was trained with (its ``config`` entry)."""
    from mpf6d.checkpoint import load_checkpoint  # torch: only when a checkpoint is named

    config = load_checkpoint(path).config  # a file that is not a checkpoint: CheckpointError says what it is
    if not isinstance(config, dict):
        raise ConfigError("the checkpoint stores no config", path)
    return copy.deepcopy(config)


def config_from_dict(data: dict, source: str = "config") -> ExperimentConfig:
    """Build an :class:`ExperimentConfig` from a resolved dict (e.g. the one saved in a checkpoint)."""
    data = dict(data)
    data.pop("base", None)
    try:
        cfg = from_dict(ExperimentConfig, data, "config")
        # the segmentation's label bias follows from the training's background weight (one source)
        cfg.model = resolve_background_bias(cfg.model, cfg.train.seg_background_weight)
        return cfg
    except ConfigError as e:
        raise ConfigError(f"{e} (in {source})") from None


def load_config(name_or_path: str | Path, overrides: list[str] | None = None) -> ExperimentConfig:
    """Load a shipped config by name, a YAML file or a checkpoint's config, resolving ``base:``, then apply
    ``key=value`` overrides.

    Args:
        name_or_path: ``"small"``, ``"paper"``, ..., a path to a YAML file, or a checkpoint (``.pt``: its
            stored config).
        overrides: dotted overrides such as ``["train.lr=5e-5", "objects=[1,2]"]``.

    Raises:
        ConfigError: missing file, malformed YAML, inheritance cycle, unknown key or wrong type (the
            message names the key and the file or override it came from).
        CheckpointError: a ``.pt`` that is not an mpf6d checkpoint (the message says what it is).
    """
    path = _locate(name_or_path)
    data = _resolve_file(path)
    data.setdefault("name", path.stem)
    source = str(path)
    if overrides:
        data = merge(data, parse_overrides(list(overrides)))
        source += " with overrides " + " ".join(overrides)
    return config_from_dict(data, source)


def with_defaults(config: dict) -> dict:
    """A stored config (a checkpoint's, a run's) with the fields added to the configs since it was written at
    their defaults (which keep the old behaviour), so that comparing it with today's does not see them as
    changes; as written when it no longer parses."""
    try:
        return config_to_dict(config_from_dict(config, "the stored config"))
    except ConfigError:
        return config


def config_to_dict(cfg: ExperimentConfig) -> dict:
    """The resolved config as a plain dict (what run folders and checkpoints store)."""
    return to_dict(cfg)


def save_config(cfg: ExperimentConfig, path: str | Path) -> None:
    """Write the resolved config as YAML (loadable again with :func:`load_config`)."""
    Path(path).write_text(yaml.safe_dump(config_to_dict(cfg), sort_keys=False))


def config_differences(a: dict, b: dict, prefix: str = "") -> list[tuple[str, object, object]]:
    """Dotted keys where two resolved config dicts differ, as ``(key, value_in_a, value_in_b)``."""
    out = []
    for k in sorted(set(a) | set(b), key=str):
        key = f"{prefix}{k}"
        va, vb = a.get(k, "<absent>"), b.get(k, "<absent>")
        if isinstance(va, dict) and isinstance(vb, dict):
            out.extend(config_differences(va, vb, key + "."))
        elif va != vb:
            out.append((key, va, vb))
    return out


def config_mismatch(expected: dict, actual: dict, ignore: tuple[str, ...] = ()) -> list[str]:
    """Human-readable differences ``key: a -> b`` between two resolved config dicts (dotted keys;
    a key equal to or under an entry of ``ignore`` is skipped)."""
    return [f"{key}: {a!r} -> {b!r}" for key, a, b in config_differences(expected, actual)
            if not any(key == i or key.startswith(i + ".") for i in ignore)]


def check_config(ckpt: Checkpoint, config: dict, ignore: tuple[str, ...] = ()) -> None:
    """Raise :class:`ConfigError` naming every key where ``config`` differs from the checkpoint's (keys added
    to the configs since either was written compare at their defaults, as ``--resume`` compares them)."""
    diffs = config_mismatch(with_defaults(ckpt.config), with_defaults(config), ignore)
    if diffs:
        shown = "; ".join(diffs[:5]) + (f"; and {len(diffs) - 5} more" if len(diffs) > 5 else "")
        raise ConfigError(f"config differs from the checkpoint's (checkpoint -> now): {shown}", ckpt.path)
