"""What inference changes of a trained model's own settings: :class:`InferenceSettings`.

A checkpoint (or an exported bundle, or a config) carries its inference settings in its model config: the
keys of :data:`~mpf6d.checkpoint.INFERENCE_KEYS`, which change how the trained weights are used, never what
they learnt (refiner iterations, the depth refinement, the segmentation's test-time flip, the mask
post-processing and hypotheses, the translation vote). An :class:`InferenceSettings` holds new values for
some of them; ``None`` (or a key left out) keeps the model's own. The estimator takes one
(:meth:`Estimator.from_checkpoint <mpf6d.inference.Estimator.from_checkpoint>`, ``from_onnx``, ``from_model``,
:meth:`~mpf6d.inference.Estimator.apply`) and reports the settings it runs with as one
(:attr:`Estimator.settings <mpf6d.inference.Estimator.settings>`, every value filled in), so that what
``mpf6d eval`` scored, ``mpf6d predict`` wrote and ``mpf6d bench`` timed can be compared setting by setting.

The settings an :class:`~mpf6d.inference.Estimator` exposes as attributes (``est.icp_iters`` …) are fields;
the others are ``model`` (``{"translation_vote": "median"}``). A ``model`` entry of a field's key is moved
to the field (``model={"icp_iters": 3}`` is ``icp_iters=3``; ``refine_iters_eval`` is ``refine_iters``), so
one setting has one spelling.
"""
from __future__ import annotations

import dataclasses
import numbers
import typing
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from mpf6d.checkpoint import INFERENCE_KEYS
from mpf6d.errors import ConfigError, Mpf6dError
from mpf6d.geometry.icp import ICP_METRICS
from mpf6d.geometry.multi_start_icp import START_SETS
from mpf6d.models.config import ModelConfig

#: field of :class:`InferenceSettings` → the model-config key it sets
FIELD_KEYS = {"refine_iters": "refine_iters_eval", "icp_iters": "icp_iters", "icp_num_points": "icp_num_points",
              "icp_starts": "icp_starts", "icp_start_margin": "icp_start_margin", "icp_metric": "icp_metric",
              "seg_test_flip": "seg_test_flip", "mask_components": "mask_components"}
#: the inference keys without a field: :attr:`InferenceSettings.model`'s
MODEL_KEYS = tuple(k for k in INFERENCE_KEYS if k not in FIELD_KEYS.values())
#: inference keys an exported ONNX bundle has in its graphs (the segmentation's flip and background bias,
#: the heads' translation vote): a bundle runs with its own
GRAPH_KEYS = ("seg_test_flip", "seg_background_logit_bias", "translation_vote")


def one_of(value: str, choices: Iterable[str], what: str) -> str:
    choices = tuple(choices)
    if value not in choices:
        raise Mpf6dError(f"unknown {what} {value!r}: one of {', '.join(choices)}")
    return value


