"""TrainingDataset samples, augmentation, collate_frames → FrameBatch, and make_loader sharding."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from mpf6d.data import FrameBatch, TrainingDataset, collate_frames, make_loader, open_dataset
from mpf6d.data.augment import ColorJitter, procedural_texture
from mpf6d.errors import ConfigError, DataError
from test_data_fixtures import SMALL_K, render, write_bop


@pytest.fixture(scope="module")
def bop(tmp_path_factory):
    root = tmp_path_factory.mktemp("bop")
    truth = write_bop(root, n_images=4)
    return open_dataset(root), truth


def test_sample_tensors_labels_and_targets(bop):
    ds, truth = bop
    sample = TrainingDataset(ds, [2, 1])[1]  # class 1 = obj 2, class 2 = obj 1
    _, index, _ = render(truth[1], SMALL_K, 160, 120)
    assert sample["rgb"].shape == (3, 120, 160) and sample["rgb"].dtype == torch.float32
    assert 0 <= sample["rgb"].min() and sample["rgb"].max() <= 1
    assert sample["depth"].shape == (120, 160) and sample["K"].dtype == torch.float32
    label = sample["label"].numpy()
    assert sample["label"].dtype == torch.int64
    np.testing.assert_array_equal(label == 2, index == 0)  # obj 1 was written first
    np.testing.assert_array_equal(label == 1, index == 1)
    assert sample["inst_class"].tolist() == [2, 1] and sample["inst_obj_id"].tolist() == [1, 2]
    np.testing.assert_array_equal(sample["inst_mask"].numpy(), np.stack([index == 0, index == 1]))
    np.testing.assert_allclose(sample["inst_R"][0].numpy(), truth[1][0].R, atol=1e-7)
    np.testing.assert_allclose(sample["inst_t"][1].numpy(), truth[1][1].t, atol=1e-7)
    assert (sample["scene_id"], sample["im_id"], sample["index"]) == (1, 1, 1)


def test_objects_outside_obj_ids_or_without_model_raise(bop):
    ds, _ = bop
    with pytest.raises(DataError, match=r"has obj_id 2, which is not among the trained objects \[1\]"):
        TrainingDataset(ds, [1])
    with pytest.raises(DataError, match="obj_id 5 has no model"):
        TrainingDataset(ds, [1, 2, 5])


def test_background_pasting_changes_only_empty_background(bop):
    ds, _ = bop
    plain = TrainingDataset(ds, [1, 2])[0]
    aug = TrainingDataset(ds, [1, 2], augment=True, synthetic=True, jitter=None, occluder_prob=0.0)[0]
    objects = plain["label"].numpy() > 0
    same = (aug["rgb"] == plain["rgb"]).all(0).numpy()
    assert same[objects].all()  # object pixels untouched
    assert (~same[~objects]).mean() > 0.9  # the empty (depth 0) background is replaced
    torch.testing.assert_close(aug["depth"], plain["depth"])
    real = TrainingDataset(ds, [1, 2], augment=True, synthetic=False, jitter=None)[0]
    torch.testing.assert_close(real["rgb"], plain["rgb"])  # real frames: no pasting



def test_background_replacement_puts_the_objects_in_front_of_a_photograph(bop, tmp_path):
    ds, _ = bop
    photo = tmp_path / "wall.png"
    cv2.imwrite(str(photo), np.full((300, 400, 3), (30, 200, 10), np.uint8))  # BGR: RGB (10, 200, 30)
    plain = TrainingDataset(ds, [1, 2])[0]
    aug = TrainingDataset(ds, [1, 2], augment=True, synthetic=True, jitter=None, occluder_prob=0.0,
                          background_images=[photo], background_replace=1.0)[0]
    objects = plain["label"].numpy() > 0
    assert (aug["rgb"] == plain["rgb"]).all(0).numpy()[objects].all()  # object pixels untouched
    wall = torch.tensor([10, 200, 30]) / 255.0
    assert torch.isclose(aug["rgb"].permute(1, 2, 0)[~torch.from_numpy(objects)], wall, atol=1e-6).all()
    assert (aug["depth"][~torch.from_numpy(objects)] == 0).all()  # no depth behind the objects
    torch.testing.assert_close(aug["depth"][torch.from_numpy(objects)], plain["depth"][torch.from_numpy(objects)])
    assert (aug["label"] == plain["label"]).all()
    real = TrainingDataset(ds, [1, 2], augment=True, synthetic=False, jitter=None, background_images=[photo],
                           background_replace=1.0)[0]
    torch.testing.assert_close(real["rgb"], plain["rgb"])  # real frames keep their scene
    with pytest.raises(ConfigError):
        TrainingDataset(ds, [1, 2], background_replace=1.5)

def test_occluder_pasting_updates_masks_labels_and_depth(bop):
    ds, _ = bop
    plain = TrainingDataset(ds, [1, 2])[2]
    before, d0 = plain["inst_mask"].numpy(), plain["depth"].numpy()
    shrunk = 0
    for seed in range(4):
        aug = TrainingDataset(ds, [1, 2], augment=True, synthetic=True, jitter=None, occluder_prob=1.0, seed=seed)[2]
        after, d1 = aug["inst_mask"].numpy(), aug["depth"].numpy()
        assert (after <= before).all()
        shrunk += int(after.sum() < before.sum())
        covered = (before & ~after).any(0)
        np.testing.assert_array_equal(aug["label"].numpy() > 0, after.any(0))
        assert (d1[covered] < d0[covered]).all()  # the occluder is in front
    assert shrunk >= 3


def test_a_pasted_occluder_stays_behind_nearer_surfaces(bop, monkeypatch):
    """The occluder sits 5–20 cm in front of its target: an object nearer than that keeps its pixels (mask,
    colour, depth); the target's are covered."""
    import mpf6d.data.training_dataset as td
    from mpf6d.data.types import Frame, Instance

    ds, _ = bop
    tds = TrainingDataset(ds, [1, 2], augment=True, synthetic=True, jitter=None, occluder_prob=1.0)
    near, far = np.zeros((20, 20), bool), np.zeros((20, 20), bool)
    near[:, :10], far[:, 10:] = True, True
    depth = np.where(near, 0.5, 1.0).astype(np.float32)
    depth[0, 15], depth[1, 15] = np.nan, 0.0  # missing depth on the target: the occluder shows there
    frame = Frame(np.full((20, 20, 3), 9, np.uint8), depth, np.eye(3),
                  [Instance(1, np.eye(3), np.array([0.0, 0.0, 0.5]), near.copy()),
                   Instance(2, np.eye(3), np.array([0.0, 0.0, 1.0]), far.copy())])
    monkeypatch.setattr(td, "random_occluder", lambda rng, bbox, shape: (np.ones(shape, bool), (0, 0)))

    class Rng:  # the far object as the target, the occluder 10 cm in front of it (z = 0.9 m)
        def integers(self, n):
            return 1

        def uniform(self, lo, hi=None, size=None):
            return 0.1 if size is None else np.random.default_rng(0).uniform(lo, hi, size)

        def __getattr__(self, name):
            return getattr(np.random.default_rng(0), name)

    tds._paste_occluder(frame, Rng())
    np.testing.assert_array_equal(frame.instances[0].mask, near)  # nearer than the occluder: untouched
    assert not frame.instances[1].mask.any()
    np.testing.assert_allclose(frame.depth[near], 0.5)
    np.testing.assert_allclose(frame.depth[far], 0.9)
    assert (frame.rgb[near] == 9).all()


