"""``dataset_masks``: GT instance masks as a stand-in front end, with a seeded failure model.

The masks' ids are dropped (the map must associate instances across frames itself). Captions
are the GT class names (``captions=class_names``, the plugin's default: an oracle, so that
zero-shot segmentation then measures only the geometric fusion) or come from a seeded caption
model (``captions=realistic``, the default failure model's): per mask and frame, a paraphrase
of the class (``PARAPHRASES``: "office chair", "a seat") with ``paraphrase_prob``, the basic
colour term of the mask's pixels with ``colour_word_prob``, a material word with
``material_word_prob``, or a caption naming no class ("object") with ``generic_caption_prob``.
The rates are this project's assumptions, not measured on a captioner. The noise model
reproduces the front-end failures OmniMap is designed to survive, each drawn independently per
mask and frame from ``seed``:

* ``miss_prob``: the mask is not detected;
* ``split_prob``: over-segmentation, the mask is cut in two across its principal axis;
* ``merge_prob``: under-segmentation, the mask is merged with an adjacent one;
* ``boundary_jitter``: the boundary moves (erodes or dilates) by up to this many image widths,
  rounded half up to whole pixels (0.00625: 2 px at 320 wide, 1 px at 160), so that the same
  setting is the same front end at every resolution (as the fusion's mask filters are);
  ``boundary_jitter_px`` gives it in pixels instead (and wins: configs written before the
  fraction existed);
* ``wrong_caption_prob``: the caption names another class.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional

import cv2
import numpy as np

from omnimap_core.colours import colour_name
from omnimap_core.interfaces.errors import StageInputError
from omnimap_core.semantics.masks import fraction_pixels
from omnimap_core.interfaces import Detection, Frame, InstanceMask, PluginSpec, SegmenterCaptioner, hookimpl


#: what captioners call the synthetic room's classes and other common indoor ones besides their
#: names: paraphrases, near-synonyms and kinds (a project list)
PARAPHRASES = {
    "wall": ["painted wall", "wall panel", "partition"],
    "floor": ["ground", "flooring", "wooden floor", "carpet"],
    "ceiling": ["ceiling panel", "roof", "overhead ceiling"],
    "table": ["desk", "dining table", "coffee table", "side table", "wooden table"],
    "chair": ["office chair", "seat", "dining chair", "armchair", "stool"],
    "cabinet": ["cupboard", "wardrobe", "dresser", "storage cabinet", "chest of drawers"],
    "ball": ["sphere", "toy ball", "football", "globe"],
    "lamp": ["floor lamp", "light", "standing lamp", "lampshade"],
    "box": ["cardboard box", "crate", "package", "cube"],
    "sofa": ["couch", "settee", "loveseat"],
    "bed": ["mattress", "double bed", "bunk"],
    "door": ["doorway", "wooden door", "entrance"],
    "window": ["window pane", "glass window", "windowsill"],
    "shelf": ["bookshelf", "shelving", "rack"],
    "plant": ["potted plant", "houseplant", "flower pot"],
}
#: material words of realistic captions (drawn, not read from the pixels)
MATERIALS = ("wooden", "metal", "plastic", "fabric", "stone")
#: captions that name no class
GENERIC_CAPTIONS = ("object", "thing", "item", "furniture")
CAPTION_MODELS = ("class_names", "realistic")


@dataclass
class DatasetMasksConfig:
    seed: int = 0
    #: class_names (the GT class name: an oracle) | realistic (the caption model of the module docstring)
    captions: str = "class_names"
    paraphrase_prob: float = 0.5
    #: the basic colour term of the mask's mean colour (omnimap_core.colours)
    colour_word_prob: float = 0.3
    material_word_prob: float = 0.1
    generic_caption_prob: float = 0.05
    #: GT classes that produce no mask
    exclude_classes: List[str] = field(default_factory=lambda: ["unlabeled"])
    miss_prob: float = 0.0
    split_prob: float = 0.0
    merge_prob: float = 0.0
    boundary_jitter: float = 0.0
    boundary_jitter_px: Optional[int] = None
    wrong_caption_prob: float = 0.0


class DatasetMasks(SegmenterCaptioner):
    needs_detections = False

    def __init__(self, config: DatasetMasksConfig):
        for name in ("miss_prob", "split_prob", "merge_prob", "wrong_caption_prob", "paraphrase_prob", "colour_word_prob",
                     "material_word_prob", "generic_caption_prob"):
            p = getattr(config, name)
            if not 0.0 <= p <= 1.0:
                raise StageInputError("segmenter:dataset_masks", name, f"must lie in [0, 1], got {p}")
        if not config.boundary_jitter >= 0 or (config.boundary_jitter_px is not None and config.boundary_jitter_px < 0):
            raise StageInputError("segmenter:dataset_masks", "boundary_jitter",
                                  f"must be >= 0, got {config.boundary_jitter} (boundary_jitter_px {config.boundary_jitter_px})")
        if config.captions not in CAPTION_MODELS:
            raise StageInputError("segmenter:dataset_masks", "captions", f"must be one of {', '.join(CAPTION_MODELS)}, got {config.captions!r}")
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
        # the captions draw from their own stream, so that a caption model leaves the masks as they were
        caption_rng = np.random.default_rng([c.seed, frame.index, 1])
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
        jitter_px = self.jitter_pixels(frame.rgb.shape[1])
        out = []
        for mask, class_name in zip(masks, classes):
            if rng.random() < c.miss_prob:
                continue
            if jitter_px > 0:
                mask = self._jitter(mask, jitter_px, rng)
            if rng.random() < c.wrong_caption_prob and len(names) > 1:
                class_name = rng.choice([n for n in names if n != class_name])
            pieces = self._split(mask) if rng.random() < c.split_prob else [mask]
            for piece in pieces:
                if piece.any():
                    out.append(InstanceMask(piece, self._caption(str(class_name), frame.rgb[piece], caption_rng)))
        return out

    def _caption(self, class_name: str, pixels: np.ndarray, rng: np.random.Generator) -> str:
        """The caption of a mask of ``class_name`` whose pixels' colours are ``pixels`` [N, 3]."""
        c = self.config
        if c.captions == "class_names":
            return class_name
        if rng.random() < c.generic_caption_prob:
            return str(rng.choice(GENERIC_CAPTIONS))
        noun = str(rng.choice(PARAPHRASES[class_name])) if class_name in PARAPHRASES and rng.random() < c.paraphrase_prob else class_name
        words = [colour_name(pixels.mean(axis=0))] if rng.random() < c.colour_word_prob else []
        if rng.random() < c.material_word_prob:
            words.append(str(rng.choice(MATERIALS)))
        phrase = " ".join([*words, noun])
        return f"{'an' if phrase[0] in 'aeiou' else 'a'} {phrase}"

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

    def jitter_pixels(self, width: int) -> int:
        """The largest boundary move in pixels of an image ``width`` pixels wide."""
        c = self.config
        return c.boundary_jitter_px if c.boundary_jitter_px is not None else fraction_pixels(c.boundary_jitter, width)

    @staticmethod
    def _jitter(mask, max_px: int, rng):
        k = int(rng.integers(1, max_px + 1))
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
