"""Scores of tracked sequences: what a tracker did over frames in order, against ground truth.

Pure (no images, no network): :func:`score_tracking` takes, per sequence (a BOP scene), per frame in
order, the ground-truth instances and the tracker's output, and returns every figure below;
:func:`write_tracking_report` writes them to ``metrics.json`` / ``report.md`` and :func:`plot_errors` draws
the error over time. Lengths are in **metres** (``report.md``: millimetres), times in **seconds**
(stage medians: milliseconds), rates are **fractions in [0, 1]** in ``metrics.json`` (as the ``linemod`` /
``ycbv`` protocols' ``accuracy_add_s_0.1d`` / ``auc_*``; ``report.md`` prints them ×100 as %).

Inputs
------
* :class:`TrackedSequence`: ``scene_id`` and its :class:`TrackedFrame` s, in stream order (``im_id``
  strictly increasing). "Frame i − 1" below is the previous frame of that list, whatever its im_id.
* :class:`TrackedFrame`: ``im_id``; ``gt``, the ground-truth instances
  (:class:`~mpf6d.data.types.Instance`: ``obj_id``, ``R (3, 3)``, ``t (3,)`` metres, ``visib_fract``, at
  most one per obj_id: a track is named by its object); ``poses``, the tracker's :class:`TrackedPose` s
  (at most one per obj_id); ``seconds`` (end-to-end time of the frame) and ``stages`` (seconds per stage).
* :class:`TrackedPose`: ``obj_id``, ``state`` (one of :data:`STATES`: ``"detected"`` = the full pipeline
  ran, ``"tracked"`` = started from the previous pose, ``"redetected"`` = the full pipeline again after a
  loss, ``"lost"`` = no pose) and ``R``, ``t`` (metres; ``None`` exactly when ``state == "lost"``). An
  object the tracker says nothing about in a frame is not posed there either.

Definitions
-----------
* **Scored instance**: a ground-truth instance with ``visib_fract ≥`` :data:`MIN_VISIB` (0.1, BOP19's
  threshold): an object out of view or (nearly) fully occluded is not scored, posed or not. An unknown
  visibility (``None``) is scored, as the eval protocols do. Only scored instances enter n, the
  accuracies, the AUCs and the tracked share.
* **Errors** (per ground-truth instance with a pose): ADD, ADD-S (closest point, BOP / MATLAB
  direction unless ``adds_reverse``) and ADD(-S) = ADD-S for the objects flagged ``symmetric`` in the
  object table, ADD for the others (:mod:`mpf6d.evaluation.metrics`; the eval protocols' model points,
  diameters and flags: pass ``dataset.scoring_models(...)``). An instance without a pose has infinite
  error.
* **ADD(-S) < 0.1 d** (``accuracy_add_s_0.1d``): the share of scored instances whose ADD(-S) is strictly
  below :data:`~mpf6d.evaluation.metrics.LINEMOD_DIAMETER_FRACTION` × the object's diameter (LineMOD). A
  missing pose is a failure (never dropped from the denominator).
* **ADD-S AUC** / **ADD(-S) AUC** (``auc_adds`` / ``auc_add_s``): the area under the accuracy–threshold
  curve for thresholds 0 – :data:`~mpf6d.evaluation.metrics.YCBV_MAX_THRESHOLD_M` (0.10 m) divided by
  0.10 m, exactly as the YCB-Video toolbox's ``VOCap`` (PoseCNN, DenseFusion;
  :func:`~mpf6d.evaluation.metrics.vocap`, the ``ycbv`` protocol's ``auc_*``): with the n scored
  errors sorted, d₁ ≤ … ≤ d_m the ones ≤ 0.1 m (a missing pose is infinite and never counts) and d₀ = 0, the
  accuracy k/n is held on (d₍ₖ₋₁₎, d₍ₖ₎] (MATLAB's upper step) and m/n on (d_m, 0.1]:
  ``AUC = Σₖ (0.1 − d₍ₖ₋₁₎) / (n · 0.1)``. The exact area under the empirical curve (share with error ≤ x)
  is ``Σₖ (0.1 − d₍ₖ₎) / (n · 0.1)``, lower by ``d_m / (n · 0.1) ≤ 1 / n`` (``docs/evaluation.md``).
* **Tracked share** (``tracked_share``): the share of scored instances that have a pose (right or wrong).
* **Loss** (``losses``): frame i where the object is scored and not posed, while it was posed in frame
  i − 1 (scored there or not). The first frame of a sequence is never a loss.
* **Re-detection** (``redetections``): a frame whose pose has state ``"redetected"`` (scored or not).
* **False detection** (``false_detections``): a pose for an object that is not in the frame's ground
  truth, counted (as ``metrics.json``'s ``estimates.ignored_no_ground_truth`` of the eval protocols),
  never scored. A pose for an object in the ground truth but below :data:`MIN_VISIB` is neither scored
  nor false: it is counted in ``posed_not_scored`` (holding a pose through an occlusion is no error;
  note that ``mpf6d score`` counts those in ``ignored_no_ground_truth``).
* **Re-find event**: per object and sequence, with v = its ``visib_fract`` (0 where it is not in the
  frame's ground truth, 1 where unknown): after a frame with v ≥ :data:`RETURN_VISIB` (0.5), v falls
  below :data:`MIN_VISIB` for at least one frame (the event starts at the first such frame), and later
  comes back to v ≥ :data:`RETURN_VISIB` (the first such frame is the *return frame* r; in between v may
  rise and fall below 0.5). The next event can start after r. Its **latency** is the number of frames
  from r to the first frame (r, r + 1, …) with an ADD(-S) < 0.1 d pose (0: posed right in the return
  frame itself; ``None``: never). It is **re-found** if latency < :data:`REFIND_FRAMES` (5), i.e. a right
  pose in one of the frames r … r + 4. An event whose window r … r + 4 runs past the end of the
  sequence is *incomplete*: listed, but not in the counts (whatever its outcome, so as not to bias the
  share). Reported: complete events, re-found ones and their share, per object and overall.
* **Throughput**: a frame's time is its ``seconds``, or the sum of its ``stages`` when ``seconds`` is
  ``None`` (a frame with neither is untimed and left out). ``frames_per_s`` = timed frames / their total
  seconds; per stage: the frames it ran in, its median and mean milliseconds over those frames and its
  ``share`` = its total seconds / the total seconds (``unattributed_share``: the rest).
* **Aggregates**: per object (all sequences), per sequence (its objects, pooled, class mean) and overall:
  ``all`` pools every scored instance (counts summed), ``class_mean`` averages the per-object figures (the
  ``linemod`` protocol's "Average" row), over the objects that have a value.
"""
from __future__ import annotations

