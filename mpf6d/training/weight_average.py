"""An exponential moving average of a network's weights (``train.ema_decay``).

The averaged copy is what torchvision's reference scripts (``--model-ema``) and timm evaluate and ship:
at a constant learning rate the weights of one step sit somewhere in the noise of the last few hundred
updates, and their average is usually better than any one of them. The arithmetic of
``torch.optim.swa_utils.AveragedModel(..., use_buffers=True)`` with an EMA: BatchNorm's running
statistics are averaged with the weights, integer buffers (``num_batches_tracked``) are copied.
"""
from __future__ import annotations

import copy
import itertools

import torch
from torch import nn

from mpf6d.errors import ConfigError


def ema_decay_at(decay: float, n_averaged: int) -> float:
    """The decay used for update ``n_averaged`` (0-based count of updates so far): min(decay, (1 + n) /
    (10 + n)), the warm-up of TensorFlow's ``ExponentialMovingAverage(num_updates=...)``, so that the
    average of the first updates is not dominated by the start."""
    return min(decay, (1.0 + n_averaged) / (10.0 + n_averaged))


class WeightAverage:
    """An eval-mode copy of ``module`` whose floating-point parameters and buffers follow an EMA of the
    trained ones (``update`` after each optimiser step); other buffers are copied as they are.

    Args:
        module: the trained network (not a DDP wrapper: its state dict keys carry no prefix).
        decay: the per-update decay in (0, 1); 1 / (1 − decay) is the horizon in updates.
    """

    def __init__(self, module: nn.Module, decay: float) -> None:
        if not 0.0 < decay < 1.0:
            raise ConfigError(f"train.ema_decay must be in (0, 1) (0.99: an average over ~100 steps; null: off), "
                              f"got {decay}")
        self.decay = float(decay)
        self.module = copy.deepcopy(module).eval()
        for p in self.module.parameters():
            p.requires_grad_(False)
        # the average's own tensors, listed once (load_state_dict copies into them in place)
        self._avg_f, self._avg_i = self._tensors(self.module)
        self._updates = 0

    @property
    def updates(self) -> int:
        """Updates averaged so far (the first copies the weights)."""
        return self._updates

    @staticmethod
    def _tensors(module: nn.Module) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """The module's parameters and buffers, floating-point ones first, then the rest (same order
        for two copies of one network)."""
        every = [t.detach() for t in itertools.chain(module.parameters(), module.buffers())]
        return [t for t in every if t.is_floating_point()], [t for t in every if not t.is_floating_point()]

    @torch.no_grad()
    def update(self, module: nn.Module) -> None:
        """Fold ``module``'s current weights and buffers into the average."""
        # one fused lerp over all tensors: torch.optim.swa_utils.AveragedModel does the same arithmetic
        # but spent 27 ms an update in its per-tensor Python loop on `small`'s 581 tensors (the lerp
        # itself: ~1 ms; listing the trained module's tensors is most of the rest)
        (avg_f, avg_i), (cur_f, cur_i) = (self._avg_f, self._avg_i), self._tensors(module)
        if self._updates == 0:
            torch._foreach_copy_(avg_f, cur_f)
        else:
            torch._foreach_lerp_(avg_f, cur_f, 1.0 - ema_decay_at(self.decay, self._updates))
        if avg_i:
            torch._foreach_copy_(avg_i, cur_i)  # counters (num_batches_tracked)
        self._updates += 1

    def state_dict(self) -> dict:
        """``{"updates": int, "decay": float}``; the averaged weights are the checkpoint's ``model``."""
        return {"updates": self.updates, "decay": self.decay}

    def load_state_dict(self, state: dict, weights: dict[str, torch.Tensor]) -> None:
        """Restore the average from :meth:`state_dict` and its weights (``weights``: a plain state dict)."""
        self.module.load_state_dict(weights)
        self._updates = int(state["updates"])
