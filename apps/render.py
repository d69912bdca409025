"""``omnimap render``: render a saved Gaussian map (``gaussians.ply`` + ``trajectory.json``) from poses.

Poses come in the layouts the dataset sources read (:func:`read_poses`); every view is written
as PNGs under ``out/<modality>/<name>.png`` and, on request, as ``out/video.mp4``.
"""

from __future__ import annotations

import importlib.util
import logging
import math
import shutil
from collections import Counter
from collections.abc import Iterable, Iterator
from pathlib import Path

import cv2
import numpy as np
import torch

from omnimap_core.gaussians.ply import read_gaussians_ply
from omnimap_core.geometry import resize_intrinsics
from omnimap_core.interfaces.errors import ConfigError, DatasetError, OmniMapError
from omnimap_core.interfaces.rasterizer import Gaussians, RenderCamera, RenderOutput
from omnimap_core.io import atomic_write
from omnimap_core.registry import AUTO, PluginRegistry
from omnimap_core.trajectory import TRAJECTORY_FILE, read_trajectory

from omnimap_plugins.datasets.posefiles import check_pose, read_matrix, read_pose_lines, read_text, read_timestamped, tum_pose  # the dataset sources' own parsers

from .rundir import publish, staging_dir, warn_if_unfinished

log = logging.getLogger(__name__)

#: images written besides ``rgb``, each under ``out/<name>/``
MODALITIES = ("depth", "normal", "instance")
INTRINSIC_KEYS = ("width", "height", "fx", "fy", "cx", "cy")
_K_ENTRIES = {"fx": (0, 0), "fy": (1, 1), "cx": (0, 2), "cy": (1, 2)}
_MISSING_MAP_HINT = "run `omnimap run gaussians=incremental ...` first to write a Gaussian map"


def read_poses(path: str | Path) -> list[tuple[str, np.ndarray]]:
    """(name, float64 [4, 4] camera-to-world) for each pose in ``path``, in order.

    ``path`` is one of:

    * a directory of 4x4 ``*.txt`` files (ScanNet ``pose/``): names are the file stems, numeric
      stems sorted numerically; files with non-finite entries (ScanNet's ``-inf``) are skipped;
    * a file of 16 numbers per line (NICE-SLAM / Replica ``traj.txt``, row-major 4x4):
      names ``000000``, ``000001``, ...;
    * a file of ``timestamp tx ty tz qx qy qz qw`` lines (TUM, ``#`` comments): names are the
      timestamps as written.
    """
    path = Path(path)
    if path.is_dir():
        return _read_pose_directory(path)
    if not path.is_file():
        raise ConfigError(f"poses: {path} does not exist")
    rows = [(number, line.replace(",", " ").split())
            for number, line in enumerate(read_text(path).splitlines(), start=1)
            if line.strip() and not line.lstrip().startswith("#")]
    if not rows:
        raise DatasetError(f"{path}: no poses (the file is empty)")
    first_line, first = rows[0]
    if len(first) == 16:
        return [(f"{index:06d}", T) for index, (_, T) in enumerate(read_pose_lines(path))]
    if len(first) == 8:
        return _read_tum(path, rows)
    raise DatasetError(
        f"{path} line {first_line}: {len(first)} fields; a pose file has 16 numbers per line (row-major 4x4 "
        "camera-to-world, NICE-SLAM traj.txt) or 8 (TUM: timestamp tx ty tz qx qy qz qw); "
        "for one 4x4 matrix per file give their directory (ScanNet pose/)")


def _read_pose_directory(directory: Path) -> list[tuple[str, np.ndarray]]:
    files = sorted((p for p in directory.glob("*.txt") if p.is_file()),
                   key=lambda p: (0, int(p.stem), "") if p.stem.isdigit() else (1, 0, p.stem))
    if not files:
        raise DatasetError(f"poses: no *.txt pose files in {directory}")
    poses, skipped = [], []
    for file in files:
        T = read_matrix(file, 4, 4)
        if not np.isfinite(T).all():
            skipped.append(file.name)
            continue
        poses.append((file.stem, check_pose(T, str(file))))
    if skipped:
        log.warning("poses: skipped %d files with non-finite entries in %s (first: %s)",
                    len(skipped), directory, skipped[:5])
    if not poses:
        raise DatasetError(f"poses: every pose file in {directory} has non-finite entries")
    return poses


def _read_tum(path: Path, rows: list[tuple[int, list[str]]]) -> list[tuple[str, np.ndarray]]:
    """TUM trajectory, named by the timestamps as written (read_timestamped parses them to float)."""
    names = [fields[0] for _, fields in rows]
    repeated = sorted(name for name, count in Counter(names).items() if count > 1)
    if repeated:
        raise DatasetError(f"{path}: repeated timestamps {repeated[:5]} would name two views the same")
    poses = []
    for (number, _), name, (_, values) in zip(rows, names, read_timestamped(path, 7)):
        poses.append((name, tum_pose(values, f"{path} line {number}")))
    return poses


