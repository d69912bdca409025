"""The evaluation metrics against hand-computed values: PSNR, SSIM / depth L1 rules, mesh F-score,
the segmentation table, the instance APs and LPIPS (from a tiny weights file the test writes)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

from omnimap_core.interfaces.errors import ConfigError
from omnimap_core.gaussians.evaluation import ReferenceView, psnr, render_quality
from omnimap_core.gaussians.lpips import AlexLPIPS
from omnimap_core.interfaces import Rasterizer, RenderOutput
from omnimap_core.metrics import distances_to_points, mesh_metrics
from omnimap_core.semantics.evaluation import (average_precision, confusion_matrix, instance_metrics, segmentation_metrics,
                                               semantic_metrics)


# --- rendering -------------------------------------------------------------------------------
def test_psnr_of_a_known_mse_on_valid_pixels_only():
    target = torch.full((4, 5, 3), 0.5)
    valid = torch.ones(4, 5, dtype=torch.bool)
    valid[0] = False
    prediction = target + 0.1  # MSE 0.01 on the valid pixels -> 20 dB
    prediction[0] = 1.0  # large errors where the reference depth is invalid do not count
    assert psnr(prediction, target, valid) == pytest.approx(20.0, abs=1e-5)
    assert psnr(target + 0.01, target, valid) == pytest.approx(40.0, abs=1e-4)
    assert psnr(target, target, valid) == math.inf


class FixedRender(Rasterizer):
    """Returns the same image, depth and alpha whatever it is asked to render."""

    def __init__(self, rgb, depth, alpha):
        self.output = RenderOutput(rgb=rgb, depth=depth, alpha=alpha, instance=torch.zeros(depth.shape, dtype=torch.int64),
                                   radii=torch.zeros(0, dtype=torch.int32), intrinsics=torch.eye(3))

    def render(self, gaussians, camera, background):
        return self.output


def test_render_quality_applies_the_valid_pixel_and_alpha_rules():
    h, w = 16, 16
    K = np.array([[20.0, 0, 7.5], [0, 20.0, 7.5], [0, 0, 1]])
    target_rgb = np.full((h, w, 3), 0.5, np.float32)
    target_depth = np.full((h, w), 2.0, np.float32)
    target_depth[:4] = 0.0  # invalid reference depth: in PSNR (all pixels), not in psnr_valid_depth or depth L1
    rgb = torch.full((h, w, 3), 0.6)
    rgb[:4] = 0.0
    alpha = torch.full((h, w), 0.8)
    alpha[12:] = 0.4  # below 0.5: excluded from depth L1 (but not from PSNR)
    depth = alpha * 2.1  # expected depth sum(w z); divided by alpha -> 2.1 m, 10 cm off
    depth[12:] = 0.4 * 5.0
    view = ReferenceView("v", K, np.eye(4), target_rgb, target_depth)
    result = render_quality(FixedRender(rgb, depth, alpha), None, [view], torch.zeros(3))
    assert result["views"] == 1
    # all pixels: 12 rows off by 0.1, 4 rows (black) off by 0.5 -> MSE (12 * 0.01 + 4 * 0.25) / 16
    assert result["psnr"] == pytest.approx(-10 * math.log10((12 * 0.01 + 4 * 0.25) / 16), abs=1e-4)
    assert result["psnr_valid_depth"] == pytest.approx(20.0, abs=1e-4)
    assert result["depth_l1_cm"] == pytest.approx(10.0, abs=1e-4)
    same = render_quality(FixedRender(torch.from_numpy(target_rgb), depth, alpha), None, [view], torch.zeros(3))
    assert same["ssim"] == pytest.approx(1.0, abs=1e-6) and same["psnr"] == math.inf
    assert render_quality(FixedRender(rgb, depth, alpha), None, [], torch.zeros(3)) is None
    only_valid = ReferenceView("v", K, np.eye(4), target_rgb, target_depth, valid=target_depth > 0)
    assert render_quality(FixedRender(rgb, depth, alpha), None, [only_valid], torch.zeros(3))["psnr"] == pytest.approx(20.0, abs=1e-4)


def test_render_quality_scores_input_frames_through_their_fitted_camera_model():
    """A training view of a frame the camera model was applied to is scored through it (the
    paper's Ĉ, its blur included); a view of an input frame the model never trained (a held-out
    frame) through the exposure it predicts from the trained frames before and after it (frames
    2 and 6 with gains 1 and 2: frame 4 gets √2, frame 5 2^(3/4); no blur); a view without a
    frame index (a novel view) raw. The bugs it catches: held-out frames scored raw or at a
    neighbour's gain, the interpolation weights swapped (frame 5 would get 2^(1/4)), fitted
    frames scored by the prediction (their blur lost)."""
    from omnimap_plugins.cameras.blur_exposure import BlurExposureCamera, BlurExposureCameraConfig

    h, w = 8, 8
    K = np.array([[10.0, 0, 3.5], [0, 10.0, 3.5], [0, 0, 1]])
    rgb = 0.1 + 0.35 * torch.rand((h, w, 3), generator=torch.Generator().manual_seed(0))  # under 1 at gain 2: no clipping
    camera = BlurExposureCamera(BlurExposureCameraConfig())
    for frame, gain, shift in ((2, 1.0, 0.0), (6, 2.0, 0.5)):  # frame 6: a 2 px shift (half-image units)
        weights, offset = (group["params"][0] for group in camera.param_groups(frame))
        with torch.no_grad():
            weights.copy_(torch.tensor([gain / 2, gain / 2]))
            offset.copy_(torch.tensor([shift, 0.0]))
        camera.apply(rgb, frame)
    fitted = camera.apply(rgb, 6).detach().numpy()
    depth = np.ones((h, w), np.float32)
    view = lambda name, image, index=None: ReferenceView(name, K, np.eye(4), np.asarray(image, np.float32), depth,
                                                         frame_index=index)
    views = [view("fitted", fitted, 6), view("between", rgb * 2 ** 0.5, 4), view("three_quarters", rgb * 2 ** 0.75, 5),
             view("beyond", rgb * 2.0, 9), view("novel", rgb)]
    result = render_quality(FixedRender(rgb, torch.ones(h, w), torch.ones(h, w)), None, views, torch.zeros(3), sensor=camera)
    for name in ("fitted", "between", "three_quarters", "beyond", "novel"):
        assert result["per_view"][name]["psnr"] > 100, name  # float32 rounding only
    assert float(np.abs(fitted - 2.0 * rgb.numpy()).max()) > 0.05  # the blur is visible in the fitted view


def test_mesh_renderer_interpolates_vertex_colours_and_gives_depth():
    """A plane at z = 2 facing the camera, red at x = -1 and green at x = +1: each pixel's colour
    is the linear blend at the ray's hit point, depth 2 everywhere it hits, nothing outside."""
    from omnimap_core.mesh_render import MeshRenderer

    vertices = np.array([[-1, -1, 2], [1, -1, 2], [1, 1, 2], [-1, 1, 2]], np.float64)
    colors = np.array([[255, 0, 0, 255], [0, 255, 0, 255], [0, 255, 0, 255], [255, 0, 0, 255]], np.uint8)
    mesh = trimesh.Trimesh(vertices, np.array([[0, 1, 2], [0, 2, 3]]), vertex_colors=colors, process=False)
    K = np.array([[4.0, 0, 4.0], [0, 4.0, 4.0], [0, 0, 1]])  # 9x9 image; x = (u - 4) / 4 * 2 m on the plane
    rgb, depth, alpha = MeshRenderer(mesh).render(K, np.eye(4), 9, 9)
    x = (np.arange(9) - 4) / 4 * 2  # world x (and y) of each column's (row's) hit
    inside, outside = np.abs(x) < 1, np.abs(x) > 1  # rays exactly through the edge are left out
    green = (x[inside] + 1) / 2
    block = np.ix_(inside, inside)
    assert torch.all(alpha[block] == 1) and torch.all(alpha[:, outside] == 0) and torch.all(alpha[outside] == 0)
    np.testing.assert_allclose(depth[block].numpy(), 2.0, atol=1e-5)
    np.testing.assert_allclose(rgb[block][..., 1].numpy(), np.broadcast_to(green, (3, 3)), atol=1e-5)
    np.testing.assert_allclose(rgb[block][..., 0].numpy(), np.broadcast_to(1 - green, (3, 3)), atol=1e-5)
    assert torch.all(depth[:, outside] == 0)
    assert float(rgb[:, outside].abs().max()) == 0.0


