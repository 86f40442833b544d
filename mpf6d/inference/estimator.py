"""The inference API: :class:`Estimator` — RGB-D frames in, 6D poses of the known objects out.

::

    from mpf6d import Estimator
    est = Estimator.from_checkpoint("runs/lm/best.pt")            # device="cuda" / backend="onnxruntime"
    for pose in est.predict(rgb, depth, K, depth_scale=0.001):    # uint16 mm depth; float depth is metres
        print(pose.name, pose.confidence, pose.pose)              # 4×4 model → camera, metres

Inputs are checked and converted by :mod:`mpf6d.inference.inputs` (numpy or torch; grayscale is repeated
to three channels, RGBA loses its alpha; depth in metres, or integer units with ``depth_scale`` in
metres per unit). Results are :class:`ObjectPose` objects (numpy, float64, metres).

The network runs as the stages of :mod:`mpf6d.inference.stages` (segmentation → mask post-processing
and crops → feature extraction → fusion and heads → refinement), on PyTorch or onnxruntime, under
``torch.inference_mode``, with all objects of all frames of a call in one batch. For a frame,
:meth:`Estimator.predict` computes exactly what :meth:`mpf6d.models.MPF6D.detect` does (the point
sampling is seeded with the config's ``sample_seed`` at every call, so results are deterministic).
An :class:`Estimator` can be shared between threads: calls are serialised by a lock.
"""
from __future__ import annotations

import dataclasses
import logging
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from mpf6d.checkpoint import OBJECT_POINTS, refiner_trained
from mpf6d.data.names import default_name
from mpf6d.data.surface import surface_points
from mpf6d.data.types import ObjectModel
from mpf6d.errors import ConfigError, Mpf6dError
from mpf6d.geometry.icp import ICP_METRICS, class_normal_table, class_point_table
from mpf6d.geometry.multi_start_icp import START_SETS, depth_agreement
from mpf6d.inference.backends import BACKENDS, OnnxBackend, TorchBackend
from mpf6d.inference.frames import InputFrame, iter_frames
from mpf6d.inference.inputs import PreparedFrame, prepare_frame
from mpf6d.inference.network import load_network, model_config_of
from mpf6d.inference.poses import ObjectPose
from mpf6d.inference.region_gate import confident_regions
from mpf6d.inference.settings import FIELD_KEYS, MODEL_KEYS, InferenceSettings
from mpf6d.inference.settings import mask_components as _mask_components
from mpf6d.inference.settings import one_of as _one_of
from mpf6d.inference.settings import start_margin as _start_margin
from mpf6d.inference.stages import STAGES, Glue
from mpf6d.models.config import ModelConfig
from mpf6d.models.mpf6d import depth_refine

log = logging.getLogger(__name__)


@dataclass
class ObjectInfoLite:
    """Name, size and a few model points of an object, for results and overlays (metres)."""

    obj_id: int
    name: str
    diameter: float
    points: np.ndarray
    symmetric: bool = False


class StageTimer:
    """Wall-clock milliseconds per stage of one call (CUDA is synchronised at each stage boundary)."""

    def __init__(self, device: torch.device) -> None:
        self.cuda = device.type == "cuda"
        self.ms: dict[str, float] = {s: 0.0 for s in STAGES}
        self._t = 0.0

    def start(self) -> None:
        if self.cuda:
            torch.cuda.synchronize()
        self._t = time.perf_counter()

    def lap(self, stage: str) -> None:
        if self.cuda:
            torch.cuda.synchronize()
        now = time.perf_counter()
        self.ms[stage] += 1000.0 * (now - self._t)
        self._t = now


class _NoTimer:
    def start(self) -> None:
        pass

    def lap(self, stage: str) -> None:
        pass


def default_device() -> str:
    """"cuda" when PyTorch sees a GPU, else "cpu"."""
    return "cuda" if torch.cuda.is_available() else "cpu"


def _refine_iters(refine_iters: int | None, trained: bool, source) -> int | None:
    """The refiner iterations to run: as asked, else 0 for a refiner that was never trained (an untrained
    refiner only moves the poses away; DenseFusion's margin had not started it), else None (the config's)."""
    if refine_iters is None and not trained:
        log.info("%s: the refiner was never trained (the run stopped before its refine margin): "
                 "0 refiner iterations (pass refine_iters to force them)", source)
        return 0
    return refine_iters


