"""How :class:`~mpf6d.inference.tracker.Tracker` follows objects: :class:`TrackSettings`, one source of
truth for the tracker, ``mpf6d track``'s flags and their help (a light module: the CLI reads the defaults
without loading the network's libraries)."""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass

from mpf6d.errors import ConfigError


@dataclass
class TrackSettings:
    """How :class:`~mpf6d.inference.tracker.Tracker` follows objects (lengths in metres, counts per frame).

    Attributes:
        detect_every: the segmentation of the whole frame runs on every this many frames (new objects,
            objects coming back, misses of tracked ones); 1: every frame.
        icp_iters: ICP iterations per frame from the predicted pose.
        icp_max_distance: (first, last) iteration's pair threshold, metres (tighter than a detection's:
            the start is last frame's pose).
        association_distance: a depth point within this of the model surface at the predicted pose is
            the object's, metres.
        num_points: observed points registered per object (drawn from the associated ones).
        min_points: fewer associated depth points than this loses the track (occluded, out of view).
        min_agreement: a detection whose depth agreement is below this is not said nor tracked (share of
            model points confirmed less contradicted, :func:`~mpf6d.geometry.multi_start_icp.depth_agreement`).
        follow_agreement: a followed pose whose agreement is below this leaves its track unconfirmed (lower
            than a detection's: a partly occluded object confirms fewer of its points).
        max_misses: detection frames in a row whose segmentation does not find a tracked object before
            it is lost.
        motion_damping: the share of last frame's motion (rotation angle and translation) carried forward
            into the predicted pose; 0: the last pose itself.
        depth_stride: every this many pixels of the window are read (2: a quarter of them).
        splat: pixels (odd) each projected model point covers in the model's depth buffer.
        icp_metric: ``point`` or ``plane`` (None: the estimator's, the shipped models' point to plane).
        search_every: while a track is unconfirmed, the whole frame is segmented every this many frames
            (0: only every ``detect_every``-th).
        refresh_agreement, refresh_margin: on a detection frame, a tracked object whose depth agreement is
            under ``refresh_agreement`` is posed again by the full pipeline, and that pose replaces the
            track's when its agreement is higher by more than ``refresh_margin`` (a track that latched
            onto a wrong surface or a wrong turn of the object); ``refresh_agreement`` 0: no refreshes.
        refresh_starts: the start set of a refresh's depth refinement (``model.icp_starts``' names;
            None: the estimator's); ``none``: from the network's pose only, the track's pose being the other
            candidate.
        detect_starts, detect_search_iters: the start set of a new detection's depth refinement, and the
            iterations every start runs before only the network's and the best other go on (for refreshes
            too; ``model.icp_start_search_iters``, which this replaces); None: the estimator's.
        detect_min_prob, detect_min_pixels: a segmented region (a connected component of one class) is
            posed as a new object only when the segmentation's mean probability of its class over it
            reaches ``detect_min_prob`` and it covers ``detect_min_pixels`` pixels of the full frame (a
            count: scale it with the image; an object coming back partly hidden waits until it shows that
            much): most regions the segmentation invents (an object that is not there) are smaller and
            less sure, and each would cost the full pipeline (0, 0: every region).
        max_coast: frames a track the depth does not confirm is kept (not said) at its last pose, looked
            for there and by the detection frames, before it is dropped.
        regain_frames, regain_agreement: a track unconfirmed for at most this many frames is taken up
            again by the depth alone when its agreement reaches ``regain_agreement``; after a longer gap
            only a detection frame finds the object again.
        image_shift: move the predicted pose by the image shift of the object's window since last frame
            (phase correlation of the grey images), so that a fast pan or a first followed frame (no
            velocity yet) starts where the object now is.
    """

    detect_every: int = 3
    icp_iters: int = 5
    icp_max_distance: tuple[float, float] = (0.02, 0.005)
    association_distance: float = 0.02
    num_points: int = 500
    min_points: int = 60
    min_agreement: float = 0.1
    follow_agreement: float = 0.05
    max_misses: int = 1
    motion_damping: float = 1.0
    depth_stride: int = 2
    splat: int = 5
    icp_metric: str | None = None
    image_shift: bool = True
    max_coast: int = 30
    search_every: int = 0
    refresh_agreement: float = 0.3
    refresh_margin: float = 0.02
    refresh_starts: str | None = "none"
    detect_starts: str | None = None
    detect_search_iters: int | None = 10
    detect_min_prob: float = 0.6
    detect_min_pixels: int = 500
    regain_frames: int = 30
    regain_agreement: float = 0.05

    def validate(self) -> None:
        for name in ("detect_every", "num_points", "min_points", "max_misses", "depth_stride", "splat"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"tracking: {name} must be ≥ 1, got {getattr(self, name)}")
        if self.icp_iters < 0:
            raise ConfigError(f"tracking: icp_iters must be ≥ 0, got {self.icp_iters}")
        if not self.association_distance > 0:
            raise ConfigError(f"tracking: association_distance must be > 0 m, got {self.association_distance}")
        if not 0.0 <= self.motion_damping <= 1.0:
            raise ConfigError(f"tracking: motion_damping must be in [0, 1], got {self.motion_damping}")
        if not 0.0 <= self.detect_min_prob <= 1.0:
            raise ConfigError(f"tracking: detect_min_prob must be in [0, 1], got {self.detect_min_prob}")
        if self.detect_min_pixels < 0:
            raise ConfigError(f"tracking: detect_min_pixels must be ≥ 0, got {self.detect_min_pixels}")
        for name in ("min_agreement", "follow_agreement", "regain_agreement", "refresh_agreement", "refresh_margin"):
            if not 0.0 <= float(getattr(self, name)) <= 1.0:
                raise ConfigError(f"tracking: {name} must be in [0, 1] (a share of the model points), "
                                  f"got {getattr(self, name)}")
        if self.detect_search_iters is not None and self.detect_search_iters < 0:
            raise ConfigError(f"tracking: detect_search_iters must be ≥ 0 or None, got {self.detect_search_iters}")
        from mpf6d.geometry.multi_start_icp import START_SETS  # here: the CLI builds its flags without torch

        for name in ("refresh_starts", "detect_starts"):
            v = getattr(self, name)
            if v is not None and v not in START_SETS:
                raise ConfigError(f"tracking: {name} must be None or one of {', '.join(START_SETS)}, got {v!r}")


def track_settings_from(text: str | None = None, **given) -> TrackSettings:
    """:class:`TrackSettings` from a JSON object of its fields (``text``; ``mpf6d track --track-settings``,
    ``bench/tracking.py``) with ``given`` fields on top (None values ignored), checked."""
    extra = {}
    if text:
        try:
            extra = json.loads(text)
        except json.JSONDecodeError as e:
            raise ConfigError(f"--track-settings: not JSON ({e}): give e.g. '{{\"detect_every\": 4}}'") from e
        if not isinstance(extra, dict):
            raise ConfigError("--track-settings: give a JSON object of TrackSettings fields")
        fields = {f.name for f in dataclasses.fields(TrackSettings)}
        unknown = sorted(set(extra) - fields)
        if unknown:
            raise ConfigError(f"--track-settings: unknown fields {unknown} (TrackSettings has {', '.join(sorted(fields))})")
    settings = dataclasses.replace(TrackSettings(), **{**extra, **{k: v for k, v in given.items() if v is not None}})
    settings.validate()
    return settings
