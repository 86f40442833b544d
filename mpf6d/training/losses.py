"""Losses of joint training: segmentation cross-entropy, the per-point pose loss with confidence, the
refiner loss, and the ADD / ADD-S distances they are built on. Plain PyTorch (CPU or GPU).

Pose distance of a hypothesis (R̂, t̂) to the ground truth (R, t) over M model points x_j (metres):
  ADD   = 1/M Σ_j ‖(R x_j + t) − (R̂ x_j + t̂)‖
  ADD-S (training, DenseFusion direction) = 1/M Σ_j min_k ‖(R̂ x_j + t̂) − (R x_k + t)‖
The nearest-neighbour indices are found without gradient (``torch.cdist`` under ``no_grad``, chunked to
bound memory) and the distances recomputed with gradient from the gathered points, so autograd never
sees the M×M matrix. For objects whose discrete symmetries are known, the exact alternative is the
minimum ADD over the symmetric ground-truth poses (R S_R, R S_t + t).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from mpf6d.data.types import ObjectModel
from mpf6d.errors import ConfigError
from mpf6d.geometry import quaternion_to_matrix

#: per-class symmetry handling in the pose loss
MODE_ADD, MODE_NN, MODE_DISCRETE = 0, 1, 2


SYMMETRIC_LOSSES = ("auto", "nn", "discrete", "discretized")


def symmetry_transforms(discrete: np.ndarray, continuous: list[dict], steps: int) -> np.ndarray:
    """All symmetry transforms ``(S, 4, 4)`` (metres, identity first) of an object: its discrete ones
    ``(D, 4, 4)`` (identity excluded) combined with each continuous symmetry (``{"axis": (3,),
    "offset": (3,) m}``: rotations about the axis through the offset) sampled at ``steps`` angles."""
    out = [np.eye(4)] + list(np.asarray(discrete, np.float64).reshape(-1, 4, 4))
    for c in continuous:
        axis = np.asarray(c["axis"], np.float64)
        axis = axis / np.linalg.norm(axis)
        off = np.asarray(c.get("offset", (0.0, 0.0, 0.0)), np.float64)
        Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        rots = []
        for i in range(steps):
            a = 2 * np.pi * i / steps
            T = np.eye(4)
            T[:3, :3] = np.eye(3) + np.sin(a) * Kx + (1 - np.cos(a)) * Kx @ Kx  # Rodrigues
            T[:3, 3] = off - T[:3, :3] @ off
            rots.append(T)
        out = [r @ d for r in rots for d in out]  # identity first: rots[0] is the identity
    return np.stack(out)


def transform(R: Tensor, t: Tensor, x: Tensor) -> Tensor:
    """``x R^T + t``: R ``(..., 3, 3)``, t ``(..., 3)``, x ``(..., M, 3)`` → ``(..., M, 3)``."""
    return x @ R.transpose(-1, -2) + t.unsqueeze(-2)


@dataclass
class ObjectTable:
    """Per-class tensors the losses and metrics need (index 0 = background, unused).

    Attributes:
        obj_ids: ``obj_ids[k]`` is class k+1.
        points: ``(C+1, P, 3)`` a fixed pool of P model points per class, metres (cyclically repeated
            when a model has fewer than P points).
        diameter: ``(C+1,)`` metres.
        symmetric: ``(C+1,)`` bool, scored with ADD-S.
        mode: ``(C+1,)`` int64, MODE_ADD / MODE_NN / MODE_DISCRETE for the training loss.
        symmetries: ``(C+1, S, 4, 4)`` discrete symmetry transforms in metres, identity first, padded
            with identities (S ≥ 1).
    """

    obj_ids: list[int]
    points: Tensor
    diameter: Tensor
    symmetric: Tensor
    mode: Tensor
    symmetries: Tensor

    @staticmethod
    def from_models(models: dict[int, ObjectModel], obj_ids: list[int], pool_size: int = 2000,
                    symmetric_loss: str = "auto", seed: int = 0,
                    continuous_steps: int = 36) -> "ObjectTable":
        """Build the table for ``obj_ids`` (class order) from the dataset's object models.

        ``symmetric_loss="discretized"``: an object's continuous symmetries become ``continuous_steps``
        rotations each (as the BOP toolkit's ``get_symmetry_transformations``), combined with its
        discrete ones, and the loss is the exact minimum ADD over them (MODE_DISCRETE) instead of the
        nearest-neighbour matching, whose cost grows with M² per hypothesis.
        """
        if symmetric_loss not in SYMMETRIC_LOSSES:
            raise ConfigError(f"train.symmetric_loss must be one of {', '.join(SYMMETRIC_LOSSES)}, "
                              f"got '{symmetric_loss}'")
        rng = np.random.default_rng(seed)
        C = len(obj_ids)
        pts = np.zeros((C + 1, pool_size, 3), np.float32)
        diam = np.zeros(C + 1, np.float32)
        sym = np.zeros(C + 1, bool)
        mode = np.zeros(C + 1, np.int64)
        sym_lists: list[np.ndarray] = [np.eye(4)[None]]
        for k, oid in enumerate(obj_ids, start=1):
            m = models[oid]
            p = np.asarray(m.points, np.float64)
            if len(p) >= pool_size:
                p = p[rng.choice(len(p), pool_size, replace=False)]
            else:
                p = p[np.arange(pool_size) % len(p)]
            pts[k] = p
            diam[k] = m.diameter
            sym[k] = bool(m.symmetric)
            discrete = np.asarray(m.symmetries, np.float64).reshape(-1, 4, 4)
            if symmetric_loss == "discretized" and m.continuous_symmetries:
                discrete = symmetry_transforms(discrete, m.continuous_symmetries, continuous_steps)[1:]
                sym_lists.append(np.concatenate([np.eye(4)[None], discrete]))
                mode[k] = MODE_DISCRETE
                continue
            sym_lists.append(np.concatenate([np.eye(4)[None], discrete]))
            if m.symmetric:
                can_discrete = len(discrete) > 0 and not m.continuous_symmetries
                if symmetric_loss == "discrete" and not can_discrete:
                    raise ConfigError(f"train.symmetric_loss=discrete but object {oid} ({m.name}) has no "
                                      "discrete-only symmetry list; use auto or nn")
                mode[k] = MODE_DISCRETE if (symmetric_loss != "nn" and can_discrete) else MODE_NN
        S = max(len(s) for s in sym_lists)
        syms = np.tile(np.eye(4), (C + 1, S, 1, 1))
        for k, s in enumerate(sym_lists):
            syms[k, : len(s)] = s
            syms[k, len(s):] = np.eye(4)
        return ObjectTable(list(obj_ids), torch.from_numpy(pts), torch.from_numpy(diam), torch.from_numpy(sym),
                           torch.from_numpy(mode), torch.from_numpy(syms.astype(np.float32)))

    def to(self, device: torch.device | str) -> "ObjectTable":
        return ObjectTable(self.obj_ids, self.points.to(device), self.diameter.to(device),
                           self.symmetric.to(device), self.mode.to(device), self.symmetries.to(device))

    def sample_points(self, classes: Tensor, M: int, generator: torch.Generator | None) -> Tensor:
        """``(I, M, 3)`` model points for instances of ``classes`` ``(I,)``: random draws from the pool
        (with replacement) when a generator is given, else the first M of the pool."""
        P = self.points.shape[1]
        if generator is None:
            idx = torch.arange(M, device=classes.device).remainder(P).expand(len(classes), M)
        else:
            idx = torch.randint(P, (len(classes), M), generator=generator, device=generator.device)
            idx = idx.to(classes.device)
        return self.points[classes[:, None], idx]


def _nearest(query: Tensor, ref: Tensor, chunk_elements: int) -> Tensor:
    """Index ``(G, Q)`` of the nearest row of ``ref`` ``(G, R, 3)`` to each row of ``query`` ``(G, Q, 3)``.

    No gradient; the distance matrix is built in chunks of at most ``chunk_elements`` entries.
    """
    with torch.no_grad():
        G, Q, _ = query.shape
        R = ref.shape[1]
        step = max(1, chunk_elements // max(1, G * R))
        out = torch.empty(G, Q, dtype=torch.long, device=query.device)
        q, r = query.detach().float(), ref.detach().float()
        for s in range(0, Q, step):
            out[:, s: s + step] = torch.cdist(q[:, s: s + step], r).argmin(-1)
    return out


def hypothesis_distances(R_hat: Tensor, t_hat: Tensor, R: Tensor, t: Tensor, x: Tensor, mode: Tensor,
                         symmetries: Tensor | None = None, chunk_elements: int = 1 << 24) -> Tensor:
    """Training distance of N pose hypotheses per instance to the ground truth, metres.

    Args:
        R_hat: ``(I, N, 3, 3)``, t_hat ``(I, N, 3)``: hypotheses.
        R: ``(I, 3, 3)``, t ``(I, 3)``: ground truth.
        x: ``(I, M, 3)`` model points.
        mode: ``(I,)`` MODE_ADD / MODE_NN / MODE_DISCRETE.
        symmetries: ``(I, S, 4, 4)`` (needed for MODE_DISCRETE), identity first.

    Returns:
        ``(I, N)`` mean point distance; differentiable w.r.t. the hypotheses.
    """
    I, N = t_hat.shape[:2]
    pred = transform(R_hat, t_hat, x.unsqueeze(1))  # (I, N, M, 3)
    target = transform(R, t, x)  # (I, M, 3)
    out = (pred - target.unsqueeze(1)).norm(dim=-1).mean(-1)  # ADD (I, N)
    nn_sel = mode == MODE_NN
    if nn_sel.any():
        p, tg = pred[nn_sel], target[nn_sel]  # (G, N, M, 3), (G, M, 3)
        G, _, M, _ = p.shape
        idx = _nearest(p.reshape(G, N * M, 3), tg, chunk_elements)  # (G, N*M)
        matched = torch.gather(tg, 1, idx[..., None].expand(G, N * M, 3)).reshape(G, N, M, 3)
        out = out.masked_scatter(nn_sel[:, None].expand(I, N), (p - matched).norm(dim=-1).mean(-1))
    disc = mode == MODE_DISCRETE
    if disc.any():
        if symmetries is None:
            raise ValueError("MODE_DISCRETE needs the symmetry transforms")
        S = symmetries[disc]  # (G, S, 4, 4)
        Rg, tg = R[disc], t[disc]
        Rs = Rg.unsqueeze(1) @ S[..., :3, :3]  # (G, S, 3, 3)
        ts = (Rg.unsqueeze(1) @ S[..., :3, 3:]).squeeze(-1) + tg.unsqueeze(1)  # (G, S, 3)
        targets = transform(Rs, ts, x[disc].unsqueeze(1))  # (G, S, M, 3)
        pg = pred[disc]  # (G, N, M, 3)
        with torch.no_grad():  # which symmetric pose is nearest: no graph through all S of them
            best = (pg.detach().unsqueeze(2) - targets.unsqueeze(1)).norm(dim=-1).mean(-1).argmin(-1)  # (G, N)
        G, _, M, _ = pg.shape
        chosen = torch.gather(targets, 1, best[..., None, None].expand(G, N, M, 3))  # (G, N, M, 3)
        out = out.masked_scatter(disc[:, None].expand(I, N), (pg - chosen).norm(dim=-1).mean(-1))
    return out


@dataclass
class PoseLoss:
    """Result of :func:`pose_loss`.

    Attributes:
        loss: scalar, mean over valid instances of mean_i(L_i c_i − w log c_i).
        distance: ``(I,)`` detached training distance of each instance's most confident hypothesis
            (NaN for invalid instances), metres.
        best: ``(I,)`` index of the most confident hypothesis.
    """

    loss: Tensor
    distance: Tensor
    best: Tensor


def pose_loss(quat: Tensor, trans: Tensor, conf: Tensor, valid: Tensor, R: Tensor, t: Tensor, x: Tensor,
              mode: Tensor, symmetries: Tensor | None, w: float, chunk_elements: int = 1 << 24) -> PoseLoss:
    """The paper's per-point pose loss with confidence (DenseFusion's form).

    Args:
        quat: ``(I, N, 4)`` predicted quaternions (w, x, y, z) per point.
        trans: ``(I, N, 3)`` predicted absolute translations per point, metres.
        conf: ``(I, N)`` confidences in (0, 1).
        valid: ``(I,)`` bool; invalid instances (no points) do not contribute.
        R, t: ground truth ``(I, 3, 3)``, ``(I, 3)``; x ``(I, M, 3)`` model points; mode ``(I,)``;
            symmetries ``(I, S, 4, 4)`` or None.
        w: weight of the −log c regulariser.
    """
    I = quat.shape[0]
    best = conf.detach().argmax(-1) if conf.numel() else torch.zeros(I, dtype=torch.long, device=conf.device)
    distance = torch.full((I,), float("nan"), device=quat.device)
    if not bool(valid.any()):
        return PoseLoss((quat.sum() + trans.sum() + conf.sum()) * 0.0, distance, best)
    v = valid
    d = hypothesis_distances(quaternion_to_matrix(quat[v]), trans[v], R[v], t[v], x[v], mode[v],
                             None if symmetries is None else symmetries[v], chunk_elements)  # (V, N)
    c = conf[v].clamp_min(1e-12)
    loss = (d * c - w * torch.log(c)).mean(-1).mean()
    distance[v] = d.detach().gather(1, best[v, None]).squeeze(1)
    return PoseLoss(loss, distance, best)


def refiner_loss(refined: list[tuple[Tensor, Tensor]], valid: Tensor, R: Tensor, t: Tensor, x: Tensor,
                 mode: Tensor, symmetries: Tensor | None,
                 chunk_elements: int = 1 << 24) -> tuple[Tensor, Tensor]:
    """Refiner loss: the training distance of each iteration's pose, mean over valid instances, summed
    over iterations (each iteration's input is detached, so this equals DenseFusion's per-iteration
    backward). Returns ``(loss, distance (I,) of the last iteration, NaN where invalid)``."""
    I = R.shape[0]
    distance = torch.full((I,), float("nan"), device=R.device)
    total = sum(Rk.sum() * 0.0 + tk.sum() * 0.0 for Rk, tk in refined) if refined else R.new_zeros(())
    if not refined or not bool(valid.any()):
        return total, distance
    v = valid
    for Rk, tk in refined:
        d = hypothesis_distances(Rk[v].unsqueeze(1), tk[v].unsqueeze(1), R[v], t[v], x[v], mode[v],
                                 None if symmetries is None else symmetries[v], chunk_elements)[:, 0]
        total = total + d.mean()
    distance[v] = d.detach()
    return total, distance


def segmentation_loss(seg_logits: Tensor, label: Tensor, full_resolution: bool = True,
                      background_weight: float = 1.0, dice_weight: float = 0.0,
                      instance_size_power: float = 0.0) -> Tensor:
    """Pixel-wise cross-entropy of logits ``(B, C+1, h, w)`` against labels ``(B, H, W)`` (int64, 0 =
    background). When the sizes differ: ``full_resolution`` resizes the logits bilinearly to the labels
    (DeepLab's training), else the labels are resized (nearest, cell centres) to the logits' grid.
    ``background_weight`` weighs class 0 (objects weigh 1); the mean is the weighted mean (PyTorch's).
    ``dice_weight`` > 0 adds that multiple of :func:`soft_dice_loss` on the same logits and labels.
    ``instance_size_power`` p > 0 weighs each object pixel by :func:`instance_size_weights` (an
    instance of n pixels by n^-p, rescaled so the object pixels' weights still sum to their count)."""
    if full_resolution:
        logits = upsample_logits(seg_logits, label.shape[-2:])
    else:
        from mpf6d.models.segmentation import resize_labels

        logits, label = seg_logits, resize_labels(label, tuple(seg_logits.shape[-2:]))
    weight = None
    if background_weight != 1.0 and not instance_size_power:
        weight = torch.ones(seg_logits.shape[1], device=seg_logits.device, dtype=seg_logits.dtype)
        weight[0] = background_weight
    if dice_weight <= 0 and not instance_size_power:
        return F.cross_entropy(logits, label, weight=weight)
    logp = F.log_softmax(logits.float(), 1)  # one softmax for both terms
    if instance_size_power:  # the weighted mean of the pixels' cross-entropies (PyTorch's, at power 0)
        w = instance_size_weights(label, instance_size_power, background_weight)
        loss = (F.nll_loss(logp, label, reduction="none") * w).sum() / w.sum().clamp_min(1e-12)
    else:
        loss = F.nll_loss(logp, label, weight=weight)
    return loss + dice_weight * soft_dice_loss(logp, label, log_probs=True) if dice_weight > 0 else loss


def instance_size_weights(label: Tensor, power: float, background_weight: float = 1.0) -> Tensor:
    """Per-pixel weights ``(B, H, W)`` float32 of labels ``(B, H, W)`` (int64, 0 = background) that weigh
    an instance by its count more than by its pixels.

    An instance is a (image, class) pair (one instance of each object per image, as in LineMOD and the
    generator's frames). Each of its n pixels weighs n^-p, and all object pixels are rescaled by one
    factor so that their weights still sum to their number: p = 0 is the plain cross-entropy, p = 1
    gives each instance the same total weight however few pixels it shows (a heavily occluded or far
    object counts as much as a near one), p = 0.5 is between. Background pixels weigh
    ``background_weight``."""
    B, C1 = label.shape[0], int(label.max()) + 1 if label.numel() else 1
    key = label + C1 * torch.arange(B, device=label.device).view(B, *([1] * (label.dim() - 1)))
    counts = torch.bincount(key.reshape(-1), minlength=B * C1).float()
    obj = label > 0
    w = counts[key].pow(-power) * obj  # n^-p on the object pixels, 0 elsewhere
    n_obj = obj.sum()
    if n_obj > 0:
        w = w * (n_obj / w.sum())
    return torch.where(obj, w, torch.full_like(w, background_weight))


def soft_dice_loss(logits: Tensor, label: Tensor, smooth: float = 1.0, log_probs: bool = False) -> Tensor:
    """1 − the mean soft Dice of the object classes over the batch (nnU-Net's batch Dice), unitless in [0, 1].

    Logits ``(B, C+1, H, W)`` (log-probabilities with ``log_probs``) and labels ``(B, H, W)`` (int64,
    0 = background) on one grid; each object class's Dice 2·Σ p·g / (Σ p + Σ g) of its softmax
    probability p and its indicator g is taken over every pixel of the batch, and averaged over the
    classes present in the labels (all object classes when none is). It weighs every object by its
    class, not by its pixels, so the small objects of a LineMOD frame count as much as the
    background's bulk does not: the overlap that mIoU measures."""
    C1 = logits.shape[1]
    prob = logits.float().exp() if log_probs else logits.float().softmax(1)
    flat = label.reshape(-1)
    # Σ p·g per class: each pixel's probability of its own class, summed by class (no one-hot)
    own = prob.gather(1, label.unsqueeze(1)).reshape(-1)
    inter = torch.zeros(C1, device=prob.device, dtype=prob.dtype).index_add_(0, flat, own)[1:]
    count = torch.bincount(flat, minlength=C1)[1:].to(prob.dtype)
    dice = (2 * inter + smooth) / (prob.sum((0, 2, 3))[1:] + count + smooth)
    present = count > 0
    return 1 - (dice[present].mean() if bool(present.any()) else dice.mean())


def upsample_logits(seg_logits: Tensor, size: tuple[int, int] | torch.Size) -> Tensor:
    """Logits ``(B, C+1, h, w)`` resized to ``size`` (H, W) (no-op when equal)."""
    if tuple(seg_logits.shape[-2:]) == tuple(size):
        return seg_logits
    return F.interpolate(seg_logits, size=tuple(size), mode="bilinear", align_corners=False)


def segmentation_confusion(seg_logits: Tensor, label: Tensor) -> Tensor:
    """Confusion counts ``(C+1, C+1)`` int64 (row = true class, column = predicted)."""
    C1 = seg_logits.shape[1]
    pred = upsample_logits(seg_logits, label.shape[-2:]).argmax(1)
    return torch.bincount((label * C1 + pred).flatten(), minlength=C1 * C1).reshape(C1, C1)


def iou_from_confusion(conf: Tensor) -> Tensor:
    """Per-class IoU ``(C+1,)`` (NaN for a class absent from both truth and prediction)."""
    conf = conf.double()
    inter = conf.diagonal()
    union = conf.sum(0) + conf.sum(1) - inter
    return torch.where(union > 0, inter / union.clamp_min(1), torch.full_like(inter, float("nan")))


def add_distance(R_est: Tensor, t_est: Tensor, R: Tensor, t: Tensor, x: Tensor, symmetric: Tensor,
                 chunk_elements: int = 1 << 24) -> Tensor:
    """Evaluation distance ``(I,)`` in metres: ADD, or for symmetric instances ADD-S in the BOP/MATLAB
    direction (for each ground-truth point, the nearest estimated point). No gradient.

    Args: R_est, R ``(I, 3, 3)``; t_est, t ``(I, 3)``; x ``(I, M, 3)``; symmetric ``(I,)`` bool.
    """
    with torch.no_grad():
        est = transform(R_est, t_est, x)
        gt = transform(R, t, x)
        out = (est - gt).norm(dim=-1).mean(-1)
        if bool(symmetric.any()):
            e, g = est[symmetric], gt[symmetric]
            idx = _nearest(g, e, chunk_elements)
            matched = torch.gather(e, 1, idx[..., None].expand(-1, -1, 3))
            out[symmetric] = (g - matched).norm(dim=-1).mean(-1)
    return out
