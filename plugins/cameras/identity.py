"""``identity`` camera model: the sensor image is the raw render (Ĉ = C̄), no parameters."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from omnimap_core.interfaces import CameraModel, PluginSpec, hookimpl


@dataclass
class IdentityCameraConfig:
    pass


class IdentityCamera(CameraModel):
    def __init__(self, config: IdentityCameraConfig):
        self.config = config

    def apply(self, image: torch.Tensor, frame_index: int) -> torch.Tensor:
        return image

    def param_groups(self, frame_index: int) -> list[dict]:
        return []


@hookimpl
def omnimap_camera_models():
    return [PluginSpec("identity", IdentityCamera, IdentityCameraConfig, "raw render, no sensor model")]
