"""Datasets: the common sample (:class:`Frame`, :class:`Instance`), object models, readers, training batches.

Readers: BOP (:class:`BopDataset`), LineMOD ``Linemod_preprocessed`` (:class:`LinemodDataset`) and the
original YCB-Video layout (:class:`YcbvDataset`), all behind :func:`open_dataset`. Everything is in
metres once read. :func:`sequences` groups a split's frames by scene in frame order (for tracking).
"""
from mpf6d.data.batch import FrameBatch, collate_frames
from mpf6d.data.bop import BopDataset
from mpf6d.data.check import check_dataset
from mpf6d.data.dataset import PoseDataset
from mpf6d.data.linemod import LINEMOD_K, LinemodDataset
from mpf6d.data.loader import make_loader
from mpf6d.data.open import detect_format, open_dataset
from mpf6d.data.sequences import sequences
from mpf6d.data.training_dataset import TrainingDataset
from mpf6d.data.types import Frame, Instance, ObjectModel
from mpf6d.data.ycbv import YcbvDataset

__all__ = [
    "LINEMOD_K",
    "BopDataset",
    "Frame",
    "FrameBatch",
    "Instance",
    "LinemodDataset",
    "ObjectModel",
    "PoseDataset",
    "TrainingDataset",
    "YcbvDataset",
    "check_dataset",
    "collate_frames",
    "detect_format",
    "make_loader",
    "open_dataset",
    "sequences",
]
