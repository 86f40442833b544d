"""Mask hypotheses: each class's K largest mask components posed, the most plausible one kept.

The paper (after MaskedFusion) poses the largest connected component of each class's post-processed
mask. When the segmentation labels a piece of clutter or of another object with the class as well,
the largest component can be the wrong one: on synthetic LineMOD a quarter of the bad masks of
``linemod_synth_small`` had another component of IoU ≥ 0.5 with the object (``bench/seg_breakdown.py``).
With ``model.mask_components = K > 1`` the K largest components of a class (each of at least
``mask_min_pixels``) are all posed by the network and one is kept, the highest

    score = confidence × mass

where ``confidence`` is the pose heads' confidence of the most confident point (the point whose pose
is returned) and ``mass`` the segmentation's probability of the class summed over the component's
cells that carry the class's label (a large component the segmentation is sure of). Neither alone
chose as well on validation frames (docs/benchmarks.md, "The largest component is the wrong one").
K = 1 is the paper's rule, and what training poses.

The largest components are cropped first, from the caller's generator, exactly as K = 1 crops them; the
others from a second generator (:func:`hypothesis_generator`), so the point draws of the largest
components, and everything drawn after them (the depth refinement's points, the next batch), are
those of K = 1: K = 1 and K > 1 differ only where another component is kept.

Weight-free; used by :meth:`MPF6D.detect`, the inference glue (:mod:`mpf6d.inference.stages`) and
the validation.
"""
from __future__ import annotations

import torch
from torch import Tensor


def candidate_classes(label: Tensor, num_classes: int, stride: int, min_pixels: int) -> tuple[Tensor, Tensor]:
    """The (frame, class) pairs whose label covers at least ``min_pixels`` full-resolution pixels.

    Args:
        label: ``(B, h, w)`` int64 label maps on a grid of ``stride`` pixels (0 = background).
    Returns:
        inst_frame, inst_class: ``(M,)`` int64 each, frame-major, classes in 1..``num_classes``.
    """
    B = label.shape[0]
    dev = label.device
    counts = torch.zeros(B, num_classes + 1, device=dev).scatter_add_(
        1, label.reshape(B, -1), torch.ones(1, device=dev).expand(B, label[0].numel()))
    frame_class = torch.nonzero(counts[:, 1:] * (stride * stride) >= min_pixels)
    return frame_class[:, 0], frame_class[:, 1] + 1


def label_probability(label_logits: Tensor) -> Tensor:
    """``(B, h, w)`` the softmax probability of each cell's label (its most probable class) from the
    logits ``(B, C + 1, h, w)`` that labels are taken from (the background bias applied)."""
    return torch.softmax(label_logits.float(), dim=1).amax(dim=1)


def component_mass(masks: Tensor, label: Tensor, label_prob: Tensor, inst_frame: Tensor,
                   inst_class: Tensor) -> Tensor:
    """``(I,)`` float32 class probability summed over the cells of each mask ``(I, h, w)`` that carry
    the instance's class in its frame's ``label (B, h, w)``; ``label_prob (B, h, w)``:
    :func:`label_probability` (cells of another label, e.g. the dilation's border, count 0)."""
    if masks.shape[0] == 0:
        return label_prob.new_zeros(0)
    own = masks & (label[inst_frame] == inst_class[:, None, None])
    return (label_prob[inst_frame] * own).flatten(1).sum(dim=1)


def hypothesis_scores(confidence: Tensor, mass: Tensor, valid: Tensor) -> Tensor:
    """``(I,)`` float64 score confidence × mass of each hypothesis; −inf where not ``valid``
    (no mask or no depth: never chosen over one that is)."""
    score = confidence.double() * mass.double()
    return torch.where(valid, score, torch.full_like(score, -torch.inf))


def best_per_group(group: Tensor, score: Tensor) -> Tensor:
    """Index of the highest ``score`` in each group present in ``group (I,)`` (int64 ≥ 0), in order of
    the group; ties (all −inf included) go to the first index, the largest component.

    Returns ``(G',)`` int64 indices into the I hypotheses, one per distinct group, ascending by group.
    """
    if group.numel() == 0:
        return group.new_zeros(0)
    G = int(group.max()) + 1
    best = torch.full((G,), -torch.inf, dtype=score.dtype, device=score.device).scatter_reduce(
        0, group, score, "amax", include_self=True)
    idx = torch.arange(group.shape[0], device=group.device)
    cand = torch.where(score == best[group], idx, torch.full_like(idx, group.shape[0]))
    first = torch.full((G,), group.shape[0], dtype=idx.dtype, device=idx.device).scatter_reduce(
        0, group, cand, "amin", include_self=True)
    return first[first < group.shape[0]]


def split_hypotheses(components: int, found: Tensor, unfound_largest: bool = False) -> tuple[Tensor, Tensor]:
    """The results of :class:`~mpf6d.models.mask_postprocess.MaskPostprocess` (``components`` = K a
    mask, ``found (M·K,)``) to pose, as two index tensors: the largest components (rank 0; with
    ``unfound_largest`` also those not found, as the validation poses every instance) and the other
    found ones, each ascending."""
    rank0 = torch.arange(found.shape[0], device=found.device) % components == 0
    first = rank0 if unfound_largest else rank0 & found
    return torch.nonzero(first)[:, 0], torch.nonzero(~rank0 & found)[:, 0]


def hypothesis_generator(generator: torch.Generator) -> torch.Generator:
    """The point draws of the components other than the largest: a generator of its own (seeded with
    ``generator``'s seed + 1, on its device), so that ``generator``'s stream is that of K = 1."""
    return torch.Generator(device=generator.device).manual_seed(generator.initial_seed() + 1)
