"""The inference flags of ``mpf6d eval``, ``mpf6d predict`` and ``mpf6d bench``, defined once.

:func:`add_inference_args` adds them to a subcommand's parser; :func:`settings_from_args` turns the parsed
flags into the :class:`~mpf6d.inference.settings.InferenceSettings` the estimator takes, and
:func:`runtime_from_args` into where and how the network runs; :func:`estimator_from_args` builds the
checkpoint's estimator from both. The three commands build it alike, so ``mpf6d bench --checkpoint C
--icp-starts none`` times the estimator that ``mpf6d eval --checkpoint C --icp-starts none`` scores (and
each names the settings: metrics.json's ``estimator``, bench's ``settings``).

Runtime: ``--device``, ``--backend``, ``--onnx``, ``--threads``, ``--memory-format``. Inference settings
(default: the checkpoint's own model config): ``--refine-iters``, ``--icp-iters``, ``--icp-points``,
``--icp-starts``, ``--icp-start-margin``, ``--icp-metric``, ``--seg-flip`` / ``--no-seg-flip``,
``--mask-components``, and ``--set model.KEY=VALUE`` for any inference key
(:data:`~mpf6d.checkpoint.INFERENCE_KEYS`; with ``bench --config``: any config key, the random-weight
network is built with it).

Refused, with what to change (:class:`~mpf6d.errors.Mpf6dError`): a flag and a ``--set`` of the same
setting with different values; with a checkpoint, ``--set`` of anything but an inference setting (what
the weights learnt stays); ``--onnx`` with ``--backend torch``; ``--memory-format`` other than auto on
onnxruntime (``--backend onnxruntime`` or ``--onnx``); with an exported bundle, a setting that its graphs
hold (``model.seg_test_flip``, ``model.translation_vote``, ``model.seg_background_logit_bias``) set to
another value; with ``bench --config``, ``--onnx``.
"""
from __future__ import annotations

import argparse
from typing import TYPE_CHECKING, Any

from mpf6d.errors import Mpf6dError
from mpf6d.geometry.icp import ICP_METRICS
from mpf6d.geometry.multi_start_icp import START_SETS, describe_start_sets

if TYPE_CHECKING:
    from mpf6d.inference.estimator import Estimator
    from mpf6d.inference.settings import InferenceSettings

#: each setting's flag: InferenceSettings field → (its flag, the args attribute)
FLAGS = {"refine_iters": ("--refine-iters", "refine_iters"), "icp_iters": ("--icp-iters", "icp_iters"),
         "icp_num_points": ("--icp-points", "icp_points"), "icp_starts": ("--icp-starts", "icp_starts"),
         "icp_start_margin": ("--icp-start-margin", "icp_start_margin"),
         "icp_metric": ("--icp-metric", "icp_metric"), "seg_test_flip": ("--seg-flip", "seg_flip"),
         "mask_components": ("--mask-components", "mask_components")}
MEMORY_FORMATS = {"auto": None, "channels_last": True, "contiguous": False}


def add_inference_args(p: argparse.ArgumentParser) -> None:
    """Add the runtime and inference-setting flags (the module docstring) to ``p``."""
    run = p.add_argument_group("runtime (where and how the network runs)")
    run.add_argument("--device", default=None, help="torch device (default: cuda when available, else cpu)")
    run.add_argument("--backend", default=None, choices=("torch", "onnxruntime"),
                     help="execution backend (default: onnxruntime with --onnx, else torch)")
    run.add_argument("--onnx", default=None,
                     help="exported bundle (model.json from `mpf6d export`) of the checkpoint: runs on onnxruntime")
    run.add_argument("--threads", type=int, default=None,
                     help="CPU threads (torch.set_num_threads and onnxruntime's; default: torch's)")
    run.add_argument("--memory-format", default="auto", choices=tuple(MEMORY_FORMATS),
                     help="the torch backend's memory format (auto: channels-last on CPU; same results within "
                          "float rounding); onnxruntime lays out its own (channels_last / contiguous are refused "
                          "with --backend onnxruntime or --onnx)")
    s = p.add_argument_group("inference settings (default: the model config's own: the checkpoint's, or bench "
                             "--config's)")
    s.add_argument("--refine-iters", type=int, default=None, metavar="N",
                   help="refiner iterations (default: the checkpoint's model.refine_iters_eval; 0 when its refiner "
                        "was never trained; DenseFusion's paper used 4 on LineMOD, 2 on YCB-Video)")
    s.add_argument("--icp-iters", type=int, default=None, metavar="N",
                   help="depth-refinement (ICP) iterations after the network (default: the checkpoint's "
                        "model.icp_iters; 0: the network's own poses)")
    s.add_argument("--icp-points", type=int, default=None, metavar="N",
                   help="observed points per object the depth refinement registers (default: the checkpoint's "
                        "model.icp_num_points; 0: the network's own num_points)")
    s.add_argument("--icp-starts", choices=START_SETS, default=None,
                   help="the depth refinement from several rotations per object, the result the depth image "
                        f"agrees with kept; the sets and their starts: {describe_start_sets()} "
                        "(default: the checkpoint's model.icp_starts; K times the refinement's time)")
    s.add_argument("--icp-start-margin", type=float, default=None, metavar="SHARE",
                   help="when a start set other than none is in use (--icp-starts or the checkpoint's "
                        "model.icp_starts): another start replaces the network's only when the depth agrees with "
                        "it better by more than this share of the model points, 0 <= SHARE < 2 (default: the "
                        "checkpoint's model.icp_start_margin; 0: the best agreement wins)")
    s.add_argument("--icp-metric", choices=ICP_METRICS, default=None,
                   help="what each ICP iteration minimises: point (point-to-point distances) or plane "
                        "(point-to-plane, normals from the model points) (default: the checkpoint's "
                        "model.icp_metric)")
    s.add_argument("--seg-flip", action=argparse.BooleanOptionalAction, default=None,
                   help="segment the mirrored frame too and average the logits (test-time flip; default: the "
                        "checkpoint's model.seg_test_flip; twice the segmentation's time)")
    s.add_argument("--mask-components", type=int, default=None, metavar="K",
                   help="pose each class's K largest predicted-mask components and keep the one of highest "
                        "confidence x class probability (default: the checkpoint's model.mask_components; "
                        "1: the largest, as the paper; up to K times the pose network's time)")
    from mpf6d.checkpoint import INFERENCE_KEYS

    s.add_argument("--set", dest="overrides", nargs="+", action="extend", default=[], metavar="model.KEY=VALUE",
                   help="other inference settings of the checkpoint's model config: "
                        f"{', '.join(INFERENCE_KEYS)} (what the weights learnt cannot change; a flag above and "
                        "--set of its key must agree; an --onnx bundle keeps the model.seg_test_flip, "
                        "model.translation_vote and model.seg_background_logit_bias of its graphs); `bench "
                        "--config`: any config key (the random-weight network is built with it)")