# --- mesh ------------------------------------------------------------------------------------
def square(z: float) -> trimesh.Trimesh:
    vertices = np.array([[0, 0, z], [1, 0, z], [1, 1, z], [0, 1, z]], np.float64)
    return trimesh.Trimesh(vertices, np.array([[0, 1, 2], [0, 2, 3]]), process=False)


def test_mesh_f_score_of_known_distances():
    """Predicted surface z = 0; GT surface z = 0.02 (every predicted point is 2 cm from it); GT
    points: three on the GT surface (2 cm from the prediction) and one 20 cm above it."""
    gt_surface = square(0.02)
    gt_points = np.array([[0.2, 0.3, 0.02], [0.5, 0.5, 0.02], [0.8, 0.6, 0.02], [0.5, 0.5, 0.2]])

    def at(threshold):
        return mesh_metrics(square(0.0), gt_points, threshold=threshold, gt_vertices=gt_surface.vertices,
                            gt_faces=gt_surface.faces, samples=2000, seed=0)

    result = at(0.05)
    assert result["accuracy_cm"] == pytest.approx(2.0, rel=1e-5)
    assert result["completion_cm"] == pytest.approx((3 * 2.0 + 20.0) / 4, rel=1e-5)
    assert result["precision"] == 1.0 and result["completion_ratio"] == 0.75
    assert result["f_score"] == pytest.approx(2 * 1.0 * 0.75 / 1.75)
    assert result["threshold_cm"] == 5.0 and result["gt_points"] == 4
    strict = at(0.01)  # nothing within 1 cm either way
    assert strict["precision"] == 0.0 and strict["completion_ratio"] == 0.0 and strict["f_score"] == 0.0
    assert at(0.25)["f_score"] == 1.0
    empty = mesh_metrics(trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64)), gt_points)
    assert empty["f_score"] == 0.0 and empty["accuracy_cm"] == math.inf


