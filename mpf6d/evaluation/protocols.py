"""The published evaluation protocols: ``linemod``, ``ycbv`` and ``bop``.

:func:`score` works on plain in-memory ground truth (annotation :class:`~mpf6d.data.types.Frame` objects,
no images needed), object models and pose estimates, so it does not depend on any dataset reader.
What each protocol computes, how estimates are matched to ground truth and which keys the result
has is documented in ``docs/evaluation.md``; the short version:

* Estimates are grouped per (scene_id, im_id, obj_id). Of each group only the top-k by score are
  kept, k = number of ground-truth instances of that object in that image (BOP's ``n_top = -1``).
* ``linemod`` / ``ycbv``: greedy matching in decreasing score, each estimate taking the still unmatched
  ground-truth instance with the lowest ADD(-S) (BOP's matching with an infinite threshold; with one
  instance per object and image it is "the best-scored estimate"). A ground-truth instance with no
  estimate is a failure (infinite error).
* ``bop``: MSSD and MSPD, BOP19 matching at every threshold (an estimate matches the unmatched
  instance with the lowest error below the threshold), recall pooled over all instances, averaged over
  the 10 thresholds.
"""
from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from mpf6d.data.types import Frame, ObjectModel
from mpf6d.errors import ConfigError, DataError
from mpf6d.evaluation import metrics as M
from mpf6d.evaluation.bop_csv import PoseEstimate, check_rotation

PROTOCOLS = ("linemod", "ycbv", "bop")
#: Seed of the model point subsampling (``model_points=N``).
MODEL_POINTS_SEED = 0
_ADD_KEYS = ("add", "adds", "add_s")
# One (scene, image, object) group: its pair indices (estimate-major: row r, column j at r * k_gt + j)
# and its ground-truth target indices (k_gt,).
_Group = tuple[np.ndarray, np.ndarray]


@dataclass
class ScoreResult:
    """What :func:`score` returns.

    Attributes:
        metrics: the JSON-ready result ``{"protocol", "objects": {str(obj_id): {...}}, "all", "class_mean",
            "settings", "estimates"}`` (schema in ``docs/evaluation.md``).
        errors: per obj_id, per error name (``"add"``, ``"adds"``, ``"add_s"`` or ``"mssd"``, ``"mspd"``),
            the error of every scored ground-truth instance ``(n,)`` (metres or pixels; inf = no estimate),
            for curves and reports.
        instances: one ``(G,)`` column per name over every scored ground-truth instance, in the order of
            the frames (``errors.csv``, :func:`~mpf6d.evaluation.report.write_instance_errors`):
            ``scene_id``, ``im_id``, ``obj_id`` (int), ``visib_fract`` (NaN = unknown), ``found`` (bool: an
            estimate was matched), ``score`` (the matched estimate's; NaN), the protocol's errors as in
            ``errors`` (metres / pixels; inf = no estimate), ``re_deg`` (rotation error, degrees, not
            symmetry-aware; NaN) and ``te`` (translation error, metres; NaN); ``linemod`` adds
            ``threshold`` (0.1 d, metres) and ``correct`` (bool, ADD(-S) below it).
    """

    metrics: dict
    errors: dict[int, dict[str, np.ndarray]] = field(default_factory=dict)
    instances: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass
class _Targets:
    """The scored ground-truth instances, as arrays of length G."""

    key: list[tuple[int, int, int]]  # (scene_id, im_id, obj_id)
    obj: np.ndarray  # (G,) int
    R: np.ndarray  # (G, 3, 3)
    t: np.ndarray  # (G, 3) metres
    K: np.ndarray  # (G, 3, 3)
    visib: np.ndarray  # (G,) visible fraction, NaN = unknown


