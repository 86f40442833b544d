"""ONNX export of the network stages, checked against PyTorch, and the bundle it writes.

``export_onnx(model, ..., out="model.onnx")`` writes one graph per network stage of
:mod:`mpf6d.inference.stages` next to a manifest::

    model.segmentation.onnx   rgb (B, 3, H, W) [0, 1] → logits (B, C+1, h, w), label (B, h, w)
    model.features.onnx       rgb (I, 3, S, S), mask (I, 1, S, S), points (I, N, 3), choose (I, N) → feat0, feat1, ...
    model.fusion_heads.onnx   feat0, ..., points, choose, inst_class (I,) → R (I, 3, 3), t (I, 3), conf (I,), emb (I, E, N)
    model.refinement.onnx     points, emb, inst_class, R, t → R_refined, t_refined (one iteration, looped in Python)
    model.json                manifest: format, versions, config, obj_ids, objects, stage files, check results

B, H, W and I are dynamic; S and N are the config's. The glue between stages (mask post-processing,
crops, point sampling, the refinement loop) stays in Python and is shared with the PyTorch backend.
Opset 18. Exporter: TorchScript-based where it can (fast), else ``torch.export``-based (see :func:`export_onnx`).
"""
from __future__ import annotations

import json
import logging
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from mpf6d import __version__
from mpf6d.checkpoint import refiner_trained
from mpf6d.errors import Mpf6dError
from mpf6d.inference.network import load_network
from mpf6d.inference.stages import NETWORK_STAGES, FeatureStage, HeadsStage, RefinerStage, SegmentationStage
from mpf6d.models.config import ModelConfig

log = logging.getLogger(__name__)

MANIFEST_FORMAT = "mpf6d-onnx"
MANIFEST_FORMAT_VERSION = 1
OPSET = 18
EXPORTERS = ("auto", "torchscript", "dynamo")
# A float32 graph and its PyTorch module agree to rounding; more than this is an export bug.
DEFAULT_TOLERANCE = 1e-4
_MAX_DYNAMIC = 4096
_MIN_SIDE_PX = 32


@dataclass
class ExportResult:
    """What :func:`export_onnx` wrote and how close each graph is to PyTorch.

    Attributes:
        manifest: the ``.json`` manifest; files: stage → ``.onnx`` path.
        max_abs_diff: stage → largest absolute difference between onnxruntime's and PyTorch's float
            outputs on the check inputs (a different batch / image size than the export inputs).
        output_scale: stage → largest absolute PyTorch output (float32 rounding grows with it: an
            untrained network's logits reach thousands).
    """

    manifest: Path
    files: dict[str, Path]
    max_abs_diff: dict[str, float]
    output_scale: dict[str, float]

    @property
    def worst(self) -> float:
        """Largest max abs difference over the stages."""
        return max(self.max_abs_diff.values()) if self.max_abs_diff else 0.0

    @property
    def worst_relative(self) -> float:
        """Largest max abs difference relative to the stage's output magnitude (at least 1)."""
        return max((d / max(1.0, self.output_scale.get(s, 1.0)) for s, d in self.max_abs_diff.items()), default=0.0)


def bundle_paths(out: str | Path) -> tuple[Path, dict[str, Path]]:
    """Manifest and stage files of a bundle named ``out`` (``model.onnx``, ``model.json`` or ``model``; a
    name's own dots stay: ``lm.v1.onnx`` → ``lm.v1.json``, ``lm.v1.<stage>.onnx``)."""
    out = Path(out)
    stem = out.with_suffix("") if out.suffix in (".onnx", ".json") else out
    return stem.parent / f"{stem.name}.json", {s: stem.parent / f"{stem.name}.{s}.onnx" for s in NETWORK_STAGES}


def sample_inputs(cfg: ModelConfig, num_classes: int, frames: int, instances: int, image_size: tuple[int, int],
                  seed: int = 0) -> dict[str, tuple[Tensor, ...]]:
    """Plausible inputs of each stage (random RGB, a cloud ~0.5 m away, valid cells and classes)."""
    g = torch.Generator().manual_seed(seed)
    H, W = image_size
    S, N, I = cfg.crop_size, cfg.num_points, instances
    rgb = torch.rand(frames, 3, H, W, generator=g)
    crop = torch.rand(I, 3, S, S, generator=g)
    mask = (torch.rand(I, 1, S, S, generator=g) > 0.3).float()
    points = torch.randn(I, N, 3, generator=g) * 0.03 + torch.tensor([0.0, 0.0, 0.5])
    choose = torch.randint(0, S * S, (I, N), generator=g)
    inst_class = torch.randint(1, num_classes + 1, (I,), generator=g)
    return {"segmentation": (rgb,), "features": (crop * mask, mask, points, choose), "points": (points,),
            "choose": (choose,), "inst_class": (inst_class,)}


