"""``blur_exposure`` camera model: the paper's motion-blur and exposure model (Sec. "Camera Modeling").

The sensor image is a weighted sum of the raw render and a translated copy of it,

    Ĉ = ω_trans · T(x_trans, y_trans)(C̄) + ω_raw · C̄,

where T moves the image content by (x_trans, y_trans) with bilinear interpolation (+x to the
right, +y down). The translated copy stands for the latent sharp image at the start of the
exposure (blur); ω_raw + ω_trans above / below 1 brightens / darkens (exposure). The four values
[ω_raw, ω_trans, x_trans, y_trans] are optimised per frame from [0.5, 0.5, 0, 0].

Shift unit. The official implementation translates through ``F.affine_grid``, whose translation
is in normalised image coordinates: one unit is half the image width (x) or height (y), so at
320 px wide x_trans = 0.01 is 1.6 px. Its shift learning rate (1e-3) belongs to that unit, where
Adam's ~lr-per-step moves a 320 px image ~0.16 px a step and reaches a blur of several pixels
within the tens to hundreds of steps a keyframe gets; the same rate in pixels would need
thousands of steps. The parameters are kept in that unit; :meth:`BlurExposureCamera.state`
reports the shift in pixels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from omnimap_core.interfaces import CameraModel, PluginSpec, hookimpl
from omnimap_core.interfaces.camera import stream_neighbours

#: the paper's initial [ω_raw, ω_trans] and [x_trans, y_trans]
INITIAL_WEIGHTS = (0.5, 0.5)
INITIAL_SHIFT = (0.0, 0.0)


@dataclass
class BlurExposureCameraConfig:
    #: Adam learning rate of ω_raw and ω_trans (official OmniMap implementation)
    lr_weights: float = 0.01
    #: Adam learning rate of x_trans and y_trans, in half-image units (official OmniMap
    #: implementation, where the shift is an ``F.affine_grid`` translation)
    lr_shift: float = 1e-3
    #: samples of the exposure's motion: 2 is the paper's model (the raw render and one copy
    #: shifted by the whole motion); N > 2 spreads ω_trans over N - 1 copies shifted by
    #: 1/(N-1), 2/(N-1), ..., 1 of the motion, the discretised integral of the paper's Eq. (blur)
    #: that a uniform motion blur is
    motion_samples: int = 2


def translate_image(image: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    """Move the content of ``image`` [H, W, C] by ``shift`` = (x, y) pixels, sub-pixel and
    differentiable in both: out(u, v) = image(u - x, v - y), bilinear, with the border pixels
    repeated where the source point falls outside the image: the values of ``F.grid_sample``
    (bilinear, border padding, align_corners), as two 1-D linear interpolations of slices (a
    translation's sample grid is regular). The gradients are grid_sample's too, but at a
    whole-pixel shift, where the derivative has a kink: there it is the one just below the shift
    (at shift - ε, both axes), where grid_sample's depends on how its normalised coordinates round."""
    shift = shift.to(image)
    return _shift_along(_shift_along(image, shift[0], dim=1), shift[1], dim=0)


def _shift_along(image: torch.Tensor, amount: torch.Tensor, dim: int) -> torch.Tensor:
    """out[i] = image(i - amount) along ``dim``: with m = ceil(amount) and g = m - amount in
    [0, 1), (1 - g) image[i - m] + g image[i - m + 1], indices clamped to the image."""
    whole = torch.ceil(amount.detach())
    fraction = whole - amount  # carries the gradient: d fraction / d amount = -1
    pixels = int(whole)
    return torch.lerp(_shift_whole(image, pixels, dim), _shift_whole(image, pixels - 1, dim), fraction)


def _shift_whole(image: torch.Tensor, pixels: int, dim: int) -> torch.Tensor:
    """out[i] = image[clamp(i - pixels)] along ``dim``, from slices: autograd differentiates
    them by slicing, where a gather's backward is a scatter-add."""
    size = image.shape[dim]
    pixels = max(-size, min(size, pixels))
    if pixels == 0:
        return image
    repeat = lambda edge, count: edge.expand(*[count if d == dim else -1 for d in range(image.dim())])
    if pixels > 0:
        return torch.cat([repeat(image.narrow(dim, 0, 1), pixels), image.narrow(dim, 0, size - pixels)], dim)
    return torch.cat([image.narrow(dim, -pixels, size + pixels), repeat(image.narrow(dim, size - 1, 1), -pixels)], dim)


class BlurExposureCamera(CameraModel):
    """Per-frame [ω_raw, ω_trans, x_trans, y_trans], created the first time a frame index is seen.

    The weights are not clamped to the paper's [0, 1]: the optimiser sees them unconstrained.
    The parameters (four floats a frame) live on the CPU and are moved to the image's device in
    :meth:`apply` (a differentiable copy), so they can be created before any image is seen.
    The shift is in half-image units (module docstring).
    """

    def __init__(self, config: BlurExposureCameraConfig):
        if isinstance(config.motion_samples, bool) or not isinstance(config.motion_samples, int) or config.motion_samples < 2:
            raise ValueError(f"camera.motion_samples: must be an integer >= 2, got {config.motion_samples!r}")
        self.config = config
        #: frame index -> (weights [ω_raw, ω_trans], shift [x_trans, y_trans]), leaf tensors
        self._frames: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
        #: frame index -> (width, height) of the images the frame's model was applied to
        self._image_sizes: dict[int, tuple[int, int]] = {}

    def _parameters(self, frame_index: int) -> tuple[torch.Tensor, torch.Tensor]:
        frame_index = int(frame_index)
        if frame_index not in self._frames:
            weights = torch.tensor(INITIAL_WEIGHTS, dtype=torch.float32, requires_grad=True)
            shift = torch.tensor(INITIAL_SHIFT, dtype=torch.float32, requires_grad=True)
            self._frames[frame_index] = (weights, shift)
        return self._frames[frame_index]

    def apply(self, image: torch.Tensor, frame_index: int) -> torch.Tensor:
        weights, shift = self._parameters(frame_index)
        height, width = image.shape[:2]
        self._image_sizes[int(frame_index)] = (width, height)
        weights = weights.to(image)
        shift_px = shift.to(image) * torch.tensor([width / 2.0, height / 2.0], dtype=image.dtype, device=image.device)
        copies = self.config.motion_samples - 1
        moved = translate_image(image, shift_px) if copies == 1 else \
            torch.stack([translate_image(image, shift_px * (k / copies)) for k in range(1, copies + 1)]).mean(dim=0)
        return weights[1] * moved + weights[0] * image

    def param_groups(self, frame_index: int) -> list[dict]:
        weights, shift = self._parameters(frame_index)
        return [
            {"params": [weights], "lr": self.config.lr_weights},
            {"params": [shift], "lr": self.config.lr_shift},
        ]

    def predict_exposure(self, image: torch.Tensor, frame_index: int) -> torch.Tensor:
        """The gain ω_raw + ω_trans of the trained neighbours, interpolated in its log."""
        neighbours = stream_neighbours(int(frame_index), sorted(self._image_sizes))
        if not neighbours:
            return image
        gains = {i: float(self._frames[i][0].detach().sum()) for i, _ in neighbours}
        if min(gains.values()) <= 0:
            raise ValueError(f"camera: frames {sorted(i for i, g in gains.items() if g <= 0)} have gains ω_raw + ω_trans <= 0 "
                             f"({gains}); no exposure can be predicted from them for frame {frame_index}")
        return image * math.exp(sum(weight * math.log(gains[i]) for i, weight in neighbours))

    def normalise_exposure(self) -> float:
        """The gain is ω_raw + ω_trans: both weights of every trained frame are divided by the
        median gain (their ratio, the blur, is unchanged)."""
        trained = [self._frames[i][0] for i in self._image_sizes]
        if not trained:
            return 1.0
        median = float(np.median([float(w.detach().sum()) for w in trained]))
        if not median > 0:
            return 1.0
        with torch.no_grad():
            for weights in trained:
                weights /= median
        return median

    def state(self) -> dict[str, list[float]]:
        """[ω_raw, ω_trans, x_trans, y_trans] with the shift in pixels, for every frame the model
        was applied to (frames whose parameters were only created are left out)."""
        result = {}
        for index, (weights, shift) in sorted(self._frames.items()):
            if index not in self._image_sizes:
                continue
            width, height = self._image_sizes[index]
            shift_px = shift.detach() * torch.tensor([width / 2.0, height / 2.0])
            result[str(index)] = [float(x) for x in torch.cat([weights.detach(), shift_px])]
        return result

    def image_motion_px(self) -> dict[int, float]:
        """Frame index -> the length of its shift (pixels), for the frames the model was applied to."""
        return {int(index): float(np.hypot(*values[2:])) for index, values in self.state().items()}

    def state_dict(self) -> dict[str, np.ndarray]:
        indices = sorted(self._frames)
        def stack(part: int) -> np.ndarray:  # 0: the weights, 1: the shift of every frame
            return torch.stack([self._frames[i][part].detach() for i in indices]).numpy() if indices else np.zeros((0, 2), np.float32)

        applied = [i for i in indices if i in self._image_sizes]
        return {"frames": np.array(indices, np.int64), "weights": stack(0), "shift": stack(1),
                "applied_frames": np.array(applied, np.int64),
                "applied_sizes": np.array([self._image_sizes[i] for i in applied], np.int64).reshape(-1, 2)}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        self._frames = {int(i): (torch.tensor(w, requires_grad=True), torch.tensor(t, requires_grad=True))
                        for i, w, t in zip(state["frames"], state["weights"], state["shift"])}
        self._image_sizes = {int(i): (int(w), int(h)) for i, (w, h) in zip(state["applied_frames"], state["applied_sizes"])}


@hookimpl
def omnimap_camera_models():
    return [PluginSpec("blur_exposure", BlurExposureCamera, BlurExposureCameraConfig,
                       "per-frame blur (shifted copy) and exposure (weights) model of the paper")]
