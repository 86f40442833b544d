"""`mpf6d bench`: per-stage latency JSON with K objects' work for random weights."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from inference_data import one_torch_thread  # noqa: F401
from mpf6d.cli.main import main
from mpf6d.inference.bench import OBJECT_PX, object_label_map
from train_fast import FAST

TINY = [o for o in FAST if o.startswith("model.")] + ["model.mask_min_pixels=20"]
KEYS = {"config", "device", "threads", "backend", "stages_ms", "total_ms_median", "total_ms_p90", "fps",
        "peak_memory_mb"}


def test_label_map_has_k_objects_of_a_linemod_box_each():
    label = object_label_map(3, 13, (480, 640), stride=4)
    assert label.shape == (1, 120, 160)
    for c in (1, 2, 3):
        assert int((label == c).sum()) == (OBJECT_PX // 4) ** 2
    with pytest.raises(Exception, match="exceeds the network's 2 classes"):
        object_label_map(3, 2, (480, 640), stride=1)


def test_label_map_gives_each_object_its_mask_hypotheses():
    from scipy import ndimage

    from mpf6d.models.mask_postprocess import MaskPostprocess

    label = object_label_map(3, 13, (480, 640), stride=8, components=3)
    for c in (1, 2, 3):
        parts, n = ndimage.label((label[0] == c).numpy(), structure=np.ones((3, 3)))
        sizes = sorted(np.bincount(parts.ravel())[1:].tolist(), reverse=True)
        assert n == 3 and sizes[0] == (OBJECT_PX // 8) ** 2 and sizes[1] == sizes[2] == 5 * 5  # 40 px = 5 cells
    # the shipped post-processing (median filter, 5 x 5 dilation) keeps them apart: three hypotheses a class
    post = MaskPostprocess(median_kernel=3, dilate_kernel=5, min_pixels=50)
    out = post(label == torch.arange(1, 4)[:, None, None], 8, 3)
    assert out.found.view(3, 3).all()
    # LineMOD's 13 objects at stride 8 (49-px squares): the extra components (24 px = 3 x 3 cells) survive too
    label = object_label_map(13, 13, (480, 640), stride=8, components=3)
    out = post(label == torch.arange(1, 14)[:, None, None], 8, 3)
    assert out.found.view(13, 3).all()
    assert object_label_map(2, 13, (480, 640), stride=8).eq(1).sum() == (OBJECT_PX // 8) ** 2  # 1: squares only
    assert int(object_label_map(1, 13, (480, 640), stride=1, components=7).eq(1).sum()) == 120 ** 2 + 6 * 40 ** 2
    with pytest.raises(Exception, match="8 mask components per object do not fit a 480-pixel-high frame"):
        object_label_map(1, 13, (480, 640), stride=1, components=8)


def test_bench_times_the_mask_hypotheses(capsys):
    argv = ["bench", "--config", "small", "--set", *TINY, "--image-size", "240x320", "--frames", "1",
            "--warmup", "0", "--objects", "2", "--threads", "1", "--json"]
    assert main([*argv, "--mask-components", "3"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["mask_components"] == 3 and res["posed_objects"] == 2  # three poses a class, one kept
    assert main([*argv, "--set", *TINY, "model.mask_components=2"]) == 0
    assert json.loads(capsys.readouterr().out)["mask_components"] == 2  # the config's own
    assert main([*argv, "--mask-components", "0"]) == 2
    assert "mask_components must be an integer ≥ 1" in capsys.readouterr().err


@pytest.mark.parametrize("backend", ["torch", pytest.param("onnxruntime", marks=pytest.mark.slow)])
def test_bench_json(backend, capsys):
    argv = ["bench", "--config", "small", "--set", *TINY, "--image-size", "96x128", "--frames", "2",
            "--warmup", "1", "--objects", "2", "--backend", backend, "--threads", "1", "--json"]
    assert main(argv) == 0
    res = json.loads(capsys.readouterr().out)
    assert KEYS <= set(res)
    assert res["config"] == "small" and res["backend"] == backend and res["threads"] == 1
    assert set(res["stages_ms"]) == {"segmentation", "mask_crop", "features", "fusion_heads", "refinement", "icp"}
    assert all(v >= 0 for v in res["stages_ms"].values())
    assert res["total_ms_median"] >= 0.9 * sum(res["stages_ms"].values()) - 1.0
    assert res["total_ms_p90"] >= res["total_ms_median"] and res["fps"] == pytest.approx(1000 / res["total_ms_median"])
    assert res["posed_objects"] == 2 and res["peak_memory_mb"] > 0
    assert res["refine_iters"] == 4  # small's refine_iters_eval
    assert main(["bench", "--config", "small", "--set", *TINY, "--image-size", "96x128", "--frames", "0"]) == 2
    assert "need frames ≥ 1" in capsys.readouterr().err
    assert main(["bench", "--config", "nosuch"]) == 2
    assert "config 'nosuch' not found" in capsys.readouterr().err