import statistics
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from mpf6d.data.types import Instance, ObjectModel
from mpf6d.errors import DataError
from mpf6d.evaluation import metrics as M
from mpf6d.evaluation.bop_csv import check_rotation
from mpf6d.evaluation.protocols import select_model_points
from mpf6d.evaluation.report import metrics_to_json

#: Ground-truth instances visible less than this fraction are not scored (BOP19's threshold).
MIN_VISIB = M.BOP_MIN_VISIB_FRACT
#: A re-find event needs the object visible at least this much before it disappears and when it is back.
RETURN_VISIB = 0.5
#: A re-find event is re-found when a right pose exists in one of this many frames from the return frame.
REFIND_FRAMES = 5
#: The tracker's states; every one but ``"lost"`` comes with a pose.
STATES = ("detected", "tracked", "lost", "redetected")
#: ``metrics.json``'s name of the ADD(-S) < 0.1 d accuracy (as the ``linemod`` protocol's).
ACCURACY_KEY = "accuracy_add_s_0.1d"
_CLASS_MEAN_KEYS = ("add", "adds", "add_s", ACCURACY_KEY, "auc_adds", "auc_add_s", "tracked_share")


# --------------------------------------------------------------------------------------------------
# Inputs and results.
# --------------------------------------------------------------------------------------------------


@dataclass
class TrackedPose:
    """The tracker's output for one object in one frame.

    Attributes:
        obj_id: the dataset's object id.
        state: one of :data:`STATES`.
        R: rotation model → camera ``(3, 3)``, or ``None`` (not posed: state ``"lost"``).
        t: translation model → camera ``(3,)`` in **metres**, or ``None`` (with R).
    """

    obj_id: int
    state: str
    R: np.ndarray | None = None
    t: np.ndarray | None = None

    @property
    def posed(self) -> bool:
        return self.R is not None


@dataclass
class TrackedFrame:
    """One frame of a sequence.

    Attributes:
        im_id: the frame's id (BOP), strictly increasing along the sequence.
        gt: the ground-truth instances (obj_id, R, t metres, visib_fract; :class:`~mpf6d.data.types.Instance`,
            e.g. ``dataset.annotations(i).instances``); at most one per obj_id.
        poses: the tracker's outputs, at most one per obj_id (:class:`TrackedPose`, or any object with
            ``obj_id``, ``state``, ``R``, ``t``, e.g. the tracker's own poses).
        seconds: end-to-end time of the frame (seconds); ``None`` = the sum of ``stages``.
        stages: seconds per stage (``{"segment": 0.012, "refine": 0.03}``); may be empty.
    """

    im_id: int
    gt: Sequence[Instance] = field(default_factory=list)
    poses: Sequence[TrackedPose] = field(default_factory=list)
    seconds: float | None = None
    stages: Mapping[str, float] = field(default_factory=dict)


@dataclass
class TrackedSequence:
    """A sequence (BOP scene): its frames in stream order."""

    scene_id: int
    frames: list[TrackedFrame] = field(default_factory=list)


@dataclass
class ObjectTrack:
    """One object over the F frames of one sequence (every object in the sequence's ground truth or poses).

    Attributes:
        scene_id, obj_id: the sequence and object.
        im_id: ``(F,)`` the frames' ids.
        in_gt: ``(F,)`` bool, the object is in the frame's ground truth.
        visib: ``(F,)`` its visible fraction (0 where not in the ground truth, NaN where unknown).
        scored: ``(F,)`` bool, a scored instance (in the ground truth, visib_fract ≥ MIN_VISIB or unknown).
        posed: ``(F,)`` bool, the tracker gave a pose.
        state: the tracker's state per frame (``""`` where it said nothing about the object).
        add, adds, add_s: ``(F,)`` errors in metres: inf where not posed, NaN where not in the ground truth.
        threshold: 0.1 × the diameter, metres.
        symmetric: the object is scored with ADD-S (``add_s`` is ``adds``), else with ADD.
        correct: ``(F,)`` bool, in the ground truth with ADD(-S) strictly below ``threshold``.
    """

    scene_id: int
    obj_id: int
    im_id: np.ndarray
    in_gt: np.ndarray
    visib: np.ndarray
    scored: np.ndarray
    posed: np.ndarray
    state: list[str]
    add: np.ndarray
    adds: np.ndarray
    add_s: np.ndarray
    threshold: float
    symmetric: bool
    correct: np.ndarray


