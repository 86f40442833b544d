"""BOP results CSV: round trip, units, and clear errors for bad rows."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mpf6d.errors import DataError
from mpf6d.evaluation.bop_csv import PoseEstimate, read_bop_results, write_bop_results

GOOD_R = "1 0 0 0 1 0 0 0 1"


def test_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    R = Rotation.random(5, random_state=0).as_matrix()
    ests = [PoseEstimate(i // 2, 10 + i, 1 + i % 3, float(rng.random()), R[i], rng.normal(size=3) * 0.1 + [0, 0, 0.9], 0.12)
            for i in range(5)]
    path = tmp_path / "res.csv"
    write_bop_results(path, ests)
    lines = path.read_text().splitlines()
    assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time"
    # t is written in millimetres
    t_mm = np.array([float(v) for v in lines[1].split(",")[5].split()])
    np.testing.assert_allclose(t_mm, ests[0].t * 1000.0, rtol=1e-15)
    back = read_bop_results(path)
    assert len(back) == 5
    for a, b in zip(ests, back):
        assert (a.scene_id, a.im_id, a.obj_id) == (b.scene_id, b.im_id, b.obj_id)
        assert b.score == a.score and b.time == a.time
        np.testing.assert_array_equal(b.R, a.R)
        np.testing.assert_allclose(b.t, a.t, rtol=1e-15, atol=0)
    assert [b.line for b in back] == [2, 3, 4, 5, 6]


def test_reads_without_header_and_reordered_columns(tmp_path):
    p = tmp_path / "a.csv"
    p.write_text(f"1,2,3,0.5,{GOOD_R},10 20 300,-1\n\n1,3,3,0.4,{GOOD_R},0 0 500,0.1\n")
    e = read_bop_results(p)
    assert len(e) == 2 and e[0].line == 1 and e[1].line == 3
    np.testing.assert_allclose(e[0].t, [0.01, 0.02, 0.3])
    q = tmp_path / "b.csv"
    q.write_text(f"obj_id,scene_id,im_id,score,time,R,t\n7,1,2,0.9,0.05,{GOOD_R},1 2 3\n")
    (f,) = read_bop_results(q)
    assert (f.scene_id, f.im_id, f.obj_id, f.score, f.time) == (1, 2, 7, 0.9, 0.05)


@pytest.mark.parametrize(
    "row, message",
    [
        (f"1,2,3,0.5,{GOOD_R},10 20 300", "expected 7 comma-separated fields"),
        (f"1,x,3,0.5,{GOOD_R},10 20 300,-1", "must be integers"),
        (f"1,2,3,high,{GOOD_R},10 20 300,-1", "score and time must be numbers"),
        ("1,2,3,0.5,1 0 0 0 1 0 0 0,10 20 300,-1", "R must have 9 values"),
        (f"1,2,3,0.5,{GOOD_R},10 20,-1", "t must have 3 values"),
        ("1,2,3,0.5,1 0 0 0 1 0 0 0 2,10 20 300,-1", "R is not a rotation"),
        ("1,2,3,0.5,1 0 0 0 1 0 0 0 -1,10 20 300,-1", "R is not a rotation"),  # a reflection
        ("1,2,3,0.5,1 0 0 0 1 0 0 0 nan,10 20 300,-1", "R must be 9 finite numbers"),
        (f"1,2,3,0.5,{GOOD_R},10 a 300,-1", "space-separated numbers"),
    ],
)
def test_malformed_row_names_file_and_line(tmp_path, row, message):
    p = tmp_path / "bad.csv"
    p.write_text(f"scene_id,im_id,obj_id,score,R,t,time\n1,1,3,0.5,{GOOD_R},0 0 500,-1\n{row}\n")
    with pytest.raises(DataError) as e:
        read_bop_results(p)
    assert message in str(e.value)
    assert "line 3" in str(e.value) and "bad.csv" in str(e.value)


def test_missing_file_and_bad_header(tmp_path):
    with pytest.raises(DataError, match="results file not found"):
        read_bop_results(tmp_path / "nope.csv")
    p = tmp_path / "h.csv"
    p.write_text("scene_id,im_id,object,score,R,t,time\n")
    with pytest.raises(DataError, match="line 1: header"):
        read_bop_results(p)


def test_rotation_tolerance_accepts_rounded_values(tmp_path):
    R = Rotation.from_euler("xyz", [0.3, 0.2, 0.1]).as_matrix()
    p = tmp_path / "r.csv"
    p.write_text(f"1,1,1,1,{' '.join(f'{v:.5f}' for v in R.ravel())},0 0 800,-1\n")
    (e,) = read_bop_results(p)
    np.testing.assert_allclose(e.R, R, atol=1e-5)
