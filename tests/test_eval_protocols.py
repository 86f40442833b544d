"""The linemod / ycbv / bop protocols on in-memory ground truth with hand-computed answers."""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mpf6d.data.types import Frame, Instance, ObjectModel
from mpf6d.errors import ConfigError, DataError
from mpf6d.evaluation import metrics as M
from mpf6d.evaluation.bop_csv import PoseEstimate
from mpf6d.evaluation.protocols import ground_truth_estimates, score, select_model_points
from mpf6d.evaluation.report import format_table, metrics_to_json, table_rows, write_report

K = np.array([[640.0, 0, 320], [0, 640.0, 240], [0, 0, 1]])


def _box(size=(0.1, 0.06, 0.04), n=400, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.random((n, 3)) - 0.5) * np.asarray(size)


def _models():
    a = _box()
    b = _box((0.08, 0.08, 0.05), seed=1)
    return {
        1: ObjectModel(1, "ape", a, diameter=0.2),
        2: ObjectModel(2, "glue", b, diameter=0.15, symmetric=True),
    }


def _frames(n=4):
    frames = []
    for i in range(n):
        insts = [
            Instance(1, Rotation.random(random_state=i).as_matrix(), np.array([0.0, 0.0, 1.0]), gt_index=0),
            Instance(2, Rotation.random(random_state=100 + i).as_matrix(), np.array([0.1, 0.05, 0.9]), gt_index=1),
        ]
        frames.append(Frame(None, None, K, insts, scene_id=1, im_id=i))
    return frames


def _shifted(frame: Frame, inst: Instance, shift, score=1.0) -> PoseEstimate:
    return PoseEstimate(frame.scene_id, frame.im_id, inst.obj_id, score, inst.R.copy(), inst.t + np.asarray(shift))


def test_gt_sanity_is_perfect_for_every_protocol():
    frames, models = _frames(), _models()
    gt = ground_truth_estimates(frames)
    lm = score(frames, models, gt, "linemod").metrics
    assert lm["all"]["accuracy_add_s_0.1d"] == 1.0 and lm["all"]["not_found"] == 0
    assert lm["all"]["add"] < 1e-12 and lm["all"]["adds"] < 1e-12
    yc = score(frames, models, gt, "ycbv").metrics
    for k in ("auc_adds", "auc_add_s", "under_2cm"):
        assert yc["all"][k] == pytest.approx(1.0, abs=1e-12)
        assert yc["class_mean"][k] == pytest.approx(1.0, abs=1e-12)
    bp = score(frames, models, gt, "bop", image_width=640).metrics
    assert bp["all"]["ar_mssd"] == 1.0 and bp["all"]["ar_mspd"] == 1.0


def test_schema_keys_per_protocol():
    frames, models = _frames(), _models()
    gt = ground_truth_estimates(frames)
    lm = score(frames, models, gt, "linemod").metrics
    assert set(lm) >= {"protocol", "objects", "all", "class_mean"}
    assert set(lm["objects"]) == {"1", "2"}
    assert set(lm["objects"]["1"]) == {"name", "symmetric", "n", "not_found", "false_detections", "dropped", "add",
                                       "adds", "add_s", "accuracy_add_s_0.1d"}
    yc = score(frames, models, gt, "ycbv").metrics
    assert set(yc["objects"]["2"]) == {"name", "symmetric", "n", "not_found", "false_detections", "add", "adds",
                                       "add_s", "auc_adds", "auc_add_s", "under_2cm"}
    bp = score(frames, models, gt, "bop", image_width=640).metrics
    assert {"ar_mssd", "ar_mspd", "recall_mssd", "recall_mspd", "mssd", "mspd"} <= set(bp["all"])
    assert "auc_adds" not in bp["all"] and "accuracy_add_s_0.1d" not in yc["all"]
    json.loads(metrics_to_json(lm))  # strict JSON


