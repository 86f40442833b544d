"""Scores of tracked sequences (mpf6d.evaluation.tracking) on hand-computed answers."""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mpf6d.data.types import Instance, ObjectModel
from mpf6d.errors import DataError
from mpf6d.evaluation import metrics as M
from mpf6d.evaluation import tracking as T

SIDE = 0.3  # cube of 8 corners 0.3 m apart: a shift below 0.15 m leaves each corner nearest to its own
CUBE = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * (SIDE / 2)
DIAMETER = SIDE * np.sqrt(3.0)  # 0.1 d = 51.96 mm
U = np.array([2.0, -1.0, 2.0]) / 3.0  # unit shift direction
R_GT = Rotation.from_euler("xyz", [0.4, -0.3, 1.2]).as_matrix()
T_GT = np.array([0.05, -0.02, 0.9])


def _models():
    return {1: ObjectModel(1, "cube", CUBE, diameter=DIAMETER),
            2: ObjectModel(2, "cube2", CUBE.copy(), diameter=DIAMETER)}


def _sequence(scene, obj, visib, offsets, states=None, im_ids=None):
    """One object: ``visib[k]`` its visible fraction (``None``: not in the ground truth), ``offsets[k]`` the
    estimate's shift along U in metres (``None``: no pose); states default to tracked / lost."""
    frames = []
    for k, (v, off) in enumerate(zip(visib, offsets)):
        gt = [] if v is None else [Instance(obj, R_GT, T_GT, visib_fract=v)]
        state = states[k] if states is not None else ("lost" if off is None else "tracked")
        if state is None:
            poses = []
        elif off is None:
            poses = [T.TrackedPose(obj, state)]
        else:
            poses = [T.TrackedPose(obj, state, R_GT.copy(), T_GT + off * U)]
        frames.append(T.TrackedFrame(k if im_ids is None else im_ids[k], gt, poses))
    return T.TrackedSequence(scene, frames)


# ---- errors ---------------------------------------------------------------------------------------


def test_translation_offset_of_5mm_gives_add_of_5mm():
    res = T.score_tracking([_sequence(1, 1, [1.0], [0.005], ["detected"])], _models())
    tr = res.tracks[(1, 1)]
    assert tr.add[0] == pytest.approx(0.005, abs=1e-12)
    assert tr.adds[0] == pytest.approx(0.005, abs=1e-12)
    assert tr.add_s[0] == pytest.approx(0.005, abs=1e-12)
    assert tr.add[0] == pytest.approx(M.add(R_GT, T_GT + 0.005 * U, R_GT, T_GT, CUBE), abs=1e-15)
    a = res.metrics["all"]
    assert a["add"] == pytest.approx(0.005, abs=1e-12)
    assert a["n"] == 1 and a[T.ACCURACY_KEY] == 1.0 and a["tracked_share"] == 1.0
    assert tr.threshold == pytest.approx(0.1 * DIAMETER)


def test_auc_of_a_hand_made_error_list():
    # ADD = ADD-S = 20, 50 mm, no pose, 120 mm (over the 10 cm range)
    seq = _sequence(1, 1, [1.0] * 4, [0.02, 0.05, None, 0.12], ["detected", "tracked", "lost", "redetected"])
    a = T.score_tracking([seq], _models()).metrics["all"]
    # VOCap (MATLAB's upper step): accuracy 1/4 on (0, 0.02], 2/4 on (0.02, 0.05] and (0.05, 0.10]:
    # area = 0.02·0.25 + 0.03·0.5 + 0.05·0.5 = 0.045, / 0.1 m
    assert a["auc_add_s"] == pytest.approx(0.45, abs=1e-12)
    assert a["auc_adds"] == pytest.approx(0.45, abs=1e-12)
    # the exact area under the empirical curve (share of errors ≤ x), by a fine Riemann sum: 0.03·0.25 +
    # 0.05·0.5 = 0.0325 → 0.325, lower by d_max / (n · 0.1) = 0.05 / 0.4 = 0.125 (docs/evaluation.md)
    e = np.array([0.02, 0.05, np.inf, 0.12])
    x = (np.arange(2000) + 0.5) * (0.1 / 2000)
    exact = np.mean([(e <= xi).mean() for xi in x])
    assert exact == pytest.approx(0.325, abs=1e-3)
    assert a["auc_add_s"] - exact == pytest.approx(0.05 / (4 * 0.1), abs=1e-3)
    assert a[T.ACCURACY_KEY] == 0.5  # 20, 50 < 51.96 mm; 120 mm and the missing pose fail
    assert a["tracked_share"] == 0.75 and a["not_found"] == 1 and a["posed"] == 3
    assert a["add_s"] == pytest.approx((0.02 + 0.05 + 0.12) / 3, abs=1e-12)


