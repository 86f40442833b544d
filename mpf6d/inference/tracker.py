"""Tracking objects through an RGB-D stream: the full pipeline once, then last frame's pose and the depth.

A still-frame estimate (:meth:`Estimator.predict`) pays for the segmentation, the network and the
multi-start depth refinement on every frame. In a stream, last frame's pose moved by a motion model is a
far better start than any set of rotations, so :class:`Tracker` runs per frame:

1. **Detection frames** (the first, and every ``detect_every``-th after it): the segmentation on the whole
   frame. Its regions (connected components of one class) of classes not tracked (or whose track is
   unconfirmed) are posed by the estimator's full pipeline (network, refiner, multi-start depth refinement)
   when they are large and sure enough (``detect_min_pixels``, ``detect_min_prob``: most regions the
   segmentation invents are neither), and start a track (state ``detected``, or ``redetected`` for an
   object tracked before); a detection the depth refutes (agreement under ``min_agreement``) is not said,
   and a class refuted again and again is skipped for a few detection frames. A tracked class the
   segmentation misses (its class not inside its projected box) is dropped; a tracked object the depth
   agrees with only weakly (under ``refresh_agreement``) is posed again, and the new pose replaces the
   track's when the depth agrees with it better (a track on a wrong surface or a wrong turn).
2. **Every frame, for each track**: the predicted pose (last pose moved by the image shift of the object's
   window since last frame, or by a constant velocity); the depth pixels the model covers at that pose
   (its points splatted into a depth buffer) whose depth is within ``association_distance`` of the model's
   front surface and whose 3-D points are within it of the model surface (the support under an object
   and an occluder in front of it fail one of the two); ``icp_iters`` iterations of trimmed ICP of those
   points to the model from the predicted pose; and a check: too few points (occluded, out of view) or a
   depth agreement (:func:`~mpf6d.geometry.multi_start_icp.depth_agreement`) under ``follow_agreement``
   leaves the track unconfirmed: not said, kept at its last pose for up to ``max_coast`` frames, taken up
   again there when the depth confirms it (state ``redetected``) or by a detection frame.

No segmentation or network runs on the frames between detections; the depth keeps each pose registered to
what the camera sees, so a pose does not drift as an integrated motion would. Poses are
:class:`TrackedPose` objects (an :class:`~mpf6d.inference.poses.ObjectPose` with its ``state``).
"""
from __future__ import annotations

import time
import warnings
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from mpf6d.errors import Mpf6dError
from mpf6d.geometry.icp import icp_refine
from mpf6d.inference.frames import iter_frames
from mpf6d.inference.inputs import PreparedFrame, prepare_frame
from mpf6d.inference.poses import ObjectPose
from mpf6d.inference.region_gate import confident_regions
from mpf6d.inference.track_settings import TrackSettings

#: the states of a :class:`TrackedPose`
STATES = ("detected", "tracked", "redetected")
#: pixels around the projected model where the image shift is measured, and the phase correlation's
#: response under which the shift is not trusted (a flat or occluded window)
SHIFT_MARGIN = 24
SHIFT_MIN_RESPONSE = 0.05
#: the most detection frames a class the depth keeps refuting is skipped for
MAX_BACKOFF = 7
#: the stages a frame's time is split into (:attr:`Tracker.timings`), milliseconds
TRACK_STAGES = ("detect_segmentation", "detect_poses", "associate", "icp", "check")


@dataclass
class TrackedPose(ObjectPose):
    """An :class:`~mpf6d.inference.poses.ObjectPose` of a stream: ``state`` is ``detected`` (the full
    pipeline posed it: a new object, or a tracked one whose refreshed pose replaced the followed one),
    ``redetected`` (found again after it was lost) or ``tracked`` (followed from last frame's pose);
    ``agreement``: the depth agreement of the pose (share of model points)."""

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
    followed: int = 0  # frames followed since the (re)detection: the motion model needs two followed poses
    coasting: int = 0  # frames in a row the depth did not find it (occluded, out of view): kept, not said
    agreement: float = 0.0  # the depth agreement of its last confirmed pose