def test_translation_errors_give_the_expected_numbers():
    frames, models = _frames(), _models()
    ests = []
    shifts = [0.005, 0.015, 0.025, 0.035]  # ADD = ADD-S-ish = |shift|, success below 0.1·0.2 = 0.02 for obj 1
    for f, s in zip(frames, shifts):
        ests.append(_shifted(f, f.instances[0], [s, 0, 0]))
        ests.append(_shifted(f, f.instances[1], [0, 0, s]))
    lm = score(frames, models, ests, "linemod").metrics
    o1 = lm["objects"]["1"]
    assert o1["add"] == pytest.approx(np.mean(shifts), abs=1e-12)
    assert o1["add_s"] == o1["add"]
    assert o1["accuracy_add_s_0.1d"] == 0.5
    # glue: symmetric, ADD(-S) = ADD-S ≤ ADD; threshold 0.015 (strict) → only 0.005 and maybe nothing else
    o2 = lm["objects"]["2"]
    assert o2["add_s"] == o2["adds"] and o2["adds"] <= o2["add"] + 1e-12
    assert o2["add"] == pytest.approx(np.mean(shifts), abs=1e-12)
    assert lm["class_mean"]["accuracy_add_s_0.1d"] == pytest.approx((o1["accuracy_add_s_0.1d"] + o2["accuracy_add_s_0.1d"]) / 2)
    yc = score(frames, models, ests, "ycbv").metrics
    e1 = np.array(shifts)
    assert yc["objects"]["1"]["auc_add_s"] == pytest.approx(M.vocap(e1), abs=1e-12)
    assert yc["objects"]["1"]["under_2cm"] >= 0.5  # ADD-S ≤ ADD: at least the 0.005 and 0.015 ones


def test_missing_estimates_are_failures_and_faithful_drops_them():
    frames, models = _frames(), _models()
    ests = [_shifted(f, f.instances[0], [0.001, 0, 0]) for f in frames[:3]]  # obj 1: 3 of 4; obj 2: none
    lm = score(frames, models, ests, "linemod").metrics
    assert lm["objects"]["1"]["n"] == 4 and lm["objects"]["1"]["not_found"] == 1
    assert lm["objects"]["1"]["accuracy_add_s_0.1d"] == 0.75
    assert lm["objects"]["1"]["dropped"] == 0
    assert lm["objects"]["2"]["accuracy_add_s_0.1d"] == 0.0 and lm["objects"]["2"]["add"] is None
    assert lm["all"]["accuracy_add_s_0.1d"] == 3 / 8
    assert lm["class_mean"]["accuracy_add_s_0.1d"] == pytest.approx(0.375)
    faithful = score(frames, models, ests, "linemod", faithful_densefusion=True).metrics
    assert faithful["objects"]["1"]["accuracy_add_s_0.1d"] == 1.0
    assert faithful["objects"]["1"]["dropped"] == 1 and faithful["objects"]["1"]["not_found"] == 1
    assert faithful["objects"]["2"]["accuracy_add_s_0.1d"] is None and faithful["objects"]["2"]["dropped"] == 4
    assert faithful["all"]["dropped"] == 5 and faithful["all"]["accuracy_add_s_0.1d"] == 1.0
    yc = score(frames, models, ests, "ycbv").metrics
    assert yc["objects"]["2"]["auc_adds"] == 0.0 and yc["objects"]["2"]["not_found"] == 4
    assert yc["objects"]["1"]["under_2cm"] == 0.75
    assert yc["objects"]["1"]["auc_add_s"] == pytest.approx(M.vocap([0.001] * 3 + [np.inf]), abs=1e-12)
    assert yc["all"]["auc_add_s"] == pytest.approx(M.vocap([0.001] * 3 + [np.inf] * 5), abs=1e-12)
    with pytest.raises(ConfigError, match="linemod protocol only"):
        score(frames, models, ests, "ycbv", faithful_densefusion=True)


