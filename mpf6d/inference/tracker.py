"""Tracking objects through an RGB-D stream: the full pipeline once, then last frame's pose and the depth.

A still-frame estimate (:meth:`Estimator.predict`) pays for the segmentation, the network and the
multi-start depth refinement on every frame. In a stream, last frame's pose moved by a motion model is a
far better start than any set of rotations, so :class:`Tracker` runs per frame:

1. **Detection frames** (the first, and every ``detect_every``-th after it): the segmentation on the whole
   frame. Classes it finds that are not tracked are posed by the estimator's full pipeline (network,
   refiner, multi-start depth refinement) and start a track (state ``detected``, or ``redetected`` for an
   object tracked before); tracked classes it does not find count a miss (two in a row: lost).
2. **Every frame, for each track**: the predicted pose (constant velocity, ``motion_damping`` of last
   frame's motion carried forward); the depth pixels in the window of the object's projected model points
   whose 3-D points lie within ``association_distance`` of the model surface at the predicted pose (an
   occluder in front, or the table behind, is farther than that); trimmed ICP of those points to the model
   from the predicted pose (point to plane as the checkpoint's ``icp_metric``); and a check: fewer than
   ``min_points`` associated points (fully occluded, out of view) or a depth agreement
   (:func:`~mpf6d.geometry.multi_start_icp.depth_agreement`) under ``min_agreement`` loses the track.

No segmentation or network runs on the frames between detections; the depth keeps each pose registered to
what the camera sees, so a pose does not drift as an integrated motion would. Poses are
:class:`TrackedPose` objects (an :class:`~mpf6d.inference.poses.ObjectPose` with its ``state``).
"""
from __future__ import annotations

import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from mpf6d.errors import ConfigError, Mpf6dError
from mpf6d.geometry.icp import icp_refine
from mpf6d.geometry.multi_start_icp import depth_agreement
from mpf6d.inference.frames import iter_frames
from mpf6d.inference.inputs import PreparedFrame, prepare_frame
from mpf6d.inference.poses import ObjectPose

#: the states of a :class:`TrackedPose`
STATES = ("detected", "tracked", "redetected")
#: the stages a frame's time is split into (:attr:`Tracker.timings`), milliseconds
TRACK_STAGES = ("detect_segmentation", "detect_poses", "associate", "icp", "check")


@dataclass
class TrackSettings:
    """How :class:`Tracker` follows objects (lengths in metres, counts per frame).

    Attributes:
        detect_every: the segmentation of the whole frame runs on every this many frames (new objects,
            objects coming back, misses of tracked ones); 1: every frame.
        icp_iters: ICP iterations per frame from the predicted pose.
        icp_max_distance: (first, last) iteration's pair threshold, metres (tighter than a detection's:
            the start is last frame's pose).
        association_distance: a depth point within this of the model surface at the predicted pose is
            the object's, metres.
        window_margin: pixels added around the projected model points' box where depth is read.
        num_points: observed points registered per object (drawn from the associated ones).
        min_points: fewer associated depth points than this loses the track (occluded, out of view).
        min_agreement: the depth agreement of the tracked pose below this loses the track (share of model
            points confirmed less contradicted, :func:`~mpf6d.geometry.multi_start_icp.depth_agreement`).
        max_misses: detection frames in a row whose segmentation does not find a tracked object before
            it is lost.
        motion_damping: the share of last frame's motion (rotation angle and translation) carried forward
            into the predicted pose; 0: the last pose itself.
        depth_stride: every this many pixels of the window are read (2: a quarter of them).
    """

    detect_every: int = 4
    icp_iters: int = 10
    icp_max_distance: tuple[float, float] = (0.02, 0.005)
    association_distance: float = 0.02
    window_margin: int = 12
    num_points: int = 500
    min_points: int = 60
    min_agreement: float = 0.1
    max_misses: int = 2
    motion_damping: float = 1.0
    depth_stride: int = 2

    def validate(self) -> None:
        for name in ("detect_every", "num_points", "min_points", "max_misses", "depth_stride"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"tracking: {name} must be ≥ 1, got {getattr(self, name)}")
        if self.icp_iters < 0:
            raise ConfigError(f"tracking: icp_iters must be ≥ 0, got {self.icp_iters}")
        if not self.association_distance > 0:
            raise ConfigError(f"tracking: association_distance must be > 0 m, got {self.association_distance}")
        if not 0.0 <= self.motion_damping <= 1.0:
            raise ConfigError(f"tracking: motion_damping must be in [0, 1], got {self.motion_damping}")