def test_symmetric_object_is_scored_with_adds():
    r, n_around = 0.04, 72
    ang = 2 * np.pi * np.arange(n_around) / n_around
    A, Z = np.meshgrid(ang, np.linspace(-0.05, 0.05, 5))
    cyl = np.stack([r * np.cos(A).ravel(), r * np.sin(A).ravel(), Z.ravel()], axis=1)
    d = float(np.hypot(2 * r, 0.1))
    models = {1: ObjectModel(1, "can", cyl, diameter=d, symmetric=True), 2: ObjectModel(2, "box", cyl, diameter=d)}
    theta = 2 * np.pi * 10 / n_around  # onto the sampling: the cylinder maps onto itself
    R_est = Rotation.from_rotvec([0, 0, theta]).as_matrix()
    t = np.array([0.0, 0.0, 0.8])
    gt = [Instance(1, np.eye(3), t, visib_fract=1.0), Instance(2, np.eye(3), t, visib_fract=1.0)]
    poses = [T.TrackedPose(1, "detected", R_est, t), T.TrackedPose(2, "detected", R_est, t)]
    res = T.score_tracking([T.TrackedSequence(3, [T.TrackedFrame(0, gt, poses)])], models)
    chord = 2 * r * np.sin(theta / 2)  # 33.8 mm > 0.1 d = 12.8 mm
    assert res.tracks[(3, 1)].add_s[0] < 1e-12
    assert res.tracks[(3, 1)].add[0] == pytest.approx(chord, rel=1e-12)
    assert res.tracks[(3, 2)].add_s[0] == pytest.approx(chord, rel=1e-12)
    o = res.metrics["objects"]
    assert o["1"][T.ACCURACY_KEY] == 1.0 and o["2"][T.ACCURACY_KEY] == 0.0
    assert o["1"]["symmetric"] and not o["2"]["symmetric"]
    assert res.metrics["class_mean"][T.ACCURACY_KEY] == 0.5


def test_class_mean_and_pooled():
    s1 = _sequence(1, 1, [1.0] * 4, [0.01, 0.01, 0.01, 0.09])  # 3 of 4 right
    s2 = _sequence(2, 2, [1.0], [0.01])  # 1 of 1
    m = T.score_tracking([s1, s2], _models()).metrics
    assert m["objects"]["1"][T.ACCURACY_KEY] == 0.75 and m["objects"]["2"][T.ACCURACY_KEY] == 1.0
    assert m["class_mean"][T.ACCURACY_KEY] == pytest.approx(0.875)
    assert m["all"][T.ACCURACY_KEY] == pytest.approx(0.8)
    assert m["sequences"]["1"]["all"][T.ACCURACY_KEY] == 0.75 and m["sequences"]["2"]["all"]["n"] == 1


# ---- what is scored -------------------------------------------------------------------------------


def test_visibility_filter_and_poses_of_unscored_objects():
    # visible 1.0, 0.05 (not scored), exactly 0.1 (scored), absent from the ground truth (a false detection)
    seq = _sequence(1, 1, [1.0, 0.05, 0.1, None], [0.005] * 4)
    res = T.score_tracking([seq], _models())
    a = res.metrics["all"]
    assert a["n"] == 2 and a["posed"] == 2 and a["tracked_share"] == 1.0
    assert a["posed_not_scored"] == 1 and a["false_detections"] == 1
    assert res.tracks[(1, 1)].scored.tolist() == [True, False, True, False]
    assert np.isnan(res.tracks[(1, 1)].add_s[3])  # no ground truth: no error
    assert T.scored_mask(np.array([np.nan, 0.05, 0.5]), np.array([True, True, False])).tolist() == [True, False, False]


def test_false_detection_is_counted_not_scored():
    frame = T.TrackedFrame(7, [Instance(1, R_GT, T_GT, visib_fract=0.8)],
                           [T.TrackedPose(1, "detected", R_GT, T_GT), T.TrackedPose(2, "detected", R_GT, T_GT)])
    m = T.score_tracking([T.TrackedSequence(1, [frame])], _models()).metrics
    assert m["objects"]["2"]["false_detections"] == 1 and m["objects"]["2"]["n"] == 0
    assert m["objects"]["2"][T.ACCURACY_KEY] is None
    assert m["all"]["false_detections"] == 1 and m["all"]["n"] == 1 and m["all"][T.ACCURACY_KEY] == 1.0
    assert m["class_mean"][T.ACCURACY_KEY] == 1.0  # an object with nothing scored has no value


