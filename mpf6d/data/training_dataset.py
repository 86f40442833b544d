"""The torch ``Dataset`` of training frames on top of any :class:`PoseDataset`.

Each item is a dict of tensors for one frame (see :meth:`TrainingDataset.__getitem__`);
:func:`mpf6d.data.collate_frames` stacks them into a :class:`mpf6d.data.FrameBatch`.

Augmentation (``augment=True``):

* every frame: when ``object_colour`` is given, each instance's own colours with its probability
  (:class:`mpf6d.data.augment.ObjectColour`: saturation, gamma, brightness, white balance), colour jitter
  (DenseFusion's 0.2, 0.2, 0.2, 0.05), when ``photometric`` is given the strong photometric augmentation
  of the BOP methods with its probability (:class:`mpf6d.data.augment.PhotometricAugment`), then, when
  ``sensor_noise`` is given, another camera's noise (:class:`mpf6d.data.augment.SensorNoise`: RGB noise
  and blur, depth noise and dropout, each frame its own strength);
* synthetic frames only (:meth:`PoseDataset.is_synthetic`, or ``synthetic=`` forced):
  *background pasting* — pixels outside every instance mask whose depth is 0 (the renderer's empty
  background) get a random procedural texture (or a random crop of one of ``background_images``);
  their depth stays 0, as a real sensor's missing background. Rendered frames with a full background
  (BOP PBR) have few such pixels and are left as they are. *Occluder pasting* — with probability
  ``occluder_prob`` a random textured polygon is pasted over part of one instance, at a depth 5–20 cm in
  front of it; the visible masks and labels lose the covered pixels. *Background replacement* — with
  probability ``background_replace`` every pixel outside the instances' visible masks (table, clutter,
  backdrop) becomes one random crop of a ``background_images`` photograph (or a procedural texture),
  its depth missing: the objects seen in front of a real scene the renderer never drew.

Frame ``index`` of epoch ``e`` (:meth:`TrainingDataset.set_epoch`; :func:`mpf6d.data.make_loader` and the
trainer pass the epoch to the workers with each index) is augmented from ``(seed, e, index)`` alone,
whatever the worker layout (exact resumes); ``seed`` must be ≥ 0.
"""
from __future__ import annotations

import copy
import os
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset, get_worker_info

from mpf6d.data.augment import (ColorJitter, ObjectColour, PhotometricAugment, SensorNoise, procedural_texture,
                                 random_occluder)
from mpf6d.data.dataset import PoseDataset, mask_bbox
from mpf6d.data.io import read_rgb
from mpf6d.data.types import Frame
from mpf6d.errors import ConfigError, DataError

OCCLUDER_DEPTH_OFFSET_M = (0.05, 0.20)  # how far in front of the occluded object a pasted occluder sits


