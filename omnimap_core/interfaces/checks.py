"""Shape and dtype checks for arrays crossing stage boundaries.

``check_array(x, stage, name, ("H", "W", 3), np.float32)`` checks the number of dimensions, the
fixed sizes and the dtype, binds symbolic sizes ("H", "W") in ``dims`` so that later checks agree
with earlier ones, and raises :class:`StageInputError` naming stage, field, expected and actual
shape. No ``assert``: these checks must survive ``python -O``.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from .errors import StageInputError

Dim = int | str


def _format_shape(shape: Sequence[Dim]) -> str:
    return "(" + ", ".join(str(d) for d in shape) + ")"


def check_array(
    x,
    stage: str,
    name: str,
    shape: Sequence[Dim],
    dtype=None,
    dims: dict[str, int] | None = None,
) -> np.ndarray:
    """Check that ``x`` is a numpy array of ``shape`` (ints fixed, strings symbolic) and ``dtype``."""
    if not isinstance(x, np.ndarray):
        raise StageInputError(stage, name, f"expected a numpy array, got {type(x).__name__}")
    if x.ndim != len(shape):
        raise StageInputError(
            stage, name, f"expected shape {_format_shape(shape)}, got {tuple(x.shape)}"
        )
    bound = dims if dims is not None else {}
    for axis, (want, got) in enumerate(zip(shape, x.shape)):
        if isinstance(want, int):
            if want != got:
                raise StageInputError(
                    stage, name, f"expected shape {_format_shape(shape)}, got {tuple(x.shape)}"
                )
        elif want in bound and bound[want] != got:
            raise StageInputError(
                stage,
                name,
                f"expected shape {_format_shape(shape)} with {want}={bound[want]}, "
                f"got {tuple(x.shape)} (axis {axis})",
            )
        else:
            bound[want] = got
    if dtype is not None and x.dtype != np.dtype(dtype):
        raise StageInputError(stage, name, f"expected dtype {np.dtype(dtype)}, got {x.dtype}")
    return x


def check_finite(x: np.ndarray, stage: str, name: str) -> None:
    if not np.all(np.isfinite(x)):
        raise StageInputError(stage, name, "contains NaN or infinite values")


def check_range(x: np.ndarray, stage: str, name: str, low: float, high: float) -> None:
    if x.size and (float(x.min()) < low or float(x.max()) > high):
        raise StageInputError(
            stage, name, f"values must lie in [{low}, {high}], got [{x.min():.4g}, {x.max():.4g}]"
        )


def rigid_transform_problem(T: np.ndarray, tol: float = 1e-4) -> str | None:
    """Why ``T`` is not a rigid 4x4 transform (rotation + translation), or None if it is."""
    if T.shape != (4, 4):
        return f"expected a 4x4 matrix, got shape {T.shape}"
    if not np.all(np.isfinite(T)):
        return "has non-finite entries"
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=tol):
        return f"last row must be [0, 0, 0, 1], got {T[3].tolist()}"
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=tol * 10):
        return "rotation block is not orthonormal (scaled or sheared pose)"
    if np.linalg.det(R) < 0:
        return "rotation block is a reflection (det < 0)"
    return None


def check_positive(config, section: str, names: Sequence[str]) -> None:
    """ValueError naming ``section.name`` for each of the config's ``names`` that is not a finite number > 0."""
    for name in names:
        value = getattr(config, name)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or value <= 0:
            raise ValueError(f"{section}.{name}: must be a number > 0, got {value!r}")
