"""``omnimap export``: a saved map in the layouts other tools read.

``format=inria``  the Inria 3DGS model layout that splat viewers (SIBR, SuperSplat) and the Inria
    code read: ``cameras.json`` (a list of ``{id, img_name, width, height, position, rotation, fx,
    fy}``: camera centre and camera-to-world rotation in OpenCV axes, as the Inria code's
    ``camera_to_JSON`` writes them), ``point_cloud/iteration_<N>/point_cloud.ply`` (the map's
    ``gaussians.ply``; N = the optimiser's step count) and ``cfg_args``. The format has no
    principal point: viewers assume the image centre.
``format=nerfstudio``  ``transforms.json`` (OpenGL camera axes: x right, y up, z backwards; pixel
    centres at +0.5, so ``cx`` = omnimap's cx + 0.5), the keyframes' images in ``images/``,
    their depths in ``depths/`` (16-bit PNG, millimetres: nerfstudio's default
    ``depth_unit_scale_factor`` 1e-3), and the map's points in ``sparse_pc.ply``
    (``ply_file_path``, the initial points splatfacto reads).
``format=colmap``  a COLMAP text model in ``sparse/0/`` (``cameras.txt`` PINHOLE with pixel
    centres at +0.5, ``images.txt`` world-to-camera quaternions (w, x, y, z) and translations,
    ``points3D.txt`` the map's points with colours and empty tracks) and the keyframes' images in
    ``images/``: the scene layout the Inria, gsplat and nerfstudio trainers read.

The views are the Gaussian stage's keyframes (their images are in the saved state); a map without
keyframes exports every mapped frame's camera, without images (not for ``nerfstudio``). The points
are the Gaussians' centres with their base colour, or the mesh's vertices without a Gaussian field.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from omnimap_core.gaussians.ply import read_gaussians_ply
from omnimap_core.geometry import CORNER_ORIGIN_OFFSET, OPENCV_TO_OPENGL
from omnimap_core.gaussians.projection import base_colours
from omnimap_core.interfaces.errors import ConfigError, OmniMapError
from omnimap_core.io import atomic_write, depth_to_millimetres, write_json, write_ply_vertices
from omnimap_core.state import StateError, find_state, read_component
from omnimap_core.trajectory import TRAJECTORY_FILE, read_trajectory

from .render import write_png
from .rundir import publish, require_empty_output, staging_dir



@dataclass
class ExportView:
    """One exported camera: frame index, intrinsics (omnimap's pixel convention), camera-to-world
    pose (OpenCV axes), size and, for a keyframe, its images (float32 RGB in [0, 1], depth in m)."""

    index: int
    K: np.ndarray
    T_world_cam: np.ndarray
    width: int
    height: int
    rgb: np.ndarray | None = None
    depth: np.ndarray | None = None

    @property
    def image_name(self) -> str:
        return f"frame_{self.index:06d}.png"


def saved_gaussian_state(directory: Path) -> dict[str, np.ndarray] | None:
    """The Gaussian stage's component of the map's saved state; None for a map without one."""
    try:
        state_dir = find_state(directory)
    except StateError:
        return None
    if not (state_dir / "gaussians.npz").is_file():
        return None
    wanted = lambda key: key == "keyframes" or key.startswith("keyframe.") or (key.startswith("adam.") and key.endswith(".step"))
    return read_component(state_dir, "gaussians", wanted)


def map_views(directory: Path, state: dict[str, np.ndarray] | None) -> list[ExportView]:
    """The keyframes with their images from the saved Gaussian ``state``; without keyframes,
    every mapped frame's camera (from ``trajectory.json``) without images."""
    if state is not None and len(state.get("keyframes", [])):
        views = []
        for index in state["keyframes"].tolist():
            prefix = f"keyframe.{index}"
            width, height = (int(v) for v in state[f"{prefix}.size"])
            views.append(ExportView(int(index), np.asarray(state[f"{prefix}.K"], np.float64),
                                    np.asarray(state[f"{prefix}.T_world_cam"], np.float64), width, height,
                                    np.asarray(state[f"{prefix}.rgb"], np.float32), np.asarray(state[f"{prefix}.depth"], np.float32)))
        return sorted(views, key=lambda v: v.index)
    trajectory = read_trajectory(directory)
    if trajectory is None:
        raise OmniMapError(f"export: {Path(directory) / TRAJECTORY_FILE} is missing: is {directory} an `omnimap run` output directory?")
    views = []
    for index, T in sorted(trajectory.frames.items(), key=lambda item: int(item[0])):
        K, width, height = trajectory.camera(index)
        views.append(ExportView(int(index), K, T, width, height))
    return views


def optimiser_steps(state: dict[str, np.ndarray] | None) -> int:
    """How many Adam steps the saved Gaussian field took (the Inria layout names its folder by it)."""
    steps = [int(np.max(v)) for k, v in (state or {}).items() if k.startswith("adam.") and k.endswith(".step") and np.size(v)]
    return max(steps, default=0)


def map_points(directory: Path) -> tuple[np.ndarray, np.ndarray]:
    """(float64 [N, 3] positions, uint8 [N, 3] colours): the Gaussians' centres and base colours
    (SH degree 0 of ``gaussians.ply``), else the vertices of ``mesh.ply``."""
    directory = Path(directory)
    if (directory / "gaussians.ply").is_file():
        splats = read_gaussians_ply(directory / "gaussians.ply")
        return splats.means.numpy().astype(np.float64), base_colours(splats)
    if (directory / "mesh.ply").is_file():
        mesh = trimesh.load(directory / "mesh.ply", process=False, force="mesh")
        colours = np.asarray(mesh.visual.vertex_colors)[:, :3] if mesh.visual.kind == "vertex" else np.full((len(mesh.vertices), 3), 128)
        return np.asarray(mesh.vertices, np.float64), colours.astype(np.uint8)
    raise OmniMapError(f"export: {directory} has neither gaussians.ply nor mesh.ply to take points from")


def write_images(views: list[ExportView], folder: Path) -> int:
    written = 0
    for view in views:
        if view.rgb is not None:
            write_png(folder / view.image_name, cv2.cvtColor(np.round(np.clip(view.rgb, 0, 1) * 255).astype(np.uint8),
                                                           cv2.COLOR_RGB2BGR))
            written += 1
    return written


def write_points_ply(path: Path, xyz: np.ndarray, rgb: np.ndarray) -> None:
    write_ply_vertices(path, {"x": xyz[:, 0].astype(np.float32), "y": xyz[:, 1].astype(np.float32),
                              "z": xyz[:, 2].astype(np.float32), "red": rgb[:, 0], "green": rgb[:, 1], "blue": rgb[:, 2]})


def inria_camera(position: int, view: ExportView) -> dict:
    """One entry of the Inria ``cameras.json``: ``position`` the camera centre and ``rotation``
    the camera-to-world rotation (rows), OpenCV axes."""
    return {"id": position, "img_name": Path(view.image_name).stem, "width": view.width, "height": view.height,
            "position": view.T_world_cam[:3, 3].tolist(), "rotation": view.T_world_cam[:3, :3].tolist(),
            "fy": float(view.K[1, 1]), "fx": float(view.K[0, 0])}


def export_inria(directory: Path, views: list[ExportView], out: Path, steps: int) -> dict:
    splats = directory / "gaussians.ply"
    if not splats.is_file():
        raise OmniMapError(f"export format=inria: {splats} is missing (map with gaussians=incremental)")
    ply = out / "point_cloud" / f"iteration_{steps}" / "point_cloud.ply"
    ply.parent.mkdir(parents=True)
    shutil.copyfile(splats, ply)
    write_json(out / "cameras.json", [inria_camera(i, v) for i, v in enumerate(views)])
    degree = read_gaussians_ply(splats).sh_degree
    # the Inria viewer parses this argparse.Namespace repr for the SH degree and the image folder
    # (paths relative to the model directory, which holds images/ too)
    (out / "cfg_args").write_text(f"Namespace(sh_degree={degree}, source_path='.', model_path='.', images='images', "
                                  "resolution=-1, white_background=False, data_device='cuda', eval=False)")
    images = write_images(views, out / "images")
    return {"cameras": len(views), "images": images, "point_cloud": str(ply.relative_to(out)), "sh_degree": degree}


def nerfstudio_intrinsics(K: np.ndarray, width: int, height: int) -> dict:
    return {"camera_model": "OPENCV", "fl_x": float(K[0, 0]), "fl_y": float(K[1, 1]),
            "cx": float(K[0, 2]) + CORNER_ORIGIN_OFFSET, "cy": float(K[1, 2]) + CORNER_ORIGIN_OFFSET, "w": int(width), "h": int(height),
            "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0}


def export_nerfstudio(directory: Path, views: list[ExportView], out: Path, steps: int) -> dict:
    if any(v.rgb is None for v in views):
        raise OmniMapError(f"export format=nerfstudio: {directory} holds no keyframe images (map with gaussians=incremental)")
    # nerfstudio takes a top-level intrinsic for every frame: keys that vary go on each frame only
    own = [nerfstudio_intrinsics(view.K, view.width, view.height) for view in views]
    shared = {key: value for key, value in own[0].items() if all(o[key] == value for o in own)}
    frames = []
    for view, intrinsics in zip(views, own):
        frame = {"file_path": f"images/{view.image_name}", "depth_file_path": f"depths/{view.image_name}",
                 "transform_matrix": (view.T_world_cam @ OPENCV_TO_OPENGL).tolist()}
        frame.update({key: value for key, value in intrinsics.items() if key not in shared})
        frames.append(frame)
        write_png(out / "depths" / view.image_name, depth_to_millimetres(view.depth))
    write_images(views, out / "images")
    write_points_ply(out / "sparse_pc.ply", *map_points(directory))
    write_json(out / "transforms.json", {**shared, "ply_file_path": "sparse_pc.ply", "frames": frames})
    return {"cameras": len(views), "images": len(views), "depths": len(views)}


def export_colmap(directory: Path, views: list[ExportView], out: Path, steps: int) -> dict:
    model = out / "sparse" / "0"
    model.mkdir(parents=True)
    cameras, camera_lines, image_lines = {}, [], []
    for image_id, view in enumerate(views, start=1):
        params = (float(view.K[0, 0]), float(view.K[1, 1]), float(view.K[0, 2]) + CORNER_ORIGIN_OFFSET,
                  float(view.K[1, 2]) + CORNER_ORIGIN_OFFSET)
        key = (view.width, view.height, params)
        if key not in cameras:
            cameras[key] = len(cameras) + 1
            camera_lines.append(f"{cameras[key]} PINHOLE {view.width} {view.height} " + " ".join(repr(p) for p in params))
        T_cam_world = np.linalg.inv(view.T_world_cam)
        x, y, z, w = Rotation.from_matrix(T_cam_world[:3, :3]).as_quat()
        if w < 0:  # one of the two equal quaternions, as COLMAP writes them
            w, x, y, z = -w, -x, -y, -z
        t = T_cam_world[:3, 3]
        pose = " ".join(repr(float(v)) for v in (w, x, y, z, *t))
        image_lines += [f"{image_id} {pose} {cameras[key]} {view.image_name}", ""]  # an empty POINTS2D line
    xyz, rgb = map_points(directory)
    point_lines = [f"{i} {p[0]!r} {p[1]!r} {p[2]!r} {c[0]} {c[1]} {c[2]} 0" for i, (p, c) in enumerate(zip(xyz.tolist(), rgb.tolist()), start=1)]
    header = "# written by omnimap export (pixel centres at +0.5, COLMAP's convention)\n"
    _write_text(model / "cameras.txt", header + "# CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n", camera_lines)
    _write_text(model / "images.txt", header + "# IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n# POINTS2D[] as (X, Y, POINT3D_ID)\n",
                image_lines)
    _write_text(model / "points3D.txt", header + "# POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n",
                point_lines)
    images = write_images(views, out / "images")
    return {"cameras": len(views), "images": images, "points": len(xyz), "model": str(model.relative_to(out))}


def _write_text(path: Path, header: str, lines: list[str]) -> None:
    text = header + "".join(line + "\n" for line in lines)
    atomic_write(path, lambda tmp: tmp.write_text(text))


EXPORTERS = {"inria": export_inria, "nerfstudio": export_nerfstudio, "colmap": export_colmap}
FORMATS = tuple(EXPORTERS)


def export(map_dir: str | Path, format: str, out: str | Path) -> dict:
    """Write the map in ``map_dir`` in ``format`` to the new or empty directory ``out``; the
    result is what the command prints. ``out`` appears complete or not at all."""
    if format not in EXPORTERS:
        raise ConfigError(f"export: format={format!r}; formats: {', '.join(FORMATS)}")
    directory, out = Path(map_dir), Path(out)
    if not directory.is_dir():
        raise OmniMapError(f"export: map={directory} is not a directory")
    if out.resolve() == directory.resolve() or directory.resolve() in out.resolve().parents:
        raise OmniMapError(f"export: out={out} is inside the map {directory}; export elsewhere")
    require_empty_output(out, "export")
    state = saved_gaussian_state(directory)
    views, steps = map_views(directory, state), optimiser_steps(state)
    del state  # the views hold what they need of it
    staging = staging_dir(out)
    staging.mkdir(parents=True)
    try:
        result = EXPORTERS[format](directory, views, staging, steps)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    if out.exists():
        out.rmdir()  # empty (checked above): publish renames the staging directory into its place
    publish(staging, out)
    return {"format": format, "out": str(out), "map": str(directory), **result}