def test_augmentation_is_reproducible_per_seed(bop):
    ds, _ = bop
    a = TrainingDataset(ds, [1, 2], augment=True, synthetic=True, seed=7)[0]["rgb"]
    b = TrainingDataset(ds, [1, 2], augment=True, synthetic=True, seed=7)[0]["rgb"]
    c = TrainingDataset(ds, [1, 2], augment=True, synthetic=True, seed=8)[0]["rgb"]
    torch.testing.assert_close(a, b)
    assert not torch.equal(a, c)
    tds = TrainingDataset(ds, [1, 2], augment=True, synthetic=True, seed=7)
    tds.set_epoch(1)
    e1 = tds[0]["rgb"]
    assert not torch.equal(e1, a)
    tds.set_epoch(1)
    torch.testing.assert_close(tds[0]["rgb"], e1)  # an epoch's stream restarts identically (resume)


def test_color_jitter():
    rng = np.random.default_rng(0)
    img = rng.integers(30, 220, (40, 50, 3), dtype=np.uint8)
    np.testing.assert_array_equal(ColorJitter(0, 0, 0, 0)(img, rng), img)
    for _ in range(5):
        out = ColorJitter(brightness=0.2, contrast=0, saturation=0, hue=0)(img, rng).astype(float)
        ratio = out.mean() / img.mean()
        assert 0.79 < ratio < 1.21 and np.corrcoef(out.ravel(), img.ravel())[0, 1] > 0.99
    gray = np.full((8, 8, 3), 128, np.uint8)  # no hue or saturation to change
    np.testing.assert_array_equal(ColorJitter(0, 0, 0.2, 0.05)(gray, rng), gray)
    tex = procedural_texture(rng, 120, 160)
    assert tex.shape == (120, 160, 3) and tex.dtype == np.uint8


