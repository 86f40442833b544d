"""The Estimator: same results as MPF6D.detect, batches, threads, bad input, foreign checkpoints."""
from __future__ import annotations

import threading

import numpy as np
import pytest
import torch

from inference_data import calibrated_model, frame_with_depth, model_config_dict, one_torch_thread, tiny_model_config  # noqa: F401
from mpf6d.checkpoint import ObjectInfo, save_checkpoint
from mpf6d.errors import ConfigError, Mpf6dError
from mpf6d.inference import Estimator, InputWarning

OBJ_IDS = [5, 6, 7]


def _estimator(arch: str = "mpf6d", channels_last: bool | None = None) -> tuple[Estimator, torch.nn.Module]:
    model = calibrated_model(tiny_model_config(arch), len(OBJ_IDS))
    return Estimator.from_model(model, OBJ_IDS, device="cpu", channels_last=channels_last), model


@pytest.mark.parametrize("arch", ["mpf6d", "densefusion"])
def test_predict_equals_the_networks_detect(arch):
    est, model = _estimator(arch, channels_last=False)
    rgb, depth, K = frame_with_depth()
    x = torch.from_numpy(rgb).permute(2, 0, 1)[None].float() / 255
    dets = model.detect(x, torch.from_numpy(depth)[None], torch.from_numpy(K).float()[None])[0]
    poses = est.predict(rgb, depth, K)
    assert len(poses) == len(dets) > 0
    by_class = {d.obj_class: d for d in dets}
    for p in poses:
        d = by_class[OBJ_IDS.index(p.obj_id) + 1]
        assert np.array_equal(p.R, d.R.double().numpy()) and np.array_equal(p.t, d.t.double().numpy())
        assert p.confidence == pytest.approx(d.confidence, abs=0)
        assert np.array_equal(p.mask, d.mask.numpy())
        assert p.pose.shape == (4, 4) and np.array_equal(p.pose[:3, 3], p.t)
        assert abs(np.linalg.det(p.R) - 1) < 1e-5
    assert [p.confidence for p in poses] == sorted((p.confidence for p in poses), reverse=True)
    # numpy vs torch input, uint16 mm depth with its scale: the same poses
    again = est.predict(torch.from_numpy(rgb), torch.from_numpy(depth), torch.from_numpy(K))
    assert all(np.array_equal(a.R, b.R) for a, b in zip(poses, again))
    mm = np.round(depth * 1000).astype(np.uint16)
    scaled = est.predict(rgb, mm, K, depth_scale=0.001)
    assert [p.obj_id for p in scaled] == [p.obj_id for p in poses]
    # the CPU default, channels-last memory format: the same poses within float rounding
    fast = Estimator.from_model(model, OBJ_IDS, device="cpu").predict(rgb, depth, K)
    assert [p.obj_id for p in fast] == [p.obj_id for p in poses]
    for p, q in zip(fast, poses):
        assert np.abs(p.R - q.R).max() < 1e-4 and np.abs(p.t - q.t).max() < 1e-5 and np.array_equal(p.mask, q.mask)