class _Checked:
    """An instance attribute whose every assignment passes ``check`` (which returns the value to keep or
    raises :class:`~mpf6d.errors.Mpf6dError`): the Estimator's settings that a user may change."""

    def __init__(self, check: Callable[[Any], Any]) -> None:
        self.check = check

    def __set_name__(self, owner: type, name: str) -> None:
        self.slot = f"_{name}"

    def __get__(self, obj: Any, owner: type | None = None) -> Any:
        return self if obj is None else getattr(obj, self.slot)

    def __set__(self, obj: Any, value: Any) -> None:
        setattr(obj, self.slot, self.check(value))


class Estimator:
    """6D pose estimation of known objects in RGB-D frames (see the module docstring).

    Build one with :meth:`from_checkpoint` (a trained network), :meth:`from_onnx` (an exported bundle)
    or :meth:`from_model` (a network in memory, e.g. random weights for benchmarks).

    Attributes:
        obj_ids: class k+1 of the network → ``obj_ids[k]``.
        objects: obj_id → :class:`ObjectInfoLite` (name, diameter, model points for overlays).
        config: the resolved experiment config (dict); model_config: its :class:`ModelConfig`.
        device: where tensors live (the torch backend's device; CPU for onnxruntime).
        backend: "torch" or "onnxruntime"; refine_iters: refiner iterations per call.
        icp_iters: depth-refinement iterations after the network per call (``model.icp_iters`` of the
            config; 0: the network's poses; :mod:`mpf6d.geometry.icp`); may be set on the instance.
        icp_num_points: observed points per object the depth refinement registers (``model.icp_num_points``;
            0: the network's ``num_points``); may be set on the instance.
        icp_starts: the depth refinement's start set (``model.icp_starts``, one of
            :data:`~mpf6d.geometry.multi_start_icp.START_SETS`); may be set on the instance.
        icp_start_margin: another start replaces the network's only when the depth agrees with it better by
            more than this share of the model points (``model.icp_start_margin``; 0: the best agreement
            wins); may be set on the instance.
        icp_metric: what each ICP iteration minimises, "point" (point-to-point) or "plane" (point-to-plane,
            normals from the model points; ``model.icp_metric``); may be set on the instance.
        seg_test_flip: the segmentation also on the mirrored frame, logits averaged (``model.seg_test_flip``);
            may be set on the instance on the torch backend (an ONNX bundle has it in its graph).
        mask_components: pose hypotheses per class (``model.mask_components``; 1: the largest mask
            component, K > 1: the K largest posed, the most plausible kept, :mod:`mpf6d.models.mask_hypotheses`);
            may be set on the instance.
    """

    def __init__(self, backend: TorchBackend | OnnxBackend, model_config: ModelConfig, obj_ids: list[int],
                 objects: Mapping[int, ObjectInfoLite], config: dict | None = None, device: str | torch.device = "cpu",
                 refine_iters: int | None = None, source: str = "") -> None:
        if refine_iters is not None and refine_iters < 0:
            raise Mpf6dError(f"refine_iters must be ≥ 0, got {refine_iters}")
        self._backend = backend
        self.model_config = model_config
        self.obj_ids = [int(o) for o in obj_ids]
        self.objects: dict[int, ObjectInfoLite] = dict(objects)
        self.config = config or {}
        self.device = torch.device(device)
        self.refine_iters = model_config.refine_iters_eval if refine_iters is None else int(refine_iters)
        self.icp_iters = int(model_config.icp_iters)
        self.icp_num_points = int(model_config.icp_num_points)
        self.icp_starts = model_config.icp_starts
        self.icp_start_margin = model_config.icp_start_margin
        self.icp_metric = model_config.icp_metric
        self.mask_components = model_config.mask_components
        self.source = source
        self._glue = Glue(model_config, len(self.obj_ids))
        self._lock = threading.Lock()
        self._tmp: tempfile.TemporaryDirectory | None = None  # an on-the-fly ONNX export, removed with us
        self._icp_points: tuple[Tensor, Tensor] | None = None  # model points per class (Estimator._model_points)
        self._icp_normals: Tensor | None = None  # their normals, for point-to-plane (Estimator._model_normals)

    # ------------------------------------------------------------------------------------ construction
    @property
    def backend(self) -> str:
        return self._backend.name

    @property
    def network_device(self) -> str:
        """Where the network's stages run: the torch device, or the onnxruntime provider's ("cpu" / "cuda";
        the glue between the stages then runs on :attr:`device`, the CPU)."""
        return str(getattr(self._backend, "device", self.device))

    @classmethod
    def from_model(cls, model: nn.Module, obj_ids: list[int] | None = None,
                   objects: Mapping[int, Any] | None = None, *, device: str | torch.device | None = None,
                   refine_iters: int | None = None, config: dict | None = None, channels_last: bool | None = None,
                   settings: InferenceSettings | None = None) -> "Estimator":
        """An estimator on a network in memory (PyTorch backend).

        Args:
            model: an :class:`~mpf6d.models.MPF6D` (any architecture); moved to ``device``, eval mode.
            obj_ids: the obj_id of each class (default 1..C); objects: obj_id → anything with ``name``,
                ``diameter``, ``points`` (metres), for names and overlays.
            settings: inference settings to use instead of the network config's (:meth:`apply`: the
                fields only; the network's ``model`` keys were fixed when it was built).
        """
        settings = _with_refine_iters(settings, refine_iters)
        dev = torch.device(device or default_device())
        obj_ids = list(obj_ids) if obj_ids is not None else list(range(1, model.num_classes + 1))
        if len(obj_ids) != model.num_classes:
            raise Mpf6dError(f"{len(obj_ids)} obj_ids for a network of {model.num_classes} classes")
        backend = TorchBackend(model.to(dev).eval(), channels_last=channels_last)
        est = cls(backend, model.cfg, obj_ids, _object_infos(obj_ids, objects), config, dev, settings.refine_iters,
                  source="model in memory")
        est.apply(settings)
        return est

    @classmethod
    def from_checkpoint(cls, path: str | Path, *, device: str | torch.device | None = None, backend: str | None = None,
                        refine_iters: int | None = None, onnx: str | Path | None = None, threads: int | None = None,
                        expect_config: dict | None = None, channels_last: bool | None = None,
                        settings: InferenceSettings | None = None) -> "Estimator":
        """Load a trained checkpoint (``mpf6d train``'s ``best.pt`` / ``last.pt``).

        Args:
            path: the checkpoint file.
            device: "cpu", "cuda", "cuda:1" … (default: cuda when available).
            backend: "torch", or "onnxruntime" (the bundle ``onnx`` from ``mpf6d export``; without one the
                checkpoint is exported to a temporary folder first, which takes a while); default: "onnxruntime"
                with ``onnx``, else "torch". ``onnx`` with "torch" is refused (it would be ignored).
            refine_iters: refiner iterations (default: the config's ``refine_iters_eval``).
            threads: onnxruntime intra-op threads (PyTorch's are the process's: ``torch.set_num_threads``).
            expect_config: a resolved config dict the checkpoint must match (differences are named).
            channels_last: channels-last memory format on the torch backend (default: on CPU only;
                ~10 % faster there, same results within float rounding); refused with "onnxruntime".
            settings: inference settings instead of the checkpoint's own
                (:class:`~mpf6d.inference.settings.InferenceSettings`): the network is built with them (the
                ONNX export of the onnxruntime backend too; a given bundle ``onnx`` must have the
                graph settings asked, :data:`~mpf6d.inference.settings.GRAPH_KEYS`); ``refine_iters`` is
                its ``refine_iters`` (giving both differently is refused). :attr:`settings` reports them.

        Raises:
            Mpf6dError / ConfigError: missing or foreign file, a newer format, a model config or weights
                that do not fit this version of mpf6d (the message names what differs), a bad backend.
        """
        backend = backend or ("onnxruntime" if onnx is not None else "torch")
        if backend not in BACKENDS:
            raise Mpf6dError(f"unknown backend '{backend}' (known: {', '.join(BACKENDS)})")
        if onnx is not None and backend == "torch":
            raise Mpf6dError(f"the ONNX bundle {onnx} runs on the onnxruntime backend, not torch: drop the bundle "
                             "or the torch backend (--onnx / --backend)")
        if channels_last is not None and backend != "torch":
            raise Mpf6dError("channels_last is a memory format of the torch backend; onnxruntime lays out its graphs "
                             "itself: drop it, or use the torch backend (--memory-format / --backend)")
        settings = _with_refine_iters(settings, refine_iters)
        model, ckpt = load_network(path, expect_config, settings)
        mcfg = model.cfg
        refine_iters = _refine_iters(settings.refine_iters, refiner_trained(ckpt), ckpt.path)
        config = _config_with(ckpt.config, settings)
        objects = {o: ObjectInfoLite(i.obj_id, i.name, i.diameter, np.asarray(i.points, np.float64), i.symmetric)
                   for o, i in ckpt.objects.items()}
        source = f"{ckpt.path} (config '{ckpt.config.get('name', '?')}', epoch {ckpt.epoch}, step {ckpt.step})"
        if backend == "torch":
            dev = torch.device(device or default_device())
            est = cls(TorchBackend(model.to(dev), channels_last=channels_last), mcfg, ckpt.obj_ids, objects,
                      config, dev, refine_iters, source)
            return est
        tmp = None
        if onnx is None:
            from mpf6d.inference.export import export_onnx, objects_for_manifest

            tmp = tempfile.TemporaryDirectory(prefix="mpf6d-onnx-")
            log.info("exporting %s to ONNX for onnxruntime (run `mpf6d export` once to skip this)", ckpt.path)
            onnx = export_onnx(model, Path(tmp.name) / "model.onnx", config=config, obj_ids=ckpt.obj_ids,
                               objects=objects_for_manifest(ckpt.objects),
                               refiner_trained=refiner_trained(ckpt)).manifest
        est = cls.from_onnx(onnx, device=device, threads=threads,
                            settings=dataclasses.replace(settings, refine_iters=refine_iters))
        if est.obj_ids != ckpt.obj_ids or est.model_config != mcfg:
            raise ConfigError(f"ONNX bundle {onnx} was not exported from this checkpoint (objects or model config "
                              "differ)", ckpt.path)
        est._tmp = tmp
        est.source = source + f", ONNX {onnx}"
        return est

    @classmethod
    def from_onnx(cls, path: str | Path, *, device: str | torch.device | None = None, refine_iters: int | None = None,
                  threads: int | None = None, settings: InferenceSettings | None = None) -> "Estimator":
        """An onnxruntime estimator from an exported bundle (``model.json`` or ``model.onnx`` of ``mpf6d export``);
        ``settings``: as :meth:`from_checkpoint`'s, less the ones in the bundle's graphs
        (:data:`~mpf6d.inference.settings.GRAPH_KEYS`: asking for other values is refused, naming the fix)."""
        from mpf6d.inference.export import read_manifest

        settings = _with_refine_iters(settings, refine_iters)
        doc = read_manifest(path)
        mcfg = model_config_of(doc["config"], doc["path"], str(doc.get("mpf6d_version", "?")))
        settings.check_graphs(mcfg, doc["path"])
        mcfg = settings.apply_to(mcfg)
        refine_iters = settings.refine_iters
        objects = {int(o["obj_id"]): ObjectInfoLite(int(o["obj_id"]), str(o["name"]), float(o["diameter"]),
                                                    np.asarray(o["points"], np.float64).reshape(-1, 3),
                                                    bool(o.get("symmetric", False))) for o in doc["objects"]}
        # bundles exported before the field: refined as configured, as before
        refine_iters = _refine_iters(refine_iters, bool(doc.get("refiner_trained", True)), doc["path"])
        dev = str(device or "cpu")
        backend = OnnxBackend(doc["files"], threads=threads, device=dev)
        return cls(backend, mcfg, doc["obj_ids"], objects, _config_with(doc["config"], settings), "cpu", refine_iters,
                   source=str(doc["path"]))

    def set_models(self, models: Mapping[int, Any], only_missing: bool = False) -> None:
        """Use these object models (e.g. a dataset's) for names, overlays and the depth refinement: up to
        :data:`~mpf6d.checkpoint.OBJECT_POINTS` points on a model's mesh surface where it has one, else its
        points; ``only_missing``: only for objects the estimator has none of (a checkpoint's stay)."""
        wanted = [o for o in models if not (only_missing and o in self.objects)]
        for obj_id, m in _object_infos(wanted, models).items():
            self.objects[obj_id] = m
            self._icp_points = self._icp_normals = None  # the depth refinement registers to these models' points now

    # ------------------------------------------------------------------------------------ inference
    def predict(self, rgb: Any, depth: Any, K: Any, depth_scale: float | None = None) -> list[ObjectPose]:
        """Poses of the known objects found in one RGB-D frame.

        Args:
            rgb: ``(H, W, 3)`` uint8 RGB (or float in [0, 1], torch ``(3, H, W)``, grayscale, RGBA).
            depth: ``(H, W)`` float metres, or integer units with ``depth_scale``.
            K: ``(3, 3)`` intrinsics in pixels, or ``(fx, fy, cx, cy)``.
            depth_scale: metres per depth unit (0.001 for millimetre PNGs; BOP ``camera.json``'s
                ``depth_scale`` × 0.001).

        Returns one :class:`ObjectPose` per object found, most confident first. A frame without valid
        depth gives no poses (and an :class:`~mpf6d.inference.inputs.InputWarning`).
        """
        return self.predict_prepared(rgb, depth, K, depth_scale)[0]

    def predict_prepared(self, rgb: Any, depth: Any, K: Any,
                         depth_scale: float | None = None) -> tuple[list[ObjectPose], PreparedFrame]:
        """As :meth:`predict`, also returning the checked frame (uint8 RGB, depth in metres, K)."""
        frame = prepare_frame(rgb, depth, K, depth_scale)
        return self._run([frame])[0], frame

    def predict_batch(self, frames: Iterable[Any], depth_scale: float | None = None) -> list[list[ObjectPose]]:
        """Poses in several frames at once (``(rgb, depth, K)`` tuples, dicts, :class:`InputFrame` or
        dataset ``Frame`` objects); frames of the same size go through the network as one batch.

        The point sampling draws for the whole batch at once, so a frame's poses can differ from
        :meth:`predict`'s on it by the sampling noise (both are deterministic).
        """
        prepared = []
        for f in iter_frames(frames):
            scale = f.depth_scale if f.depth_scale is not None else depth_scale
            if f.K is None:
                raise Mpf6dError(f"frame '{f.name}' has no K")
            prepared.append(prepare_frame(f.rgb, f.depth, f.K, scale))
        results: list[list[ObjectPose] | None] = [None] * len(prepared)
        groups: dict[tuple[int, int], list[int]] = {}
        for i, f in enumerate(prepared):
            groups.setdefault(f.rgb.shape[:2], []).append(i)
        for idx in groups.values():
            for i, r in zip(idx, self._run([prepared[i] for i in idx])):
                results[i] = r
        return [r or [] for r in results]

    def stream(self, source: Iterable[Any], K: Any = None, depth_scale: float | None = None
               ) -> Iterator[tuple[PreparedFrame, list[ObjectPose]]]:
        """``(frame, poses)`` for each frame of ``source`` (a camera generator of ``(rgb, depth)``, a folder
        via :func:`~mpf6d.inference.frames.frames_from_folder`, a dataset …); ``K`` and ``depth_scale`` are
        the defaults for frames that do not carry their own."""
        for f in iter_frames(source):
            k = f.K if f.K is not None else K
            if k is None:
                raise Mpf6dError(f"frame '{f.name}' has no K: pass K= to stream()")
            scale = f.depth_scale if f.depth_scale is not None else depth_scale
            poses, prepared = self.predict_prepared(f.rgb, f.depth, k, scale)
            yield prepared, poses

    def track(self, source: Iterable[Any], K: Any = None, depth_scale: float | None = None,
              settings: Any = None) -> Iterator[list[ObjectPose]]:
        """The poses of each frame of a stream, in order: the first frame (and every object that appears
        or comes back) by the full pipeline, the others followed from last frame's pose through the depth
        (:class:`~mpf6d.inference.tracker.Tracker`, ``settings`` a
        :class:`~mpf6d.inference.track_settings.TrackSettings`). ``source``, ``K``, ``depth_scale``: as
        :meth:`stream`'s. Yields lists of :class:`~mpf6d.inference.tracker.TrackedPose` (an
        :class:`ObjectPose` with its ``state``: ``detected``, ``redetected`` or ``tracked``)."""
        from mpf6d.inference.tracker import Tracker

        for _, poses in Tracker(self, settings).track(source, K, depth_scale):
            yield poses

    def draw(self, frame: PreparedFrame | InputFrame, poses: list[ObjectPose], **kwargs: Any) -> np.ndarray:
        """The frame's RGB with the poses drawn (:func:`~mpf6d.inference.visualize.draw_poses`)."""
        from mpf6d.inference.inputs import prepare_K, prepare_rgb
        from mpf6d.inference.visualize import draw_poses

        if frame.K is None:
            raise Mpf6dError(f"frame '{getattr(frame, 'name', '?')}' has no K to draw with: draw the PreparedFrame "
                             "that predict_prepared() / stream() return, or give the InputFrame its K")
        return draw_poses(prepare_rgb(frame.rgb), poses, prepare_K(frame.K), self.objects, **kwargs)

    # ------------------------------------------------------------------------------------ the pipeline
    def _tensors(self, frames: list[PreparedFrame]) -> tuple[Tensor, Tensor, Tensor]:
        dev = self.device
        rgb = torch.from_numpy(np.stack([f.rgb for f in frames])).to(dev).permute(0, 3, 1, 2).float().div_(255.0)
        depth = torch.from_numpy(np.stack([f.depth for f in frames])).to(dev)
        K = torch.from_numpy(np.stack([f.K for f in frames]).astype(np.float32)).to(dev)
        return rgb.contiguous(), depth, K

    def _run(self, frames: list[PreparedFrame], timer: StageTimer | None = None,
             label_override: Tensor | None = None) -> list[list[ObjectPose]]:
        """The staged network on B prepared frames of one size; ``label_override (B, h, w)`` replaces the
        segmentation's label map after it ran (benchmarks: a fixed number of objects with random weights)."""
        with self._lock, torch.inference_mode():
            return self._run_locked(frames, timer or _NoTimer(), label_override)

    def _run_locked(self, frames: list[PreparedFrame], timer: StageTimer | _NoTimer,
                    label_override: Tensor | None) -> list[list[ObjectPose]]:
        rgb, depth, K = self._tensors(frames)
        timer.start()
        label, label_prob = self._segment(rgb)
        if label_override is not None:
            label = label_override.to(self.device)
            label_prob = None if label_prob is None else torch.ones(label.shape, device=self.device)
        floor = self.model_config.mask_min_prob
        if floor > 0 and label_prob is not None:  # the region gate (an ONNX bundle without label_prob: _segment raises)
            label = confident_regions(label, label_prob, min_prob=floor)
        timer.lap("segmentation")
        return self._poses_from_labels(frames, rgb, depth, K, label, label_prob, timer)

    def _segment(self, rgb: Tensor) -> tuple[Tensor, Tensor | None]:
        """The label map ``(B, h, w)`` of the segmentation stage, and the label's probability where mask
        hypotheses or the region gate need it (``mask_components`` > 1, ``model.mask_min_prob`` > 0; else
        None)."""
        if self.mask_components > 1 or self.model_config.mask_min_prob > 0:  # their class mass / mean
            label, prob = (x.to(self.device) for x in self._backend.segment_with_prob(rgb))
            return label, prob
        return self._backend.segment(rgb).to(self.device), None

    def _poses_from_labels(self, frames: list[PreparedFrame], rgb: Tensor, depth: Tensor, K: Tensor, label: Tensor,
                           label_prob: Tensor | None, timer: StageTimer | _NoTimer | None = None,
                           icp_starts: str | None = None, icp_search_iters: int | None = None
                           ) -> list[list[ObjectPose]]:
        """Every stage after the segmentation, for the classes of ``label`` ``(B, h, w)`` (a class left out of
        it is not posed: the tracker poses only the objects it does not track); ``icp_starts``,
        ``icp_search_iters``: the depth refinement's start set and start search for this call (None: the
        estimator's; the tracker's detections and refreshes set their own)."""
        timer = timer or _NoTimer()
        B = len(frames)
        H, W = frames[0].rgb.shape[:2]
        be = self._backend
        generator = torch.Generator(device=self.device).manual_seed(self.model_config.sample_seed)
        props = self._glue.propose_and_crop(label, rgb, depth, K, generator, label_prob, self.mask_components)
        props = props.select(props.valid)  # no depth under the mask: not posed (DenseFusion's "lost")
        timer.lap("mask_crop")
        results: list[list[ObjectPose]] = [[] for _ in range(B)]
        if props.inst_frame.shape[0] == 0:
            for s in ("features", "fusion_heads", "refinement", "icp"):
                timer.lap(s)
            return results
        feats = be.features(props.rgb, props.mask, props.points, props.choose)
        timer.lap("features")
        R, t, conf, emb = be.fusion_heads(feats, props.points, props.choose, props.inst_class)
        pick = self._glue.choose(props, conf)  # one of each class's mask hypotheses (mask_components > 1)
        if pick is not None:
            props = props.select(pick)
            pick = pick.to(R.device)
            R, t, conf, emb = R[pick], t[pick], conf[pick], emb[pick]
        timer.lap("fusion_heads")
        for _ in range(self.refine_iters):
            R, t = be.refine(props.points, emb, props.inst_class, R.to(self.device), t.to(self.device))
        timer.lap("refinement")
        R, t = self._icp(props, R.to(self.device), t.to(self.device), (rgb, depth, K), generator, icp_starts,
                         icp_search_iters)
        keep = self._depth_check(props, R, t, depth, K)
        timer.lap("icp")
        masks = _upsample_masks(props.masks, props.stride, (H, W)).cpu().numpy()
        R_np = R.double().cpu().numpy()
        t_np = t.double().cpu().numpy()
        conf_np = conf.double().cpu().numpy()
        boxes = props.boxes.cpu().numpy()
        for i, (f, c) in enumerate(zip(props.inst_frame.tolist(), props.inst_class.tolist())):
            if not keep[i]:
                continue
            obj_id = self.obj_ids[c - 1]
            info = self.objects.get(obj_id)
            x0, y0 = max(0, int(boxes[i, 0])), max(0, int(boxes[i, 1]))
            x1, y1 = min(W, int(np.ceil(boxes[i, 2]))), min(H, int(np.ceil(boxes[i, 3])))
            results[f].append(ObjectPose(obj_id, info.name if info else default_name(obj_id), R_np[i], t_np[i],
                                         float(conf_np[i]), masks[i], (x0, y0, x1 - x0, y1 - y0)))
        for r in results:
            r.sort(key=lambda p: -p.confidence)
        return results

    def _icp(self, props, R: Tensor, t: Tensor, frames: tuple[Tensor, Tensor, Tensor],
             generator: torch.Generator, starts: str | None = None, search_iters: int | None = None
             ) -> tuple[Tensor, Tensor]:
        """``model.icp_iters`` iterations of depth refinement of the network's poses, for the objects
        whose model points are known (the others keep the network's pose), from ``icp_starts``' rotations
        (the result the depth image agrees with kept: the network's, unless another beats it by
        ``icp_start_margin``); ``frames``: the batch's (rgb, depth, K), from which
        ``model.icp_num_points`` observed points are drawn when set."""
        iters = self.icp_iters
        if iters <= 0:
            return R, t
        points, known = self._model_points()
        cls = props.inst_class
        n = self.icp_num_points
        observed = self._glue.depth_points(props, *frames, n, generator) if n > 0 else props.points
        _, depth, K = frames
        normals = self._model_normals()[cls] if self.icp_metric == "plane" else None
        return depth_refine(self.model_config, observed, points[cls], R, t, known[cls], depth, K, props.inst_frame,
                            iters=iters, starts=starts or self.icp_starts, margin=self.icp_start_margin,
                            metric=self.icp_metric, model_normals=normals, search_iters=search_iters)

    def _depth_check(self, props, R: Tensor, t: Tensor, depth: Tensor, K: Tensor) -> list[bool]:
        """Which final poses ``(I, 3, 3)``, ``(I, 3)`` m to report: all, or with ``model.min_depth_agreement``
        those the depth image ``(B, H, W)`` m agrees with at least that much (a mask on the wall, on a
        distractor or on another object poses a model the depth contradicts); an object without model
        points is kept."""
        floor = self.model_config.min_depth_agreement
        if floor is None:
            return [True] * int(R.shape[0])
        _, known = self._model_points()
        cls = props.inst_class.to(known.device)
        agreement = self._agreement(depth, K, props.inst_frame, cls, R, t)
        return ((agreement >= floor) | ~known[cls]).tolist()

    def _agreement(self, depth: Tensor, K: Tensor, frame: Tensor, cls: Tensor, R: Tensor, t: Tensor) -> Tensor:
        """The depth's agreement ``(I,)`` float64 with poses ``R`` ``(I, 3, 3)``, ``t`` ``(I, 3)`` m of classes
        ``cls`` ``(I,)`` in frames ``frame`` ``(I,)`` of ``depth`` ``(B, H, W)`` m
        (:func:`~mpf6d.geometry.multi_start_icp.depth_agreement` within ``model.icp_verify_distance``)."""
        points, _ = self._model_points()
        dev = points.device
        return depth_agreement(depth.to(dev), K.to(dev), frame.to(dev), points[cls.to(dev)],
                               torch.as_tensor(R, dtype=torch.float64, device=dev),
                               torch.as_tensor(t, dtype=torch.float64, device=dev),
                               self.model_config.icp_verify_distance)

    def _model_points(self) -> tuple[Tensor, Tensor]:
        """Model points per class ``(C+1, P, 3)`` metres and which classes have them ``(C+1,)``
        (:func:`~mpf6d.geometry.icp.class_point_table` of ``objects``); cached until :meth:`set_models`."""
        if self._icp_points is None:
            table, known = class_point_table([self.objects[o].points if o in self.objects else None
                                              for o in self.obj_ids])
            self._icp_points = (table.to(self.device), known.to(self.device))
        return self._icp_points

    def _model_normals(self) -> Tensor:
        """The normals ``(C+1, P, 3)`` of :meth:`_model_points`' points, row for row
        (:func:`~mpf6d.geometry.icp.class_normal_table`); cached until :meth:`set_models`."""
        if self._icp_normals is None:
            self._icp_normals = class_normal_table([self.objects[o].points if o in self.objects else None
                                                    for o in self.obj_ids]).to(self.device)
        return self._icp_normals

    icp_metric = _Checked(lambda v: _one_of(v, ICP_METRICS, "ICP metric"))
    icp_starts = _Checked(lambda v: _one_of(v, START_SETS, "ICP start set"))
    icp_start_margin = _Checked(_start_margin)
    mask_components = _Checked(_mask_components)

    @property
    def seg_test_flip(self) -> bool:
        if isinstance(self._backend, TorchBackend):
            return self._backend.seg.test_flip
        return bool(self.model_config.seg_test_flip)

    @seg_test_flip.setter
    def seg_test_flip(self, value: bool) -> None:
        if isinstance(self._backend, TorchBackend):
            self._backend.seg.test_flip = bool(value)
        elif bool(value) != bool(self.model_config.seg_test_flip):
            raise Mpf6dError(f"this ONNX bundle's segmentation graph was exported with seg_test_flip="
                             f"{bool(self.model_config.seg_test_flip)}; for the other, export a weights-only copy "
                             f"with `mpf6d export --weights-only --set model.seg_test_flip={str(bool(value)).lower()}` "
                             "and export that, or use the torch backend")

    @property
    def settings(self) -> InferenceSettings:
        """The inference settings this estimator runs with now, every one filled in (its attributes and its
        model config's other :data:`~mpf6d.checkpoint.INFERENCE_KEYS`; ``.to_dict()`` for JSON): what a
        figure of it was measured with."""
        return InferenceSettings(**{f: getattr(self, f) for f in FIELD_KEYS},
                                 model={k: getattr(self.model_config, k) for k in MODEL_KEYS})

    def apply(self, settings: InferenceSettings) -> None:
        """Use ``settings``' fields from now on (each sets the attribute of its name, checked as it is). Its
        ``model`` keys belong to the network, fixed when it was built (:meth:`from_checkpoint` /
        :meth:`from_onnx` take them): one that differs from :attr:`model_config`'s is refused."""
        for key, value in settings.model.items():
            if value != getattr(self.model_config, key):
                raise Mpf6dError(f"model.{key} is fixed when the network is built ({getattr(self.model_config, key)!r} "
                                 f"here): load the checkpoint with it (Estimator.from_checkpoint(settings=...), "
                                 f"`--set model.{key}=...`), or build the network from a config that has it")
        if settings.seg_test_flip is not None:
            self.seg_test_flip = settings.seg_test_flip  # first: an ONNX bundle may refuse it
        for f in FIELD_KEYS:
            value = getattr(settings, f)
            if value is not None and f != "seg_test_flip":
                setattr(self, f, value)

    def __repr__(self) -> str:
        return (f"Estimator({self.model_config.architecture}, {len(self.obj_ids)} objects, backend={self.backend}, "
                f"device={self.device}, refine_iters={self.refine_iters}, icp_iters={self.icp_iters}, "
                f"icp_num_points={self.icp_num_points}, icp_starts={self.icp_starts!r}, "
                f"icp_start_margin={self.icp_start_margin}, icp_metric={self.icp_metric!r}, "
                f"seg_test_flip={self.seg_test_flip}, mask_components={self.mask_components}, "
                f"from {self.source})")


