"""Multi-start depth refinement: ICP from several rotations per object, the result the depth image agrees with.

ICP (:func:`~mpf6d.geometry.icp.icp_refine`) keeps the local minimum it starts in, and most poses it
leaves wrong are rotations tens of degrees off (docs/benchmarks.md, "Depth refinement: what it leaves").
Here each instance is refined from K starts — the network's rotation R composed in the object frame with
each rotation G of a set (R·G, the network's translation), the network's own start (G = I) first — and
the refined pose that the *whole depth image* agrees with best is kept:
:func:`depth_agreement` projects the model points at each refined pose into the frame and counts those
the observed depth confirms (within a tolerance) less those it contradicts (the observed surface lies
behind the model point: free space the model would fill). A point behind the observed surface — under
an occluder, or on the model's own far side — counts neither way, so no z-buffer is needed. The fit of
the masked cloud alone (how ICP scores itself) cannot tell these rotations apart: a partial view fits a
wrong rotation as well as the right one; the free space around the object can.

Not part of MPF6D: an inference option (``model.icp_starts``, off by default) of the classic ICP
post-refinement, in the spirit of the hypothesis verification of RGB-D pose pipelines.
"""
from __future__ import annotations

import functools
import itertools
import math

import torch
from torch import Tensor

from mpf6d.geometry.camera import project_points
from mpf6d.geometry.icp import icp_refine

#: the start sets of ``model.icp_starts``, each with what it holds, for readers of the source and the docs (the
#: CLI's help lists names and sizes: :func:`describe_start_sets`)
START_SET_DESCRIPTIONS = {
    "none": "the network's rotation only",
    "flips": "and 180° about each object axis",
    "turns": "and ±45°, ±90° about each object axis",
    "turns_flips": "the turns and the flips' half turns (many rotations the network leaves wrong are half turns)",
    "cube": "the 24 rotations of the cube (signed axis permutations)",
    "turns_cube": "the turns and the cube's other rotations (its half turns and its turns about the diagonals)",
}
START_SETS = tuple(START_SET_DESCRIPTIONS)


def axis_rotation(axis: int, degrees: float) -> Tensor:
    """``(3, 3)`` float32 rotation by ``degrees`` about object axis 0 / 1 / 2 (x / y / z), right-handed."""
    a = math.radians(degrees)
    c, s = math.cos(a), math.sin(a)
    i, j = (axis + 1) % 3, (axis + 2) % 3  # cyclic: (y, z), (z, x), (x, y); about y, (x, z) turned the other way
    R = torch.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def cube_rotations() -> Tensor:
    """The 24 proper rotations of the cube ``(24, 3, 3)`` float32 (signed axis permutations), the identity first."""
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            M = torch.zeros(3, 3)
            for r, c in enumerate(perm):
                M[r, c] = signs[r]
            if torch.det(M) > 0:
                out.append(M)
    out.sort(key=lambda M: not bool(torch.equal(M, torch.eye(3))))
    return torch.stack(out)


def start_rotations(name: str) -> Tensor:
    """Object-frame rotations ``(K, 3, 3)`` float32 of start set ``name`` (:data:`START_SETS`), the identity first
    (a fresh copy: built once per set, as inference asks for it every frame; sizes: :func:`describe_start_sets`)."""
    return _start_rotations(name).clone()


@functools.lru_cache(maxsize=None)
def _start_rotations(name: str) -> Tensor:
    eye = torch.eye(3)[None]
    if name == "none":
        return eye
    if name == "flips":
        return torch.cat([eye, torch.stack([axis_rotation(a, 180.0) for a in range(3)])])
    if name == "turns":
        # about y -45° before +45° (and -90° before +90°): the order the shipped models were measured with
        # (axis_rotation turned y the other way until 2026-12-22; a tie between starts keeps the earlier)
        return torch.cat([eye, torch.stack([axis_rotation(a, s * d) for a in range(3) for d in (45.0, 90.0)
                                            for s in ((-1, 1) if a == 1 else (1, -1))])])
    if name == "turns_flips":  # the turns first: a tie between two starts keeps the earlier, as under "turns"
        return torch.cat([_start_rotations("turns"), _start_rotations("flips")[1:]])
    if name == "cube":
        return cube_rotations()
    if name == "turns_cube":  # the turns first, as in "turns_flips"; then the cube's rotations not among them
        turns = _start_rotations("turns")
        others = [R for R in cube_rotations() if not any(torch.allclose(R, T, atol=1e-6) for T in turns)]
        return torch.cat([turns, torch.stack(others)])
    raise ValueError(f"unknown start set {name!r}; one of {', '.join(START_SETS)}")


def describe_start_sets() -> str:
    """The start sets and their sizes for help texts: ``"none (1), flips (4), …"``."""
    return ", ".join(f"{name} ({len(_start_rotations(name))})" for name in START_SETS)