def test_collate_frames_batch(bop):
    ds, _ = bop
    tds = TrainingDataset(ds, [1, 2])
    batch = collate_frames([tds[0], tds[3]])
    assert isinstance(batch, FrameBatch) and batch.batch_size == 2 and batch.num_instances == 4
    assert batch.rgb.shape == (2, 3, 120, 160) and batch.depth.shape == (2, 120, 160)
    assert batch.K.shape == (2, 3, 3) and batch.label.shape == (2, 120, 160) and batch.label.dtype == torch.int64
    assert batch.inst_frame.tolist() == [0, 0, 1, 1] and batch.inst_class.tolist() == [1, 2, 1, 2]
    assert batch.inst_mask.shape == (4, 120, 160) and batch.inst_mask.dtype == torch.bool
    assert batch.inst_R.shape == (4, 3, 3) and batch.inst_t.shape == (4, 3) and batch.im_id.tolist() == [0, 3]
    moved = batch.to("cpu")
    assert torch.equal(moved.inst_t, batch.inst_t)
    if torch.cuda.is_available():
        assert batch.pin_memory().rgb.is_pinned()
    small = dict(tds[1])
    small["depth"] = small["depth"][:100]
    with pytest.raises(DataError, match="same size"):
        collate_frames([tds[0], small])


def test_make_loader_shards_and_reshuffles(bop):
    ds, _ = bop
    tds = TrainingDataset(ds, [1, 2])
    shards = [make_loader(tds, 1, True, 0, seed=5, rank=r, world_size=2) for r in range(2)]
    epoch1 = [[int(b.index) for b in loader] for loader in shards]
    assert sorted(epoch1[0] + epoch1[1]) == [0, 1, 2, 3] and not set(epoch1[0]) & set(epoch1[1])
    loader = make_loader(tds, 4, True, 0, seed=5)
    orders = [tuple(b.index.tolist()) for _ in range(4) for b in loader]
    assert len(set(orders)) > 1  # the epoch advances by itself


def test_make_loader_with_workers_matches_in_process(bop):
    ds, _ = bop
    tds = TrainingDataset(ds, [1, 2])
    ref = next(iter(make_loader(tds, 2, False, 0, seed=0)))
    got = next(iter(make_loader(tds, 2, False, 2, seed=0, pin_memory=False)))
    torch.testing.assert_close(got.rgb, ref.rgb)
    assert torch.equal(got.inst_mask, ref.inst_mask) and got.index.tolist() == [0, 1]


def test_make_loader_draws_each_epochs_augmentation_in_persistent_workers(bop):
    """With augmentation and persistent workers, epoch e's frames are those of (seed, e, index) — as loaded
    in the calling process — and differ from epoch e + 1's (the workers used to keep their first epoch)."""
    ds, _ = bop
    tds = TrainingDataset(ds, [1, 2], augment=True, seed=3)
    in_process = make_loader(tds, 4, False, 0, seed=0)
    workers = make_loader(tds, 4, False, 2, seed=0, pin_memory=False)
    ref = [next(iter(in_process)).rgb for _ in range(2)]
    got = [next(iter(workers)).rgb for _ in range(2)]
    for a, b in zip(ref, got):
        torch.testing.assert_close(b, a)
    assert not torch.equal(got[0], got[1])  # another epoch, another augmentation


