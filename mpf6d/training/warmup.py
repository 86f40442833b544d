"""The paper's ground-truth-mask warm-up.

Until the segmentation head is good enough, the pose branch is fed the ground-truth masks; afterwards
it uses the network's own predicted masks. "Good enough" (the paper: the validation segmentation loss
is low and stabilising) is decided once per validation by :class:`MaskWarmup`:

  stable epoch  ⇔  |L_e − L_{e−1}| / L_{e−1} < rel_tol      (L = validation seg loss)
  switch        ⇔  (epochs ≥ min_epochs and `patience` consecutive stable epochs and mIoU ≥ min_miou)
                   or epochs ≥ max_epochs

or, for fixed-budget experiments, exactly after ``fixed_epochs`` epochs. Every decision is returned as a
line for the log, and the state is saved in the `last` checkpoint.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

from mpf6d.training.config import TrainConfig


@dataclass
class MaskWarmup:
    """State machine of the GT-mask warm-up (see the module docstring for the criterion)."""

    enabled: bool = True
    rel_tol: float = 0.05
    patience: int = 2
    min_epochs: int = 1
    min_miou: float = 0.0
    max_epochs: int | None = None
    fixed_epochs: int | None = None
    # state
    use_gt_masks: bool = True
    stable_count: int = 0
    history: list[float] = field(default_factory=list)
    switched_at_epoch: int | None = None

    @staticmethod
    def from_config(cfg: TrainConfig) -> "MaskWarmup":
        return MaskWarmup(enabled=cfg.warmup, rel_tol=cfg.warmup_rel_tol, patience=cfg.warmup_patience,
                          min_epochs=cfg.warmup_min_epochs, min_miou=cfg.warmup_min_miou,
                          max_epochs=cfg.warmup_max_epochs, fixed_epochs=cfg.warmup_epochs,
                          use_gt_masks=cfg.warmup and cfg.warmup_epochs != 0)

    def update(self, epochs_done: int, val_seg_loss: float, val_miou: float) -> str:
        """Feed the validation result after ``epochs_done`` epochs; returns a log line of the decision."""
        if not self.use_gt_masks:
            return "warm-up: off (predicted masks)" if self.switched_at_epoch is None else \
                f"warm-up: done at epoch {self.switched_at_epoch} (predicted masks)"
        prev = self.history[-1] if self.history else None
        self.history.append(float(val_seg_loss))
        rel = abs(val_seg_loss - prev) / max(abs(prev), 1e-12) if prev is not None else math.inf
        if rel < self.rel_tol:
            self.stable_count += 1
        else:
            self.stable_count = 0
        if self.fixed_epochs is not None:
            switch = epochs_done >= self.fixed_epochs
            why = f"fixed budget of {self.fixed_epochs} epochs"
        elif self.max_epochs is not None and epochs_done >= self.max_epochs:
            switch, why = True, f"reached warmup_max_epochs={self.max_epochs}"
        else:
            switch = (epochs_done >= self.min_epochs and self.stable_count >= self.patience
                      and val_miou >= self.min_miou)
            why = (f"val seg loss stable (rel. change < {self.rel_tol}) for {self.stable_count} epochs, "
                   f"mIoU {val_miou:.3f} >= {self.min_miou}")
        head = (f"warm-up: val seg loss {val_seg_loss:.4f} (rel. change "
                f"{'n/a' if prev is None else f'{rel:.3f}'}), stable {self.stable_count}/{self.patience}, "
                f"mIoU {val_miou:.3f}")
        if switch:
            self.use_gt_masks = False
            self.switched_at_epoch = epochs_done
            return f"{head} -> switching to predicted masks ({why})"
        return f"{head} -> keep GT masks"

    def fixed_switch(self, epochs_done: int) -> str | None:
        """Apply the fixed budget (``fixed_epochs``) at an epoch boundary, validation or not; returns the
        log line when it switches."""
        if self.use_gt_masks and self.fixed_epochs is not None and epochs_done >= self.fixed_epochs:
            self.use_gt_masks = False
            self.switched_at_epoch = epochs_done
            return f"warm-up: switching to predicted masks after epoch {epochs_done} (fixed budget of " \
                   f"{self.fixed_epochs} epochs)"
        return None

    def state_dict(self) -> dict:
        return asdict(self)

    def load_state_dict(self, state: dict) -> None:
        for k in ("use_gt_masks", "stable_count", "history", "switched_at_epoch"):
            setattr(self, k, state[k])