@dataclass
class TrackedPose(ObjectPose):
    """An :class:`~mpf6d.inference.poses.ObjectPose` of a stream: ``state`` is ``detected`` (the full
    pipeline found it), ``redetected`` (found again after it was lost) or ``tracked`` (followed from last
    frame's pose); ``agreement``: the depth agreement of the pose (share of model points)."""

    state: str = "tracked"
    agreement: float = 0.0

    def to_dict(self) -> dict:
        return {**super().to_dict(), "state": self.state, "agreement": float(self.agreement)}


@dataclass
class _Track:
    obj_id: int
    cls: int
    pose: np.ndarray  # (4, 4) model → camera, metres
    prev: np.ndarray | None = None
    misses: int = 0
    confidence: float = 0.0


@dataclass
class _Seen:
    """What the tracker has seen of a stream: objects tracked once (a later detection is a re-detection)."""

    ever: set[int] = field(default_factory=set)


def predicted_pose(pose: np.ndarray, prev: np.ndarray | None, damping: float) -> np.ndarray:
    """Constant velocity: ``pose`` ``(4, 4)`` (metres) moved again by last frame's motion D = pose · prev⁻¹
    (camera frame), scaled by ``damping`` (its rotation angle and its translation; 1: D itself, 0: none)."""
    if prev is None or damping == 0.0:
        return pose.copy()
    D = pose @ np.linalg.inv(prev)
    Dd = np.eye(4)
    Dd[:3, :3] = Rotation.from_rotvec(Rotation.from_matrix(D[:3, :3]).as_rotvec() * damping).as_matrix()
    Dd[:3, 3] = D[:3, 3] * damping
    return Dd @ pose