class TrainingDataset(Dataset):
    """Training frames of ``pose_dataset`` for the objects ``obj_ids``.

    Args:
        pose_dataset: any reader (from :func:`mpf6d.data.open_dataset`).
        obj_ids: the objects trained on; ``obj_ids[k]`` gets class index k + 1 (0 = background).
        augment: apply the augmentations described in the module docstring.
        seed: seed of the augmentation stream when loading in the main process (workers: see module doc).
        jitter: the colour jitter (None = none).
        sensor_noise: noise of another camera added after the jitter (None or all zeros = none).
        photometric: the strong photometric augmentation after the jitter (None or prob 0 = none).
        object_colour: per-instance colour randomisation before the jitter (None or prob 0 = none).
        synthetic: force synthetic-frame augmentation on (True) or off (False) for every frame;
            None = ask ``pose_dataset.is_synthetic(i)``.
        occluder_prob: probability of pasting an occluder on a synthetic frame.
        background_images: image files to paste as backgrounds instead of procedural textures.
        background_replace: probability of the background replacement of a synthetic frame.
        min_visible_pixels: instances with fewer visible mask pixels are left out of the instance list
            (they still label their pixels in ``label``).
        validate: check every frame's obj_ids against ``obj_ids`` up front (reads annotations only).
        cache_frames: keep every decoded frame in this process's memory: later epochs skip the PNG
            decoding, about half of a frame's loading time. Costs ~3 MB per 640×480 frame with 3 objects.
            With W > 1 DataLoader workers each has its own cache and, batches going to the workers in turn
            in a fresh order every epoch, a worker finds only about 1/W of its frames cached in the second
            epoch, while every cache grows towards the whole dataset (W times its memory): worth it with
            one worker (``small``'s setting), hardly with several.

    Raises:
        DataError: a frame has an instance whose obj_id is not in ``obj_ids``, an obj_id has no model,
            or the dataset has no visible masks.
    """

    def __init__(
        self,
        pose_dataset: PoseDataset,
        obj_ids: list[int],
        augment: bool = False,
        seed: int = 0,
        *,
        jitter: ColorJitter | None = ColorJitter(),
        sensor_noise: SensorNoise | None = None,
        photometric: PhotometricAugment | None = None,
        object_colour: ObjectColour | None = None,
        synthetic: bool | None = None,
        occluder_prob: float = 0.5,
        background_images: Sequence[str | Path] | None = None,
        background_replace: float = 0.0,
        min_visible_pixels: int = 1,
        validate: bool = True,
        cache_frames: bool = False,
    ) -> None:
        self.dataset = pose_dataset
        self.obj_ids = [int(o) for o in obj_ids]
        if len(set(self.obj_ids)) != len(self.obj_ids):
            raise DataError(f"obj_ids has duplicates: {self.obj_ids}")
        self.class_of = {o: k + 1 for k, o in enumerate(self.obj_ids)}
        self.augment = augment
        if int(seed) < 0:  # numpy's per-frame streams take non-negative seeds (it would raise in a worker)
            raise ConfigError(f"TrainingDataset seed must be ≥ 0, got {seed}")
        self.seed = seed
        self.jitter = jitter
        self.sensor_noise = sensor_noise if sensor_noise is not None and sensor_noise.enabled else None
        # off draws nothing from the stream, so that runs without them augment as before
        self.photometric = photometric if photometric is not None and photometric.enabled else None
        self.object_colour = object_colour if object_colour is not None and object_colour.prob > 0 else None
        self.synthetic = synthetic
        self.occluder_prob = occluder_prob
        self.background_images = [Path(p) for p in background_images or []]
        if not 0.0 <= background_replace <= 1.0:
            raise ConfigError(f"background_replace must be a probability in [0, 1], got {background_replace}")
        self.background_replace = float(background_replace)
        self.min_visible_pixels = min_visible_pixels
        missing = [o for o in self.obj_ids if o not in pose_dataset.models]
        if missing:
            raise DataError(f"obj_id {missing[0]} has no model in the dataset", pose_dataset.path)
        if validate:
            self._validate()
        self._rng: np.random.Generator | None = None
        self._rng_pid = -1
        self.epoch: int | None = None
        self.cache_frames = cache_frames
        self._cache: dict[int, Frame] = {}
        self._backgrounds: dict[int, np.ndarray] = {}

    @property
    def num_classes(self) -> int:
        """Number of object classes (background excluded)."""
        return len(self.obj_ids)

    def _validate(self) -> None:
        for i in range(len(self.dataset)):
            for inst in self.dataset.annotations(i).instances:
                if inst.obj_id not in self.class_of:
                    scene_id, im_id = self.dataset.frame_id(i)
                    raise DataError(
                        f"frame (scene {scene_id}, image {im_id}) has obj_id {inst.obj_id}, which is not among "
                        f"the trained objects {self.obj_ids} (restrict the dataset with objects=)",
                        self.dataset.path,
                    )

    def __len__(self) -> int:
        return len(self.dataset)

    def _generator(self) -> np.random.Generator:
        # A generator created before the DataLoader forked would be shared by every worker: re-seed
        # once per process.
        if self._rng is None or self._rng_pid != os.getpid():
            info = get_worker_info()
            seed = info.seed if info is not None else self.seed
            self._rng = np.random.default_rng(seed)
            self._rng_pid = os.getpid()
        return self._rng

    def set_epoch(self, epoch: int) -> None:
        """From now on, draw frame ``index``'s augmentation from (seed, epoch, index) only, whatever the
        worker layout: training resumed mid-epoch then sees exactly the augmentations it would have."""
        self.epoch = int(epoch)

    def __getitem__(self, index: int) -> dict:
        """One frame as tensors.

        Returns a dict with ``rgb`` (3, H, W) float32 [0, 1], ``depth`` (H, W) float32 m, ``K`` (3, 3)
        float32, ``label`` (H, W) int64, ``inst_class`` (I,) int64, ``inst_obj_id`` (I,) int64,
        ``inst_mask`` (I, H, W) bool, ``inst_R`` (I, 3, 3) float32, ``inst_t`` (I, 3) float32 m,
        and ints ``scene_id``, ``im_id``, ``index``.
        """
        frame = self._frame(index)
        for inst in frame.instances:
            if inst.obj_id not in self.class_of:
                raise DataError(f"frame (scene {frame.scene_id}, image {frame.im_id}) has obj_id {inst.obj_id}, "
                                f"which is not among the trained objects {self.obj_ids}", self.dataset.path)
            if inst.mask is None:
                raise DataError("training needs visible instance masks, and this dataset has none",
                                self.dataset.path)
        if self.augment:
            rng = self._generator() if self.epoch is None else np.random.default_rng((self.seed, self.epoch, index))
            synthetic = self.synthetic if self.synthetic is not None else self.dataset.is_synthetic(index)
            if synthetic:
                # the replacement covers what the pasting would (0 draws nothing: runs without it augment as
                # before); occluders come after it, so that they stay in front of the new background
                replace = self.background_replace > 0 and rng.random() < self.background_replace
                self._paste_background(frame, rng, replace)
                if self.occluder_prob > 0 and frame.instances and rng.random() < self.occluder_prob:
                    self._paste_occluder(frame, rng)
            if self.object_colour is not None:
                frame.rgb = self.object_colour(frame.rgb, [inst.mask for inst in frame.instances], rng)
            if self.jitter is not None:
                frame.rgb = self.jitter(frame.rgb, rng)
            if self.photometric is not None:
                frame.rgb = self.photometric(frame.rgb, rng)
            if self.sensor_noise is not None:
                frame.rgb = self.sensor_noise.rgb(frame.rgb, rng)
                frame.depth = self.sensor_noise.depth(frame.depth, rng)
        return self._to_tensors(frame, index)

    def _frame(self, index: int) -> Frame:
        if not self.cache_frames:
            return self.dataset[index]
        if index not in self._cache:
            self._cache[index] = self.dataset[index]
        # augmentation writes into the frame's arrays (occluders cut the masks): hand out a copy
        return copy.deepcopy(self._cache[index])

    # -- augmentation ---------------------------------------------------------------------------------
    def _texture(self, rng: np.random.Generator, h: int, w: int) -> np.ndarray:
        if not self.background_images:
            return procedural_texture(rng, h, w)
        image = self._background_image(int(rng.integers(len(self.background_images))))
        ih, iw = image.shape[:2]
        scale = max(h / ih, w / iw) * rng.uniform(1.0, 1.5)
        image = cv2.resize(image, (max(w, int(np.ceil(iw * scale))), max(h, int(np.ceil(ih * scale)))))
        y = int(rng.integers(image.shape[0] - h + 1))
        x = int(rng.integers(image.shape[1] - w + 1))
        return image[y : y + h, x : x + w]

    def _background_image(self, k: int) -> np.ndarray:
        """``background_images[k]`` decoded, ``(H, W, 3)`` uint8 RGB, kept for the next frames (a few dozen)."""
        if k not in self._backgrounds:
            path = self.background_images[k]
            if path.suffix.lower() == ".png":
                # Pillow, not OpenCV: libpng warns on stderr about the ICC profiles of some photographs
                # (scikit-image's page.png), once per frame that draws it
                from PIL import Image

                try:
                    with Image.open(path) as im:
                        image = np.asarray(im.convert("RGB"))
                except (OSError, ValueError) as e:
                    raise DataError(f"cannot read background image ({e})", path) from None
            else:
                image = read_rgb(path)
            if len(self._backgrounds) >= 32:  # bound the memory of the cache
                self._backgrounds.pop(next(iter(self._backgrounds)))
            self._backgrounds[k] = np.ascontiguousarray(image)
        return self._backgrounds[k]

    def _paste_background(self, frame: Frame, rng: np.random.Generator, replace: bool = False) -> None:
        """A texture on the pixels outside every instance mask: those of missing depth (the renderer's empty
        background, which stays missing), or with ``replace`` all of them (flipped in half the frames; their
        depth becomes missing)."""
        region = np.ones(frame.depth.shape, bool) if replace else frame.depth == 0
        for inst in frame.instances:
            region &= ~inst.mask
        if not replace and not region.any():
            return
        texture = self._texture(rng, *region.shape)
        if replace and rng.random() < 0.5:
            texture = texture[:, ::-1]
        rgb = frame.rgb.copy()
        np.copyto(rgb, texture, where=region[..., None])
        frame.rgb = rgb
        if replace:
            depth = frame.depth.copy()
            depth[region] = 0.0
            frame.depth = depth

    def _paste_occluder(self, frame: Frame, rng: np.random.Generator) -> None:
        visible = [inst for inst in frame.instances if inst.mask.any()]
        if not visible:
            return
        target = visible[int(rng.integers(len(visible)))]
        region, (x0, y0) = random_occluder(rng, mask_bbox(target.mask), target.mask.shape)
        if not region.any():
            return
        h, w = region.shape
        z = float(target.t[2]) - rng.uniform(*OCCLUDER_DEPTH_OFFSET_M)
        # a depth test: surfaces nearer than the occluder (another object in front) stay in front of it
        # (no early return when nothing is left: the texture below draws from rng, and the stream stays as it was)
        behind = frame.depth[y0 : y0 + h, x0 : x0 + w]
        region = region & ~((behind > 0) & (behind <= z))  # missing (0, NaN) depth: the occluder shows
        rgb, depth = frame.rgb.copy(), frame.depth.copy()
        np.copyto(rgb[y0 : y0 + h, x0 : x0 + w], self._texture(rng, h, w), where=region[..., None])
        depth[y0 : y0 + h, x0 : x0 + w][region] = max(z, 0.0)  # at or behind the camera: missing depth
        frame.rgb, frame.depth = rgb, depth
        for inst in frame.instances:
            inst.mask[y0 : y0 + h, x0 : x0 + w] &= ~region

    # -- tensors --------------------------------------------------------------------------------------
    def _to_tensors(self, frame: Frame, index: int) -> dict:
        h, w = frame.depth.shape
        label = np.zeros((h, w), np.int64)
        # Paint far to near so that the nearest object wins where visible masks overlap.
        for inst in sorted(frame.instances, key=lambda i: -float(i.t[2])):
            label[inst.mask] = self.class_of[inst.obj_id]
        keep = [inst for inst in frame.instances if int(inst.mask.sum()) >= self.min_visible_pixels]
        n = len(keep)
        masks = np.stack([inst.mask for inst in keep]) if n else np.zeros((0, h, w), bool)
        rgb = torch.from_numpy(np.ascontiguousarray(frame.rgb.transpose(2, 0, 1))).float().div_(255.0)
        return {
            "rgb": rgb,
            "depth": torch.from_numpy(np.ascontiguousarray(frame.depth, dtype=np.float32)),
            "K": torch.from_numpy(np.asarray(frame.K, dtype=np.float32)),
            "label": torch.from_numpy(label),
            "inst_class": torch.tensor([self.class_of[i.obj_id] for i in keep], dtype=torch.int64),
            "inst_obj_id": torch.tensor([i.obj_id for i in keep], dtype=torch.int64),
            "inst_mask": torch.from_numpy(masks),
            "inst_R": torch.from_numpy(np.array([i.R for i in keep], dtype=np.float32).reshape(n, 3, 3)),
            "inst_t": torch.from_numpy(np.array([i.t for i in keep], dtype=np.float32).reshape(n, 3)),
            "scene_id": frame.scene_id,
            "im_id": frame.im_id,
            "index": index,
        }
