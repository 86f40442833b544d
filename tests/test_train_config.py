"""Experiment configs, checkpoints and the resumable sampler (fast, no network needed)."""
from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from mpf6d.checkpoint import (
    ObjectInfo,
    load_checkpoint,
    save_checkpoint,
    strip_prefixes,
)
from mpf6d.config import available_configs, check_config, config_to_dict, load_config, save_config
from mpf6d.data.types import ObjectModel
from mpf6d.errors import ConfigError, Mpf6dError
from mpf6d.training.sampler import ShardedBatchSampler


def _write(path, text):
    path.write_text(text)
    return path


def test_base_inheritance_overrides_and_roundtrip(tmp_path):
    _write(tmp_path / "parent.yaml", "name: parent\nmodel:\n  num_points: 100\n  crop_size: 64\ntrain:\n  lr: 0.001\n"
           "  batch_size: 4\n")
    child = _write(tmp_path / "child.yaml", "base: parent.yaml\nobjects: [3, 1]\ntrain:\n  batch_size: 2\n")
    cfg = load_config(child, ["train.epochs=7", "model.num_points=50"])
    assert cfg.name == "child"  # the leaf's name (file stem), not the parent's
    assert cfg.objects == [3, 1]
    assert cfg.model.num_points == 50 and cfg.model.crop_size == 64
    assert cfg.train.lr == 1e-3 and cfg.train.batch_size == 2 and cfg.train.epochs == 7
    assert cfg.train.w == 0.015 and cfg.train.decay_margin == 0.016  # untouched defaults
    save_config(cfg, tmp_path / "resolved.yaml")
    again = load_config(tmp_path / "resolved.yaml")
    assert config_to_dict(again) == config_to_dict(cfg)


def test_unknown_keys_and_bad_values_are_errors(tmp_path):
    bad = _write(tmp_path / "bad.yaml", "train:\n  lrr: 0.1\n")
    with pytest.raises(ConfigError, match=r"train\.lrr.*bad\.yaml"):
        load_config(bad)
    ok = _write(tmp_path / "ok.yaml", "train:\n  lr: 0.1\n")
    with pytest.raises(ConfigError, match=r"model\.nump"):
        load_config(ok, ["model.nump=3"])
    with pytest.raises(ConfigError, match=r"train\.epochs.*integer"):
        load_config(ok, ["train.epochs=many"])
    with pytest.raises(ConfigError, match="not found"):
        load_config("no_such_config_name")
    cyc_a = _write(tmp_path / "a.yaml", "base: b.yaml\n")
    _write(tmp_path / "b.yaml", "base: a.yaml\n")
    with pytest.raises(ConfigError, match="cycle"):
        load_config(cyc_a)


def test_shipped_configs_load():
    names = available_configs()
    for name in names:
        cfg = load_config(name)
        assert cfg.train.lr > 0 and cfg.model.num_points > 0


def _object_info() -> ObjectInfo:
    pts = np.random.default_rng(0).normal(size=(2000, 3)) * 0.03
    return ObjectInfo.from_model(ObjectModel(5, "can", pts, 0.2, symmetric=False), num_points=300)


def test_checkpoint_roundtrip_is_weights_only_and_atomic(tmp_path, monkeypatch):
    state = {"module.a.weight": torch.randn(3, 2), "module.b": torch.arange(4)}
    train_state = {"optimizer": {"state": {}, "param_groups": [{"lr": 1e-4, "params": [0, 1]}]},
                   "rng": torch.get_rng_state(), "history": [{"val/acc": 0.5}], "python": (3, (1, 2), None)}
    path = save_checkpoint(tmp_path / "last.pt", model_state=state, config={"name": "x", "train": {"lr": 1e-4}},
                           obj_ids=[5], objects=[_object_info()], epoch=2, step=40, metrics={"val/acc": 0.5},
                           train_state=train_state)
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".")]  # no temp file left behind
    ck = load_checkpoint(path)
    assert set(ck.model_state) == {"a.weight", "b"}
    assert torch.equal(ck.model_state["a.weight"], state["module.a.weight"])
    assert ck.obj_ids == [5] and ck.num_classes == 1 and ck.epoch == 2 and ck.step == 40
    info = ck.objects[5]
    assert info.name == "can" and info.diameter == pytest.approx(0.2) and info.points.shape == (300, 3)
    assert ck.train_state["history"][0]["val/acc"] == 0.5
    # a crash while writing leaves the previous file intact
    before = path.read_bytes()

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", boom)
    with pytest.raises(OSError):
        save_checkpoint(path, model_state={}, config={}, obj_ids=[5], objects=[], epoch=3, step=50)
    assert path.read_bytes() == before
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".")]