def select_model_points(model: ObjectModel, model_points: int | None, seed: int = MODEL_POINTS_SEED) -> np.ndarray:
    """The model points ``(P, 3)`` metres used for scoring: all vertices, or ``model_points`` of them drawn
    without replacement with a fixed seed (all when the model has fewer)."""
    pts = np.asarray(model.points, dtype=np.float64).reshape(-1, 3)
    if model_points is None or model_points >= len(pts):
        return pts
    if model_points < 1:
        raise ConfigError(f"model_points must be a positive number of points, got {model_points}")
    rng = np.random.default_rng(seed)
    return pts[np.sort(rng.choice(len(pts), size=model_points, replace=False))]


def ground_truth_estimates(frames: Iterable[Frame]) -> list[PoseEstimate]:
    """The ground-truth poses as estimates (score 1): scoring them must give perfect numbers."""
    out = []
    for f in frames:
        for inst in f.instances:
            out.append(PoseEstimate(int(f.scene_id), int(f.im_id), int(inst.obj_id), 1.0,
                                    np.asarray(inst.R, dtype=np.float64), np.asarray(inst.t, dtype=np.float64)))
    return out


def score(
    frames: Iterable[Frame],
    models: Mapping[int, ObjectModel],
    estimates: Iterable[PoseEstimate],
    protocol: str,
    *,
    model_points: int | None = None,
    faithful_densefusion: bool = False,
    adds_reverse: bool = False,
    image_width: float | None = None,
    min_visib_fract: float | None = None,
    source: str | Path | None = None,
    workers: int = -1,
) -> ScoreResult:
    """Score pose estimates against ground truth with one of the :data:`PROTOCOLS`.

    Args:
        frames: ground truth, one annotation frame per image (``K``, ``scene_id``, ``im_id``,
            ``instances`` with ``obj_id``, ``R``, ``t`` metres, optional ``visib_fract``); images unused.
        models: the dataset's objects by obj_id (points and diameter in metres, ``symmetric``,
            ``symmetries``, ``continuous_symmetries``).
        estimates: pose estimates (t in metres), e.g. from :func:`~mpf6d.evaluation.bop_csv.read_bop_results`.
        protocol: ``"linemod"``, ``"ycbv"`` or ``"bop"``.
        model_points: subsample the model points to this many (fixed seed); ``None`` = all vertices.
        faithful_densefusion: ``linemod`` only: drop instances without an estimate from the denominator,
            as DenseFusion's script does (they are always counted in ``not_found`` / ``dropped``).
        adds_reverse: ADD-S in DenseFusion's direction (each estimated point to its nearest ground-truth
            point) instead of the BOP / MATLAB one.
        image_width: ``bop`` only (required): image width in pixels; MSPD thresholds scale by width / 640.
        min_visib_fract: ignore ground-truth instances visible less than this (when their
            ``visib_fract`` is known); default 0.1 for ``bop`` (BOP19), none for the others.
        source: the results file, named in error messages.
        workers: threads for KD-tree queries (-1 = all cores).

    Raises:
        ConfigError: unknown protocol or an option the protocol does not have.
        DataError: no ground truth, an obj_id without a model, an estimate whose R is not a rotation.
    """
    if protocol not in PROTOCOLS:
        raise ConfigError(f"unknown protocol {protocol!r}; choose one of {', '.join(PROTOCOLS)}")
    if faithful_densefusion and protocol != "linemod":
        raise ConfigError("faithful_densefusion (--faithful-densefusion) applies to the linemod protocol only")
    if protocol == "bop" and not image_width:
        raise ConfigError("the bop protocol needs the image width in pixels (MSPD thresholds scale with width / 640)")
    if min_visib_fract is None and protocol == "bop":
        min_visib_fract = M.BOP_MIN_VISIB_FRACT

    targets, excluded = _collect_targets(frames, models, min_visib_fract)
    estimates = list(estimates)
    _check_estimates(estimates, models, source)

    # Group the estimates per (scene, image, object); keep the top-k by score (stable on ties).
    gt_of_key: dict[tuple[int, int, int], list[int]] = defaultdict(list)
    for g, key in enumerate(targets.key):
        gt_of_key[key].append(g)
    est_of_key: dict[tuple[int, int, int], list[int]] = defaultdict(list)
    false_of_obj: dict[int, int] = defaultdict(int)  # estimates of an object absent from their image
    for i, e in enumerate(estimates):
        key = (int(e.scene_id), int(e.im_id), int(e.obj_id))
        if key in gt_of_key:
            est_of_key[key].append(i)
        else:
            false_of_obj[int(e.obj_id)] += 1
    ignored_no_gt = sum(false_of_obj.values())
    beyond_top_k = 0
    for key, idx in est_of_key.items():
        idx.sort(key=lambda i: -float(estimates[i].score))
        k = len(gt_of_key[key])
        beyond_top_k += max(0, len(idx) - k)
        del idx[k:]

    # All (estimate, ground truth) pairs within a group, estimates in decreasing score.
    pair_est: list[int] = []
    pair_gt: list[int] = []
    groups: list[_Group] = []
    for key, idx in est_of_key.items():
        first = len(pair_est)
        gts = gt_of_key[key]
        for i in idx:
            pair_est.extend([i] * len(gts))
            pair_gt.extend(gts)
        groups.append((np.arange(first, len(pair_est)), np.asarray(gts, dtype=np.int64)))
    pair_gt_a = np.asarray(pair_gt, dtype=np.int64)
    R_est = np.stack([estimates[i].R for i in pair_est]).astype(np.float64) if pair_est else np.zeros((0, 3, 3))
    t_est = np.stack([estimates[i].t for i in pair_est]).astype(np.float64) if pair_est else np.zeros((0, 3))

    counts = {
        "total": len(estimates),
        "scored": int(sum(len(v) for v in est_of_key.values())),
        "ignored_no_ground_truth": ignored_no_gt,
        "ignored_beyond_top_k": beyond_top_k,
    }
    settings: dict = {
        "model_points": "all" if model_points is None else int(model_points),
        "adds_direction": "estimate_to_gt (DenseFusion)" if adds_reverse else "gt_to_estimate (BOP/MATLAB)",
        "matching": "per (scene_id, im_id, obj_id): top-k by score, greedy by decreasing score",
        "min_visib_fract": min_visib_fract,
        "excluded_low_visibility": excluded,
    }
    if protocol == "linemod":
        settings["faithful_densefusion"] = bool(faithful_densefusion)

    points = {o: select_model_points(models[o], model_points) for o in sorted(set(targets.obj.tolist()))}
    if protocol == "bop":
        result, matched = _score_bop(targets, models, points, groups, pair_gt_a, R_est, t_est, float(image_width),
                                     settings)
    else:
        result, matched = _score_add(protocol, targets, models, points, groups, pair_gt_a, R_est, t_est,
                                     faithful_densefusion, adds_reverse, workers)
    result.metrics["settings"] = settings
    result.metrics["estimates"] = counts
    # false detections beside "not found": per object (its row), and all of them (objects without ground
    # truth anywhere in the set included) in the pooled row
    for o, d in result.metrics["objects"].items():
        d["false_detections"] = false_of_obj.get(int(o), 0)
    result.metrics["all"]["false_detections"] = ignored_no_gt
    pair_score = np.asarray([float(estimates[i].score) for i in pair_est], dtype=np.float64)
    result.instances = {**_instance_columns(targets, matched, pair_score, R_est, t_est), **result.instances}
    return result


