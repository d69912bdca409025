"""Instance fusion of one frame's masks into the map (Algorithms 1 and 2 of the paper).

For each mask m^k (with caption embedding f^k): its voxel region V_m (Eq. pixel2voxel, after
removing depth outliers), then association against the map *before* this frame (the masks are
conditionally independent given M_{t-1}), then map evolution: the counting update of V_m's voxels
with the associated id and the codebook update weighted by credibility A·R.

Two association strategies share this frame loop:

* ``probabilistic`` (the paper): S_geo from the voxels' instance tuples θ (ICSM counts);
* ``iou`` (ConceptGraphs-style, for comparison): each voxel carries one hard label (last
  assignment wins) and S_geo is the IoU of V_m with the voxels labelled γ.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import torch

from ..geometry import pixel_voxel_keys
from ..interfaces import Frame, InstanceMask, VolumetricBackend
from ..interfaces.errors import ConfigError
from ..keytable import KeyTable, pack_keys
from . import fusion_kernel
from .codebook import Codebook
from .equations import association_score, credibility, embedding_similarity, visibility_ratio
from .instance_voxels import InstanceVoxelMap


@dataclass
class FusionConfig:
    #: probabilistic (the paper's ICSM) | iou (ConceptGraphs-style hard labels, for comparison)
    strategy: str = "probabilistic"
    #: weights of S_geo and S_emb in A (official implementation: 0.8 / 0.2)
    w_geo: float = 0.8
    w_emb: float = 0.2
    #: instance fusion threshold ξ (official: 0.4 on Replica, 0.2 on ScanNet)
    threshold: float = 0.4
    #: id slots per voxel (official: 3, plus one overflow count)
    slots: int = 3
    #: back-projected points whose depth is further than this many robust standard deviations
    #: (1.4826 MAD) from the mask's median depth are outliers (mixed pixels at mask borders)
    outlier_sigmas: float = 3.0
    #: ... but never closer than this to the median, metres
    outlier_min_m: float = 0.05
    #: masks whose region has fewer voxels are ignored
    min_region_voxels: int = 5
    #: a semantic frame is a view of an instance (``Codebook.views``, for the visibility-normalised
    #: export) when a mask is associated with it or the frame's depth lands in at least this share
    #: of the instance's voxels (and in min_region_voxels of them): about what one side of an object
    #: is of its surface (project choice). An instance larger than any one view (a floor, a long
    #: counter) is then viewed only where it is observed
    view_fraction: float = 0.25
    #: run the per-frame loops (the frame's voxels, mask regions, label counts, counting update)
    #: compiled when a C++ compiler is there (fusion_kernel.py); false, or no compiler: their numpy
    #: reference, same results
    compiled: bool = True


@dataclass
class Association:
    instance_id: int
    score: float  # A of the chosen instance (1.0 for a new one)
    is_new: bool
    region_voxels: int


class HardLabelVoxelMap:
    """One instance id per voxel, overwritten by the latest assignment (the ``iou`` baseline)."""

    def __init__(self):
        self.table = KeyTable()
        self.ids = torch.zeros(0, dtype=torch.long)

    def __len__(self) -> int:
        return len(self.table)

    def append(self, codes: torch.Tensor) -> torch.Tensor:
        """Rows for packed voxel codes [n] not in the map yet (unique)."""
        rows = self.table.append_codes(codes)
        self.ids = torch.cat([self.ids, torch.full((len(rows),), -1, dtype=torch.long)])
        return rows

    def observe_rows(self, rows: torch.Tensor, ids: torch.Tensor) -> None:
        """Label rows with ids; where a row appears several times the last assignment wins."""
        reversed_rows = rows.flip(0).numpy()
        _, last = np.unique(reversed_rows, return_index=True)
        keep = torch.from_numpy(len(rows) - 1 - last)
        self.ids[rows[keep]] = ids[keep]

    def region_scores(self, rows: torch.Tensor, owner: torch.Tensor, num_regions: int, num_instances: int,
                      sizes: torch.Tensor) -> torch.Tensor:
        """IoU of each region with the voxels labelled γ: |V_m ∩ V_γ| / |V_m ∪ V_γ|, [K, G + 1]."""
        width = num_instances + 1
        ids = torch.where(rows >= 0, self.ids[rows.clamp(min=0)] if len(self.ids) else rows, torch.full_like(rows, -1))
        valid = ids >= 0
        inter = torch.bincount((owner * width + ids)[valid], minlength=num_regions * width).reshape(num_regions, width).double()
        region_voxels = torch.bincount(owner, minlength=num_regions).double()
        union = region_voxels[:, None] + sizes.double()[None, :] - inter
        return torch.where(union > 0, inter / union.clamp(min=1), torch.zeros_like(inter))

    def labels(self):
        return self.table.keys, self.ids, (self.ids >= 0).double()

    def label_counts(self, rows: torch.Tensor, num_instances: int) -> np.ndarray:
        ids = self.ids[rows[rows >= 0]].numpy()
        return np.bincount(ids[ids >= 0], minlength=num_instances + 1)[: num_instances + 1]

    def voxels_per_instance(self, num_instances: int) -> torch.Tensor:
        return torch.bincount(self.ids[self.ids >= 0], minlength=num_instances + 1)[: num_instances + 1]

    def state(self) -> dict[str, np.ndarray]:
        return {"voxel_keys": self.table.keys.numpy(), "slot_ids": self.ids[:, None].numpy(),
                "slot_counts": (self.ids >= 0).long()[:, None].numpy(), "overflow_counts": np.zeros(len(self.ids), np.int64)}

    def state_dict(self) -> dict[str, np.ndarray]:
        return {"voxel_keys": self.table.keys.numpy(), "ids": self.ids.numpy()}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        self.table = KeyTable()
        self.table.append_codes(pack_keys(torch.from_numpy(state["voxel_keys"]).long().reshape(-1, 3)))
        self.ids = torch.from_numpy(state["ids"]).long()


def _median(values: np.ndarray) -> float:
    """np.median of a non-empty 1-D array through one np.partition (np.median's overhead is most of its cost here)."""
    n = len(values)
    lower, upper = np.partition(values, [(n - 1) // 2, n // 2])[[(n - 1) // 2, n // 2]]
    return (float(lower) + float(upper)) / 2


@dataclass
class FrameVoxels:
    """The voxels a frame's depth lands in (:meth:`InstanceFusion.frame_voxels`)."""

    linear: np.ndarray  # int64 [H * W]: each pixel's voxel as an index into the frame's voxel box, -1 without depth
    box_size: int
    voxels: np.ndarray  # int64 [V]: the sorted unique box indices of the pixels with depth
    codes: torch.Tensor  # int64 [V]: their packed voxel keys


class InstanceFusion:
    def __init__(self, config: FusionConfig, embedding_dim: int):
        if config.strategy not in ("probabilistic", "iou"):
            raise ConfigError(f"fusion.strategy: must be 'probabilistic' or 'iou', got '{config.strategy}'")
        if config.slots < 1:
            raise ConfigError(f"fusion.slots: must be >= 1, got {config.slots}")
        if not 0 < config.view_fraction <= 1:
            raise ConfigError(f"fusion.view_fraction: must be in (0, 1], got {config.view_fraction}")
        # a plain dataclass: attribute access on an OmegaConf node costs ~40 µs, ~2 ms a frame here
        self.config = FusionConfig(**{f.name: getattr(config, f.name) for f in fields(FusionConfig)})
        self.codebook = Codebook(embedding_dim)
        self.kernel = fusion_kernel.library()[0] if self.config.compiled else None
        self.voxels = InstanceVoxelMap(config.slots, self.kernel) if config.strategy == "probabilistic" else HardLabelVoxelMap()

    def state_dict(self) -> dict[str, np.ndarray]:
        """The voxels' instance evidence (``voxel.*``) and the codebook (``codebook.*``)."""
        return {**{f"voxel.{k}": v for k, v in self.voxels.state_dict().items()},
                **{f"codebook.{k}": v for k, v in self.codebook.state_dict().items()}}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        part = lambda prefix: {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}
        self.voxels.load_state_dict(part("voxel."))
        self.codebook.load_state_dict(part("codebook."))

    # --- Eq. (pixel2voxel) ----------------------------------------------------------------
    def pixel_voxels(self, frame: Frame, volume: VolumetricBackend, pixel_keys: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The voxel of every pixel's back-projected depth point (``pixel_keys``, the frame's
        :func:`~omnimap_core.geometry.pixel_voxel_keys`, computed here where not given), as a linear
        index int64 [H * W] into the frame's voxel bounding box (-1 where depth is 0), with the
        box's lowest key and extent: a mask's voxels are then a lookup, and (mask, voxel) pairs fit
        one int64 for a single unique.
        """
        keys = pixel_voxel_keys(frame.depth, frame.K, frame.T_world_cam, volume) if pixel_keys is None else pixel_keys
        valid = frame.depth.ravel() > 0
        # the box of all pixels' keys (those without depth sit at the camera centre): it holds the valid ones
        columns = [np.ascontiguousarray(keys[:, axis]) for axis in range(3)]
        low = np.array([c.min() for c in columns])
        extent = np.array([c.max() for c in columns]) - low + 1
        linear = ((columns[0] - low[0]) * extent[1] + columns[1] - low[1]) * extent[2] + columns[2] - low[2]
        return np.where(valid, linear, -1), low, extent

    def frame_voxels(self, frame: Frame, volume: VolumetricBackend, pixel_keys: np.ndarray | None = None) -> FrameVoxels:
        """The voxels the frame's depth lands in, from its :meth:`pixel_voxels`."""
        linear, low, extent = self.pixel_voxels(frame, volume, pixel_keys)
        box_size = int(np.prod(extent))
        if self.kernel is not None:
            voxels = fusion_kernel.frame_voxels(self.kernel, linear, frame.width, box_size)
        else:
            hit = linear[linear >= 0]
            voxels = np.unique(hit[np.r_[True, hit[1:] != hit[:-1]]] if len(hit) else hit)  # neighbours in a row mostly share a voxel
        keys = np.stack(np.unravel_index(voxels, tuple(extent)), axis=1) + low
        return FrameVoxels(linear, box_size, voxels, pack_keys(torch.from_numpy(keys)))

    def mask_regions(self, frame: Frame, masks: list[InstanceMask], volume: VolumetricBackend,
                     pixel_keys: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """V_m of every mask at once: packed voxel codes int64 [N] and the mask index of each int64 [N],
        sorted by mask, unique within a mask.

        A mask's pixels with valid depth, less its depth outliers (further than ``outlier_sigmas``
        robust standard deviations, 1.4826 MAD, from the mask's median depth, and further than
        ``outlier_min_m``), back-projected into voxels. Masks may overlap.
        """
        voxels = self.frame_voxels(frame, volume, pixel_keys)
        position, owner = self._mask_regions(masks, frame.depth, voxels)
        return voxels.codes[position].numpy(), owner

    def _mask_regions(self, masks: list[InstanceMask], depth: np.ndarray, voxels: FrameVoxels) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`mask_regions` as positions in ``voxels.voxels`` (a mask's voxels are some of the frame's)."""
        if not masks:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        if self.kernel is not None:
            pairs = fusion_kernel.mask_regions(self.kernel, [m.mask for m in masks], depth, voxels.linear, voxels.box_size,
                                               self.config.outlier_sigmas, self.config.outlier_min_m)
        else:
            pairs = self._mask_pairs(masks, depth.ravel(), voxels.linear, voxels.box_size)
        owner, voxel = np.divmod(pairs, voxels.box_size)
        return np.searchsorted(voxels.voxels, voxel), owner

    def instances_in_view(self, voxels: FrameVoxels, rows: torch.Tensor | None = None) -> np.ndarray:
        """Ids of the map's instances a frame views: its depth lands in at least ``view_fraction``
        of an instance's voxels, and in at least ``min_region_voxels`` (a mask covering the
        instance would have about that many). A surface behind another surface gets no pixel, so
        occluded parts do not count. ``rows``: the frame's voxels' rows in the map, where known."""
        n_instances = len(self.codebook)
        if n_instances == 0:
            return np.zeros(0, np.int64)
        rows = self.voxels.table.find_codes(voxels.codes) if rows is None else rows
        in_view = self.voxels.label_counts(rows, n_instances)
        sizes = self.voxels.voxels_per_instance(n_instances).numpy()
        needed = np.maximum(self.config.min_region_voxels, self.config.view_fraction * sizes)
        return np.flatnonzero((sizes > 0) & (in_view >= needed))

    def _mask_pairs(self, masks: list[InstanceMask], depth: np.ndarray, linear: np.ndarray, box_size: int) -> np.ndarray:
        """The numpy reference of fusion_kernel.mask_regions: sorted unique mask * box_size + voxel keys."""
        pixels = [np.flatnonzero(m.mask.ravel()) for m in masks]
        pixels = [p[linear[p] >= 0] for p in pixels]
        kept = []
        for p in pixels:
            d = depth[p]
            if len(d):
                deviation = np.abs(d - _median(d))
                p = p[deviation <= max(self.config.outlier_sigmas * 1.4826 * _median(deviation), self.config.outlier_min_m)]
            kept.append(p)
        owner = np.repeat(np.arange(len(masks)), [len(p) for p in kept])
        pairs = owner * box_size + linear[np.concatenate(kept)]
        # neighbouring pixels of a row mostly share a voxel: drop repeats before sorting (~3x fewer)
        pairs = np.sort(pairs[np.r_[True, pairs[1:] != pairs[:-1]]] if len(pairs) else pairs)
        return pairs[np.r_[True, pairs[1:] != pairs[:-1]]] if len(pairs) else pairs

    # --- Algorithm 1 + Algorithm 2 --------------------------------------------------------
    def integrate(self, frame: Frame, masks: list[InstanceMask], volume: VolumetricBackend,
                  pixel_keys: np.ndarray | None = None) -> list[Association]:
        """Associate all masks against M_{t-1} (batched over masks), then evolve the map.
        ``pixel_keys``: the frame's per-pixel voxel keys where the caller has them (``VoxelUpdate.pixel_keys``)."""
        # Many small tensor ops: on 2 cores one torch thread is faster than two (the thread
        # hand-off costs more than it saves at these sizes; benchmarks/RESULTS.md, notes).
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            return self._integrate(frame, masks, volume, pixel_keys)
        finally:
            torch.set_num_threads(threads)

    def _integrate(self, frame: Frame, masks: list[InstanceMask], volume: VolumetricBackend,
                   pixel_keys: np.ndarray | None) -> list[Association]:
        depth_voxels = self.frame_voxels(frame, volume, pixel_keys)
        frame_rows = self.voxels.table.find_codes(depth_voxels.codes)  # rows in M_{t-1}; -1 = voxel not yet in the map
        in_view = self.instances_in_view(depth_voxels, frame_rows)  # of M_{t-1}, as the association
        position, owner = self._mask_regions(masks, frame.depth, depth_voxels)
        region_voxels = np.bincount(owner, minlength=len(masks))
        large = region_voxels >= self.config.min_region_voxels
        used = np.flatnonzero(large)
        if len(used) == 0:
            self.codebook.count_views(in_view)
            return []
        keep = large[owner]
        used_row = np.cumsum(large) - 1  # mask index -> row among the used
        position, owner = torch.from_numpy(position[keep]), torch.from_numpy(used_row[owner[keep]])
        codes, rows = depth_voxels.codes[position], frame_rows[position]
        n_instances = len(self.codebook)
        sizes = self.voxels.voxels_per_instance(n_instances)  # of M_{t-1}, for R and IoU
        s_geo = self.voxels.region_scores(rows, owner, len(used), n_instances, sizes)
        embeddings = torch.from_numpy(np.stack([masks[k].embedding for k in used]))
        s_emb = torch.zeros_like(s_geo)
        s_emb[:, 1:] = embedding_similarity(self.codebook.embeddings, embeddings)
        scores = association_score(s_geo, s_emb, self.config.w_geo, self.config.w_emb)
        scores[:, 0] = -np.inf
        best_score, best = scores.max(dim=1)
        seen = (s_geo.max(dim=1).values > 0).tolist()
        sizes_list, best_list, best_score_list = sizes.tolist(), best.tolist(), best_score.tolist()
        associations, assigned = [], []
        for i, k in enumerate(used.tolist()):  # live map evolution, mask by mask in the front end's order
            mask, voxels = masks[k], int(region_voxels[k])
            known = n_instances > 0 and seen[i] and best_score_list[i] > self.config.threshold
            if known:
                instance_id, score = best_list[i], best_score_list[i]
                ratio = visibility_ratio(voxels, sizes_list[instance_id])
                self.codebook.update(instance_id, embeddings[i], credibility(score, ratio), mask.caption)
            else:
                instance_id, score = self.codebook.add(embeddings[i], mask.caption), 1.0
            assigned.append(instance_id)
            associations.append(Association(instance_id, score, not known, voxels))
        # a new instance's first view is counted when it is created
        self.codebook.count_views(np.union1d(in_view, [a.instance_id for a in associations if not a.is_new]))
        missing = rows < 0
        if missing.any():  # one index update per frame, for the voxels the map does not have yet
            new_codes = torch.unique(codes[missing])
            new_rows = self.voxels.append(new_codes)
            rows[missing] = new_rows[torch.searchsorted(new_codes, codes[missing])]
        self.voxels.observe_rows(rows, torch.tensor(assigned)[owner])
        return associations
