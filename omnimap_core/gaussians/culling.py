"""Visible-set culling: the Gaussians a view can show, found through cells of the map.

A rasterizer projects every Gaussian it is given, so a view of a large map would pay for all of
it. :class:`CellIndex` groups the Gaussians into cells (cubes of ``cell_size`` metres, by their
centre when they were grouped) and keeps, per cell, the box of its members' current centres and
their largest standard deviation. A view then tests the cells, not the Gaussians, and hands the
rasterizer only the members of the cells it cannot rule out: per view the cost is that of the
cells and of what is visible, not of the map.

The test is conservative for the rasterizers' shared projection
(:func:`~omnimap_core.gaussians.projection.project_gaussians`: a Gaussian is composited only if
its centre is beyond ``camera.near`` and its square of radius ``ceil(e·sqrt(λ_max))`` touches
the image, e ≤ sqrt(2 ln 255), λ_max of the 2D covariance J W Σ Wᵀ Jᵀ + 0.3 I with the Jacobian's
x/z, y/z clamped): with s the largest standard deviation, sqrt(λ_max) ≤ ‖J‖_F s + sqrt(0.3) and
‖J‖_F ≤ G / z, G = sqrt(fx² (1 + lim_x²) + fy² (1 + lim_y²)). For the image's left edge that
gives a plane test linear in the camera-frame centre (x, z):

    fx x + (cx + m) z + e G s >= 0      (m = e sqrt(0.3) + 1 + MARGIN_PX, the 1 for the ceil)

and likewise for the other three edges; a cell all of whose box fails one edge's test, or lies
wholly at z <= near, holds no Gaussian the rasterizer would composite. So rendering the kept
subset gives the same image and the same gradients as rendering everything (tested).

Membership is fixed when Gaussians are grouped; only the boxes follow the optimiser, so a
Gaussian that drifts out of its cube only loosens its cell's box. :meth:`CellIndex.refresh`
recomputes the boxes of the cells marked moved (:meth:`CellIndex.mark_moved`) and of new ones:
an optimiser step that updated only the Gaussians of some cells pays for those cells alone. The
culled subset renders as the whole set only while every change of the centres and scales has
been marked (the optimiser marks its own steps and marks every cell after any change it did not
make itself). Gaussians added later get cells of their own (:meth:`append`); the
index is regrouped from scratch when such cells have doubled the count of a fresh grouping.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..interfaces.rasterizer import ALPHA_THRESHOLD, RenderCamera
from ..keytable import pack_keys
from .projection import FOV_CLAMP, LOW_PASS_VARIANCE

#: the largest Mahalanobis extent of a splat's square: sqrt(2 ln(255 · opacity)) at opacity 1
SPLAT_EXTENT = math.sqrt(2.0 * math.log(1.0 / ALPHA_THRESHOLD))
#: pixels added to every edge's test beyond the radius's ceil: a +0.5 px pixel-centre convention
#: (gsplat) and float rounding
MARGIN_PX = 1.0
#: relative slack on the cells' largest standard deviation (torch's exp vs a kernel's expf)
SCALE_SLACK = 1e-3


def _cells_of(means: torch.Tensor, cell_size: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(order, lengths): the rows of ``means`` grouped by cube (ascending row within a cube), and
    each cube's member count."""
    codes = pack_keys(torch.floor(means.detach().cpu().double() / cell_size).long())
    _, cell, lengths = torch.unique(codes, return_inverse=True, return_counts=True)
    return torch.argsort(cell, stable=True), lengths