def _instance_columns(targets: _Targets, matched: np.ndarray, pair_score: np.ndarray, R_est: np.ndarray,
                      t_est: np.ndarray) -> dict[str, np.ndarray]:
    """The protocol-free columns of :attr:`ScoreResult.instances` of targets with matched pair ``(G,)`` (-1: none)."""
    found = matched >= 0
    p = np.maximum(matched, 0)
    nan = np.full(len(matched), np.nan)
    has = found & (len(pair_score) > 0)

    def of_match(values: np.ndarray) -> np.ndarray:
        return np.where(has, values[p] if len(values) else nan, nan)

    re = M.rotation_error_deg(R_est[p], targets.R) if len(pair_score) else nan
    te = M.translation_error(t_est[p], targets.t) if len(pair_score) else nan
    keys = np.asarray(targets.key, dtype=np.int64).reshape(-1, 3)
    return {"scene_id": keys[:, 0], "im_id": keys[:, 1], "obj_id": keys[:, 2], "visib_fract": targets.visib,
            "found": found, "score": of_match(pair_score), "re_deg": np.where(has, re, nan),
            "te": np.where(has, te, nan)}


def _collect_targets(
    frames: Iterable[Frame], models: Mapping[int, ObjectModel], min_visib_fract: float | None
) -> tuple[_Targets, int]:
    keys, obj, Rs, ts, Ks, visib = [], [], [], [], [], []
    excluded = 0
    for f in frames:
        for inst in f.instances:
            o = int(inst.obj_id)
            if o not in models:
                known = ", ".join(str(k) for k in sorted(models)) or "none"
                raise DataError(f"ground truth of scene {f.scene_id} image {f.im_id} has obj_id {o}, "
                                f"which has no object model (models: {known})")
            if min_visib_fract is not None and inst.visib_fract is not None and inst.visib_fract < min_visib_fract:
                excluded += 1
                continue
            keys.append((int(f.scene_id), int(f.im_id), o))
            obj.append(o)
            Rs.append(np.asarray(inst.R, dtype=np.float64).reshape(3, 3))
            ts.append(np.asarray(inst.t, dtype=np.float64).reshape(3))
            Ks.append(np.asarray(f.K, dtype=np.float64).reshape(3, 3))
            visib.append(np.nan if inst.visib_fract is None else float(inst.visib_fract))
    if not keys:
        raise DataError("no ground-truth object instances to score" +
                        (f" ({excluded} below the visibility threshold {min_visib_fract})" if excluded else ""))
    return _Targets(keys, np.asarray(obj, dtype=np.int64), np.stack(Rs), np.stack(ts), np.stack(Ks),
                    np.asarray(visib, dtype=np.float64)), excluded


