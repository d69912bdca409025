"""Choosing the view that shows an object best (the paper's viewpoint selection for scene Q&A).

Candidates are the run's own cameras and orbit views around the object (looking at its centre
from several heights and directions, far enough to frame it). Each candidate projects the
object's voxels; those in the image are first counted without rendering, and the best
``MAX_RENDERED`` candidates by that count (then by how much of the image the object's box fills:
nearer views first), each distinct from those before it (:func:`distinct`), are rendered (at ``SCORING_WIDTH``): a voxel is visible
where its projected depth is no farther than the rendered depth plus a tolerance, i.e. where
nothing else (and no other side of the object) lies in front of it. The views are ranked by
their visible fraction, views within ``TIE_MARGIN`` of the best by how much of the image the
object fills.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from omnimap_core.geometry import look_at, resize_intrinsics

from .objects import horizontal_basis

#: renders a view: (K, T_world_cam, width, height) -> (depth [H, W] z in metres, coverage [H, W] in [0, 1])
DepthRenderer = Callable[[np.ndarray, np.ndarray, int, int], tuple[np.ndarray, np.ndarray]]

#: orbit views: heights above the horizontal through the object's centre, degrees, and how many
#: directions around it (every 30 degrees)
ORBIT_ELEVATIONS_DEG = (15.0, 35.0, 55.0)
ORBIT_AZIMUTHS = 12
#: the object's bounding sphere fills this share of the smaller field of view in an orbit view
ORBIT_FILL = 0.6
#: no orbit camera nearer the object's centre than this (metres)
ORBIT_MIN_DISTANCE = 0.5
#: candidates rendered for the occlusion test (the others are not considered)
MAX_RENDERED = 24
#: image width the candidates are rendered at for the occlusion test
SCORING_WIDTH = 160
#: a voxel counts as visible when its depth is within this many voxels behind the rendered depth:
#: a voxel centre lies up to ~0.9 voxel off the surface, and the render's depth is as accurate as the map
DEPTH_TOLERANCE_VOXELS = 2.0
#: views whose visible fraction is within this of the best are ranked by the object's image share
TIE_MARGIN = 0.05
#: the feedback loop's next view turns at least this much, or moves at least this far, from each tried one
DISTINCT_ANGLE_DEG = 15.0
DISTINCT_DISTANCE_M = 0.3
#: the coverage at which a pixel holds rendered surface
MIN_COVERAGE = 0.5


@dataclass
class Viewpoint:
    source: str  # "frame <index>" or "orbit <azimuth>/<elevation>"
    T_world_cam: np.ndarray  # float64 [4, 4]
    in_image: float  # share of the object's voxels that project into the image, in front of the camera
    visible: float | None = None  # share seen unoccluded (None: not rendered)
    image_share: float = 0.0  # share of the image inside the visible voxels' bounding box

    def as_dict(self) -> dict:
        return {"source": self.source, "visible_fraction": self.visible, "in_image_fraction": self.in_image,
                "image_share": self.image_share, "T_world_cam": self.T_world_cam.tolist()}


def orbit_poses(center: np.ndarray, radius: float, up: np.ndarray, K: np.ndarray, width: int, height: int) -> list[tuple[str, np.ndarray]]:
    """Cameras on spheres around ``center`` looking at it, framing a sphere of ``radius``."""
    half_fov = min(math.atan(width / (2 * K[0, 0])), math.atan(height / (2 * K[1, 1])))
    distance = max(radius / math.sin(half_fov) / ORBIT_FILL, ORBIT_MIN_DISTANCE)
    across = horizontal_basis(up)
    poses = []
    for elevation in ORBIT_ELEVATIONS_DEG:
        el = math.radians(elevation)
        for k in range(ORBIT_AZIMUTHS):
            az = 2 * math.pi * k / ORBIT_AZIMUTHS
            direction = math.cos(el) * (math.cos(az) * across[0] + math.sin(az) * across[1]) + math.sin(el) * up
            poses.append((f"orbit {math.degrees(az):.0f}/{elevation:.0f}", look_at(center + distance * direction, center, tuple(up))))
    return poses


def project(points: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray, width: int, height: int):
    """(u, v, z, inside): integer pixel coordinates (nearest pixel centre), depth along the optical
    axis and whether the point lies in front of the camera and inside the image."""
    cam = (points - T_world_cam[:3, 3]) @ T_world_cam[:3, :3]
    z = cam[:, 2]
    safe = np.where(z > 1e-6, z, 1.0)
    u = np.rint(K[0, 0] * cam[:, 0] / safe + K[0, 2]).astype(np.int64)
    v = np.rint(K[1, 1] * cam[:, 1] / safe + K[1, 2]).astype(np.int64)
    inside = (z > 1e-6) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    return u, v, z, inside


def visible_voxels(voxels: np.ndarray, depth: np.ndarray, coverage: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray,
                   tolerance: float) -> np.ndarray:
    """bool [M]: voxels in the image whose depth is no more than ``tolerance`` behind the rendered surface."""
    height, width = depth.shape
    u, v, z, inside = project(voxels, K, T_world_cam, width, height)
    seen = np.zeros(len(voxels), bool)
    rendered = depth[v[inside], u[inside]]
    seen[inside] = (coverage[v[inside], u[inside]] >= MIN_COVERAGE) & (z[inside] <= rendered + tolerance)
    return seen


def image_share(voxels: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray, width: int, height: int) -> float:
    """Share of the image inside the bounding box of ``voxels``' projections."""
    u, v, _, inside = project(voxels, K, T_world_cam, width, height)
    if not inside.any():
        return 0.0
    return float((np.ptp(u[inside]) + 1) * (np.ptp(v[inside]) + 1) / (width * height))