def test_best_scored_estimate_is_used_and_extra_ones_ignored():
    frames, models = _frames(1), _models()
    f = frames[0]
    ests = [
        _shifted(f, f.instances[0], [0.05, 0, 0], score=0.2),   # low score, bad
        _shifted(f, f.instances[0], [0.001, 0, 0], score=0.9),  # best score, good
        _shifted(f, f.instances[0], [0.0, 0, 0], score=0.5),    # perfect but not the best-scored
        PoseEstimate(1, 99, 1, 1.0, np.eye(3), np.zeros(3)),    # an image without ground truth
        PoseEstimate(1, 0, 2, 1.0, np.eye(3), np.array([0, 0, 5.0])),  # obj 2: far off
    ]
    r = score(frames, models, ests, "linemod")
    assert r.metrics["objects"]["1"]["add"] == pytest.approx(0.001, abs=1e-12)
    assert r.metrics["estimates"] == {"total": 5, "scored": 2, "ignored_no_ground_truth": 1, "ignored_beyond_top_k": 2}
    assert r.metrics["objects"]["2"]["accuracy_add_s_0.1d"] == 0.0 and r.metrics["objects"]["2"]["not_found"] == 0
    np.testing.assert_allclose(r.errors[1]["add"], [0.001])
    # the estimate for an image without ground truth is ape's false detection, in its row and the pooled one
    assert r.metrics["objects"]["1"]["false_detections"] == 1 and r.metrics["objects"]["2"]["false_detections"] == 0
    assert r.metrics["all"]["false_detections"] == 1
    header, rows, notes = table_rows(r.metrics)
    column = header.index("false detections")
    assert header.index("not found") == column - 1
    assert [row[column] for row in rows] == ["1", "0", "", "1"]  # ape, obj 2, class mean (none), pooled
    assert any("False detections" in n and "1," in n for n in notes)


def test_several_instances_of_one_object_match_greedily_by_score():
    models = _models()
    R = np.eye(3)
    g0 = Instance(1, R, np.array([-0.2, 0.0, 1.0]), gt_index=0)
    g1 = Instance(1, R, np.array([0.2, 0.0, 1.0]), gt_index=1)
    g2 = Instance(1, R, np.array([0.0, 0.2, 1.0]), gt_index=2)
    f = Frame(None, None, K, [g0, g1, g2], 0, 0)
    ests = [
        PoseEstimate(0, 0, 1, 0.9, R, g1.t + [0.003, 0, 0]),  # best score → takes g1 (lowest error)
        PoseEstimate(0, 0, 1, 0.8, R, g1.t + [0.001, 0, 0]),  # g1 taken → nearest remaining (g2, at ~0.28)
        PoseEstimate(0, 0, 1, 0.7, R, g0.t + [0.002, 0, 0]),  # g0
        PoseEstimate(0, 0, 1, 0.1, R, g2.t),                  # beyond the top-3: ignored
    ]
    r = score([f], models, ests, "linemod")
    add = r.errors[1]["add"]
    assert add[0] == pytest.approx(0.002, abs=1e-12)
    assert add[1] == pytest.approx(0.003, abs=1e-12)
    assert add[2] == pytest.approx(np.linalg.norm(g1.t + [0.001, 0, 0] - g2.t), abs=1e-12)
    assert r.metrics["estimates"]["ignored_beyond_top_k"] == 1
    assert r.metrics["objects"]["1"]["accuracy_add_s_0.1d"] == pytest.approx(2 / 3)
    # BOP matches per threshold: at every MSSD threshold the third estimate finds g0, the first g1,
    # the second nothing (g2 is 0.28 m away): recall 2/3 everywhere
    b = score([f], models, ests, "bop", image_width=640).metrics
    np.testing.assert_allclose(b["objects"]["1"]["recall_mssd"], [2 / 3] * 10)


def test_bop_recall_thresholds_scale_with_diameter_and_width():
    frames, models = _frames(), _models()
    ests = []
    for f in frames:
        ests.append(_shifted(f, f.instances[0], [0.012, 0, 0]))  # MSSD 0.012 = 0.06 d (d = 0.2)
        ests.append(_shifted(f, f.instances[1], [0.0, 0, 0]))
    b = score(frames, models, ests, "bop", image_width=640).metrics
    o1 = b["objects"]["1"]
    np.testing.assert_allclose(o1["recall_mssd"], [0.0] + [1.0] * 9)
    assert o1["ar_mssd"] == pytest.approx(0.9)
    assert o1["mssd"] == pytest.approx(0.012, abs=1e-12)
    # projections move by 640·0.012/z, z within 1 m ± the box's half diagonal: fails 5 px, passes 10 px
    half_diag = np.linalg.norm([0.05, 0.03, 0.02])
    assert 640 * 0.012 / (1 + half_diag) < o1["mspd"] < 640 * 0.012 / (1 - half_diag)
    assert o1["ar_mspd"] == pytest.approx(0.9)
    wide = score(frames, models, ests, "bop", image_width=1280).metrics  # thresholds 10, 20, … px
    assert wide["objects"]["1"]["ar_mspd"] == 1.0
    assert b["all"]["ar_mssd"] == pytest.approx((0.9 * 4 + 1.0 * 4) / 8)
    assert b["class_mean"]["ar_mssd"] == pytest.approx(0.95)
    with pytest.raises(ConfigError, match="image width"):
        score(frames, models, ests, "bop")


