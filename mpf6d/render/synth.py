"""The synthetic dataset generator behind ``mpf6d synth``: models in, a BOP dataset out.

Frames are rendered by worker processes (one per core; each a single-threaded llvmpipe context, which
scales almost linearly), each frame from a seed derived from (seed, split, index) — or, for the
sequences of a test split made with ``cfg.sequences``, from (seed, sequence, frame) (see
:mod:`mpf6d.render.sequence`) — so the bytes written do not depend on the number of workers or on
interruptions. Re-running into the same folder skips the finished frames; a folder that holds another
dataset (other models or settings) is refused.
"""
from __future__ import annotations

import hashlib
import json
import logging
import multiprocessing as mp
import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mpf6d.errors import ConfigError, DataError
from mpf6d.render.backgrounds import BackgroundSource
from mpf6d.render.bop_writer import finished_frames, merge_scene, prepare_scene_dirs, update_text, write_frame
from mpf6d.render.config import SynthConfig
from mpf6d.render.mesh import (MESH_SUFFIXES, RenderMesh, load_mesh, mesh_diameter, models_info_entry,
                               obj_id_from_name, write_bop_ply)

log = logging.getLogger(__name__)

MANIFEST = "mpf6d_synth.json"
MANIFEST_FORMAT = "mpf6d-synth/1"
SPLITS = ("train", "test")
SEQUENCE_SPLIT = "test"  # the split that --sequences fills
# Frames handed to a worker at a time: small enough for a smooth progress bar and little lost work.
CHUNK_FRAMES = 4


@dataclass
class ModelSet:
    """Annotated objects ready to render and to write to ``models/``."""

    obj_ids: list[int]
    names: list[str]
    meshes: list[RenderMesh]
    info: dict[int, dict]  # BOP models_info entries (mm)
    sources: list[str]


@dataclass
class SynthSummary:
    """What a run did: frames rendered now and skipped (already there), CPU seconds per stage (summed
    over workers), wall time (all of it, loading and process start included), and the steady rate: frames
    per second from the first finished chunk to the last (the start-up excluded)."""

    out: Path
    rendered: int
    skipped: int
    wall_s: float
    stage_s: dict[str, float] = field(default_factory=dict)
    steady_frames_per_s: float | None = None

    @property
    def frames_per_s(self) -> float:
        return self.rendered / self.wall_s if self.wall_s > 0 else 0.0


def load_models(models: str | Path, units: str = "auto") -> ModelSet:
    """Read the meshes of a folder (PLY/OBJ; ``models_info.json`` beside them supplies symmetries), or
    the embedded default objects for ``"default"``.

    Object ids: BOP file names ``obj_000005.ply`` give their number; otherwise 1..N in name order.
    Names: a ``"name"`` in ``models_info.json``, else the file's stem (``cat.ply`` → ``cat``); BOP file
    names of LineMOD's models get LineMOD's names (:mod:`mpf6d.data.names`). They go into the written
    ``models_info.json`` and from there into checkpoints, reports, overlays and ``poses.json``.
    Raises DataError (no meshes, unreadable mesh, ambiguous units).
    """
    if str(models) == "default":
        from mpf6d.render.default_objects import default_objects

        objs = default_objects()
        return ModelSet([o.obj_id for o in objs], [o.name for o in objs], [o.mesh for o in objs],
                        {o.obj_id: models_info_entry(o.mesh, o.symmetries, name=o.name) for o in objs},
                        ["default:" + o.name for o in objs])
    folder = Path(models)
    if not folder.is_dir():
        raise DataError("models folder does not exist (give a folder of .ply/.obj meshes, or 'default')", folder)
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in MESH_SUFFIXES and p.is_file())
    if not files:
        raise DataError("no .ply or .obj meshes in the models folder", folder)
    info_in: dict = {}
    info_path = folder / "models_info.json"
    if info_path.exists():
        try:
            info_in = {int(k): v for k, v in json.loads(info_path.read_text()).items()}
        except (ValueError, AttributeError) as e:
            raise DataError(f"malformed models_info.json ({e})", info_path) from None
    ids = [obj_id_from_name(p) for p in files]
    if None in ids or len(set(ids)) != len(ids):
        ids = list(range(1, len(files) + 1))
    meshes, info = [], {}
    for obj_id, path in zip(ids, files):
        file_units = units
        given = info_in.get(obj_id, {})
        if units == "auto" and "diameter" in given:
            # models_info.json is in mm (BOP): the mesh's own size tells the mesh's unit
            mesh = load_mesh(path, units="m")
            diameter = mesh_diameter(mesh.vertices)
            ratio = diameter / float(given["diameter"])
            file_units = "mm" if abs(ratio - 1) < 0.05 else ("m" if abs(ratio * 1000 - 1) < 0.05 else "auto")
            if file_units == "mm":
                mesh.vertices = mesh.vertices / np.float32(1000.0)
                diameter /= 1000.0
            if file_units != "auto":
                meshes.append(mesh)
                info[obj_id] = models_info_entry(mesh, given, diameter)
                continue
        mesh = load_mesh(path, units=file_units)
        meshes.append(mesh)
        info[obj_id] = models_info_entry(mesh, given)
    # (imported here: the render workers import this module and need none of mpf6d.data's dependencies)
    from mpf6d.data.names import names_from_models_info

    named = {o: {**info[o], **({"name": info_in[o]["name"]} if "name" in info_in.get(o, {}) else {})} for o in ids}
    names = names_from_models_info(named, known={o: p.stem for o, p in zip(ids, files)})
    for o in ids:
        info[o]["name"] = names[o]
    return ModelSet(ids, [names[o] for o in ids], meshes, info, [str(p) for p in files])


