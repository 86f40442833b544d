"""The inference options that ``mpf6d eval`` and ``mpf6d predict`` share: where and how the network runs
(``--device``, ``--backend``, ``--onnx``, ``--refine-iters``, ``--threads``: :func:`add_runtime_args`,
:func:`estimator_from_args`), the depth refinement (``--icp-iters``,
``--icp-points``, ``--icp-starts``, ``--icp-start-margin``, ``--icp-metric``), the segmentation's test-time flip
(``--seg-flip`` / ``--no-seg-flip``) and the mask hypotheses (``--mask-components``); defaults from the checkpoint's
``model.icp_iters`` / ``model.icp_num_points`` / ``model.icp_starts`` / ``model.icp_start_margin`` /
``model.icp_metric`` / ``model.seg_test_flip`` / ``model.mask_components``."""
from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from mpf6d.errors import Mpf6dError
from mpf6d.geometry.icp import ICP_METRICS
from mpf6d.geometry.multi_start_icp import START_SETS, describe_start_sets

if TYPE_CHECKING:
    from mpf6d.inference.estimator import Estimator


def add_runtime_args(p: argparse.ArgumentParser) -> None:
    """``--device``, ``--backend``, ``--onnx``, ``--refine-iters``, ``--threads``: what
    :func:`estimator_from_args` builds the Estimator with."""
    p.add_argument("--device", default=None, help="torch device (default: cuda when available, else cpu)")
    p.add_argument("--backend", default=None, choices=("torch", "onnxruntime"),
                   help="execution backend (default: onnxruntime with --onnx, else torch)")
    p.add_argument("--onnx", default=None, help="exported bundle (model.json from `mpf6d export`): runs on "
                                                "onnxruntime")
    p.add_argument("--refine-iters", type=int, default=None,
                   help="refiner iterations (default: the checkpoint's model.refine_iters_eval; 0 when its refiner was "
                        "never trained; DenseFusion's paper used 4 on LineMOD, 2 on YCB-Video)")
    p.add_argument("--threads", type=int, default=None, help="CPU threads (default: torch's)")


def estimator_from_args(args: argparse.Namespace) -> Estimator:
    """The Estimator of ``args.checkpoint`` with :func:`add_runtime_args`' and :func:`add_inference_args`'
    options applied (``--threads`` also sets torch's thread count before it loads)."""
    from mpf6d.inference import Estimator

    from mpf6d.errors import Mpf6dError

    if args.threads is not None:
        import torch

        if args.threads < 1:
            raise Mpf6dError(f"--threads must be >= 1, got {args.threads}")
        torch.set_num_threads(args.threads)
    est = Estimator.from_checkpoint(args.checkpoint, device=args.device, backend=args.backend,
                                    refine_iters=args.refine_iters, onnx=args.onnx, threads=args.threads)
    apply_inference_args(est, args)
    return est


def add_inference_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--icp-iters", type=int, default=None, metavar="N",
                   help="depth-refinement (ICP) iterations after the network (default: the checkpoint's "
                        "model.icp_iters; 0: the network's own poses)")
    p.add_argument("--icp-points", type=int, default=None, metavar="N",
                   help="observed points per object the depth refinement registers (default: the checkpoint's "
                        "model.icp_num_points; 0: the network's own num_points)")
    p.add_argument("--icp-starts", choices=START_SETS, default=None,
                   help="the depth refinement from several rotations per object, the result the depth image "
                        f"agrees with kept; the sets and their starts: {describe_start_sets()} "
                        "(default: the checkpoint's model.icp_starts; K times the refinement's time)")
    p.add_argument("--icp-start-margin", type=float, default=None, metavar="SHARE",
                   help="when a start set other than none is in use (--icp-starts or the checkpoint's "
                        "model.icp_starts): another start replaces the network's only when the depth agrees with "
                        "it better by more than this share of the model points, 0 <= SHARE < 2 (default: the "
                        "checkpoint's model.icp_start_margin; 0: the best agreement wins)")
    p.add_argument("--icp-metric", choices=ICP_METRICS, default=None,
                   help="what each ICP iteration minimises: point (point-to-point distances) or plane "
                        "(point-to-plane, normals from the model points) (default: the checkpoint's "
                        "model.icp_metric)")
    p.add_argument("--seg-flip", action=argparse.BooleanOptionalAction, default=None,
                   help="segment the mirrored frame too and average the logits (test-time flip; default: the "
                        "checkpoint's model.seg_test_flip; twice the segmentation's time)")
    p.add_argument("--mask-components", type=int, default=None, metavar="K",
                   help="pose each class's K largest predicted-mask components and keep the one of highest "
                        "confidence x class probability (default: the checkpoint's model.mask_components; "
                        "1: the largest, as the paper; up to K times the pose network's time)")


def apply_inference_args(est, args: argparse.Namespace) -> None:
    """Set ``est.icp_iters`` / ``est.icp_num_points`` / ``est.icp_starts`` / ``est.icp_start_margin`` /
    ``est.icp_metric`` / ``est.seg_test_flip`` / ``est.mask_components`` from the options given (a one-line error
    if out of range, or a flip that an ONNX bundle's graph does not have)."""
    for flag, value, attr in (("--icp-iters", args.icp_iters, "icp_iters"),
                              ("--icp-points", args.icp_points, "icp_num_points")):
        if value is None:
            continue
        if value < 0:
            raise Mpf6dError(f"{flag} must be ≥ 0, got {value}")
        setattr(est, attr, value)
    if args.icp_starts is not None:
        est.icp_starts = args.icp_starts
    if args.icp_start_margin is not None:
        est.icp_start_margin = args.icp_start_margin
    if args.icp_metric is not None:
        est.icp_metric = args.icp_metric
    if args.seg_flip is not None:
        est.seg_test_flip = args.seg_flip
    if args.mask_components is not None:
        est.mask_components = args.mask_components
