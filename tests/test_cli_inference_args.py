"""One set of inference flags: `mpf6d eval`, `predict` and `bench` take them from one parser
(mpf6d/cli/inference_args.py) and build the same estimator from them, so `mpf6d bench --checkpoint C
--icp-starts none` times what `mpf6d eval --checkpoint C --icp-starts none` scores, and says so."""
from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from inference_data import calibrated_model, model_config_dict, one_torch_thread, tiny_model_config  # noqa: F401
from mpf6d.cli.inference_args import add_inference_args, estimator_from_args, settings_from_args
from mpf6d.cli.main import build_parser, main
from mpf6d.errors import Mpf6dError
from mpf6d.inference import Estimator
from mpf6d.inference.settings import InferenceSettings

DEMO = str(Path(__file__).resolve().parents[1] / "checkpoints" / "demo_small.pt")
#: one timed frame, big enough for demo_small's three mask hypotheses a class
QUICK = ["--frames", "1", "--warmup", "0", "--image-size", "240x320", "--threads", "1", "--device", "cpu"]


def _subparsers() -> dict[str, argparse.ArgumentParser]:
    action = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def _options(p: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    return {o: a for a in p._actions for o in a.option_strings}


def _described(a: argparse.Action) -> tuple:
    return (type(a), a.dest, a.nargs, a.type, a.choices, a.default, a.metavar, a.help)


def _parse(*argv: str) -> argparse.Namespace:
    return build_parser().parse_args(list(argv))


def _eval(*flags: str) -> argparse.Namespace:
    return _parse("eval", "--checkpoint", DEMO, "--data", "unused", "--protocol", "linemod", "--out", "unused", *flags)


def _one_line_error(capsys, argv: list[str], message: str) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err


def test_eval_predict_bench_and_track_expose_the_same_inference_flags():
    shared = argparse.ArgumentParser(add_help=False)
    add_inference_args(shared)
    flags = _options(shared)
    assert {"--icp-starts", "--icp-iters", "--icp-points", "--icp-start-margin", "--icp-metric", "--seg-flip",
            "--no-seg-flip", "--mask-components", "--refine-iters", "--set", "--device", "--backend", "--onnx",
            "--threads", "--memory-format"} == set(flags)
    dests = {a.dest for a in flags.values()}
    subs = _subparsers()
    for name in ("eval", "predict", "bench", "track"):
        own = _options(subs[name])
        # the same option strings for the same settings, and nothing else of theirs goes to those settings
        assert {o for o, a in own.items() if a.dest in dests} == set(flags), name
        for option, action in flags.items():
            assert _described(own[option]) == _described(action), (name, option)


def test_bench_checkpoint_times_the_estimator_eval_scores(capsys):
    flags = ["--icp-starts", "none", "--threads", "1", "--device", "cpu"]
    asked = settings_from_args(_eval(*flags))
    assert asked == InferenceSettings(icp_starts="none")
    assert settings_from_args(_parse("bench", "--checkpoint", DEMO, *flags)) == asked
    assert settings_from_args(_parse("predict", "--checkpoint", DEMO, "--out", "unused", *flags)) == asked

    est = estimator_from_args(_eval(*flags))
    own = Estimator.from_checkpoint(DEMO, device="cpu").settings
    assert own.icp_starts == "turns"  # demo_small's own: the flag changes what is run
    assert est.settings == dataclasses.replace(own, icp_starts="none")

    assert main(["bench", "--checkpoint", DEMO, *flags, *QUICK, "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["settings"] == est.settings.to_dict()  # the settings eval scores are the ones timed
    assert res["settings"]["icp_starts"] == "none" and res["settings"]["icp_iters"] == own.icp_iters
    assert (res["backend"], res["device"], res["threads"], res["overrides"]) == ("torch", "cpu", 1, [])
    assert res["memory_format"] == ("channels_last" if est._backend.channels_last else "contiguous")
    assert res["posed_objects"] == 1 and res["stages_ms"]["icp"] > 0
    # the table names them too
    assert main(["bench", "--checkpoint", DEMO, *flags, *QUICK]) == 0
    printed = capsys.readouterr().out
    assert "settings timed: " in printed and "icp_starts=none" in printed and "icp_iters=40" in printed


def test_bench_checkpoint_takes_set_and_applies_it(capsys):
    sets = ["--set", "model.translation_vote=best", "model.icp_trim=0.8", "--set", "model.icp_iters=2"]
    # --set model.icp_iters is --icp-iters: one setting, one spelling
    assert settings_from_args(_eval(*sets)) == InferenceSettings(icp_iters=2, model={"translation_vote": "best",
                                                                                    "icp_trim": 0.8})
    assert settings_from_args(_eval(*sets)) == settings_from_args(
        _eval("--icp-iters", "2", "--set", "model.translation_vote=best", "model.icp_trim=0.8"))
    est = estimator_from_args(_eval(*sets, "--device", "cpu"))
    assert est.model_config.translation_vote == "best" and est._backend.model.cfg.translation_vote == "best"
    assert est.model_config.icp_trim == 0.8 and est.icp_iters == 2
    assert est.config["model"]["translation_vote"] == "best"  # the config the estimator reports
    assert main(["bench", "--checkpoint", DEMO, *sets, *QUICK, "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["settings"] == est.settings.to_dict()
    assert (res["settings"]["translation_vote"], res["settings"]["icp_trim"], res["settings"]["icp_iters"]) == (
        "best", 0.8, 2)
    assert res["overrides"] == ["model.translation_vote=best", "model.icp_trim=0.8", "model.icp_iters=2"]


def test_combinations_that_make_no_sense_are_refused(capsys):
    bench = ["bench", "--checkpoint", DEMO, *QUICK]
    _one_line_error(capsys, [*bench, "--set", "train.lr=0.1"],
                    "with a checkpoint, --set takes model.KEY=VALUE inference settings only, not train.*")
    _one_line_error(capsys, [*bench, "--set", "model.num_points=100"],
                    "model.num_points is not an inference setting (it is what the weights were trained with)")
    _one_line_error(capsys, [*bench, "--icp-iters", "3", "--set", "model.icp_iters=5"],
                    "--icp-iters 3 and --set model.icp_iters=5 disagree: keep one")
    _one_line_error(capsys, [*bench, "--seg-flip", "--set", "model.seg_test_flip=false"],
                    "--seg-flip and --set model.seg_test_flip=False disagree")
    _one_line_error(capsys, [*bench, "--backend", "onnxruntime", "--memory-format", "channels_last"],
                    "--memory-format channels_last is the torch backend's; onnxruntime (--backend onnxruntime)")
    _one_line_error(capsys, [*bench, "--onnx", "b/model.json", "--memory-format", "contiguous"],
                    "onnxruntime (--onnx) lays out its graphs itself")
    _one_line_error(capsys, [*bench, "--backend", "torch", "--onnx", "b/model.json"],
                    "runs on the onnxruntime backend, not torch: drop --onnx or --backend torch")
    _one_line_error(capsys, [*bench, "--icp-points", "-1"], "--icp-points must be ≥ 0, got -1")
    _one_line_error(capsys, [*bench, "--set", "model.icp_trim=2"], "inference settings: model.icp_trim: must be in")
    _one_line_error(capsys, ["bench", "--config", "small", "--onnx", "b/model.json"], "--onnx goes with --checkpoint")
    _one_line_error(capsys, ["bench", "--config", "small", "--icp-iters", "1", "--set", "model.icp_iters=2"],
                    "--icp-iters 1 and --set model.icp_iters=2 disagree")
    # the same refusals from eval's flags (one function reads them)
    with pytest.raises(Mpf6dError, match="--icp-iters 3 and --set model.icp_iters=5 disagree"):
        settings_from_args(_eval("--icp-iters", "3", "--set", "model.icp_iters=5"))
    with pytest.raises(Mpf6dError, match="not data.*"):
        settings_from_args(_eval("--set", "data.root=x"))


def _tiny_checkpoint(tmp_path: Path) -> str:
    from mpf6d.checkpoint import ObjectInfo, save_checkpoint

    cfg = tiny_model_config()
    model = calibrated_model(cfg, 2)
    pts = (np.random.default_rng(0).normal(size=(50, 3)) * 0.02).astype(np.float32)
    objects = [ObjectInfo(o, f"o{o}", 0.1, False, pts) for o in (1, 2)]
    return str(save_checkpoint(tmp_path / "tiny.pt", model_state=model.state_dict(),
                               config={"name": "tiny", "objects": [1, 2], "model": model_config_dict(cfg), "train": {}},
                               obj_ids=[1, 2], objects=objects, epoch=1, step=5))


def test_an_onnx_bundle_takes_the_settings_outside_its_graphs(tmp_path, capsys):
    ckpt = _tiny_checkpoint(tmp_path)
    assert main(["export", "--checkpoint", ckpt, "--out", str(tmp_path / "b.onnx")]) == 0
    capsys.readouterr()
    bench = ["bench", "--checkpoint", ckpt, "--onnx", str(tmp_path / "b.json"), "--frames", "1", "--warmup", "0",
             "--image-size", "96x128", "--threads", "1", "--json"]
    assert main([*bench, "--icp-starts", "flips", "--icp-iters", "2", "--set", "model.icp_trim=0.8"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["backend"] == "onnxruntime" and res["memory_format"] is None
    assert (res["settings"]["icp_starts"], res["settings"]["icp_iters"], res["settings"]["icp_trim"]) == (
        "flips", 2, 0.8)
    _one_line_error(capsys, [*bench, "--set", "model.translation_vote=median"],
                    "was exported with model.translation_vote='best' in its graphs; for 'median', export a copy made "
                    "with `mpf6d export --weights-only --set model.translation_vote=median`")
    _one_line_error(capsys, [*bench, "--seg-flip"], "was exported with model.seg_test_flip=False in its graphs")
    # no bundle: the checkpoint is exported with the settings asked, the flip in its segmentation graph
    est = estimator_from_args(_parse("bench", "--checkpoint", ckpt, "--backend", "onnxruntime", "--seg-flip",
                                     "--set", "model.translation_vote=median", "--threads", "1"))
    assert est.backend == "onnxruntime" and est.seg_test_flip and est.settings.model["translation_vote"] == "median"


def test_settings_are_checked_and_applied_to_an_estimator_in_memory():
    with pytest.raises(Mpf6dError, match="mask_components must be an integer ≥ 1"):
        InferenceSettings(mask_components=0)
    with pytest.raises(Mpf6dError, match="icp_iters given twice"):
        InferenceSettings(icp_iters=1, model={"icp_iters": 2})
    assert InferenceSettings(model={"refine_iters_eval": 1}) == InferenceSettings(refine_iters=1)
    est = Estimator.from_model(calibrated_model(tiny_model_config(), 2), [1, 2], device="cpu", channels_last=False,
                               settings=InferenceSettings(icp_starts="flips", icp_iters=3))
    assert (est.icp_starts, est.icp_iters) == ("flips", 3)
    with pytest.raises(Mpf6dError, match="model.translation_vote is fixed when the network is built"):
        est.apply(InferenceSettings(model={"translation_vote": "median"}))
    est.apply(InferenceSettings(model={"translation_vote": "best"}, mask_components=2))  # its own: fine
    assert est.mask_components == 2 and est.settings.mask_components == 2