def test_batch_threads_and_stream():
    est, _ = _estimator()
    frames = [frame_with_depth(seed=s) for s in range(3)]
    single = [est.predict(*f) for f in frames]
    batch = est.predict_batch(frames)
    assert [[p.obj_id for p in r] for r in batch] == [[p.obj_id for p in r] for r in single]
    # the same frame alone in a batch is exactly predict's
    assert all(np.array_equal(a.t, b.t) for a, b in zip(est.predict_batch(frames[:1])[0], single[0]))

    results: dict[int, list] = {}

    def work(k: int) -> None:
        results[k] = est.predict(*frames[k % 3])

    threads = [threading.Thread(target=work, args=(k,)) for k in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for k, r in results.items():
        assert all(np.array_equal(a.R, b.R) and np.array_equal(a.t, b.t) for a, b in zip(r, single[k % 3]))

    rgb, depth, K = frames[0]
    seen = [(f.rgb.shape, len(p)) for f, p in est.stream(((rgb, depth) for _ in range(2)), K=K)]
    assert seen == [((96, 128, 3), len(single[0]))] * 2
    overlay = est.draw(next(est.stream([(rgb, depth, K)]))[0], single[0])
    assert overlay.shape == rgb.shape
    from mpf6d.inference.frames import InputFrame

    with pytest.raises(Mpf6dError, match="'cam0' has no K to draw with"):  # not numpy's TypeError
        est.draw(InputFrame(rgb=rgb, depth=depth, name="cam0"), single[0])


def test_bad_inputs_are_clear_errors():
    est, _ = _estimator()
    rgb, depth, K = frame_with_depth()
    with pytest.raises(Mpf6dError, match="depth is 64x96 but rgb is 128x96"):
        est.predict(rgb, depth[:, :64], K)
    with pytest.raises(Mpf6dError, match="non-finite"):
        est.predict(rgb, depth, np.full((3, 3), np.inf))
    with pytest.warns(InputWarning, match="no valid pixel"):
        assert est.predict(rgb, np.zeros_like(depth), K) == []
    with pytest.warns(InputWarning, match="grayscale"):
        est.predict(rgb[..., 0], depth, K)
    rgba = np.concatenate([rgb, np.zeros_like(rgb[..., :1])], axis=-1)
    assert [p.obj_id for p in est.predict(rgba, depth, K)] == [p.obj_id for p in est.predict(rgb, depth, K)]
    with pytest.raises(Mpf6dError, match="depth_scale"):
        est.predict(rgb, (depth * 1000).astype(np.uint16), K)


def test_foreign_checkpoints_name_what_differs(tmp_path):
    cfg = tiny_model_config()
    model = calibrated_model(cfg, 2)
    pts = np.random.default_rng(0).normal(size=(50, 3)) * 0.02
    objects = [ObjectInfo(o, f"o{o}", 0.1, False, pts.astype(np.float32)) for o in (3, 4)]
    config = {"name": "tiny", "objects": [3, 4], "model": model_config_dict(cfg), "train": {}}

    def save(name: str, **kw) -> str:
        args = dict(model_state=model.state_dict(), config=config, obj_ids=[3, 4], objects=objects, epoch=1, step=5)
        args.update(kw)
        return str(save_checkpoint(tmp_path / name, **args))

    est = Estimator.from_checkpoint(save("ok.pt"), device="cpu")
    assert est.obj_ids == [3, 4] and est.objects[3].name == "o3" and est.refine_iters == cfg.refine_iters_eval
    assert Estimator.from_checkpoint(save("ok.pt"), device="cpu", refine_iters=0).refine_iters == 0

    newer = {**config, "model": {**config["model"], "pyramid_levels_v2": 3}}
    with pytest.raises(ConfigError, match="pyramid_levels_v2"):
        Estimator.from_checkpoint(save("newer.pt", config=newer), device="cpu")
    wider = {**config, "model": {**config["model"], "rgb_width": 16}}
    with pytest.raises(ConfigError, match=r"config 'tiny'.*tensors of another shape.*rgb_extractor"):
        Estimator.from_checkpoint(save("wider.pt", config=wider), device="cpu")
    state = dict(model.state_dict())
    state.pop(next(k for k in state if k.startswith("refiner.")))
    with pytest.raises(ConfigError, match=r"1 missing, e\.g\. refiner\."):
        Estimator.from_checkpoint(save("partial.pt", model_state=state), device="cpu")
    with pytest.raises(ConfigError, match=r"model\.crop_size: 32 -> 64"):
        Estimator.from_checkpoint(save("ok.pt"), device="cpu",
                                  expect_config={**config, "model": {**config["model"], "crop_size": 64}})
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(Mpf6dError, match="not an mpf6d checkpoint: it is a text file"):
        Estimator.from_checkpoint(tmp_path / "junk.pt")
    with pytest.raises(Mpf6dError, match="unknown backend 'tensorrt'"):
        Estimator.from_checkpoint(save("ok.pt"), backend="tensorrt")


def test_windowed_mask_postprocessing_is_exact():
    from mpf6d.inference.stages import postprocess_in_windows
    from mpf6d.models.mask_postprocess import MaskPostprocess

    g = torch.Generator().manual_seed(0)
    post = MaskPostprocess(3, 5, 50)
    used_windows = 0
    for trial in range(30):
        h, w = 120, 160
        M = int(torch.randint(1, 4, (1,), generator=g))
        m = torch.zeros(M, h, w, dtype=torch.bool)
        for i in range(M):  # a few ragged blobs, some on the image border, with holes
            for _ in range(1 if trial % 2 else int(torch.randint(2, 4, (1,), generator=g))):
                cy, cx = int(torch.randint(0, h, (1,), generator=g)), int(torch.randint(0, w, (1,), generator=g))
                ry, rx = int(torch.randint(2, 15, (1,), generator=g)), int(torch.randint(2, 15, (1,), generator=g))
                m[i, max(0, cy - ry):cy + ry, max(0, cx - rx):cx + rx] = True
            m[i] &= torch.rand(h, w, generator=g) > 0.15
        for stride in (1, 4):
            a, b = post(m, stride), postprocess_in_windows(post, m, stride)
            assert torch.equal(a.masks, b.masks) and torch.equal(a.boxes, b.boxes)
            assert torch.equal(a.pixels, b.pixels) and torch.equal(a.found, b.found)
        used_windows += int(_windowed(m))
    assert used_windows >= 10  # the window path ran (not only the whole-grid fallback)


def _windowed(m: torch.Tensor) -> bool:
    from mpf6d.models.mask_postprocess import mask_boxes

    boxes, _ = mask_boxes(m)
    side = lambda k: int((boxes[:, k + 2] - boxes[:, k]).max()) + 2 * 4  # noqa: E731 - margin 1 + 2 + 1
    return min(m.shape[1], side(1)) * min(m.shape[2], side(0)) * 2 <= m.shape[1] * m.shape[2]