def test_point_to_point_distances():
    targets = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    points = np.array([[0.0, 0.3, 0.0], [1.0, 0.0, 0.4], [0.5, 0.0, 0.0]])
    assert distances_to_points(points, targets) == pytest.approx([0.3, 0.4, 0.5])


# --- semantics -------------------------------------------------------------------------------
def test_segmentation_table_of_a_known_confusion_matrix():
    confusion = np.array([[5, 1, 0],   # rows: GT class, columns: predicted class
                          [2, 3, 1],
                          [0, 0, 4]])
    # per class: TP 5, 3, 4; GT support 6, 6, 4; predicted 7, 4, 5
    iou = [5 / (6 + 7 - 5), 3 / (6 + 4 - 3), 4 / (4 + 5 - 4)]
    acc = [5 / 6, 3 / 6, 4 / 4]
    freq = [6 / 16, 6 / 16, 4 / 16]
    result = segmentation_metrics(confusion)
    assert result["mIoU"] == pytest.approx(np.mean(iou))
    assert result["fIoU"] == pytest.approx(np.dot(freq, iou))
    assert result["mAcc"] == pytest.approx(np.mean(acc))
    assert result["fAcc"] == pytest.approx(12 / 16)
    assert result["classes"] == 3
    # two more class-0 GT points got no prediction at all: false negatives of class 0
    missed = segmentation_metrics(confusion, gt_counts=np.array([8, 6, 4]))
    assert missed["mIoU"] == pytest.approx(np.mean([5 / (8 + 7 - 5), iou[1], iou[2]]))
    assert missed["mAcc"] == pytest.approx(np.mean([5 / 8, acc[1], acc[2]]))
    assert missed["fAcc"] == pytest.approx(12 / 18)


def test_classes_absent_from_the_gt_are_not_averaged():
    result = segmentation_metrics(np.array([[2, 1], [0, 0]]))  # class 1 only ever predicted
    assert result["classes"] == 1
    assert result["mIoU"] == pytest.approx(2 / 3) and result["mAcc"] == pytest.approx(2 / 3)


def test_confusion_matrix_counts_and_ignores_missing_predictions():
    matrix = confusion_matrix(np.array([0, 0, 1, 2, 2]), np.array([0, 1, 1, -1, 2]), 3)
    assert matrix.tolist() == [[1, 1, 0], [0, 1, 0], [0, 0, 1]]


# --- instance level ----------------------------------------------------------------------------
def test_average_precision_of_known_rankings():
    """Hits T, F, T against 3 GT: precision 1, 1/2, 2/3 at recall 1/3, 1/3, 2/3; the envelope makes
    the second 2/3, so AP = 1/3 * 1 + 1/3 * 2/3 = 5/9."""
    assert average_precision(np.array([True, False, True]), 3) == pytest.approx(5 / 9)
    assert average_precision(np.array([True, True]), 2) == pytest.approx(1.0)
    assert average_precision(np.array([False, True]), 1) == pytest.approx(0.5)
    assert average_precision(np.array([], bool), 2) == 0.0


CHAIR, TABLE, WALL = 5, 4, 1
NAMES = {CHAIR: "chair", TABLE: "table", WALL: "wall"}