def _export_one(module: nn.Module, args: tuple[Tensor, ...], path: Path, input_names: list[str],
                output_names: list[str], dynamic_axes: dict[str, dict[int, str]], exporter: str) -> None:
    """Export one stage; ``dynamic_axes`` names the dynamic dims of each input (e.g. ``{"rgb": {0: "B"}}``)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    if exporter == "auto":
        try:
            return _export_one(module, args, path, input_names, output_names, dynamic_axes, "torchscript")
        except Mpf6dError as e:
            log.info("TorchScript exporter failed on %s (%s); using the dynamo exporter", path.name, e)
            return _export_one(module, args, path, input_names, output_names, dynamic_axes, "dynamo")
    try:
        if exporter == "torchscript":
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # its deprecation notice; the graphs are checked below
                torch.onnx.export(module, args, str(tmp), dynamo=False, opset_version=OPSET, input_names=input_names,
                                  output_names=output_names, dynamic_axes=dynamic_axes, do_constant_folding=True)
        else:
            logging.getLogger("onnxscript").setLevel(logging.WARNING)  # its optimiser logs every pass at INFO
            dims: dict[str, torch.export.Dim] = {}

            def dim(name: str) -> torch.export.Dim:
                lo = _MIN_SIDE_PX if name in ("H", "W") else 1
                return dims.setdefault(name, torch.export.Dim(name, min=lo, max=_MAX_DYNAMIC))

            specs = tuple({ax: dim(n) for ax, n in dynamic_axes.get(name, {}).items()} for name in input_names)
            if type(module).forward.__code__.co_flags & 0x04:  # forward(*args): one entry for the varargs
                specs = (specs,)
            torch.onnx.export(module, args, str(tmp), dynamo=True, external_data=False, opset_version=OPSET,
                              input_names=input_names, output_names=output_names, dynamic_shapes=specs,
                              verbose=False)
    except Exception as e:  # noqa: BLE001 - exporter failures surface as many types
        tmp.unlink(missing_ok=True)
        first = str(e).strip().splitlines()[0][:300] if str(e).strip() else ""
        raise Mpf6dError(f"ONNX export failed ({type(e).__name__}: {first})", path) from None
    tmp.replace(path)


def _max_diff(a: list[Tensor] | tuple[Tensor, ...], b: list[Tensor] | tuple[Tensor, ...]) -> float:
    worst = 0.0
    for x, y in zip(a, b):
        if x.dtype.is_floating_point and x.numel():
            worst = max(worst, float((x.float() - y.float()).abs().max()))
    return worst


def _max_abs(a: list[Tensor] | tuple[Tensor, ...]) -> float:
    return max((float(x.abs().max()) for x in a if x.dtype.is_floating_point and x.numel()), default=0.0)


def export_onnx(model: nn.Module, out: str | Path, *, config: dict, obj_ids: list[int], objects: list[dict],
                image_size: tuple[int, int] | None = None, tolerance: float = DEFAULT_TOLERANCE,
                exporter: str = "auto", refiner_trained: bool = True) -> ExportResult:
    """Export the four network stages of ``model`` to ONNX, check them against PyTorch, write the manifest.

    Args:
        model: the network (eval mode is set; on CPU for export).
        out: bundle name (``model.onnx`` → ``model.<stage>.onnx`` + ``model.json``).
        config: the resolved experiment config dict (stored in the manifest).
        obj_ids: class k+1 → ``obj_ids[k]``; objects: per object ``{obj_id, name, diameter, symmetric,
            points (P, 3) list in metres}`` for overlays without the checkpoint.
        image_size: ``(H, W)`` of the export example (default the config's ``image_size``).
        tolerance: largest accepted max abs difference relative to the output magnitude (at least 1);
            a larger one raises :class:`Mpf6dError`.
        exporter: ``"torchscript"`` (``torch.onnx.export(dynamo=False)``: ~1–2 s per graph here),
            ``"dynamo"`` (the ``torch.export``-based exporter: same graphs within float rounding, ~15–30 s
            per graph on 2 CPU cores), or ``"auto"``: TorchScript, and dynamo for a graph TorchScript
            cannot export (DenseFusion's pyramid pooling to bins that do not divide the feature map).
            All are checked against PyTorch the same way.
        refiner_trained: whether the refiner was ever trained (:func:`mpf6d.checkpoint.refiner_trained`);
            stored in the manifest so that ``Estimator.from_onnx`` runs 0 refiner iterations for an
            untrained one, as the checkpoint path does.
    """
    if exporter not in EXPORTERS:
        raise Mpf6dError(f"unknown exporter '{exporter}' (known: {', '.join(EXPORTERS)})")
    model = model.cpu().eval()
    cfg: ModelConfig = model.cfg
    C = model.num_classes
    H, W = image_size or tuple(cfg.image_size)
    manifest, files = bundle_paths(out)
    ex = sample_inputs(cfg, C, frames=1, instances=2, image_size=(H, W), seed=0)
    seg = SegmentationStage(model, with_logits=True).eval()  # logits too: the export check compares them
    feat, heads, ref = FeatureStage(model).eval(), HeadsStage(model).eval(), RefinerStage(model).eval()
    with torch.no_grad():
        features = feat(*ex["features"])
        R, t, conf, emb = heads(*features, ex["points"][0], ex["choose"][0], ex["inst_class"][0])
    feat_names = [f"feat{k}" for k in range(len(features))]
    heads_in = (*features, ex["points"][0], ex["choose"][0], ex["inst_class"][0])
    ref_in = (ex["points"][0], emb, ex["inst_class"][0], R, t)
    log.info("exporting %s (%d classes) to %s.*.onnx with the %s exporter", config.get("name", "model"), C,
             manifest.with_suffix(""), exporter)
    inst = {0: "I"}
    _export_one(seg, ex["segmentation"], files["segmentation"], ["rgb"], ["logits", "label", "label_prob"],
                {"rgb": {0: "B", 2: "H", 3: "W"}}, exporter)
    _export_one(feat, ex["features"], files["features"], ["rgb", "mask", "points", "choose"], feat_names,
                {n: inst for n in ("rgb", "mask", "points", "choose")}, exporter)
    heads_names = feat_names + ["points", "choose", "inst_class"]
    _export_one(heads, heads_in, files["fusion_heads"], heads_names, ["R", "t", "conf", "emb"],
                {n: inst for n in heads_names}, exporter)
    ref_names = ["points", "emb", "inst_class", "R", "t"]
    _export_one(ref, ref_in, files["refinement"], ref_names, ["R_refined", "t_refined"],
                {n: inst for n in ref_names}, exporter)
    diffs, scales = check_against_torch(model, files, image_size=(H, W))
    doc = {
        "format": MANIFEST_FORMAT,
        "format_version": MANIFEST_FORMAT_VERSION,
        "mpf6d_version": __version__,
        "torch_version": torch.__version__,
        "opset": OPSET,
        "exporter": exporter,
        "config": config,
        "obj_ids": [int(o) for o in obj_ids],
        "objects": objects,
        "refiner_trained": bool(refiner_trained),
        "stages": {s: p.name for s, p in files.items()},
        "feature_outputs": len(features),
        "max_abs_diff": diffs,
        "output_scale": scales,
    }
    result = ExportResult(manifest, files, diffs, scales)
    if result.worst_relative > tolerance:
        # no manifest for graphs that failed the check (nor an earlier bundle's beside them): nothing loads them
        manifest.unlink(missing_ok=True)
        raise Mpf6dError(f"exported graphs differ from PyTorch by up to {result.worst_relative:.3g} relative to "
                         f"their outputs (> {tolerance:g}): "
                         + ", ".join(f"{k} {v:.3g} of {scales[k]:.3g}" for k, v in diffs.items())
                         + "; no manifest written, so the bundle does not load", manifest)
    manifest.write_text(json.dumps(doc, indent=1) + "\n")
    return result


def check_against_torch(model: nn.Module, files: dict[str, Path], image_size: tuple[int, int],
                        frames: int = 2, instances: int = 3, seed: int = 1) -> tuple[dict[str, float], dict[str, float]]:
    """Max abs difference per stage between onnxruntime and PyTorch, on inputs of another batch size,
    instance count and image size than the export example (so the dynamic axes are exercised), and the
    largest absolute PyTorch output per stage."""
    import onnxruntime as ort

    model = model.cpu().eval()
    H, W = image_size
    H2, W2 = max(32, H - 8 * (model.cfg.seg_input_downsample or 1)), W  # a different image height
    ex = sample_inputs(model.cfg, model.num_classes, frames, instances, (H2, W2), seed)
    sess = {s: ort.InferenceSession(str(p), providers=["CPUExecutionProvider"]) for s, p in files.items()}

    def run(stage: str, named: dict[str, Tensor]) -> list[Tensor]:
        names = [i.name for i in sess[stage].get_inputs()]
        return [torch.from_numpy(o) for o in sess[stage].run(None, {n: named[n].numpy() for n in names})]

    feat, heads, ref = FeatureStage(model), HeadsStage(model), RefinerStage(model)
    with torch.inference_mode():
        seg_t = SegmentationStage(model, with_logits=True)(ex["segmentation"][0])
        rgb, mask, points, choose = ex["features"]
        f_t = feat(rgb, mask, points, choose)
        inst_class = ex["inst_class"][0]
        h_t = heads(*f_t, points, choose, inst_class)
        r_t = ref(points, h_t[3], inst_class, h_t[0], h_t[1])
    seg_o = run("segmentation", {"rgb": ex["segmentation"][0]})
    f_o = run("features", {"rgb": rgb, "mask": mask, "points": points, "choose": choose})
    named = {f"feat{k}": f for k, f in enumerate(f_t)}
    named.update(points=points, choose=choose, inst_class=inst_class)
    h_o = run("fusion_heads", named)
    r_o = run("refinement", {"points": points, "emb": h_t[3], "inst_class": inst_class, "R": h_t[0], "t": h_t[1]})
    pairs = {"segmentation": (seg_t[:1], seg_o[:1]), "features": (f_t, f_o), "fusion_heads": (h_t, h_o),
             "refinement": (r_t, r_o)}
    return ({s: _max_diff(a, b) for s, (a, b) in pairs.items()}, {s: _max_abs(a) for s, (a, _) in pairs.items()})


def _dotted_legacy_manifest(path: str | Path, files: dict[str, Path]) -> Path | None:
    """The manifest a bundle with dots in its name got before 2026-12-22 (``lm.v1.onnx`` → ``lm.json``), when
    it names exactly this bundle's stage files; else None."""
    out = Path(path)
    stem = out.with_suffix("") if out.suffix in (".onnx", ".json") else out
    legacy = stem.with_suffix(".json")
    if not legacy.is_file():
        return None
    try:
        stages = json.loads(legacy.read_text()).get("stages")
    except (json.JSONDecodeError, AttributeError):
        return None
    return legacy if stages == {s: p.name for s, p in files.items()} else None


def read_manifest(path: str | Path) -> dict:
    """A bundle's manifest (``model.json``, or ``model.onnx`` naming the bundle), checked."""
    manifest, files = bundle_paths(path)
    if not manifest.is_file():
        manifest = _dotted_legacy_manifest(path, files) or manifest
    if not manifest.is_file():
        raise Mpf6dError("ONNX manifest not found (export with `mpf6d export --checkpoint C --out model.onnx`)",
                         manifest)
    try:
        doc = json.loads(manifest.read_text())
    except json.JSONDecodeError as e:
        raise Mpf6dError(f"malformed manifest JSON at line {e.lineno}: {e.msg}", manifest) from None
    if doc.get("format") != MANIFEST_FORMAT:
        raise Mpf6dError(f"not an mpf6d ONNX manifest (no 'format: {MANIFEST_FORMAT}')", manifest)
    if int(doc.get("format_version", -1)) > MANIFEST_FORMAT_VERSION:
        raise Mpf6dError(f"manifest format {doc.get('format_version')} is newer than this mpf6d reads "
                         f"({MANIFEST_FORMAT_VERSION}); upgrade mpf6d", manifest)
    doc["files"] = {s: manifest.parent / name for s, name in doc["stages"].items()}
    doc["path"] = manifest
    return doc


def objects_for_manifest(objects: dict) -> list[dict]:
    """Checkpoint :class:`~mpf6d.checkpoint.ObjectInfo` values → JSON-ready dicts (points in metres)."""
    return [{"obj_id": int(o.obj_id), "name": str(o.name), "diameter": float(o.diameter),
             "symmetric": bool(o.symmetric), "points": np.asarray(o.points, np.float64).round(6).tolist()}
            for o in objects.values()]


def export_checkpoint(path: str | Path, out: str | Path, *, exporter: str = "auto",
                      image_size: tuple[int, int] | None = None, tolerance: float = DEFAULT_TOLERANCE) -> ExportResult:
    """Export a trained checkpoint's network (see :func:`export_onnx`); the manifest carries its config,
    objects and versions, so ``Estimator.from_onnx(manifest)`` needs nothing else."""
    model, ckpt = load_network(path)
    return export_onnx(model, out, config=ckpt.config, obj_ids=ckpt.obj_ids, objects=objects_for_manifest(ckpt.objects),
                       image_size=image_size, tolerance=tolerance, exporter=exporter,
                       refiner_trained=refiner_trained(ckpt))