def test_sensor_noise_has_the_documented_strength_and_keeps_missing_depth_missing():
    from mpf6d.data.augment import SensorNoise

    rng = np.random.default_rng(0)
    depth = np.full((200, 200), 1.0, np.float32)
    depth[:50] = 0.0  # missing
    rgb = np.full((200, 200, 3), 128, np.uint8)
    noise = SensorNoise(rgb_std_max=10.0, depth_z2_max=0.004, depth_dropout_max=0.2)
    stds, drops = [], []
    for _ in range(200):
        d = noise.depth(depth, rng)
        assert (d[:50] == 0).all() and (d >= 0).all()
        valid = d[50:] > 0
        drops.append(1 - valid.mean())
        stds.append(float(d[50:][valid].std()))
        assert noise.rgb(rgb, rng).dtype == np.uint8
    # std uniform in [0, 0.004 · 1²] m, dropout uniform in [0, 0.2]: means 2 mm and 0.1
    assert np.mean(stds) == pytest.approx(0.002, rel=0.1) and max(stds) < 0.0042
    assert np.mean(drops) == pytest.approx(0.1, abs=0.015) and max(drops) < 0.21
    rgb_stds = [float(noise.rgb(rgb, rng).astype(np.float32).std()) for _ in range(200)]
    assert np.mean(rgb_stds) == pytest.approx(5.0, rel=0.1)
    off = SensorNoise()
    assert not off.enabled
    state = rng.bit_generator.state
    assert off.rgb(rgb, rng) is not rgb and (off.depth(depth, rng) == depth).all()
    assert rng.bit_generator.state == state  # off draws nothing: old runs keep their augmentation stream
    with pytest.raises(ValueError):
        SensorNoise(blur_prob=2.0)


def test_sensor_noise_in_the_training_frames(bop):
    from mpf6d.data.augment import SensorNoise

    ds, _ = bop
    plain = TrainingDataset(ds, [1, 2], augment=True, synthetic=False, jitter=None)[0]
    noisy = TrainingDataset(ds, [1, 2], augment=True, synthetic=False, jitter=None,
                            sensor_noise=SensorNoise(rgb_std_max=8.0, depth_z2_max=0.003))[0]
    valid = plain["depth"] > 0
    assert (noisy["depth"][~valid] == 0).all()
    assert 0 < float((noisy["depth"] - plain["depth"])[valid].abs().mean()) < 0.01  # m
    assert float((noisy["rgb"] - plain["rgb"]).abs().mean()) > 0



def test_photometric_augmentation_is_reproducible_strong_and_off_draws_nothing():
    from mpf6d.data.augment import PhotometricAugment

    rgb = np.random.default_rng(0).integers(40, 215, (120, 160, 3), dtype=np.uint8)
    aug = PhotometricAugment(1.0)
    outs = [aug(rgb, np.random.default_rng(s)) for s in range(100)]
    assert all(o.shape == rgb.shape and o.dtype == np.uint8 for o in outs)
    assert (aug(rgb, np.random.default_rng(3)) == outs[3]).all()  # the frame's stream decides
    changed = [float(np.abs(o.astype(np.int16) - rgb).mean()) for o in outs]
    # strong: nearly every chosen frame moves by more than 5 levels a pixel (each op its own seed: with the
    # one seed albumentations' Compose.set_random_seed hands to all, the ops fired together or not at
    # all, and 40 of these 100 frames stayed as they were)
    assert sum(c > 5 for c in changed) >= 90
    rng = np.random.default_rng(1)
    state = rng.bit_generator.state
    assert PhotometricAugment(0.0)(rgb, rng) is rgb and rng.bit_generator.state == state
    half = PhotometricAugment(0.5)
    kept = sum(half(rgb, np.random.default_rng(s)) is rgb for s in range(200))
    assert 70 < kept < 130  # the frame's probability
    with pytest.raises(ValueError):
        PhotometricAugment(1.5)