def scene_points():
    """GT: chair 1 (12 points), chair 2 (8), chair 3 (10), table 4 (10), wall 5 (20, not evaluated).
    Predictions: 10 = chairs 1 + 2 (merged), 11 = chair 3, 12 / 13 = 6 / 4 of the table's points
    (split), the wall's points unlabelled."""
    gt = np.repeat([1, 2, 3, 4, 5], [12, 8, 10, 10, 20])
    predicted = np.repeat([10, 10, 11, 12, 13, -1], [12, 8, 10, 6, 4, 20])
    return predicted, gt, {1: CHAIR, 2: CHAIR, 3: CHAIR, 4: TABLE, 5: WALL}


def test_instance_metrics_of_a_hand_built_scene():
    """Chairs: 10 matches chair 1 (IoU 12/20 = 0.6), 11 chair 3 (IoU 1); chair 2 is missed: AP 2/3 at
    both thresholds. Table: 12 matches (IoU 0.6), 13 (IoU 0.4) is a false positive ranked after it:
    AP 1. Bug caught: merges rewarded (a merged prediction matched to both chairs), the class of a
    prediction ignored, a GT instance matched twice, the wall's points counted as a GT instance."""
    predicted, gt, classes = scene_points()
    result = instance_metrics(predicted, gt, classes, {10: CHAIR, 11: CHAIR, 12: TABLE, 13: TABLE},
                              {10: 0.9, 11: 0.5, 12: 0.8, 13: 0.7}, [CHAIR, TABLE], NAMES)
    assert result["per_class_AP50"] == pytest.approx({"chair": 2 / 3, "table": 1.0})
    assert result["per_class_AP25"] == pytest.approx({"chair": 2 / 3, "table": 1.0})
    assert result["AP50"] == pytest.approx((2 / 3 + 1.0) / 2)
    assert result["gt_instances"] == 4 and result["predicted_instances"] == 4
    assert result["merged_gt_instances"] == 2 and result["merging_predictions"] == 1
    assert result["split_gt_instances"] == 1
    assert result["unmatched_gt_at_25"] == []  # chair 2 overlaps prediction 10 at IoU 8/20 = 0.4


def test_instance_ap_ranks_predictions_by_confidence_and_class():
    """The table's false positive ranked first halves its AP (precision 0 then 1/2: AP 1/2), the hit
    ranked first gives AP 1; a prediction classified as a table over a chair matches no chair. Bug
    caught (checked): confidences ignored (predictions in id order), matching across classes."""
    predicted, gt, classes = scene_points()
    result = instance_metrics(predicted, gt, classes, {10: CHAIR, 11: TABLE, 12: TABLE, 13: TABLE},
                              {10: 0.9, 11: 0.5, 12: 0.8, 13: 0.95}, [CHAIR, TABLE], NAMES)
    assert result["per_class_AP50"]["table"] == pytest.approx(0.5)  # 13 (miss), 12 (hit), 11 (miss, a chair)
    assert result["per_class_AP50"]["chair"] == pytest.approx(1 / 3)
    hit_first = instance_metrics(predicted, gt, classes, {10: CHAIR, 11: TABLE, 12: TABLE, 13: TABLE},
                                 {10: 0.9, 11: 0.5, 12: 0.95, 13: 0.8}, [CHAIR, TABLE], NAMES)
    assert hit_first["per_class_AP50"]["table"] == pytest.approx(1.0)  # 12 (hit), then the misses


def test_semantic_metrics_scores_instances_on_the_gt_points():
    """Through ``semantic_metrics`` on a scene of GT points: a map that holds each GT instance scores
    AP 1; the same map with chairs 1 and 2 fused into one instance (it matches chair 1 at IoU
    12/20, chair 2 is missed) scores chair AP 2/3 and two merged GT instances, while the
    class-level mIoU stays 1. Bug caught: the instance score computed from class labels, GT points
    given the class instead of the instance of their nearest map point."""
    from omnimap_core.interfaces import SceneGroundTruth

    _, gt_ids, classes = scene_points()
    rng = np.random.default_rng(0)
    points = rng.uniform(0, 1, (len(gt_ids), 3)) + gt_ids[:, None] * 10.0  # instances far apart
    truth = SceneGroundTruth(surface_points=points, visible=np.ones(len(points), bool),
                             point_class_ids=np.array([classes[g] for g in gt_ids], np.int32),
                             point_instance_ids=gt_ids.astype(np.int32), class_names=NAMES)
    names = list(NAMES.values())
    encode = lambda texts: np.eye(len(names))[[names.index(t) for t in texts]]
    embeddings = encode(["chair", "chair", "chair", "table", "wall"])
    exact = semantic_metrics(points, gt_ids, np.arange(1, 6), embeddings, truth, encode, exclude=["wall"])
    assert exact["mIoU"] == pytest.approx(1.0) and exact["instances"]["AP50"] == pytest.approx(1.0)
    fused = np.where(gt_ids == 2, 1, gt_ids)
    merged = semantic_metrics(points, fused, np.array([1, 3, 4, 5]), embeddings[[0, 2, 3, 4]], truth, encode, exclude=["wall"],
                              credibility=np.array([2.0, 1.0, 1.0, 1.0]))
    assert merged["mIoU"] == pytest.approx(1.0)
    assert merged["instances"]["per_class_AP50"]["chair"] == pytest.approx(2 / 3)
    assert merged["instances"]["merged_gt_instances"] == 2


