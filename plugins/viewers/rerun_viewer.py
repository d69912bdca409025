"""``viz=rerun``: the map while it is built, as a Rerun recording (``map.rrd`` in the run's
directory) and, where a display exists, in a Rerun viewer spawned for the run.

Per frame (timeline ``frame``, the frame's index): the camera (``world/camera``: its pose, and
its pinhole whenever the intrinsics change), its colour image and depth; every ``map_every``
frames and after the last one, the map: the TSDF's surface voxels (``world/surface``, their fused
colours), the Gaussians' centres (``world/gaussians``, their base colours) and the labelled voxels
coloured by instance as in ``instances.ply`` (``world/instances``), each at most ``max_points``
points (an even subsample). Colour is logged as JPEG, depth as 16-bit millimetres.

A recording must not slow the map down, whatever a frame costs: with ``budget`` (default 4 %) the
viewer's time stays within that share of the mapper's time (integrating the frames), half for the
frames' images and half for the map layers. A frame's images are skipped, and a due map deferred to a later frame,
while their half is spent; the camera's pose every frame and the map after the last frame are
always logged. On the main job's frames (seconds each) nothing is skipped; on a map without the
Gaussian field (tens of milliseconds a frame) the images and the map thin out
(benchmarks/RESULTS.md, "Live view"). World axes are the map's (no up axis is declared: it
depends on the dataset); the camera is OpenCV's (right, down, forward: Rerun's ``RDF``). Rerun puts pixel
centres at +0.5 (its pinhole's default principal point is resolution / 2, the image centre only
with the corner at 0), so the principal point logged is the frame's cx, cy + 0.5.

Needs ``rerun-sdk`` (the extra ``viz``): ``pip install 'omnimap[viz]'``; the viewer itself is
``rerun map.rrd`` afterwards, or live with ``spawn=true``.
"""

from __future__ import annotations

import importlib.util
import logging
import os
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, Optional

import numpy as np

from omnimap_core.geometry import CORNER_ORIGIN_OFFSET
from omnimap_core.interfaces import Frame, MapSnapshot, MapViewer, PluginSpec, hookimpl
from omnimap_core.interfaces.errors import PluginError
from omnimap_core.io import depth_to_millimetres
from omnimap_core.semantics.export import instance_colors

log = logging.getLogger(__name__)


@dataclass
class RerunConfig:
    #: the recording; a relative path is under the run's output directory
    path: str = "map.rrd"
    #: also stream to a Rerun viewer spawned for the run: null = where a display exists ($DISPLAY or $WAYLAND_DISPLAY)
    spawn: Optional[bool] = None
    #: log the map's points every this many frames (and after the last); cameras and images every frame
    map_every: int = 10
    #: at most this many points per map layer (an even subsample beyond)
    max_points: int = 200_000
    #: colour images are logged as JPEG of this quality (depth as 16-bit millimetres): a long run's
    #: recording stays a few hundred kB a frame at 640x480 rather than 2 MB
    jpeg_quality: int = 90
    #: the viewer's time at most this share of the mapper's (half images, half map layers;
    #: module docstring); null: every frame's images and every ``map_every`` frames' map, whatever they cost
    budget: Optional[float] = 0.04

    def __post_init__(self):
        if self.map_every < 1 or self.max_points < 1 or not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"map_every and max_points must be >= 1 and jpeg_quality in [1, 100], got {self.map_every}, "
                             f"{self.max_points}, {self.jpeg_quality}")
        if self.budget is not None and not 0 < self.budget < 1:
            raise ValueError(f"budget must be in (0, 1) or null, got {self.budget}")


def next_free(path: Path) -> Path:
    """``path`` if it does not exist, else the first free ``<stem>.<k><suffix>``."""
    k = 0
    while path.exists():
        k += 1
        path = path.with_name(f"{path.name.split('.')[0]}.{k}{path.suffix}")
    return path


class TimeBudget:
    """Keeps what a viewer spends within shares of the mapper's time.

    Each account (e.g. images, map layers) may draw while what it has spent so far is at most its
    share of the mapping time since :meth:`start`; a draw that starts within budget runs to its
    end, so an account overruns by at most one draw.
    """

    def __init__(self, shares: dict[str, float] | None, clock: Callable[[], float] = time.perf_counter):
        self.shares, self.clock = shares, clock
        self.spent = {name: 0.0 for name in shares or {}}
        self.mapping_start: float | None = None

    def start(self, mapping_seconds: float) -> None:
        if self.mapping_start is None:
            self.mapping_start = mapping_seconds

    def allows(self, account: str, mapping_seconds: float) -> bool:
        return self.shares is None or self.spent[account] <= self.shares[account] * (mapping_seconds - self.mapping_start)

    @contextmanager
    def spending(self, account: str) -> Iterator[None]:
        begin = self.clock()
        try:
            yield
        finally:
            if self.shares is not None:
                self.spent[account] += self.clock() - begin


