"""The shipped checkpoints work out of the box: `mpf6d predict --checkpoint checkpoints/<model>.pt` on frames
of its objects that it never saw prints their names and poses and draws them.

The frames are rendered here with a master seed that no checkpoint's training data (docs/models.md) nor the
demo uses, at the LineMOD camera and distances the checkpoints were trained for: `demo_small` on the
embedded default objects, `linemod_synth_small` on the six LineMOD meshes of ../shared/data/linemod_models
(skipped where that folder is absent).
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
LINEMOD_SYNTH_SMALL = REPO / "checkpoints" / "linemod_synth_small.pt"
LINEMOD_MODELS = REPO / ".." / "shared" / "data" / "linemod_models"
SEED = 7  # not 100 / 300 (the checkpoints' training data), 301 (linemod_synth_small's test) nor 1 (the demo)
MAX_TRANSLATION_ERROR = 0.03  # metres
#: of the 6 objects of the two frames, placed within MAX_TRANSLATION_ERROR; from each model's validation
#: figures (docs/models.md), set before the test first ran. demo_small: 90 % found, mean translation error
#: 18 mm from predicted masks.
MIN_PLACED_DEMO = 4
#: linemod_synth_small: 71 % found and 35 % within 0.1 d (10–26 mm for its objects) from predicted masks on its
#: validation frames: at least 2 of 6 within 3 cm
MIN_PLACED_LINEMOD = 2


def _render(out: Path, models: str | Path) -> Path:
    assert main(["synth", "--models", str(models), "--out", str(out), "--train-frames", "0", "--test-frames", "2",
                 "--objects-per-frame", "3", "--seed", str(SEED), "--workers", "1", "--no-progress"]) == 0
    return out


@pytest.fixture(scope="module")
def frames(tmp_path_factory) -> Path:
    return _render(tmp_path_factory.mktemp("shipped") / "data", "default")


def test_demo_small_predicts_names_and_poses_of_the_default_objects(frames, tmp_path, capsys):
    assert DEMO_SMALL.is_file(), "checkpoints/demo_small.pt is part of the repository (docs/models.md)"
    _check_predictions(DEMO_SMALL, frames, default_object_names(), MIN_PLACED_DEMO, tmp_path, capsys)


@pytest.mark.skipif(not LINEMOD_MODELS.is_dir(), reason="../shared/data/linemod_models absent")
def test_linemod_synth_small_predicts_names_and_poses_of_the_linemod_objects(tmp_path, capsys):
    from mpf6d.data.names import LINEMOD_NAMES

    assert LINEMOD_SYNTH_SMALL.is_file(), "checkpoints/linemod_synth_small.pt is part of the repository"
    frames = _render(tmp_path / "data", LINEMOD_MODELS)
    _check_predictions(LINEMOD_SYNTH_SMALL, frames, LINEMOD_NAMES, MIN_PLACED_LINEMOD, tmp_path, capsys)


def _check_predictions(ckpt: Path, frames: Path, names: dict[int, str], min_placed: int, tmp_path: Path,
                       capsys) -> None:
    out = tmp_path / "pred"
    assert main(["predict", "--checkpoint", str(ckpt), "--data", str(frames), "--split", "test",
                 "--out", str(out)]) == 0
    printed = capsys.readouterr().out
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
    assert n_close >= min_placed, printed


def test_depth_refinement_brings_the_shipped_demo_poses_closer(frames):
    """The depth refinement (``model.icp_iters``, trimmed ICP after the network) on the same frames: the
    objects posed either way are closer to their true pose after it (mean ADD and translation error),
    from the network's own points and from ``model.icp_num_points`` of their own, with the shipped
    point-to-plane steps and with point-to-point ones."""
    from mpf6d.inference import Estimator

    est = Estimator.from_checkpoint(DEMO_SMALL, device="cpu")
    assert est.icp_metric == "plane"  # as shipped (docs/models.md)
    ds = open_dataset(frames, "test")
    errors: dict[tuple[int, int, str], list[tuple[int, int, float, float]]] = {
        (0, 0, "plane"): [], (40, 0, "plane"): [], (40, 512, "plane"): [], (40, 512, "point"): []}
    for iters, points, metric in errors:
        est.icp_iters = iters
        est.icp_num_points = points
        est.icp_metric = metric
        for i in range(len(ds)):
            f = ds[i]
            gt = {inst.obj_id: inst for inst in f.instances}
            for p in est.predict(f.rgb, f.depth, f.K):
                if p.obj_id in gt:
                    x = est.objects[p.obj_id].points
                    g = gt[p.obj_id]
                    add = np.linalg.norm(x @ p.R.T + p.t - (x @ g.R.T + g.t), axis=1).mean()
                    errors[iters, points, metric].append((i, p.obj_id, float(add), float(np.linalg.norm(p.t - g.t))))
    before = np.array(errors[0, 0, "plane"])[:, 2:]
    assert len(before) >= 4
    for key in list(errors)[1:]:
        assert [e[:2] for e in errors[0, 0, "plane"]] == [e[:2] for e in errors[key]]  # the same objects
        after = np.array(errors[key])[:, 2:]
        assert after[:, 0].mean() < 0.8 * before[:, 0].mean(), (key, before, after)
        assert after[:, 1].mean() < before[:, 1].mean(), (key, before, after)
    assert not np.allclose(np.array(errors[40, 512, "point"])[:, 2:], np.array(errors[40, 512, "plane"])[:, 2:])
    assert not np.allclose(np.array(errors[40, 0, "plane"])[:, 2:], np.array(errors[40, 512, "plane"])[:, 2:])


def test_the_depth_check_drops_poses_the_depth_contradicts_and_keeps_most_placed_ones(frames):
    """``model.min_depth_agreement`` (the mask check against the depth): on the rendered frames at least
    ``MIN_PLACED_DEMO`` of the posed objects that lie within 3 cm of their truth are kept at 0.2 (a pose
    2–3 cm off or a partly hidden object may fall under it); with the depth replaced by speckle (each
    pixel uniform in 0.5–3 m: no surface an object could lie on; the same colours, so the same masks),
    every pose is dropped, where without the check the estimator still reports them. (A flat wall would
    not do: an object laid flat on it agrees with it.)"""
    from mpf6d.inference import Estimator
    from mpf6d.inference.settings import InferenceSettings

    plain = Estimator.from_checkpoint(DEMO_SMALL, device="cpu")
    checked = Estimator.from_checkpoint(DEMO_SMALL, device="cpu",
                                        settings=InferenceSettings(model={"min_depth_agreement": 0.2}))
    assert checked.settings.model["min_depth_agreement"] == 0.2
    ds = open_dataset(frames, "test")
    kept_close = close = 0
    for i in range(len(ds)):
        f = ds[i]
        gt = {inst.obj_id: inst for inst in f.instances}
        every = plain.predict(f.rgb, f.depth, f.K)
        kept = checked.predict(f.rgb, f.depth, f.K)
        assert {p.obj_id for p in kept} <= {p.obj_id for p in every}
        for p in every:
            if p.obj_id in gt and np.linalg.norm(p.t - gt[p.obj_id].t) < MAX_TRANSLATION_ERROR:
                close += 1
                kept_close += p.obj_id in {q.obj_id for q in kept}
        speckle = np.random.default_rng(i).uniform(0.5, 3.0, f.depth.shape).astype(np.float32)
        assert plain.predict(f.rgb, speckle, f.K)  # posed without the check
        assert checked.predict(f.rgb, speckle, f.K) == []
    assert close >= MIN_PLACED_DEMO and kept_close >= MIN_PLACED_DEMO


def test_the_region_gate_drops_regions_the_segmentation_is_unsure_of(frames):
    """``model.mask_min_prob``: at 1 no region's mean class probability is high enough and nothing is
    posed; at a low floor the same objects as without the gate."""
    from mpf6d.inference import Estimator
    from mpf6d.inference.settings import InferenceSettings

    def at(floor: float) -> Estimator:
        return Estimator.from_checkpoint(DEMO_SMALL, device="cpu",
                                         settings=InferenceSettings(model={"mask_min_prob": floor}))

    plain, low, full = Estimator.from_checkpoint(DEMO_SMALL, device="cpu"), at(0.05), at(1.0)
    ds = open_dataset(frames, "test")
    for i in range(len(ds)):
        f = ds[i]
        every = plain.predict(f.rgb, f.depth, f.K)
        assert every and full.predict(f.rgb, f.depth, f.K) == []
        assert [p.obj_id for p in low.predict(f.rgb, f.depth, f.K)] == [p.obj_id for p in every]