# --- LPIPS -----------------------------------------------------------------------------------
TINY_CHANNELS = (4, 6, 8, 5, 5)
KERNELS = (11, 5, 3, 3, 3)


def tiny_lpips_state(backbone_names: str = "torchvision", seed: int = 0) -> dict[str, torch.Tensor]:
    """AlexNet-shaped weights with few channels, plus positive lin0..lin4 (LPIPS's are >= 0)."""
    prefixes = {"torchvision": [f"features.{i}" for i in (0, 3, 6, 8, 10)],
                "lpips": ["net.slice1.0", "net.slice2.3", "net.slice3.6", "net.slice4.8", "net.slice5.10"]}[backbone_names]
    generator = torch.Generator().manual_seed(seed)
    state, in_channels = {}, 3
    for i, (prefix, channels, kernel) in enumerate(zip(prefixes, TINY_CHANNELS, KERNELS)):
        state[f"{prefix}.weight"] = 0.1 * torch.randn(channels, in_channels, kernel, kernel, generator=generator)
        state[f"{prefix}.bias"] = 0.01 * torch.randn(channels, generator=generator)
        state[f"lin{i}.model.1.weight"] = torch.rand(1, channels, 1, 1, generator=generator)
        in_channels = channels
    return state


def test_lpips_is_zero_for_identical_images_and_grows_with_noise(tmp_path):
    path = tmp_path / "tiny_lpips.pth"
    torch.save(tiny_lpips_state(), path)
    lpips = AlexLPIPS.from_files(path)
    generator = torch.Generator().manual_seed(1)
    image = torch.rand(60, 80, 3, generator=generator)
    noise = torch.randn(60, 80, 3, generator=generator)
    assert lpips(image, image) == 0.0
    scores = [lpips((image + sigma * noise).clamp(0, 1), image) for sigma in (0.02, 0.1, 0.3)]
    assert 0 < scores[0] < scores[1] < scores[2]


def test_lpips_reads_both_backbone_namings_and_merges_files(tmp_path):
    torchvision_state, lpips_state = tiny_lpips_state("torchvision"), tiny_lpips_state("lpips")
    backbone = {k: v for k, v in torchvision_state.items() if k.startswith("features.")}
    linear = {k: v for k, v in torchvision_state.items() if k.startswith("lin")}
    torch.save(backbone, tmp_path / "alexnet.pth")
    torch.save(linear, tmp_path / "alex.pth")
    torch.save(lpips_state, tmp_path / "lpips_full.pth")
    a, b = torch.rand(64, 64, 3), torch.rand(64, 64, 3)
    merged = AlexLPIPS.from_files([tmp_path / "alexnet.pth", tmp_path / "alex.pth"])(a, b)
    assert merged == pytest.approx(AlexLPIPS(torchvision_state)(a, b))
    assert AlexLPIPS.from_files(tmp_path / "lpips_full.pth")(a, b) == pytest.approx(merged)  # same seed, same weights


def test_lpips_weights_errors_name_the_missing_parts(tmp_path):
    with pytest.raises(ConfigError, match="does not exist.*nothing is downloaded"):
        AlexLPIPS.from_files(tmp_path / "absent.pth")
    state = tiny_lpips_state()
    without_lin = {k: v for k, v in state.items() if not k.startswith("lin3")}
    with pytest.raises(ConfigError, match=r"linear layers are missing: lin3\.model\.1\.weight"):
        AlexLPIPS(without_lin)
    without_conv5 = {k: v for k, v in state.items() if not k.startswith("features.10")}
    with pytest.raises(ConfigError, match=r"backbone.*missing.*features\.10\.weight, features\.10\.bias"):
        AlexLPIPS(without_conv5)
    (tmp_path / "junk.pth").write_text("not a state dict")
    with pytest.raises(ConfigError, match="cannot read"):
        AlexLPIPS.from_files(tmp_path / "junk.pth")
