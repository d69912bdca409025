"""CameraModel: maps a raw rendered image to what the sensor recorded (blur, exposure, ...)."""

from __future__ import annotations

from abc import ABC, abstractmethod

import torch


class CameraModel(ABC):
    """Per-frame differentiable image formation applied after rasterization.

    Novel-view renders and evaluation use the raw render; only the training loss sees
    :meth:`apply`'s output.
    """

    @abstractmethod
    def apply(self, image: torch.Tensor, frame_index: int) -> torch.Tensor:
        """``image``: float [H, W, 3] raw render. Returns the modelled sensor image, same shape."""

    @abstractmethod
    def parameters(self, frame_index: int) -> list[torch.Tensor]:
        """The tensors the optimiser should update for ``frame_index`` (possibly empty)."""
