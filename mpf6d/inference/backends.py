"""Execution backends of the network stages (:mod:`mpf6d.inference.stages`): PyTorch and onnxruntime.

Both take and return torch tensors, so the glue between stages is the same code for both.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from mpf6d.errors import Mpf6dError
from mpf6d.inference.stages import FeatureStage, HeadsStage, RefinerStage, SegmentationStage

BACKENDS = ("torch", "onnxruntime")


class TorchBackend:
    """The stages on a PyTorch module (eval mode, ``torch.inference_mode`` is the caller's).

    Args:
        model: an :class:`~mpf6d.models.MPF6D` (or the DenseFusion baseline), on its device.
        channels_last: run the convolutional stages in channels-last memory format; None (default):
            on CPU, where it was measured to save ~10 % (``docs/benchmarks.md``), not on CUDA (not
            measured). Same results within float rounding (the summation order changes); the
            module's parameters are converted in place.
    """

    name = "torch"

    def __init__(self, model: nn.Module, channels_last: bool | None = None) -> None:
        self.model = model.eval()
        if channels_last is None:
            channels_last = next(model.parameters()).device.type == "cpu"
        self.channels_last = channels_last
        if channels_last:
            self.model.to(memory_format=torch.channels_last)
        self.seg = SegmentationStage(self.model)
        self.feat = FeatureStage(self.model)
        self.heads = HeadsStage(self.model)
        self.ref = RefinerStage(self.model)

    def _fmt(self, x: Tensor) -> Tensor:
        return x.contiguous(memory_format=torch.channels_last) if self.channels_last and x.dim() == 4 else x

    def segment(self, rgb: Tensor) -> Tensor:
        return self.seg(self._fmt(rgb))

    def segment_with_prob(self, rgb: Tensor) -> tuple[Tensor, Tensor]:
        """(label ``(B, h, w)``, its probability ``(B, h, w)``), for mask hypotheses."""
        return SegmentationStage(self.model, self.seg.test_flip, with_prob=True)(self._fmt(rgb))

    def features(self, rgb: Tensor, mask: Tensor, points: Tensor, choose: Tensor) -> tuple[Tensor, ...]:
        return self.feat(self._fmt(rgb), self._fmt(mask), points, choose)

    def fusion_heads(self, features: tuple[Tensor, ...], points: Tensor, choose: Tensor,
                     inst_class: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        return self.heads(*features, points, choose, inst_class)

    def refine(self, points: Tensor, emb: Tensor, inst_class: Tensor, R: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
        return self.ref(points, emb, inst_class, R, t)


class OnnxBackend:
    """The stages as onnxruntime ``InferenceSession`` objects of an exported bundle (see :mod:`mpf6d.inference.export`).

    Args:
        files: stage name → ``.onnx`` file (``segmentation``, ``features``, ``fusion_heads``, ``refinement``).
        threads: intra-op threads of each stage's ``InferenceSession`` (None: onnxruntime's default, all cores).
        device: "cpu", or "cuda" to use the CUDA execution provider when onnxruntime has it.
    """

    name = "onnxruntime"

    def __init__(self, files: dict[str, Path], threads: int | None = None, device: str = "cpu") -> None:
        import onnxruntime as ort

        opts = ort.SessionOptions()
        if threads is not None:
            opts.intra_op_num_threads = int(threads)
            opts.inter_op_num_threads = 1
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        # onnxruntime's idle threads spin by default, stealing the cores from the torch glue that runs
        # between the stages (measured, `small`, 2 threads: mask_crop 51-56 → 6 ms, total 127-147 → 29-31 ms).
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        providers = ["CPUExecutionProvider"]
        if str(device).startswith("cuda"):
            if "CUDAExecutionProvider" not in ort.get_available_providers():
                raise Mpf6dError("onnxruntime has no CUDA execution provider here; use device='cpu' or backend='torch'")
            providers.insert(0, "CUDAExecutionProvider")
        self.stage_runners = {}
        for stage, path in files.items():
            if not Path(path).is_file():
                raise Mpf6dError(f"ONNX file of stage '{stage}' not found", path)
            try:
                self.stage_runners[stage] = ort.InferenceSession(str(path), opts, providers=providers)
            except Exception as e:  # noqa: BLE001 - onnxruntime raises its own exception types
                raise Mpf6dError(f"onnxruntime cannot load it ({str(e).splitlines()[0][:200]})", path) from None
        self.inputs = {k: [i.name for i in s.get_inputs()] for k, s in self.stage_runners.items()}
        self.outputs = {k: {o.name for o in s.get_outputs()} for k, s in self.stage_runners.items()}
        # where the graphs run (the provider); their outputs come back to the CPU, where the glue runs
        used = next(iter(self.stage_runners.values())).get_providers()[0] if self.stage_runners else providers[0]
        self.device = torch.device("cuda" if used == "CUDAExecutionProvider" else "cpu")  # falls back silently

    def _run(self, stage: str, named: dict[str, Tensor], outputs: list[str] | None = None) -> list[Tensor]:
        # Feed by name: an exporter may drop an input the graph does not use (DenseFusion's mask crop).
        feeds = {name: np.ascontiguousarray(named[name].detach().cpu().numpy()) for name in self.inputs[stage]}
        return [torch.from_numpy(o) for o in self.stage_runners[stage].run(outputs, feeds)]

    def segment(self, rgb: Tensor) -> Tensor:
        return self._run("segmentation", {"rgb": rgb}, ["label"])[0]  # the logits are for the export check

    def segment_with_prob(self, rgb: Tensor) -> tuple[Tensor, Tensor]:
        """(label ``(B, h, w)``, its probability ``(B, h, w)``), for mask hypotheses."""
        if "label_prob" not in self.outputs["segmentation"]:
            raise Mpf6dError("this ONNX bundle's segmentation has no label_prob output (exported by an mpf6d "
                             "before model.mask_components): export the checkpoint again with `mpf6d export`")
        label, prob = self._run("segmentation", {"rgb": rgb}, ["label", "label_prob"])
        return label, prob

    def features(self, rgb: Tensor, mask: Tensor, points: Tensor, choose: Tensor) -> tuple[Tensor, ...]:
        return tuple(self._run("features", {"rgb": rgb, "mask": mask, "points": points, "choose": choose}))

    def fusion_heads(self, features: tuple[Tensor, ...], points: Tensor, choose: Tensor,
                     inst_class: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        named = {f"feat{k}": f for k, f in enumerate(features)}
        named.update(points=points, choose=choose, inst_class=inst_class)
        R, t, conf, emb = self._run("fusion_heads", named)
        return R, t, conf, emb

    def refine(self, points: Tensor, emb: Tensor, inst_class: Tensor, R: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
        R, t = self._run("refinement", {"points": points, "emb": emb, "inst_class": inst_class, "R": R, "t": t})
        return R, t
