"""Function-preserving widening of trained weights (Net2WiderNet, Chen et al., ICLR 2016).

A network trained at one width (``model.seg_width``, ``model.seg_aspp_channels``) warm-starts the same
network built wider: channel j of a layer widened from C to C' channels copies the trained channel
⌊j·C/C'⌋ (the copies of one channel side by side), and the weights that read a widened input are divided
by the number of copies of the channel they read, so the wider network computes the same function:
ReLU, max-pooling, the residual sums and BatchNorm act channel by channel, and GroupNorm's groups hold
the same channels' copies when C' is a multiple of C and the group count is unchanged. Small Gaussian
noise on the copied convolutions breaks the symmetry between copies, which the gradients would
otherwise keep for ever.

The layout is read from the tensors' shapes, under two rules given by the caller: ``fixed_out`` names
the layers whose output channels are not a width (a classifier's classes), and ``concat_in`` names the
layers that read a concatenation of equally wide blocks (ASPP's projection reads its five branches).
Convolutions' input channels that keep their count (the RGB input) are copied as they are.
"""
from __future__ import annotations

from collections.abc import Collection, Mapping

import torch
from torch import Tensor

#: std of the symmetry-breaking noise, relative to each copied convolution's own weight std
WIDEN_NOISE = 0.01


def copy_map(old: int, new: int) -> Tensor:
    """Source channel of each of ``new`` ≥ ``old`` channels: ``⌊j·old/new⌋`` → ``(new,)`` int64."""
    if new < old:
        raise ValueError(f"cannot widen {old} channels to {new}")
    return torch.arange(new) * old // new


def concat_map(old: int, new: int, blocks: int) -> Tensor:
    """Source channel of each channel of a concatenation of ``blocks`` blocks widened from ``old /
    blocks`` to ``new / blocks`` channels each → ``(new,)`` int64."""
    if old % blocks or new % blocks:
        raise ValueError(f"{old} → {new} channels is not {blocks} equal blocks")
    a, b = old // blocks, new // blocks
    j = torch.arange(new)
    return (j // b) * a + copy_map(a, b)[j % b]


def _layer(name: str) -> str:
    return name.rsplit(".", 1)[0]


def widen_state(old: Mapping[str, Tensor], new: Mapping[str, Tensor], fixed_out: Collection[str] = (),
                concat_in: Mapping[str, int] | None = None, noise: float = WIDEN_NOISE,
                generator: torch.Generator | None = None) -> dict[str, Tensor]:
    """``old``'s tensors at ``new``'s shapes (same names, same layers, each channel count ≥ the old).

    Args:
        old: the trained state (a module's state dict), new: the wider module's state dict (only the
            shapes are read).
        fixed_out: layers (tensor names without ``.weight``) whose output channels are kept as in
            ``old`` (a classifier; its rows stay the trained ones).
        concat_in: layer → number of equally wide blocks its input concatenates.
        noise: symmetry-breaking noise (std relative to each widened convolution's weight std).

    Returns the widened tensors by name. Raises ValueError where a shape cannot be widened (another
    architecture, a narrower width, a different kernel).
    """
    concat_in = dict(concat_in or {})
    # the output map of each layer (its weight's first dim), then the input map its consumers need
    out_maps: dict[str, Tensor] = {}
    for name, w in new.items():
        if name.endswith(".weight") and w.ndim == 4:
            layer = _layer(name)
            o_old, o_new = old[name].shape[0], w.shape[0]
            out_maps[layer] = torch.arange(o_old) if layer in fixed_out else copy_map(o_old, o_new)
    result: dict[str, Tensor] = {}
    for name, dst in new.items():
        src = old[name]
        if src.ndim != dst.ndim or src.shape[2:] != dst.shape[2:]:
            raise ValueError(f"{name}: {tuple(src.shape)} cannot be widened to {tuple(dst.shape)}")
        if src.shape == dst.shape and _layer(name) not in concat_in:
            result[name] = src.clone()
            continue
        if src.ndim == 4:  # a convolution (O, I, kh, kw)
            layer = _layer(name)
            rows = out_maps[layer] if layer not in fixed_out else torch.arange(src.shape[0])
            i_old, i_new = src.shape[1], dst.shape[1]
            if layer in concat_in:
                cols = concat_map(i_old, i_new, concat_in[layer])
            elif i_new == i_old:
                cols = torch.arange(i_old)
            else:
                cols = copy_map(i_old, i_new)
            copies = torch.bincount(cols, minlength=i_old).to(src.dtype)
            w = src[rows][:, cols] / copies[cols][None, :, None, None]
            if noise > 0 and (len(rows) > src.shape[0] or len(cols) > i_old):
                w = w + torch.randn(w.shape, generator=generator, dtype=w.dtype) * (noise * float(src.std()))
            result[name] = w
        elif src.ndim == 1:  # a norm's affine / running stats, a conv's bias: per output channel
            layer = _layer(name)
            rows = out_maps.get(layer)
            if rows is None:  # a norm: the map of the conv it follows has the same size
                rows = copy_map(src.shape[0], dst.shape[0])
            result[name] = src[rows].clone()
        else:
            raise ValueError(f"{name}: {tuple(src.shape)} cannot be widened to {tuple(dst.shape)}")
        if result[name].shape != dst.shape:
            raise ValueError(f"{name}: {tuple(src.shape)} cannot be widened to {tuple(dst.shape)}")
    return result


__all__ = ["WIDEN_NOISE", "concat_map", "copy_map", "widen_state"]
