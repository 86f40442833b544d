"""Tracking through a stream (mpf6d.inference.tracker, ``Estimator.track``, ``mpf6d track``).

The shipped ``demo_small`` tracks frames of the embedded default objects rendered here (seed 7, which no
training set of it used): the first frame is detected by the full pipeline, the next ones followed from
last frame's pose through the depth; a frame without depth loses every object, and the next detection
frame finds them again.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from inference_data import one_torch_thread  # noqa: F401 (fixture)
from mpf6d.cli.main import main
from mpf6d.data import open_dataset
from mpf6d.errors import ConfigError, Mpf6dError
from mpf6d.inference.track_settings import TrackSettings
from mpf6d.inference.tracker import Tracker, predicted_pose

REPO = Path(__file__).resolve().parents[1]
DEMO_SMALL = REPO / "checkpoints" / "demo_small.pt"
#: a followed pose stays this close (mean model-point distance, metres) to the ground truth on a still
#: stream; the detection itself is within a few millimetres on these frames
MAX_STILL_ERROR = 0.01


@pytest.fixture(scope="module")
def still(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("still") / "data"
    assert main(["synth", "--models", "default", "--out", str(out), "--train-frames", "0", "--test-frames", "1",
                 "--objects-per-frame", "3", "--seed", "7", "--workers", "1", "--no-progress"]) == 0
    return out


@pytest.fixture(scope="module")
def estimator():
    from mpf6d import Estimator

    return Estimator.from_checkpoint(DEMO_SMALL, device="cpu")


def _error(est, pose, gt) -> float:
    pts = est.objects[pose.obj_id].points
    return float(np.linalg.norm(pts @ pose.R.T + pose.t - (pts @ gt.R.T + gt.t), axis=1).mean())


def test_the_motion_model_carries_last_frames_motion_forward():
    def pose(angle_deg: float, x: float) -> np.ndarray:
        a = np.radians(angle_deg)
        T = np.eye(4)
        T[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
        T[:3, 3] = [x, 0.0, 0.8]
        return T

    prev, now = pose(0.0, 0.00), pose(2.0, 0.01)
    # constant velocity: the same motion again (D · now, D = now · prev⁻¹)
    np.testing.assert_allclose(predicted_pose(now, prev, 1.0), now @ np.linalg.inv(prev) @ now, atol=1e-12)
    np.testing.assert_allclose(predicted_pose(now, None, 1.0), now)  # one frame seen: stay
    np.testing.assert_allclose(predicted_pose(now, prev, 0.0), now)
    half = predicted_pose(now, prev, 0.5)  # half the rotation angle and half the translation of the motion
    D = now @ np.linalg.inv(prev)
    angle = np.degrees(np.arccos((np.trace((half @ np.linalg.inv(now))[:3, :3]) - 1) / 2))
    assert angle == pytest.approx(1.0, abs=1e-9)
    np.testing.assert_allclose((half @ np.linalg.inv(now))[:3, 3], D[:3, 3] / 2, atol=1e-12)


def test_bad_settings_are_refused_with_what_to_set():
    with pytest.raises(ConfigError, match="detect_every must be ≥ 1"):
        TrackSettings(detect_every=0).validate()
    with pytest.raises(ConfigError, match="motion_damping must be in"):
        TrackSettings(motion_damping=1.5).validate()


def test_a_still_stream_is_detected_once_then_followed_and_a_lost_object_found_again(still, estimator):
    ds = open_dataset(still, "test")
    f = ds[0]
    gt = {i.obj_id: i for i in f.instances}
    tracker = Tracker(estimator, TrackSettings(detect_every=3))
    first = tracker.step(f.rgb, f.depth, f.K)
    assert {p.state for p in first} == {"detected"} and {p.obj_id for p in first} == set(gt)
    assert all(_error(estimator, p, gt[p.obj_id]) < MAX_STILL_ERROR for p in first)
    for _ in range(4):  # followed, not detected again (a detection frame segments, poses no tracked object)
        poses = tracker.step(f.rgb, f.depth, f.K)
        assert {p.state for p in poses} == {"tracked"} and {p.obj_id for p in poses} == set(gt)
        assert all(_error(estimator, p, gt[p.obj_id]) < MAX_STILL_ERROR for p in poses)
        assert tracker.timings["detect_poses"] == 0.0  # the network's pose branch did not run
    with pytest.warns(UserWarning):
        assert tracker.step(f.rgb, np.zeros_like(f.depth), f.K) == []  # no depth: nothing said
    assert all(t.coasting == 1 for t in tracker.tracks.values())  # kept, unconfirmed
    back = tracker.step(f.rgb, f.depth, f.K)  # the depth confirms them again where they were
    assert {p.state for p in back} == {"redetected"} and {p.obj_id for p in back} == set(gt)
    assert all(_error(estimator, p, gt[p.obj_id]) < MAX_STILL_ERROR for p in back)


def test_a_dropped_track_is_found_again_by_the_next_detection_frame(still, estimator):
    ds = open_dataset(still, "test")
    f = ds[0]
    tracker = Tracker(estimator, TrackSettings(detect_every=3, max_coast=0))  # no coasting: dropped at once
    assert {p.state for p in tracker.step(f.rgb, f.depth, f.K)} == {"detected"}
    with pytest.warns(UserWarning):
        assert tracker.step(f.rgb, np.zeros_like(f.depth), f.K) == []
    assert tracker.tracks == {}
    assert tracker.step(f.rgb, f.depth, f.K) == []  # frame 2: not a detection frame, nothing tracked
    found = tracker.step(f.rgb, f.depth, f.K)  # frame 3: segmented whole, posed by the full pipeline
    assert {p.state for p in found} == {"redetected"} and len(found) == len(f.instances)
    assert tracker.timings["detect_poses"] > 0.0


def test_estimator_track_takes_a_generator_of_frames(still, estimator):
    ds = open_dataset(still, "test")

    def camera():  # a camera: frames come one at a time
        f = ds[0]
        for _ in range(3):
            yield f.rgb, f.depth, f.K

    out = list(estimator.track(camera()))
    assert len(out) == 3
    assert [sorted({p.state for p in poses}) for poses in out] == [["detected"], ["tracked"], ["tracked"]]
    assert json.dumps(out[1][0].to_dict())  # JSON-ready, with its state
    assert out[1][0].to_dict()["state"] == "tracked"


def test_track_needs_model_points(estimator):
    from mpf6d.inference.estimator import ObjectInfoLite

    saved = dict(estimator.objects)
    try:
        o = next(iter(estimator.objects))
        estimator.objects[o] = ObjectInfoLite(o, "x", 0.1, None)
        with pytest.raises(Mpf6dError, match="model points"):
            Tracker(estimator)
    finally:
        estimator.objects.clear()
        estimator.objects.update(saved)


def test_mpf6d_track_on_a_folder_writes_poses_per_frame_and_the_video(still, tmp_path, capsys):
    scene = still / "test" / "000000"  # a BOP scene folder is a folder of RGB-D pairs (rgb/, depth/)
    out = tmp_path / "out"
    assert main(["track", "--checkpoint", str(DEMO_SMALL), "--frames", str(scene), "--camera",
                 str(still / "camera.json"), "--out", str(out), "--video", "overlay.gif", "--device", "cpu"]) == 0
    lines = (out / "poses.jsonl").read_text().splitlines()
    assert len(lines) == 1
    rec = json.loads(lines[0])
    assert rec["frame"] == "000000" and {p["state"] for p in rec["poses"]} == {"detected"}
    assert (out / "overlay.gif").stat().st_size > 0
    assert "1 frames" in capsys.readouterr().out
    # bad input: the errors of mpf6d predict
    assert main(["track", "--checkpoint", str(DEMO_SMALL), "--frames", str(scene), "--out", str(out)]) == 2
    assert "needs the intrinsics" in capsys.readouterr().err
    assert main(["track", "--checkpoint", str(DEMO_SMALL), "--frames", str(tmp_path / "nope"), "--K",
                 "572,573,325,242", "--out", str(out)]) == 2
    assert "frames folder not found" in capsys.readouterr().err
    assert main(["track", "--checkpoint", str(DEMO_SMALL), "--out", str(out)]) == 2
    assert "give the stream" in capsys.readouterr().err
    assert main(["track", "--checkpoint", str(DEMO_SMALL), "--frames", str(scene), "--camera",
                 str(still / "camera.json"), "--out", str(out), "--track-settings", '{"refresh_every": 2}']) == 2
    assert "unknown fields ['refresh_every']" in capsys.readouterr().err


#: a followed pose on a moving sequence stays this close (mean model-point distance, ADD-S for the symmetric
#: objects, metres) to the ground truth while the object is in plain view (visib ≥ 0.5); 0.1 d of the
#: default objects is 8-17 mm
MAX_MOVING_ERROR = 0.01


def test_objects_on_a_moving_sequence_are_followed_within_a_centimetre(tmp_path, estimator):
    from scipy.spatial import cKDTree

    from mpf6d.data import sequences

    data = tmp_path / "seq"
    assert main(["synth", "--models", "default", "--out", str(data), "--train-frames", "0", "--sequences", "1",
                 "--sequence-length", "8", "--objects-per-frame", "2", "--seed", "7", "--workers", "1",
                 "--no-progress"]) == 0
    ds = open_dataset(data, "test")
    frames = [ds[i] for i in sequences(ds)[0]]
    moved = np.linalg.norm(frames[-1].instances[0].t - frames[0].instances[0].t)
    assert moved > 0.01  # the camera moved the objects by more than the error allowed
    states, errors = [], []
    for k, (f, poses) in enumerate(zip(frames, estimator.track((f.rgb, f.depth, f.K) for f in frames))):
        by_id = {p.obj_id: p for p in poses}
        for g in f.instances:
            if g.visib_fract < 0.5:
                continue
            p = by_id.get(g.obj_id)
            assert p is not None, (f.im_id, g.obj_id)
            states.append((k, p.state))
            pts = estimator.objects[g.obj_id].points
            est_pts, gt_pts = pts @ p.R.T + p.t, pts @ g.R.T + g.t
            sym = ds.models[g.obj_id].symmetric
            errors.append(cKDTree(est_pts).query(gt_pts)[0].mean() if sym
                          else np.linalg.norm(est_pts - gt_pts, axis=1).mean())
    # followed on every frame but the detection frames (0, 3, 6: detected, or refreshed by the full pipeline)
    assert all(state == "tracked" for k, state in states if k % 3), states
    assert {state for k, state in states if k == 0} == {"detected"}
    assert max(errors) < MAX_MOVING_ERROR, errors


def test_a_track_that_went_wrong_is_refreshed_by_the_next_detection_frame(still, estimator):
    from scipy.spatial.transform import Rotation

    ds = open_dataset(still, "test")
    f = ds[0]
    gt = {i.obj_id: i for i in f.instances}
    # every confirmed track is posed again on a detection frame, and the new pose kept only where the depth
    # agrees with it better; no ICP on followed frames, so that the wrong pose below stays as it is
    tracker = Tracker(estimator, TrackSettings(detect_every=3, refresh_agreement=1.0, icp_iters=0))
    tracker.step(f.rgb, f.depth, f.K)
    o = next(iter(tracker.tracks))
    tr = tracker.tracks[o]
    wrong = tr.pose.copy()  # 15° about the object's own z axis, and 8 mm off: still on the object
    wrong[:3, :3] = tr.pose[:3, :3] @ Rotation.from_euler("z", 15, degrees=True).as_matrix()
    wrong[:3, 3] += [0.008, 0.0, 0.0]
    tr.pose, tr.prev = wrong, None
    assert _error(estimator, _as_pose(o, wrong), gt[o]) > MAX_STILL_ERROR
    tracker.frame_index = 3  # the next frame is a detection frame
    poses = {p.obj_id: p for p in tracker.step(f.rgb, f.depth, f.K)}
    assert poses[o].state == "detected"  # refreshed: the full pipeline's pose replaced the followed one
    assert _error(estimator, poses[o], gt[o]) < MAX_STILL_ERROR
    others = [p for k, p in poses.items() if k != o]
    assert others and {p.state for p in others} == {"tracked"}  # right tracks keep their poses
    assert all(_error(estimator, p, gt[p.obj_id]) < MAX_STILL_ERROR for p in others)


def _as_pose(obj_id: int, pose: np.ndarray):
    from mpf6d.inference.poses import ObjectPose

    return ObjectPose(obj_id, "", pose[:3, :3], pose[:3, 3], 1.0, None, None)


def test_small_and_unsure_regions_are_not_posed_as_new_objects(estimator):
    import torch

    tracker = Tracker(estimator, TrackSettings(detect_min_prob=0.6, detect_min_pixels=500))
    s = estimator.model_config.seg_input_downsample
    big = int(np.ceil(np.sqrt(2 * 500 / s ** 2)))  # twice the 500 full-frame pixels
    small = int(np.ceil(np.sqrt(500 / s ** 2))) - 1  # just under them
    label = torch.zeros(1, 3 * big, 3 * big, dtype=torch.int64)
    prob = torch.full(label.shape, 0.9)
    label[0, :big, :big] = 1  # large and sure: kept
    label[0, :big, 2 * big:] = 2  # as large, unsure: dropped
    prob[0, :big, 2 * big:] = 0.5
    label[0, 2 * big:2 * big + small, :small] = 1  # sure, too small: dropped
    out = tracker._confident(label, prob)
    assert int((out == 1).sum()) == big * big and int((out == 2).sum()) == 0
    assert bool((out[0, :big, :big] == 1).all())
    everything = Tracker(estimator, TrackSettings(detect_min_prob=0.0, detect_min_pixels=0))
    assert torch.equal(everything._confident(label, prob), label)


def test_a_step_leaves_the_estimators_settings_as_they_were(still, estimator):
    ds = open_dataset(still, "test")
    f = ds[0]
    before = estimator.icp_starts, estimator.model_config
    tracker = Tracker(estimator, TrackSettings(detect_every=1, detect_search_iters=3, refresh_agreement=1.0))
    for _ in range(2):  # detections with the tracker's own start search, then refreshes from one start
        tracker.step(f.rgb, f.depth, f.K)
    assert (estimator.icp_starts, estimator.model_config) == before
    tracker.reset()
    assert tracker.tracks == {} and tracker._refuted == {}


def test_track_settings_refuse_shares_out_of_range():
    with pytest.raises(ConfigError, match="follow_agreement must be in"):
        TrackSettings(follow_agreement=5).validate()
    with pytest.raises(ConfigError, match="refresh_starts must be None or one of"):
        TrackSettings(refresh_starts="many").validate()
