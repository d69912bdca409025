"""CameraModel: maps a raw rendered image to what the sensor recorded (blur, exposure, ...)."""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np
import torch


class CameraModel(ABC):
    """Per-frame differentiable image formation applied after rasterization.

    Novel-view renders use the raw render C̄; the training loss sees :meth:`apply_view`'s
    output, and the evaluation scores input frames both raw and through the model (held-out
    frames through :meth:`predict_exposure`). Parameters are per input frame (the paper's four
    per-frame values); the model creates them the first time a frame index is seen.
    """

    @abstractmethod
    def apply(self, image: torch.Tensor, frame_index: int) -> torch.Tensor:
        """``image``: float [H, W, 3] raw render. Returns the modelled sensor image, same shape."""

    def apply_view(self, image: torch.Tensor, frame_index: int, depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
        """:meth:`apply` for a view whose geometry is known: ``depth`` float [H, W] the render's
        surface depth (0 where the render holds no surface), ``K`` [3, 3] its intrinsics (pixels).
        The trainer and the evaluation call this; a model whose image formation depends on the
        scene's geometry (parallax during the exposure) overrides it, the others inherit this,
        which ignores the geometry."""
        return self.apply(image, frame_index)

    def observe_pose(self, frame_index: int, T_world_cam: np.ndarray) -> None:
        """Every mapped frame's pose (camera-to-world, [4, 4]) as it arrives, in stream order, before
        the frame trains. A model whose image formation follows the camera's path between frames
        (the motion during an exposure) records what it needs; the others ignore it."""

    @abstractmethod
    def param_groups(self, frame_index: int) -> list[dict]:
        """torch.optim parameter groups (``{"params": [...], "lr": ...}``) of ``frame_index``'s
        parameters, to be added to the optimiser once when the frame first trains (possibly empty)."""

    def predict_exposure(self, image: torch.Tensor, frame_index: int) -> torch.Tensor:
        """The exposure a frame the model never trained (a held-out frame) is predicted to have,
        applied to ``image`` [H, W, 3]: the exposure of the trained frames nearest before and
        after it in the stream, interpolated by frame index (:func:`stream_neighbours`). Only the
        exposure: a frame's blur follows its own motion, which nothing fitted predicts. Models
        without an exposure return ``image``."""
        return image

    def normalise_exposure(self) -> float:
        """Fix the brightness gauge, and return the factor for the field's colours.

        A per-frame gain g and the field's colours c enter the training images only as g · c, so
        the field's brightness is free: the gains can drift together while the field darkens or
        brightens to match, and novel views (the raw render) come out too dark or too bright.
        A model with gains divides every trained frame's gain by their median m and returns m;
        the caller multiplies the field's colours by m, which leaves every modelled training image
        as it was and makes the raw render show the scene at the median frame's exposure.
        Models without a gain return 1.0 and change nothing."""
        return 1.0

    def state(self) -> dict[str, list[float]]:
        """Per-frame parameter values for the run's outputs (frame index -> values); {} if none."""
        return {}

    def state_dict(self) -> dict[str, np.ndarray]:
        """Every frame's parameters as named arrays (``state/camera.npz``); {} for a model without any."""
        return {}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        """Restore :meth:`state_dict` into a fresh model (the parameters' optimiser state is the
        Gaussian optimiser's)."""
        if state:
            raise NotImplementedError(f"{type(self).__name__} cannot load saved parameters: implement load_state_dict")


def stream_neighbours(frame_index: int, trained: list[int]) -> list[tuple[int, float]]:
    """(trained frame index, weight) of the trained frames nearest before and after
    ``frame_index``, weighted linearly by their index distance (weights sum to 1); the nearest
    one alone where the frame lies beyond either end; [] without trained frames."""
    below = [i for i in trained if i <= frame_index]
    above = [i for i in trained if i >= frame_index]
    if not below or not above:
        return [(max(below), 1.0)] if below else [(min(above), 1.0)] if above else []
    before, after = max(below), min(above)
    if before == after:
        return [(before, 1.0)]
    share = (frame_index - before) / (after - before)
    return [(before, 1.0 - share), (after, share)]
