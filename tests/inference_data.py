"""Shared fixtures of the inference tests: a rendered dataset and a checkpoint trained on it, built once.

``mpf6d synth`` renders a few 160×120 frames of the embedded default objects; ``train`` runs two optimiser
steps of a tiny ``small`` network on them and writes ``best.pt``. Both are
built once per test process (the first test that asks) in a temporary folder.
"""
from __future__ import annotations

import atexit
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch

from mpf6d.configtools import to_dict
from mpf6d.models import ModelConfig, build_model

# The training tests' overrides that make `small` tiny (tests/train_fast.py), plus a two-step run.
from train_fast import FAST

# Two steps teach nothing: the network's detections on the test frames are those of its random start,
# which the inference tests need to be non-empty; `small`'s two segmentation updates a step would move
# that start (they found nothing here), so the fixture keeps one, saves the trained weights (no average)
# and keeps the default initialisation (zero-initialised residual branches start with other detections).
TRAIN_STEPS = ["train.max_steps=2", "train.val_max_frames=1", "train.device=cpu", "train.ckpt_every=1000",
               "train.augment=false", "train.seg_updates_per_step=1", "train.ema_decay=null",
               "model.zero_init_residual=false"]
SYNTH_ARGS = ["--models", "default", "--train-frames", "3", "--test-frames", "2", "--objects-per-frame", "1-2",
              "--distractors", "0-1", "--camera", "200,200,80,60,160,120", "--distance", "0.3-0.35",
              "--workers", "1", "--no-progress", "--seed", "3"]
_cache: dict[str, Path] = {}


def _root() -> Path:
    if "root" not in _cache:
        root = Path(tempfile.mkdtemp(prefix="mpf6d-inference-tests-"))
        atexit.register(shutil.rmtree, root, ignore_errors=True)
        _cache["root"] = root
    return _cache["root"]


def synth_dataset() -> Path:
    """A BOP dataset (splits train, test) rendered by ``mpf6d synth``."""
    if "data" not in _cache:
        from mpf6d.cli.main import main

        out = _root() / "synth"
        assert main(["synth", "--out", str(out), *SYNTH_ARGS]) == 0
        _cache["data"] = out
    return _cache["data"]


def trained_checkpoint() -> Path:
    """``best.pt`` of a two-step training run on :func:`synth_dataset`."""
    if "ckpt" not in _cache:
        from mpf6d.config import load_config
        from mpf6d.training.trainer import train

        cfg = load_config("small", FAST + TRAIN_STEPS)
        res = train(cfg, synth_dataset(), _root() / "run", split="train", val_split="test")
        assert res.best is not None and res.best.is_file()
        _cache["ckpt"] = res.best
    return _cache["ckpt"]


def tiny_model_config(architecture: str = "mpf6d", **kw) -> ModelConfig:
    """A network small enough to build and run in milliseconds (random weights)."""
    d = dict(architecture=architecture, seg_width=8, seg_aspp_channels=16, seg_aspp_rates=(2, 4, 6), rgb_width=8,
             mask_width=8, resnet_layers=(1, 1, 1, 1), crop_size=32, num_points=64, upsample_channels=(16, 8, 8),
             pyramid_fuse_channels=8, rgb_feature_dim=8, mask_feature_dim=8, psp_channels=32, pointnet_dims=(16, 32),
             fusion_channels=(16, 16, 16), global_dims=(32, 64), head_dims=(32, 16), refiner_point_dims=(16, 32),
             refiner_global_dims=(32, 64), refiner_head_dims=(32, 16), image_size=(96, 128), mask_min_pixels=20,
             refine_iters_eval=2)
    d.update(kw)
    return ModelConfig(**d)


def calibrated_model(cfg: ModelConfig, num_classes: int, seed: int = 0) -> torch.nn.Module:
    """A random-weight network whose BatchNorm statistics were measured on random frames and crops, so
    its activations have a trained network's scale (random init + identity statistics reach ~1e3)."""
    from mpf6d.inference.export import sample_inputs
    from mpf6d.inference.stages import FeatureStage, HeadsStage, SegmentationStage

    torch.manual_seed(seed)
    model = build_model(cfg, num_classes)
    for m in model.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.momentum = None  # cumulative average over the calibration batches
    model.train()
    with torch.no_grad():
        for s in range(3):
            ex = sample_inputs(cfg, num_classes, 2, 4, tuple(cfg.image_size), seed=s)
            SegmentationStage(model)(ex["segmentation"][0])
            feats = FeatureStage(model)(*ex["features"])
            HeadsStage(model)(*feats, ex["points"][0], ex["choose"][0], ex["inst_class"][0])
    return model.eval()


def model_config_dict(cfg: ModelConfig) -> dict:
    return to_dict(cfg)


def frame_with_depth(hw: tuple[int, int] = (96, 128), seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    H, W = hw
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    depth = (0.5 + 0.1 * rng.random((H, W))).astype(np.float32)
    K = np.array([[100.0, 0, W / 2], [0, 100.0, H / 2], [0, 0, 1]])
    return rgb, depth, K


@pytest.fixture(autouse=True)
def one_torch_thread():
    """One intra-op thread during each inference test: these networks are tiny, and OpenMP threads
    spinning for cores that the rest of the suite occupies make them 10–20× slower on 2 shared cores."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