def load_camera(map_dir: Path, overrides: dict | None = None) -> tuple[np.ndarray, int, int]:
    """(K, width, height) from the map's ``trajectory.json``, with ``overrides`` (keys of INTRINSIC_KEYS) applied.

    A new width/height without fx.. scales K to the new size; fx, fy, cx, cy given explicitly
    replace the (scaled) entries.
    """
    trajectory = read_trajectory(map_dir)
    if trajectory is None:
        raise DatasetError(f"{Path(map_dir) / TRAJECTORY_FILE} is missing ({_MISSING_MAP_HINT})")
    K, width, height = trajectory.K.copy(), trajectory.width, trajectory.height
    given = {k: v for k, v in (overrides or {}).items() if v is not None}
    unknown = set(given) - set(INTRINSIC_KEYS)
    if unknown:
        raise ConfigError(f"intrinsics: unknown key(s) {sorted(unknown)}; keys: {', '.join(INTRINSIC_KEYS)}")
    for key, value in given.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
    if ("width" in given) != ("height" in given):
        raise ConfigError("width/height: give both (or neither; the map's size is "
                          f"{width}x{height})")
    if "width" in given:
        new_width, new_height = given["width"], given["height"]
        if int(new_width) != new_width or int(new_height) != new_height or min(new_width, new_height) < 1:
            raise ConfigError(f"width/height: expected positive integers, got {new_width}x{new_height}")
        K = resize_intrinsics(K, new_width / width, new_height / height)
        width, height = int(new_width), int(new_height)
    for key, (row, col) in _K_ENTRIES.items():
        if key in given:
            K[row, col] = float(given[key])
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ConfigError(f"fx/fy: focal lengths must be positive, got {K[0, 0]}, {K[1, 1]}")
    return K, width, height


def render_views(map_dir: str | Path, poses: list[tuple[str, np.ndarray]], out_dir: str | Path,
                 modalities: Iterable[str] = (), intrinsics: dict | None = None, rasterizer: str = AUTO,
                 video: bool = False, fps: float = 10.0, registry: PluginRegistry | None = None,
                 overwrite: bool = False) -> dict:
    """Render ``gaussians.ply`` of ``map_dir`` from each (name, camera-to-world) of ``poses``.

    Writes ``out_dir/rgb/<name>.png`` plus ``out_dir/<m>/<name>.png`` for each of ``modalities``
    (see MODALITIES) and, with ``video``, ``out_dir/video.mp4``; returns a summary. The views are
    written into a sibling that becomes ``out_dir`` once all are done, so a non-empty ``out_dir``
    is refused unless ``overwrite`` (then replaced whole, never mixed with older views).
    """
    map_dir, out_dir = Path(map_dir), Path(out_dir)
    modalities = list(dict.fromkeys(modalities))
    unknown = [m for m in modalities if m not in MODALITIES]
    if unknown:
        raise ConfigError(f"render: unknown modalities {unknown}; choose from {', '.join(MODALITIES)}")
    if not poses:
        raise ConfigError("render: no poses to render")
    if video and (isinstance(fps, bool) or not isinstance(fps, (int, float)) or not fps > 0):
        raise ConfigError(f"fps: expected a positive number, got {fps!r}")
    ply_path = map_dir / "gaussians.ply"
    if not ply_path.is_file():
        raise DatasetError(f"{ply_path} is missing ({_MISSING_MAP_HINT})")
    K, width, height = load_camera(map_dir, intrinsics)
    gaussians = read_gaussians_ply(ply_path)
    ids = gaussians.instance_ids
    if "instance" in modalities and len(ids) and (int(ids.min()) < 0 or int(ids.max()) > 65535):
        raise DatasetError(f"{ply_path}: instance ids outside 0..65535 do not fit a 16-bit instance PNG")
    warn_if_unfinished(map_dir, "render")
    rasterizer_name, renderer = (registry or PluginRegistry()).build_default("rasterizer", rasterizer)
    if out_dir.exists() and (not out_dir.is_dir() or (any(out_dir.iterdir()) and not overwrite)):
        raise ConfigError(f"render: out={out_dir} " + ("is a file; give a directory" if not out_dir.is_dir() else
                                                       "is not empty; choose a new directory or pass overwrite=true to replace it"))
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    work_dir = staging_dir(out_dir)
    try:
        # a generator: each view is rendered and written as the video writer (or the loop below)
        # takes it, so that a long video never holds all its frames in memory
        frames = _render_frames(renderer, _to_device(gaussians, device), poses, K, width, height, device,
                                work_dir, modalities)
        codec = None
        if video:
            codec = video_codec()
            atomic_write(work_dir / "video.mp4", lambda tmp: _write_video(tmp, frames, fps, (width, height), codec))
        else:
            for _ in frames:
                pass
    except BaseException:
        shutil.rmtree(work_dir, ignore_errors=True)
        raise
    publish(work_dir, out_dir)
    video_path = out_dir / "video.mp4"
    log.info("render: %d views (%dx%d, %s) -> %s", len(poses), width, height, rasterizer_name, out_dir)
    return {"count": len(poses), "out": str(out_dir), "rasterizer": rasterizer_name, "width": width,
            "height": height, "modalities": ["rgb", *modalities], "video": str(video_path) if video else None,
            "video_codec": codec}


