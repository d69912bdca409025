"""Reading matrices, poses and timestamped lists from text files (datasets and ``omnimap render``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from omnimap_core.interfaces.checks import rigid_transform_problem
from omnimap_core.interfaces.errors import DatasetError
from omnimap_core.geometry import quaternion_to_matrix


def read_text(path: Path) -> str:
    """A text file's contents; DatasetError naming the file where it is not readable text."""
    try:
        return Path(path).read_text()
    except UnicodeDecodeError as exc:
        raise DatasetError(f"{path}: not a text file ({exc.reason} at byte {exc.start})") from None
    except OSError as exc:
        raise DatasetError(f"{path}: cannot be read ({exc.strerror})") from None


def read_matrix(path: Path, rows: int, cols: int) -> np.ndarray:
    """A whitespace-separated rows x cols float64 matrix from a text file."""
    if not path.is_file():
        raise DatasetError(f"missing file: {path}")
    try:
        values = np.array(read_text(path).split(), dtype=np.float64)
    except ValueError as exc:
        raise DatasetError(f"{path}: not a numeric matrix ({exc})") from exc
    if values.size != rows * cols:
        raise DatasetError(f"{path}: expected a {rows}x{cols} matrix ({rows * cols} numbers), got {values.size}")
    return values.reshape(rows, cols)


def read_intrinsics(path: Path, rows: int, cols: int) -> np.ndarray:
    """:func:`read_matrix` of a camera's intrinsics, which must be finite."""
    K = read_matrix(path, rows, cols)
    if not np.isfinite(K).all():
        raise DatasetError(f"{path}: intrinsics with non-finite values (NaN or infinity)")
    return K


def check_pose(T: np.ndarray, where: str) -> np.ndarray:
    problem = rigid_transform_problem(T)
    if problem:
        raise DatasetError(f"{where}: camera pose {problem}")
    return T


def read_timestamped(path: Path, columns: int) -> list[tuple[float, list[str]]]:
    """Rows of a TUM list file: (timestamp, the remaining ``columns`` fields)."""
    if not path.is_file():
        raise DatasetError(f"tum: missing file {path}")
    rows = []
    for line_number, line in enumerate(read_text(path).splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) != columns + 1:
            raise DatasetError(f"{path} line {line_number}: expected {columns + 1} fields, got {len(parts)}")
        try:
            rows.append((float(parts[0]), parts[1:]))
        except ValueError as exc:
            raise DatasetError(f"{path} line {line_number}: bad timestamp {parts[0]!r}") from exc
    return rows


def read_pose_lines(path: Path) -> list[tuple[int, np.ndarray]]:
    """(line number, checked 4x4 camera-to-world) of a file with one row-major 4x4 pose per line
    (NICE-SLAM / Replica ``traj.txt``); blank lines and ``#`` comments are skipped."""
    if not path.is_file():
        raise DatasetError(f"missing pose file {path}")
    poses = []
    for number, line in enumerate(read_text(path).splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            values = np.array(line.replace(",", " ").split(), dtype=np.float64)
        except ValueError as exc:
            raise DatasetError(f"{path} line {number}: not numeric ({exc})") from exc
        if values.size != 16:
            raise DatasetError(f"{path} line {number}: expected 16 numbers (a row-major 4x4 pose), got {values.size}")
        poses.append((number, check_pose(values.reshape(4, 4), f"{path} line {number}")))
    return poses


def tum_pose(values: list[str], where: str) -> np.ndarray:
    """Camera-to-world 4x4 from TUM's "tx ty tz qx qy qz qw" fields, checked to be rigid."""
    try:
        tx, ty, tz, qx, qy, qz, qw = (float(v) for v in values)
        T = np.eye(4)
        T[:3, :3] = quaternion_to_matrix(qx, qy, qz, qw)
    except ValueError as exc:
        raise DatasetError(f"{where}: bad pose {values} ({exc})") from exc
    T[:3, 3] = (tx, ty, tz)
    return check_pose(T, where)
