"""``mpf6d track``'s work: a stream of frames tracked, its poses per frame, the overlay video, the timing.

:func:`track_to_folder` runs a :class:`~mpf6d.inference.tracker.Tracker` over one stream (a folder of
RGB-D pairs, or one sequence of a dataset: a BOP scene, frames in order) and writes into ``out``:

* ``poses.jsonl``: one JSON line per frame (``frame``, ``scene_id``, ``im_id``, ``time_s``, and its poses
  as ``poses.json`` of ``mpf6d predict`` holds them, each with its ``state`` and depth ``agreement``);
* ``overlay.mp4`` or ``overlay.gif`` (``video``): the frames with the poses drawn;
* the returned :class:`TrackSummary` (frames, poses, frames/s, milliseconds per stage).
"""
from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mpf6d.errors import Mpf6dError
from mpf6d.inference.frames import BadFrame, Camera, InputFrame, file_depth_scale, prefetch
from mpf6d.inference.inputs import prepare_frame
from mpf6d.inference.tracker import TRACK_STAGES, TrackedPose, Tracker


@dataclass
class FrameRecord:
    """One tracked frame: its ids, wall seconds (reading excluded) and the poses."""

    name: str
    scene_id: int | None
    im_id: int | None
    seconds: float
    read_seconds: float
    poses: list[TrackedPose]
    stages_ms: dict[str, float]


@dataclass
class TrackSummary:
    """What a tracked stream produced: ``records`` per frame, and totals."""

    records: list[FrameRecord] = field(default_factory=list)
    video: Path | None = None
    seconds: float = 0.0  # wall seconds of tracking, frames read from disk included (end to end)

    def add(self, rec: FrameRecord) -> None:
        self.records.append(rec)
        self.seconds += rec.seconds + rec.read_seconds

    @property
    def frames(self) -> int:
        return len(self.records)

    @property
    def fps(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else 0.0

    def stage_ms(self) -> dict[str, float]:
        """Mean milliseconds per frame of each stage: ``read`` and :data:`TRACK_STAGES`."""
        n = max(1, self.frames)
        out = {"read": 1000.0 * sum(r.read_seconds for r in self.records) / n}
        out.update({k: sum(r.stages_ms.get(k, 0.0) for r in self.records) / n for k in TRACK_STAGES})
        return out


def record_to_json(rec: FrameRecord) -> dict:
    return {"frame": rec.name, "scene_id": rec.scene_id, "im_id": rec.im_id, "time_s": rec.seconds,
            "read_s": rec.read_seconds, "units": {"t": "m", "pose": "model to camera, m"},
            "stages_ms": rec.stages_ms, "poses": [p.to_dict() for p in rec.poses]}


def track_to_folder(est: Any, source: Iterable[InputFrame | BadFrame], out: Path, settings: Any = None,
                    camera: Camera | None = None, video: str | None = "overlay.mp4", video_fps: float = 15.0,
                    max_frames: int | None = None, report: Callable[[str], None] | None = None,
                    progress: bool = False, read_ahead: int = 2) -> TrackSummary:
    """Track ``source``'s frames in order (one stream) and write ``out`` (see the module docstring).

    Args:
        est: the estimator; settings: a :class:`~mpf6d.inference.track_settings.TrackSettings` (None: defaults).
        camera: default camera of frames without their own K / depth scale (as ``mpf6d predict``).
        video: file name of the overlay video in ``out`` (``.mp4`` or ``.gif``); None: none.
        max_frames: stop after this many frames.
        read_ahead: frames queued from ``source`` by a background thread, as a camera driver delivers them
            while the last one is posed (:func:`~mpf6d.inference.frames.prefetch`; 0: none); a record's
            ``read_s`` is then the wait for the next frame, not its reading.
        report: called with a line for each pose whose state is not ``tracked`` (detections) and for each
            object lost.
    """
    from mpf6d.inference.video import VideoWriter

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tracker = Tracker(est, settings)
    summary = TrackSummary()
    writer = VideoWriter(out / video, video_fps) if video else None
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(unit="frame", desc="track", dynamic_ncols=True, disable=None)
    previous: set[int] = set()
    it = prefetch(source, read_ahead)
    try:
        with open(out / "poses.jsonl", "w") as f:
            while max_frames is None or summary.frames < max_frames:
                t0 = time.perf_counter()
                try:
                    frame = next(it)  # the frame read from disk: part of the stream's time
                except StopIteration:
                    break
                if isinstance(frame, BadFrame):
                    raise frame.error
                K = frame.K if frame.K is not None else (camera.K if camera is not None else None)
                if K is None:
                    raise Mpf6dError(f"frame '{frame.name}' has no camera intrinsics (give --camera or --K)")
                scale = frame.depth_scale if frame.depth_scale is not None else file_depth_scale(frame.depth, camera)
                prepared = prepare_frame(frame.rgb, frame.depth, K, scale)
                t1 = time.perf_counter()
                poses = tracker.step_prepared(prepared)
                t2 = time.perf_counter()
                rec = FrameRecord(frame.name, frame.scene_id, frame.im_id, t2 - t1, t1 - t0, poses,
                                  dict(tracker.timings))
                summary.add(rec)
                f.write(json.dumps(record_to_json(rec)) + "\n")
                now = {p.obj_id for p in poses}
                if report is not None:
                    for p in poses:
                        if p.state != "tracked":
                            report(f"{frame.name}: {p.state} {p.name} (agreement {p.agreement:.2f})")
                    for obj_id in sorted(previous - now):
                        report(f"{frame.name}: lost {est.objects[obj_id].name if obj_id in est.objects else obj_id}")
                previous = now
                if writer is not None:
                    writer.append(est.draw(prepared, poses))
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(objects=len(poses), fps=f"{summary.fps:.1f}")
    finally:
        it.close()  # stops the reading thread
        if bar is not None:
            bar.close()
        if writer is not None:
            summary.video = writer.close()
    if summary.frames == 0:
        raise Mpf6dError("no frames to track", out)
    return summary


def sequence_indices(dataset: Any) -> dict[int, list[int]]:
    """The frames of each scene of an opened dataset split, in frame order: scene_id → dataset indices."""
    scenes: dict[int, list[tuple[int, int]]] = {}
    for i in range(len(dataset)):
        scene_id, im_id = dataset.frame_id(i)
        scenes.setdefault(int(scene_id), []).append((int(im_id), i))
    return {s: [i for _, i in sorted(v)] for s, v in sorted(scenes.items())}


def stack_stage_means(summaries: list[TrackSummary]) -> dict[str, float]:
    """Mean milliseconds per frame of each stage over several streams (frames weighted alike)."""
    frames = sum(s.frames for s in summaries)
    if frames == 0:
        return {}
    means = [(s.stage_ms(), s.frames) for s in summaries]
    return {k: sum(m[k] * n for m, n in means) / frames for k in ("read", *TRACK_STAGES)}