@dataclass
class RefindEvent:
    """One re-find event (see the module docstring); frame indices count from the sequence's first frame.

    Attributes:
        hidden_frame, hidden_im_id: the first frame below MIN_VISIB.
        back_frame, back_im_id: the return frame (first frame back at ≥ RETURN_VISIB).
        latency_frames: frames from the return frame to the first right pose (0 = the return frame), or None.
        refound: ``latency_frames < REFIND_FRAMES``.
        complete: the window of REFIND_FRAMES frames from the return frame lies inside the sequence
            (only complete events are counted).
    """

    scene_id: int
    obj_id: int
    hidden_frame: int
    hidden_im_id: int
    back_frame: int
    back_im_id: int
    latency_frames: int | None
    refound: bool
    complete: bool

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in ("scene_id", "obj_id", "hidden_im_id", "back_im_id", "hidden_frame",
                                                "back_frame", "latency_frames", "refound", "complete")}


@dataclass
class TrackingResult:
    """What :func:`score_tracking` returns.

    Attributes:
        metrics: the JSON-ready figures: ``protocol`` (``"tracking"``), ``objects`` ``{str(obj_id): block}``,
            ``all``, ``class_mean``, ``sequences`` ``{str(scene_id): {"frames", "objects", "all",
            "class_mean", "throughput"}}``, ``throughput``, ``refind_events`` (every event, incomplete ones
            too), ``settings`` (the constants used) and ``units``. A block has ``n`` (scored instances),
            ``posed``, ``not_found``, ``tracked_share``, ``add`` / ``adds`` / ``add_s`` (mean metres over the
            scored posed instances), ``accuracy_add_s_0.1d``, ``auc_adds``, ``auc_add_s``, ``losses``,
            ``redetections``, ``states`` (frames per state), ``false_detections``, ``posed_not_scored`` and
            ``refind`` ``{"events", "refound", "share", "incomplete"}``.
        tracks: ``{(scene_id, obj_id): ObjectTrack}``, per frame, for plots and checks.
        events: every re-find event, in sequence and object order.
        names: obj_id → the object's name.
    """

    metrics: dict
    tracks: dict[tuple[int, int], ObjectTrack] = field(default_factory=dict)
    events: list[RefindEvent] = field(default_factory=list)
    names: dict[int, str] = field(default_factory=dict)


# --------------------------------------------------------------------------------------------------
# One small function per figure.
# --------------------------------------------------------------------------------------------------