def test_checkpoint_rejects_code_and_reports_config_differences(tmp_path):
    class Evil:
        def __reduce__(self):
            return (os.system, ("echo pwned",))

    evil = tmp_path / "evil.pt"
    torch.save({"format": "mpf6d-checkpoint", "x": Evil()}, evil)
    with pytest.raises(Mpf6dError, match="not an mpf6d checkpoint: it holds pickled Python objects"):
        load_checkpoint(evil)
    path = save_checkpoint(tmp_path / "c.pt", model_state={}, config={"train": {"lr": 1e-4, "epochs": 5}},
                           obj_ids=[1], objects=[], epoch=0, step=0)
    ck = load_checkpoint(path)
    with pytest.raises(ConfigError, match=r"train\.lr: 0\.0001 -> 0\.001"):
        check_config(ck, {"train": {"lr": 1e-3, "epochs": 5}})
    check_config(ck, {"train": {"lr": 1e-4, "epochs": 9}}, ignore=("train.epochs",))
    assert strip_prefixes({"module._orig_mod.x": 1}) == {"x": 1}


def test_a_checkpoint_names_the_config_it_was_trained_with(tmp_path):
    cfg = load_config("small", ["train.lr=2e-4", "model.num_points=96", "objects=[1,2]"])
    path = save_checkpoint(tmp_path / "model.pt", model_state={}, config=config_to_dict(cfg), obj_ids=[1, 2],
                           objects=[], epoch=0, step=0)
    again = load_config(path)  # a Path, or a string the way `--config` passes it
    assert config_to_dict(again) == config_to_dict(cfg) and again.name == "small"
    older = config_to_dict(cfg)
    del older["train"]["ema_decay"], older["model"]["seg_test_flip"]  # a checkpoint written before the keys
    save_checkpoint(tmp_path / "OLD.PT", model_state={}, config=older, obj_ids=[1, 2], objects=[], epoch=0, step=0)
    old = load_config(tmp_path / "OLD.PT")  # the suffix in any case
    assert old.train.ema_decay is None and old.model.seg_test_flip is False and old.train.lr == pytest.approx(2e-4)
    check_config(load_checkpoint(tmp_path / "OLD.PT"), config_to_dict(old))  # the newer keys at their defaults
    with pytest.raises(ConfigError, match=r"model\.seg_test_flip: False -> True"):
        check_config(load_checkpoint(tmp_path / "OLD.PT"), config_to_dict(load_config(tmp_path / "OLD.PT",
                                                                                       ["model.seg_test_flip=true"])))
    assert load_config(str(path), ["train.lr=1e-5"]).train.lr == pytest.approx(1e-5)  # overrides last, as for YAML
    child = tmp_path / "child.yaml"  # and `base:` may name one
    child.write_text("base: model.pt\ntrain:\n  epochs: 3\n")
    derived = load_config(child)
    assert derived.train.epochs == 3 and derived.train.lr == pytest.approx(2e-4) and derived.model.num_points == 96
    text = tmp_path / "notes.pt"
    text.write_text("not a checkpoint")
    with pytest.raises(Mpf6dError, match="not an mpf6d checkpoint: it is a text file") as e:
        load_config(text)
    assert "weights_only" not in str(e.value)
    with pytest.raises(ConfigError, match="or a checkpoint"):
        load_config(tmp_path / "missing.pt")


def test_sampler_shards_match_one_process_with_the_doubled_batch_and_resume():
    idx = list(range(10, 27))  # 17 frames

    def batches(*args, **kw):
        out = list(ShardedBatchSampler(*args, **kw))
        assert all(e == kw.get("epoch", 0) for b in out for e, _ in b)  # the epoch travels with each index
        return [[i for _, i in b] for b in out]

    one = batches(idx, 4, 0, 1, seed=3, epoch=1)
    r0 = batches(idx, 2, 0, 2, seed=3, epoch=1)
    r1 = batches(idx, 2, 1, 2, seed=3, epoch=1)
    assert len(one) == len(r0) == len(r1) == 5  # ceil(17 / 4), padded cyclically
    for b, a0, a1 in zip(one, r0, r1):
        assert b == a0 + a1
    assert sorted(set(sum(one, []))) == idx  # every frame seen
    assert batches(idx, 4, seed=3, epoch=1, start_batch=2) == one[2:]
    assert batches(idx, 4, seed=3, epoch=2) != one  # a new order each epoch


def test_unpadded_sampler_yields_every_index_once():
    idx = list(range(10, 27))  # 17 frames
    one = [[i for _, i in b] for b in ShardedBatchSampler(idx, 4, shuffle=False, pad=False)]
    assert one == [idx[0:4], idx[4:8], idx[8:12], idx[12:16], idx[16:17]]
    padded = [[i for _, i in b] for b in ShardedBatchSampler(idx, 4, shuffle=False)]
    assert padded[-1] == [26, 10, 11, 12]  # training's cyclic fill, unchanged
    ranks = [list(ShardedBatchSampler(idx, 2, r, 2, shuffle=False, pad=False)) for r in (0, 1)]
    assert sorted(i for r in ranks for b in r for _, i in b) == idx
    assert [len(r) for r in ranks] == [5, 4]  # 17 frames in steps of 2 × 2: rank 1 has nothing in the fifth
    assert [len(ShardedBatchSampler(idx, 2, r, 2, shuffle=False, pad=False)) for r in (0, 1)] == [5, 4]
