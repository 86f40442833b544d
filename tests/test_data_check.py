"""``mpf6d data check`` on consistent fixtures (passes) and on the field's classic mistakes (flagged)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from mpf6d.cli.main import main
from mpf6d.data.check import mask_hit_fraction, visible_depth_residuals
from test_data_fixtures import SMALL_K, Box, box_points, render, rotation, write_bop, write_linemod, write_ycbv


def check_json(path, capfd, *args):
    rc = main(["data", "check", str(path), "--json", *args])
    out, err = capfd.readouterr()
    return rc, json.loads(out), err


def test_consistent_bop_passes(tmp_path, capfd):
    write_bop(tmp_path)
    rc, r, err = check_json(tmp_path, capfd)
    assert rc == 0 and r["problems"] == [] and err == ""
    assert (r["format"], r["frames"], r["instances"], r["objects"]) == ("bop", 3, 6, {"1": 3, "2": 3})
    assert r["mask_hit_fraction"] >= 0.9 and r["median_depth_residual_m"] < 0.01
    assert r["intrinsics"] == {"fx": 200.0, "fy": 200.0, "cx": 80.0, "cy": 60.0, "distinct": 1}
    lo, hi = r["depth_range_m"]
    assert 0.45 < lo < 0.55 and 0.6 < hi < 0.7
    assert r["models"]["2"]["symmetric"] and not r["models"]["1"]["symmetric"]


def test_occluded_objects_pass_with_visible_masks(tmp_path, capfd):
    write_bop(tmp_path, occluded=True)
    rc, r, _ = check_json(tmp_path, capfd)
    hit2 = r["per_object"]["2"]["mask_hit_fraction"]
    assert rc == 0 and r["problems"] == []
    assert 0.7 <= hit2 < 0.9 and r["per_object"]["1"]["mask_hit_fraction"] >= 0.9  # 2 is partly hidden by 1
    assert r["median_depth_residual_m"] < 0.01


def test_depth_scaled_by_1000_is_flagged(tmp_path, capfd):
    write_bop(tmp_path, depth_scale_written=100.0)  # PNGs are in 0.1 mm, the file claims 100 mm
    rc, r, _ = check_json(tmp_path, capfd)
    assert rc == 1 and r["median_depth_residual_m"] > 1
    assert len(r["problems"]) == 1 and "measured depth is 1001 x the ground-truth" in r["problems"][0]


def test_nothing_measured_is_a_problem_not_a_pass(tmp_path, capfd):
    """Empty masks everywhere (label values off by one), all-zero depth, or no frame sampled: before, each
    printed "n/a" figures and "OK: no problems found"."""
    import cv2

    write_bop(tmp_path / "masks")
    for f in (tmp_path / "masks" / "test" / "000001" / "mask_visib").glob("*.png"):
        cv2.imwrite(str(f), np.zeros((120, 160), np.uint8))
    rc, r, _ = check_json(tmp_path / "masks", capfd)
    assert rc == 1 and r["empty_masks"] == 6 and r["mask_hit_fraction"] is None
    assert r["problems"] == ["6 of 6 sampled instances have an empty mask (masks of another object or frame, or "
                             "label values / class indices off by one?)"]
    # fully hidden instances (BOP lists them: visib_fract 0, an empty visible mask) are no problem
    gt_info = tmp_path / "masks" / "test" / "000001" / "scene_gt_info.json"
    info = json.loads(gt_info.read_text())
    for frame in info.values():
        for inst in frame:
            inst["visib_fract"] = 0.0
    gt_info.write_text(json.dumps(info))
    rc, r, _ = check_json(tmp_path / "masks", capfd)
    assert rc == 0 and r["problems"] == [] and r["empty_masks"] == 0
    write_bop(tmp_path / "depth")
    for f in (tmp_path / "depth" / "test" / "000001" / "depth").glob("*.png"):
        cv2.imwrite(str(f), np.zeros((120, 160), np.uint16))
    rc, r, _ = check_json(tmp_path / "depth", capfd)
    assert rc == 1 and any("no valid depth in any of the 3 sampled frames" in p for p in r["problems"])
    assert main(["data", "check", str(tmp_path / "depth"), "--frames", "0"]) == 2
    assert "--frames must be >= 1" in capfd.readouterr().err


def test_a_transposed_K_is_named(tmp_path, capfd):
    write_bop(tmp_path)
    cams = tmp_path / "test" / "000001" / "scene_camera.json"
    doc = json.loads(cams.read_text())
    for c in doc.values():
        c["cam_K"] = np.array(c["cam_K"]).reshape(3, 3).T.reshape(-1).tolist()
    cams.write_text(json.dumps(doc))
    rc, r, _ = check_json(tmp_path, capfd)
    assert rc == 1 and "K of frame 1/0 looks transposed (cx, cy in its last row: stored column-major?)" in r["problems"]


def test_transposed_rotations_are_flagged(tmp_path, capfd):
    write_bop(tmp_path, transpose_R=True)
    rc, r, _ = check_json(tmp_path, capfd)
    assert rc == 1 and r["mask_hit_fraction"] < 0.85 and r["mask_hit_fraction_transposed_R"] >= 0.9
    assert any("rotations look transposed" in p for p in r["problems"])


def test_wrong_ycbv_factor_depth_is_flagged_and_correct_one_passes(tmp_path, capfd):
    write_ycbv(tmp_path / "good")
    rc, r, _ = check_json(tmp_path / "good", capfd)
    assert rc == 0 and r["format"] == "ycbv" and r["splits"] == ["keyframe", "train"]
    assert r["frames"] == 3 and r["objects"] == {"2": 3, "3": 3}
    assert r["mask_hit_fraction"] >= 0.9 and r["median_depth_residual_m"] < 0.01
    assert set(r["per_split"]) == {"keyframe", "train"} and r["per_split"]["train"]["frames"] == 2
    write_ycbv(tmp_path / "bad", factor_written=10.0)
    rc, r, _ = check_json(tmp_path / "bad", capfd, "--split", "train")
    assert rc == 1 and "measured depth is 1000 x" in r["problems"][0]


def test_linemod_passes_and_text_report(tmp_path, capfd):
    root = tmp_path / "Linemod_preprocessed"
    write_linemod(root)
    rc = main(["data", "check", str(root)])
    out, _ = capfd.readouterr()
    assert rc == 0
    assert "layout: linemod, split(s): test, train" in out and "frames: 4, instances: 4" in out
    assert "intrinsics: fx 572.4114 fy 573.5704 cx 325.2611 cy 242.0490" in out
    assert "OK: no problems found" in out
    rc, r, _ = check_json(root, capfd, "--split", "test", "--frames", "1")
    assert rc == 0 and r["sampled_frames"] == 1 and r["mask_hit_fraction"] >= 0.9


def test_problem_lines_in_text_report(tmp_path, capfd):
    write_bop(tmp_path, transpose_R=True, n_images=1)
    rc = main(["data", "check", str(tmp_path)])
    out, _ = capfd.readouterr()
    assert rc == 1 and "WARNING: rotations look transposed" in out and "1 problem(s) found" in out


def test_residual_uses_the_visible_surface_only():
    # A cube seen face-on: half its points are on the back face, 10 cm behind the front one.
    box = Box(1, np.array([0.05, 0.05, 0.05]), rotation([1, 1, 0], 30), np.array([0.0, 0.0, 0.5]))
    depth, index, _ = render([box], SMALL_K, 160, 120)
    pts = box_points(box.half, 30)
    res, ratio = visible_depth_residuals(pts, box.R, box.t, SMALL_K, depth.astype(np.float32), index == 0, 0.17)
    assert len(res) > 300 and np.median(res) < 0.002 and np.percentile(res, 95) < 0.01
    assert abs(np.median(ratio) - 1) < 0.005
    assert mask_hit_fraction(pts, box.R, box.t, SMALL_K, index == 0) > 0.97
    assert mask_hit_fraction(pts, box.R, box.t + [0.2, 0, 0], SMALL_K, index == 0) == pytest.approx(0.0)