def settings_from_args(args: argparse.Namespace) -> InferenceSettings:
    """The :class:`~mpf6d.inference.settings.InferenceSettings` of the flags (and, for a checkpoint, of
    ``--set``; ``bench --config``'s ``--set`` builds the config instead): a one-line error naming the flag
    for a value out of range or a flag and a ``--set`` that disagree."""
    from mpf6d.configtools import parse_overrides
    from mpf6d.inference.settings import FIELD_KEYS, InferenceSettings

    for flag, value in (("--refine-iters", args.refine_iters), ("--icp-iters", args.icp_iters),
                        ("--icp-points", args.icp_points)):
        if value is not None and value < 0:
            raise Mpf6dError(f"{flag} must be ≥ 0, got {value}")
    given = {field: getattr(args, attr) for field, (_, attr) in FLAGS.items() if getattr(args, attr) is not None}
    sets = parse_overrides(list(args.overrides)) if args.overrides else {}
    model = sets.get("model", {})
    for field, value in given.items():
        key = FIELD_KEYS[field]
        if key in model and model[key] != value:
            flag = FLAGS[field][0]
            shown = ("--seg-flip" if value else "--no-seg-flip") if field == "seg_test_flip" else f"{flag} {value}"
            raise Mpf6dError(f"{shown} and --set model.{key}={model[key]} disagree: keep one")
    if getattr(args, "config", None):  # bench --config: its --set builds the config (any key)
        return InferenceSettings(**given)
    other = sorted(k for k in sets if k != "model")
    if other or not isinstance(model, dict):
        what = f"{other[0]}.*" if other else "model=..."
        raise Mpf6dError(f"with a checkpoint, --set takes model.KEY=VALUE inference settings only, not {what} "
                         "(the checkpoint's training config stays); `mpf6d bench --config` takes any config key")
    return InferenceSettings(**given, model=model)


def runtime_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """Where and how the network runs: the ``device``, ``backend``, ``onnx``, ``threads`` and
    ``channels_last`` keyword arguments of :meth:`Estimator.from_checkpoint
    <mpf6d.inference.Estimator.from_checkpoint>` (checked: a one-line error naming the flags)."""
    if args.threads is not None and args.threads < 1:
        raise Mpf6dError(f"--threads must be ≥ 1, got {args.threads}")
    backend = args.backend or ("onnxruntime" if args.onnx else "torch")
    if args.onnx and backend == "torch":
        raise Mpf6dError(f"the ONNX bundle {args.onnx} runs on the onnxruntime backend, not torch: drop --onnx or "
                         "--backend torch")
    channels_last = MEMORY_FORMATS[args.memory_format]
    if channels_last is not None and backend != "torch":
        how = "--onnx" if args.onnx else "--backend onnxruntime"
        raise Mpf6dError(f"--memory-format {args.memory_format} is the torch backend's; onnxruntime ({how}) lays "
                         "out its graphs itself: drop --memory-format, or run on --backend torch")
    return {"device": args.device, "backend": args.backend, "onnx": args.onnx, "threads": args.threads,
            "channels_last": channels_last}


def set_threads(args: argparse.Namespace) -> None:
    """``--threads``: torch's thread count too (before a network loads)."""
    if args.threads is not None:
        import torch

        torch.set_num_threads(args.threads)


def estimator_from_args(args: argparse.Namespace) -> Estimator:
    """The Estimator of ``args.checkpoint`` with the flags of :func:`add_inference_args` (``--threads`` also
    sets torch's thread count before it loads)."""
    from mpf6d.inference import Estimator

    settings = settings_from_args(args)
    runtime = runtime_from_args(args)
    set_threads(args)
    return Estimator.from_checkpoint(args.checkpoint, **runtime, settings=settings)


def apply_inference_args(est: Estimator, args: argparse.Namespace) -> None:
    """Apply the inference-setting flags given to an estimator already built (:meth:`Estimator.apply
    <mpf6d.inference.Estimator.apply>`; flags not given leave it as it is)."""
    est.apply(settings_from_args(args))
