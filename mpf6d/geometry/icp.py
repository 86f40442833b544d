"""Depth refinement of estimated poses: trimmed point-to-point or point-to-plane ICP, batched in torch.

The nearest model points come from SciPy's k-d trees on the CPU (one per instance, built once per
call, searched only up to the iteration's pair threshold, the instances on the torch threads) and from
``torch.cdist`` on other devices, a few instances at a time so that no ``(I, N, M)`` distance matrix
outgrows :data:`CDIST_BYTES` (16 starts of 36 objects with 512 observed and 2,000 model points would be
4.7 GB in float64 at once): the same pairs kept, the k-d tree ~10× faster at the validation's sizes
(512 observed points, 2,000 model points, 40 iterations).

Not part of MPF6D (the paper refines with its learnt :class:`~mpf6d.models.refiner.PoseRefiner`): the
classic post-refinement of RGB-D pipelines (PoseCNN + ICP, DenseFusion's comparison), off by default
(``model.icp_iters = 0``) and run by inference after the network when asked.

Each instance's observed cloud (the depth points under its mask, camera frame) is registered to its
object's model points: every observed point is matched to its nearest model point (observed → model,
so that a partial view of the surface still finds its correspondences), pairs farther apart than a
threshold — shrinking linearly over the iterations, so the first ones can pull a pose from a few
centimetres — or beyond the ``trim`` quantile of the instance's distances (background under a dilated
mask, occluders) are dropped, and the pose becomes the least-squares rigid fit of the kept pairs
(Kabsch / Umeyama without scale) or, with the model points' normals (``model.icp_metric = "plane"``),
one Gauss–Newton step towards the tangent planes at their model points (point to plane, Chen & Medioni).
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
#: what an ICP iteration minimises (:func:`icp_refine`'s ``model_normals``): point-to-point or point-to-plane
ICP_METRICS = ("point", "plane")
#: bytes of one ``torch.cdist`` distance matrix at most (off the CPU): the instances are searched in chunks
#: of this size — the GPU's memory for ICP stays bounded whatever the number of starts and objects
CDIST_BYTES = 256 * 2**20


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
    rows = _class_rows(points, max_points)
    return _stack_rows(rows), torch.tensor([len(r) > 0 for r in rows])


def class_normal_table(points: Sequence[np.ndarray | None], max_points: int = MAX_MODEL_POINTS) -> Tensor:
    """The unit normals ``(C+1, P, 3)`` float32 of :func:`class_point_table`'s points, row for row (for
    point-to-plane ICP): :func:`point_normals` of each class's own points, before they are repeated to
    the longest list (so that the repeats do not crowd the neighbourhoods). Unknown classes: zero."""
    rows = [point_normals(torch.from_numpy(r)[None])[0].numpy() if len(r) else r
            for r in _class_rows(points, max_points)]
    return _stack_rows(rows)


def _class_rows(points: Sequence[np.ndarray | None], max_points: int) -> list[np.ndarray]:
    """Row 0 (background) empty, then each class's points ``(P_k, 3)`` float64, evenly subsampled to
    ``max_points``."""
    rows = [np.zeros((0, 3))] + [np.zeros((0, 3)) if p is None else np.asarray(p, np.float64).reshape(-1, 3)
                                 for p in points]
    return [r[np.linspace(0, len(r) - 1, max_points).round().astype(int)] if len(r) > max_points else r
            for r in rows]


def _stack_rows(rows: list[np.ndarray]) -> Tensor:
    """``(C+1, P, 3)`` float32: each row repeated cyclically to the longest P, empty rows zero."""
    P = max(1, max(len(r) for r in rows))
    return torch.from_numpy(np.stack([np.resize(r, (P, 3)) if len(r) else np.zeros((P, 3)) for r in rows])).float()


class NearestModelPoints:
    """Nearest neighbours of observed points among each instance's model points.

    Args:
        model_points: ``(I, M, 3)`` metres, object frame. On the CPU a k-d tree is built per instance
            and the instances' queries run on ``torch.get_num_threads()`` threads (SciPy releases the
            GIL; :meth:`close`, or a ``with`` block, ends them); on other devices each query is a
            ``torch.cdist`` over chunks of instances whose matrices stay under ``cdist_bytes``.
        use_trees: search with k-d trees (default: on the CPU only); False takes the cdist path anywhere.
        cdist_bytes: the cdist path's bound on one distance matrix, bytes (at least one instance a chunk).

    ``__call__(points (I, N, 3), beyond=None)`` → distances ``(I, N)`` (metres, the points' dtype) and
    indices ``(I, N)`` int64 into M. With ``beyond`` (metres), a point whose nearest model point is
    ``beyond`` or farther may get ``beyond`` as its distance and any index: the k-d tree stops looking
    there (ICP drops such pairs anyway, so its result is the same, faster).
    """

    def __init__(self, model_points: Tensor, use_trees: bool | None = None, cdist_bytes: int = CDIST_BYTES) -> None:
        self.model_points = model_points
        self.cdist_bytes = cdist_bytes
        if use_trees is None:
            use_trees = model_points.device.type == "cpu"
        self.trees = [cKDTree(x) for x in model_points.detach().cpu().double().numpy()] if use_trees else None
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
            return self._cdist(points)
        bound = np.inf if beyond is None else float(beyond)

        def query(args: tuple[cKDTree, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
            tree, p = args
            d, i = tree.query(p, distance_upper_bound=bound)
            far = ~np.isfinite(d)  # nothing within the bound: SciPy's inf and index n
            return np.where(far, bound, d), np.where(far, 0, i)

        jobs = list(zip(self.trees, points.detach().cpu().double().numpy()))
        found = list(self._pool.map(query, jobs)) if self._pool is not None else [query(j) for j in jobs]
        dist = torch.from_numpy(np.stack([d for d, _ in found])).to(points.device, points.dtype)
        idx = torch.from_numpy(np.stack([i for _, i in found]).astype(np.int64, copy=False)).to(points.device)
        return dist, idx

    def _cdist(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """Exhaustive search, ``(I, N, 3)`` → ``(I, N)`` distances and indices, in chunks of instances."""
        X = self.model_points.to(points.dtype)
        instances, n, m = points.shape[0], points.shape[1], X.shape[1]
        step = max(1, self.cdist_bytes // max(1, n * m * points.element_size()))
        found = [torch.cdist(points[i:i + step], X[i:i + step]).min(dim=2) for i in range(0, instances, step)]
        if len(found) == 1:
            return found[0]
        return torch.cat([d for d, _ in found]), torch.cat([i for _, i in found])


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


def point_normals(points: Tensor, neighbours: int = 16) -> Tensor:
    """Unit normals ``(I, M, 3)`` of point clouds ``(I, M, 3)`` (any unit): each point's the direction of
    least spread of its ``neighbours`` nearest points (itself included; local PCA), sign arbitrary —
    what point-to-plane ICP needs of an evenly spread sample of a surface (a point repeated in the cloud
    fills several places of a neighbourhood, so give each point once)."""
    k = min(neighbours, points.shape[1])
    out = []
    for x in points.double():  # one (M, M) matrix at a time: 2,000 points are 32 MB
        near = x[torch.cdist(x, x).topk(k, dim=1, largest=False).indices]  # (M, k, 3)
        centred = near - near.mean(dim=1, keepdim=True)
        out.append(torch.linalg.eigh(centred.transpose(1, 2) @ centred).eigenvectors[..., 0])
    return torch.stack(out).to(points.dtype) if out else points.new_zeros(points.shape)


def plane_fit(local: Tensor, matched: Tensor, normals: Tensor, weight: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """One Gauss–Newton step of point-to-plane registration, object frame: the small rigid motion
    (δR, τ) with δR·local + τ closest to the planes through ``matched`` with ``normals``.

    Args:
        local, matched, normals: ``(I, N, 3)`` observed points in the object frame, their model points
            and the model points' unit normals; weight ``(I, N)`` ≥ 0.
    Returns:
        δR ``(I, 3, 3)``, τ ``(I, 3)`` (the points' unit) and ``(I,)`` bool, whether the step is
        determined (six or more pairs; the rank is not checked). A direction the planes leave exactly
        free (the rotation about one flat patch's normal, a slide along it) gets no motion (a tiny damping
        keeps the solve regular); a weakly constrained one is not regularised and may move with the noise.
    """
    w = weight.to(local.dtype)
    total = w.sum(dim=1).clamp_min(1e-12)
    centre = (w.unsqueeze(-1) * local).sum(dim=1) / total[:, None]  # rotate about the kept points' centre
    p = local - centre[:, None]
    J = torch.cat([torch.linalg.cross(p, normals, dim=-1), normals], dim=-1)  # (I, N, 6): d residual / (ω, δt)
    r = ((local - matched) * normals).sum(-1)  # (I, N) signed distances to the planes
    A = (J * w.unsqueeze(-1)).transpose(1, 2) @ J  # (I, 6, 6)
    b = ((J * (w * r).unsqueeze(-1)).sum(dim=1)).unsqueeze(-1)  # (I, 6, 1)
    damping = 1e-6 * A.diagonal(dim1=1, dim2=2).sum(-1).clamp_min(1e-12) / 6
    x = -torch.linalg.solve(A + damping[:, None, None] * torch.eye(6, dtype=A.dtype, device=A.device), b)[..., 0]
    omega, shift = x[:, :3], x[:, 3:]
    zero = torch.zeros_like(omega[:, 0])
    skew = torch.stack([zero, -omega[:, 2], omega[:, 1], omega[:, 2], zero, -omega[:, 0],
                        -omega[:, 1], omega[:, 0], zero], -1).view(-1, 3, 3)
    dR = torch.linalg.matrix_exp(skew)
    tau = centre - (dR @ centre.unsqueeze(-1)).squeeze(-1) + shift
    return dR, tau, (weight > 0).sum(dim=1) >= 6


def icp_refine(points: Tensor, model_points: Tensor, R: Tensor, t: Tensor, iters: int,
               max_distance: tuple[float, float] = (0.05, 0.005), trim: float = 0.9,
               active: Tensor | None = None, model_normals: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Refine poses (object → camera) by trimmed ICP of observed clouds to model points (point to point,
    or point to plane with ``model_normals``).

    Args:
        points: ``(I, N, 3)`` observed points, camera frame, metres (e.g. the crops' sampled cloud;
            repeated points only weigh more).
        model_points: ``(I, M, 3)`` each instance's object points, object frame, metres.
        R, t: ``(I, 3, 3)``, ``(I, 3)`` metres: the starting poses.
        iters: ICP iterations (0: the poses are returned as given; with 1, its threshold is the first).
        max_distance: (first, last) iteration's pair threshold in metres, linear in between.
        trim: share of each instance's pairs kept, the closest (1: all under the threshold).
        active: ``(I,)`` bool, the instances to refine (default all); the others keep their pose.
        model_normals: ``(I, M, 3)`` unit normals of the model points (:func:`point_normals`): each
            iteration then minimises the kept pairs' point-to-plane distances (one Gauss–Newton step,
            :func:`plane_fit`) instead of their point-to-point ones; None: point to point.

    Returns:
        refined R ``(I, 3, 3)``, t ``(I, 3)`` (same dtype as ``R`` / ``t``). An iteration that keeps fewer
        than three pairs of an instance (six for point to plane), or pairs whose fit is degenerate (one
        point repeated, points on a line: a mask with one or two depth pixels), leaves its pose as it was.
    """
    if iters < 0:
        raise ValueError(f"iters must be ≥ 0, got {iters}")
    if not 0 < trim <= 1:
        raise ValueError(f"trim must be in (0, 1], got {trim}")
    if iters == 0 or points.shape[0] == 0:
        return R, t
    dtype = R.dtype
    P, X = points.double(), model_points.double()
    Nx = None if model_normals is None else model_normals.double()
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
            pick = idx.unsqueeze(-1).expand(-1, -1, 3)
            matched = X.gather(1, pick)
            if Nx is None:
                Rn, tn, determined = rigid_fit(matched, P, keep)
            else:  # local' = δR·local + τ, i.e. R' = R·δRᵀ, t' = t − R·δRᵀ·τ
                dR, tau, determined = plane_fit(local, matched, Nx.gather(1, pick), keep)
                Rn = Rk @ dR.transpose(1, 2)
                tn = tk - (Rn @ tau.unsqueeze(-1)).squeeze(-1)
            ok = on & (keep.sum(dim=1) >= MIN_PAIRS) & determined
            Rk = torch.where(ok[:, None, None], Rn, Rk)
            tk = torch.where(ok[:, None], tn, tk)
    return Rk.to(dtype), tk.to(t.dtype)