class Tracker:
    """Follows the estimator's objects through consecutive frames of one camera (see the module docstring).

    Args:
        estimator: an :class:`~mpf6d.inference.estimator.Estimator` (its inference settings are the
            detections'); its objects need model points (a checkpoint's).
        settings: :class:`TrackSettings` (default: its defaults).
    """

    def __init__(self, estimator: Any, settings: TrackSettings | None = None) -> None:
        self.est = estimator
        self.settings = settings or TrackSettings()
        self.settings.validate()
        missing = [o for o in estimator.obj_ids if o not in estimator.objects
                   or getattr(estimator.objects[o], "points", None) is None]
        if missing:
            raise Mpf6dError(f"tracking needs every object's model points; objects {missing} have none "
                             "(a checkpoint carries them; Estimator.set_models gives them to another estimator)")
        self._trees: dict[int, cKDTree] = {}
        self.tracks: dict[int, _Track] = {}
        self._seen = _Seen()
        self.frame_index = 0
        self.timings: dict[str, float] = {}  # ms per stage of the last frame (TRACK_STAGES)

    def reset(self) -> None:
        """Forget every track (a new stream, a cut in the video)."""
        self.tracks.clear()
        self._seen = _Seen()
        self.frame_index = 0

    # ------------------------------------------------------------------------------------------ API
    def step(self, rgb: Any, depth: Any, K: Any, depth_scale: float | None = None) -> list[TrackedPose]:
        """The poses of the next frame of the stream (inputs as :meth:`Estimator.predict`'s)."""
        return self.step_prepared(prepare_frame(rgb, depth, K, depth_scale))

    def step_prepared(self, frame: PreparedFrame) -> list[TrackedPose]:
        """As :meth:`step` on a checked frame (uint8 RGB, depth in metres, K)."""
        self.timings = {k: 0.0 for k in TRACK_STAGES}
        est = self.est
        with est._lock, torch.inference_mode():
            poses: list[TrackedPose] = []
            if self.tracks:
                poses += self._follow(frame)
            if self.frame_index % self.settings.detect_every == 0 or not self.tracks:
                poses += self._detect(frame, {p.obj_id for p in poses})
        self.frame_index += 1
        poses.sort(key=lambda p: -p.confidence)
        return poses

    def track(self, source: Iterable[Any], K: Any = None, depth_scale: float | None = None
              ) -> Iterator[tuple[PreparedFrame, list[TrackedPose]]]:
        """``(frame, poses)`` for each frame of ``source`` in order (what :meth:`Estimator.stream` takes)."""
        for f in iter_frames(source):
            k = f.K if f.K is not None else K
            if k is None:
                raise Mpf6dError(f"frame '{f.name}' has no K: pass K= to track()")
            scale = f.depth_scale if f.depth_scale is not None else depth_scale
            frame = prepare_frame(f.rgb, f.depth, k, scale)
            yield frame, self.step_prepared(frame)

    # ------------------------------------------------------------------------------------ detection
    def _detect(self, frame: PreparedFrame, followed: set[int]) -> list[TrackedPose]:
        """The segmentation of the whole frame: new objects posed by the full pipeline, misses counted."""
        est = self.est
        t0 = time.perf_counter()
        rgb, depth, K = est._tensors([frame])
        label, label_prob = est._segment(rgb)
        self.timings["detect_segmentation"] += (time.perf_counter() - t0) * 1000.0
        present = set(torch.unique(label).tolist()) - {0}
        for obj_id, tr in list(self.tracks.items()):
            tr.misses = 0 if tr.cls in present else tr.misses + 1
            if tr.misses >= self.settings.max_misses:
                del self.tracks[obj_id]
        tracked_cls = torch.tensor([tr.cls for tr in self.tracks.values()] + [0], device=label.device)
        keep = ~torch.isin(label, tracked_cls)  # the classes not tracked (and not background)
        if not bool(keep.any()):
            return []
        t1 = time.perf_counter()
        found = est._poses_from_labels([frame], rgb, depth, K, torch.where(keep, label, torch.zeros_like(label)),
                                       label_prob, _NoTimer())[0]
        out = []
        for p in found:
            if p.obj_id in followed or p.obj_id in self.tracks:
                continue
            cls = est.obj_ids.index(p.obj_id) + 1
            agreement = float(self._agreement(depth, K, [cls], p.R[None], p.t[None])[0])
            state = "redetected" if p.obj_id in self._seen.ever else "detected"
            out.append(TrackedPose(p.obj_id, p.name, p.R, p.t, p.confidence, p.mask, p.box, state, agreement))
            if agreement >= self.settings.min_agreement:  # a pose the depth refutes starts no track
                pose = np.eye(4)
                pose[:3, :3], pose[:3, 3] = p.R, p.t
                self.tracks[p.obj_id] = _Track(p.obj_id, cls, pose, None, 0, p.confidence)
                self._seen.ever.add(p.obj_id)
        self.timings["detect_poses"] += (time.perf_counter() - t1) * 1000.0
        return out

    # ------------------------------------------------------------------------------------ following
    def _tree(self, obj_id: int) -> cKDTree:
        if obj_id not in self._trees:
            self._trees[obj_id] = cKDTree(np.asarray(self.est.objects[obj_id].points, dtype=np.float64))
        return self._trees[obj_id]

    def _associate(self, frame: PreparedFrame, obj_id: int, pose: np.ndarray,
                   rng: np.random.Generator) -> tuple[np.ndarray | None, np.ndarray]:
        """``(num_points, 3)`` camera-frame depth points (metres) of the object at ``pose``, or None when
        fewer than ``min_points`` fit; and the ``(H, W)`` bool mask of the pixels they came from."""
        s = self.settings
        H, W = frame.depth.shape
        mask = np.zeros((H, W), dtype=bool)
        pts = np.asarray(self.est.objects[obj_id].points, dtype=np.float64)
        cam = pts @ pose[:3, :3].T + pose[:3, 3]
        front = cam[:, 2] > 1e-3
        if not front.any():
            return None, mask
        K = frame.K.astype(np.float64)
        uv = cam[front, :2] / cam[front, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        u0, v0 = np.floor(uv.min(0)).astype(int) - s.window_margin
        u1, v1 = np.ceil(uv.max(0)).astype(int) + s.window_margin
        u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, W - 1), min(v1, H - 1)
        if u1 <= u0 or v1 <= v0:
            return None, mask  # out of view
        st = s.depth_stride
        vv, uu = np.mgrid[v0:v1 + 1:st, u0:u1 + 1:st]
        z = frame.depth[vv, uu].astype(np.float64)
        ok = z > 0
        if int(ok.sum()) < s.min_points:
            return None, mask
        uu, vv, z = uu[ok], vv[ok], z[ok]
        P = np.stack([(uu - K[0, 2]) * z / K[0, 0], (vv - K[1, 2]) * z / K[1, 1], z], axis=1)
        local = (P - pose[:3, 3]) @ pose[:3, :3]  # into the object frame
        dist, _ = self._tree(obj_id).query(local, distance_upper_bound=s.association_distance)
        near = np.isfinite(dist)
        if int(near.sum()) < s.min_points:
            return None, mask
        mask[vv[near], uu[near]] = True
        P = P[near]
        pick = rng.choice(len(P), s.num_points, replace=len(P) < s.num_points)
        return P[pick], mask

    def _agreement(self, depth: torch.Tensor, K: torch.Tensor, classes: list[int], R: np.ndarray, t: np.ndarray
                   ) -> np.ndarray:
        points, _ = self.est._model_points()
        cls = torch.tensor(classes, device=points.device)
        frame = torch.zeros(len(classes), dtype=torch.int64, device=points.device)
        Rt = torch.as_tensor(R, dtype=torch.float64, device=points.device)
        tt = torch.as_tensor(t, dtype=torch.float64, device=points.device)
        tol = self.est.model_config.icp_verify_distance
        return depth_agreement(depth, K, frame, points[cls], Rt, tt, tol).cpu().numpy()

    def _follow(self, frame: PreparedFrame) -> list[TrackedPose]:
        """Each track moved to this frame: predicted pose, its depth points, ICP, the check."""
        s, est = self.settings, self.est
        t0 = time.perf_counter()
        rng = np.random.default_rng(est.model_config.sample_seed + self.frame_index)
        items = []
        for obj_id, tr in list(self.tracks.items()):
            pred = predicted_pose(tr.pose, tr.prev, s.motion_damping)
            P, mask = self._associate(frame, obj_id, pred, rng)
            if P is None:
                del self.tracks[obj_id]  # occluded or out of view: lost
                continue
            items.append((tr, pred, P, mask))
        t1 = time.perf_counter()
        self.timings["associate"] += (t1 - t0) * 1000.0
        if not items:
            return []
        dev = est.device
        points, _ = est._model_points()
        cls = torch.tensor([tr.cls for tr, *_ in items], device=dev)
        obs = torch.as_tensor(np.stack([P for _, _, P, _ in items]), dtype=torch.float32, device=dev)
        R0 = torch.as_tensor(np.stack([p[:3, :3] for _, p, _, _ in items]), dtype=torch.float32, device=dev)
        t0_ = torch.as_tensor(np.stack([p[:3, 3] for _, p, _, _ in items]), dtype=torch.float32, device=dev)
        normals = est._model_normals()[cls] if est.icp_metric == "plane" else None
        R, t = icp_refine(obs, points[cls], R0, t0_, s.icp_iters, tuple(s.icp_max_distance),
                          est.model_config.icp_trim, None, normals)
        t2 = time.perf_counter()
        self.timings["icp"] += (t2 - t1) * 1000.0
        R_np, t_np = R.double().cpu().numpy(), t.double().cpu().numpy()
        _, depth, K = est._tensors([frame])
        agreement = self._agreement(depth, K, cls.tolist(), R_np, t_np)
        out = []
        for i, (tr, _, _, mask) in enumerate(items):
            if agreement[i] < s.min_agreement:
                del self.tracks[tr.obj_id]  # the depth no longer agrees with it: lost
                continue
            pose = np.eye(4)
            pose[:3, :3], pose[:3, 3] = R_np[i], t_np[i]
            tr.prev, tr.pose = tr.pose, pose
            info = est.objects[tr.obj_id]
            ys, xs = np.nonzero(mask)
            box = (int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1))
            out.append(TrackedPose(tr.obj_id, info.name, R_np[i], t_np[i], tr.confidence, mask, box, "tracked",
                                   float(agreement[i])))
        self.timings["check"] += (time.perf_counter() - t2) * 1000.0
        return out


class _NoTimer:
    """The estimator's stage timer, not kept (the tracker times its own stages)."""

    def start(self) -> None:
        pass

    def lap(self, stage: str) -> None:
        pass
