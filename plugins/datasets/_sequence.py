"""Shared machinery of file-based RGB-D dataset sources.

A concrete source lists its frames as :class:`FrameRecord` (file paths + pose) and states its
intrinsics and depth scale; this module reads and checks the files, applies the options every
source shares (stride, start, max_frames, resize, depth truncation) and yields validated
:class:`~omnimap_core.interfaces.Frame` objects. Every error names the offending file.
"""

from __future__ import annotations

import logging
from abc import abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, List, Optional

import cv2
import numpy as np

from omnimap_core.interfaces.errors import DatasetError
from omnimap_core.geometry import register_depth, resize_intrinsics
from omnimap_core.interfaces import DatasetSource, Frame

log = logging.getLogger(__name__)


@dataclass
class SequenceOptions:
    """Options every dataset source takes."""

    #: use every ``stride``-th frame
    stride: int = 1
    #: index of the first frame used (before striding)
    start: int = 0
    #: stop after this many frames (null = all)
    max_frames: Optional[int] = None
    #: [width, height] to resize frames to (intrinsics are scaled to match); null = native
    resize: Optional[List[int]] = None
    #: depth beyond this many metres is marked invalid (null = keep all)
    depth_trunc: Optional[float] = None


def select_frames(n: int, options: SequenceOptions, what: str) -> range:
    if options.stride < 1:
        raise DatasetError(f"{what}: stride must be >= 1, got {options.stride}")
    if options.start < 0:
        raise DatasetError(f"{what}: start must be >= 0, got {options.start}")
    if options.max_frames is not None and options.max_frames < 1:
        raise DatasetError(f"{what}: max_frames must be >= 1 or null, got {options.max_frames}")
    selected = range(options.start, n, options.stride)
    if options.max_frames is not None:
        selected = selected[: options.max_frames]
    return selected


def apply_resize_and_trunc(
    rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, options: SequenceOptions, masks: list
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list]:
    """Resize colour (area), depth and masks (nearest) to ``options.resize``; truncate depth."""
    if options.resize is not None:
        if len(options.resize) != 2 or min(options.resize) < 1:
            raise DatasetError(f"dataset.resize must be [width, height], got {list(options.resize)}")
        width, height = int(options.resize[0]), int(options.resize[1])
        sx, sy = width / depth.shape[1], height / depth.shape[0]
        rgb = cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA)
        depth = cv2.resize(depth, (width, height), interpolation=cv2.INTER_NEAREST)
        masks = [None if m is None else cv2.resize(m, (width, height), interpolation=cv2.INTER_NEAREST) for m in masks]
        K = resize_intrinsics(K, sx, sy)
    if options.depth_trunc is not None:
        depth = np.where(depth > options.depth_trunc, np.float32(0), depth)
    return rgb, depth, K, masks


def color_at_depth_resolution(rgb: np.ndarray, K_color: np.ndarray, depth_shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """A colour image of another resolution than its (registered) depth image resized to the
    depth's (area interpolation), and its intrinsics scaled to match."""
    height, width = rgb.shape[:2]
    if (height, width) == tuple(depth_shape):
        return rgb, K_color
    K = resize_intrinsics(K_color, depth_shape[1] / width, depth_shape[0] / height)
    return cv2.resize(rgb, (depth_shape[1], depth_shape[0]), interpolation=cv2.INTER_AREA), K


#: the last bytes of a complete file: JPEG's end-of-image marker (0xFFD9 appears nowhere else:
#: entropy-coded 0xFF bytes are stuffed), PNG's IEND chunk
_JPEG_END, _PNG_END = b"\xff\xd9", b"IEND\xaeB`\x82"


def decode_image(path: Path, what: str) -> np.ndarray | None:
    """The decoded image of ``path`` (None where OpenCV cannot decode it). A JPEG or PNG cut short
    is an error: libjpeg decodes a truncated JPEG as grey with only a warning on stderr."""
    if not path.is_file():
        raise DatasetError(f"missing {what}: {path}")
    data = path.read_bytes()
    if data[:2] == b"\xff\xd8" and _JPEG_END not in data[-64:]:
        raise DatasetError(f"{what} {path}: truncated JPEG (no end-of-image marker; {len(data)} bytes)")
    if data[:8] == b"\x89PNG\r\n\x1a\n" and not data.rstrip(b"\x00").endswith(_PNG_END):
        raise DatasetError(f"{what} {path}: truncated PNG (no IEND chunk; {len(data)} bytes)")
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)


def read_rgb(path: Path) -> np.ndarray:
    """float32 [H, W, 3] RGB in [0, 1] from an 8- or 16-bit image file."""
    image = decode_image(path, "colour image")
    if image is None:
        raise DatasetError(f"unreadable colour image: {path}")
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    if image.ndim != 3 or image.shape[2] not in (3, 4):
        raise DatasetError(f"colour image {path}: expected 3 channels, got shape {image.shape}")
    scale = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}.get(image.dtype)
    if scale is None:
        raise DatasetError(f"colour image {path}: expected 8- or 16-bit, got {image.dtype}")
    return (cv2.cvtColor(image[:, :, :3], cv2.COLOR_BGR2RGB).astype(np.float32) / np.float32(scale))


def read_depth(path: Path, depth_scale: float, invalid_values: tuple[int, ...] = ()) -> np.ndarray:
    """float32 [H, W] metres from a 16-bit depth PNG (raw / depth_scale); 0 and ``invalid_values`` -> 0."""
    raw = decode_image(path, "depth image")
    if raw is None:
        raise DatasetError(f"unreadable depth image: {path}")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise DatasetError(
            f"depth image {path}: expected single-channel 16-bit (uint16), got {raw.dtype} with shape {raw.shape}"
        )
    depth = raw.astype(np.float32) / np.float32(depth_scale)
    for value in invalid_values:
        depth[raw == value] = 0.0
    return depth