def _check_estimates(estimates: list[PoseEstimate], models: Mapping[int, ObjectModel], source: str | Path | None) -> None:
    for n, e in enumerate(estimates):
        where = f"line {e.line}" if e.line is not None else f"estimate {n} (scene {e.scene_id}, image {e.im_id})"
        if int(e.obj_id) not in models:
            known = ", ".join(str(k) for k in sorted(models))
            raise DataError(f"{where}: unknown obj_id {e.obj_id} (the dataset's objects: {known})", source)
        check_rotation(e.R, where, source)
        if np.asarray(e.t).shape != (3,) or not np.all(np.isfinite(e.t)):
            raise DataError(f"{where}: t must be 3 finite numbers", source)


def _greedy(err: np.ndarray, threshold: float = np.inf) -> np.ndarray:
    """BOP greedy matching of one group: ``err (k_est, k_gt)`` with estimates in decreasing score.

    Each estimate in turn takes the unmatched ground truth with the lowest error strictly below
    ``threshold``. Returns for each ground truth the matched estimate row, or -1.
    """
    assign = np.full(err.shape[1], -1, dtype=np.int64)
    for r in range(err.shape[0]):
        row = np.where(assign < 0, err[r], np.inf)
        g = int(np.argmin(row))
        if row[g] < threshold:
            assign[g] = r
    return assign


def _match(groups: list[_Group], err: np.ndarray, n_targets: int, threshold: np.ndarray | float = np.inf) -> np.ndarray:
    """Matched pair index per target ``(G,)`` (-1 = none) under greedy matching of every group.

    ``threshold`` is a scalar or per-target ``(G,)`` (thresholds depend on the object's diameter).
    """
    th = np.broadcast_to(np.asarray(threshold, dtype=np.float64), (n_targets,))
    out = np.full(n_targets, -1, dtype=np.int64)
    singles = [(int(idx[0]), int(gts[0])) for idx, gts in groups if len(idx) == 1]
    if singles:  # the common case, one instance and one estimate: vectorised
        p, g = np.asarray(singles, dtype=np.int64).T
        ok = err[p] < th[g]
        out[g[ok]] = p[ok]
    for idx, gts in groups:
        if len(idx) == 1:
            continue
        k_gt = len(gts)
        assign = _greedy(err[idx].reshape(-1, k_gt), float(th[gts[0]]))  # one object per group: one threshold
        for j, r in enumerate(assign):
            if r >= 0:
                out[gts[j]] = idx[r * k_gt + j]
    return out