def _upsample_masks(masks: Tensor, stride: int, size: tuple[int, int]) -> Tensor:
    from mpf6d.models.mpf6d import upsample_masks

    return upsample_masks(masks, stride, size)


def _object_infos(obj_ids: list[int], objects: Mapping[int, Any] | None) -> dict[int, ObjectInfoLite]:
    out: dict[int, ObjectInfoLite] = {}
    for o in obj_ids:
        m = (objects or {}).get(o)
        if m is None:
            continue
        surface = surface_points(m, OBJECT_POINTS) if isinstance(m, ObjectModel) else None
        pts = np.asarray(getattr(m, "points") if surface is None else surface, np.float64).reshape(-1, 3)
        diameter = float(getattr(m, "diameter", 0.0) or np.linalg.norm(pts.max(0) - pts.min(0)))
        out[int(o)] = ObjectInfoLite(int(o), str(getattr(m, "name", default_name(o))), diameter, pts,
                                     bool(getattr(m, "symmetric", False)))
    return out


def _with_refine_iters(settings: InferenceSettings | None, refine_iters: int | None) -> InferenceSettings:
    """``settings`` (none: the model's own) with the ``refine_iters`` argument, which is its field."""
    settings = settings or InferenceSettings()
    if refine_iters is None or refine_iters == settings.refine_iters:
        return settings
    if settings.refine_iters is not None:
        raise Mpf6dError(f"refine_iters given twice ({refine_iters} and the settings' {settings.refine_iters}): "
                         "keep one")
    return dataclasses.replace(settings, refine_iters=refine_iters)


def _config_with(config: dict, settings: InferenceSettings) -> dict:
    """The experiment config ``config`` with the settings in its model section (what the estimator runs)."""
    changes = settings.model_overrides()
    if not changes:
        return config
    from mpf6d.configtools import to_dict

    return {**config, "model": {**config.get("model", {}), **to_dict(changes)}}