def warn_about_placement(models: ModelSet, cfg: SynthConfig) -> list[str]:
    """Warnings (logged, and returned) for meshes the scene placement will treat badly: objects are placed
    and kept in view by their model origin, and the camera stands ``cfg.distance`` metres from them, so a
    mesh whose geometry lies far from its origin (a part modelled in its assembly's frame) may fall outside
    the image, and one whose extent reaches half the nearest camera distance (or a wrong ``--units``) may
    be clipped or hold the camera inside it."""
    out = []
    for name, mesh in zip(models.names, models.meshes):
        v = np.asarray(mesh.vertices, dtype=np.float64)
        reach = float(np.linalg.norm(v, axis=1).max())
        centre = float(np.linalg.norm((v.min(0) + v.max(0)) / 2))
        size = float(np.linalg.norm(v.max(0) - v.min(0)))
        if centre > 0.5 * size:
            out.append(f"{name}: its geometry is centred {centre:.3g} m from its model origin (size {size:.3g} m): "
                       "objects are placed and kept in view by their origin, so it may fall outside the image; "
                       "re-centre the mesh (its poses refer to the origin)")
        if reach > 0.5 * cfg.distance[0]:
            out.append(f"{name}: it reaches {reach:.3g} m from its origin, against a nearest camera distance of "
                       f"{cfg.distance[0]:.3g} m: it may be clipped or hold the camera; check --units or raise "
                       "--distance")
    for line in out:
        log.warning("%s", line)
    return out


def _stage_models(models: ModelSet) -> tuple[Path, dict[str, str]]:
    """Write the BOP models folder into a temporary directory; returns it and the files' sha256."""
    tmp = Path(tempfile.mkdtemp(prefix="mpf6d_models_"))
    for obj_id, mesh in zip(models.obj_ids, models.meshes):
        write_bop_ply(mesh, tmp / f"obj_{obj_id:06d}.ply")

    def info_text(keep_names: bool) -> str:
        return json.dumps({str(k): {f: v for f, v in models.info[k].items() if keep_names or f != "name"}
                           for k in sorted(models.info)}, indent=2)

    (tmp / "models_info.json").write_text(info_text(True))
    digests = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(tmp.iterdir())}
    # names are labels, not rendering input: a dataset rendered before models_info.json carried them, or
    # from a renamed mesh, is the same dataset (its names are refreshed, see synthesize)
    digests["models_info.json"] = hashlib.sha256(info_text(False).encode()).hexdigest()
    return tmp, digests


def _identity(cfg: SynthConfig, digests: dict[str, str], backgrounds: BackgroundSource) -> dict:
    ident = cfg.identity()
    ident["backgrounds"] = backgrounds.fingerprint() if cfg.backgrounds else None
    return {"config": json.loads(json.dumps(ident)), "models": digests}