def _mean_or_none(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else None


def _class_mean(objects: dict[str, dict], keys: Iterable[str]) -> dict:
    out: dict = {"num_objects": len(objects)}
    for k in keys:
        vals = [o[k] for o in objects.values() if o.get(k) is not None]
        out[k] = float(np.mean(vals)) if vals else None
    return out


def _score_add(
    protocol: str,
    targets: _Targets,
    models: Mapping[int, ObjectModel],
    points: dict[int, np.ndarray],
    groups: list[_Group],
    pair_gt: np.ndarray,
    R_est: np.ndarray,
    t_est: np.ndarray,
    faithful: bool,
    adds_reverse: bool,
    workers: int,
) -> tuple[ScoreResult, np.ndarray]:
    G = len(targets.obj)
    pair_obj = targets.obj[pair_gt] if len(pair_gt) else np.zeros(0, dtype=np.int64)
    err = {k: np.full(len(pair_gt), np.inf) for k in _ADD_KEYS}
    for o in np.unique(pair_obj):
        sel = np.nonzero(pair_obj == o)[0]
        pts = points[int(o)]
        Rg, tg = targets.R[pair_gt[sel]], targets.t[pair_gt[sel]]
        err["add"][sel] = M.add_batch(R_est[sel], t_est[sel], Rg, tg, pts)
        err["adds"][sel] = M.adds_batch(R_est[sel], t_est[sel], Rg, tg, pts, reverse=adds_reverse,
                                        tree=cKDTree(pts, leafsize=M.KDTREE_LEAFSIZE), workers=workers)
        err["add_s"][sel] = err["adds"][sel] if models[int(o)].symmetric else err["add"][sel]

    matched = _match(groups, err["add_s"], G)
    found = matched >= 0
    per_target = {k: np.where(found, err[k][np.maximum(matched, 0)] if len(pair_gt) else np.inf, np.inf)
                  for k in _ADD_KEYS}
    diam = np.array([models[int(o)].diameter for o in targets.obj])
    success = per_target["add_s"] < M.LINEMOD_DIAMETER_FRACTION * diam

    def block(mask: np.ndarray) -> dict:
        n = int(mask.sum())
        not_found = int((mask & ~found).sum())
        d: dict = {"n": n, "not_found": not_found}
        for k in _ADD_KEYS:
            d[k] = _mean_or_none(per_target[k][mask])
        if protocol == "linemod":
            dropped = not_found if faithful else 0
            d["dropped"] = dropped
            denom = n - dropped
            d["accuracy_add_s_0.1d"] = float(success[mask].sum() / denom) if denom > 0 else None
        else:
            d["auc_adds"] = M.vocap(per_target["adds"][mask])
            d["auc_add_s"] = M.vocap(per_target["add_s"][mask])
            d["under_2cm"] = M.under_2cm(per_target["adds"][mask])
        return d

    objects: dict[str, dict] = {}
    errors: dict[int, dict[str, np.ndarray]] = {}
    for o in sorted(set(targets.obj.tolist())):
        mask = targets.obj == o
        model = models[o]
        objects[str(o)] = {"name": model.name, "symmetric": bool(model.symmetric), **block(mask)}
        errors[o] = {k: per_target[k][mask] for k in _ADD_KEYS}
    rate_keys = ("accuracy_add_s_0.1d",) if protocol == "linemod" else ("auc_adds", "auc_add_s", "under_2cm")
    metrics = {
        "protocol": protocol,
        "objects": objects,
        "all": block(np.ones(G, dtype=bool)),
        "class_mean": _class_mean(objects, _ADD_KEYS + rate_keys),
    }
    instances = dict(per_target)
    if protocol == "linemod":
        instances.update(threshold=M.LINEMOD_DIAMETER_FRACTION * diam, correct=success)
    return ScoreResult(metrics, errors, instances), matched


def _score_bop(
    targets: _Targets,
    models: Mapping[int, ObjectModel],
    points: dict[int, np.ndarray],
    groups: list[_Group],
    pair_gt: np.ndarray,
    R_est: np.ndarray,
    t_est: np.ndarray,
    image_width: float,
    settings: dict,
) -> tuple[ScoreResult, np.ndarray]:
    G = len(targets.obj)
    pair_obj = targets.obj[pair_gt] if len(pair_gt) else np.zeros(0, dtype=np.int64)
    err = {k: np.full(len(pair_gt), np.inf) for k in ("mssd", "mspd")}
    for o in np.unique(pair_obj):
        sel = np.nonzero(pair_obj == o)[0]
        model = models[int(o)]
        syms = M.symmetry_transformations(model.symmetries, model.continuous_symmetries)
        Rg, tg, Kg = targets.R[pair_gt[sel]], targets.t[pair_gt[sel]], targets.K[pair_gt[sel]]
        err["mssd"][sel] = M.mssd_batch(R_est[sel], t_est[sel], Rg, tg, points[int(o)], syms)
        err["mspd"][sel] = M.mspd_batch(R_est[sel], t_est[sel], Rg, tg, Kg, points[int(o)], syms)

    diam = np.array([models[int(o)].diameter for o in targets.obj])
    mssd_fr = np.asarray(M.BOP_MSSD_DIAMETER_FRACTIONS)
    _, mspd_th = M.bop_thresholds(1.0, image_width)
    correct = {
        "mssd": np.stack([_match(groups, err["mssd"], G, f * diam) >= 0 for f in mssd_fr], axis=1),
        "mspd": np.stack([_match(groups, err["mspd"], G, th) >= 0 for th in mspd_th], axis=1),
    }  # (G, 10) bool each
    # Mean errors: the threshold-free greedy matching (lowest MSSD), as for the ADD protocols.
    matched = _match(groups, err["mssd"], G)
    found = matched >= 0
    per_target = {k: np.where(found, err[k][np.maximum(matched, 0)] if len(pair_gt) else np.inf, np.inf)
                  for k in ("mssd", "mspd")}

    def block(mask: np.ndarray) -> dict:
        n = int(mask.sum())
        d: dict = {"n": n, "not_found": int((mask & ~found).sum())}
        for k in ("mssd", "mspd"):
            d[k] = _mean_or_none(per_target[k][mask])
        for k in ("mssd", "mspd"):
            recalls = correct[k][mask].mean(axis=0) if n else np.zeros(len(mssd_fr))
            d[f"recall_{k}"] = [float(r) for r in recalls]
            d[f"ar_{k}"] = float(np.mean(recalls))
        return d

    objects: dict[str, dict] = {}
    errors: dict[int, dict[str, np.ndarray]] = {}
    for o in sorted(set(targets.obj.tolist())):
        mask = targets.obj == o
        objects[str(o)] = {"name": models[o].name, "symmetric": bool(models[o].symmetric), **block(mask)}
        errors[o] = {k: per_target[k][mask] for k in ("mssd", "mspd")}
    settings["image_width"] = image_width
    settings["mssd_thresholds_diameter_fraction"] = [float(f) for f in mssd_fr]
    settings["mspd_thresholds_px"] = [float(v) for v in mspd_th]
    settings["max_sym_disc_step"] = M.BOP_MAX_SYM_DISC_STEP
    metrics = {
        "protocol": "bop",
        "objects": objects,
        "all": block(np.ones(G, dtype=bool)),
        "class_mean": _class_mean(objects, ("mssd", "mspd", "ar_mssd", "ar_mspd")),
    }
    return ScoreResult(metrics, errors, dict(per_target)), matched
