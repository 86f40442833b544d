"""Running an :class:`~mpf6d.inference.estimator.Estimator` over a frame source into an output folder.

Layout of ``OUT`` (what ``mpf6d predict`` writes)::

    OUT/<frame>/poses.json      the frame's poses (see :func:`poses_to_json`)
    OUT/<frame>/overlay.png     model points (green), 3D box, axes, name + confidence
    OUT/mpf6d_<dataset>-<split>.csv   BOP results CSV, for dataset input (t in mm, time per image in s)

``<frame>`` is the image stem for files, ``{scene_id:06d}_{im_id:06d}`` for dataset frames.
"""
from __future__ import annotations

import json
import re
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mpf6d.errors import Mpf6dError
from mpf6d.inference.frames import Camera, InputFrame, frames_from_dataset, frames_from_folder, parse_K, read_camera
from mpf6d.inference.frames import BadFrame, check_camera_size, file_depth_scale, read_depth, read_rgb

POSES_FORMAT = "mpf6d-poses"
POSES_FORMAT_VERSION = 1


@dataclass
class PredictSummary:
    """What :func:`predict_to_folder` did: frames, poses written, throughput, the CSV (dataset input)."""

    frames: int
    detections: int
    seconds: float
    csv_path: Path | None
    skipped: list[tuple[str, str]] = field(default_factory=list)  # (frame name, why) with skip_bad

    @property
    def fps(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else 0.0


def resolve_source(
    *,
    rgb: str | None = None,
    depth: str | None = None,
    frames: str | None = None,
    data: str | None = None,
    split: str | None = None,
    camera: str | None = None,
    K: str | None = None,
    depth_scale: float | None = None,
    skip_bad: bool = False,
) -> tuple[Iterator[InputFrame | BadFrame], Camera | None, Any]:
    """The frame iterator, default camera and (for ``data``) the opened dataset of ``mpf6d predict``'s
    input options. Exactly one input kind must be given; files need ``camera`` or ``K``. ``skip_bad``: a
    folder's unreadable pairs come as :class:`~mpf6d.inference.frames.BadFrame` (:func:`predict_to_folder`
    skips them) instead of stopping the iterator."""
    kinds = [name for name, v in (("--rgb/--depth", rgb or depth), ("--frames", frames), ("--data", data)) if v]
    if len(kinds) != 1:
        raise Mpf6dError("give exactly one input: --rgb FILE --depth FILE, --frames DIR, or --data PATH [--split S]"
                         + (f" (got {', '.join(kinds)})" if kinds else ""))
    if data:
        if camera or K or depth_scale is not None:
            raise Mpf6dError("--camera/--K/--depth-scale do not apply to --data (the dataset has its own cameras)")
        from mpf6d.data import open_dataset

        ds = open_dataset(data, split)
        return frames_from_dataset(ds, skip_bad=skip_bad), None, ds
    if split:
        raise Mpf6dError("--split applies only to --data")
    if camera and K:
        raise Mpf6dError("give --camera or --K, not both")
    if not (camera or K):
        raise Mpf6dError("image input needs the intrinsics: --camera camera.json or --K fx,fy,cx,cy")
    cam = read_camera(camera) if camera else Camera(K=parse_K(K))
    if depth_scale is not None:
        cam.depth_scale, cam.depth_scale_given = depth_scale, True
    if frames:
        return frames_from_folder(frames, cam, skip_bad=skip_bad), cam, None
    if not (rgb and depth):
        raise Mpf6dError("a single frame needs both --rgb and --depth")
    depth_image, rgb_image = read_depth(depth), read_rgb(rgb)
    check_camera_size(cam, rgb_image, rgb)
    frame = InputFrame(rgb=rgb_image, depth=depth_image, K=cam.K,
                       depth_scale=file_depth_scale(depth_image, cam), name=Path(rgb).stem)
    return iter([frame]), cam, None


def poses_to_json(frame: InputFrame, K: np.ndarray, poses: list, seconds: float, size_hw: tuple[int, int]) -> dict:
    """The ``poses.json`` document of one frame (t in metres, R row-major, 4×4 pose, box in pixels)."""
    return {
        "format": POSES_FORMAT,
        "format_version": POSES_FORMAT_VERSION,
        "frame": frame.name,
        "scene_id": frame.scene_id,
        "im_id": frame.im_id,
        "image_size": [int(size_hw[1]), int(size_hw[0])],
        "K": np.asarray(K, dtype=np.float64).tolist(),
        "time_s": float(seconds),
        "units": {"t": "m", "pose": "model to camera, m"},
        "poses": [p.to_dict() for p in poses],
    }


_NUMBER_LIST = re.compile(r"\[\s+([-+0-9.eE,\s]+?)\s+\]")


def dumps_poses(doc: dict) -> str:
    """JSON text of a poses document, one matrix row / vector per line (numbers are exact reprs)."""
    return _NUMBER_LIST.sub(lambda m: "[" + " ".join(m.group(1).split()) + "]", json.dumps(doc, indent=1)) + "\n"


def read_poses_json(path: str | Path) -> list[dict]:
    """The poses of a ``poses.json`` as dicts with numpy ``R (3, 3)``, ``t (3,)`` m, ``pose (4, 4)``."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise Mpf6dError(f"cannot read poses file ({e})", path) from None
    if doc.get("format") != POSES_FORMAT:
        raise Mpf6dError("not an mpf6d poses.json (no 'format: mpf6d-poses')", path)
    out = []
    for p in doc["poses"]:
        q = dict(p)
        q["R"], q["t"], q["pose"] = np.asarray(p["R"]), np.asarray(p["t"]), np.asarray(p["pose"])
        out.append(q)
    return out


def bop_csv_name(dataset: Any, method: str = "mpf6d") -> str:
    """BOP's results file name ``{method}_{dataset}-{split}.csv`` (dataset = the dataset folder's name)."""
    name = Path(dataset.path).name.replace("_", "-") or "dataset"
    return f"{method}_{name}-{str(dataset.split).replace('_', '-')}.csv"


def describe_pose(p: Any) -> str:
    """One line for a person: name, obj_id, confidence, translation (m) and rotation as a rotation vector
    (axis × angle, degrees) of an :class:`~mpf6d.inference.estimator.ObjectPose`."""
    import cv2

    rvec = cv2.Rodrigues(np.asarray(p.R, np.float64))[0][:, 0]
    t = np.asarray(p.t, np.float64)
    return (f"{p.name} (obj {p.obj_id}) confidence {p.confidence:.2f}  t = [{t[0]:+.3f} {t[1]:+.3f} {t[2]:+.3f}] m  "
            f"R = rotvec [{' '.join(f'{v:+.1f}' for v in np.degrees(rvec))}] deg")


def predict_to_folder(
    est: Any,
    source: Iterable[InputFrame],
    out: Path,
    camera: Camera | None = None,
    dataset: Any = None,
    max_frames: int | None = None,
    overlays: bool = True,
    progress: bool = False,
    overlay_frames: int | None = None,
    report: Callable[[str], None] | None = None,
    skip_bad: bool = False,
) -> PredictSummary:
    """Estimate poses on every frame of ``source``; write poses.json, overlays and (dataset) the BOP CSV.

    Args:
        est: the estimator.
        source: frames (:mod:`mpf6d.inference.frames`).
        out: output folder (created).
        camera: default camera for frames without their own K / depth scale (its depth scale applies to
            integer depth images, and to float ones only when given for them: ``Camera.depth_scale_given``).
        dataset: the opened dataset when ``source`` comes from one (enables the BOP CSV).
        max_frames: stop after this many frames.
        overlays: write overlay PNGs; ``overlay_frames`` limits them to the first N frames.
        progress: show a tqdm bar with frames/s.
        report: called with one line per pose (:func:`describe_pose`, the frame's name first) and one for a
            frame without any (the CLI passes ``tqdm.write``, which prints above the progress bar).
        skip_bad: a frame that cannot be read or fails the input checks (a :class:`~mpf6d.errors.Mpf6dError`,
            e.g. a corrupt image, a depth of another size or unit) is reported, left out and listed in
            :attr:`PredictSummary.skipped` instead of stopping the run (``source`` may yield
            :class:`~mpf6d.inference.frames.BadFrame` for what it could not read).
    """
    from mpf6d.evaluation.bop_csv import PoseEstimate, write_bop_results
    from mpf6d.inference.visualize import write_png

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    total = len(dataset) if dataset is not None else None
    if total is not None and max_frames is not None:
        total = min(total, max_frames)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, unit="frame", desc="predict", dynamic_ncols=True, disable=None)  # off when not a TTY
    estimates: list[PoseEstimate] = []
    skipped: list[tuple[str, str]] = []
    n_frames = n_dets = 0
    spent = 0.0

    def skip(name: str, error: Mpf6dError) -> None:
        skipped.append((name, str(error)))
        if report is not None:
            report(f"{name}: skipped: {error}")

    try:
        for frame in source:
            if max_frames is not None and n_frames + len(skipped) >= max_frames:
                break
            if isinstance(frame, BadFrame):
                skip(frame.name, frame.error)
                continue
            K = frame.K if frame.K is not None else (camera.K if camera is not None else None)
            if K is None:
                raise Mpf6dError(f"frame '{frame.name}' has no camera intrinsics (give --camera or --K)")
            # the camera's scale counts integer units: a float depth image (metres) is read without it
            scale = frame.depth_scale if frame.depth_scale is not None else file_depth_scale(frame.depth, camera)
            t0 = time.perf_counter()
            try:
                poses, prepared = est.predict_prepared(frame.rgb, frame.depth, K, depth_scale=scale)
            except Mpf6dError as e:  # the input checks (sizes, units, K): this frame only
                if not skip_bad:
                    raise
                skip(frame.name, e)
                continue
            seconds = time.perf_counter() - t0
            spent += seconds
            fdir = out / frame.name
            fdir.mkdir(parents=True, exist_ok=True)
            doc = poses_to_json(frame, prepared.K, poses, seconds, prepared.rgb.shape[:2])
            (fdir / "poses.json").write_text(dumps_poses(doc))
            if overlays and (overlay_frames is None or n_frames < overlay_frames):
                write_png(fdir / "overlay.png", est.draw(prepared, poses))
            if frame.scene_id is not None and frame.im_id is not None:
                estimates += [PoseEstimate(frame.scene_id, frame.im_id, p.obj_id, p.confidence, p.R, p.t, seconds)
                              for p in poses]
            if report is not None:
                lines = [f"{frame.name}: {describe_pose(p)}" for p in poses] or [f"{frame.name}: no known object found"]
                for line in lines:
                    report(line)
            n_frames += 1
            n_dets += len(poses)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(poses=n_dets)
    finally:
        if bar is not None:
            bar.close()
    if n_frames == 0:
        raise Mpf6dError("no frames to predict on" + (f" ({len(skipped)} skipped: the first, {skipped[0][0]}: "
                                                       f"{skipped[0][1]})" if skipped else ""), out)
    csv_path = None
    if dataset is not None:
        csv_path = out / bop_csv_name(dataset)
        write_bop_results(csv_path, estimates)
    return PredictSummary(frames=n_frames, detections=n_dets, seconds=spent, csv_path=csv_path, skipped=skipped)