def read_label_image(path: Path) -> np.ndarray:
    """int32 [H, W] ids from an 8- or 16-bit single-channel PNG."""
    raw = decode_image(path, "label image")
    if raw is None or raw.ndim != 2 or raw.dtype not in (np.uint8, np.uint16):
        raise DatasetError(f"label image {path}: expected a single-channel 8/16-bit PNG")
    return raw.astype(np.int32)


@dataclass
class FrameRecord:
    rgb_path: Path
    depth_path: Path
    T_world_cam: np.ndarray
    timestamp: float
    instance_path: Optional[Path] = None
    class_path: Optional[Path] = None
    #: (K, width, height) of this frame's colour image as its file declares them, for sources
    #: with per-frame intrinsics; None: the source's :meth:`FileSequenceSource.intrinsics`
    color_intrinsics: Optional[tuple[np.ndarray, int, int]] = None


class FileSequenceSource(DatasetSource):
    """Base of sources that read one colour and one depth file per frame."""

    #: registered plugin name, for messages
    plugin_name: str = "?"
    #: 16-bit raw depth values that mean "no measurement" besides 0
    invalid_depth_values: tuple[int, ...] = ()
    #: resize colour to the depth resolution when they differ (ScanNet) instead of failing
    resize_color_to_depth: bool = False

    def __init__(self, config):
        self.config = config
        self.root = Path(config.root).expanduser()
        if not self.root.is_dir():
            raise DatasetError(f"dataset '{self.plugin_name}': root {self.root} is not a directory")
        records = self.list_frames()
        if not records:
            raise DatasetError(f"dataset '{self.plugin_name}': no frames found under {self.root}")
        selected = select_frames(len(records), config, f"dataset '{self.plugin_name}'")
        self.records = [records[i] for i in selected]
        if not self.records:
            raise DatasetError(
                f"dataset '{self.plugin_name}': start={config.start}, stride={config.stride} select no "
                f"frame of the {len(records)} under {self.root}"
            )

    @abstractmethod
    def list_frames(self) -> list[FrameRecord]:
        """All frames on disk, in stream order, with validated poses."""

    @abstractmethod
    def intrinsics(self, depth_shape: tuple[int, int]) -> np.ndarray:
        """float64 [3, 3] intrinsics of the depth image (native resolution ``depth_shape``)."""

    def depth_registration(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(K_color [3, 3] at the colour image's native resolution, T_color_depth [4, 4]) for a
        sensor whose colour and depth cameras are not registered; None (the default) where the
        depth image is already in the colour camera."""
        return None

    @property
    def depth_scale(self) -> float:
        """Raw 16-bit depth units per metre (every file source's config has ``depth_scale``)."""
        return self.config.depth_scale

    def __len__(self) -> int:
        return len(self.records)

    def __iter__(self) -> Iterator[Frame]:
        for index, record in enumerate(self.records):
            yield self.load(index, record)

    def load(self, index: int, record: FrameRecord) -> Frame:
        rgb = read_rgb(record.rgb_path)
        depth = read_depth(record.depth_path, self.depth_scale, self.invalid_depth_values)
        if record.color_intrinsics is None:
            K = self.intrinsics(depth.shape)
        else:  # the colour camera's, at the depth image's resolution
            K_color, width, height = record.color_intrinsics
            if rgb.shape[:2] != (height, width):
                raise DatasetError(f"colour {record.rgb_path} is {rgb.shape[1]}x{rgb.shape[0]} but its intrinsics are for "
                                   f"{width}x{height}")
            rgb, K = color_at_depth_resolution(rgb, K_color, depth.shape)
        if rgb.shape[:2] != depth.shape:
            if not self.resize_color_to_depth:
                raise DatasetError(
                    f"colour {record.rgb_path} is {rgb.shape[1]}x{rgb.shape[0]} but depth "
                    f"{record.depth_path} is {depth.shape[1]}x{depth.shape[0]}"
                )
            rgb = cv2.resize(rgb, (depth.shape[1], depth.shape[0]), interpolation=cv2.INTER_AREA)
        masks = [
            None if p is None else self._read_mask(p, depth.shape)
            for p in (record.instance_path, record.class_path)
        ]
        T_world_cam = record.T_world_cam
        registration = self.depth_registration()
        if registration is not None:  # the frame becomes the colour camera's: its K, pose and a re-projected depth
            K_color, T_color_depth = registration
            depth = register_depth(depth, K, K_color, T_color_depth, rgb.shape[:2])
            K, T_world_cam = K_color, T_world_cam @ np.linalg.inv(T_color_depth)
        rgb, depth, K, masks = apply_resize_and_trunc(rgb, depth, K, self.config, masks)
        return Frame(
            index=index,
            timestamp=record.timestamp,
            rgb=np.clip(rgb, 0.0, 1.0).astype(np.float32),
            depth=depth.astype(np.float32),
            K=K,
            T_world_cam=T_world_cam,
            gt_instance_mask=masks[0],
            gt_class_mask=masks[1],
        )

    @staticmethod
    def _read_mask(path: Path, shape: tuple[int, int]) -> np.ndarray:
        mask = read_label_image(path)
        if mask.shape != shape:
            mask = cv2.resize(mask, (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST)
        return mask
