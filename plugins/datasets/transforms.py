"""``transforms``: a nerfstudio ``transforms.json`` with depth, as Record3D, Polycam and
nerfstudio's ``ns-process-data`` write it (and ``omnimap export format=nerfstudio``).

    <root>/transforms.json      {fl_x, fl_y, cx, cy, w, h, [camera_model, k1, k2, p1, p2],
                                 frames: [{file_path, depth_file_path, transform_matrix,
                                           [fl_x, fl_y, cx, cy, w, h]}, ...]}

``transform_matrix`` is camera-to-world in OpenGL camera axes (x right, y up, z backwards) and
nerfstudio puts pixel centres at +0.5; both are converted to omnimap's conventions (OpenCV axes,
centres at integers: cx = cx_file - 0.5). Intrinsics follow nerfstudio's dataparser: a key at
the top level holds for every frame (a frame's own value for it is ignored, with a warning);
keys not at the top level are read from each frame (Polycam writes them per frame).
Depth images are 16-bit PNGs in ``depth_scale`` units per metre (nerfstudio's default
``depth_unit_scale_factor`` 1e-3: millimetres); a colour image larger than its depth image is
resized to it, the intrinsics scaled with it. Frames are read in the file's order. Lens
distortion is not undistorted here: a file with non-zero distortion coefficients is refused.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from omegaconf import MISSING

from omnimap_core.geometry import CORNER_ORIGIN_OFFSET, OPENCV_TO_OPENGL  # the flip is its own inverse
from omnimap_core.interfaces import PluginSpec, hookimpl
from omnimap_core.interfaces.errors import DatasetError
from omnimap_core.io import read_json

from ._sequence import FileSequenceSource, FrameRecord, SequenceOptions
from .posefiles import check_pose

log = logging.getLogger(__name__)

INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h")
DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")
SUPPORTED_MODELS = ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE")


@dataclass
class TransformsConfig(SequenceOptions):
    root: str = MISSING
    #: the file under root
    file: str = "transforms.json"
    #: raw depth units per metre (millimetres: nerfstudio's default depth_unit_scale_factor 1e-3)
    depth_scale: float = 1000.0


class TransformsSource(FileSequenceSource):
    plugin_name = "transforms"
    resize_color_to_depth = True

    def list_frames(self) -> list[FrameRecord]:
        path = self.root / self.config.file
        document = _read_document(path)
        frames = document.get("frames")
        if not isinstance(frames, list) or not frames:
            raise DatasetError(f"transforms: {path} has no 'frames' list")
        records = []
        for number, frame in enumerate(frames):
            where = f"{path} frames[{number}]"
            if not isinstance(frame, dict):
                raise DatasetError(f"{where}: expected an object, got {type(frame).__name__}")
            for key in ("file_path", "depth_file_path", "transform_matrix"):
                if key not in frame:
                    hint = " (a capture without depth cannot be mapped)" if key == "depth_file_path" else ""
                    raise DatasetError(f"{where}: missing '{key}'{hint}")
            try:
                T_gl = np.array(frame["transform_matrix"], dtype=np.float64)
            except (TypeError, ValueError):
                raise DatasetError(f"{where}.transform_matrix: not a numeric matrix") from None
            if T_gl.shape == (3, 4):  # some writers leave out the last row
                T_gl = np.vstack([T_gl, [0.0, 0.0, 0.0, 1.0]])
            if T_gl.shape != (4, 4):
                raise DatasetError(f"{where}.transform_matrix: expected 4x4, got shape {T_gl.shape}")
            records.append(FrameRecord(
                rgb_path=self.root / str(frame["file_path"]), depth_path=self.root / str(frame["depth_file_path"]),
                T_world_cam=check_pose(T_gl @ OPENCV_TO_OPENGL, f"{where}.transform_matrix"), timestamp=float(number),
                color_intrinsics=_intrinsics(document, frame, where)))
        return records

    def intrinsics(self, depth_shape):
        raise NotImplementedError("every transforms frame carries its own intrinsics (FrameRecord.color_intrinsics)")


def _read_document(path: Path) -> dict:
    if not path.is_file():
        raise DatasetError(f"transforms: {path} is missing (dataset.file names the file under dataset.root)")
    try:
        document = read_json(path)
    except Exception as exc:
        raise DatasetError(str(exc)) from None
    if not isinstance(document, dict):
        raise DatasetError(f"transforms: {path} is not a JSON object")
    return document


def _intrinsics(document: dict, frame: dict, where: str) -> tuple[np.ndarray, int, int]:
    """(K in omnimap's pixel convention, width, height) of a frame's colour image: its own keys
    over the file's shared ones."""
    values = {}
    for key in (*INTRINSIC_KEYS, "camera_model", *DISTORTION_KEYS):
        if key in document:
            values[key] = document[key]
            if key in frame and frame[key] != document[key]:
                log.warning("%s: its %s=%r is ignored: the top-level %s=%r holds for every frame (nerfstudio's rule)",
                            where, key, frame[key], key, document[key])
        elif key in frame:
            values[key] = frame[key]
    missing = [key for key in INTRINSIC_KEYS if key not in values]
    if missing:
        raise DatasetError(f"{where}: missing intrinsics {missing} (neither in the frame nor at the top level)")
    model = values.get("camera_model", "OPENCV")
    if model not in SUPPORTED_MODELS:
        raise DatasetError(f"{where}: camera_model {model!r} is not supported (pinhole models: {', '.join(SUPPORTED_MODELS)}); "
                           "undistort the images first")
    distorted = {key: values[key] for key in DISTORTION_KEYS if values.get(key) not in (None, 0, 0.0)}
    if distorted:
        raise DatasetError(f"{where}: lens distortion {distorted} is not undistorted by this source; undistort the images "
                           "first (e.g. ns-process-data does) and set the coefficients to 0")
    try:
        fx, fy, cx, cy = (float(values[key]) for key in ("fl_x", "fl_y", "cx", "cy"))
        width, height = int(values["w"]), int(values["h"])
    except (TypeError, ValueError):
        raise DatasetError(f"{where}: intrinsics must be numbers, got {[values[k] for k in INTRINSIC_KEYS]}") from None
    if not all(math.isfinite(v) for v in (fx, fy, cx, cy)) or fx <= 0 or fy <= 0 or width < 1 or height < 1:
        raise DatasetError(f"{where}: need positive finite focal lengths and size, got fl_x={fx}, fl_y={fy}, w={width}, h={height}")
    K = np.array([[fx, 0.0, cx - CORNER_ORIGIN_OFFSET], [0.0, fy, cy - CORNER_ORIGIN_OFFSET], [0.0, 0.0, 1.0]])
    return K, width, height


@hookimpl
def omnimap_dataset_sources():
    return [PluginSpec("transforms", TransformsSource, TransformsConfig,
                       "nerfstudio transforms.json with depth (Record3D, Polycam, ns-process-data)")]
