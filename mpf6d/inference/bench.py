"""Per-stage latency of the inference path (``mpf6d bench``).

The benchmark runs :class:`~mpf6d.inference.estimator.Estimator`'s own pipeline — the same code as
``predict`` — on a synthetic 640×480 RGB-D frame (random colours, depth 0.8–1.0 m, LineMOD's K) and
times each stage of :mod:`mpf6d.inference.stages`: segmentation, mask post-processing + crop, feature
extraction, fusion + heads, refinement; ``total`` is the whole ``predict`` call (input checks, tensor
conversion, stages, results). The segmentation runs in full, then its label map is replaced by one that
shows K objects (120×120 px squares, a typical LineMOD box at 640×480, classes 1..K), so that the pose
branch always does K objects' work — random weights cannot segment, and a trained network finds nothing
in random colours. With mask hypotheses (``model.mask_components`` = M > 1) each object's mask also has
M − 1 smaller components (40×40 px squares above and below it), so that the M poses a class and the
choice among them are timed, as a trained network's cluttered masks cost them. Medians and 90th
percentiles are over N frames after W warm-up frames.

``cpu_ms_median`` is the process's CPU time per frame (all threads): on a shared machine it is the
more stable figure (wall time stretches with the load average, which is recorded too).

The result names the inference settings it timed (``settings``: the estimator's
:attr:`~mpf6d.inference.Estimator.settings`, every one, as ``mpf6d eval``'s metrics.json names the ones it
scored; ``overrides``: the ``--set`` given), so that a figure is not read for another setting.

Peak memory is the process's peak resident set (``getrusage``; it includes loading the model and any
earlier work of the process — run one configuration per process to compare them) or, on a GPU, PyTorch's
peak allocated CUDA memory during the timed frames.
"""
from __future__ import annotations

import os
import platform
import resource
import statistics
import sys
import time
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from mpf6d.errors import Mpf6dError
from mpf6d.inference.estimator import Estimator, StageTimer
from mpf6d.inference.inputs import prepare_frame
from mpf6d.inference.settings import InferenceSettings
from mpf6d.inference.stages import STAGES

OBJECT_PX = 120  # side of the synthetic objects (a LineMOD box at 640×480)
LINEMOD_K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
LINEMOD_CLASSES = 13  # classes of a random-weight network when the config lists no objects


@dataclass
class BenchResult:
    """Latency figures of one configuration (milliseconds; ``--json`` prints :meth:`to_dict`)."""

    config: str
    backend: str
    device: str
    threads: int
    frames: int
    warmup: int
    objects: int
    image_size: tuple[int, int]
    refine_iters: int
    weights: str
    stages_ms: dict[str, float]
    stages_ms_p90: dict[str, float]
    total_ms_median: float
    total_ms_p90: float
    fps: float
    peak_memory_mb: float
    peak_memory_kind: str
    posed_objects: int
    cpu_ms_median: float = 0.0
    load_average: tuple[float, float, float] = (0.0, 0.0, 0.0)
    machine: dict = field(default_factory=dict)
    mask_components: int = 1  # pose hypotheses a class (``model.mask_components``)
    #: the inference settings timed (:attr:`Estimator.settings <mpf6d.inference.Estimator.settings>`, flat)
    settings: dict = field(default_factory=dict)
    overrides: list = field(default_factory=list)  # the ``--set KEY=VALUE`` given (config or checkpoint)
    memory_format: str | None = None  # the torch backend's: "channels_last" / "contiguous"; None: onnxruntime

    def to_dict(self) -> dict:
        d = asdict(self)
        d["image_size"] = list(self.image_size)
        return d

    def format(self) -> str:
        """A human-readable table of the figures."""
        lines = [f"config {self.config} ({self.weights}), backend {self.backend}, device {self.device}, "
                 f"{self.threads} threads, {self.image_size[1]}x{self.image_size[0]}, {self.objects} object(s), "
                 f"{self.refine_iters} refiner iterations"
                 + (f", {self.mask_components} mask hypotheses a class" if self.mask_components > 1 else "")
                 + f"; {self.frames} frames after {self.warmup} warm-up",
                 f"{'stage':<28}{'median ms':>10}{'p90 ms':>10}"]
        names = {"segmentation": "segmentation", "mask_crop": "mask post-processing + crop",
                 "features": "feature extraction", "fusion_heads": "fusion + heads", "refinement": "refinement",
                 "icp": "ICP (depth refinement)"}
        for s in STAGES:
            lines.append(f"{names[s]:<28}{self.stages_ms[s]:>10.1f}{self.stages_ms_p90[s]:>10.1f}")
        lines.append(f"{'total (predict call)':<28}{self.total_ms_median:>10.1f}{self.total_ms_p90:>10.1f}")
        lines.append(f"{self.fps:.2f} frames/s; peak memory {self.peak_memory_mb:.0f} MB ({self.peak_memory_kind}); "
                     f"CPU time {self.cpu_ms_median:.1f} ms per frame (all threads); load average "
                     f"{self.load_average[0]:.2f} (> {self.threads}: the machine is shared, wall times are noisy)"
                     if self.load_average[0] > self.threads else
                     f"{self.fps:.2f} frames/s; peak memory {self.peak_memory_mb:.0f} MB ({self.peak_memory_kind}); "
                     f"CPU time {self.cpu_ms_median:.1f} ms per frame (all threads)")
        if self.posed_objects != self.objects:
            lines.append(f"note: {self.posed_objects} of {self.objects} objects were posed per frame")
        if self.settings:
            lines.append("settings timed: " + ", ".join(f"{k}={_shown(v)}" for k, v in self.settings.items())
                         + (f"; memory format {self.memory_format}" if self.memory_format else ""))
        if self.overrides:
            lines.append("overrides: " + " ".join(self.overrides))
        return "\n".join(lines)