def test_object_colour_changes_only_the_instances_pixels_and_keeps_their_hue():
    import cv2

    from mpf6d.data.augment import ObjectColour

    rgb = np.zeros((100, 100, 3), np.uint8)
    rgb[:] = (40, 160, 60)  # green
    mask = np.zeros((100, 100), bool)
    mask[20:60, 30:70] = True
    out = ObjectColour(1.0)(rgb, [mask], np.random.default_rng(5))
    assert (out[~mask] == rgb[~mask]).all() and (out[mask] != rgb[mask]).any()
    hue = lambda img: float(cv2.cvtColor(img[None, None], cv2.COLOR_RGB2HSV)[0, 0, 0])  # 0-180
    for s in range(20):
        px = ObjectColour(1.0)(rgb, [mask], np.random.default_rng(s))[40, 50]
        if px.max() - px.min() > 10:  # not washed out to grey
            assert abs(hue(px) - hue(rgb[0, 0])) < 12
    rng = np.random.default_rng(2)
    state = rng.bit_generator.state
    assert ObjectColour(0.0)(rgb, [mask], rng) is rgb and rng.bit_generator.state == state


def test_strong_augmentation_in_the_training_frames_keeps_labels_and_depth(bop):
    from mpf6d.data.augment import ObjectColour, PhotometricAugment

    ds, _ = bop
    plain = TrainingDataset(ds, [1, 2], augment=True, synthetic=False, jitter=None)[0]
    strong = TrainingDataset(ds, [1, 2], augment=True, synthetic=False, jitter=None,
                             photometric=PhotometricAugment(1.0), object_colour=ObjectColour(1.0))[0]
    assert float((strong["rgb"] - plain["rgb"]).abs().mean()) > 0.01
    assert (strong["label"] == plain["label"]).all() and (strong["depth"] == plain["depth"]).all()


_PRELOAD_SCRIPT = r'''
import pathlib, sys
from torch.utils.data import DataLoader
import probe_dataset
from mpf6d.data.loader import worker_context


def edit():  # "edit the tree" while the run goes on
    src = pathlib.Path(sys.argv[1], "probe_dataset.py")
    src.write_text(src.read_text().replace("VERSION = 1", "VERSION = 2"))


if __name__ == "__main__":
    ctx = worker_context("forkserver", ["probe_dataset"] if sys.argv[2] != "none" else [])
    if sys.argv[2] == "edit-before-first-batch":
        edit()
    first = next(iter(DataLoader(probe_dataset.Probe(), num_workers=1, multiprocessing_context=ctx)))
    edit()
    later = next(iter(DataLoader(probe_dataset.Probe(), num_workers=1, multiprocessing_context=ctx)))
    print(int(first), int(later))
'''


@pytest.mark.parametrize("preload, expected", [("preload", "1 1"), ("edit-before-first-batch", "1 1"),
                                              ("none", "1 2")])
def test_forkserver_workers_started_later_do_not_import_an_edited_tree(tmp_path, preload, expected):
    """A loader whose workers start after an edit of the source (the trainer's validation loader) must
    run the code the program started with: the fork server preloads the modules the workers unpickle.
    The server starts with the context, so an edit before the first batch is not seen either. The
    control (no preload) shows the hazard: its late worker imports the edited module from disk."""
    import os
    import subprocess
    import sys
    (tmp_path / "probe_dataset.py").write_text(
        "import torch\nVERSION = 1\n\n\nclass Probe(torch.utils.data.Dataset):\n"
        "    def __len__(self):\n        return 1\n\n    def __getitem__(self, i):\n        return VERSION\n")
    script = tmp_path / "run.py"
    script.write_text(_PRELOAD_SCRIPT)
    out = subprocess.run([sys.executable, "-B", str(script), str(tmp_path), preload], capture_output=True, text=True,
                         timeout=300, env={**os.environ, "PYTHONDONTWRITEBYTECODE": "1",  # the server's path
                                           "PYTHONPATH": os.pathsep.join([str(tmp_path), *sys.path])})
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split("\n")[-2] == expected


def test_trainer_preloads_the_modules_its_workers_unpickle():
    from mpf6d.training.loaders import worker_modules
    mods = worker_modules(TrainingDataset.__new__(TrainingDataset), None)  # the trainer's two sets
    assert {"mpf6d.data.loader", "mpf6d.data.training_dataset", "mpf6d.data.batch",
            "mpf6d.training.loaders", "mpf6d.data.augment"} <= set(mods)


def test_a_negative_dataset_seed_is_refused_up_front(bop):
    """(numpy's per-frame augmentation streams would raise inside a DataLoader worker)"""
    from mpf6d.errors import ConfigError

    ds, _ = bop
    with pytest.raises(ConfigError, match="seed must be ≥ 0, got -1"):
        TrainingDataset(ds, [1, 2], augment=True, seed=-1)
