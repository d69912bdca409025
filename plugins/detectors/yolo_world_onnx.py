"""``yolo_world_onnx``: YOLO-World exported to ONNX the way Ultralytics exports it.

Model contract: input ``images`` float32 [1, 3, S, S], RGB in [0, 1], letterboxed (aspect kept,
padded with grey 114/255, centred); output float32 [1, 4 + C, A]: per anchor cx, cy, w, h in
letterboxed pixels followed by C class scores. YOLO-World's vocabulary is fixed at export, so the
config lists it in the order the model was exported with. Post-processing: best class per anchor,
score threshold, class-aware NMS (OpenCV), boxes mapped back to the frame's pixel coordinates
(pixel centres at integers, as everywhere in omnimap) and clipped to the image.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional

import cv2
import numpy as np
from omegaconf import MISSING

from omnimap_core.interfaces.errors import PluginError
from omnimap_core.interfaces import Detection, Detector, Frame, PluginSpec, hookimpl
from omnimap_plugins.onnx_models import load_session

LETTERBOX_FILL = 114 / 255.0


@dataclass
class YoloWorldConfig:
    #: path to the exported .onnx file (required)
    model_path: str = MISSING
    #: the vocabulary the model was exported with, in order
    classes: List[str] = field(default_factory=list)
    #: input size S; null = read from the model
    input_size: Optional[int] = None
    score_threshold: float = 0.25
    nms_iou: float = 0.5
    max_detections: int = 100
    #: onnxruntime execution providers, in order of preference
    providers: List[str] = field(default_factory=lambda: ["CPUExecutionProvider"])


def letterbox(rgb: np.ndarray, size: int) -> tuple[np.ndarray, float, float, float]:
    """Resize keeping the aspect ratio, pad to size x size; returns (image, scale, pad_x, pad_y).

    A frame pixel coordinate x maps to x_lb = (x + 0.5) * scale - 0.5 + pad_x.
    """
    h, w = rgb.shape[:2]
    scale = min(size / h, size / w)
    new_w, new_h = int(round(w * scale)), int(round(h * scale))
    resized = cv2.resize(rgb, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
    pad_x, pad_y = (size - new_w) // 2, (size - new_h) // 2
    out = np.full((size, size, 3), LETTERBOX_FILL, np.float32)
    out[pad_y:pad_y + new_h, pad_x:pad_x + new_w] = resized
    return out, new_w / w, pad_x, pad_y


class YoloWorldONNX(Detector):
    def __init__(self, config: YoloWorldConfig):
        if not config.classes:
            raise PluginError("detector 'yolo_world_onnx': set detector.classes to the vocabulary the model was exported with")
        self.config = config
        self.session, inputs, outputs = load_session(config.model_path, config.providers, "detector 'yolo_world_onnx'")
        if inputs[0].name != "images" or len(inputs[0].shape) != 4:
            raise PluginError(f"detector 'yolo_world_onnx': {config.model_path}: expected input 'images' [1, 3, S, S], "
                              f"got '{inputs[0].name}' {inputs[0].shape}")
        size = inputs[0].shape[2]
        self.size = int(config.input_size or (size if isinstance(size, int) else 640))
        channels = outputs[0].shape[1] if len(outputs[0].shape) == 3 else None
        if isinstance(channels, int) and channels != 4 + len(config.classes):
            raise PluginError(f"detector 'yolo_world_onnx': {config.model_path} outputs {channels - 4} classes "
                              f"but detector.classes lists {len(config.classes)}")

    def detect(self, frame: Frame) -> list[Detection]:
        c = self.config
        image, scale, pad_x, pad_y = letterbox(frame.rgb, self.size)
        (output,) = self.session.run(None, {"images": image.transpose(2, 0, 1)[None].astype(np.float32)})[:1]
        if output.ndim != 3 or output.shape[1] != 4 + len(c.classes):
            raise PluginError(f"detector 'yolo_world_onnx': output shape {output.shape}, expected [1, {4 + len(c.classes)}, A]")
        prediction = output[0].T  # [A, 4 + C]
        scores_all = prediction[:, 4:]
        class_ids = scores_all.argmax(axis=1)
        scores = scores_all[np.arange(len(prediction)), class_ids]
        keep = scores >= c.score_threshold
        if not keep.any():
            return []
        boxes_lb, scores, class_ids = prediction[keep, :4], scores[keep], class_ids[keep]
        # centre/size in letterboxed pixels -> corners in frame pixels (inverse of letterbox())
        cx = (boxes_lb[:, 0] - pad_x + 0.5) / scale - 0.5
        cy = (boxes_lb[:, 1] - pad_y + 0.5) / scale - 0.5
        half_w, half_h = boxes_lb[:, 2] / (2 * scale), boxes_lb[:, 3] / (2 * scale)
        boxes = np.stack([cx - half_w, cy - half_h, cx + half_w, cy + half_h], axis=1)
        boxes[:, [0, 2]] = boxes[:, [0, 2]].clip(-0.5, frame.width - 0.5)
        boxes[:, [1, 3]] = boxes[:, [1, 3]].clip(-0.5, frame.height - 0.5)
        xywh = np.concatenate([boxes[:, :2], boxes[:, 2:] - boxes[:, :2]], axis=1)
        chosen = cv2.dnn.NMSBoxesBatched(xywh.tolist(), scores.tolist(), class_ids.tolist(), c.score_threshold, c.nms_iou)
        chosen = np.asarray(chosen, dtype=np.int64).reshape(-1)[: c.max_detections]
        return [Detection(boxes[i].astype(np.float32), float(min(scores[i], 1.0)), c.classes[class_ids[i]]) for i in chosen]


@hookimpl
def omnimap_detectors():
    return [PluginSpec("yolo_world_onnx", YoloWorldONNX, YoloWorldConfig, "YOLO-World (Ultralytics ONNX export)")]
