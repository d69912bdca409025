"""``sam_onnx``: Segment-Anything / MobileSAM as the usual ONNX pair, prompted by detector boxes.

Encoder contract (SAM's image encoder export): input float32 [1, 3, 1024, 1024] — the frame
resized so that its longest side is 1024, normalised with SAM's pixel mean / std (ImageNet, in
0-255 units), zero-padded at the bottom / right — output ``image_embeddings`` [1, 256, 64, 64].
Decoder contract (SAM's ``scripts/export_onnx_model.py``): inputs ``image_embeddings``,
``point_coords`` [1, N, 2] and ``point_labels`` [1, N] in the 1024 frame (a box is two points with
labels 2 and 3), ``mask_input`` [1, 1, 256, 256], ``has_mask_input`` [1], ``orig_im_size`` [2];
outputs mask logits and ``iou_predictions``. Masks at the frame's resolution are used as they
are; low-resolution (256 x 256) masks are upsampled as SAM does (to 1024, crop the padding, resize
to the frame). Captions come from the detector's class names; a joint segmenter-captioner such as
TAP fits the same interface with captions of its own.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import List

import cv2
import numpy as np
from omegaconf import MISSING

from omnimap_core.interfaces.errors import PluginError
from omnimap_core.interfaces import Detection, Frame, InstanceMask, PluginSpec, SegmenterCaptioner, hookimpl
from omnimap_plugins.onnx_models import load_session

SAM_SIZE = 1024
PIXEL_MEAN = np.array([123.675, 116.28, 103.53], np.float32)  # SAM's defaults, 0-255 RGB
PIXEL_STD = np.array([58.395, 57.12, 57.375], np.float32)


@dataclass
class SamConfig:
    encoder_path: str = MISSING
    decoder_path: str = MISSING
    #: mask logits above this are foreground (SAM's mask_threshold)
    mask_threshold: float = 0.0
    #: masks whose predicted IoU is lower are dropped
    min_predicted_iou: float = 0.5
    providers: List[str] = field(default_factory=lambda: ["CPUExecutionProvider"])


def resize_longest_side(rgb: np.ndarray, size: int = SAM_SIZE) -> tuple[np.ndarray, float]:
    h, w = rgb.shape[:2]
    scale = size / max(h, w)
    return cv2.resize(rgb, (int(round(w * scale)), int(round(h * scale))), interpolation=cv2.INTER_LINEAR), scale


def to_frame_masks(logits: np.ndarray, resized_hw: tuple[int, int], frame_hw: tuple[int, int]) -> np.ndarray:
    """[K, h, w] mask logits -> [K, H, W] logits at the frame's resolution (SAM's postprocess_masks)."""
    if logits.shape[-2:] == frame_hw:
        return logits
    out = []
    for m in logits:
        m = cv2.resize(m, (SAM_SIZE, SAM_SIZE), interpolation=cv2.INTER_LINEAR)[: resized_hw[0], : resized_hw[1]]
        out.append(cv2.resize(m, (frame_hw[1], frame_hw[0]), interpolation=cv2.INTER_LINEAR))
    return np.stack(out)


class SamONNX(SegmenterCaptioner):
    needs_detections = True

    def __init__(self, config: SamConfig):
        self.config = config
        self.encoder, enc_in, _ = load_session(config.encoder_path, config.providers, "segmenter 'sam_onnx' encoder")
        self.decoder, dec_in, dec_out = load_session(config.decoder_path, config.providers, "segmenter 'sam_onnx' decoder")
        self.encoder_input = enc_in[0].name
        needed = {"image_embeddings", "point_coords", "point_labels", "mask_input", "has_mask_input", "orig_im_size"}
        missing = needed - {i.name for i in dec_in}
        if missing:
            raise PluginError(f"segmenter 'sam_onnx': decoder {config.decoder_path} lacks inputs {sorted(missing)}")
        self.decoder_outputs = [o.name for o in dec_out]
        if "iou_predictions" not in self.decoder_outputs:
            raise PluginError(f"segmenter 'sam_onnx': decoder {config.decoder_path} has no 'iou_predictions' output")

    def segment(self, frame: Frame, detections: list[Detection]) -> list[InstanceMask]:
        if not detections:
            return []
        resized, scale = resize_longest_side((frame.rgb * 255).astype(np.float32))
        padded = np.zeros((SAM_SIZE, SAM_SIZE, 3), np.float32)
        padded[: resized.shape[0], : resized.shape[1]] = (resized - PIXEL_MEAN) / PIXEL_STD
        embeddings = self.encoder.run(None, {self.encoder_input: padded.transpose(2, 0, 1)[None]})[0]
        masks = []
        for detection in detections:
            x0, y0, x1, y1 = detection.box_xyxy.astype(np.float64)
            # pixel-centre convention: the box's continuous extent is [x0, x1]; SAM coordinates are
            # continuous positions in the resized image ((x + 0.5) * scale)
            points = np.array([[[(x0 + 0.5) * scale, (y0 + 0.5) * scale], [(x1 + 0.5) * scale, (y1 + 0.5) * scale]]], np.float32)
            outputs = dict(zip(self.decoder_outputs, self.decoder.run(None, {
                "image_embeddings": embeddings,
                "point_coords": points,
                "point_labels": np.array([[2, 3]], np.float32),
                "mask_input": np.zeros((1, 1, 256, 256), np.float32),
                "has_mask_input": np.zeros(1, np.float32),
                "orig_im_size": np.array([frame.height, frame.width], np.float32),
            })))
            iou = outputs["iou_predictions"][0]
            logits = outputs.get("masks", outputs.get("low_res_masks"))
            if logits is None:
                logits = next(v for k, v in outputs.items() if k != "iou_predictions")
            best = int(np.argmax(iou))
            if iou[best] < self.config.min_predicted_iou:
                continue
            full = to_frame_masks(logits[0, best:best + 1], resized.shape[:2], (frame.height, frame.width))[0]
            masks.append(InstanceMask(full > self.config.mask_threshold, detection.class_name, float(iou[best] * detection.score)))
        return masks


@hookimpl
def omnimap_segmenters():
    return [PluginSpec("sam_onnx", SamONNX, SamConfig, "Segment-Anything / MobileSAM ONNX pair, box prompts")]