def _number(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def start_margin(value: float) -> float:
    if not _number(value) or not 0.0 <= float(value) < 2.0:  # as model.icp_start_margin (agreements: [-1, 1])
        raise Mpf6dError(f"icp_start_margin must be in [0, 2) (a share of the model points), got {value!r}")
    return float(value)


def mask_components(value: int) -> int:
    if not _number(value) or int(value) != value or value < 1:
        raise Mpf6dError(f"mask_components must be an integer ≥ 1 (1: the largest component), got {value!r}")
    return int(value)


def _count(name: str) -> typing.Callable[[Any], int]:
    def check(value: Any) -> int:
        if not _number(value) or int(value) != value or value < 0:
            raise Mpf6dError(f"{name} must be an integer ≥ 0, got {value!r}")
        return int(value)

    return check


def _flag(value: Any) -> bool:
    if not isinstance(value, bool):
        raise Mpf6dError(f"seg_test_flip must be true or false, got {value!r}")
    return value


#: field → its check (returns the value to keep or raises :class:`~mpf6d.errors.Mpf6dError`)
CHECKS: dict[str, typing.Callable[[Any], Any]] = {
    "refine_iters": _count("refine_iters"), "icp_iters": _count("icp_iters"),
    "icp_num_points": _count("icp_num_points"),
    "icp_starts": lambda v: one_of(v, START_SETS, "ICP start set"), "icp_start_margin": start_margin,
    "icp_metric": lambda v: one_of(v, ICP_METRICS, "ICP metric"), "seg_test_flip": _flag,
    "mask_components": mask_components,
}


@dataclass(frozen=True)
class InferenceSettings:
    """New values of a model's inference settings (see the module docstring); ``None``: the model's own.

    Attributes:
        refine_iters: refiner iterations (``model.refine_iters_eval``; given, it also runs a refiner that
            was never trained, which the estimator otherwise skips).
        icp_iters, icp_num_points, icp_starts, icp_start_margin, icp_metric: the depth refinement
            (``model.icp_*``; the :class:`~mpf6d.inference.Estimator` attributes of the same names).
        seg_test_flip: the segmentation's test-time flip (``model.seg_test_flip``).
        mask_components: pose hypotheses per class (``model.mask_components``).
        model: the other inference keys (:data:`MODEL_KEYS`: ``translation_vote``, ``mask_min_pixels``,
            ``icp_trim`` …) → value, checked as a model config checks them when applied.

    Raises :class:`~mpf6d.errors.Mpf6dError` for a value out of range, a key that is not an inference
    setting (what the weights learnt cannot change at inference), or one setting given twice.
    """

    refine_iters: int | None = None
    icp_iters: int | None = None
    icp_num_points: int | None = None
    icp_starts: str | None = None
    icp_start_margin: float | None = None
    icp_metric: str | None = None
    seg_test_flip: bool | None = None
    mask_components: int | None = None
    model: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        hints = typing.get_type_hints(ModelConfig)
        key_field = {k: f for f, k in FIELD_KEYS.items()}
        rest: dict[str, Any] = {}
        for key, value in dict(self.model).items():
            if key not in INFERENCE_KEYS:
                raise Mpf6dError(f"model.{key} is not an inference setting (it is what the weights were trained "
                                 f"with); the inference settings: {', '.join(INFERENCE_KEYS)}")
            try:  # a YAML scalar of the command line: the config's type (a list → tuple, "1e-4" → float)
                value = _coerce(hints[key], value, f"model.{key}")
            except ConfigError as e:
                raise Mpf6dError(str(e)) from None
            name = key_field.get(key)
            if name is None:
                rest[key] = value
                continue
            given = getattr(self, name)
            if given is not None and given != value:
                raise Mpf6dError(f"{name} given twice ({given!r}, and model.{key}={value!r}): keep one")
            object.__setattr__(self, name, value)
        object.__setattr__(self, "model", dict(sorted(rest.items())))
        for name, check in CHECKS.items():
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, check(value))

    def to_dict(self) -> dict[str, Any]:
        """Every field (``None`` where not set) and the ``model`` keys, flat (JSON-ready; an
        :attr:`Estimator.settings <mpf6d.inference.Estimator.settings>` has every value)."""
        out = {f: getattr(self, f) for f in FIELD_KEYS}
        out.update(self.model)
        return _plain(out)

    def model_overrides(self) -> dict[str, Any]:
        """The model-config keys these settings change → value. Not ``refine_iters``: that is the estimator's
        count (``model.refine_iters_eval`` is only its default, and a refiner never trained runs 0 unless
        asked), so a network's config keeps its ``refine_iters_eval``."""
        out = {FIELD_KEYS[f]: getattr(self, f) for f in FIELD_KEYS
               if f != "refine_iters" and getattr(self, f) is not None}
        out.update(self.model)
        return out

    def apply_to(self, cfg: ModelConfig) -> ModelConfig:
        """``cfg`` with these settings, checked as a model config is (:class:`ConfigError` naming the key)."""
        changes = self.model_overrides()
        if not changes:
            return cfg
        try:
            return dataclasses.replace(cfg, **changes)
        except ConfigError as e:
            raise ConfigError(f"inference settings: {e}") from None

    def check_graphs(self, cfg: ModelConfig, where: object) -> None:
        """Refuse a change of :data:`GRAPH_KEYS` from ``cfg`` (an exported bundle's): its graphs have them."""
        for key in GRAPH_KEYS:
            new = self.model_overrides().get(key)
            old = getattr(cfg, key)
            if new is not None and new != old:
                value = str(new).lower() if isinstance(new, bool) else new
                raise Mpf6dError(f"the ONNX bundle {where} was exported with model.{key}={old!r} in its graphs; "
                                 f"for {new!r}, export a copy made with `mpf6d export --weights-only --set "
                                 f"model.{key}={value}` (and export that), or run the checkpoint on the torch "
                                 "backend (no bundle)")


def _coerce(tp: Any, value: Any, where: str) -> Any:
    from mpf6d.configtools import _coerce as coerce

    return coerce(tp, value, where)


def _plain(d: dict[str, Any]) -> dict[str, Any]:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}