def test_a_loss_and_a_redetection_are_counted():
    a = _sequence(1, 1, [0.9] * 6, [0.01, 0.01, None, None, 0.01, 0.01],
                  ["detected", "tracked", "lost", "lost", "redetected", "tracked"])
    # object 2 loses its pose while hidden (not scored): no loss
    b = _sequence(2, 2, [0.9, 0.9, 0.0, 0.0, 0.9], [0.01, 0.01, None, None, 0.01],
                  ["detected", "tracked", "lost", None, "redetected"])
    m = T.score_tracking([a, b], _models()).metrics
    o1, o2 = m["objects"]["1"], m["objects"]["2"]
    assert o1["losses"] == 1 and o1["redetections"] == 1
    assert o1["tracked_share"] == pytest.approx(4 / 6) and o1["not_found"] == 2
    assert o1["states"] == {"detected": 1, "tracked": 2, "lost": 2, "redetected": 1}
    assert o2["losses"] == 0 and o2["redetections"] == 1 and o2["n"] == 3 and o2["tracked_share"] == 1.0
    assert m["all"]["losses"] == 1 and m["all"]["redetections"] == 2
    assert T.count_losses(np.array([1, 0, 1, 0], bool), np.array([1, 1, 1, 1], bool)) == 2
    assert T.count_losses(np.array([0, 0], bool), np.array([1, 1], bool)) == 0  # never posed: no loss


# ---- re-find events -------------------------------------------------------------------------------


def _refind_sequence():
    """30 frames (im_id 10 k): visible 0–2, hidden 3–5, back at 6, right from 10 (latency 4: re-found);
    out of view 16–17, back at 18, right from 23 (latency 5: not re-found)."""
    visib = [0.9] * 3 + [0.0] * 3 + [0.9] * 10 + [None] * 2 + [0.9] * 12
    off = [0.01] * 3 + [None] * 3 + [0.08] * 4 + [0.01] * 6 + [None] * 2 + [None] * 5 + [0.01] * 7
    states = ["tracked"] * 16 + [None, None] + ["lost"] * 5 + ["redetected"] + ["tracked"] * 6
    states[0] = "detected"
    for k in range(3, 6):
        states[k] = "lost"
    return _sequence(4, 1, visib, off, states, im_ids=[10 * k for k in range(30)])


def test_refind_event_inside_and_outside_five_frames():
    res = T.score_tracking([_refind_sequence()], _models())
    ev = [(e.hidden_frame, e.back_frame, e.latency_frames, e.refound, e.complete) for e in res.events]
    assert ev == [(3, 6, 4, True, True), (16, 18, 5, False, True)]
    assert (res.events[0].hidden_im_id, res.events[0].back_im_id) == (30, 60)
    assert res.metrics["all"]["refind"] == {"events": 2, "refound": 1, "share": 0.5, "incomplete": 0}
    assert res.metrics["objects"]["1"]["refind"]["share"] == 0.5


def test_what_is_not_a_refind_event():
    right = np.ones(12, bool)
    # starts hidden, then appears: never seen at ≥ 0.5 before
    assert T.refind_events([0.0, 0.0, 0.9, 0.9], right[:4]) == []
    # a dip to 0.3 (not below 0.1); a drop below 0.1 that only comes back to 0.4
    assert T.refind_events([0.9, 0.3, 0.9, 0.9], right[:4]) == []
    assert T.refind_events([0.9, 0.05, 0.4, 0.4], right[:4]) == []
    # back at 0.4 then 0.6: one event, the return frame is the first ≥ 0.5 one; unknown visibility = visible
    assert T.refind_events([0.9, 0.0, 0.4, 0.6, np.nan, 0.9, 0.9, 0.9], right[:8]) == [(1, 3, 0, True, True)]
    # back 2 frames before the end: the 5-frame window does not fit, not counted
    seq = _sequence(1, 1, [0.9, 0.9, 0.0, 0.0, 0.0, 0.9, 0.9], [0.01, 0.01, None, None, None, 0.01, 0.01])
    r = T.score_tracking([seq], _models()).metrics["all"]["refind"]
    assert r == {"events": 0, "refound": 0, "share": None, "incomplete": 1}


# ---- throughput -----------------------------------------------------------------------------------


