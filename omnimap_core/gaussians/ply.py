"""``gaussians.ply``: the standard 3DGS splat layout (as the Inria code and splat viewers read it).

One ``vertex`` element, binary little-endian float32 properties in this order::

    x y z  nx ny nz  f_dc_0 f_dc_1 f_dc_2  f_rest_0 .. f_rest_{3(K-1)-1}  opacity
    scale_0 scale_1 scale_2  rot_0 rot_1 rot_2 rot_3  [instance (int)]

``opacity`` is the logit, ``scale_*`` natural-log standard deviations, ``rot_*`` the quaternion
(w, x, y, z), normals are zero (3DGS writes zeros). ``f_rest`` is channel-major: coefficient k
(k >= 1) of channel c is ``f_rest_{c (K-1) + k - 1}``, K = (degree + 1)^2. omnimap adds an int
``instance`` property (0 = none); a PLY without it loads with every instance 0. Files are read
with ``plyfile``: binary little- or big-endian and ASCII, any property types, extra properties
ignored.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import plyfile
import torch

from ..interfaces.errors import StageInputError
from ..interfaces.rasterizer import Gaussians
from ..io import write_ply_vertices

STAGE = "gaussians.ply"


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
    """The ``vertex`` element of a PLY file (binary of either byte order, or ASCII) as a structured array."""
    try:
        # mmap=False: a file cut short or with a corrupt count is an error now, not a fault on first access
        ply = plyfile.PlyData.read(str(path), mmap=False)
    except plyfile.PlyParseError as exc:
        problem = str(exc)
        if "early end-of-file" in problem or "end of file" in problem:
            problem = f"truncated ({problem})"
        raise StageInputError(STAGE, str(path), f"not a readable PLY file: {problem}") from None
    except (ValueError, TypeError, UnicodeDecodeError, MemoryError, OverflowError) as exc:  # header values numpy cannot take
        raise StageInputError(STAGE, str(path), f"not a readable PLY file ({type(exc).__name__}: {exc})") from None
    if "vertex" not in ply:
        raise StageInputError(STAGE, str(path), "no 'vertex' element")
    vertex = ply["vertex"]
    lists = [p.name for p in vertex.properties if isinstance(p, plyfile.PlyListProperty)]
    if lists:
        raise StageInputError(STAGE, str(path), f"list properties {lists} in the vertex element")
    return vertex.data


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