def depth_agreement(depth: Tensor, K: Tensor, frame: Tensor, model_points: Tensor, R: Tensor, t: Tensor,
                    tolerance: float) -> Tensor:
    """How well the depth image agrees with poses, as a share of the model points.

    Args:
        depth: ``(B, H, W)`` observed depth, metres, 0 = missing.
        K: ``(B, 3, 3)`` intrinsics (pixels).
        frame: ``(P,)`` int64, the frame of each pose.
        model_points: ``(P, M, 3)`` object points, object frame, metres.
        R, t: ``(P, 3, 3)``, ``(P, 3)`` metres: poses (object → camera).
        tolerance: metres; a projected point is confirmed when the observed depth at its pixel is within
            it of the point's own, contradicted when the observed surface lies more than it behind.
    Returns:
        ``(P,)`` float64 (confirmed − contradicted) / M, in [−1, 1]; points outside the image, in front
        of the camera's plane or on missing depth count neither way.
    """
    H, W = depth.shape[-2:]
    cam = model_points.to(R.dtype) @ R.transpose(1, 2) + t[:, None, :]
    z = cam[..., 2]
    uv = torch.round(project_points(cam, K[frame].to(R.dtype))).nan_to_num(-1.0).clamp(-1, max(H, W))
    u, v = uv[..., 0].long(), uv[..., 1].long()  # pixel (u, v) is the point backprojected from (u, v)
    inside = (u >= 0) & (u < W) & (v >= 0) & (v < H) & (z > 0)
    observed = depth[frame[:, None].expand_as(u), v.clamp(0, H - 1), u.clamp(0, W - 1)].to(R.dtype)
    seen = inside & (observed > 0)
    confirmed = seen & ((observed - z).abs() <= tolerance)
    contradicted = seen & (observed > z + tolerance)
    return (confirmed.double().sum(1) - contradicted.double().sum(1)) / max(1, model_points.shape[1])


def multi_start_icp(points: Tensor, model_points: Tensor, R: Tensor, t: Tensor, iters: int,
                    max_distance: tuple[float, float], trim: float, active: Tensor | None, *, starts: Tensor,
                    depth: Tensor, K: Tensor, frame: Tensor, tolerance: float = 0.01,
                    margin: float = 0.0, search_iters: int = 0, model_normals: Tensor | None = None
                    ) -> tuple[Tensor, Tensor]:
    """ICP (:func:`~mpf6d.geometry.icp.icp_refine`) from each start, the refined pose the depth agrees with.

    Args:
        points, model_points, R, t, iters, max_distance, trim, active: as :func:`icp_refine` (``(I, N, 3)``
            observed points and ``(I, M, 3)`` model points, metres; the network's poses).
        starts: ``(K, 3, 3)`` object-frame rotations, the identity first (:func:`start_rotations`).
        depth, K, frame: the frames' depth ``(B, H, W)`` metres and intrinsics ``(B, 3, 3)``, and each
            instance's frame ``(I,)`` int64, for :func:`depth_agreement`.
        tolerance: :func:`depth_agreement`'s, metres.
        margin: another start replaces the network's only when its agreement is higher by more than this
            share of the model points (0: the best agreement wins; ties keep the network's).
        search_iters: 0 < s < ``iters``: every start runs only the first s iterations (the same threshold
            schedule), then only the network's start and the other start the depth agrees with best run
            the remaining ``iters`` − s and the choice is made between those two — about
            (K·s + 2·(iters − s)) / (K·iters) of the cost; 0 (or ≥ ``iters``): every start all ``iters``.
        model_normals: ``(I, M, 3)``, as :func:`icp_refine`'s (point-to-plane; None: point to point).
    Returns:
        R ``(I, 3, 3)``, t ``(I, 3)`` (``R`` / ``t``'s dtypes); instances not ``active`` keep their pose.
    """
    I, Kn = R.shape[0], starts.shape[0]
    if I == 0 or iters <= 0 or Kn == 1:
        return icp_refine(points, model_points, R, t, iters, max_distance, trim, active, model_normals)

    def rep(a: Tensor | None, n: int) -> Tensor | None:  # (I, ...) → (I·n, ...), an instance's copies together
        return None if a is None else a.repeat_interleave(n, 0)

    first, last = max_distance
    s = search_iters if 0 < search_iters < iters else iters

    def threshold(k: int) -> float:  # icp_refine's schedule over all iters: a run split in two repeats it
        return first + (last - first) * (k / (iters - 1) if iters > 1 else 0.0)

    R0 = (R.to(starts.dtype)[:, None] @ starts.to(R.device)[None]).reshape(-1, 3, 3).to(R.dtype)
    Rk, tk = icp_refine(rep(points, Kn), rep(model_points, Kn), R0, rep(t, Kn), s, (first, threshold(s - 1)), trim,
                        rep(active, Kn), rep(model_normals, Kn))
    ar = torch.arange(I, device=R.device)
    if s < iters:  # the network's start and the best other go on
        score = depth_agreement(depth, K, rep(frame, Kn), rep(model_points, Kn), Rk.double(), tk.double(),
                                tolerance).view(I, Kn)
        other = score[:, 1:].argmax(1) + 1
        keep = torch.stack([ar * Kn, ar * Kn + other], 1).reshape(-1)
        Kn = 2
        Rk, tk = icp_refine(rep(points, Kn), rep(model_points, Kn), Rk[keep], tk[keep], iters - s,
                            (threshold(s), last), trim, rep(active, Kn), rep(model_normals, Kn))
    score = depth_agreement(depth, K, rep(frame, Kn), rep(model_points, Kn), Rk.double(), tk.double(),
                            tolerance).view(I, Kn)
    best = score.argmax(1)  # the first maximum: ties keep the network's start
    switch = score[ar, best] > score[:, 0] + margin
    if active is not None:
        switch &= active.bool()  # an instance left out keeps the network's pose, not a turned start
    best = torch.where(switch, best, torch.zeros_like(best))
    pick = ar * Kn + best
    return Rk[pick], tk[pick]