def scored_mask(visib: np.ndarray, in_gt: np.ndarray, min_visib: float = MIN_VISIB) -> np.ndarray:
    """Scored instances ``(F,)``: in the ground truth with visible fraction ≥ ``min_visib`` or unknown (NaN)."""
    visib = np.asarray(visib, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        return np.asarray(in_gt, bool) & (np.isnan(visib) | (visib >= min_visib))


def add_s_accuracy(errors: np.ndarray, thresholds: np.ndarray | float) -> float | None:
    """ADD(-S) < 0.1 d: share of ``errors (n,)`` metres (inf = no pose) strictly below ``thresholds`` (metres,
    scalar or ``(n,)``); None when n = 0."""
    errors = np.asarray(errors, dtype=np.float64)
    return M.share_below(errors, thresholds) if errors.size else None


def auc(errors: np.ndarray, max_threshold: float = M.YCBV_MAX_THRESHOLD_M) -> float | None:
    """YCB-Video AUC of ``errors (n,)`` metres (inf = no pose): the area under the accuracy–threshold curve on
    0 – ``max_threshold`` metres (MATLAB ``VOCap``'s upper step, :func:`~mpf6d.evaluation.metrics.vocap`)
    divided by ``max_threshold``, a fraction; None when n = 0."""
    errors = np.asarray(errors, dtype=np.float64)
    return M.vocap(errors, max_threshold) if errors.size else None


def tracked_share(posed: np.ndarray, scored: np.ndarray) -> float | None:
    """Share of scored instances that have a pose; None when none is scored."""
    scored = np.asarray(scored, bool)
    n = int(scored.sum())
    return float((np.asarray(posed, bool) & scored).sum() / n) if n else None


def count_losses(posed: np.ndarray, scored: np.ndarray) -> int:
    """Frames i ≥ 1 with the object scored and not posed while it was posed in frame i − 1."""
    posed, scored = np.asarray(posed, bool), np.asarray(scored, bool)
    return int((posed[:-1] & ~posed[1:] & scored[1:]).sum())


def count_false_detections(posed: np.ndarray, in_gt: np.ndarray) -> int:
    """Frames with a pose for an object that is not in the frame's ground truth."""
    return int((np.asarray(posed, bool) & ~np.asarray(in_gt, bool)).sum())


def refind_events(
    visib: np.ndarray,
    correct: np.ndarray,
    min_visib: float = MIN_VISIB,
    return_visib: float = RETURN_VISIB,
    refind_frames: int = REFIND_FRAMES,
) -> list[tuple[int, int, int | None, bool, bool]]:
    """The re-find events of one object over the F frames of a sequence (definition in the module docstring).

    Args:
        visib: ``(F,)`` visible fraction (0 = not in view / not in the ground truth; NaN = unknown, taken as 1).
        correct: ``(F,)`` bool, a pose with ADD(-S) < 0.1 d.

    Returns:
        ``(hidden_frame, back_frame, latency_frames, refound, complete)`` per event, in order.
    """
    v = np.nan_to_num(np.asarray(visib, dtype=np.float64), nan=1.0)
    correct = np.asarray(correct, bool)
    n = len(v)
    out = []
    armed, hidden = False, None
    for i in range(n):
        if v[i] >= return_visib:
            if hidden is not None:
                hits = np.nonzero(correct[i:])[0]
                latency = int(hits[0]) if hits.size else None
                out.append((hidden, i, latency, latency is not None and latency < refind_frames,
                            i + refind_frames <= n))
                hidden = None
            armed = True
        elif v[i] < min_visib and armed and hidden is None:
            hidden = i
    return out


def refind_summary(events: Iterable[RefindEvent]) -> dict:
    """``{"events", "refound", "share", "incomplete"}``: complete events, re-found ones, their share (None
    without events) and the incomplete events left out."""
    events = list(events)
    done = [e for e in events if e.complete]
    found = sum(e.refound for e in done)
    return {"events": len(done), "refound": found, "share": found / len(done) if done else None,
            "incomplete": len(events) - len(done)}


def frame_seconds(frame: TrackedFrame) -> float | None:
    """A frame's time (seconds): ``seconds``, else the sum of its ``stages``, else None (untimed)."""
    if frame.seconds is not None:
        return float(frame.seconds)
    return float(sum(frame.stages.values())) if frame.stages else None


def throughput(frames: Sequence[TrackedFrame]) -> dict:
    """Frames/s and per-stage latency of ``frames`` (definitions in the module docstring).

    Returns ``{"frames", "timed_frames", "seconds", "frames_per_s", "ms_per_frame_median", "stages":
    {name: {"frames", "median_ms", "mean_ms", "seconds", "share"}}, "unattributed_share"}`` (None where
    there is no time).
    """
    secs = [s for s in (frame_seconds(f) for f in frames) if s is not None]
    total = float(sum(secs))
    per_stage: dict[str, list[float]] = {}
    for f in frames:
        if frame_seconds(f) is None:
            continue
        for name, s in f.stages.items():
            per_stage.setdefault(str(name), []).append(float(s))
    stages = {name: {"frames": len(v), "median_ms": 1000.0 * statistics.median(v),
                     "mean_ms": 1000.0 * statistics.fmean(v), "seconds": float(sum(v)),
                     "share": float(sum(v)) / total if total > 0 else None}
              for name, v in per_stage.items()}
    attributed = sum(s["seconds"] for s in stages.values())
    return {"frames": len(frames), "timed_frames": len(secs), "seconds": total,
            "frames_per_s": len(secs) / total if total > 0 else None,
            "ms_per_frame_median": 1000.0 * statistics.median(secs) if secs else None,
            "stages": stages,
            "unattributed_share": (total - attributed) / total if total > 0 and stages else None}


def _mean_finite(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else None


def _block(tracks: Sequence[ObjectTrack], events: Sequence[RefindEvent]) -> dict:
    """The figures of a group of tracks (one object, one sequence, or all), pooled."""
    def cat(key: str, mask_key: str = "scored") -> np.ndarray:
        parts = [np.asarray(getattr(tr, key))[getattr(tr, mask_key)] for tr in tracks]
        return np.concatenate(parts) if parts else np.zeros(0)

    add_s = cat("add_s")
    thr = np.concatenate([np.full(int(tr.scored.sum()), tr.threshold) for tr in tracks]) if tracks else np.zeros(0)
    posed = cat("posed").astype(bool)
    n = int(add_s.size)
    states = {s: sum(tr.state.count(s) for tr in tracks) for s in STATES}
    return {
        "n": n,
        "posed": int(posed.sum()),
        "not_found": int(n - posed.sum()),
        "tracked_share": tracked_share(posed, np.ones(n, bool)),
        "add": _mean_finite(cat("add")),
        "adds": _mean_finite(cat("adds")),
        "add_s": _mean_finite(add_s),
        ACCURACY_KEY: add_s_accuracy(add_s, thr),
        "auc_adds": auc(cat("adds")),
        "auc_add_s": auc(add_s),
        "losses": sum(count_losses(tr.posed, tr.scored) for tr in tracks),
        "redetections": states["redetected"],
        "states": states,
        "false_detections": sum(count_false_detections(tr.posed, tr.in_gt) for tr in tracks),
        "posed_not_scored": int(sum((tr.posed & tr.in_gt & ~tr.scored).sum() for tr in tracks)),
        "refind": refind_summary(events),
    }


def _class_mean(objects: Mapping[str, dict]) -> dict:
    """Mean over the objects of each per-object figure (objects without a value left out)."""
    out: dict = {"num_objects": len(objects)}
    for k in _CLASS_MEAN_KEYS:
        vals = [o[k] for o in objects.values() if o.get(k) is not None]
        out[k] = float(np.mean(vals)) if vals else None
    shares = [o["refind"]["share"] for o in objects.values() if o["refind"]["share"] is not None]
    out["refind_share"] = float(np.mean(shares)) if shares else None
    return out


# --------------------------------------------------------------------------------------------------
# Scoring.
# --------------------------------------------------------------------------------------------------


def score_tracking(
    sequences: Iterable[TrackedSequence],
    models: Mapping[int, ObjectModel],
    *,
    model_points: int | None = None,
    adds_reverse: bool = False,
    workers: int = -1,
) -> TrackingResult:
    """Score tracked sequences (every definition in the module docstring).

    Args:
        sequences: the sequences, frames in stream order.
        models: the objects by obj_id (points and diameter in metres, ``symmetric``), as the eval protocols
            score on (``dataset.scoring_models("linemod")``).
        model_points: subsample the model points to this many (fixed seed, as ``mpf6d eval``); None = all.
        adds_reverse: ADD-S in DenseFusion's direction (each estimated point to its nearest ground-truth one).
        workers: threads for the KD-tree queries (-1 = all cores).

    Raises:
        DataError: no frames; a repeated scene_id; im_ids not increasing; an obj_id without a model; two
            ground-truth instances or two poses of one object in a frame; an unknown state; a pose missing
            for a posed state or given with ``"lost"``; R not a rotation or t not 3 finite numbers.
    """
    sequences = list(sequences)
    if not any(s.frames for s in sequences):
        raise DataError("no frames to score")
    _check(sequences, models)
    points = {o: select_model_points(models[o], model_points) for o in sorted({
        int(x.obj_id) for s in sequences for f in s.frames for x in (*f.gt, *f.poses)})}
    tracks = {}
    for seq in sequences:
        tracks.update(_tracks_of(seq, models, points, adds_reverse, workers))
    events: list[RefindEvent] = []
    for (scene, obj), tr in tracks.items():
        for hidden, back, latency, refound, complete in refind_events(tr.visib, tr.correct):
            events.append(RefindEvent(scene, obj, hidden, int(tr.im_id[hidden]), back, int(tr.im_id[back]),
                                      latency, refound, complete))

    def group(scene: int | None = None, obj: int | None = None) -> tuple[list[ObjectTrack], list[RefindEvent]]:
        def keep(s: int, o: int) -> bool:
            return (scene is None or s == scene) and (obj is None or o == obj)
        return ([tr for (s, o), tr in tracks.items() if keep(s, o)],
                [e for e in events if keep(e.scene_id, e.obj_id)])

    def objects_of(scene: int | None) -> dict[str, dict]:
        ids = sorted({o for s, o in tracks if scene is None or s == scene})
        return {str(o): {"name": models[o].name, "symmetric": bool(models[o].symmetric),
                         "diameter": float(models[o].diameter), **_block(*group(scene, o))} for o in ids}

    per_sequence = {}
    for seq in sequences:
        objs = objects_of(seq.scene_id)
        per_sequence[str(seq.scene_id)] = {"frames": len(seq.frames), "objects": objs,
                                           "all": _block(*group(seq.scene_id)), "class_mean": _class_mean(objs),
                                           "throughput": throughput(seq.frames)}
    objects = objects_of(None)
    metrics = {
        "protocol": "tracking",
        "objects": objects,
        "all": _block(*group()),
        "class_mean": _class_mean(objects),
        "sequences": per_sequence,
        "throughput": throughput([f for s in sequences for f in s.frames]),
        "refind_events": [e.to_dict() for e in events],
        "settings": {
            "min_visib": MIN_VISIB, "return_visib": RETURN_VISIB, "refind_frames": REFIND_FRAMES,
            "diameter_fraction": M.LINEMOD_DIAMETER_FRACTION, "auc_max_threshold_m": M.YCBV_MAX_THRESHOLD_M,
            "model_points": "all" if model_points is None else int(model_points),
            "adds_direction": "estimate_to_gt (DenseFusion)" if adds_reverse else "gt_to_estimate (BOP/MATLAB)",
            "states": list(STATES), "sequences": len(sequences),
        },
        "units": {"lengths": "metres", "rates": "fractions in [0, 1]", "seconds": "seconds",
                  "stage latency": "milliseconds (median_ms, mean_ms)"},
    }
    return TrackingResult(metrics, tracks, events, {o: models[o].name for o in points})


def _has_pose(p) -> bool:
    """A pose is given (duck-typed: anything with ``obj_id``, ``state``, ``R``, ``t`` works as a pose)."""
    return getattr(p, "R", None) is not None


def _check(sequences: Sequence[TrackedSequence], models: Mapping[int, ObjectModel]) -> None:
    known = ", ".join(str(k) for k in sorted(models)) or "none"
    scenes: set[int] = set()
    for seq in sequences:
        if int(seq.scene_id) in scenes:
            raise DataError(f"scene {seq.scene_id} is given twice")
        scenes.add(int(seq.scene_id))
        last = None
        for f in seq.frames:
            where = f"scene {seq.scene_id} image {f.im_id}"
            if last is not None and int(f.im_id) <= last:
                raise DataError(f"{where}: im_ids must increase along a sequence (previous frame {last})")
            last = int(f.im_id)
            for kind, items in (("ground-truth instances", f.gt), ("poses", f.poses)):
                ids = [int(x.obj_id) for x in items]
                if len(set(ids)) != len(ids):
                    raise DataError(f"{where}: two {kind} of one obj_id ({sorted(ids)}); "
                                    "a track is named by its object")
                for o in ids:
                    if o not in models:
                        raise DataError(f"{where}: obj_id {o} has no object model (models: {known})")
            for p in f.poses:
                w = f"{where}, obj_id {p.obj_id}"
                if p.state not in STATES:
                    raise DataError(f"{w}: unknown state {p.state!r}; one of {', '.join(STATES)}")
                if (p.R is None) != (p.t is None):
                    raise DataError(f"{w}: R and t must be given together")
                if p.state == "lost" and _has_pose(p):
                    raise DataError(f"{w}: state 'lost' comes without a pose")
                if p.state != "lost" and not _has_pose(p):
                    raise DataError(f"{w}: state {p.state!r} needs a pose (R, t)")
                if _has_pose(p):
                    check_rotation(p.R, w)
                    if np.asarray(p.t).shape != (3,) or not np.all(np.isfinite(p.t)):
                        raise DataError(f"{w}: t must be 3 finite numbers")


def _tracks_of(seq: TrackedSequence, models: Mapping[int, ObjectModel], points: Mapping[int, np.ndarray],
               adds_reverse: bool, workers: int) -> dict[tuple[int, int], ObjectTrack]:
    """The :class:`ObjectTrack` of every object of one sequence, errors batched per object."""
    F = len(seq.frames)
    ids = sorted({int(x.obj_id) for f in seq.frames for x in (*f.gt, *f.poses)})
    im_id = np.array([int(f.im_id) for f in seq.frames], dtype=np.int64)
    out = {}
    for o in ids:
        in_gt = np.zeros(F, bool)
        visib = np.zeros(F)
        posed = np.zeros(F, bool)
        state = [""] * F
        R_gt, t_gt, R_est, t_est = np.zeros((F, 3, 3)), np.zeros((F, 3)), np.zeros((F, 3, 3)), np.zeros((F, 3))
        for k, f in enumerate(seq.frames):
            for g in f.gt:
                if int(g.obj_id) == o:
                    in_gt[k] = True
                    visib[k] = np.nan if g.visib_fract is None else float(g.visib_fract)
                    R_gt[k], t_gt[k] = np.asarray(g.R, np.float64).reshape(3, 3), np.asarray(g.t, np.float64).reshape(3)
            for p in f.poses:
                if int(p.obj_id) == o:
                    state[k] = p.state
                    if _has_pose(p):
                        posed[k] = True
                        R_est[k], t_est[k] = np.asarray(p.R, np.float64), np.asarray(p.t, np.float64)
        err = {k: np.where(in_gt, np.inf, np.nan) for k in ("add", "adds")}
        both = np.nonzero(in_gt & posed)[0]
        if both.size:
            pts = points[o]
            err["add"][both] = M.add_batch(R_est[both], t_est[both], R_gt[both], t_gt[both], pts)
            err["adds"][both] = M.adds_batch(R_est[both], t_est[both], R_gt[both], t_gt[both], pts,
                                             reverse=adds_reverse, tree=cKDTree(pts, leafsize=M.KDTREE_LEAFSIZE),
                                             workers=workers)
        add_s = err["adds"] if models[o].symmetric else err["add"]
        threshold = M.LINEMOD_DIAMETER_FRACTION * float(models[o].diameter)
        with np.errstate(invalid="ignore"):
            correct = in_gt & (add_s < threshold)
        out[(int(seq.scene_id), o)] = ObjectTrack(int(seq.scene_id), o, im_id, in_gt, visib, scored_mask(visib, in_gt),
                                                  posed, state, err["add"], err["adds"], add_s.copy(), threshold,
                                                  bool(models[o].symmetric), correct)
    return out


# --------------------------------------------------------------------------------------------------
# Report and plots.
# --------------------------------------------------------------------------------------------------


def _pct(x: float | None, digits: int = 1) -> str:
    return "–" if x is None else f"{100.0 * x:.{digits}f}"


def _mm(x: float | None) -> str:
    return "–" if x is None else f"{1000.0 * x:.2f}"


def _refind_cell(r: Mapping) -> str:
    if not r["events"]:
        return "–"
    return f"{r['refound']}/{r['events']} ({_pct(r['share'], 0)})"


_HEADER = ["n", "tracked (%)", "ADD(-S) < 0.1d (%)", "ADD-S AUC (%)", "ADD(-S) AUC (%)", "ADD(-S) mean (mm)",
           "losses", "re-detections", f"re-found ≤ {REFIND_FRAMES} frames", "false detections", "not found"]


def _cells(d: Mapping) -> list[str]:
    return [str(d.get("n", "")), _pct(d.get("tracked_share")), _pct(d.get(ACCURACY_KEY)), _pct(d.get("auc_adds"), 2),
            _pct(d.get("auc_add_s"), 2), _mm(d.get("add_s")), str(d.get("losses", "")),
            str(d.get("redetections", "")), _refind_cell(d["refind"]) if "refind" in d else "",
            str(d.get("false_detections", "")), str(d.get("not_found", ""))]


def _mean_cells(cm: Mapping) -> list[str]:
    return ["", _pct(cm.get("tracked_share")), _pct(cm.get(ACCURACY_KEY)), _pct(cm.get("auc_adds"), 2),
            _pct(cm.get("auc_add_s"), 2), _mm(cm.get("add_s")), "", "", _pct(cm.get("refind_share"), 0), "", ""]


def _md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    rule = "|" + "|".join("---" if i == 0 else "---:" for i in range(len(header))) + "|"
    lines = ["| " + " | ".join(header) + " |", rule]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows])


