"""Keyframe discrimination (the paper's unregistered-voxel ratio τ_t plus temporal density).

Every voxel carries a registered flag r(v), false until a keyframe that observes it enters the
buffer. For frame t with observed voxels V_t (the voxels of its valid depth pixels),
τ_t = |{v ∈ V_t : not r(v)}| / |V_t|. The frame becomes a keyframe when τ_t >= threshold, or
when ``max_gap`` frames have passed without one; never sooner than ``min_gap`` frames after the
previous keyframe. The first frame is always a keyframe.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..keytable import KeyTable, pack_keys, unique_keys


@dataclass
class KeyframeDecision:
    is_keyframe: bool
    unregistered_ratio: float
    reason: str  # "first", "unregistered", "max_gap" or "" (not a keyframe)


class KeyframeSelector:
    def __init__(self, threshold: float, max_gap: int, min_gap: int):
        if not 0.0 <= threshold <= 1.0:
            raise ValueError(f"keyframe threshold must lie in [0, 1], got {threshold}")
        if max_gap < 1 or min_gap < 0 or min_gap > max_gap:
            raise ValueError(f"keyframe gaps need 0 <= min_gap <= max_gap and max_gap >= 1, got {min_gap}, {max_gap}")
        self.threshold, self.max_gap, self.min_gap = threshold, max_gap, min_gap
        self.registered = KeyTable()  # keys of registered voxels
        self.keyframes: list[int] = []
        self.frames_since_keyframe = 0

    def restore(self, registered_keys: torch.Tensor, keyframes: list[int], frames_since_keyframe: int) -> None:
        """Continue from a saved selector (``registered.keys``, ``keyframes``, ``frames_since_keyframe``)."""
        self.registered = KeyTable()
        self.registered.append_codes(pack_keys(registered_keys))
        self.keyframes, self.frames_since_keyframe = list(keyframes), int(frames_since_keyframe)

    def observe(self, frame_index: int, observed_keys: torch.Tensor) -> KeyframeDecision:
        """Decide for one frame from its observed voxel keys int64 [M, 3]; registers them if kept."""
        keys = unique_keys(observed_keys) if len(observed_keys) else observed_keys.reshape(0, 3).long()
        unregistered = self.registered.find(keys) < 0
        ratio = float(unregistered.float().mean()) if len(keys) else 0.0
        self.frames_since_keyframe += 1
        if not self.keyframes:
            reason = "first"
        elif self.frames_since_keyframe < self.min_gap:
            reason = ""
        elif ratio >= self.threshold:
            reason = "unregistered"
        elif self.frames_since_keyframe >= self.max_gap:
            reason = "max_gap"
        else:
            reason = ""
        if reason:
            self.registered.insert(keys[unregistered])
            self.keyframes.append(frame_index)
            self.frames_since_keyframe = 0
        return KeyframeDecision(bool(reason), ratio, reason)
