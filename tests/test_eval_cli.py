"""`mpf6d eval`: estimator over a split → BOP CSV with times → the evaluation library's metrics and report."""
from __future__ import annotations

import json

import pytest

from inference_data import one_torch_thread, synth_dataset, trained_checkpoint  # noqa: F401
from mpf6d.cli.main import main
from mpf6d.evaluation.bop_csv import read_bop_results


def test_eval_writes_csv_metrics_report_curves_and_overlays(tmp_path, capsys):
    data, ckpt = synth_dataset(), trained_checkpoint()
    out = tmp_path / "eval"
    assert main(["eval", "--checkpoint", str(ckpt), "--data", str(data), "--split", "test", "--protocol", "linemod",
                 "--out", str(out), "--overlays", "1"]) == 0
    printed = capsys.readouterr().out
    assert "protocol: linemod" in printed and "2 frames" in printed
    csv = out / "mpf6d_synth-test.csv"
    rows = read_bop_results(csv)
    assert rows and all(r.time > 0 for r in rows)
    assert len({(r.scene_id, r.im_id, r.time) for r in rows}) == len({(r.scene_id, r.im_id) for r in rows})
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["protocol"] == "linemod" and metrics["dataset"]["frames"] == 2
    assert metrics["timing"]["frames_per_s"] > 0 and metrics["estimator"]["backend"] == "torch"
    for name in ("report.md", "curve_adds.png", "curve_add_s.png", "overlays/000000_000000.png"):
        assert (out / name).is_file(), name
    report = (out / "report.md").read_text()
    assert "ADD(-S) < 0.1d (%)" in report and "overlays/000000_000000.png" in report and "## Timing" in report
    # one row per GT instance; its correct flags give the metrics' accuracy
    import csv as csv_module
    errors = list(csv_module.DictReader((out / "errors.csv").open()))
    assert len(errors) == metrics["all"]["n"]
    correct = sum(r["correct"] == "1" for r in errors)
    assert correct == pytest.approx(metrics["all"]["accuracy_add_s_0.1d"] * len(errors))
    assert sum(r["found"] == "0" for r in errors) == metrics["all"]["not_found"]

    # the same numbers as scoring the CSV with `mpf6d score`
    assert main(["score", "--data", str(data), "--split", "test", "--results", str(csv), "--protocol", "linemod",
                 "--json"]) == 0
    scored = json.loads(capsys.readouterr().out)
    assert scored["objects"].keys() == metrics["objects"].keys()
    for obj, d in scored["objects"].items():
        for key, value in d.items():
            if isinstance(value, float):
                assert metrics["objects"][obj][key] == pytest.approx(value, rel=1e-9), (obj, key)


def test_eval_ycbv_protocol_on_a_subset_and_bad_input(tmp_path, capsys):
    data, ckpt = synth_dataset(), trained_checkpoint()
    capsys.readouterr()  # what building them printed (when this test is the first to need them)
    out = tmp_path / "ycbv"
    assert main(["eval", "--checkpoint", str(ckpt), "--data", str(data), "--split", "test", "--protocol", "ycbv",
                 "--out", str(out), "--max-frames", "1", "--overlays", "0", "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out)
    assert metrics["dataset"]["frames"] == 1 and "auc_adds" in metrics["all"]
    assert not (out / "overlays").exists()
    assert metrics["estimator"]["icp_iters"] == 0  # the config's default: the network's poses
    from mpf6d.inference.settings import InferenceSettings

    # every inference setting scored is named, by the keys `mpf6d bench --json` names the ones it timed
    assert set(InferenceSettings().to_dict()) <= set(metrics["estimator"])
    assert metrics["estimator"]["translation_vote"] in ("best", "mean", "median")
    assert main(["eval", "--checkpoint", str(ckpt), "--data", str(data), "--split", "test", "--protocol", "ycbv",
                 "--out", str(tmp_path / "icp"), "--max-frames", "1", "--overlays", "0", "--icp-iters", "3",
                 "--icp-points", "200", "--icp-starts", "flips", "--icp-start-margin", "0", "--seg-flip",
                 "--mask-components", "3", "--json"]) == 0
    estimator = json.loads(capsys.readouterr().out)["estimator"]
    assert (estimator["icp_iters"], estimator["icp_num_points"], estimator["icp_starts"],
            estimator["icp_start_margin"], estimator["seg_test_flip"], estimator["mask_components"]) == (
        3, 200, "flips", 0.0, True, 3)
    assert (metrics["estimator"]["seg_test_flip"], metrics["estimator"]["icp_starts"],
            metrics["estimator"]["icp_start_margin"], metrics["estimator"]["mask_components"]) == (
        False, "none", 0.1, 1)  # the checkpoint's
    assert main(["eval", "--checkpoint", str(ckpt), "--data", str(data), "--split", "test", "--protocol", "ycbv",
                 "--out", str(tmp_path / "points"), "--model-points", "0"]) == 2
    assert "--model-points must be a positive number" in capsys.readouterr().err
    assert not (tmp_path / "points").exists()  # refused before any frame ran
    assert main(["eval", "--checkpoint", str(ckpt), "--data", str(data), "--split", "test", "--protocol", "ycbv",
                 "--out", str(tmp_path / "icp"), "--icp-iters", "-1"]) == 2
    assert "--icp-iters must be ≥ 0" in capsys.readouterr().err
    assert main(["eval", "--checkpoint", str(ckpt), "--data", str(data), "--split", "test", "--protocol", "ycbv",
                 "--out", str(tmp_path / "icp"), "--icp-points", "-5"]) == 2
    assert "--icp-points must be ≥ 0" in capsys.readouterr().err
    assert main(["eval", "--checkpoint", str(ckpt), "--data", str(data), "--split", "test", "--protocol", "ycbv",
                 "--out", str(tmp_path / "icp"), "--mask-components", "0"]) == 2
    assert "mask_components must be an integer ≥ 1" in capsys.readouterr().err
    assert main(["eval", "--checkpoint", str(ckpt), "--data", str(data), "--split", "test", "--protocol", "ycbv",
                 "--out", str(tmp_path / "icp"), "--icp-start-margin", "2"]) == 2
    assert "icp_start_margin must be in [0, 2)" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # argparse: not one of the start sets
        main(["eval", "--checkpoint", str(ckpt), "--data", str(data), "--split", "test", "--protocol", "ycbv",
              "--out", str(tmp_path / "icp"), "--icp-starts", "sphere"])
    assert "invalid choice: 'sphere'" in capsys.readouterr().err
    assert main(["eval", "--checkpoint", str(ckpt), "--data", str(data), "--split", "nosuch", "--protocol", "ycbv",
                 "--out", str(out)]) == 2
    assert "no split 'nosuch'" in capsys.readouterr().err
    assert main(["eval", "--checkpoint", str(tmp_path / "missing.pt"), "--data", str(data), "--split", "test",
                 "--protocol", "linemod", "--out", str(out)]) == 2
    assert "checkpoint not found" in capsys.readouterr().err
