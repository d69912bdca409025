"""The ONNX front-end plugins, with tiny ONNX models the tests export (same signatures as the real ones).

The models compute their answer from the input, so the tests check the whole pre- and
post-processing chain: a bright square drawn at a known place in the frame must come back as a
box at that place (letterbox and its inverse), and a box prompt must come back as a mask at that
place (SAM's coordinate transform and low-resolution mask upsampling).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from omnimap_core.interfaces.errors import PluginError
from omnimap_core.interfaces import Detection, Frame

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")  # torch's legacy ONNX exporter

onnx = pytest.importorskip("onnx", reason="the onnx package (test extra) exports the tiny models")

from omnimap_plugins.detectors.yolo_world_onnx import YoloWorldConfig, YoloWorldONNX, letterbox  # noqa: E402
from omnimap_plugins.segmenters.sam_onnx import SamConfig, SamONNX  # noqa: E402


class BrightSquareDetector(torch.nn.Module):
    """Ultralytics-style output [1, 4 + 2, 3] for the bright (> 0.95) square in a letterboxed image."""

    def forward(self, images):
        bright = (images.mean(dim=1)[0] > 0.95).float()  # [S, S]
        area = bright.sum().clamp(min=1)
        ys = torch.arange(bright.shape[0], dtype=torch.float32)[:, None]
        xs = torch.arange(bright.shape[1], dtype=torch.float32)[None, :]
        cx, cy = (bright * xs).sum() / area, (bright * ys).sum() / area
        side = area.sqrt()
        one = torch.ones(())
        anchor0 = torch.stack([cx, cy, side, side, 0.9 * one, 0.05 * one])  # the square, class 0
        anchor1 = torch.stack([cx + 1, cy, side, side, 0.8 * one, 0.05 * one])  # a duplicate NMS removes
        anchor2 = torch.stack([cx, cy, side, side, 0.05 * one, 0.1 * one])  # below the score threshold
        return torch.stack([anchor0, anchor1, anchor2], dim=1)[None]


def export(module, args, path, input_names, output_names):
    torch.onnx.export(module, args, str(path), input_names=input_names, output_names=output_names, dynamo=False)
    return path


@pytest.fixture(scope="module")
def detector_model(tmp_path_factory):
    path = tmp_path_factory.mktemp("onnx") / "yolo_world.onnx"
    return export(BrightSquareDetector(), (torch.zeros(1, 3, 320, 320),), path, ["images"], ["output0"])


def frame_with_square(x0, y0, side, h=120, w=200):
    rgb = np.full((h, w, 3), 0.1, np.float32)
    rgb[y0:y0 + side, x0:x0 + side] = 1.0
    return Frame(0, 0.0, rgb, np.ones((h, w), np.float32), np.array([[100.0, 0, (w - 1) / 2], [0, 100.0, (h - 1) / 2], [0, 0, 1]]), np.eye(4))


def test_letterbox_maps_pixel_centres():
    image, scale, pad_x, pad_y = letterbox(np.zeros((120, 200, 3), np.float32), 320)
    assert image.shape == (320, 320, 3) and scale == 1.6 and pad_x == 0 and pad_y == 64


@pytest.mark.parametrize("x0, y0, side", [(30, 20, 24), (150, 70, 40)])
def test_detector_returns_the_box_in_frame_coordinates(detector_model, x0, y0, side):
    detector = YoloWorldONNX(YoloWorldConfig(model_path=str(detector_model), classes=["cube", "ball"]))
    detections = detector.detect(frame_with_square(x0, y0, side))
    assert len(detections) == 1  # NMS removed the duplicate, the threshold the low-score anchor
    d = detections[0].validate("test")
    assert d.class_name == "cube" and d.score == pytest.approx(0.9)
    # the square covers pixels x0 .. x0+side-1: its continuous extent is [x0 - 0.5, x0 + side - 0.5]
    np.testing.assert_allclose(d.box_xyxy, [x0 - 0.5, y0 - 0.5, x0 + side - 0.5, y0 + side - 0.5], atol=1.0)


def test_detector_errors(detector_model, tmp_path):
    with pytest.raises(PluginError, match="model file .*missing.onnx' does not exist"):
        YoloWorldONNX(YoloWorldConfig(model_path=str(tmp_path / "missing.onnx"), classes=["a"]))
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    with pytest.raises(PluginError, match="bad.onnx is not a loadable ONNX model"):
        YoloWorldONNX(YoloWorldConfig(model_path=str(bad), classes=["a"]))
    with pytest.raises(PluginError, match="outputs 2 classes but detector.classes lists 3"):
        YoloWorldONNX(YoloWorldConfig(model_path=str(detector_model), classes=["a", "b", "c"]))
    with pytest.raises(PluginError, match="set detector.classes"):
        YoloWorldONNX(YoloWorldConfig(model_path=str(detector_model)))


class TinyEncoder(torch.nn.Module):
    def forward(self, x):  # [1, 3, 1024, 1024] -> [1, 256, 64, 64]
        return x[:, :1, ::16, ::16].repeat(1, 256, 1, 1)


class BoxMaskDecoder(torch.nn.Module):
    """Low-resolution mask logits [1, 1, 256, 256] filling the prompted box (1024-frame coordinates)."""

    def forward(self, image_embeddings, point_coords, point_labels, mask_input, has_mask_input, orig_im_size):
        x0, y0 = point_coords[0, 0, 0], point_coords[0, 0, 1]
        x1, y1 = point_coords[0, 1, 0], point_coords[0, 1, 1]
        centres = (torch.arange(256, dtype=torch.float32) + 0.5) * 4  # low-res cell centres, 1024 frame
        inside = ((centres[None, :] >= x0) & (centres[None, :] <= x1) & (centres[:, None] >= y0) & (centres[:, None] <= y1)).float()
        unused = 0 * (image_embeddings.mean() + point_labels.sum() + mask_input.sum() + has_mask_input.sum() + orig_im_size.sum())
        logits = (inside * 20 - 10 + unused)[None, None]
        return logits, torch.full((1, 1), 0.9) + unused


@pytest.fixture(scope="module")
def sam_models(tmp_path_factory):
    folder = tmp_path_factory.mktemp("sam")
    encoder = export(TinyEncoder(), (torch.zeros(1, 3, 1024, 1024),), folder / "encoder.onnx", ["images"], ["image_embeddings"])
    decoder = export(
        BoxMaskDecoder(),
        (torch.zeros(1, 256, 64, 64), torch.zeros(1, 2, 2), torch.zeros(1, 2), torch.zeros(1, 1, 256, 256), torch.zeros(1), torch.zeros(2)),
        folder / "decoder.onnx",
        ["image_embeddings", "point_coords", "point_labels", "mask_input", "has_mask_input", "orig_im_size"],
        ["low_res_masks", "iou_predictions"],
    )
    return encoder, decoder


def test_sam_upsamples_the_mask_into_the_prompted_box(sam_models):
    encoder, decoder = sam_models
    segmenter = SamONNX(SamConfig(encoder_path=str(encoder), decoder_path=str(decoder)))
    frame = frame_with_square(40, 30, 10, h=240, w=320)
    box = Detection(np.array([59.5, 39.5, 159.5, 119.5], np.float32), 0.8, "table")  # pixels 60..159 x 40..119
    (mask,) = segmenter.segment(frame, [box])
    assert mask.caption == "table" and mask.score == pytest.approx(0.72)
    v, u = np.nonzero(mask.mask)
    assert abs(u.min() - 60) <= 2 and abs(u.max() - 159) <= 2 and abs(v.min() - 40) <= 2 and abs(v.max() - 119) <= 2
    assert mask.mask[45:115, 65:155].all() and not mask.mask[:35].any()
    assert segmenter.segment(frame, []) == []


def test_sam_rejects_a_decoder_with_the_wrong_signature(sam_models):
    encoder, _ = sam_models
    with pytest.raises(PluginError, match="decoder .* lacks inputs"):
        SamONNX(SamConfig(encoder_path=str(encoder), decoder_path=str(encoder)))
