"""`mpf6d export` (ONNX graphs of the network stages) and the onnxruntime backend of the Estimator."""
from __future__ import annotations

import json
import re

import numpy as np
import pytest

from inference_data import calibrated_model, model_config_dict, one_torch_thread, synth_dataset, tiny_model_config  # noqa: F401
from inference_data import trained_checkpoint
from mpf6d.checkpoint import load_checkpoint
from mpf6d.cli.main import main
from mpf6d.data import open_dataset
from mpf6d.errors import Mpf6dError
from mpf6d.inference import Estimator
from mpf6d.inference.export import export_onnx, read_manifest
from mpf6d.checkpoint import refiner_trained
from mpf6d.inference.predict import read_poses_json


def test_export_matches_pytorch_and_onnxruntime_predicts_the_same_poses(tmp_path, capsys):
    ckpt = trained_checkpoint()
    out = tmp_path / "model.onnx"
    assert main(["export", "--checkpoint", str(ckpt), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    diffs = {m[0]: float(m[1]) for m in re.findall(r"^(\w+)\s+\S+\s+max abs diff vs PyTorch (\S+)", printed, re.M)}
    assert set(diffs) == {"segmentation", "features", "fusion_heads", "refinement"}
    assert max(diffs.values()) < 1e-4, printed
    manifest = read_manifest(tmp_path / "model.json")
    assert all(p.is_file() for p in manifest["files"].values())
    assert manifest["max_abs_diff"] == pytest.approx(diffs, rel=1e-2, abs=1e-9)

    ds = open_dataset(synth_dataset(), "test")
    torch_est = Estimator.from_checkpoint(ckpt, device="cpu")
    ort_est = Estimator.from_checkpoint(ckpt, backend="onnxruntime", onnx=tmp_path / "model.json", threads=1)
    assert ort_est.backend == "onnxruntime" and ort_est.objects.keys() == torch_est.objects.keys()
    assert ort_est.network_device == "cpu" == torch_est.network_device  # the provider's / the torch device
    n = 0
    for i in range(len(ds)):
        f = ds[i]
        H, W = f.depth.shape
        # the dataset's size, and one whose sides are no multiple of the network's strides (dynamic axes)
        for h, w in ((H, W), (H - 3, W - 5)):
            rgb, depth = f.rgb[:h, :w], f.depth[:h, :w]
            a, b = torch_est.predict(rgb, depth, f.K), ort_est.predict(rgb, depth, f.K)
            assert [p.obj_id for p in a] == [p.obj_id for p in b]
            for p, q in zip(a, b):
                assert np.abs(p.R - q.R).max() < 1e-4 and np.abs(p.t - q.t).max() < 1e-4
                assert abs(p.confidence - q.confidence) < 1e-4 and np.array_equal(p.mask, q.mask)
                n += 1
    assert n > 0

    # the CLI on the onnxruntime backend
    pred = tmp_path / "pred"
    assert main(["predict", "--checkpoint", str(ckpt), "--backend", "onnxruntime", "--onnx", str(tmp_path / "model.json"),
                 "--data", str(synth_dataset()), "--split", "test", "--out", str(pred), "--no-overlay"]) == 0
    poses = read_poses_json(pred / "000000_000000" / "poses.json")
    f = ds[0]
    ref = torch_est.predict(f.rgb, f.depth, f.K)
    assert [p["obj_id"] for p in poses] == [p.obj_id for p in ref]

    # a graph check that fails leaves no manifest (nothing loads the failed graphs), nor an earlier one beside them
    (tmp_path / "strict.json").write_text("{}")
    assert main(["export", "--checkpoint", str(ckpt), "--out", str(tmp_path / "strict.onnx"), "--tolerance", "-1"]) == 2
    assert "no manifest written" in capsys.readouterr().err and not (tmp_path / "strict.json").exists()

    # a bundle from another checkpoint is refused
    doc = json.loads((tmp_path / "model.json").read_text())
    doc["obj_ids"] = doc["obj_ids"][::-1]
    (tmp_path / "other.json").write_text(json.dumps(doc))
    for s, name in doc["stages"].items():
        (tmp_path / f"other.{s}.onnx").write_bytes((tmp_path / name).read_bytes())
    doc["stages"] = {s: f"other.{s}.onnx" for s in doc["stages"]}
    (tmp_path / "other.json").write_text(json.dumps(doc))
    with pytest.raises(Mpf6dError, match="was not exported from this checkpoint"):
        Estimator.from_checkpoint(ckpt, backend="onnxruntime", onnx=tmp_path / "other.json")
    with pytest.raises(Mpf6dError, match="ONNX manifest not found"):
        Estimator.from_onnx(tmp_path / "missing.json")

    # the manifest says whether the refiner was trained, and the ONNX path then refines as the checkpoint's
    assert manifest["refiner_trained"] == refiner_trained(load_checkpoint(ckpt))
    assert ort_est.refine_iters == torch_est.refine_iters
    doc = json.loads((tmp_path / "model.json").read_text())
    doc["refiner_trained"] = False
    (tmp_path / "untrained.json").write_text(json.dumps(doc))
    assert Estimator.from_onnx(tmp_path / "untrained.json").refine_iters == 0
    assert Estimator.from_onnx(tmp_path / "untrained.json", refine_iters=2).refine_iters == 2
    del doc["refiner_trained"]  # a bundle exported before the field: refined as configured
    (tmp_path / "older.json").write_text(json.dumps(doc))
    assert Estimator.from_onnx(tmp_path / "older.json").refine_iters == doc["config"]["model"]["refine_iters_eval"]


@pytest.mark.slow
def test_densefusion_export_falls_back_to_the_dynamo_exporter(tmp_path):
    cfg = tiny_model_config("densefusion")
    model = calibrated_model(cfg, 2)
    res = export_onnx(model, tmp_path / "df.onnx", config={"name": "tiny", "model": model_config_dict(cfg)},
                      obj_ids=[1, 2], objects=[])
    assert res.worst_relative < 1e-4, (res.max_abs_diff, res.output_scale)
    est = Estimator.from_onnx(res.manifest)
    ref = Estimator.from_model(model, [1, 2], device="cpu")
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (96, 128, 3), dtype=np.uint8)
    depth = np.full((96, 128), 0.5, np.float32)
    K = np.array([[100.0, 0, 64], [0, 100.0, 48], [0, 0, 1]])
    a, b = ref.predict(rgb, depth, K), est.predict(rgb, depth, K)
    assert [p.obj_id for p in a] == [p.obj_id for p in b]
    assert all(np.abs(p.t - q.t).max() < 1e-4 for p, q in zip(a, b))


def test_the_segmentations_test_time_flip_is_exported_and_switched_at_run_time(tmp_path):
    """With ``model.seg_test_flip`` the exported segmentation graph holds the mirrored pass too: its
    logits are the mean of the unflipped network's on the frame and on its mirror. The torch backend
    switches it at run time; an ONNX bundle has it in its graph and refuses the other setting."""
    import torch

    from mpf6d.inference.export import sample_inputs

    cfg = tiny_model_config(seg_test_flip=True)
    model = calibrated_model(cfg, 2)
    res = export_onnx(model, tmp_path / "flip.onnx", config={"name": "tiny", "model": model_config_dict(cfg)},
                      obj_ids=[1, 2], objects=[])
    assert res.worst_relative < 1e-4, (res.max_abs_diff, res.output_scale)
    rgb = sample_inputs(cfg, 2, 1, 1, (96, 128))["segmentation"][0]
    with torch.no_grad():
        a, mirrored = model.segment(rgb), model.segment(rgb.flip(-1)).flip(-1)  # no flip: the plain network's
    assert (a - mirrored).abs().max() > 1e-3
    ort = Estimator.from_onnx(res.manifest)
    logits = ort._backend._run("segmentation", {"rgb": rgb}, ["logits"])[0]
    torch.testing.assert_close(logits, model.label_logits(0.5 * (a + mirrored)), atol=1e-4, rtol=1e-4)
    assert ort.seg_test_flip
    ort.seg_test_flip = True  # the bundle's own setting: fine
    with pytest.raises(Mpf6dError, match="exported with seg_test_flip=True"):
        ort.seg_test_flip = False
    est = Estimator.from_model(model, [1, 2], device="cpu", channels_last=False)
    assert est.seg_test_flip
    with torch.no_grad():
        assert torch.equal(est._backend.segment(rgb), model.labels(0.5 * (a + mirrored)))
        est.seg_test_flip = False
        assert torch.equal(est._backend.segment(rgb), model.labels(a))


def test_a_bundle_names_own_dots_stay_in_its_manifest_name(tmp_path):
    """`--out lm.v1.onnx` and `--out lm.v2.onnx` are two bundles: lm.v1.json / lm.v2.json (both were lm.json);
    a bundle exported so before still opens by its name when the old manifest names its stage files."""
    from pathlib import Path

    from mpf6d.inference.export import NETWORK_STAGES, bundle_paths

    for out in ("d/lm.v1.onnx", "d/lm.v1.json", "d/lm.v1"):
        manifest, files = bundle_paths(out)
        assert manifest == Path("d/lm.v1.json")
        assert files == {s: Path(f"d/lm.v1.{s}.onnx") for s in NETWORK_STAGES}
    assert bundle_paths("model.onnx")[0] == Path("model.json") == bundle_paths("model")[0]

    from mpf6d.inference.export import _dotted_legacy_manifest

    files = bundle_paths(tmp_path / "lm.v1.onnx")[1]
    (tmp_path / "lm.json").write_text(json.dumps({"stages": {s: p.name for s, p in files.items()}}))
    assert _dotted_legacy_manifest(tmp_path / "lm.v1.onnx", files) == tmp_path / "lm.json"
    other = bundle_paths(tmp_path / "lm.v2.onnx")[1]  # lm.json is v1's: not v2's manifest
    assert _dotted_legacy_manifest(tmp_path / "lm.v2.onnx", other) is None