def test_throughput_frames_per_second_and_stages():
    frames = [T.TrackedFrame(0, seconds=0.20, stages={"detect": 0.15, "refine": 0.04}),
              T.TrackedFrame(1, seconds=0.05, stages={"refine": 0.03, "segment": 0.01}),
              T.TrackedFrame(2, stages={"refine": 0.02, "segment": 0.03}),  # no seconds: the sum, 0.05
              T.TrackedFrame(3, seconds=0.10, stages={"refine": 0.05, "segment": 0.02}),
              T.TrackedFrame(4)]  # untimed
    t = T.throughput(frames)
    assert t["frames"] == 5 and t["timed_frames"] == 4
    assert t["seconds"] == pytest.approx(0.40) and t["frames_per_s"] == pytest.approx(10.0)
    assert t["ms_per_frame_median"] == pytest.approx(75.0)
    assert t["stages"]["refine"]["frames"] == 4 and t["stages"]["refine"]["median_ms"] == pytest.approx(35.0)
    assert t["stages"]["refine"]["share"] == pytest.approx(0.14 / 0.40)
    assert t["stages"]["detect"]["median_ms"] == pytest.approx(150.0) and t["stages"]["detect"]["frames"] == 1
    assert t["stages"]["segment"]["median_ms"] == pytest.approx(20.0)
    assert t["unattributed_share"] == pytest.approx((0.40 - 0.35) / 0.40)
    assert T.throughput([T.TrackedFrame(0)])["frames_per_s"] is None


# ---- report ---------------------------------------------------------------------------------------


def test_report_files_written_and_parseable(tmp_path):
    seq = _refind_sequence()
    for f in seq.frames:
        f.seconds, f.stages = 0.05, {"track": 0.04}
    other = _sequence(5, 2, [1.0, 1.0, None], [0.01, 0.2, 0.01])  # a wrong pose and a false detection
    res = T.score_tracking([seq, other], _models())
    files = T.write_tracking_report(tmp_path / "out", res, title="Tracking test")
    assert {"metrics.json", "report.md", "errors_000004.png", "errors_000005.png"} <= set(files)
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert m["settings"]["min_visib"] == T.MIN_VISIB == 0.1
    assert m["settings"]["return_visib"] == 0.5 and m["settings"]["refind_frames"] == 5
    assert m["settings"]["diameter_fraction"] == 0.1 and m["settings"]["auc_max_threshold_m"] == 0.1
    assert m["all"]["false_detections"] == 1 and m["all"]["refind"]["events"] == 2
    assert m["throughput"]["frames_per_s"] == pytest.approx(20.0)
    assert m["sequences"]["4"]["throughput"]["stages"]["track"]["median_ms"] == pytest.approx(40.0)
    assert len(m["refind_events"]) == 2 and m["refind_events"][1]["latency_frames"] == 5
    md = (tmp_path / "out" / "report.md").read_text()
    assert md.startswith("# Tracking test")
    assert "| Object | n | tracked (%) | ADD(-S) < 0.1d (%) |" in md
    assert "| 1 cube |" in md and "| All instances (pooled) |" in md and "| Sequence | frames |" in md
    assert "False detections" in md and "Not found" in md and "1/2 (50)" in md
    assert "![errors_000004.png](errors_000004.png)" in md
    assert (tmp_path / "out" / "errors_000004.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# ---- bad input ------------------------------------------------------------------------------------


@pytest.mark.parametrize("pose, match", [
    (T.TrackedPose(1, "lost", R_GT, T_GT), "without a pose"),
    (T.TrackedPose(1, "tracked"), "needs a pose"),
    (T.TrackedPose(1, "found", R_GT, T_GT), "unknown state"),
    (T.TrackedPose(1, "tracked", 2 * R_GT, T_GT), "not a rotation"),
    (T.TrackedPose(9, "tracked", R_GT, T_GT), "no object model"),
])
def test_bad_poses_are_clear_errors(pose, match):
    frame = T.TrackedFrame(0, [Instance(1, R_GT, T_GT, visib_fract=1.0)], [pose])
    with pytest.raises(DataError, match=match):
        T.score_tracking([T.TrackedSequence(1, [frame])], _models())


def test_bad_sequences_are_clear_errors():
    with pytest.raises(DataError, match="no frames"):
        T.score_tracking([T.TrackedSequence(1, [])], _models())
    with pytest.raises(DataError, match="increase"):
        T.score_tracking([_sequence(1, 1, [1.0, 1.0], [0.0, 0.0], im_ids=[3, 3])], _models())
    with pytest.raises(DataError, match="twice"):
        T.score_tracking([_sequence(1, 1, [1.0], [0.0]), _sequence(1, 2, [1.0], [0.0])], _models())
    two = T.TrackedFrame(0, [], [T.TrackedPose(1, "tracked", R_GT, T_GT)] * 2)
    with pytest.raises(DataError, match="two poses"):
        T.score_tracking([T.TrackedSequence(1, [two])], _models())
