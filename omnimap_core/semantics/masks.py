"""Mask post-processing of the 2-D front end (paper, "Open-set Instance Detection and Segmentation").

Overlaps are resolved with smaller masks taking priority over larger ones (a cup on a table keeps
its pixels), edges are eroded (the official implementation uses a 5x5 kernel at Replica's
1200x680) so that mixed boundary pixels do not reach the map, and masks left with fewer than
``min_area`` pixels are dropped. The config gives both relative to the image
(:func:`mask_filter_pixels`): 5 px and 100 px erase whole objects at 160x120.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from ..interfaces import InstanceMask
from ..interfaces.errors import ConfigError


def fraction_pixels(fraction: float, width: int) -> int:
    """``fraction`` of an image ``width`` pixels wide, in whole pixels rounded half up: how the
    front end's relative sizes (erosion radius, boundary jitter) become pixels."""
    return math.floor(fraction * width + 0.5)


def mask_filter_pixels(erosion_radius: float, min_area: float, width: int, height: int) -> tuple[int, int]:
    """(erosion kernel side, smallest mask area) in pixels of a ``width`` x ``height`` image, from
    ``fusion.mask_erosion_radius`` (in image widths) and ``fusion.min_mask_area`` (in image areas):
    side 2 r + 1 with r = radius * width rounded half up (1 = no erosion), area min_area * width *
    height rounded half up."""
    if not erosion_radius >= 0 or not min_area >= 0:
        raise ConfigError(f"fusion.mask_erosion_radius / fusion.min_mask_area: must be >= 0 (fractions of the image), "
                          f"got {erosion_radius}, {min_area}")
    return 2 * fraction_pixels(erosion_radius, width) + 1, math.floor(min_area * width * height + 0.5)


def postprocess_masks(masks: list[InstanceMask], erosion_px: int = 5, min_area: int = 100) -> list[InstanceMask]:
    if not masks:
        return []
    order = np.argsort([int(m.mask.sum()) for m in masks], kind="stable")
    taken = np.zeros_like(masks[0].mask, dtype=bool)
    kernel = np.ones((erosion_px, erosion_px), np.uint8) if erosion_px > 1 else None
    kept: list[tuple[int, InstanceMask]] = []
    for i in order:
        m = masks[i]
        own = m.mask & ~taken
        taken |= m.mask
        if kernel is not None:
            own = cv2.erode(own.astype(np.uint8), kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)
        if own.sum() >= min_area:
            kept.append((int(i), InstanceMask(own, m.caption, m.score, m.embedding)))
    return [m for _, m in sorted(kept, key=lambda t: t[0])]  # back in the front end's order
