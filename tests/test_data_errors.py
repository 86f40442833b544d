"""Bad input: one clear line naming the file, exit status 2, no traceback, nothing written."""
from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.io

from mpf6d.cli.main import main
from mpf6d.data import open_dataset
from mpf6d.errors import DataError
from test_data_fixtures import write_bop, write_linemod, write_ycbv

SCENE = Path("test") / "000001"


def snapshot(root: Path) -> dict:
    return {str(p): (p.stat().st_size, p.stat().st_mtime_ns) for p in root.rglob("*")} if root.exists() else {}


def run_check_fails(root: Path, capfd, *args: str) -> str:
    """Run ``mpf6d data check`` in-process; assert exit 2, one stderr line, nothing written; return it."""
    before = snapshot(root)
    cwd_before = set(os.listdir("."))
    rc = main(["data", "check", str(root), *args])
    out, err = capfd.readouterr()
    assert rc == 2, (out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith("mpf6d data: error: ")
    assert snapshot(root) == before and set(os.listdir(".")) == cwd_before
    return lines[0]


@pytest.fixture
def bop(tmp_path):
    write_bop(tmp_path / "bop", n_images=2)
    return tmp_path / "bop"


def test_missing_folder(tmp_path, capfd):
    line = run_check_fails(tmp_path / "nope", capfd)
    assert line.endswith("nope: dataset folder not found") and not (tmp_path / "nope").exists()


def test_unrecognised_layout_and_unknown_split(tmp_path, bop, capfd):
    (tmp_path / "empty").mkdir()
    assert "no dataset layout recognised" in run_check_fails(tmp_path / "empty", capfd)
    assert "no split 'val' (available: test)" in run_check_fails(bop, capfd, "--split", "val")


def test_missing_image(bop, capfd):
    (bop / SCENE / "rgb" / "000001.png").unlink()
    line = run_check_fails(bop, capfd)
    assert "rgb/000001.png: RGB image not found" in line


def test_truncated_png(bop, capfd):
    p = bop / SCENE / "depth" / "000000.png"
    p.write_bytes(p.read_bytes()[:200])
    assert "depth/000000.png: truncated PNG depth image" in run_check_fails(bop, capfd)


def test_undecodable_image(bop, capfd):
    (bop / SCENE / "mask_visib" / "000001_000001.png").write_bytes(b"\x89PNG\r\n\x1a\nnot really" + b"IEND\xaeB`\x82")
    assert "000001_000001.png: cannot decode mask" in run_check_fails(bop, capfd)


def test_depth_of_wrong_size(bop, capfd):
    cv2.imwrite(str(bop / SCENE / "depth" / "000001.png"), np.zeros((120, 159), np.uint16))
    line = run_check_fails(bop, capfd)
    assert "depth/000001.png: depth image is 159x120 but the RGB image is 160x120" in line


def test_malformed_json(bop, capfd):
    p = bop / SCENE / "scene_gt.json"
    p.write_text(p.read_text()[:-40])
    assert "scene_gt.json: malformed JSON at line 1" in run_check_fails(bop, capfd)


def test_malformed_models_info_json(bop, capfd):
    (bop / "models" / "models_info.json").write_text('{"1": {"diameter": 1,}}')
    assert "models_info.json: malformed JSON" in run_check_fails(bop, capfd)


def test_malformed_yaml(tmp_path, capfd):
    root = tmp_path / "Linemod_preprocessed"
    write_linemod(root)
    (root / "data" / "02" / "gt.yml").write_text("0:\n- {obj_id: 2, cam_R_m2c: [1, 2\n")
    line = run_check_fails(root, capfd, "--split", "test")
    assert "data/02/gt.yml: malformed YAML at line" in line


def test_unknown_obj_id_bop(bop, capfd):
    p = bop / SCENE / "scene_gt.json"
    gt = json.loads(p.read_text())
    gt["1"][0]["obj_id"] = 7
    p.write_text(json.dumps(gt))
    line = run_check_fails(bop, capfd)
    assert "scene_gt.json: image 1 names obj_id 7, which has no model" in line


def test_malformed_gt_entry(bop, capfd):
    p = bop / SCENE / "scene_gt.json"
    gt = json.loads(p.read_text())
    gt["1"][1]["cam_R_m2c"] = gt["1"][1]["cam_R_m2c"][:8]
    p.write_text(json.dumps(gt))
    line = run_check_fails(bop, capfd)
    assert "scene_gt.json: malformed instance 1 of image 1 (needs obj_id, cam_R_m2c[9], cam_t_m2c[3])" in line


def test_unknown_obj_id_ycbv(tmp_path, capfd):
    write_ycbv(tmp_path)
    meta = tmp_path / "data" / "0001" / "000001-meta.mat"
    m = scipy.io.loadmat(str(meta))
    m["cls_indexes"] = np.array([[9.0], [3.0]])
    scipy.io.savemat(str(meta), {k: v for k, v in m.items() if not k.startswith("__")})
    line = run_check_fails(tmp_path, capfd)
    assert "000001-meta.mat: cls_indexes names obj_id 9" in line


def test_mm_m_mix_translations_in_metres(tmp_path, capfd):
    write_bop(tmp_path, n_images=1, t_unit_mm=False)
    line = run_check_fails(tmp_path, capfd)
    assert "scene_gt.json: obj_id 1 is 0.0005" in line and "mm and m are mixed" in line


def test_mm_m_mix_ycbv_points_in_mm(tmp_path, capfd):
    write_ycbv(tmp_path, mm_points=True)
    line = run_check_fails(tmp_path, capfd, "--split", "train")
    assert "meta.mat: obj_id 2 is" in line and "mm and m are mixed" in line


def test_mm_m_mix_mesh_in_metres_info_in_mm(tmp_path, capfd):
    root = tmp_path / "Linemod_preprocessed"
    write_linemod(root, mm_models=False)
    line = run_check_fails(root, capfd, "--split", "test")
    assert "obj_01.ply: model size" in line and "disagrees with models_info.yml" in line and "mixed" in line


def test_python_api_raises_data_error_one_line(tmp_path):
    write_bop(tmp_path, n_images=1)
    (tmp_path / SCENE / "scene_camera.json").write_text("[1, 2")
    with pytest.raises(DataError) as e:
        open_dataset(tmp_path)
    assert "\n" not in str(e.value) and str(e.value).startswith(str(tmp_path / SCENE / "scene_camera.json"))