def _pose_matrix(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = R, t
    return pose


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
            detections', but for the ICP starts' search and the refreshes' start set, which ``settings``
            choose); its objects need model points (a checkpoint's).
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
        # class → (refutations in a row, detection frames left to skip it): a segmentation that keeps seeing
        # an object that is not there would otherwise cost the full pipeline at every detection frame
        self._refuted: dict[int, list[int]] = {}
        self.tracks: dict[int, _Track] = {}
        self._tracked_once: set[int] = set()  # a later detection of these is a re-detection
        self.frame_index = 0
        self.timings: dict[str, float] = {}  # ms per stage of the last frame (TRACK_STAGES)
        self._grey: np.ndarray | None = None  # last frame's grey image (the image shift)
        self._no_prob = False  # the backend gives no label probability (an older ONNX bundle)

    def reset(self) -> None:
        """Forget every track (a new stream, a cut in the video)."""
        self._grey = None
        self.tracks.clear()
        self._refuted.clear()
        self.timings = {}
        self._tracked_once: set[int] = set()  # a later detection of these is a re-detection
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
            grey = self._grey_of(frame) if self.settings.image_shift else None
            poses: list[TrackedPose] = []
            if self.tracks:
                poses += self._follow(frame, grey)
            if self._detection_frame():
                found = self._detect(frame, {p.obj_id for p in poses})
                renewed = {p.obj_id for p in found}  # a refreshed track's new pose replaces its followed one
                poses = [p for p in poses if p.obj_id not in renewed] + found
        self.frame_index += 1
        self._grey = grey
        poses.sort(key=lambda p: -p.confidence)
        return poses

    def _detection_frame(self) -> bool:
        """Every ``detect_every``-th frame; while a track is unconfirmed, every ``search_every``-th too (an
        object coming back is looked for sooner)."""
        s = self.settings
        if self.frame_index % s.detect_every == 0:
            return True
        return s.search_every > 0 and self.frame_index % s.search_every == 0 and any(
            t.coasting for t in self.tracks.values())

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
        label, label_prob = self._segment(rgb)
        self.timings["detect_segmentation"] += (time.perf_counter() - t0) * 1000.0
        for obj_id, tr in list(self.tracks.items()):
            if tr.coasting:
                continue  # not seen by the depth either: the detection below may find it again
            # seen where it is tracked: its class covers pixels inside its projected box (a track that
            # went onto something else, which the depth alone cannot tell, is dropped so)
            tr.misses = 0 if self._segmented_at(label[0], tr, frame) else tr.misses + 1
            if tr.misses >= self.settings.max_misses:
                del self.tracks[obj_id]
        backed_off = [c for c, (_, wait) in self._refuted.items() if wait > 0]
        for c in backed_off:
            self._refuted[c][1] -= 1
        # tracks the depth agrees with only weakly are posed again (kept unless the new pose agrees better)
        refresh = {tr.obj_id for tr in self.tracks.values()
                   if not tr.coasting and tr.agreement < self.settings.refresh_agreement}
        tracked = [tr.cls for tr in self.tracks.values() if not tr.coasting]
        found = self._pose_classes(frame, rgb, depth, K, label, label_prob, self.settings.detect_starts,
                                   exclude=tracked + backed_off, confident=True)
        if refresh:
            found += self._pose_classes(frame, rgb, depth, K, label, label_prob, self.settings.refresh_starts,
                                        only=[self.tracks[o].cls for o in refresh])
        if not found:
            return []
        t1 = time.perf_counter()
        classes = [est.obj_ids.index(p.obj_id) + 1 for p in found]
        agreements = self._agreement(depth, K, classes, np.stack([p.R for p in found]), np.stack([p.t for p in found]))
        out = []
        for p, cls, agreement in zip(found, classes, agreements.tolist()):
            if p.obj_id in refresh:  # kept only where the depth agrees better than with the followed pose
                if agreement > self.tracks[p.obj_id].agreement + self.settings.refresh_margin:
                    out.append(self._start_track(p, cls, agreement, "detected"))
                continue
            if p.obj_id in followed or (p.obj_id in self.tracks and not self.tracks[p.obj_id].coasting):
                continue
            if agreement < self.settings.min_agreement:  # the depth refutes it: neither said nor tracked
                n = self._refuted.get(cls, [0, 0])[0] + 1
                self._refuted[cls] = [n, min(2 ** (n - 1) - 1, MAX_BACKOFF)]  # skip 0, 1, 3, 7 detections
                continue
            self._refuted.pop(cls, None)
            out.append(self._start_track(p, cls, agreement,
                                         "redetected" if p.obj_id in self._tracked_once else "detected"))
            self._tracked_once.add(p.obj_id)
        self.timings["detect_poses"] += (time.perf_counter() - t1) * 1000.0
        return out

    def _start_track(self, p: ObjectPose, cls: int, agreement: float, state: str) -> TrackedPose:
        """A track (new, or replacing the object's) from the full pipeline's pose ``p``, and its pose."""
        self.tracks[p.obj_id] = _Track(p.obj_id, cls, _pose_matrix(p.R, p.t), None, 0, p.confidence,
                                       agreement=agreement)
        return TrackedPose(p.obj_id, p.name, p.R, p.t, p.confidence, p.mask, p.box, state, agreement)

    def _segment(self, rgb: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The label map and its probability (the gate's) in one pass of the segmentation; an ONNX bundle
        exported without the probability gates by size alone (said once)."""
        est = self.est
        if est.mask_components > 1 or self.settings.detect_min_prob <= 0 or self._no_prob:
            return est._segment(rgb)
        try:
            label, prob = est._backend.segment_with_prob(rgb)
        except Mpf6dError as e:
            warnings.warn(f"tracking: new regions are gated by size only ({e})", UserWarning, stacklevel=3)
            self._no_prob = True
            return est._segment(rgb)
        return label.to(est.device), prob.to(est.device)

    def _confident(self, label: torch.Tensor, prob: torch.Tensor | None) -> torch.Tensor:
        """``label`` ``(1, h, w)`` less its regions (connected components of one class) that are too small or
        too unsure to be posed as new objects (``detect_min_pixels``, ``detect_min_prob``)."""
        s = self.settings
        scale = self.est.model_config.seg_input_downsample ** 2  # full-frame pixels per label pixel
        return confident_regions(label, prob, s.detect_min_pixels, s.detect_min_prob, scale)

    def _pose_classes(self, frame: PreparedFrame, rgb: torch.Tensor, depth: torch.Tensor, K: torch.Tensor,
                      label: torch.Tensor, label_prob: torch.Tensor | None, icp_starts: str | None,
                      exclude: list[int] | None = None, only: list[int] | None = None,
                      confident: bool = False) -> list[ObjectPose]:
        """The full pipeline after the segmentation for the classes of ``label`` ``(1, h, w)`` in ``only``
        (all when None) less those in ``exclude`` (the background never), its depth refinement from
        ``icp_starts`` (None: the estimator's) searched for ``detect_search_iters``; ``confident``: only their
        regions :meth:`_confident` keeps."""
        keep = label > 0
        if only is not None:
            keep &= torch.isin(label, torch.tensor(only, device=label.device))
        if exclude:
            keep &= ~torch.isin(label, torch.tensor(exclude, device=label.device))
        if not bool(keep.any()):
            return []
        t0 = time.perf_counter()
        label = torch.where(keep, label, torch.zeros_like(label))
        if confident:
            label = self._confident(label, label_prob)
            if not bool((label > 0).any()):
                self.timings["detect_poses"] += (time.perf_counter() - t0) * 1000.0
                return []
        poses = self.est._poses_from_labels([frame], rgb, depth, K, label, label_prob, icp_starts=icp_starts,
                                            icp_search_iters=self.settings.detect_search_iters)[0]
        self.timings["detect_poses"] += (time.perf_counter() - t0) * 1000.0
        return poses

    # ------------------------------------------------------------------------------------ following
    @staticmethod
    def _grey_of(frame: PreparedFrame) -> np.ndarray:
        import cv2

        return cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)

    def _project(self, obj_id: int, pose: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The object's model points at ``pose`` ``(4, 4)`` in front of the camera: camera frame ``(P, 3)``
        metres, and their pixels ``(P, 2)`` (float, u v) under intrinsics ``K``."""
        pts = np.asarray(self.est.objects[obj_id].points, dtype=np.float64)
        cam = pts @ pose[:3, :3].T + pose[:3, 3]
        cam = cam[cam[:, 2] > 1e-3]
        K = np.asarray(K, dtype=np.float64)
        uv = cam[:, :2] / cam[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        return cam, uv

    def _shifted(self, grey: np.ndarray, pose: np.ndarray, K: np.ndarray, obj_id: int) -> np.ndarray:
        """``pose`` moved by the image shift of the object's window from last frame to this one (phase
        correlation), as a translation at the object's depth; ``pose`` itself when the shift is unsure."""
        import cv2

        cam, uv = self._project(obj_id, pose, K)
        if len(cam) == 0 or self._grey is None:
            return pose
        H, W = grey.shape
        m = SHIFT_MARGIN
        u0, v0 = np.floor(uv.min(0)).astype(int) - m
        u1, v1 = np.ceil(uv.max(0)).astype(int) + m
        u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, W), min(v1, H)
        if u1 - u0 < 16 or v1 - v0 < 16:
            return pose
        a, b = self._grey[v0:v1, u0:u1], grey[v0:v1, u0:u1]
        win = cv2.createHanningWindow((u1 - u0, v1 - v0), cv2.CV_32F)
        (du, dv), response = cv2.phaseCorrelate(a, b, win)
        if response < SHIFT_MIN_RESPONSE:
            return pose
        z = float(np.median(cam[:, 2]))
        out = pose.copy()
        out[:3, 3] += [du * z / K[0, 0], dv * z / K[1, 1], 0.0]
        return out

    def _tree(self, obj_id: int) -> cKDTree:
        if obj_id not in self._trees:
            self._trees[obj_id] = cKDTree(np.asarray(self.est.objects[obj_id].points, dtype=np.float64))
        return self._trees[obj_id]

    def _associate(self, frame: PreparedFrame, obj_id: int, pose: np.ndarray,
                   rng: np.random.Generator) -> tuple[np.ndarray | None, np.ndarray]:
        """``(num_points, 3)`` camera-frame depth points (metres) of the object at ``pose``, or None when
        fewer than ``min_points`` fit; and the ``(H, W)`` bool mask of the pixels they came from.

        A pixel is the object's when the model at ``pose`` covers it (its points splatted into a depth
        buffer, holes closed by a local minimum over ``splat`` pixels), the observed depth there is within
        ``association_distance`` of the model's front surface, and its 3-D point within that of the model
        surface: the support under an object and an occluder in front of it fail one of the two."""
        import cv2

        s = self.settings
        H, W = frame.depth.shape
        mask = np.zeros((H, W), dtype=bool)
        K = frame.K.astype(np.float64)
        cam, uv = self._project(obj_id, pose, K)
        if len(cam) == 0:
            return None, mask
        u, v = np.round(uv).astype(int).T
        r = s.splat // 2 + 1
        u0, v0 = max(int(u.min()) - r, 0), max(int(v.min()) - r, 0)
        u1, v1 = min(int(u.max()) + r, W - 1), min(int(v.max()) + r, H - 1)
        if u1 <= u0 or v1 <= v0:
            return None, mask  # out of view
        inside = (u >= u0) & (u <= u1) & (v >= v0) & (v <= v1)
        zbuf = np.full((v1 - v0 + 1, u1 - u0 + 1), np.inf, dtype=np.float32)
        np.minimum.at(zbuf, (v[inside] - v0, u[inside] - u0), cam[inside, 2].astype(np.float32))
        zbuf = cv2.erode(zbuf, np.ones((s.splat, s.splat), np.uint8))  # a local minimum: the front surface
        st = s.depth_stride
        zb = zbuf[::st, ::st]
        vv, uu = np.mgrid[v0:v1 + 1:st, u0:u1 + 1:st]
        z = frame.depth[vv, uu].astype(np.float64)
        ok = (z > 0) & np.isfinite(zb) & (np.abs(z - zb) <= s.association_distance)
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
        """The depth's agreement ``(I,)`` with poses ``R`` ``(I, 3, 3)``, ``t`` ``(I, 3)`` m of one frame."""
        frame = torch.zeros(len(classes), dtype=torch.int64)
        return self.est._agreement(depth, K, frame, torch.tensor(classes), R, t).cpu().numpy()

    def _segmented_at(self, label: torch.Tensor, tr: _Track, frame: PreparedFrame) -> bool:
        """Whether the label map ``(h, w)`` has ``mask_min_pixels`` (full-resolution) of the track's class
        inside the box of its model projected at its pose."""
        cam, uv = self._project(tr.obj_id, tr.pose, frame.K)
        if len(cam) == 0:
            return False
        s = self.est.model_config.seg_input_downsample
        h, w = label.shape
        u0, v0 = (np.floor(uv.min(0)) / s).astype(int)
        u1, v1 = (np.ceil(uv.max(0)) / s).astype(int)
        u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1 + 1, w), min(v1 + 1, h)
        if u1 <= u0 or v1 <= v0:
            return False
        pixels = int((label[v0:v1, u0:u1] == tr.cls).sum()) * s * s
        return pixels >= self.est.model_config.mask_min_pixels

    def _coast(self, tr: _Track) -> None:
        """A track the depth did not confirm this frame: kept at its last pose for up to ``max_coast``
        frames (an occlusion, a look away), its velocity forgotten; then dropped."""
        tr.coasting += 1
        tr.followed, tr.prev = 0, None
        if tr.coasting > self.settings.max_coast:
            del self.tracks[tr.obj_id]

    def _follow(self, frame: PreparedFrame, grey: np.ndarray | None) -> list[TrackedPose]:
        """Each track moved to this frame (``grey``: its grey image, for the image shift): predicted pose,
        its depth points, ICP, the check."""
        s, est = self.settings, self.est
        t0 = time.perf_counter()
        rng = np.random.default_rng(est.model_config.sample_seed + self.frame_index)
        grey = grey if self._grey is not None else None  # no shift on a stream's first followed frame
        items = []
        for obj_id, tr in list(self.tracks.items()):
            if tr.coasting:  # unseen: looked for where it was last
                pred = tr.pose
            elif grey is not None:  # where the image says the object went (a pan, a first followed frame)
                pred = self._shifted(grey, tr.pose, frame.K.astype(np.float64), obj_id)
            else:
                # a detection's pose is off by its own error: the motion from it to the first followed pose
                # is mostly that correction, not the camera's motion
                pred = predicted_pose(tr.pose, tr.prev if tr.followed >= 2 else None, s.motion_damping)
            P, mask = self._associate(frame, obj_id, pred, rng)
            if P is None:
                self._coast(tr)  # occluded or out of view: not said, looked for where it was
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
        metric = s.icp_metric or est.icp_metric
        normals = est._model_normals()[cls] if metric == "plane" else None
        R, t = icp_refine(obs, points[cls], R0, t0_, s.icp_iters, tuple(s.icp_max_distance),
                          est.model_config.icp_trim, None, normals)
        t2 = time.perf_counter()
        self.timings["icp"] += (t2 - t1) * 1000.0
        R_np, t_np = R.double().cpu().numpy(), t.double().cpu().numpy()
        # the depth and K alone (the RGB's conversion is the detection's)
        depth = torch.from_numpy(frame.depth)[None].to(dev)
        K = torch.from_numpy(frame.K.astype(np.float32))[None].to(dev)
        agreement = self._agreement(depth, K, cls.tolist(), R_np, t_np)
        out = []
        for i, (tr, _, _, mask) in enumerate(items):
            regained = tr.coasting > 0
            if regained:
                tr.misses = max(tr.misses, self.settings.max_misses - 1)  # the next detection must see it
            # regained by the depth alone only after a short gap (regain_frames): after a long one something
            # else may stand there (a distractor of its shape); the detections find it then
            need = s.regain_agreement if regained else s.follow_agreement
            if agreement[i] < need or tr.coasting > s.regain_frames:
                self._coast(tr)  # the depth does not confirm it: not said
                continue
            tr.coasting = 0
            tr.prev, tr.pose = tr.pose, _pose_matrix(R_np[i], t_np[i])
            tr.agreement = float(agreement[i])
            tr.followed += 1
            info = est.objects[tr.obj_id]
            ys, xs = np.nonzero(mask)
            box = (int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1))
            out.append(TrackedPose(tr.obj_id, info.name, R_np[i], t_np[i], tr.confidence, mask, box,
                                   "redetected" if regained else "tracked", float(agreement[i])))
        self.timings["check"] += (time.perf_counter() - t2) * 1000.0
        return out
