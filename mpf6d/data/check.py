"""``mpf6d data check``: statistics and a ground-truth consistency test of a dataset.

Two figures, on a sample of frames, catch the field's classic mistakes (mm vs m, a wrong depth scale,
row- vs column-major R, a wrong K):

* ``mask_hit_fraction``: per instance, the share of model points (a fixed-seed subsample) that,
  projected with the GT pose and K, land on a pixel of the instance's visible mask; averaged over
  instances with a non-empty mask. Points behind the camera or outside the image count as misses.
  Occluded objects lower it (their hidden points fall outside the *visible* mask): ≥ 0.9 is expected
  on unoccluded data, ≥ 0.7 on occluded data.
* ``median_depth_residual_m``: the median of |depth(u, v) − z(u, v)| over the pixels of the instance
  masks where the GT model surface is visible. The model is splatted into a point z-buffer (a denser
  subsample of its points, each to its nearest pixel; the nearest z wins). Because the splat is
  sparse, a pixel reached only by a back-facing point would hold the back surface: a pixel counts as
  visible only when its z is within ``max(1 cm, 0.1 × diameter)`` of the minimum z in a window around
  it (the window is about twice the point spacing, 3–31 px). Pixels with missing depth are skipped.

Problems (returned in ``problems``; the CLI prints them as ``WARNING`` lines and exits with status 1):
the mean hit fraction is under :data:`MIN_MASK_HIT`; the transposed rotations fit the masks clearly
better (R stored column-major); the measured depth is a constant factor off the GT surface (wrong
``depth_scale`` / ``factor_depth``); the median residual is over :data:`MAX_DEPTH_RESIDUAL_M`; one
object's hit fraction is under :data:`MIN_MASK_HIT` (a wrong model or obj_id); depth values that are
implausible in metres when there is no ground truth to compare with.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import cv2
import numpy as np

from mpf6d.data.dataset import PoseDataset
from mpf6d.data.open import list_splits, open_dataset
from mpf6d.data.types import Frame, Instance, ObjectModel
from mpf6d.data.units import PLAUSIBLE_DEPTH_M
from mpf6d.errors import Mpf6dError

HIT_POINTS = 500  # model points per instance for mask_hit_fraction
ZBUFFER_POINTS = 5000  # model points per instance splatted into the z-buffer
MIN_MASK_HIT = 0.5
TRANSPOSED_MARGIN = 0.15  # transposed R must fit the masks this much better to be reported
MIN_TRANSPOSED_HIT = 0.7
MAX_DEPTH_RESIDUAL_M = 0.02
DEPTH_RATIO_BAND = (0.8, 1.25)  # median measured depth / GT z outside this: a depth scale problem


@dataclass
class _Accumulator:
    """Raw per-instance measurements of one split (or the union of splits)."""

    hits: list[float] = field(default_factory=list)
    hits_transposed: list[float] = field(default_factory=list)
    residuals: list[np.ndarray] = field(default_factory=list)
    ratios: list[np.ndarray] = field(default_factory=list)
    per_object: dict[int, dict[str, list]] = field(default_factory=dict)
    depth_min: float = np.inf
    depth_max: float = 0.0
    depth_medians: list[float] = field(default_factory=list)
    frames: int = 0
    empty_masks: int = 0
    instances: int = 0  # sampled instances visited (those with an empty mask included)

    def extend(self, other: "_Accumulator") -> None:
        self.hits += other.hits
        self.hits_transposed += other.hits_transposed
        self.residuals += other.residuals
        self.ratios += other.ratios
        for k, v in other.per_object.items():
            mine = self.per_object.setdefault(k, {"hits": [], "residuals": []})
            mine["hits"] += v["hits"]
            mine["residuals"] += v["residuals"]
        self.depth_min = min(self.depth_min, other.depth_min)
        self.depth_max = max(self.depth_max, other.depth_max)
        self.depth_medians += other.depth_medians
        self.frames += other.frames
        self.empty_masks += other.empty_masks
        self.instances += other.instances


def _subsample(points: np.ndarray, n: int, seed: int) -> np.ndarray:
    if len(points) <= n:
        return points
    return points[np.random.default_rng(seed).choice(len(points), n, replace=False)]


def _project(points_cam: np.ndarray, K: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Nearest pixels ``(u, v)`` int of camera points, and which are in front of the camera and in the image."""
    z = points_cam[:, 2]
    front = z > 1e-6
    zs = np.where(front, z, 1.0)
    u = np.rint(K[0, 0] * points_cam[:, 0] / zs + K[0, 2]).astype(np.int64)
    v = np.rint(K[1, 1] * points_cam[:, 1] / zs + K[1, 2]).astype(np.int64)
    ok = front & (u >= 0) & (u < shape[1]) & (v >= 0) & (v < shape[0])
    return np.stack([u, v], axis=1), ok


