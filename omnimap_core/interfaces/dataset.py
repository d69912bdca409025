"""DatasetSource: an ordered stream of RGB-D frames with known poses."""

from __future__ import annotations

import itertools
from abc import ABC, abstractmethod
from typing import Iterator

from .types import Frame, SceneGroundTruth


class DatasetSource(ABC):
    """Delivers frames online: each frame once, in order, validated by the pipeline.

    Implementations take their config dataclass in ``__init__`` and should fail there (with a
    :class:`~omnimap_core.interfaces.errors.DatasetError` naming the file) when the data on disk is
    unusable, before any frame is mapped.
    """

    @abstractmethod
    def __len__(self) -> int:
        """Number of frames :meth:`__iter__` will deliver (after stride / start / max_frames)."""

    @abstractmethod
    def __iter__(self) -> Iterator[Frame]:
        """Yield :class:`Frame` objects in stream order, ``index`` counting from 0."""

    def frames_from(self, position: int) -> Iterator[Frame]:
        """The stream from stream position ``position`` on (resuming a run). This default reads and
        drops the frames before it; sources with random access may skip them without reading."""
        return itertools.islice(iter(self), position, None)

    @property
    def class_names(self) -> dict[int, str]:
        """GT class id -> name for datasets with class masks; empty otherwise."""
        return {}

    def ground_truth(self) -> SceneGroundTruth | None:
        """GT geometry for evaluation, restricted to what the delivered frames saw; None if absent."""
        return None