def object_table(metrics: Mapping) -> str:
    """Markdown: one row per object (symmetric ones, scored with ADD-S, in italics), the class mean, all pooled."""
    rows = []
    for k, d in sorted(metrics["objects"].items(), key=lambda kv: int(kv[0])):
        name = f"{k} {d.get('name', '')}".strip()
        rows.append([f"*{name}*" if d.get("symmetric") else name, *_cells(d)])
    rows.append(["Average (class mean)", *_mean_cells(metrics["class_mean"])])
    rows.append(["All instances (pooled)", *_cells(metrics["all"])])
    return _md_table(["Object", *_HEADER], rows)


def sequence_table(metrics: Mapping) -> str:
    """Markdown: one row per sequence (its instances pooled) with its frames/s."""
    rows = []
    for k, s in sorted(metrics["sequences"].items(), key=lambda kv: int(kv[0])):
        fps = s["throughput"]["frames_per_s"]
        rows.append([k, str(s["frames"]), *_cells(s["all"]), "–" if fps is None else f"{fps:.2f}"])
    return _md_table(["Sequence", "frames", *_HEADER, "frames/s"], rows)


def throughput_md(t: Mapping) -> str:
    """Markdown: frames/s, the median frame and the per-stage table of a :func:`throughput` dict."""
    if not t["timed_frames"]:
        return "No frame times were given."
    head = (f"{t['timed_frames']} timed frames in {t['seconds']:.2f} s: **{t['frames_per_s']:.2f} frames/s** "
            f"(median frame {t['ms_per_frame_median']:.1f} ms)." if t["frames_per_s"] else "Frames took no time.")
    if not t["stages"]:
        return head
    rows = [[name, str(s["frames"]), f"{s['median_ms']:.1f}", f"{s['mean_ms']:.1f}", _pct(s["share"])]
            for name, s in t["stages"].items()]
    if t["unattributed_share"] is not None:
        rows.append(["(not in a stage)", "", "", "", _pct(t["unattributed_share"])])
    return head + "\n\n" + _md_table(["Stage", "frames", "median (ms)", "mean (ms)", "share of time (%)"], rows)


