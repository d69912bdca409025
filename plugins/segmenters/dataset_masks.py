"""``dataset_masks``: GT instance masks as a stand-in front end, with a seeded failure model.

The masks' ids are dropped (the map must associate instances across frames itself); captions
come from the GT class names, optionally with a colour word from the mask's mean colour ("a red
chair"). The noise model reproduces the front-end failures OmniMap is designed to survive, each
drawn independently per mask and frame from ``seed``:

* ``miss_prob``: the mask is not detected;
* ``split_prob``: over-segmentation, the mask is cut in two across its principal axis;
* ``merge_prob``: under-segmentation, the mask is merged with an adjacent one;
* ``boundary_jitter_px``: the boundary moves by up to this many pixels (erode or dilate);
* ``wrong_caption_prob``: the caption names another class.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass, field
from typing import List

import cv2
import numpy as np

from omnimap_core.interfaces.errors import StageInputError
from omnimap_core.interfaces import Detection, Frame, InstanceMask, PluginSpec, SegmenterCaptioner, hookimpl

#: hue ranges (degrees) of the colour words
HUES = [(15, "red"), (45, "orange"), (70, "yellow"), (165, "green"), (200, "cyan"), (260, "blue"), (320, "purple"), (345, "pink"), (360, "red")]


@dataclass
class DatasetMasksConfig:
    seed: int = 0
    #: prefix captions with a colour word computed from the mask's pixels
    color_words: bool = False
    #: GT classes that produce no mask
    exclude_classes: List[str] = field(default_factory=lambda: ["unlabeled"])
    miss_prob: float = 0.0
    split_prob: float = 0.0
    merge_prob: float = 0.0
    boundary_jitter_px: int = 0
    wrong_caption_prob: float = 0.0


def color_word(rgb: np.ndarray) -> str:
    """A colour name for float [N, 3] pixels in [0, 1] (their mean, in HSV)."""
    r, g, b = np.clip(rgb.mean(axis=0), 0, 1)
    h, s, v = colorsys.rgb_to_hsv(r, g, b)
    if v < 0.2:
        return "black"
    if s < 0.2:
        return "white" if v > 0.75 else "gray"
    degrees = h * 360
    return next(name for limit, name in HUES if degrees <= limit)


class DatasetMasks(SegmenterCaptioner):
    needs_detections = False

    def __init__(self, config: DatasetMasksConfig):
        for name in ("miss_prob", "split_prob", "merge_prob", "wrong_caption_prob"):
            p = getattr(config, name)
            if not 0.0 <= p <= 1.0:
                raise StageInputError("segmenter:dataset_masks", name, f"must lie in [0, 1], got {p}")
        self.config = config
        self.class_names: dict[int, str] = {}

    def bind_dataset(self, class_names: dict[int, str]) -> None:
        self.class_names = dict(class_names)

    def segment(self, frame: Frame, detections: list[Detection]) -> list[InstanceMask]:
        if frame.gt_instance_mask is None or frame.gt_class_mask is None:
            raise StageInputError("segmenter:dataset_masks", "frame.gt_instance_mask",
                                  "this dataset has no GT instance/class masks; choose another segmenter")
        c = self.config
        rng = np.random.default_rng([c.seed, frame.index])
        names = [n for n in self.class_names.values() if n not in c.exclude_classes]
        masks, classes = [], []
        for instance_id in np.unique(frame.gt_instance_mask):
            if instance_id == 0:
                continue
            mask = frame.gt_instance_mask == instance_id
            class_name = self.class_names.get(int(np.bincount(frame.gt_class_mask[mask]).argmax()), "object")
            if class_name in c.exclude_classes:
                continue
            masks.append(mask)
            classes.append(class_name)
        masks, classes = self._merge(masks, classes, rng)
        out = []
        for mask, class_name in zip(masks, classes):
            if rng.random() < c.miss_prob:
                continue
            if c.boundary_jitter_px > 0:
                mask = self._jitter(mask, rng)
            if rng.random() < c.wrong_caption_prob and len(names) > 1:
                class_name = rng.choice([n for n in names if n != class_name])
            pieces = self._split(mask) if rng.random() < c.split_prob else [mask]
            for piece in pieces:
                if piece.any():
                    caption = f"a {color_word(frame.rgb[piece])} {class_name}" if c.color_words else str(class_name)
                    out.append(InstanceMask(piece, caption))
        return out

    def _merge(self, masks, classes, rng):
        if self.config.merge_prob <= 0 or len(masks) < 2:
            return masks, classes
        kernel = np.ones((5, 5), np.uint8)
        merged = [False] * len(masks)
        out_m, out_c = [], []
        for i, mask in enumerate(masks):
            if merged[i]:
                continue
            if rng.random() < self.config.merge_prob:
                grown = cv2.dilate(mask.astype(np.uint8), kernel).astype(bool)
                neighbours = [j for j in range(i + 1, len(masks)) if not merged[j] and (grown & masks[j]).any()]
                if neighbours:
                    j = neighbours[int(rng.integers(len(neighbours)))]
                    merged[j] = True
                    bigger = i if mask.sum() >= masks[j].sum() else j
                    mask, classes_i = mask | masks[j], classes[bigger]
                    out_m.append(mask)
                    out_c.append(classes_i)
                    continue
            out_m.append(mask)
            out_c.append(classes[i])
        return out_m, out_c

    def _jitter(self, mask, rng):
        k = int(rng.integers(1, self.config.boundary_jitter_px + 1))
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * k + 1, 2 * k + 1))
        op = cv2.erode if rng.random() < 0.5 else cv2.dilate
        return op(mask.astype(np.uint8), kernel).astype(bool)

    @staticmethod
    def _split(mask):
        v, u = np.nonzero(mask)
        if len(u) < 2:
            return [mask]
        points = np.stack([u, v], axis=1).astype(np.float64)
        centred = points - points.mean(axis=0)
        axis = np.linalg.svd(centred, full_matrices=False)[2][0]
        side = centred @ axis > 0
        a = np.zeros_like(mask)
        a[v[side], u[side]] = True
        return [a, mask & ~a]


@hookimpl
def omnimap_segmenters():
    return [PluginSpec("dataset_masks", DatasetMasks, DatasetMasksConfig, "GT instance masks + class captions, seeded noise model")]