class CellIndex:
    """Cells over N Gaussians (rows 0..N-1 of the optimiser's parameters). The index lives on the
    CPU whatever the parameters' device; :meth:`visible` returns CPU rows."""

    def __init__(self, cell_size: float):
        if not cell_size > 0:
            raise ValueError(f"cell size must be > 0 metres, got {cell_size}")
        self.cell_size = float(cell_size)
        self.order = torch.zeros(0, dtype=torch.long)  # rows, cell after cell
        self.offsets = torch.zeros(1, dtype=torch.long)  # cell c's rows: order[offsets[c]:offsets[c + 1]]
        self.cell = torch.zeros(0, dtype=torch.long)  # each row's cell
        self._cells_when_grouped = 0
        self.lower = self.upper = torch.zeros((0, 3), dtype=torch.float64)
        self.largest_log_scale = torch.zeros(0)
        self.sigma = torch.zeros(0, dtype=torch.float64)
        self._moved = torch.zeros(0, dtype=torch.bool)  # cells whose boxes no longer hold

    def __len__(self) -> int:
        return len(self.order)

    @property
    def cells(self) -> int:
        return len(self.offsets) - 1

    def regroup(self, means: torch.Tensor) -> None:
        """Group every Gaussian afresh (after Gaussians were removed, or to compact appended cells)."""
        order, lengths = _cells_of(means, self.cell_size)
        self.order = order
        self.offsets = torch.cat([torch.zeros(1, dtype=torch.long), torch.cumsum(lengths, 0)])
        self._cells_when_grouped = self.cells
        self._index_rows(renumbered=True)

    def append(self, means: torch.Tensor) -> None:
        """Give the Gaussians in rows len(self).. of ``means`` (newly added) cells of their own."""
        start = len(self)
        if len(means) == start:
            return
        if self.cells + 1 > 2 * max(self._cells_when_grouped, 1):
            self.regroup(means)
            return
        order, lengths = _cells_of(means[start:], self.cell_size)
        self.order = torch.cat([self.order, order + start])
        self.offsets = torch.cat([self.offsets, self.offsets[-1] + torch.cumsum(lengths, 0)])
        self._index_rows()

    def _index_rows(self, renumbered: bool = False) -> None:
        """Each row's cell, and boxes for the cells made since (all of them when ``renumbered``),
        to be computed by the next :meth:`refresh`."""
        self.cell = torch.empty_like(self.order)
        self.cell[self.order] = torch.repeat_interleave(torch.arange(self.cells), self.offsets.diff())
        kept = 0 if renumbered else len(self._moved)
        new = self.cells - kept
        self.lower = torch.cat([self.lower[:kept], torch.zeros((new, 3), dtype=torch.float64)])
        self.upper = torch.cat([self.upper[:kept], torch.zeros((new, 3), dtype=torch.float64)])
        self.largest_log_scale = torch.cat([self.largest_log_scale[:kept], torch.zeros(new)])
        self._moved = torch.cat([self._moved[:kept], torch.ones(new, dtype=torch.bool)])

    def mark_moved(self, cells: torch.Tensor | None = None) -> None:
        """The Gaussians of ``cells`` (bool [cells]; every cell when None) have changed: their
        boxes are recomputed by the next :meth:`refresh`."""
        if cells is None:
            self._moved.fill_(True)
        else:
            self._moved |= cells

    def state_dict(self) -> dict[str, np.ndarray]:
        """The grouping (not the boxes, which follow from the parameters): a map resumed from a
        save culls with the same cells as one that never stopped, hence renders the same subsets
        (torch's vectorised and scalar loops round a Gaussian's exp differently by its position)."""
        return {"cells.size": np.array(self.cell_size), "cells.order": self.order.numpy(),
                "cells.offsets": self.offsets.numpy(), "cells.when_grouped": np.array(self._cells_when_grouped)}

    def load_state_dict(self, state: dict[str, np.ndarray], means: torch.Tensor) -> None:
        """Restore a saved grouping of ``means``; regroup when there is none, or it is another
        cell size's or another number of Gaussians'."""
        if "cells.order" not in state or float(state["cells.size"]) != self.cell_size or len(state["cells.order"]) != len(means):
            self.regroup(means)
            return
        order = torch.from_numpy(state["cells.order"]).long()
        offsets = torch.from_numpy(state["cells.offsets"]).long()
        if not torch.equal(torch.sort(order).values, torch.arange(len(means))):
            raise ValueError("cells.order: not each Gaussian's row once")
        # refresh reduces over each cell's run of rows: it needs every cell non-empty
        if len(offsets) < 1 or offsets[0] != 0 or offsets[-1] != len(order) or bool((offsets.diff() <= 0).any()):
            raise ValueError("cells.offsets: not the bounds of non-empty cells over cells.order")
        self.order, self.offsets = order, offsets
        self._cells_when_grouped = int(state["cells.when_grouped"])
        self._index_rows(renumbered=True)

    def refresh(self, means: torch.Tensor, log_scales: torch.Tensor) -> None:
        """Recompute, from the current parameters, the boxes and largest standard deviations of
        the cells marked moved and of the cells made since the last refresh."""
        if len(means) != len(self):
            raise ValueError(f"cell index over {len(self)} Gaussians refreshed with {len(means)}")
        moved = torch.nonzero(self._moved).squeeze(1)
        if len(moved) == 0:
            return
        # the moved cells' members, cell after cell: each cell's box is a reduction over its run
        # of rows (cells are never empty: each is made from the Gaussians it groups)
        rows = self.order if len(moved) == self.cells else self.rows_of(self._moved)
        lengths = self.offsets.diff()[moved]
        starts = (torch.cumsum(lengths, 0) - lengths).numpy()
        device_rows = rows.to(means.device)
        members = means.detach()[device_rows].cpu().numpy()
        largest = log_scales.detach()[device_rows].amax(1).cpu().numpy()
        self.lower[moved] = torch.from_numpy(np.minimum.reduceat(members, starts, axis=0)).double()
        self.upper[moved] = torch.from_numpy(np.maximum.reduceat(members, starts, axis=0)).double()
        self.largest_log_scale[moved] = torch.from_numpy(np.maximum.reduceat(largest, starts))
        # over every cell: torch rounds an exp by the element's position in its loop, and a map
        # resumed from a save, whose first refresh covers all cells, must cull as one that never stopped
        self.sigma = torch.exp(self.largest_log_scale.double()) * (1.0 + SCALE_SLACK)
        self._moved.fill_(False)

    def visible_cells(self, camera: RenderCamera) -> torch.Tensor:
        """bool [cells]: the cells that may hold a Gaussian ``camera``'s rasterizer would composite.
        In NumPy: a few small float64 operations per view, each several times cheaper there than
        as a torch operation (a mapping step tests 20 views)."""
        if bool(self._moved.any()):
            raise RuntimeError("cell index: boxes of moved or new cells not recomputed (call refresh first)")
        T_cam_world = np.linalg.inv(camera.T_world_cam.detach().cpu().double().numpy())
        R, t = T_cam_world[:3, :3], T_cam_world[:3, 3]
        K = camera.K.detach().cpu().double().numpy()
        fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
        lim_x = FOV_CLAMP * 0.5 * camera.width / fx
        lim_y = FOV_CLAMP * 0.5 * camera.height / fy
        spread = SPLAT_EXTENT * math.sqrt(fx * fx * (1 + lim_x * lim_x) + fy * fy * (1 + lim_y * lim_y))
        m = SPLAT_EXTENT * math.sqrt(LOW_PASS_VARIANCE) + 1.0 + MARGIN_PX
        # each edge's test as a linear function of the camera-frame centre (x, y, z)
        edges = np.array([[fx, 0.0, cx + m], [-fx, 0.0, camera.width - 1 - cx + m],
                          [0.0, fy, cy + m], [0.0, -fy, camera.height - 1 - cy + m]])
        # over a world box (centre c, half size h) a linear function a·(R p + t) peaks at a·(R c + t) + |a R|·h
        lower, upper = self.lower.numpy(), self.upper.numpy()
        centre, half = 0.5 * (lower + upper), 0.5 * (upper - lower)
        planes = edges @ R  # [4, 3] in world coordinates
        peaks = centre @ planes.T + half @ np.abs(planes).T + edges @ t  # [cells, 4]
        keep = (peaks + spread * self.sigma.numpy()[:, None] >= 0).all(1)
        z_peak = centre @ R[2] + half @ np.abs(R[2]) + t[2]
        return torch.from_numpy(keep & (z_peak > camera.near))

    def rows_of(self, cells: torch.Tensor) -> torch.Tensor:
        """int64 rows of the Gaussians of ``cells`` (bool [cells]), cell after cell."""
        starts, counts = self.offsets[:-1][cells], self.offsets.diff()[cells]
        total = int(counts.sum())
        ranks = torch.repeat_interleave(starts - (torch.cumsum(counts, 0) - counts), counts) + torch.arange(total)
        return self.order.index_select(0, ranks)

    def visible(self, camera: RenderCamera) -> torch.Tensor:
        """int64 ascending rows of the Gaussians in the cells ``camera`` may see (ascending, so
        that a rasterizer breaking depth ties by position breaks them as on the whole set)."""
        return torch.sort(self.rows_of(self.visible_cells(camera))).values
