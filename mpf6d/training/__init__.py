"""Joint training of MPF6D: losses, GT-mask warm-up, the training loop (single process or DDP).

Only the config dataclass is imported here, so that :mod:`mpf6d.config` stays light; the loop lives in
:mod:`mpf6d.training.trainer` (``train``, ``Trainer``).
"""
from mpf6d.training.config import TrainConfig

__all__ = ["TrainConfig"]
