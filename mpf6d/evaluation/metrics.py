"""Pose error metrics of the field and the scores built on them.

Poses map model to camera coordinates, ``x_cam = R x + t``. Lengths are in **metres**, projections in
**pixels**. Single-pose functions take ``R (3, 3)``, ``t (3,)`` and model points ``pts (P, 3)``; the
``*_batch`` versions take ``R (N, 3, 3)``, ``t (N, 3)`` and return ``(N,)`` errors. Everything is float64.

Error definitions follow the BOP toolkit (``pose_error.py``) and the YCB-Video MATLAB toolbox
(``VOCap``); where the field's scripts disagree the choice is documented in ``docs/evaluation.md``.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.spatial import ConvexHull, QhullError, cKDTree

#: LineMOD success: ADD(-S) strictly below this fraction of the object diameter.
LINEMOD_DIAMETER_FRACTION = 0.1
#: YCB-Video AUC: errors above this (metres) are failures; the curve is integrated up to it.
YCBV_MAX_THRESHOLD_M = 0.1
#: YCB-Video "<2 cm" share (ADD-S strictly below this, metres).
UNDER_2CM_M = 0.02
#: BOP19 MSSD correctness thresholds as fractions of the object diameter (0.05, 0.10, …, 0.50).
BOP_MSSD_DIAMETER_FRACTIONS = tuple(round(0.05 * k, 2) for k in range(1, 11))
#: BOP19 MSPD correctness thresholds in pixels for a 640 px wide image (5, 10, …, 50).
BOP_MSPD_PX = tuple(float(5 * k) for k in range(1, 11))
#: MSPD thresholds scale with image width / this (BOP19).
BOP_REFERENCE_WIDTH_PX = 640.0
#: BOP19 discretisation of continuous symmetries: largest step, as a fraction of the diameter, that the
#: point furthest from the axis travels (gives ceil(π / 0.01) = 315 rotations).
BOP_MAX_SYM_DISC_STEP = 0.01
#: BOP19 ignores ground-truth instances visible less than this.
BOP_MIN_VISIB_FRACT = 0.1

# Query points per KD-tree / distance block: bounds memory to a few tens of MB.
_BLOCK_POINTS = 1 << 19
# MSSD / MSPD branch and bound: used above this many symmetries; symmetries evaluated in full per step;
# points of the lower bound.
_BNB_MIN_SYMS = 16
_BNB_STEP = 8
_BNB_SUBSET = 96
#: KD-tree leaf size for ADD-S: ~15 % faster than scipy's default 16 for poses centimetres off.
KDTREE_LEAFSIZE = 32


def transform_points(R: np.ndarray, t: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """``R x + t`` for points ``pts (P, 3)``; R ``(3, 3)``, t ``(3,)`` → ``(P, 3)`` (batched: ``(N, P, 3)``)."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    return np.asarray(pts, dtype=np.float64) @ np.swapaxes(R, -1, -2) + t[..., None, :]


# --------------------------------------------------------------------------------------------------
# Single-pose errors (clear reference implementations; the protocols use the batched versions).
# --------------------------------------------------------------------------------------------------


def add(R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray, pts: np.ndarray) -> float:
    """ADD (Hinterstoisser et al.), metres: mean over model points of ``‖(R x + t) − (R̂ x + t̂)‖``."""
    d = transform_points(R_est, t_est, pts) - transform_points(R_gt, t_gt, pts)
    return float(np.linalg.norm(d, axis=1).mean())


def adds(
    R_est: np.ndarray,
    t_est: np.ndarray,
    R_gt: np.ndarray,
    t_gt: np.ndarray,
    pts: np.ndarray,
    reverse: bool = False,
) -> float:
    """ADD-S (closest-point distance), metres.

    Default direction (BOP ``adi``, YCB-Video MATLAB): for each model point in the ground-truth pose,
    the distance to the nearest model point in the estimated pose, averaged. ``reverse=True`` is
    DenseFusion's Python direction: for each estimated point the nearest ground-truth point.
    """
    est = transform_points(R_est, t_est, pts)
    gt = transform_points(R_gt, t_gt, pts)
    ref, query = (gt, est) if reverse else (est, gt)
    dist, _ = cKDTree(ref).query(query, k=1)
    return float(dist.mean())