def plot_errors(out_dir: str | Path, result: TrackingResult, names: Mapping[int, str] | None = None) -> dict[str, Path]:
    """One PNG per sequence, ``errors_<scene_id:06d>.png``: per object (a panel each) its ADD(-S) error (mm)
    against im_id, the 0.1 d threshold (dashed), shaded frames where it is not scored (out of view,
    visible < MIN_VISIB), red crosses on the top edge where it is scored and not posed, errors above the
    axis drawn on it as triangles. Returns the written files by name."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    names = dict(result.names, **(names or {}))
    written: dict[str, Path] = {}
    for scene in sorted({s for s, _ in result.tracks}):
        tracks = [tr for (s, _), tr in sorted(result.tracks.items()) if s == scene]
        fig, axes = plt.subplots(len(tracks), 1, figsize=(9.0, 1.2 + 1.9 * len(tracks)), dpi=100, sharex=True,
                                 squeeze=False)
        for ax, tr in zip(axes[:, 0], tracks):
            x = tr.im_id
            thr = 1000.0 * tr.threshold
            e = 1000.0 * tr.add_s
            finite = np.isfinite(e)
            top = max(2.5 * thr, min(10.0 * thr, 1.1 * float(e[finite].max()))) if finite.any() else 2.5 * thr
            lo, hi = _frame_edges(x)
            for a, b in _runs(~tr.scored):
                ax.axvspan(lo[a], hi[b], color="0.85", lw=0)
            y = np.where(finite, np.minimum(e, top), np.nan)
            ax.plot(x, y, lw=1.0, marker=".", ms=3, color="tab:blue", label="ADD(-S)")
            over = finite & (e > top)
            if over.any():
                ax.plot(x[over], np.full(over.sum(), top), "^", ms=4, color="tab:blue")
            miss = tr.scored & ~tr.posed
            if miss.any():
                ax.plot(x[miss], np.full(miss.sum(), top), "x", ms=5, color="tab:red", clip_on=False,
                        label="scored, not posed")
            ax.axhline(thr, ls="--", lw=1.0, color="tab:green", label=f"0.1 d = {thr:.1f} mm")
            ax.set_ylim(0, top)
            ax.set_ylabel("mm")
            ax.grid(alpha=0.3)
            label = f"{tr.obj_id} {names.get(tr.obj_id, '')}".strip()
            ax.set_title(f"{label}: ADD{'-S' if tr.symmetric else ''} error (grey: not scored)", fontsize=8,
                         loc="left")
            ax.legend(fontsize=7, loc="upper right")
        axes[-1, 0].set_xlabel("im_id")
        fig.suptitle(f"Sequence {scene}: ADD(-S) error over frames", fontsize=10)
        fig.tight_layout()
        path = out / f"errors_{scene:06d}.png"
        fig.savefig(path)
        plt.close(fig)
        written[path.name] = path
    return written


def _frame_edges(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Left and right edges ``(F,)`` of each frame at ``x (F,)`` (increasing): half-way to its neighbours."""
    x = np.asarray(x, dtype=np.float64)
    if len(x) < 2:
        return x - 0.5, x + 0.5
    mid = (x[1:] + x[:-1]) / 2
    return np.concatenate(([2 * x[0] - mid[0]], mid)), np.concatenate((mid, [2 * x[-1] - mid[-1]]))


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """``(first, last)`` index of each run of True in ``mask``."""
    m = np.concatenate(([False], np.asarray(mask, bool), [False])).astype(np.int8)
    d = np.diff(m)
    return list(zip(np.nonzero(d == 1)[0], np.nonzero(d == -1)[0] - 1))


