"""Depth refinement of estimated poses: trimmed point-to-point ICP, batched in torch.

The nearest model points come from SciPy's k-d trees on the CPU (one per instance, built once per
call, searched only up to the iteration's pair threshold, the instances on the torch threads) and from
``torch.cdist`` on other devices (an ``(I, N, M)`` matrix an iteration: 16 starts of 36 objects with 512
observed and 2,000 model points are 4.7 GB in float64): the same pairs kept, the k-d tree ~10× faster
at the validation's sizes (512 observed points, 2,000 model points, 40 iterations).

Not part of MPF6D (the paper refines with its learnt :class:`~mpf6d.models.refiner.PoseRefiner`): the
classic post-refinement of RGB-D pipelines (PoseCNN + ICP, DenseFusion's comparison), off by default
(``model.icp_iters = 0``) and run by inference after the network when asked.

Each instance's observed cloud (the depth points under its mask, camera frame) is registered to its
object's model points: every observed point is matched to its nearest model point (observed → model,
so that a partial view of the surface still finds its correspondences), pairs farther apart than a
threshold — shrinking linearly over the iterations, so the first ones can pull a pose from a few
centimetres — or beyond the ``trim`` quantile of the instance's distances (background under a dilated
mask, occluders) are dropped, and the pose becomes the least-squares rigid fit of the kept pairs
(Kabsch / Umeyama without scale).
"""
from __future__ import annotations

from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

MIN_PAIRS = 3  # a rigid fit needs three non-collinear pairs; fewer kept: the pose stays
#: a fit whose cross-covariance has a second singular value below this share of the first is degenerate
#: (the kept points are one point, repeated, or on a line: the rotation about it is free); the pose stays
DEGENERATE = 1e-6
#: model points per class at most (evenly strided): bounds the (I, N, M) distance matrix of each iteration
MAX_MODEL_POINTS = 2000


def class_point_table(points: Sequence[np.ndarray | None], max_points: int = MAX_MODEL_POINTS
                      ) -> tuple[Tensor, Tensor]:
    """Model points per class for :func:`icp_refine`, indexed by class (0 = background).

    Args:
        points: C arrays ``(P_k, 3)`` metres, class k+1's model points (None or empty: unknown).
        max_points: a longer list is subsampled evenly to this many (a mesh's every vertex).
    Returns:
        ``(C+1, P, 3)`` float32 (each list repeated cyclically to the longest P; row 0 and unknown classes
        zero) and ``(C+1,)`` bool, the classes whose points are known.
    """
    rows = [np.zeros((0, 3))] + [np.zeros((0, 3)) if p is None else np.asarray(p, np.float64).reshape(-1, 3)
                                 for p in points]
    rows = [r[np.linspace(0, len(r) - 1, max_points).round().astype(int)] if len(r) > max_points else r
            for r in rows]
    P = max(1, max(len(r) for r in rows))
    table = np.stack([np.resize(r, (P, 3)) if len(r) else np.zeros((P, 3)) for r in rows])
    return torch.from_numpy(table).float(), torch.tensor([len(r) > 0 for r in rows])


