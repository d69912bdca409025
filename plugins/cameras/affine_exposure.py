"""``affine_exposure`` camera model: a per-frame affine brightness change Ĉ = exp(a) · C̄ + b.

A scalar gain exp(a) and a per-channel offset b per frame, both starting at 0 (Ĉ = C̄): the
exposure compensation of the official OmniMap implementation, without the blur term of
``blur_exposure``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from omnimap_core.interfaces import CameraModel, PluginSpec, hookimpl
from omnimap_core.interfaces.camera import stream_neighbours


@dataclass
class AffineExposureCameraConfig:
    #: Adam learning rate of a and b (the official OmniMap implementation's exposure lr)
    lr: float = 0.02


class AffineExposureCamera(CameraModel):
    """Per-frame log-gain a [1] and offset b [3], created the first time a frame index is seen.

    As in ``blur_exposure``, the parameters live on the CPU and are moved to the image's device
    in :meth:`apply` (a differentiable copy).
    """

    def __init__(self, config: AffineExposureCameraConfig):
        self.config = config
        #: frame index -> (log gain a [1], offset b [3]), leaf tensors
        self._frames: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}

    def _parameters(self, frame_index: int) -> tuple[torch.Tensor, torch.Tensor]:
        frame_index = int(frame_index)
        if frame_index not in self._frames:
            self._frames[frame_index] = (torch.zeros(1, requires_grad=True), torch.zeros(3, requires_grad=True))
        return self._frames[frame_index]

    def apply(self, image: torch.Tensor, frame_index: int) -> torch.Tensor:
        log_gain, offset = self._parameters(frame_index)
        return torch.exp(log_gain.to(image)) * image + offset.to(image)

    def param_groups(self, frame_index: int) -> list[dict]:
        return [{"params": list(self._parameters(frame_index)), "lr": self.config.lr}]

    def predict_exposure(self, image: torch.Tensor, frame_index: int) -> torch.Tensor:
        """a and b of the trained neighbours, interpolated."""
        neighbours = stream_neighbours(int(frame_index), sorted(self._frames))
        if not neighbours:
            return image
        log_gain = sum(weight * self._frames[i][0].detach() for i, weight in neighbours)
        offset = sum(weight * self._frames[i][1].detach() for i, weight in neighbours)
        return torch.exp(log_gain.to(image)) * image + offset.to(image)

    def normalise_exposure(self) -> float:
        """The gain is exp(a): every frame's a is lowered by the log of the median gain."""
        if not self._frames:
            return 1.0
        median = float(np.median([math.exp(float(a.detach()[0])) for a, _ in self._frames.values()]))
        with torch.no_grad():
            for log_gain, _ in self._frames.values():
                log_gain -= math.log(median)
        return median

    def state(self) -> dict[str, list[float]]:
        return {str(index): [float(x) for x in torch.cat([log_gain, offset]).detach()]
                for index, (log_gain, offset) in sorted(self._frames.items())}

    def state_dict(self) -> dict[str, np.ndarray]:
        indices = sorted(self._frames)
        return {"frames": np.array(indices, np.int64),
                "log_gain": np.array([self._frames[i][0].detach().numpy() for i in indices], np.float32).reshape(-1, 1),
                "offset": np.array([self._frames[i][1].detach().numpy() for i in indices], np.float32).reshape(-1, 3)}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        self._frames = {int(i): (torch.tensor(a, requires_grad=True), torch.tensor(b, requires_grad=True))
                        for i, a, b in zip(state["frames"], state["log_gain"], state["offset"])}


@hookimpl
def omnimap_camera_models():
    return [PluginSpec("affine_exposure", AffineExposureCamera, AffineExposureCameraConfig,
                       "per-frame exposure exp(a)·C + b")]