def _to_device(gaussians: Gaussians, device: torch.device) -> Gaussians:
    return Gaussians(**{name: None if value is None else value.to(device) for name, value in vars(gaussians).items()})


def _render_frames(renderer, gaussians: Gaussians, poses, K: np.ndarray, width: int, height: int,
                   device: torch.device, out_dir: Path, modalities: list[str]) -> Iterator[np.ndarray]:
    """Render and write each view; yields its RGB image (BGR uint8, for the video)."""
    background = torch.zeros(3, dtype=torch.float32, device=device)
    K_t = torch.as_tensor(K, dtype=torch.float64, device=device)
    for name, T in poses:
        camera = RenderCamera(K_t, torch.as_tensor(T, dtype=torch.float64, device=device), width, height)
        with torch.no_grad():
            view = renderer.render(gaussians, camera, background)
        images = _encode(view, modalities)
        for modality, image in images.items():
            write_png(out_dir / modality / f"{name}.png", image)
        yield images["rgb"]


def _encode(view: RenderOutput, modalities: list[str]) -> dict[str, np.ndarray]:
    """The PNG arrays of one view: rgb / normal 8-bit BGR, depth (mm) / instance 16-bit."""
    rgb = (view.rgb.clamp(0.0, 1.0) * 255.0).round().to(torch.uint8).cpu().numpy()
    images = {"rgb": cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)}
    if "depth" in modalities:
        mm = view.opaque_depth() * 1000.0  # written only where the render is opaque (OPAQUE_ALPHA)
        images["depth"] = mm.round().clamp(0, 65535).cpu().numpy().astype(np.uint16)
    if "normal" in modalities:
        normals = view.normals
        encoded = ((normals + 1.0) * 0.5 * 255.0).round() * (normals != 0).any(dim=-1, keepdim=True)
        images["normal"] = cv2.cvtColor(encoded.clamp(0, 255).to(torch.uint8).cpu().numpy(), cv2.COLOR_RGB2BGR)
    if "instance" in modalities:
        images["instance"] = view.instance.cpu().numpy().astype(np.uint16)
    return images


def write_png(path: Path, image: np.ndarray) -> None:
    def write(tmp: Path) -> None:
        if not cv2.imwrite(str(tmp), image):
            raise OmniMapError(f"OpenCV could not write the image {path}")

    atomic_write(path, write)


def video_codec() -> str:
    """``h264`` where imageio-ffmpeg (the extra ``video``) is installed: what browsers, GitHub and
    editors play; else OpenCV's MPEG-4 Part 2 (``mp4v``), which they do not, with a warning."""
    if importlib.util.find_spec("imageio_ffmpeg") is None:
        log.warning("video: imageio-ffmpeg is not installed, so video.mp4 is MPEG-4 Part 2 (mp4v), which browsers "
                    "and GitHub do not play; pip install 'omnimap[video]' (imageio-ffmpeg) for H.264")
        return "mp4v"
    return "h264"


def _write_video(tmp: Path, frames: Iterator[np.ndarray], fps: float, size: tuple[int, int], codec: str) -> None:
    """The BGR uint8 ``frames`` as an MP4 in ``codec`` (see :func:`video_codec`)."""
    if codec == "h264":
        import imageio_ffmpeg

        # yuv420p: the pixel format every H.264 player decodes; it needs even sizes, so an odd
        # width or height gets one black column or row (padded, not resampled)
        writer = imageio_ffmpeg.write_frames(str(tmp), size, fps=float(fps), codec="libx264", pix_fmt_out="yuv420p",
                                             macro_block_size=1,
                                             output_params=["-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2", "-movflags", "+faststart"])
        try:
            writer.send(None)
            for frame in frames:
                writer.send(np.ascontiguousarray(frame[:, :, ::-1]))
            writer.close()
        except (OSError, RuntimeError) as exc:  # ffmpeg exited: imageio-ffmpeg raises these with its log
            raise OmniMapError(f"video: ffmpeg could not write the H.264 video ({type(exc).__name__}: {exc}); "
                               "render with video=false") from None
        return
    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), size)
    if not writer.isOpened():
        raise OmniMapError(f"video: OpenCV cannot open an MPEG-4 ('mp4v') writer for {tmp.name}; "
                           "render with video=false, or install imageio-ffmpeg for H.264")
    try:
        for frame in frames:
            writer.write(frame)
    finally:
        writer.release()
