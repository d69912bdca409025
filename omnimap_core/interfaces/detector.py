"""Detector: open-vocabulary 2-D detection (the paper uses YOLO-World)."""

from __future__ import annotations

from abc import ABC, abstractmethod

from .types import Detection, Frame


class Detector(ABC):
    @abstractmethod
    def detect(self, frame: Frame) -> list[Detection]:
        """Boxes in ``frame``'s pixel coordinates, after score threshold and NMS."""
