"""VisualQuestionAnswerer: a question about one object of the map, answered from a view of it.

The paper's scene Q&A: the object is retrieved from the codebook, the map chooses the viewpoint
that shows it best (``omnimap ask``), renders it, and a multimodal model answers from the picture.
An answerer gets that view (:class:`ObjectView`) and, for what a picture cannot tell reliably
(metric sizes, distances, counts), the map's own measurements (:class:`SceneFacts`). A plugin may
use either: a local multimodal model reads ``question.view``; the built-in ``map_facts`` reads
``question.facts``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np


@dataclass
class ObjectView:
    """The rendered view of the object the question is about.

    Attributes:
        rgb: float32 [H, W, 3] in [0, 1], the map rendered at ``T_world_cam``.
        depth: float32 [H, W] z-depth in metres, 0 where nothing was rendered.
        mask: bool [H, W], the pixels where the object is visible.
        K: float64 [3, 3] intrinsics (pixel centres at integer coordinates).
        T_world_cam: float64 [4, 4] camera-to-world pose (OpenCV axes).
        visible_fraction: the share of the object's voxels this view sees unoccluded.
    """

    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    K: np.ndarray
    T_world_cam: np.ndarray
    visible_fraction: float


class SceneFacts(ABC):
    """What the map measures about its objects, asked by text (metres, map frame). Every method but
    :meth:`count` raises :class:`~omnimap_core.interfaces.OmniMapError` when no object matches the
    text (``count`` then returns 0)."""

    @abstractmethod
    def count(self, text: str) -> int:
        """How many of the map's instances match ``text``."""

    @abstractmethod
    def colour(self, text: str) -> np.ndarray:
        """float64 [3]: the mean RGB in [0, 1] of the object's surface (the map's colours, at the
        median training frame's exposure)."""

    @abstractmethod
    def dimensions(self, text: str) -> dict:
        """``{"dimensions_m": [l, w, h], "height_above_floor_m", "footprint_m2", ...}``: the
        object's gravity-aligned box (``omnimap measure``'s keys)."""

    @abstractmethod
    def distance(self, first: str, second: str) -> dict:
        """``{"surface_distance_m", "centroid_distance_m", ...}`` between two objects."""

    @abstractmethod
    def location(self, text: str) -> dict:
        """``{"centroid": [x, y, z], "on": caption or "floor" or None, "near": caption or None,
        "near_distance_m"}``: where the object is, and what it stands on and is closest to."""


@dataclass
class Question:
    text: str
    #: the words the object was retrieved by (``object=``, or what :meth:`object_of` returned)
    object_text: str
    view: ObjectView
    facts: SceneFacts


@dataclass
class Answer:
    text: str
    #: in [0, 1]; below ``omnimap ask``'s ``min_confidence`` the next-best view is tried
    confidence: float
    #: JSON-serialisable values the answer rests on (written to ``answer.json``)
    evidence: dict = field(default_factory=dict)


class VisualQuestionAnswerer(ABC):
    def object_of(self, question: str) -> str | None:
        """The words naming the object ``question`` is about, when ``omnimap ask`` is not given
        ``object=``; None: this answerer cannot tell (the command then asks for ``object=``)."""
        return None

    @abstractmethod
    def answer(self, question: Question) -> Answer:
        """Answer ``question.text``. Raise OmniMapError for a question it cannot answer at all;
        return a low confidence when another view might do better."""
