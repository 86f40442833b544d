"""Datasets: the common sample (:class:`Frame`, :class:`Instance`), object models, and readers."""
from mpf6d.data.types import Frame, Instance, ObjectModel

__all__ = ["Frame", "Instance", "ObjectModel"]
