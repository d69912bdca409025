"""Camera geometry shared by stages (pinhole, pixel centres at integer coordinates)."""

from __future__ import annotations

import functools

import numpy as np


def pixel_grid(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """float64 [H, W] u (column) and v (row) coordinates of pixel centres."""
    v, u = np.meshgrid(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64), indexing="ij")
    return u, v


def backproject_depth(depth: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """World points float64 [N, 3] of the valid (depth > 0, and ``mask``) pixels, row-major order.

    p_world = T_world_cam · (depth[v, u] · K⁻¹ · [u, v, 1]) — the paper's Eq. (pixel2voxel)
    before voxelisation.
    """
    valid = depth > 0
    if mask is not None:
        valid &= mask
    v, u = np.nonzero(valid)
    z = depth[v, u].astype(np.float64)
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    points_cam = np.stack([x, y, z], axis=1)
    return points_cam @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]


@functools.lru_cache(maxsize=8)
def _camera_rays(height: int, width: int, K_bytes: bytes) -> tuple[np.ndarray, np.ndarray]:
    K = np.frombuffer(K_bytes, np.float64).reshape(3, 3)
    v, u = np.mgrid[0:height, 0:width].astype(np.float32)
    return ((u - K[0, 2]) / K[0, 0]).ravel(), ((v - K[1, 2]) / K[1, 1]).ravel()


def pixel_voxel_keys(depth: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray, volume) -> np.ndarray:
    """int64 [H * W, 3]: the key (``volume.point_keys``) of the voxel holding each pixel's
    back-projected depth point; pixels without depth get the camera centre's key (mask them with
    ``depth > 0``). float32 arithmetic, camera rays cached per intrinsics: the Mapper computes this
    once per frame (``VoxelUpdate.pixel_keys``) for the instance fusion and the keyframe selection."""
    height, width = depth.shape
    rx, ry = _camera_rays(height, width, np.ascontiguousarray(K, np.float64).tobytes())
    z = depth.ravel()
    T = T_world_cam.astype(np.float32)
    points = np.empty((len(z), 3), np.float32)
    for axis in range(3):  # elementwise: a [N, 3] @ [3, 3] product is slower at this size
        points[:, axis] = z * (T[axis, 0] * rx + T[axis, 1] * ry + T[axis, 2]) + T[axis, 3]
    return volume.point_keys(points)


def quaternion_to_matrix(qx: float, qy: float, qz: float, qw: float) -> np.ndarray:
    """Unit quaternion (Hamilton, x y z w order as TUM stores it) -> float64 [3, 3] rotation."""
    q = np.array([qw, qx, qy, qz], dtype=np.float64)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-8:
        raise ValueError(f"quaternion {q.tolist()} has no direction")
    w, x, y, z = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def look_at(eye: np.ndarray, target: np.ndarray, up: tuple[float, float, float] = (0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera-to-world pose (OpenCV axes: z towards ``target``, y down along -``up``)."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


#: flips OpenCV camera axes (x right, y down, z forward) to OpenGL's (x right, y up, z backwards)
#: and back: ``T_world_cam_gl = T_world_cam_cv @ OPENCV_TO_OPENGL`` (nerfstudio, Blender, SuperSplat)
OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])
#: what tools that put pixel centres at +0.5 (the image's corner at 0: COLMAP, nerfstudio, gsplat,
#: Rerun) add to omnimap's principal point, whose pixel centres are at integers
CORNER_ORIGIN_OFFSET = 0.5


def nearest_pixels(points: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray, width: int, height: int):
    """(u, v, z, inside) of world ``points`` [N, 3]: the nearest pixel (integer pixel centres), the
    z-depth, and whether the point lies in front of the camera and inside the image."""
    cam = (points - T_world_cam[:3, 3]) @ T_world_cam[:3, :3]
    z = cam[:, 2]
    safe_z = np.where(z > 1e-6, z, 1.0)
    u = np.floor(K[0, 0] * cam[:, 0] / safe_z + K[0, 2] + 0.5).astype(np.int64)
    v = np.floor(K[1, 1] * cam[:, 1] / safe_z + K[1, 2] + 0.5).astype(np.int64)
    return u, v, z, (z > 1e-6) & (u >= 0) & (u < width) & (v >= 0) & (v < height)


