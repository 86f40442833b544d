"""The MPF6D network and the DenseFusion baseline (one module per box of the paper's figures).

``build_model(cfg, num_classes)`` gives the network of a :class:`ModelConfig`; see ``docs/architecture.md``.
"""
from mpf6d.models.build import build_model
from mpf6d.models.config import ModelConfig
from mpf6d.models.mpf6d import MPF6D, Detection, MPF6DOutput
from mpf6d.models.resnet import count_parameters
from mpf6d.models.segmentation import resize_labels

__all__ = ["MPF6D", "Detection", "MPF6DOutput", "ModelConfig", "build_model", "count_parameters", "resize_labels"]
