"""`mpf6d predict` end to end: a rendered dataset, a checkpoint trained in the test, every input kind."""
from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from inference_data import one_torch_thread, synth_dataset, trained_checkpoint  # noqa: F401
from mpf6d.cli.main import main
from mpf6d.evaluation.bop_csv import read_bop_results
from mpf6d.inference.predict import read_poses_json
from mpf6d.inference.visualize import GREEN


def test_predict_on_a_bop_split_writes_poses_csv_and_overlays(tmp_path, capsys):
    data, ckpt = synth_dataset(), trained_checkpoint()
    out = tmp_path / "pred"
    assert main(["predict", "--checkpoint", str(ckpt), "--data", str(data), "--split", "test", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "2 frames" in printed
    frames = sorted(p for p in out.iterdir() if p.is_dir())
    # one printed line per pose (or one saying the frame has none), in the frame's order
    for f in frames:
        poses = read_poses_json(f / "poses.json")
        lines = [ln for ln in printed.splitlines() if ln.startswith(f"{f.name}: ")]
        assert len(lines) == max(1, len(poses))
        for ln, p in zip(lines, poses):
            assert f"{p['name']} (obj {p['obj_id']}) confidence {p['confidence']:.2f}" in ln and " m  R = rotvec [" in ln
    assert [f.name for f in frames] == ["000000_000000", "000000_000001"]
    csv_rows = read_bop_results(out / "mpf6d_synth-test.csv")
    from_json = []
    for f in frames:
        doc = json.loads((f / "poses.json").read_text())
        assert doc["format"] == "mpf6d-poses" and doc["image_size"] == [160, 120] and doc["time_s"] > 0
        poses = read_poses_json(f / "poses.json")
        from_json += [(doc["scene_id"], doc["im_id"], p) for p in poses]
        for p in poses:
            assert np.allclose(p["pose"][:3, :3], p["R"]) and np.allclose(p["pose"][:3, 3], p["t"])
            assert abs(np.linalg.det(p["R"]) - 1) < 1e-5
    assert len(from_json) == len(csv_rows) > 0
    # JSON (metres, exact reprs) and CSV (millimetres) hold the same poses
    for (scene, im, p), row in zip(from_json, csv_rows):
        assert (row.scene_id, row.im_id, row.obj_id) == (scene, im, p["obj_id"])
        assert np.allclose(row.R, p["R"], atol=1e-12) and np.allclose(row.t, p["t"], atol=1e-12)
        assert row.score == pytest.approx(p["confidence"]) and row.time > 0

    # the overlay marks the object: green dots where the checkpoint's model points project under the pose
    from mpf6d.checkpoint import load_checkpoint

    import inspect

    from mpf6d.inference.visualize import draw_poses, subsample_points

    objects = load_checkpoint(ckpt).objects
    drawn_max = inspect.signature(draw_poses).parameters["max_points"].default

    def drawn_points(obj_id: int) -> np.ndarray:  # the fixed subset the overlay draws of the carried points
        return subsample_points(objects[obj_id].points.astype(np.float64), drawn_max)

    checked = 0
    for f in frames:  # a two-step model may find nothing in one of the frames: check every frame
        doc = json.loads((f / "poses.json").read_text())
        K = np.asarray(doc["K"])
        overlay = cv2.imread(str(f / "overlay.png"))[..., ::-1]
        rgb = cv2.imread(str(data / "test" / f"{doc['scene_id']:06d}" / "rgb" / f"{doc['im_id']:06d}.png"))[..., ::-1]
        assert overlay.shape == rgb.shape == (120, 160, 3)
        for p in read_poses_json(f / "poses.json"):
            cam = drawn_points(p["obj_id"]) @ p["R"].T + p["t"]
            uv = np.round(cam[:, :2] / cam[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]).astype(int)
            inside = (cam[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < 160) & (uv[:, 1] >= 0) & (uv[:, 1] < 120)
            if inside.sum() < 20:
                continue
            hits = (overlay[uv[inside, 1], uv[inside, 0]] == GREEN).all(axis=1)
            assert hits.all()  # the dots are drawn last, on top of boxes, axes and labels
            checked += 1
        if read_poses_json(f / "poses.json"):
            assert (overlay != rgb).any(axis=-1).sum() > 50  # box, axes and label drawn
    # A two-step model's poses may all fall outside the image; then check the same drawing on the
    # frame's ground-truth poses: green dots exactly where the object's model points project.
    if checked == 0:
        from mpf6d.data import open_dataset

        frame = open_dataset(data, split="test")[0]
        assert frame.instances
        drawn = draw_poses(frame.rgb, frame.instances, frame.K, objects, show_label=False)
        for inst in frame.instances:
            cam = drawn_points(inst.obj_id) @ inst.R.T + inst.t
            uv = np.round(cam[:, :2] / cam[:, 2:] * [frame.K[0, 0], frame.K[1, 1]] + frame.K[:2, 2]).astype(int)
            inside = (uv[:, 0] >= 0) & (uv[:, 0] < 160) & (uv[:, 1] >= 0) & (uv[:, 1] < 120)
            assert inside.sum() >= 20
            assert (drawn[uv[inside, 1], uv[inside, 0]] == GREEN).all(axis=1).all()


def test_predict_on_image_files_and_folders(tmp_path, capsys):
    data, ckpt = synth_dataset(), trained_checkpoint()
    scene = data / "test" / "000000"
    rgb, depth = scene / "rgb" / "000000.png", scene / "depth" / "000000.png"
    out1 = tmp_path / "one"
    assert main(["predict", "--checkpoint", str(ckpt), "--rgb", str(rgb), "--depth", str(depth),
                 "--camera", str(data / "camera.json"), "--out", str(out1)]) == 0
    single = read_poses_json(out1 / "000000" / "poses.json")
    assert (out1 / "000000" / "overlay.png").is_file() and not list(out1.glob("*.csv"))
    folder = tmp_path / "frames"
    (folder / "rgb").mkdir(parents=True)
    (folder / "depth").mkdir()
    for name in ("a", "b"):
        shutil.copy(rgb, folder / "rgb" / f"{name}.png")
        shutil.copy(depth, folder / "depth" / f"{name}.png")
    cam = json.loads((data / "camera.json").read_text())
    K = f"{cam['fx']},{cam['fy']},{cam['cx']},{cam['cy']}"
    out2 = tmp_path / "many"
    scale = str(cam["depth_scale"] * 1e-3)  # BOP mm per unit → metres per unit
    assert main(["predict", "--checkpoint", str(ckpt), "--frames", str(folder), "--K", K, "--depth-scale", scale,
                 "--out", str(out2), "--no-overlay"]) == 0
    for name in ("a", "b"):
        poses = read_poses_json(out2 / name / "poses.json")
        assert [p["obj_id"] for p in poses] == [p["obj_id"] for p in single]
        assert all(np.allclose(p["t"], q["t"], atol=1e-6) for p, q in zip(poses, single))
        assert not (out2 / name / "overlay.png").exists()
    capsys.readouterr()

    # --skip-bad-frames: a corrupt depth image and one of another size are said and left out, the rest done
    (folder / "depth" / "c.png").write_bytes(b"not a png")
    shutil.copy(rgb, folder / "rgb" / "c.png")
    cv2.imwrite(str(folder / "depth" / "d.png"), np.zeros((60, 80), np.uint16))
    shutil.copy(rgb, folder / "rgb" / "d.png")
    out3 = tmp_path / "skipping"
    base = ["predict", "--checkpoint", str(ckpt), "--frames", str(folder), "--K", K, "--depth-scale", scale,
            "--no-overlay", "--quiet"]
    assert main([*base, "--out", str(out3), "--skip-bad-frames"]) == 1
    said = capsys.readouterr().out
    assert "c: skipped: " in said and "c.png: cannot read depth image" in said
    assert "d: skipped: depth is 80x60 but rgb is 160x120" in said
    assert "2 frames, " in said and "2 frames skipped (above)" in said
    assert sorted(p.name for p in out3.iterdir()) == ["a", "b"]
    assert main([*base, "--out", str(tmp_path / "stopping")]) == 2  # without it the first bad frame stops the run
    assert "cannot read depth image" in capsys.readouterr().err
    for name in ("c", "d"):
        (folder / "depth" / f"{name}.png").unlink()
        (folder / "rgb" / f"{name}.png").unlink()

    # bad input: one line on stderr, exit status 2, no traceback
    small = tmp_path / "small_depth.png"
    cv2.imwrite(str(small), np.zeros((60, 80), np.uint16))
    for argv, message in [
        (["--rgb", str(rgb), "--depth", str(small), "--camera", str(data / "camera.json")], "depth is 80x60 but rgb is 160x120"),
        (["--rgb", str(rgb), "--depth", str(depth), "--K", "1,2,3"], "fx,fy,cx,cy"),
        (["--rgb", str(rgb), "--depth", str(depth), "--K", "nan,200,80,60", "--depth-scale", "1e-4"], "non-finite"),
        (["--rgb", str(rgb), "--depth", str(depth)], "needs the intrinsics"),
        (["--frames", str(folder), "--K", K], "depth_scale"),
        (["--rgb", str(rgb), "--depth", str(depth), "--camera", str(data / "camera.json"), "--backend", "torch",
          "--onnx", str(tmp_path / "b.json")], "runs on the onnxruntime backend, not torch"),
        (["--rgb", str(rgb), "--depth", str(depth), "--camera", str(data / "camera.json"), "--threads", "0"],
         "--threads must be ≥ 1"),
    ]:
        assert main(["predict", "--checkpoint", str(ckpt), *argv, "--out", str(tmp_path / "bad")]) == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_eval_predict_and_bench_build_the_estimator_from_the_same_options(monkeypatch):
    """`mpf6d eval`, `mpf6d predict` and `mpf6d bench --checkpoint` hand the runtime options (device, backend,
    ONNX bundle, threads, memory format) and the inference settings to the Estimator alike; --threads also
    sets torch's."""
    import torch

    from mpf6d.inference import Estimator
    from mpf6d.inference.settings import InferenceSettings

    data, ckpt = synth_dataset(), trained_checkpoint()
    built: list[dict] = []

    class Built(Exception):
        pass

    def from_checkpoint(cls, path, **kw):
        built.append({"path": str(path), **kw})
        raise Built  # enough: the options have arrived (there is no ONNX bundle to load)

    monkeypatch.setattr(Estimator, "from_checkpoint", classmethod(from_checkpoint))
    threads: list[int] = []
    monkeypatch.setattr(torch, "set_num_threads", threads.append)
    common = ["--checkpoint", str(ckpt), "--device", "cpu", "--backend", "onnxruntime", "--onnx", "bundle/model.json",
              "--refine-iters", "1", "--threads", "1", "--icp-iters", "3", "--icp-metric", "plane",
              "--set", "model.icp_trim=0.8"]
    for argv in (["eval", *common, "--data", str(data), "--split", "test", "--protocol", "linemod", "--out", "e"],
                 ["predict", *common, "--data", str(data), "--split", "test", "--out", "p"],
                 ["bench", *common]):
        with pytest.raises(Built):
            main(argv)
    monkeypatch.undo()
    assert len(built) == 3 and set(threads) == {1}
    for kw in built:
        assert kw == {"path": str(ckpt), "device": "cpu", "backend": "onnxruntime", "onnx": "bundle/model.json",
                      "threads": 1, "channels_last": None,
                      "settings": InferenceSettings(refine_iters=1, icp_iters=3, icp_metric="plane",
                                                    model={"icp_trim": 0.8})}
    # the settings are the estimator's: checked on a real one
    from mpf6d.cli.inference_args import estimator_from_args
    from mpf6d.cli.main import build_parser

    est = estimator_from_args(build_parser().parse_args(["predict", "--checkpoint", str(ckpt), "--out", "p",
                                                         "--threads", "1", "--icp-iters", "3",
                                                         "--icp-metric", "plane"]))
    assert est.icp_iters == 3 and est.icp_metric == "plane"
    assert est.settings.icp_iters == 3 and est.settings.icp_metric == "plane"
