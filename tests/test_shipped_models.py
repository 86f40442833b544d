"""The shipped checkpoints work out of the box: `mpf6d predict --checkpoint checkpoints/demo_small.pt` on
frames of the default objects it never saw prints their names and poses and draws them.

The frames are rendered here with a master seed that neither the checkpoint's training data (seed 100,
docs/models.md) nor the demo uses, at the LineMOD camera and distances the checkpoint was trained for.
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from inference_data import one_torch_thread  # noqa: F401 (fixture)
from mpf6d.cli.main import main
from mpf6d.data import open_dataset
from mpf6d.inference.predict import read_poses_json
from mpf6d.render.default_objects import default_object_names

REPO = Path(__file__).resolve().parents[1]
DEMO_SMALL = REPO / "checkpoints" / "demo_small.pt"
SEED = 7  # not 100 (the checkpoint's training data) nor 1 (the demo)
#: from demo_small's validation figures (docs/models.md: 90 % of the objects found, mean translation error
#: 18 mm from predicted masks), set before this test first ran: most objects are placed within 3 cm
MAX_TRANSLATION_ERROR = 0.03  # metres
MIN_PLACED = 4  # of the 6 objects of the two frames


@pytest.fixture(scope="module")
def frames(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("shipped") / "data"
    assert main(["synth", "--models", "default", "--out", str(out), "--train-frames", "0", "--test-frames", "2",
                 "--objects-per-frame", "3", "--seed", str(SEED), "--workers", "1", "--no-progress"]) == 0
    return out


def test_demo_small_predicts_names_and_poses_of_the_default_objects(frames, tmp_path, capsys):
    assert DEMO_SMALL.is_file(), "checkpoints/demo_small.pt is part of the repository (docs/models.md)"
    out = tmp_path / "pred"
    assert main(["predict", "--checkpoint", str(DEMO_SMALL), "--data", str(frames), "--split", "test",
                 "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    names = default_object_names()
    ds = open_dataset(frames, "test")
    n_gt = n_close = 0
    for i in range(len(ds)):
        f = ds[i]
        folder = out / f"{f.scene_id:06d}_{f.im_id:06d}"
        poses = read_poses_json(folder / "poses.json")
        doc = json.loads((folder / "poses.json").read_text())
        gt = {inst.obj_id: inst for inst in f.instances}
        n_gt += len(gt)
        for p, raw in zip(poses, doc["poses"]):
            assert raw["name"] == names[p["obj_id"]]  # names, not obj_000003
            assert raw["name"] in printed
            if p["obj_id"] in gt:
                n_close += float(np.linalg.norm(p["t"] - gt[p["obj_id"]].t)) < MAX_TRANSLATION_ERROR
        overlay = cv2.imread(str(folder / "overlay.png"))
        assert overlay is not None and overlay.shape == (480, 640, 3)
        if poses:
            assert (overlay[..., ::-1] != f.rgb).any(axis=-1).sum() > 500  # boxes, axes, labels, model points
    assert n_gt == 6
    assert n_close >= MIN_PLACED, printed