def add_s(
    R_est: np.ndarray,
    t_est: np.ndarray,
    R_gt: np.ndarray,
    t_gt: np.ndarray,
    pts: np.ndarray,
    symmetric: bool,
    reverse: bool = False,
) -> float:
    """ADD(-S), metres: ADD-S for symmetric objects, ADD otherwise (the LineMOD / YCB-V convention)."""
    if symmetric:
        return adds(R_est, t_est, R_gt, t_gt, pts, reverse=reverse)
    return add(R_est, t_est, R_gt, t_gt, pts)


def symmetry_transformations(
    symmetries: np.ndarray | None = None,
    continuous_symmetries: Sequence[dict] = (),
    max_sym_disc_step: float = BOP_MAX_SYM_DISC_STEP,
) -> np.ndarray:
    """The BOP set of symmetry transforms ``(S, 4, 4)`` (metres), identity first.

    Args:
        symmetries: discrete symmetries ``(K, 4, 4)`` without the identity (``ObjectModel.symmetries``).
        continuous_symmetries: ``[{"axis": (3,), "offset": (3,) metres}]`` (``ObjectModel.continuous_symmetries``);
            each is discretised into ``ceil(π / max_sym_disc_step)`` rotations about the axis through
            the offset point and combined with every discrete one (``T_cont ∘ T_disc``), as BOP does.
    """
    disc = [np.eye(4)]
    if symmetries is not None:
        disc += [np.asarray(s, dtype=np.float64).reshape(4, 4) for s in symmetries]
    cont: list[np.ndarray] = []
    for sym in continuous_symmetries:
        axis = np.asarray(sym["axis"], dtype=np.float64)
        axis = axis / np.linalg.norm(axis)
        offset = np.asarray(sym.get("offset", (0.0, 0.0, 0.0)), dtype=np.float64)
        steps = int(np.ceil(np.pi / max_sym_disc_step))
        for i in range(steps):
            R = _axis_angle_matrix(axis, i * 2.0 * np.pi / steps)
            T = np.eye(4)
            T[:3, :3] = R
            T[:3, 3] = offset - R @ offset
            cont.append(T)
    if not cont:
        return np.stack(disc)
    return np.stack([c @ d for d in disc for c in cont])


