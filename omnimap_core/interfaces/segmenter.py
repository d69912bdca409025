"""SegmenterCaptioner: instance masks with captions (the paper uses TAP prompted by boxes)."""

from __future__ import annotations

from abc import ABC, abstractmethod

from .types import Detection, Frame, InstanceMask


class SegmenterCaptioner(ABC):
    #: True if :meth:`segment` needs the detector's boxes; False for self-contained front ends
    #: (e.g. masks read from a dataset).
    needs_detections: bool = True

    def bind_dataset(self, class_names: dict[int, str]) -> None:
        """Called once before the stream starts with the dataset's GT class names (may be empty)."""

    @abstractmethod
    def segment(self, frame: Frame, detections: list[Detection]) -> list[InstanceMask]:
        """Masks at ``frame``'s resolution, one per instance, each with a caption."""