def resize_intrinsics(K: np.ndarray, scale_x: float, scale_y: float) -> np.ndarray:
    """Intrinsics after resizing an image by (scale_x, scale_y), pixel centres at integers.

    Pixel u covers [u - 0.5, u + 0.5]; continuous coordinate x maps to (x + 0.5) s - 0.5.
    """
    K2 = K.astype(np.float64).copy()
    K2[0, 0] *= scale_x
    K2[1, 1] *= scale_y
    K2[0, 2] = (K[0, 2] + 0.5) * scale_x - 0.5
    K2[1, 2] = (K[1, 2] + 0.5) * scale_y - 0.5
    return K2


#: a block's depths are averaged when they span at most this fraction of the nearest (one
#: surface); otherwise the nearest is kept, so that no depth lands between two surfaces
DEPTH_BLOCK_SPREAD = 0.05


def downscale_frame(rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, factor: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rgb, depth, K) at 1/``factor`` of the resolution: pixel (i, j) is the factor x factor block
    of source pixels starting at (factor i, factor j); the rows and columns that fill no whole
    block are dropped. Colour is the block's mean. Depth is the harmonic mean of the block (exact
    on a plane: 1/z is affine in pixel coordinates) when every pixel of it is valid and on one
    surface (spread <= DEPTH_BLOCK_SPREAD), else its nearest valid depth (0 if none). K follows
    :func:`resize_intrinsics`: the block's centre is the new pixel's centre."""
    if factor == 1:
        return rgb, depth, K
    height, width = depth.shape[0] // factor, depth.shape[1] // factor
    blocks = lambda image: image[:height * factor, :width * factor].reshape(height, factor, width, factor, *image.shape[2:])
    small_rgb = blocks(rgb).mean(axis=(1, 3), dtype=np.float64).astype(rgb.dtype)
    d = blocks(depth).transpose(0, 2, 1, 3).reshape(height, width, factor * factor).astype(np.float64)
    valid = d > 0
    nearest = np.where(valid, d, np.inf).min(axis=-1)
    farthest = np.where(valid, d, 0.0).max(axis=-1)
    one_surface = valid.all(axis=-1) & (farthest - nearest <= DEPTH_BLOCK_SPREAD * nearest)
    with np.errstate(divide="ignore"):
        harmonic = factor * factor / (1.0 / np.where(valid, d, 1.0)).sum(axis=-1)
    small_depth = np.where(one_surface, harmonic, np.where(np.isfinite(nearest), nearest, 0.0)).astype(depth.dtype)
    return small_rgb, small_depth, resize_intrinsics(K, 1.0 / factor, 1.0 / factor)


def register_depth(depth: np.ndarray, K_depth: np.ndarray, K_color: np.ndarray, T_color_depth: np.ndarray,
                   color_shape: tuple[int, int]) -> np.ndarray:
    """Depth image of an unregistered RGB-D sensor re-expressed in its colour camera.

    Every valid depth pixel is back-projected with ``K_depth``, moved into the colour camera by
    ``T_color_depth`` (4x4, depth-camera to colour-camera coordinates), and written at its
    nearest colour pixel (``color_shape`` = (H, W), intrinsics ``K_color``) as its colour-camera
    z; where several land on one pixel the nearest wins. Pixels that no depth pixel reaches are 0.
    """
    height, width = color_shape
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    points = np.stack([(u - K_depth[0, 2]) / K_depth[0, 0] * z, (v - K_depth[1, 2]) / K_depth[1, 1] * z, z], axis=1)
    points = points @ T_color_depth[:3, :3].T + T_color_depth[:3, 3]
    in_front = points[:, 2] > 0
    points = points[in_front]
    uc = np.floor(K_color[0, 0] * points[:, 0] / points[:, 2] + K_color[0, 2] + 0.5).astype(np.int64)
    vc = np.floor(K_color[1, 1] * points[:, 1] / points[:, 2] + K_color[1, 2] + 0.5).astype(np.int64)
    inside = (uc >= 0) & (uc < width) & (vc >= 0) & (vc < height)
    uc, vc, zc = uc[inside], vc[inside], points[inside, 2]
    order = np.argsort(-zc, kind="stable")  # far first: a nearer point written later overwrites it
    registered = np.zeros((height, width), np.float32)
    registered[vc[order], uc[order]] = zc[order]
    return registered