def test_bop_uses_symmetries_and_visibility():
    flip = np.eye(4)
    flip[:3, :3] = Rotation.from_euler("z", np.pi).as_matrix()
    models = _models()
    models[1].symmetries = flip[None]
    f = _frames(1)[0]
    f.instances[0].visib_fract = 0.9
    f.instances[1].visib_fract = 0.05  # below BOP's 0.1: not a target
    g = f.instances[0]
    est = PoseEstimate(f.scene_id, f.im_id, 1, 1.0, g.R @ flip[:3, :3], g.t.copy())
    b = score([f], models, [est], "bop", image_width=640).metrics
    assert b["objects"]["1"]["ar_mssd"] == 1.0 and b["objects"]["1"]["mssd"] < 1e-12
    assert "2" not in b["objects"] and b["settings"]["excluded_low_visibility"] == 1
    models[1].symmetries = np.zeros((0, 4, 4))
    b2 = score([f], models, [est], "bop", image_width=640).metrics
    assert b2["objects"]["1"]["ar_mssd"] < 1.0


def test_bad_input_is_a_clear_error():
    frames, models = _frames(), _models()
    bad = PoseEstimate(1, 0, 99, 1.0, np.eye(3), np.zeros(3), line=7)
    with pytest.raises(DataError, match=r"results\.csv: line 7: unknown obj_id 99"):
        score(frames, models, [bad], "linemod", source="results.csv")
    skew = PoseEstimate(1, 0, 1, 1.0, np.diag([1.0, 1.0, 1.2]), np.zeros(3), line=3)
    with pytest.raises(DataError, match="line 3: R is not a rotation"):
        score(frames, models, [skew], "linemod")
    empty = [Frame(None, None, K, [], 1, 0)]
    with pytest.raises(DataError, match="no ground-truth object instances"):
        score(empty, models, [], "linemod")
    with pytest.raises(DataError, match="obj_id 2, which has no object model"):
        score(frames, {1: models[1]}, [], "linemod")
    with pytest.raises(ConfigError, match="unknown protocol"):
        score(frames, models, [], "adds")


def test_model_points_subsampling_is_deterministic():
    m = _models()[1]
    a = select_model_points(m, 50)
    b = select_model_points(m, 50)
    assert a.shape == (50, 3)
    np.testing.assert_array_equal(a, b)
    assert select_model_points(m, None) is not None and len(select_model_points(m, 10_000)) == 400
    frames = _frames()
    ests = [_shifted(f, f.instances[0], [0.003, 0, 0]) for f in frames]
    r = score(frames, _models(), ests, "linemod", model_points=50).metrics
    assert r["settings"]["model_points"] == 50
    assert r["objects"]["1"]["add"] == pytest.approx(0.003, abs=1e-12)


def test_report_files_and_table(tmp_path):
    frames, models = _frames(), _models()
    ests = [_shifted(f, i, [0.004 * (k + 1), 0, 0]) for k, f in enumerate(frames) for i in f.instances]
    r = score(frames, models, ests, "ycbv")
    text = format_table(r.metrics)
    assert "1 ape" in text and "2 glue (sym)" in text and "All instances (pooled)" in text
    written = write_report(r.metrics, tmp_path / "rep", r.errors, "test", {"Timing": "0.1 s / frame"})
    for name in ("metrics.json", "report.md", "curve_adds.png", "curve_add_s.png"):
        assert (tmp_path / "rep" / name).is_file() and name in written
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "| *2 glue* |" in md and "## Timing" in md
    assert json.loads((tmp_path / "rep" / "metrics.json").read_text())["protocol"] == "ycbv"
    b = score(frames, models, ests, "bop", image_width=640)
    write_report(b.metrics, tmp_path / "bop", b.errors, "bop")
    assert (tmp_path / "bop" / "recall_bop.png").is_file()