def subsample(count: int, limit: int) -> slice | np.ndarray:
    return slice(None) if count <= limit else np.linspace(0, count - 1, limit).round().astype(np.int64)


class RerunViewer(MapViewer):
    def __init__(self, config: RerunConfig):
        self.config = config
        if importlib.util.find_spec("rerun") is None:
            raise PluginError("viz 'rerun': the rerun-sdk package is not installed; pip install 'omnimap[viz]'")
        self.stream = None
        self.path: Path | None = None
        self._last: tuple[int, MapSnapshot] | None = None
        self._map_due = False
        self._pinhole: tuple | None = None
        shares = None if config.budget is None else {"images": config.budget / 2, "map": config.budget / 2}
        self.budget = TimeBudget(shares)

    def open(self, output_dir: Path) -> None:
        import rerun as rr

        path = Path(self.config.path) if Path(self.config.path).is_absolute() else Path(output_dir) / self.config.path
        self.path = next_free(path)  # a resumed run records beside the first recording: map.1.rrd, ...
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.stream = rr.RecordingStream("omnimap")
        spawn = self.config.spawn if self.config.spawn is not None else bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
        if spawn:
            self.stream.spawn(connect=False)
            self.stream.set_sinks(rr.FileSink(str(self.path)), rr.GrpcSink())
        else:
            self.stream.save(str(self.path))
        log.info("viz: recording to %s%s", self.path, " and a spawned Rerun viewer" if spawn else "")

    def frame_integrated(self, frame: Frame, snapshot: MapSnapshot) -> None:
        import rerun as rr

        budget, stream, mapping = self.budget, self.stream, snapshot.mapping_seconds
        budget.start(mapping)
        stream.set_time("frame", sequence=int(frame.index))
        T = frame.T_world_cam
        stream.log("world/camera", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        self._last = (int(frame.index), snapshot)
        self._map_due |= snapshot.frames_integrated % self.config.map_every == 0
        if budget.allows("images", mapping):
            with budget.spending("images"):
                self._log_images(frame)
        if self._map_due and budget.allows("map", mapping):
            with budget.spending("map"):
                self._log_map(snapshot)
            self._map_due, self._last = False, None

    def _log_images(self, frame: Frame) -> None:
        import rerun as rr

        K = frame.K
        pinhole = (K[0, 0], K[1, 1], K[0, 2], K[1, 2], frame.width, frame.height)
        if pinhole != self._pinhole:  # Rerun keeps the latest pinhole in effect for later frames
            self.stream.log("world/camera/image", rr.Pinhole(
                focal_length=[K[0, 0], K[1, 1]], principal_point=[K[0, 2] + CORNER_ORIGIN_OFFSET, K[1, 2] + CORNER_ORIGIN_OFFSET],
                width=frame.width, height=frame.height, camera_xyz=rr.ViewCoordinates.RDF))
            self._pinhole = pinhole
        rgb = np.round(np.clip(frame.rgb, 0, 1) * 255).astype(np.uint8)
        self.stream.log("world/camera/image/rgb", rr.Image(rgb).compress(jpeg_quality=self.config.jpeg_quality))
        self.stream.log("world/camera/image/depth", rr.DepthImage(depth_to_millimetres(frame.depth), meter=1000.0))

    def _log_map(self, snapshot: MapSnapshot) -> None:
        import rerun as rr

        radius = 0.5 * snapshot.voxel_size
        layers = {"surface": snapshot.surface, "gaussians": snapshot.gaussians}
        for name, view in layers.items():
            if view is None:
                continue
            points, colours = view()
            keep = subsample(len(points), self.config.max_points)
            self.stream.log(f"world/{name}", rr.Points3D(points[keep], colors=colours[keep], radii=radius))
        if snapshot.instances is not None:
            points, ids = snapshot.instances()
            keep = subsample(len(points), self.config.max_points)
            self.stream.log("world/instances", rr.Points3D(points[keep], colors=instance_colors(ids[keep]), radii=radius,
                                                          class_ids=ids[keep]))

    def close(self, completed: bool) -> None:
        if self.stream is None:
            return
        if completed and self._last is not None:  # the map after the last frame
            self.stream.set_time("frame", sequence=self._last[0])
            self._log_map(self._last[1])
        self.stream.flush()
        self.stream.disconnect()
        self.stream = None


@hookimpl
def omnimap_map_viewers():
    return [PluginSpec("rerun", RerunViewer, RerunConfig, "Rerun recording (map.rrd) and live viewer of the map being built")]
