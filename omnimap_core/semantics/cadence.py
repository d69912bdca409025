"""Which frames the 2-D front end and the instance fusion run on (``fusion.cadence``).

``frames`` is the official implementation's: every ``instance_skip``-th frame. Its share of views
depends on the trajectory and the frame rate: a sparser sequence of the same room gets fewer looks
at each object, and objects seen in few semantic frames are not exported (fusion.min_observations,
and its visibility-normalised relaxation, semantics/export.py). ``motion`` takes a frame whenever the camera has moved ``semantic_translation_m`` or
turned ``semantic_rotation_deg`` since the last semantic frame, so that the views fused depend on
what the camera did, not on how often it was sampled.
"""

from __future__ import annotations

import math

import numpy as np

from ..interfaces.errors import ConfigError

CADENCES = ("frames", "motion")


class SemanticCadence:
    def __init__(self, mode: str, instance_skip: int, translation_m: float, rotation_deg: float):
        if mode not in CADENCES:
            raise ConfigError(f"fusion.cadence: must be one of {', '.join(CADENCES)}, got {mode!r}")
        if instance_skip < 1:
            raise ConfigError(f"fusion.instance_skip: must be >= 1, got {instance_skip}")
        if not translation_m > 0 or not rotation_deg > 0:
            raise ConfigError(f"fusion.semantic_translation_m / semantic_rotation_deg: must be > 0, got {translation_m}, {rotation_deg}")
        self.mode, self.instance_skip = mode, instance_skip
        self.translation_m, self.cos_rotation = translation_m, math.cos(math.radians(rotation_deg))
        self._last_pose: np.ndarray | None = None  # camera-to-world of the last semantic frame (motion)

    def due(self, frame_index: int, T_world_cam: np.ndarray) -> bool:
        """Whether this frame is semantic; call once per integrated frame, in stream order."""
        if self.mode == "frames":
            return frame_index % self.instance_skip == 0
        last = self._last_pose
        if last is not None:
            moved = np.linalg.norm(T_world_cam[:3, 3] - last[:3, 3]) >= self.translation_m
            # cos of the turn between the two orientations: (trace(R0^T R1) - 1) / 2
            turned = (np.trace(last[:3, :3].T @ T_world_cam[:3, :3]) - 1.0) / 2.0 <= self.cos_rotation
            if not (moved or turned):
                return False
        self._last_pose = np.array(T_world_cam, np.float64)
        return True

    def replay(self, frame_indices, poses) -> None:
        """Rebuild the state from the frames integrated so far (a restored map's camera track)."""
        self._last_pose = None
        for index, T in zip(frame_indices, poses):
            self.due(int(index), T)