def _shown(value: object) -> str:
    if isinstance(value, (list, tuple)):
        return ",".join(str(v) for v in value)
    return str(value).lower() if isinstance(value, bool) else str(value)


def synthetic_frame(image_size: tuple[int, int] = (480, 640), seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A random RGB-D frame: rgb ``(H, W, 3)`` uint8, depth ``(H, W)`` float32 in [0.8, 1.0] m, LineMOD's K."""
    H, W = image_size
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    depth = (0.8 + 0.2 * rng.random((H, W))).astype(np.float32)
    K = LINEMOD_K.copy()
    K[0, 2], K[1, 2] = LINEMOD_K[0, 2] * W / 640.0, LINEMOD_K[1, 2] * H / 480.0
    return rgb, depth, K


def object_label_map(objects: int, num_classes: int, image_size: tuple[int, int], stride: int,
                     components: int = 1) -> torch.Tensor:
    """``(1, h, w)`` int64 labels on the segmentation grid with ``objects`` squares of classes 1..objects,
    side :data:`OBJECT_PX` pixels, spread along the frame's middle row; with ``components`` = M > 1 each
    class also has M − 1 squares of side :data:`OBJECT_PX` / 3 in its column, above and below its square in
    turn (separate 8-connected components, smaller than the main one, so that it stays the largest)."""
    if objects > num_classes:
        raise Mpf6dError(f"--objects {objects} exceeds the network's {num_classes} classes (one pose per class)")
    if components < 1:
        raise Mpf6dError(f"mask components must be ≥ 1, got {components}")
    H, W = image_size
    h, w = -(-H // stride), -(-W // stride)
    label = torch.zeros(1, h, w, dtype=torch.int64)
    side = min(OBJECT_PX, H, max(8, W // max(objects, 1)))
    # whole cells, at least 3 × 3 of them: the post-processing's 3 × 3 median filter erases a 2 × 2 square
    small = max(3, side // 3 // stride) * stride
    if components > 1 and small >= side:
        raise Mpf6dError(f"{objects} objects of {side} px leave no room for {components} mask components each "
                         f"(a component needs {small} px); use fewer --objects or a larger --image-size")
    pitch = small + max(8 * stride, small // 2)  # a gap of ≥ 8 cells: no median filter or dilation closes it
    y0 = H // 2 - side // 2
    extra = []  # the smaller squares' top rows: above, below, further above, ...
    for n in range(1, components):
        k = (n + 1) // 2
        extra.append(y0 - k * pitch if n % 2 else y0 + side + k * pitch - small)
    if extra and (min(extra) < 0 or max(extra) + small > H):
        raise Mpf6dError(f"{components} mask components per object do not fit a {H}-pixel-high frame "
                         f"(at most {1 + 2 * ((H - side) // 2 // pitch)}); use a larger --image-size")

    def fill(c: int, top: int, size: int, x0: int) -> None:
        label[0, top // stride:(top + size) // stride, max(0, x0) // stride:(x0 + size) // stride] = c

    for c in range(1, objects + 1):
        x_mid = (c - 0.5) * W / objects
        fill(c, y0, side, int(x_mid - side / 2))
        for top in extra:
            fill(c, top, small, int(x_mid - small / 2))
    return label


def _peak_rss_mb() -> float:
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return kb / 1024.0 if sys.platform != "darwin" else kb / 2**20  # macOS reports bytes


def run_benchmark(est: Estimator, *, config: str, weights: str, frames: int = 20, warmup: int = 3,
                  objects: int = 1, image_size: tuple[int, int] = (480, 640), threads: int | None = None,
                  overrides: list[str] | None = None) -> BenchResult:
    """Time ``frames`` predict calls after ``warmup`` (see the module docstring); ``overrides``: the
    ``--set`` the estimator was built with, recorded beside its settings."""
    if frames < 1 or warmup < 0 or objects < 0:
        raise Mpf6dError(f"need frames ≥ 1, warmup ≥ 0, objects ≥ 0 (got {frames}, {warmup}, {objects})")
    rgb, depth, K = synthetic_frame(image_size)
    label = object_label_map(objects, len(est.obj_ids), image_size, est.model_config.seg_input_downsample,
                             est.mask_components)
    cuda = est.device.type == "cuda"
    per_stage: dict[str, list[float]] = {s: [] for s in STAGES}
    totals: list[float] = []
    cpu: list[float] = []
    posed = 0
    load_before = os.getloadavg()
    for i in range(warmup + frames):
        if i == warmup and cuda:
            torch.cuda.reset_peak_memory_stats(est.device)
        timer = StageTimer(est.device)
        if cuda:
            torch.cuda.synchronize()
        t0, c0 = time.perf_counter(), time.process_time()
        poses = est._run([prepare_frame(rgb, depth, K)], timer=timer, label_override=label)[0]
        if cuda:
            torch.cuda.synchronize()
        total = 1000.0 * (time.perf_counter() - t0)
        if i >= warmup:
            totals.append(total)
            cpu.append(1000.0 * (time.process_time() - c0))
            for s in STAGES:
                per_stage[s].append(timer.ms[s])
            posed = len(poses)

    def p90(x: list[float]) -> float:
        return float(np.percentile(np.asarray(x), 90))

    if cuda:
        peak, kind = torch.cuda.max_memory_allocated(est.device) / 2**20, "CUDA max allocated"
    else:
        peak, kind = _peak_rss_mb(), "process peak RSS"
    med = statistics.median(totals)
    return BenchResult(
        config=config, backend=est.backend, device=str(est.device), threads=int(threads or torch.get_num_threads()),
        frames=frames, warmup=warmup, objects=objects, image_size=tuple(image_size), refine_iters=est.refine_iters,
        weights=weights, stages_ms={s: statistics.median(v) for s, v in per_stage.items()},
        stages_ms_p90={s: p90(v) for s, v in per_stage.items()}, total_ms_median=med, total_ms_p90=p90(totals),
        fps=1000.0 / med if med > 0 else 0.0, peak_memory_mb=peak, peak_memory_kind=kind, posed_objects=posed,
        cpu_ms_median=statistics.median(cpu),
        load_average=tuple(round(max(a, b), 2) for a, b in zip(load_before, os.getloadavg())),
        machine={"cpu": platform.processor() or platform.machine(), "python": platform.python_version(),
                 "torch": torch.__version__, "cuda": torch.cuda.get_device_name(est.device) if cuda else None},
        mask_components=est.mask_components, settings=est.settings.to_dict(), overrides=list(overrides or []),
        memory_format=_memory_format(est),
    )


def _memory_format(est: Estimator) -> str | None:
    backend = est._backend
    if est.backend != "torch":
        return None
    return "channels_last" if getattr(backend, "channels_last", False) else "contiguous"


def random_weight_estimator(config_name: str, overrides: list[str] | None = None, *, backend: str = "torch",
                            device: str | None = None, refine_iters: int | None = None, objects: int = 1,
                            threads: int | None = None, seed: int = 0, channels_last: bool | None = None,
                            settings: InferenceSettings | None = None) -> tuple[Estimator, str]:
    """An estimator on a freshly initialised network of a shipped config (for latency only).

    The network knows ``len(config.objects)`` classes, or LineMOD's 13 (at least ``objects``) when the
    config lists none. ``overrides``: config overrides (any section); ``settings``: inference settings the
    network is built with (after the overrides). Returns the estimator and the resolved config name.
    """
    import dataclasses

    from mpf6d.config import config_to_dict, load_config
    from mpf6d.models import build_model

    cfg = load_config(config_name, overrides)
    if settings is not None:
        if refine_iters is not None and settings.refine_iters not in (None, refine_iters):
            raise Mpf6dError(f"refine_iters given twice ({refine_iters} and the settings' {settings.refine_iters}): "
                             "keep one")
        refine_iters = settings.refine_iters if refine_iters is None else refine_iters
        cfg = dataclasses.replace(cfg, model=settings.apply_to(cfg.model))
    if backend != "torch" and channels_last is not None:
        raise Mpf6dError("channels_last is a memory format of the torch backend; onnxruntime lays out its graphs "
                         "itself: drop it, or use the torch backend (--memory-format / --backend)")
    C = len(cfg.objects) or max(LINEMOD_CLASSES, objects)
    torch.manual_seed(seed)
    model = build_model(cfg.model, C).eval()
    obj_ids = list(cfg.objects) or list(range(1, C + 1))
    if backend == "torch":
        return Estimator.from_model(model, obj_ids, device=device, refine_iters=refine_iters,
                                    config=config_to_dict(cfg), channels_last=channels_last), cfg.name
    import tempfile

    from mpf6d.inference.export import export_onnx

    tmp = tempfile.TemporaryDirectory(prefix="mpf6d-bench-onnx-")
    manifest = export_onnx(model, f"{tmp.name}/model.onnx", config=config_to_dict(cfg), obj_ids=obj_ids,
                           objects=[]).manifest
    est = Estimator.from_onnx(manifest, device=device, refine_iters=refine_iters, threads=threads)
    est._tmp = tmp
    return est, cfg.name