def mask_hit_fraction(points: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray, mask: np.ndarray) -> float:
    """Share of model points ``(P, 3)`` m that project (pose R, t; intrinsics K) into ``mask`` ``(H, W)``."""
    uv, ok = _project(points @ R.T + t, K, mask.shape)
    hit = np.zeros(len(points), dtype=bool)
    hit[ok] = mask[uv[ok, 1], uv[ok, 0]]
    return float(hit.mean()) if len(points) else 0.0


def visible_depth_residuals(
    points: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray, depth: np.ndarray,
    mask: np.ndarray | None, diameter: float,
) -> tuple[np.ndarray, np.ndarray]:
    """|depth − z| (m) and depth / z at the mask pixels where the posed model surface is visible.

    See the module docstring for the z-buffer test. Returns two 1-D arrays (possibly empty).
    """
    pc = points @ R.T + t
    uv, ok = _project(pc, K, depth.shape)
    if ok.sum() < 3:
        return np.zeros(0), np.zeros(0)
    uv, z = uv[ok], pc[ok, 2].astype(np.float32)
    u0, v0 = uv.min(0)
    u1, v1 = uv.max(0)
    zbuf = np.full((v1 - v0 + 1, u1 - u0 + 1), np.inf, dtype=np.float32)
    np.minimum.at(zbuf, (uv[:, 1] - v0, uv[:, 0] - u0), z)
    # About half the points face the camera; window ≈ twice their spacing over the projected box.
    spacing = np.sqrt(zbuf.size / max(len(z) / 2, 1))
    win = int(np.clip(2 * np.ceil(spacing) + 1, 3, 31))
    zmin = cv2.erode(zbuf, np.ones((win, win), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=np.inf)
    band = max(0.01, 0.1 * diameter)
    vis = np.isfinite(zbuf) & (zbuf <= zmin + band)
    d = depth[v0 : v1 + 1, u0 : u1 + 1]
    vis &= d > 0
    if mask is not None:
        vis &= mask[v0 : v1 + 1, u0 : u1 + 1]
    return np.abs(d[vis] - zbuf[vis]).astype(np.float64), (d[vis] / zbuf[vis]).astype(np.float64)


def _check_frames(ds: PoseDataset, indices: np.ndarray, points: int, seed: int) -> _Accumulator:
    acc = _Accumulator()
    models = ds.models
    hit_pts: dict[int, np.ndarray] = {}
    dense_pts: dict[int, np.ndarray] = {}
    for i in indices:
        frame: Frame = ds[int(i)]
        acc.frames += 1
        valid = frame.depth[frame.depth > 0]
        if valid.size:
            acc.depth_min = min(acc.depth_min, float(valid.min()))
            acc.depth_max = max(acc.depth_max, float(valid.max()))
            acc.depth_medians.append(float(np.median(valid)))
        for inst in frame.instances:
            model: ObjectModel = models[inst.obj_id]
            if inst.obj_id not in hit_pts:
                hit_pts[inst.obj_id] = _subsample(model.points, points, seed)
                dense_pts[inst.obj_id] = _subsample(model.points, max(points, ZBUFFER_POINTS), seed + 1)
            _check_instance(acc, inst, frame, model, hit_pts[inst.obj_id], dense_pts[inst.obj_id])
    return acc


def _check_instance(acc: _Accumulator, inst: Instance, frame: Frame, model: ObjectModel,
                    hit_points: np.ndarray, dense_points: np.ndarray) -> None:
    if inst.mask is not None and inst.visib_fract is not None and inst.visib_fract <= 0.0:
        return  # fully hidden (BOP lists them, with empty visible masks): nothing to measure, nothing wrong
    obj = acc.per_object.setdefault(inst.obj_id, {"hits": [], "residuals": []})
    acc.instances += 1
    if inst.mask is not None:
        if not inst.mask.any():
            acc.empty_masks += 1
            return
        hit = mask_hit_fraction(hit_points, inst.R, inst.t, frame.K, inst.mask)
        acc.hits.append(hit)
        acc.hits_transposed.append(mask_hit_fraction(hit_points, inst.R.T, inst.t, frame.K, inst.mask))
        obj["hits"].append(hit)
    res, ratio = visible_depth_residuals(dense_points, inst.R, inst.t, frame.K, frame.depth, inst.mask, model.diameter)
    acc.residuals.append(res)
    acc.ratios.append(ratio)
    obj["residuals"].append(res)


def _median(parts: list[np.ndarray]) -> float | None:
    values = np.concatenate(parts) if parts else np.zeros(0)
    return float(np.median(values)) if values.size else None


def _summary(acc: _Accumulator, label: str) -> tuple[dict, list[str]]:
    """Figures and problems of an accumulator (``label`` prefixes the problem lines)."""
    hit = float(np.mean(acc.hits)) if acc.hits else None
    hit_t = float(np.mean(acc.hits_transposed)) if acc.hits_transposed else None
    residual = _median(acc.residuals)
    ratio = _median(acc.ratios)
    out = {
        "sampled_frames": acc.frames,
        "checked_instances": len(acc.hits) if acc.hits else sum(len(r) > 0 for r in acc.residuals),
        "empty_masks": acc.empty_masks,
        "depth_range_m": [acc.depth_min, acc.depth_max] if acc.depth_max > 0 else None,
        "mask_hit_fraction": hit,
        "mask_hit_fraction_transposed_R": hit_t,
        "median_depth_residual_m": residual,
        "depth_to_gt_ratio": ratio,
        "per_object": {
            str(k): {
                "mask_hit_fraction": float(np.mean(v["hits"])) if v["hits"] else None,
                "median_depth_residual_m": _median(v["residuals"]),
            }
            for k, v in sorted(acc.per_object.items())
        },
    }
    p = f"{label}: " if label else ""
    problems = []
    if hit is not None and hit_t is not None and hit_t >= hit + TRANSPOSED_MARGIN and hit_t >= MIN_TRANSPOSED_HIT:
        problems.append(f"{p}rotations look transposed: model points hit the masks {hit:.0%} of the time with R, "
                        f"{hit_t:.0%} with R^T (R stored column-major?)")
    elif hit is not None and hit < MIN_MASK_HIT:
        problems.append(f"{p}only {hit:.0%} of projected model points fall in the instance masks "
                        "(poses, K, masks or model units disagree)")
    if ratio is not None and not DEPTH_RATIO_BAND[0] <= ratio <= DEPTH_RATIO_BAND[1]:
        problems.append(f"{p}measured depth is {ratio:.4g} x the ground-truth surface depth "
                        "(wrong depth_scale / factor_depth, or depth not in the documented unit?)")
    elif residual is not None and residual > MAX_DEPTH_RESIDUAL_M:
        problems.append(f"{p}median |depth - z| is {residual:.3f} m (over {MAX_DEPTH_RESIDUAL_M} m: "
                        "depth, K or poses disagree)")
    if not acc.ratios and acc.depth_medians:
        med = float(np.median(acc.depth_medians))
        if not PLAUSIBLE_DEPTH_M[0] <= med <= PLAUSIBLE_DEPTH_M[1]:
            problems.append(f"{p}median depth is {med:.4g} m, implausible in metres (wrong depth scale?)")
    # nothing measured is not "no problem": masks that are all empty, or no depth where the objects are
    if acc.instances and 2 * acc.empty_masks >= acc.instances:
        problems.append(f"{p}{acc.empty_masks} of {acc.instances} sampled instances have an empty mask (masks of "
                        "another object or frame, or label values / class indices off by one?)")
    elif acc.frames and acc.depth_max <= 0:
        problems.append(f"{p}no valid depth in any of the {acc.frames} sampled frames (all zero or missing)")
    elif acc.instances > acc.empty_masks and residual is None:
        problems.append(f"{p}no valid depth under any of the {acc.instances - acc.empty_masks} sampled instances "
                        "(depth and masks of other frames, or depth missing where the objects are?)")
    if hit is not None and not any("transposed" in s or "projected" in s for s in problems):
        for k, v in sorted(acc.per_object.items()):
            if v["hits"] and np.mean(v["hits"]) < MIN_MASK_HIT:
                problems.append(f"{p}obj_id {k}: only {np.mean(v['hits']):.0%} of its projected model points "
                                "fall in its masks (wrong model, obj_id or units for this object?)")
    return out, problems


def _intrinsics_problem(K: np.ndarray, where: str) -> str | None:
    """What is wrong with a K's layout (the mask figures then only say that nothing fits), or None."""
    if np.allclose(K[2], [0.0, 0.0, 1.0]):
        return None
    how = ("looks transposed (cx, cy in its last row: stored column-major?)" if np.allclose(K[:, 2], [0.0, 0.0, 1.0])
           else f"has the last row {K[2].tolist()}, not [0, 0, 1]")
    return f"K of {where} {how}"


def _count(ds: PoseDataset) -> dict:
    objects: Counter = Counter()
    Ks: Counter = Counter()
    bad_K = None
    for i in range(len(ds)):
        a = ds.annotations(i)
        objects.update(inst.obj_id for inst in a.instances)
        Ks[tuple(np.round(a.K.reshape(-1), 4))] += 1
        if bad_K is None:
            bad_K = _intrinsics_problem(a.K, f"frame {a.scene_id}/{a.im_id}")
    K = np.array(Ks.most_common(1)[0][0]).reshape(3, 3) if Ks else None
    return {
        "frames": len(ds),
        "instances": int(sum(objects.values())),
        "objects": {str(k): int(v) for k, v in sorted(objects.items())},
        "intrinsics": None if K is None else {
            "fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "distinct": len(Ks),
        },
        "bad_K": bad_K,
    }


def check_split(ds: PoseDataset, frames: int = 50, points: int = HIT_POINTS, seed: int = 0) -> tuple[dict, _Accumulator]:
    """Counts of the whole split and consistency figures on ``frames`` evenly spaced frames."""
    counts = _count(ds)
    n = min(frames, len(ds))
    indices = np.unique(np.linspace(0, len(ds) - 1, n).round().astype(int)) if n > 0 else np.zeros(0, int)
    acc = _check_frames(ds, indices, points, seed)
    return counts, acc


def check_dataset(
    path: str, split: str | None = None, format: str | None = None, frames: int = 50,
    points: int = HIT_POINTS, seed: int = 0,
) -> dict:
    """The report of ``mpf6d data check`` (a JSON-ready dict; see the module docstring).

    Args:
        path: dataset root (or BOP split folder).
        split: one split; None = every split the dataset has.
        frames: frames sampled per split for the consistency figures.
        points: model points per instance for ``mask_hit_fraction``.
        seed: seed of the model-point subsample.

    Returns a dict with ``format``, ``path``, ``splits``, ``frames``, ``instances``, ``objects``
    (obj_id → instance count), ``models``, ``intrinsics``, ``depth_range_m``, ``mask_hit_fraction``,
    ``median_depth_residual_m``, ``per_object``, ``per_split`` and ``problems`` (a list of strings).
    """
    if frames < 1:
        raise Mpf6dError(f"--frames must be >= 1 (frames sampled per split), got {frames}")
    names = [split] if split is not None else list_splits(path, format)
    datasets = [open_dataset(path, split=s, format=format) for s in names]
    total = _Accumulator()
    objects: Counter = Counter()
    per_split = {}
    problems: list[str] = []
    for ds in datasets:
        counts, acc = check_split(ds, frames, points, seed)
        figures, split_problems = _summary(acc, ds.split if len(datasets) > 1 else "")
        if counts["bad_K"]:  # the first frame whose K's layout is wrong
            split_problems.insert(0, (f"{ds.split}: " if len(datasets) > 1 else "") + counts["bad_K"])
        per_split[ds.split] = {**counts, **figures}
        problems += split_problems
        objects.update({k: v for k, v in counts["objects"].items()})
        total.extend(acc)
    figures, _ = _summary(total, "")
    head = datasets[0]
    intr = [per_split[d.split]["intrinsics"] for d in datasets if per_split[d.split]["intrinsics"]]
    report = {
        "format": head.format,
        "path": str(head.path),
        "splits": [d.split for d in datasets],
        "frames": sum(per_split[d.split]["frames"] for d in datasets),
        "instances": sum(per_split[d.split]["instances"] for d in datasets),
        "objects": dict(sorted(objects.items(), key=lambda kv: int(kv[0]))),
        "models": {str(k): {"name": m.name, "points": len(m.points), "diameter_m": m.diameter,
                            "symmetric": m.symmetric} for k, m in sorted(head.models.items())},
        "intrinsics": intr[0] if intr else None,
        **figures,
        "problems": problems,
    }
    if len(datasets) > 1:
        report["per_split"] = per_split
    return report
