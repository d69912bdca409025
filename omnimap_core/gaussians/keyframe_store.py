"""The keyframe buffer's images, with a bound on the memory they take.

The paper keeps every keyframe for supervision, and its N_key forces one every ``max_gap``
frames, so a robot that maps one building all day accumulates keyframes without end (about
8.6 MB each at 640x480: colour, depth and the sensor normals in float32). The store keeps the
newest keyframes in memory up to ``memory_budget_mb`` and writes the older ones to ``.npy``
files in a private temporary directory, from which a view is read back (from the page cache,
usually) each time it is drawn. The views come back bit-identical, so a run that spills
trains exactly as one that does not. The directory is removed when the store is closed or
collected, and at interpreter exit.
"""

from __future__ import annotations

import functools
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..interfaces import RenderCamera
from ..interfaces.errors import OmniMapError
from .fused_ssim import TargetStatistics, statistics_nbytes

#: the per-pixel images of a view, spilled as one ``.npy`` file each
IMAGES = ("rgb", "depth", "normals")


@dataclass
class TrainingView:
    """What a keyframe keeps for supervision (tensors on the optimiser's device)."""

    frame_index: int
    camera: RenderCamera
    rgb: torch.Tensor  # [H, W, 3]
    depth: torch.Tensor  # [H, W], 0 = invalid
    normals: torch.Tensor  # [H, W, 3] from the sensor depth

    @functools.cached_property
    def ssim_target(self) -> TargetStatistics:
        """The fused SSIM's statistics of ``rgb``, computed on first use and kept with the view. A
        view read back from disk is a new object and computes them again (they are not spilled)."""
        return TargetStatistics.of(self.rgb)

    @property
    def nbytes(self) -> int:
        """What the view holds in memory once trained on: its images and the fused SSIM's
        statistics (about 0.8 x the images; counted before they are computed, and under the torch
        SSIM, which never computes them, so that the keyframe budget bounds them)."""
        images = sum(getattr(self, name).element_size() * getattr(self, name).nelement() for name in IMAGES)
        return images + statistics_nbytes(*self.rgb.shape)


class KeyframeStore:
    """Keyframe views by frame index, in insertion order; the newest within ``memory_budget_mb``
    are held in memory, the others on disk (``memory_budget_mb=0``: all in memory).

    ``spill_dir`` is where the temporary directory is made (None: the system's temporary
    directory, ``$TMPDIR``)."""

    def __init__(self, memory_budget_mb: float, device: torch.device, spill_dir: str | None = None):
        if memory_budget_mb < 0:
            raise ValueError(f"keyframe_memory_mb: the keyframe buffer's memory budget must be >= 0 MB (0 = unbounded), "
                             f"got {memory_budget_mb}")
        self.budget_bytes = float(memory_budget_mb) * 2**20
        self.device = device
        self.spill_dir = spill_dir
        self._in_memory: dict[int, TrainingView] = {}
        #: frame index -> the view's camera (its images are on disk)
        self._on_disk: dict[int, RenderCamera] = {}
        self._order: list[int] = []
        self._memory_bytes = 0
        self._directory: tempfile.TemporaryDirectory | None = None

    def __len__(self) -> int:
        return len(self._order)

    def __contains__(self, index: int) -> bool:
        return index in self._in_memory or index in self._on_disk

    def __iter__(self) -> Iterator[int]:
        return iter(list(self._order))

    def __getitem__(self, index: int) -> TrainingView:
        if index in self._in_memory:
            return self._in_memory[index]
        camera = self._on_disk[index]
        images = {name: torch.from_numpy(np.load(self._path(index, name), allow_pickle=False)).to(self.device) for name in IMAGES}
        return TrainingView(index, camera, **images)

    def saved_arrays(self, index: int) -> tuple[RenderCamera, dict[str, np.ndarray]]:
        """The view's camera and images as numpy arrays for a state save: read-only memory maps of
        the files for a view on disk, so that saving the buffer does not load it back whole."""
        if index in self._in_memory:
            view = self._in_memory[index]
            return view.camera, {name: getattr(view, name).cpu().numpy() for name in IMAGES}
        return self._on_disk[index], {name: np.load(self._path(index, name), mmap_mode="r", allow_pickle=False) for name in IMAGES}

    @property
    def spilled(self) -> int:
        """How many keyframes are on disk."""
        return len(self._on_disk)

    @property
    def memory_bytes(self) -> int:
        """The bytes of the images held in memory."""
        return self._memory_bytes

    def add(self, view: TrainingView) -> None:
        index = int(view.frame_index)
        if index in self:
            raise ValueError(f"keyframe {index} is already in the buffer")
        self._in_memory[index] = view
        self._order.append(index)
        self._memory_bytes += view.nbytes
        if self.budget_bytes:
            for oldest in [i for i in self._order if i in self._in_memory]:
                if self._memory_bytes <= self.budget_bytes or oldest == index:
                    break
                self._spill(oldest)

    def clear(self) -> None:
        self.close()
        self._in_memory, self._on_disk, self._order, self._memory_bytes = {}, {}, [], 0

    def close(self) -> None:
        """Remove the spill directory (the on-disk views are gone with it)."""
        if self._directory is not None:
            self._directory.cleanup()
            self._directory = None

    def _spill(self, index: int) -> None:
        """Write the view's images, then drop them from memory (a failed write keeps the view)."""
        view = self._in_memory[index]
        try:
            if self._directory is None:
                self._directory = tempfile.TemporaryDirectory(prefix="omnimap-keyframes-", dir=self.spill_dir)
            for name in IMAGES:
                np.save(self._path(index, name), getattr(view, name).cpu().numpy(), allow_pickle=False)
        except OSError as exc:
            raise OmniMapError(f"keyframe buffer: cannot write keyframe {index} to disk in "
                          f"{self._directory.name if self._directory else self.spill_dir or tempfile.gettempdir()} ({exc}); "
                          "give gaussians.keyframe_spill_dir a directory with space, or raise gaussians.keyframe_memory_mb") from exc
        del self._in_memory[index]
        self._on_disk[index] = view.camera
        self._memory_bytes -= view.nbytes

    def _path(self, index: int, name: str) -> Path:
        return Path(self._directory.name) / f"{index}.{name}.npy"
