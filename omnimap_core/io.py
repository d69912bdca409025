"""Writing run outputs without ever leaving a half-written file behind."""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path
from typing import Callable

import numpy as np
import trimesh

from .interfaces.errors import OmniMapError


def atomic_write(path: Path, write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp_path)`` for a temporary file next to ``path``, then rename it into place.

    An exception while writing leaves any previous ``path`` untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    try:
        write(Path(tmp))
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp creates 0600; outputs are for other tools too
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def read_json(path: Path):
    """The JSON document in ``path``; OmniMapError naming the file when it is missing or not JSON."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise OmniMapError(f"{path}: file is missing") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise OmniMapError(f"{path}: not a readable JSON file ({exc})") from None


def strict_json(value):
    """``value`` with every non-finite float replaced by null (strict JSON readers reject NaN and
    Infinity); in a dict, ``<key>_reason`` then says what the value was."""
    if isinstance(value, dict):
        out = {}
        for key, item in value.items():
            if isinstance(item, float) and not math.isfinite(item):
                out[key] = None
                out.setdefault(f"{key}_reason", f"not a finite number ({item}): nothing to compute it from")
            else:
                out[key] = strict_json(item)
        return out
    if isinstance(value, (list, tuple)):
        return [strict_json(item) for item in value]
    return None if isinstance(value, float) and not math.isfinite(value) else value


def depth_to_millimetres(depth: np.ndarray) -> np.ndarray:
    """uint16 [H, W] millimetres of a depth image in metres, as 16-bit depth PNGs hold it (0: no
    depth; NaN, infinite, negative or beyond 65.535 m: 0)."""
    mm = np.round(np.nan_to_num(np.asarray(depth, np.float64), nan=0.0, posinf=0.0, neginf=0.0) * 1000.0)
    return np.where((mm > 0) & (mm <= np.iinfo(np.uint16).max), mm, 0).astype(np.uint16)


def write_json(path: Path, data) -> Path:
    """Strict JSON (:func:`strict_json`), indented, written atomically."""
    text = json.dumps(strict_json(data), indent=2, allow_nan=False) + "\n"
    return atomic_write(path, lambda tmp: tmp.write_text(text))


def write_text(path: Path, text: str) -> Path:
    return atomic_write(path, lambda tmp: tmp.write_text(text))


_PLY_TYPES = {np.dtype(np.float32): "float", np.dtype(np.float64): "double", np.dtype(np.int32): "int",
              np.dtype(np.uint8): "uchar", np.dtype(np.int64): None}


def write_ply_vertices(path: Path, properties: dict[str, np.ndarray]) -> Path:
    """A binary little-endian PLY with one ``vertex`` element and the given per-vertex properties.

    Property order is the dict's order; arrays are [N] of float32 / float64 / int32 / uint8.
    """
    columns = list(properties.items())
    n = len(columns[0][1]) if columns else 0
    dtype = []
    for name, values in columns:
        kind = _PLY_TYPES.get(np.asarray(values).dtype)
        if kind is None or len(values) != n:
            raise ValueError(f"PLY property {name}: need [N={n}] float32/float64/int32/uint8, got {np.asarray(values).dtype} {np.shape(values)}")
        dtype.append((name, np.asarray(values).dtype.newbyteorder("<")))
    table = np.empty(n, dtype=dtype)
    for name, values in columns:
        table[name] = values
    header = "ply\nformat binary_little_endian 1.0\n" + f"element vertex {n}\n"
    header += "".join(f"property {_PLY_TYPES[np.asarray(v).dtype]} {name}\n" for name, v in columns) + "end_header\n"

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            f.write(header.encode("ascii"))
            f.write(table.tobytes())

    return atomic_write(path, write)


def write_npz(path: Path, arrays: dict[str, np.ndarray]) -> Path:
    """Uncompressed .npz (no pickled objects: readers use ``np.load(..., allow_pickle=False)``)."""
    return atomic_write(path, lambda tmp: np.savez(tmp, **arrays))


def read_mesh(path: Path) -> trimesh.Trimesh:
    """The triangle mesh in ``path``; OmniMapError naming the file where it is missing or corrupt."""
    path = Path(path)
    if not path.is_file():
        raise OmniMapError(f"{path} is missing")
    try:
        mesh = trimesh.load(path, process=False, force="mesh")
        vertices, faces = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
    except Exception as exc:  # trimesh's parsers raise many types on corrupt files
        raise OmniMapError(f"{path}: not a readable mesh ({type(exc).__name__}: {exc})") from None
    if vertices.ndim != 2 or vertices.shape[1] != 3 or not np.isfinite(vertices).all():
        raise OmniMapError(f"{path}: vertices must be finite [N, 3], got shape {vertices.shape}")
    if faces.size and (faces.ndim != 2 or faces.shape[1] != 3 or faces.min() < 0 or faces.max() >= len(vertices)):
        raise OmniMapError(f"{path}: triangles must index its {len(vertices)} vertices")
    return mesh
