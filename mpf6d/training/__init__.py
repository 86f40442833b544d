"""Joint training of MPF6D: losses, GT-mask warm-up, the training loop (single process or DDP).

Only the config dataclass is imported here, so that :mod:`mpf6d.config` stays light; the loop lives in
:mod:`mpf6d.training.trainer` (``train``, ``Trainer``) and its parts beside it: :mod:`.plan` (run planning
and resume checks), :mod:`.schedule` (learning rate, time budget, the margin and epoch events),
:mod:`.step` (one joint step), :mod:`.validation` (``Validator``, usable without a trainer),
:mod:`.train_state` (random streams of a resume), :mod:`.metering` (step timing and logged scalars),
:mod:`.loaders` (the run's DataLoaders).
"""
from mpf6d.training.config import TrainConfig

__all__ = ["TrainConfig"]