def rank_viewpoints(voxels: np.ndarray, candidates: list[tuple[str, np.ndarray]], render_depth: DepthRenderer,
                    K: np.ndarray, width: int, height: int, voxel_size: float) -> list[Viewpoint]:
    """The rendered candidates, best first (see the module docstring)."""
    views = []
    for source, T in candidates:
        _, _, _, inside = project(voxels, K, T, width, height)
        T = np.asarray(T, np.float64)
        views.append(Viewpoint(source, T, float(inside.mean()), image_share=image_share(voxels, K, T, width, height)))
    views.sort(key=lambda view: (-view.in_image, -view.image_share))
    rendered: list[Viewpoint] = []
    for view in views:  # the best, each distinct from those taken: not 24 consecutive frames of one pass
        if len(rendered) == MAX_RENDERED or view.in_image == 0:
            break
        if distinct(view, rendered):
            rendered.append(view)
    scale = min(1.0, SCORING_WIDTH / width)
    small_w, small_h = max(1, round(width * scale)), max(1, round(height * scale))
    K_small = resize_intrinsics(K, small_w / width, small_h / height)
    for view in rendered:
        depth, coverage = render_depth(K_small, view.T_world_cam, small_w, small_h)
        seen = visible_voxels(voxels, depth, coverage, K_small, view.T_world_cam, DEPTH_TOLERANCE_VOXELS * voxel_size)
        view.visible = float(seen.mean())
        view.image_share = image_share(voxels[seen], K, view.T_world_cam, width, height) if seen.any() else 0.0
    if not rendered:
        return []
    best = max(view.visible for view in rendered)
    near_best = [view for view in rendered if view.visible >= best - TIE_MARGIN]
    rest = [view for view in rendered if view.visible < best - TIE_MARGIN]
    return sorted(near_best, key=lambda view: -view.image_share) + sorted(rest, key=lambda view: -view.visible)


def distinct(view: Viewpoint, others: list[Viewpoint]) -> bool:
    """Whether ``view`` differs from each of ``others`` by more than DISTINCT_ANGLE_DEG in viewing
    direction or DISTINCT_DISTANCE_M in position (the feedback loop's next view must show something new)."""
    for other in others:
        cos = float(view.T_world_cam[:3, 2] @ other.T_world_cam[:3, 2])
        moved = float(np.linalg.norm(view.T_world_cam[:3, 3] - other.T_world_cam[:3, 3]))
        if cos > math.cos(math.radians(DISTINCT_ANGLE_DEG)) and moved < DISTINCT_DISTANCE_M:
            return False
    return True
