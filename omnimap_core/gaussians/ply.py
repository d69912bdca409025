"""``gaussians.ply``: the standard 3DGS splat layout (as the Inria code and splat viewers read it).

One ``vertex`` element, binary little-endian float32 properties in this order::

    x y z  nx ny nz  f_dc_0 f_dc_1 f_dc_2  f_rest_0 .. f_rest_{3(K-1)-1}  opacity
    scale_0 scale_1 scale_2  rot_0 rot_1 rot_2 rot_3  [instance (int)]

``opacity`` is the logit, ``scale_*`` natural-log standard deviations, ``rot_*`` the quaternion
(w, x, y, z), normals are zero (3DGS writes zeros). ``f_rest`` is channel-major: coefficient k
(k >= 1) of channel c is ``f_rest_{c (K-1) + k - 1}``, K = (degree + 1)^2. omnimap adds an int
``instance`` property (0 = none); a PLY without it loads with every instance 0.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from ..interfaces.errors import StageInputError
from ..interfaces.rasterizer import Gaussians
from ..io import write_ply_vertices

STAGE = "gaussians.ply"
_PLY_DTYPES = {"float": "<f4", "float32": "<f4", "double": "<f8", "float64": "<f8", "int": "<i4", "int32": "<i4",
               "uint": "<u4", "uint32": "<u4", "short": "<i2", "int16": "<i2", "ushort": "<u2", "uint16": "<u2",
               "uchar": "u1", "uint8": "u1", "char": "i1", "int8": "i1"}


def write_gaussians_ply(path: Path, gaussians: Gaussians) -> Path:
    """Write ``gaussians`` (detached) in the standard layout plus ``instance``; atomic."""
    n = len(gaussians)
    sh = gaussians.sh.detach().cpu().float().numpy()
    props: dict[str, np.ndarray] = {}
    means = gaussians.means.detach().cpu().float().numpy()
    for i, axis in enumerate("xyz"):
        props[axis] = means[:, i]
    for axis in ("nx", "ny", "nz"):
        props[axis] = np.zeros(n, np.float32)
    for c in range(3):
        props[f"f_dc_{c}"] = sh[:, 0, c]
    rest = sh[:, 1:, :].transpose(0, 2, 1).reshape(n, -1)  # [N, 3, K-1] channel-major
    for j in range(rest.shape[1]):
        props[f"f_rest_{j}"] = rest[:, j]
    props["opacity"] = gaussians.opacity_logits.detach().cpu().float().numpy().reshape(n)
    scales = gaussians.log_scales.detach().cpu().float().numpy()
    for i in range(3):
        props[f"scale_{i}"] = scales[:, i]
    quats = gaussians.quats.detach().cpu().float().numpy()
    for i in range(4):
        props[f"rot_{i}"] = quats[:, i]
    ids = gaussians.instance_ids
    props["instance"] = (np.zeros(n, np.int32) if ids is None else ids.detach().cpu().numpy().astype(np.int32))
    return write_ply_vertices(Path(path), {k: np.ascontiguousarray(v) for k, v in props.items()})


def _read_vertex_table(path: Path) -> np.ndarray:
    with open(path, "rb") as f:
        if f.readline().strip() != b"ply":
            raise StageInputError(STAGE, str(path), "not a PLY file (no 'ply' magic line)")
        fmt, count, fields, element = None, None, [], None
        while True:
            line = f.readline()
            if not line:
                raise StageInputError(STAGE, str(path), "header has no 'end_header'")
            words = line.decode("ascii", errors="replace").split()
            if not words or words[0] in ("comment", "obj_info"):
                continue
            if words[0] == "end_header":
                break
            sizes = {"format": 2, "element": 3, "property": 3}
            if len(words) < sizes.get(words[0], 0):
                raise StageInputError(STAGE, str(path), f"malformed header line {line.strip()[:80]!r}")
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                element = words[1]
                if element == "vertex":
                    if not words[2].isdigit():
                        raise StageInputError(STAGE, str(path), f"vertex count {words[2][:20]!r} is not a non-negative integer")
                    count = int(words[2])
                elif count is not None:
                    raise StageInputError(STAGE, str(path), f"element '{element}' after 'vertex' is not supported")
            elif words[0] == "property" and element == "vertex":
                if words[1] == "list":
                    raise StageInputError(STAGE, str(path), f"list property '{words[-1]}' in vertex element")
                if words[1] not in _PLY_DTYPES:
                    raise StageInputError(STAGE, str(path), f"property '{words[2]}' has unknown type '{words[1]}'")
                if words[2] in (name for name, _ in fields):
                    raise StageInputError(STAGE, str(path), f"property '{words[2]}' is declared twice")
                fields.append((words[2], _PLY_DTYPES[words[1]]))
        if fmt != "binary_little_endian":
            raise StageInputError(STAGE, str(path), f"format '{fmt}': only binary_little_endian splat files are read")
        if count is None:
            raise StageInputError(STAGE, str(path), "no 'vertex' element")
        dtype = np.dtype(fields)
        remaining = os.fstat(f.fileno()).st_size - f.tell()
        if dtype.itemsize * count > remaining:  # checked before reading: a corrupt count may be huge
            raise StageInputError(STAGE, str(path), f"truncated: {count} vertices need {dtype.itemsize * count} bytes, file has {remaining}")
        data = f.read(dtype.itemsize * count)
    if len(data) != dtype.itemsize * count:
        raise StageInputError(STAGE, str(path), f"truncated: {count} vertices need {dtype.itemsize * count} bytes, file has {len(data)}")
    return np.frombuffer(data, dtype=dtype, count=count)


def read_gaussians_ply(path: Path) -> Gaussians:
    """Load a splat PLY in the standard layout (with or without omnimap's ``instance``)."""
    path = Path(path)
    if not path.is_file():
        raise StageInputError(STAGE, str(path), "file not found")
    table = _read_vertex_table(path)
    names = set(table.dtype.names or ())
    required = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", *(f"scale_{i}" for i in range(3)),
                *(f"rot_{i}" for i in range(4))]
    missing = [k for k in required if k not in names]
    if missing:
        raise StageInputError(STAGE, str(path), f"missing properties {missing} of the standard 3DGS layout")
    n_rest = sum(1 for k in names if k.startswith("f_rest_"))
    coeffs = n_rest // 3 + 1
    degree = int(round(coeffs ** 0.5)) - 1
    if n_rest % 3 or (degree + 1) ** 2 != coeffs or any(f"f_rest_{j}" not in names for j in range(n_rest)):
        raise StageInputError(STAGE, str(path), f"{n_rest} f_rest_* properties do not form SH degree 0..3 (need 3((d+1)^2 - 1), numbered from 0)")

    def column(*keys: str) -> torch.Tensor:
        return torch.from_numpy(np.stack([table[k].astype(np.float32) for k in keys], axis=1))

    n = len(table)
    dc = column("f_dc_0", "f_dc_1", "f_dc_2")[:, None, :]
    rest = column(*(f"f_rest_{j}" for j in range(n_rest))) if n_rest else torch.zeros((n, 0))
    rest = rest.reshape(n, 3, coeffs - 1).transpose(1, 2)
    instance = torch.from_numpy(table["instance"].astype(np.int64)) if "instance" in names else torch.zeros(n, dtype=torch.long)
    gaussians = Gaussians(
        means=column("x", "y", "z"),
        quats=column(*(f"rot_{i}" for i in range(4))),
        log_scales=column(*(f"scale_{i}" for i in range(3))),
        opacity_logits=column("opacity")[:, 0],
        sh=torch.cat([dc, rest], dim=1).contiguous(),
        instance_ids=instance,
    )
    for name in ("means", "quats", "log_scales", "opacity_logits", "sh"):
        if not torch.isfinite(getattr(gaussians, name)).all():
            raise StageInputError(STAGE, str(path), f"non-finite values in {name}")
    return gaussians