def _axis_angle_matrix(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation ``(3, 3)`` by ``angle`` radians about the unit ``axis`` (Rodrigues)."""
    x, y, z = axis
    c, s = np.cos(angle), np.sin(angle)
    K = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return c * np.eye(3) + s * K + (1.0 - c) * np.outer(axis, axis)


def mssd(
    R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray, pts: np.ndarray, syms: np.ndarray
) -> float:
    """MSSD (BOP19), metres: ``min over symmetries S of max over points ‖R̂x + t̂ − (R_gt S)(x)‖``.

    ``syms`` ``(S, 4, 4)`` must contain the identity (see :func:`symmetry_transformations`).
    """
    est = transform_points(R_est, t_est, pts)
    errs = []
    for S in syms:
        gt = transform_points(R_gt @ S[:3, :3], R_gt @ S[:3, 3] + t_gt, pts)
        errs.append(np.linalg.norm(est - gt, axis=1).max())
    return float(min(errs))


def mspd(
    R_est: np.ndarray,
    t_est: np.ndarray,
    R_gt: np.ndarray,
    t_gt: np.ndarray,
    K: np.ndarray,
    pts: np.ndarray,
    syms: np.ndarray,
) -> float:
    """MSPD (BOP19), pixels: like :func:`mssd` with the distance between the projections by ``K (3, 3)``."""
    est = _project(transform_points(R_est, t_est, pts), K)
    errs = []
    for S in syms:
        gt = _project(transform_points(R_gt @ S[:3, :3], R_gt @ S[:3, 3] + t_gt, pts), K)
        errs.append(np.linalg.norm(est - gt, axis=1).max())
    return float(min(errs))


def _project(x: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels ``(..., P, 2)`` of camera points ``(..., P, 3)`` by ``K (..., 3, 3)`` (no clamping, as BOP)."""
    uvw = x @ np.swapaxes(np.asarray(K, dtype=np.float64), -1, -2)
    return uvw[..., :2] / uvw[..., 2:3]


# --------------------------------------------------------------------------------------------------
# Scores over many errors.
# --------------------------------------------------------------------------------------------------


def share_below(errors: np.ndarray | Sequence[float], threshold: float | np.ndarray) -> float:
    """Fraction of ``errors (n,)`` strictly below ``threshold`` (scalar or ``(n,)``); inf/NaN fail; 0 if n = 0."""
    e = np.asarray(errors, dtype=np.float64)
    if e.size == 0:
        return 0.0
    with np.errstate(invalid="ignore"):
        return float(np.mean(e < threshold))


def linemod_accuracy(
    errors: np.ndarray | Sequence[float], diameter: float, fraction: float = LINEMOD_DIAMETER_FRACTION
) -> float:
    """LineMOD accuracy: share of ADD(-S) errors (metres) strictly below ``fraction × diameter`` (metres)."""
    return share_below(errors, fraction * diameter)


def under_2cm(errors: np.ndarray | Sequence[float], threshold: float = UNDER_2CM_M) -> float:
    """Share of errors (metres) strictly below 2 cm (MATLAB ``numel(d(d < 0.02)) / n``)."""
    return share_below(errors, threshold)


def vocap(errors: np.ndarray | Sequence[float], max_threshold: float = YCBV_MAX_THRESHOLD_M) -> float:
    """Area under the accuracy–threshold curve, exactly as the YCB-Video MATLAB toolbox's ``VOCap``.

    Errors in metres (inf = missing estimate). The MATLAB steps: errors ``> max_threshold`` become inf;
    sort; accuracy of the k-th = k / n; keep the finite ones; ``mrec = [0; d; max]``,
    ``mpre = [0; acc; acc(end)]`` made non-decreasing; sum ``(mrec(i) − mrec(i−1)) · mpre(i)`` over the
    points where ``mrec`` changes; normalise by ``max_threshold``. No threshold grid. Returns a fraction
    in [0, 1]; 0 when every estimate fails (where MATLAB errors out or returns 0).
    """
    d = np.asarray(errors, dtype=np.float64).ravel()
    n = d.size
    if n == 0:
        return 0.0
    d = np.where(np.isnan(d) | (d > max_threshold), np.inf, d)
    d = np.sort(d)
    acc = np.arange(1, n + 1, dtype=np.float64) / n
    finite = np.isfinite(d)
    rec, prec = d[finite], acc[finite]
    if rec.size == 0:
        return 0.0
    mrec = np.concatenate(([0.0], rec, [max_threshold]))
    mpre = np.maximum.accumulate(np.concatenate(([0.0], prec, [prec[-1]])))
    i = np.nonzero(mrec[1:] != mrec[:-1])[0] + 1
    return float(np.sum((mrec[i] - mrec[i - 1]) * mpre[i]) / max_threshold)


def accuracy_threshold_curve(
    errors: np.ndarray | Sequence[float], max_threshold: float = YCBV_MAX_THRESHOLD_M
) -> tuple[np.ndarray, np.ndarray]:
    """The step curve whose area :func:`vocap` computes, for plotting.

    Returns ``(thresholds (m,), accuracy (m,))`` in metres / fractions, to be drawn with
    ``step(where="pre")`` (the accuracy at ``thresholds[i]`` holds on ``(thresholds[i-1], thresholds[i]]``,
    MATLAB's convention), starting at (0, 0) and ending at ``max_threshold``.
    """
    d = np.asarray(errors, dtype=np.float64).ravel()
    n = d.size
    if n == 0:
        return np.array([0.0, max_threshold]), np.array([0.0, 0.0])
    d = np.sort(np.where(np.isnan(d) | (d > max_threshold), np.inf, d))
    acc = np.arange(1, n + 1, dtype=np.float64) / n
    finite = np.isfinite(d)
    last = acc[finite][-1] if finite.any() else 0.0
    return (
        np.concatenate(([0.0], d[finite], [max_threshold])),
        np.concatenate(([0.0], acc[finite], [last])),
    )


def bop_thresholds(diameter: float, image_width: float) -> tuple[np.ndarray, np.ndarray]:
    """BOP19 correctness thresholds: MSSD ``(10,)`` in metres (0.05…0.5 × diameter, metres) and MSPD
    ``(10,)`` in pixels (5…50 px × image_width / 640)."""
    mssd_th = np.asarray(BOP_MSSD_DIAMETER_FRACTIONS) * float(diameter)
    mspd_th = np.asarray(BOP_MSPD_PX) * (float(image_width) / BOP_REFERENCE_WIDTH_PX)
    return mssd_th, mspd_th


# --------------------------------------------------------------------------------------------------
# Batched errors for many estimates of one object.
# --------------------------------------------------------------------------------------------------


def _as_batch(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    t = np.asarray(t, dtype=np.float64).reshape(-1, 3)
    if len(R) != len(t):
        raise ValueError(f"{len(R)} rotations but {len(t)} translations")
    return R, t


def rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray) -> np.ndarray:
    """Rotation error ``(N,)`` in degrees: the angle of ``R̂ Rᵀ`` for N pairs ``(N, 3, 3)`` (the BOP toolkit's
    ``re``; not symmetry-aware: a symmetric object's equivalent pose can be far off by this measure)."""
    R_est, R_gt = (np.asarray(R, dtype=np.float64).reshape(-1, 3, 3) for R in (R_est, R_gt))
    D = R_est @ np.swapaxes(R_gt, -1, -2)
    # atan2(2 sin θ, 2 cos θ): exact near 0° and 180°, where arccos of the trace loses half the digits
    axis = np.stack([D[:, 2, 1] - D[:, 1, 2], D[:, 0, 2] - D[:, 2, 0], D[:, 1, 0] - D[:, 0, 1]], 1)  # 2 sin θ · n
    sin2 = np.linalg.norm(axis, axis=1)
    return np.degrees(np.arctan2(sin2, np.trace(D, axis1=1, axis2=2) - 1.0))


def translation_error(t_est: np.ndarray, t_gt: np.ndarray) -> np.ndarray:
    """Translation error ``(N,)``: ``‖t̂ − t‖`` for N pairs ``(N, 3)``, in the translations' unit (the BOP
    toolkit's ``te``; metres here)."""
    d = np.asarray(t_est, dtype=np.float64).reshape(-1, 3) - np.asarray(t_gt, dtype=np.float64).reshape(-1, 3)
    return np.sqrt(np.einsum("nk,nk->n", d, d))


def add_batch(
    R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray, pts: np.ndarray
) -> np.ndarray:
    """ADD ``(N,)`` in metres for N pose pairs (R ``(N, 3, 3)``, t ``(N, 3)`` metres) and points ``(P, 3)``.

    Uses ``R x + t − (R̂ x + t̂) = (R − R̂) x + (t − t̂)``: one matrix product per block of poses.
    """
    R_est, t_est = _as_batch(R_est, t_est)
    R_gt, t_gt = _as_batch(R_gt, t_gt)
    pts = np.asarray(pts, dtype=np.float64)
    dR, dt = R_gt - R_est, t_gt - t_est
    out = np.empty(len(dR))
    block = max(1, _BLOCK_POINTS // max(1, len(pts)))
    for s in range(0, len(dR), block):
        diff = pts @ np.swapaxes(dR[s : s + block], -1, -2) + dt[s : s + block, None, :]
        out[s : s + block] = np.sqrt(np.einsum("npk,npk->np", diff, diff)).mean(axis=1)
    return out


def adds_batch(
    R_est: np.ndarray,
    t_est: np.ndarray,
    R_gt: np.ndarray,
    t_gt: np.ndarray,
    pts: np.ndarray,
    reverse: bool = False,
    tree: cKDTree | None = None,
    workers: int = -1,
) -> np.ndarray:
    """ADD-S ``(N,)`` in metres for N pose pairs, exact, one KD-tree per object.

    Instead of a tree over the estimated points of each pose, the ground-truth points are brought into
    the model frame of the estimate, ``x' = R̂⁻¹ (R x + t − t̂)``, and queried against a single tree
    over the model points: for a rotation R̂, ``‖R̂ x_j + t̂ − (R x + t)‖ = ‖x_j − x'‖``. ``reverse=True``
    (DenseFusion direction) maps the estimated points into the ground-truth model frame instead. For an
    R̂ that is orthonormal only up to ε the distances are within a relative ε of the direct ones.

    Args:
        R_est, t_est, R_gt, t_gt: poses, ``(N, 3, 3)`` / ``(N, 3)`` metres.
        pts: model points ``(P, 3)`` metres.
        tree: a ``cKDTree`` over ``pts`` to reuse across calls (built when ``None``).
        workers: threads for the tree queries (``-1`` = all cores), per call.
    """
    R_est, t_est = _as_batch(R_est, t_est)
    R_gt, t_gt = _as_batch(R_gt, t_gt)
    pts = np.asarray(pts, dtype=np.float64)
    tree = cKDTree(pts, leafsize=KDTREE_LEAFSIZE) if tree is None else tree
    if reverse:
        R_src, t_src, R_ref, t_ref = R_est, t_est, R_gt, t_gt
    else:
        R_src, t_src, R_ref, t_ref = R_gt, t_gt, R_est, t_est
    # x' = R_ref⁻¹ (R_src x + t_src − t_ref) = (R_ref⁻¹ R_src) x + R_ref⁻¹ (t_src − t_ref)
    inv = np.linalg.inv(R_ref)
    A = inv @ R_src
    b = np.einsum("nij,nj->ni", inv, t_src - t_ref)
    out = np.empty(len(A))
    block = max(1, _BLOCK_POINTS // max(1, len(pts)))
    for s in range(0, len(A), block):
        q = pts @ np.swapaxes(A[s : s + block], -1, -2) + b[s : s + block, None, :]
        dist, _ = tree.query(q.reshape(-1, 3), k=1, workers=workers)
        out[s : s + block] = dist.reshape(len(q), len(pts)).mean(axis=1)
    return out


def hull_indices(pts: np.ndarray) -> np.ndarray:
    """Indices of the model points ``(P, 3)`` that are vertices of their convex hull (all if degenerate)."""
    pts = np.asarray(pts, dtype=np.float64)
    if len(pts) < 5:
        return np.arange(len(pts))
    try:
        return np.sort(ConvexHull(pts).vertices)
    except (QhullError, ValueError):
        return np.arange(len(pts))


def hull_points(pts: np.ndarray) -> np.ndarray:
    """The model points ``(H, 3)`` that are vertices of their convex hull (all points if degenerate).

    The maximum over points of ``‖A x + b‖`` (a convex function of x) is reached at a hull vertex, so
    MSSD over these is exactly MSSD over all points, several times faster.
    """
    pts = np.asarray(pts, dtype=np.float64)
    return pts[hull_indices(pts)]


def mssd_batch(
    R_est: np.ndarray,
    t_est: np.ndarray,
    R_gt: np.ndarray,
    t_gt: np.ndarray,
    pts: np.ndarray,
    syms: np.ndarray,
    convex_hull: bool = True,
) -> np.ndarray:
    """MSSD ``(N,)`` in metres for N pose pairs; ``syms (S, 4, 4)`` with the identity; points ``(P, 3)``.

    Exact. With ``convex_hull=True`` only the hull vertices are used (see :func:`hull_points`); with many
    symmetries the same branch and bound as :func:`mspd_batch` skips the hopeless ones.
    """
    R_est, t_est = _as_batch(R_est, t_est)
    R_gt, t_gt = _as_batch(R_gt, t_gt)
    pts = hull_points(pts) if convex_hull else np.asarray(pts, dtype=np.float64)
    syms = np.asarray(syms, dtype=np.float64).reshape(-1, 4, 4)
    if len(syms) > _BNB_MIN_SYMS:
        sub = _bound_subset(pts)
        return np.array([_bnb(_mssd_full, (R_est[i], t_est[i], R_gt[i], t_gt[i]), pts, sub, syms)
                         for i in range(len(R_est))])
    return _mssd_full(R_est, t_est, R_gt, t_gt, pts, syms).min(axis=1)


def _mssd_full(
    R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray, pts: np.ndarray, syms: np.ndarray
) -> np.ndarray:
    """Per pose and symmetry the max surface distance ``(N, S)`` metres over ``pts``."""
    Rs, ts = syms[:, :3, :3], syms[:, :3, 3]
    out = np.empty((len(R_est), len(syms)))
    block = max(1, _BLOCK_POINTS // (len(syms) * len(pts)))
    for s in range(0, len(R_est), block):
        sl = slice(s, s + block)
        # (R̂ − R_gt Rs) x + (t̂ − R_gt ts − t_gt): shapes (n, S, 3, 3) and (n, S, 3)
        A = R_est[sl, None] - R_gt[sl, None] @ Rs[None]
        b = t_est[sl, None] - (R_gt[sl, None] @ ts[None, :, :, None])[..., 0] - t_gt[sl, None]
        diff = pts @ np.swapaxes(A, -1, -2) + b[:, :, None, :]  # (n, S, P, 3), batched BLAS
        out[sl] = np.sqrt(np.einsum("nspk,nspk->nsp", diff, diff)).max(axis=2)
    return out


def mspd_batch(
    R_est: np.ndarray,
    t_est: np.ndarray,
    R_gt: np.ndarray,
    t_gt: np.ndarray,
    K: np.ndarray,
    pts: np.ndarray,
    syms: np.ndarray,
) -> np.ndarray:
    """MSPD ``(N,)`` in pixels for N pose pairs with intrinsics ``K (N, 3, 3)`` (or one ``(3, 3)``).

    Exact. With many symmetries (discretised continuous ones: 315 or more) a branch and bound avoids
    projecting all points for every symmetry: the maximum over a subset of the points (hull vertices)
    is a lower bound of each symmetry's error; symmetries are evaluated in full in increasing bound
    order until the next bound is no better than the best full error found.
    """
    R_est, t_est = _as_batch(R_est, t_est)
    R_gt, t_gt = _as_batch(R_gt, t_gt)
    K = np.broadcast_to(np.asarray(K, dtype=np.float64), (len(R_est), 3, 3))
    pts = np.asarray(pts, dtype=np.float64)
    syms = np.asarray(syms, dtype=np.float64).reshape(-1, 4, 4)
    if len(syms) > _BNB_MIN_SYMS:
        sub = _bound_subset(pts)
        return np.array([_bnb(_mspd_full, (R_est[i], t_est[i], R_gt[i], t_gt[i], K[i]), pts, sub, syms)
                         for i in range(len(R_est))])
    return _mspd_full(R_est, t_est, R_gt, t_gt, K, pts, syms).min(axis=1)


def _mspd_full(
    R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray, K: np.ndarray, pts: np.ndarray,
    syms: np.ndarray,
) -> np.ndarray:
    """Per pose and symmetry the max projection distance ``(N, S)`` pixels (poses batched, all points)."""
    out = np.empty((len(R_est), len(syms)))
    block = max(1, _BLOCK_POINTS // (len(syms) * len(pts)))
    for s in range(0, len(R_est), block):
        sl = slice(s, s + block)
        est = _project(transform_points(R_est[sl], t_est[sl], pts), K[sl])  # (n, P, 2)
        R_sym = R_gt[sl, None] @ syms[None, :, :3, :3]  # (n, S, 3, 3)
        t_sym = (R_gt[sl, None] @ syms[None, :, :3, 3, None])[..., 0] + t_gt[sl, None]
        gt = _project(transform_points(R_sym, t_sym, pts), K[sl, None])  # (n, S, P, 2)
        diff = gt - est[:, None]
        out[sl] = np.sqrt(np.einsum("nspk,nspk->nsp", diff, diff)).max(axis=2)
    return out


def _bound_subset(pts: np.ndarray) -> np.ndarray:
    """At most :data:`_BNB_SUBSET` points spread over the hull vertices: the extreme points give tight
    lower bounds (any subset gives a valid one)."""
    hull = hull_indices(pts)
    return pts[hull[np.linspace(0, len(hull) - 1, min(len(hull), _BNB_SUBSET)).astype(int)]]


def _bnb(full, pose: tuple[np.ndarray, ...], pts: np.ndarray, sub: np.ndarray, syms: np.ndarray) -> float:
    """``min over symmetries of max over pts`` for one pose pair, exactly, by branch and bound.

    ``full(*batched_pose, points, syms) -> (1, S)`` is the per-symmetry max error; its value over the
    subset ``sub`` is a lower bound of its value over ``pts``. Symmetries are evaluated in full in
    increasing bound order until the next bound is no better than the best full error found: a
    symmetry whose bound is at least that cannot improve on it.
    """
    batched = tuple(a[None] for a in pose)
    bound = full(*batched, sub, syms)[0]
    order = np.argsort(bound, kind="stable")
    best = np.inf
    for s in range(0, len(order), _BNB_STEP):
        cand = order[s : s + _BNB_STEP]
        if bound[cand[0]] >= best:
            break
        best = min(best, float(full(*batched, pts, syms[cand])[0].min()))
    return best