def write_tracking_report(
    out_dir: str | Path,
    result: TrackingResult,
    title: str = "Tracking evaluation",
    plots: bool = True,
    extra_sections: Mapping[str, str] | Sequence[tuple[str, str]] | None = None,
) -> dict[str, Path]:
    """Write ``metrics.json`` (every figure and the constants used), ``report.md`` and (``plots``) the
    :func:`plot_errors` PNGs into ``out_dir`` (created). ``extra_sections``: more Markdown sections
    ``{heading: body}`` appended at the end. Returns the written files by name."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    m = result.metrics
    written = {"metrics.json": out / "metrics.json"}
    written["metrics.json"].write_text(metrics_to_json(m) + "\n")
    pngs = plot_errors(out, result) if plots else {}
    written.update(pngs)

    a, s = m["all"], m["settings"]
    r = a["refind"]
    md = [f"# {title}", "",
          f"{s['sequences']} sequences, {m['throughput']['frames']} frames, {a['n']} scored instances "
          f"(visible ≥ {s['min_visib']:g}). Definitions: `mpf6d/evaluation/tracking.py`.", "",
          "## Per object", "", object_table(m), "",
          "- Symmetric objects (in italics) are scored with ADD-S, the others with ADD; a scored instance without "
          "a pose is a failure (infinite error) for the accuracy and the AUCs (thresholds 0–10 cm).",
          f"- Not found (scored, no pose): {a['not_found']} of {a['n']} instances. False detections (a pose for "
          f"an object not in the frame's ground truth; not scored): {a['false_detections']}. Posed while visible "
          f"< {s['min_visib']:g} (neither scored nor false): {a['posed_not_scored']}.",
          "- Losses: posed in the previous frame, scored and not posed in this one. Re-detections: frames in "
          "state 'redetected'. Frames per state: " + ", ".join(f"{k} {v}" for k, v in a["states"].items()) + ".",
          f"- Re-find events (visible ≥ {s['return_visib']:g}, then < {s['min_visib']:g}, then back ≥ "
          f"{s['return_visib']:g}; re-found: ADD(-S) < 0.1 d within {s['refind_frames']} frames of the return): "
          f"{r['refound']} of {r['events']} re-found ({_pct(r['share'])} %); {r['incomplete']} more too close "
          f"to a sequence's end to count.", "",
          "## Per sequence", "", sequence_table(m), "",
          "## Throughput", "", throughput_md(m["throughput"]), ""]
    events = m["refind_events"]
    if events:
        rows = [[str(e["scene_id"]), str(e["obj_id"]), str(e["hidden_im_id"]), str(e["back_im_id"]),
                 "–" if e["latency_frames"] is None else str(e["latency_frames"]),
                 "yes" if e["refound"] else "no", "yes" if e["complete"] else "no (not counted)"] for e in events]
        md += ["## Re-find events", "", "Latency: frames from the return frame to the first ADD(-S) < 0.1 d pose "
               "(0 = the return frame).", "",
               _md_table(["Sequence", "obj_id", "hidden at im_id", "back at im_id", "latency (frames)", "re-found",
                          "counted"], rows), ""]
    md += ["## Settings", ""] + [f"- {k}: {v}" for k, v in s.items()] + [""]
    if pngs:
        md += ["## Error over time", ""]
        for name in pngs:
            md += [f"![{name}]({name})", ""]
    sections = extra_sections.items() if isinstance(extra_sections, Mapping) else (extra_sections or [])
    for heading, body in sections:
        md += [f"## {heading}", "", body.rstrip(), ""]
    written["report.md"] = out / "report.md"
    written["report.md"].write_text("\n".join(md))
    return written