def test_per_instance_errors_give_known_numbers_and_the_csv(tmp_path):
    """errors.csv: a 5 mm shift reads te 5 mm, ADD 5 mm, re 0°; a 30° turn reads re 30°; a missing estimate
    reads found 0 with empty error cells; the visibility and the 0.1 d threshold come along."""
    import csv

    frames, models = _frames(2), _models()
    frames[0].instances[0].visib_fract = 0.75
    turn = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    f0, f1 = frames
    ests = [_shifted(f0, f0.instances[0], [0.005, 0.0, 0.0], score=0.9),  # ape, 5 mm off
            PoseEstimate(1, 0, 2, 0.8, f0.instances[1].R @ turn, f0.instances[1].t.copy()),  # glue, 30° off
            _shifted(f1, f1.instances[0], [0.0, 0.0, 0.0])]  # ape exact; glue of frame 1 missing
    res = score(frames, models, ests, "linemod")
    ins = res.instances
    assert ins["obj_id"].tolist() == [1, 2, 1, 2] and ins["im_id"].tolist() == [0, 0, 1, 1]
    assert ins["found"].tolist() == [True, True, True, False]
    np.testing.assert_allclose(ins["te"][:3], [0.005, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(ins["re_deg"][:3], [0.0, 30.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(ins["add"][0], 0.005, atol=1e-12)
    assert np.isnan(ins["re_deg"][3]) and np.isinf(ins["add_s"][3]) and np.isnan(ins["score"][3])
    np.testing.assert_allclose(ins["threshold"], [0.02, 0.015, 0.02, 0.015])
    assert ins["correct"].tolist() == [True, bool(ins["adds"][1] < 0.015), True, False]
    assert ins["visib_fract"][0] == 0.75 and np.isnan(ins["visib_fract"][1])

    files = write_report(res.metrics, tmp_path, res.errors, instances=res.instances)
    rows = list(csv.DictReader(files["errors.csv"].open()))
    assert list(rows[0]) == ["scene_id", "im_id", "obj_id", "name", "visib_fract", "found", "score", "add_mm",
                             "adds_mm", "add_s_mm", "re_deg", "te_mm", "threshold_mm", "correct"]
    assert rows[0]["name"] == "ape" and rows[0]["te_mm"] == "5.00" and rows[0]["add_mm"] == "5.00"
    assert rows[0]["visib_fract"] == "0.750" and rows[0]["score"] == "0.9" and rows[0]["correct"] == "1"
    assert rows[1]["re_deg"] == "30.00" and rows[1]["visib_fract"] == ""
    assert rows[3]["found"] == "0" and rows[3]["add_s_mm"] == rows[3]["re_deg"] == rows[3]["score"] == ""
    assert rows[3]["correct"] == "0" and rows[3]["threshold_mm"] == "15.00"
    assert "errors.csv" in (tmp_path / "report.md").read_text()

    bop = score(frames, models, ests, "bop", image_width=640)
    assert {"mssd", "mspd", "re_deg", "te"} <= set(bop.instances) and "correct" not in bop.instances
    np.testing.assert_allclose(bop.instances["mssd"][0], 0.005, atol=1e-9)  # a pure shift: MSSD = its length
    none = score(frames, models, [], "ycbv").instances  # no estimate at all: every row not found
    assert not none["found"].any() and np.isnan(none["te"]).all()


def test_bop_matching_is_redone_at_every_threshold():
    """BOP's ``match_poses`` matches at each threshold among the errors below it: an estimate whose
    nearest target is beyond a small threshold leaves that target to the next estimate, which one
    matching for all thresholds would not. Object 1 (diameter 0.2 m), pure shifts along x (MSSD = the
    shift): e1 (score 0.9) is 0.3 d from g1 and 0.1 d from g2, e2 (0.8) 0.43 d from g1 and 0.03 d from g2."""
    models = _models()
    d = models[1].diameter
    R = np.eye(3)
    g1 = Instance(1, R, np.array([0.0, 0.0, 1.0]), gt_index=0)
    g2 = Instance(1, R, np.array([0.4 * d, 0.0, 1.0]), gt_index=1)
    f = Frame(None, None, K, [g1, g2], 0, 0)
    ests = [PoseEstimate(0, 0, 1, 0.9, R, g1.t + [0.3 * d, 0, 0]),
            PoseEstimate(0, 0, 1, 0.8, R, g1.t + [0.43 * d, 0, 0])]
    b = score([f], models, ests, "bop", image_width=640).metrics["objects"]["1"]
    # thresholds 0.05 .. 0.5 d (errors must be strictly below): up to 0.10 e1 matches nothing and e2 takes
    # g2; from 0.15 e1 takes g2 and e2 is left (0.43 d from g1) until 0.45. One matching by the lowest
    # error (e1 → g2, e2 → g1) would give 0, 0, 1/2 × 6, 1, 1: AR 0.5 instead of 0.6.
    np.testing.assert_allclose(b["recall_mssd"], [0.5] * 8 + [1.0] * 2)
    assert b["ar_mssd"] == pytest.approx(0.6)


def test_bop_top_k_counts_the_visible_targets_only():
    """Top-k per (image, object) with k = the targets kept after the visibility cut (visib_fract ≥ 0.1): with
    one of two instances at 5 % visible, only the best-scored of two estimates is scored."""
    models = _models()
    R = np.eye(3)
    seen = Instance(1, R, np.array([0.0, 0.0, 1.0]), visib_fract=0.9, gt_index=0)
    hidden = Instance(1, R, np.array([0.2, 0.0, 1.0]), visib_fract=0.05, gt_index=1)
    f = Frame(None, None, K, [seen, hidden], 0, 0)
    ests = [PoseEstimate(0, 0, 1, 0.9, R, hidden.t + [0.25, 0, 0]),  # the best score: far from both (wrong)
            PoseEstimate(0, 0, 1, 0.5, R, seen.t)]  # exact, but beyond the top-1
    m = score([f], models, ests, "bop", image_width=640).metrics
    assert m["settings"]["excluded_low_visibility"] == 1
    assert m["estimates"]["ignored_beyond_top_k"] == 1
    assert m["objects"]["1"]["n"] == 1 and m["objects"]["1"]["ar_mssd"] == 0.0


def test_the_report_says_where_the_linemod_failures_are(tmp_path):
    """report.md's failure table: one instance of ape each correct, shifted by 5 cm (over 0.1 d = 2 cm: a
    translation failure), turned 90° in place (a rotation failure) and without an estimate (not found);
    glue exact (symmetric: no rotation median)."""
    from mpf6d.evaluation.report import failure_table

    frames, models = _frames(4), _models()
    turn = Rotation.from_euler("x", 90, degrees=True).as_matrix()
    ests = []
    for k, f in enumerate(frames):
        ape, glue = f.instances
        ests.append(_shifted(f, glue, [0, 0, 0]))
        if k == 0:
            ests.append(_shifted(f, ape, [0, 0, 0]))
        elif k == 1:
            ests.append(_shifted(f, ape, [0.05, 0, 0]))
        elif k == 2:
            ests.append(PoseEstimate(f.scene_id, f.im_id, 1, 1.0, ape.R @ turn, ape.t.copy()))
    r = score(frames, models, ests, "linemod")
    table = failure_table(r.metrics, r.instances).splitlines()
    assert table[2] == "| 1 ape | 4 | 1 | 3 | 1 | 1 | 1 | 0.0 | 0.0 |"  # medians over the 3 found: (0, 0, 90)°, (0, 50, 0) mm
    assert table[3] == "| *2 glue* | 4 | 4 | 0 | 0 | 0 | 0 | — | 0.0 |"
    assert table[4] == "| All | 8 | 5 | 3 | 1 | 1 | 1 | | |"
    write_report(r.metrics, tmp_path, r.errors, instances=r.instances)
    assert "## Where the failures are" in (tmp_path / "report.md").read_text()
    assert failure_table(score(frames, models, ests, "ycbv").metrics, r.instances) is None