def _check_output(out: Path, identity: dict) -> dict | None:
    """The existing manifest when ``out`` holds this same dataset, None when ``out`` is new or empty;
    ConfigError when it holds something else."""
    if not out.exists():
        return None
    if not out.is_dir():
        raise ConfigError("output path exists and is not a folder", out)
    man_path = out / MANIFEST
    if not man_path.exists():
        if any(out.iterdir()):
            raise ConfigError(f"output folder is not empty and holds no {MANIFEST}: not an mpf6d synth dataset "
                              "(choose another --out)", out)
        return None
    try:
        manifest = json.loads(man_path.read_text())
    except ValueError:
        raise ConfigError(f"unreadable {MANIFEST}: choose another --out", out) from None
    if manifest.get("format") != MANIFEST_FORMAT:
        raise ConfigError(f"{MANIFEST} is of another format: choose another --out", out)
    if manifest.get("models") != identity["models"]:
        raise ConfigError("output folder holds a different dataset (other models): choose another --out or "
                          "delete it", out)
    old, new = manifest.get("config", {}), identity["config"]
    diff = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
    if diff:
        raise ConfigError(f"output folder holds a different dataset (other settings: {', '.join(diff)}): "
                          "choose another --out or delete it", out)
    return manifest


# ---- workers ------------------------------------------------------------------------------------------

_WORKER: dict = {}


def _init_worker(meshes: list[RenderMesh], obj_ids: list[int], cfg: SynthConfig, out: str) -> None:
    # one single-threaded llvmpipe context per process: processes, not GL threads, use the cores
    os.environ["LP_NUM_THREADS"] = "0"
    os.environ.setdefault("EGL_PLATFORM", "surfaceless")
    from mpf6d.render.frame import FrameRenderer

    _WORKER["renderer"] = FrameRenderer(meshes, obj_ids, cfg)
    _WORKER["cfg"] = cfg
    _WORKER["out"] = Path(out)


def _init_pool_worker(meshes: list[RenderMesh], obj_ids: list[int], cfg: SynthConfig, out: str) -> None:
    """:func:`_init_worker` for a pool's process: an error is kept for the first chunk to raise. (A pool
    whose initializer raises restarts the process forever and the run never ends, CPython issue 87472;
    raised from a task, the error reaches the main process.)"""
    try:
        _init_worker(meshes, obj_ids, cfg, out)
    except Exception as e:
        _WORKER["init_error"] = e


def holds_sequences(cfg: SynthConfig, split: str) -> bool:
    """Whether ``split`` holds sequences (the test split with ``cfg.sequences``) rather than still frames."""
    return bool(cfg.sequences) and split == SEQUENCE_SPLIT


def frames_per_scene(cfg: SynthConfig, split: str) -> int:
    """Frames per BOP scene folder of ``split``: a sequence's length, or ``cfg.frames_per_scene``."""
    return cfg.sequence_length if holds_sequences(cfg, split) else cfg.frames_per_scene


def _render_chunk(tasks: list[tuple[str, int]]) -> list[tuple[str, int, dict[str, float]]]:
    if "init_error" in _WORKER:
        raise _WORKER["init_error"]
    fr = _WORKER["renderer"]
    cfg: SynthConfig = _WORKER["cfg"]
    done = []
    for split, index in tasks:
        scene_id, im_id = divmod(index, frames_per_scene(cfg, split))
        # frame index of a sequence split: sequence × length + frame
        frame = fr.render_sequence(scene_id, im_id) if holds_sequences(cfg, split) else fr.render(split, index)
        t = dict(frame.timings)
        t.update(write_frame(_WORKER["out"], split, scene_id, im_id, frame, cfg.camera.K, cfg.depth_scale,
                             cfg.png_compression))
        done.append((split, index, t))
    return done