class NearestModelPoints:
    """Nearest neighbours of observed points among each instance's model points.

    Args:
        model_points: ``(I, M, 3)`` metres, object frame. On the CPU a k-d tree is built per instance
            and the instances' queries run on ``torch.get_num_threads()`` threads (SciPy releases the
            GIL; :meth:`close`, or a ``with`` block, ends them); on other devices each query is a
            ``torch.cdist``.

    ``__call__(points (I, N, 3), beyond=None)`` → distances ``(I, N)`` (metres, the points' dtype) and
    indices ``(I, N)`` int64 into M. With ``beyond`` (metres), a point whose nearest model point is
    ``beyond`` or farther may get ``beyond`` as its distance and any index: the k-d tree stops looking
    there (ICP drops such pairs anyway, so its result is the same, faster).
    """

    def __init__(self, model_points: Tensor) -> None:
        self.model_points = model_points
        self.trees = ([cKDTree(x) for x in model_points.detach().double().numpy()]
                      if model_points.device.type == "cpu" else None)
        threads = min(torch.get_num_threads(), len(self.trees or ()))
        self._pool = ThreadPoolExecutor(threads) if threads > 1 else None

    def close(self) -> None:
        """End the search threads (the object still answers, on the calling thread)."""
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    def __enter__(self) -> "NearestModelPoints":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __call__(self, points: Tensor, beyond: float | None = None) -> tuple[Tensor, Tensor]:
        if self.trees is None:
            return torch.cdist(points, self.model_points.to(points.dtype)).min(dim=2)
        bound = np.inf if beyond is None else float(beyond)

        def query(args: tuple[cKDTree, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
            tree, p = args
            d, i = tree.query(p, distance_upper_bound=bound)
            far = ~np.isfinite(d)  # nothing within the bound: SciPy's inf and index n
            return np.where(far, bound, d), np.where(far, 0, i)

        jobs = list(zip(self.trees, points.detach().double().numpy()))
        found = list(self._pool.map(query, jobs)) if self._pool is not None else [query(j) for j in jobs]
        dist = torch.from_numpy(np.stack([d for d, _ in found])).to(points.dtype)
        idx = torch.from_numpy(np.stack([i for _, i in found]).astype(np.int64, copy=False))
        return dist, idx


def rigid_fit(src: Tensor, dst: Tensor, weight: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Weighted least-squares rigid transform (R, t) with R·src + t ≈ dst (Kabsch, no scale).

    Args:
        src, dst: ``(I, N, 3)`` paired points; weight ``(I, N)`` ≥ 0 (0 leaves a pair out).
    Returns:
        R ``(I, 3, 3)`` proper rotations, t ``(I, 3)`` in the points' unit, and ``(I,)`` bool: whether
        the fit is determined (the weighted source points are not one point or a line, see
        :data:`DEGENERATE`; otherwise R is arbitrary about the free axis).
    """
    w = weight.to(src.dtype).unsqueeze(-1)
    total = w.sum(dim=1).clamp_min(1e-12)
    cs, cd = (w * src).sum(dim=1) / total, (w * dst).sum(dim=1) / total
    H = ((src - cs[:, None]) * w).transpose(1, 2) @ (dst - cd[:, None])  # (I, 3, 3)
    U, S, Vh = torch.linalg.svd(H)
    determined = S[:, 1] > DEGENERATE * S[:, 0].clamp_min(1e-30)
    V = Vh.transpose(1, 2)
    d = torch.sign(torch.linalg.det(V @ U.transpose(1, 2)))
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), torch.where(d == 0, 1.0, d)], -1))
    R = V @ D @ U.transpose(1, 2)
    return R, cd - (R @ cs.unsqueeze(-1)).squeeze(-1), determined


def icp_refine(points: Tensor, model_points: Tensor, R: Tensor, t: Tensor, iters: int,
               max_distance: tuple[float, float] = (0.05, 0.005), trim: float = 0.9,
               active: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Refine poses (object → camera) by trimmed point-to-point ICP of observed clouds to model points.

    Args:
        points: ``(I, N, 3)`` observed points, camera frame, metres (e.g. the crops' sampled cloud;
            repeated points only weigh more).
        model_points: ``(I, M, 3)`` each instance's object points, object frame, metres.
        R, t: ``(I, 3, 3)``, ``(I, 3)`` metres: the starting poses.
        iters: ICP iterations (0: the poses are returned as given; with 1, its threshold is the first).
        max_distance: (first, last) iteration's pair threshold in metres, linear in between.
        trim: share of each instance's pairs kept, the closest (1: all under the threshold).
        active: ``(I,)`` bool, the instances to refine (default all); the others keep their pose.

    Returns:
        refined R ``(I, 3, 3)``, t ``(I, 3)`` (same dtype as ``R`` / ``t``). An iteration that keeps fewer
        than three pairs of an instance, or pairs whose fit is degenerate (one point repeated, points on
        a line: a mask with one or two depth pixels), leaves its pose as it was.
    """
    if iters < 0:
        raise ValueError(f"iters must be ≥ 0, got {iters}")
    if not 0 < trim <= 1:
        raise ValueError(f"trim must be in (0, 1], got {trim}")
    if iters == 0 or points.shape[0] == 0:
        return R, t
    dtype = R.dtype
    P, X = points.double(), model_points.double()
    Rk, tk = R.double().clone(), t.double().clone()
    on = torch.ones(P.shape[0], dtype=torch.bool, device=P.device) if active is None else active.bool()
    first, last = max_distance
    with NearestModelPoints(X) as nearest:
        for k in range(iters):
            local = (P - tk[:, None, :]) @ Rk  # Rᵀ (x − t): the cloud in the object frame
            threshold = first + (last - first) * (k / (iters - 1) if iters > 1 else 0.0)
            # (I, N): nearest model point of each observed one; those at the threshold or beyond are dropped
            # below whatever their distance, and the trim's quantile keeps the same pairs with it capped there
            dist, idx = nearest(local, beyond=threshold)
            keep = dist < threshold
            if trim < 1:
                keep &= dist <= torch.quantile(dist, trim, dim=1, keepdim=True)
            matched = X.gather(1, idx.unsqueeze(-1).expand(-1, -1, 3))
            Rn, tn, determined = rigid_fit(matched, P, keep)
            ok = on & (keep.sum(dim=1) >= MIN_PAIRS) & determined
            Rk = torch.where(ok[:, None, None], Rn, Rk)
            tk = torch.where(ok[:, None], tn, tk)
    return Rk.to(dtype), tk.to(t.dtype)