def available_cores() -> int:
    """CPU cores this process may run on (the affinity mask, which containers restrict)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


# ---- the run ------------------------------------------------------------------------------------------

def synthesize(models: str | Path, out: str | Path, cfg: SynthConfig, units: str = "auto",
               workers: int | None = None, progress: bool = True) -> SynthSummary:
    """Render (or complete) the BOP dataset ``out`` from the meshes in ``models`` (or ``"default"``).

    Everything is validated before anything is written: bad input raises Mpf6dError and leaves ``out``
    untouched. ``workers`` defaults to the number of CPU cores (:func:`available_cores`); 1 renders in
    this process.
    """
    start = time.perf_counter()
    cfg.validate()
    if units not in ("auto", "mm", "m"):
        raise ConfigError(f"--units {units!r}: expected auto, mm or m")
    model_set = load_models(models, units)
    warn_about_placement(model_set, cfg)
    backgrounds = BackgroundSource(cfg.backgrounds, seed=cfg.seed, photo_share=cfg.background_photo_share)
    # (imported here: the module must import without moderngl for the readers that use load_models)
    from mpf6d.render.renderer import check_headless_context

    check_headless_context()  # a missing EGL is said here, before anything is written or a worker starts
    out = Path(out)
    staged, digests = _stage_models(model_set)
    try:
        identity = _identity(cfg, digests, backgrounds)
        manifest = _check_output(out, identity)
        out.mkdir(parents=True, exist_ok=True)
        if manifest is None or not (out / "models").is_dir():
            if (out / "models").exists():
                shutil.rmtree(out / "models")
            shutil.copytree(staged, out / "models")
        else:  # the same dataset: bring its object names up to date
            update_text(out / "models" / "models_info.json", (staged / "models_info.json").read_text())
    finally:
        shutil.rmtree(staged, ignore_errors=True)
    cam = cfg.camera
    update_text(out / "camera.json", json.dumps({"cx": cam.cx, "cy": cam.cy, "depth_scale": cfg.depth_scale,
                                                "fx": cam.fx, "fy": cam.fy, "height": cam.height,
                                                "width": cam.width}, indent=2))
    counts = {"train": cfg.train_frames, "test": cfg.test_frames}
    n_seq = cfg.sequences
    if manifest is not None:  # a dataset only grows: keep frames (and sequences) an earlier run rendered
        counts = {s: max(counts[s], int(manifest.get("frames", {}).get(s, 0))) for s in SPLITS}
        if n_seq:
            n_seq = max(n_seq, int(manifest.get("sequences", {}).get("count", 0)))
    if n_seq:
        counts[SEQUENCE_SPLIT] = n_seq * cfg.sequence_length
    man = {"format": MANIFEST_FORMAT, **identity, "frames": counts,
           "objects": {str(i): n for i, n in zip(model_set.obj_ids, model_set.names)}}
    if n_seq:  # (absent for still test frames: their manifests stay as they were)
        man["sequences"] = {"split": SEQUENCE_SPLIT, "count": n_seq, "length": cfg.sequence_length}
    update_text(out / MANIFEST, json.dumps(man, indent=2))

    # what is left to do
    todo: list[tuple[str, int]] = []
    scenes: dict[tuple[str, int], set[int]] = {}
    skipped = 0
    for split in SPLITS:
        n = counts[split]
        per_scene = frames_per_scene(cfg, split)
        for scene_id in range((n + per_scene - 1) // per_scene):
            first = scene_id * per_scene
            ids = set(range(first, min(n, first + per_scene)))
            prepare_scene_dirs(out, split, scene_id)
            done = {first + i for i in finished_frames(out, split, scene_id)}
            skipped += len(ids & done)
            missing = sorted(ids - done)
            todo += [(split, i) for i in missing]
            scenes[(split, scene_id)] = set(missing)
    workers = max(1, min(workers or available_cores(), max(1, len(todo))))
    stage: dict[str, float] = {}
    rendered = 0
    first: tuple[float, int] | None = None  # (time, frames) when the first chunk came back
    chunks = [todo[i:i + CHUNK_FRAMES] for i in range(0, len(todo), CHUNK_FRAMES)]

    from tqdm import tqdm

    bar = tqdm(total=len(todo), unit="frame", desc="mpf6d synth", disable=not progress or not todo)
    pool = None
    try:
        if workers == 1:
            _init_worker(model_set.meshes, model_set.obj_ids, cfg, str(out))
            results = map(_render_chunk, chunks)
        else:
            ctx = mp.get_context("spawn")  # no GL state or torch threads inherited by fork
            pool = ctx.Pool(workers, initializer=_init_pool_worker,
                            initargs=(model_set.meshes, model_set.obj_ids, cfg, str(out)))
            results = pool.imap_unordered(_render_chunk, chunks)
        for chunk in results:
            for split, index, t in chunk:
                rendered += 1
                for k, v in t.items():
                    stage[k] = stage.get(k, 0.0) + v
                key = (split, index // frames_per_scene(cfg, split))
                scenes[key].discard(index)
                if not scenes[key]:
                    merge_scene(out, split, key[1])
            bar.update(len(chunk))
            if first is None:
                first = (time.perf_counter(), rendered)
        end = time.perf_counter()
    finally:
        bar.close()
        if pool is not None:
            pool.terminate()
            pool.join()
        if workers == 1 and "renderer" in _WORKER:
            _WORKER.pop("renderer").release()
        for split, scene_id in scenes:  # record whatever finished, also after an interruption
            merge_scene(out, split, scene_id)
    steady = None
    if first is not None and rendered > first[1] and end > first[0]:
        steady = (rendered - first[1]) / (end - first[0])
    return SynthSummary(out, rendered, skipped, time.perf_counter() - start, stage, steady)
