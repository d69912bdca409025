"""The Gaussian field learns: short runs on the blurred, exposure-varying synthetic room against
the same frames' initialisation, so a dead or miswired optimiser fails (absolute PSNR floors do
not: the voxel-coloured initialisation alone renders the room at ~22 dB).

Four runs of the first 20 frames of ``experiment=sensor_effects`` at 160x120, every 5th frame
withheld: initialisation only (no iteration), the paper's per-frame schedule without the final
refinement, the same with it, and the schedule without refinement through ``motion_exposure``.
Then the depth term's forms (``gaussians.loss_depth``) on a wall of Gaussians in front of one camera.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from omnimap_apps.run import MappingPipeline
from omnimap_plugins.cameras.identity import IdentityCamera, IdentityCameraConfig
from omnimap_plugins.gaussians.incremental import SH_C0, IncrementalGaussians, IncrementalGaussiansConfig
from omnimap_plugins.rasterizers.cpu_kernel import CpuKernelRasterizer, CpuKernelRasterizerConfig

from omnimap_core.gaussians.fused_geometry import unavailable_reason as fused_geometry_unavailable
from omnimap_core.gaussians.keyframe_store import TrainingView
from omnimap_core.gaussians.normals import normals_from_depth
from omnimap_core.interfaces import RenderCamera
from omnimap_core.interfaces.errors import ConfigError

SCENE = ["experiment=sensor_effects", "dataset.width=160", "dataset.height=120", "dataset.focal=130.0",
         "dataset.num_frames=100", "dataset.max_frames=20", "dataset.novel_views=2", "mapping.holdout_every=5",
         "segmenter=none", "encoder=none", "camera=blur_exposure", "gaussians.rasterizer=cpu_kernel",
         "gaussians.warmup_iters=100", "mapping.progress_bar=false", "eval.mesh_samples=20000"]
RUNS = {
    "initialisation": ["gaussians.warmup_iters=0", "gaussians.frame_iters=0", "gaussians.post_iters=0"],
    "mapped": ["gaussians.post_iters=0"],
    "refined": ["gaussians.post_iters=200"],
    "motion_camera": ["camera=motion_exposure", "gaussians.post_iters=0"],
}


@pytest.fixture(scope="module")
def runs(registry, tmp_path_factory):
    from hydra import compose, initialize_config_module

    results = {}
    for name, overrides in RUNS.items():
        with initialize_config_module(config_module="omnimap_configs", version_base="1.3"):
            cfg = compose(config_name="config", overrides=[*SCENE, *overrides])
        out = tmp_path_factory.mktemp(name)
        results[name] = (MappingPipeline(cfg, registry).run(out), out)
    return results


def rendering(runs, name, split):
    return runs[name][0].metrics["rendering"][split]


@pytest.mark.slow
def test_the_per_frame_schedule_improves_on_the_initialisation(runs):
    """Held-out frames (never trained on) and training views (through the fitted camera model:
    the raw render shows the median frame's exposure, so its PSNR against four exposure-varying
    views depends on which four are scored) gain >= 1 dB over the initialisation. The bugs it
    catches: no optimiser step; no iterations run."""
    for split in ("heldout", "train_camera_model"):
        gain = rendering(runs, "mapped", split)["psnr"] - rendering(runs, "initialisation", split)["psnr"]
        assert gain >= 1.0, (split, gain)


@pytest.mark.slow
def test_the_final_refinement_improves_the_training_views(runs):
    """200 refinement iterations raise train PSNR (through the camera model) by >= 0.5 dB. The
    bugs it catches: the refinement skipped; no keyframes drawn for it."""
    gain = rendering(runs, "refined", "train_camera_model")["psnr"] - rendering(runs, "mapped", "train_camera_model")["psnr"]
    assert gain >= 0.5, gain


@pytest.mark.slow
def test_camera_parameters_move_on_blurred_frames(runs):
    """Blurred frames (every third) are fitted with larger shifts than sharp ones, and the
    fitted frames are exactly those the model was applied to. The bug it catches: the loss
    compares the raw render instead of the camera model's output (nothing is fitted)."""
    result, out = runs["refined"]
    frames = json.loads((out / "camera_model.json").read_text())["frames"]
    blurred = [np.hypot(*v[2:]) for k, v in frames.items() if int(k) % 3 == 0]
    sharp = [np.hypot(*v[2:]) for k, v in frames.items() if int(k) % 3 != 0]
    assert len(blurred) >= 3 and len(sharp) >= 3
    assert np.median(blurred) >= 1.0 and np.median(blurred) >= 2 * np.median(sharp), (blurred, sharp)
    withheld = {int(f.split("_")[1]) for f in result.metrics["rendering"]["heldout"]["per_view"]}
    assert withheld.isdisjoint(int(k) for k in frames)


@pytest.mark.slow
def test_every_surface_voxel_holds_a_gaussian_with_noisy_depth(runs):
    """The bug it catches: first-sight-only insertion (with this depth noise ~40 % of the
    surface voxels first appear outside the band)."""
    for name in RUNS:
        assert runs[name][0].metrics["gaussians"]["surface_coverage"] >= 0.99, name


@pytest.mark.slow
def test_withheld_frames_are_never_mapped_and_are_scored_against_the_tsdf_colours(runs):
    """Stream positions 4, 9, 14, 19 (``holdout_every=5``) are withheld: no camera, no Gaussian
    step, no TSDF integration; they are scored with the field and with the TSDF mesh's colours,
    which the field beats; ``heldout_camera_model`` scores the same frames at the exposure the
    camera model predicts (the room's exposure is drawn anew every frame, so it differs from the
    raw score). The bugs it catches: held-out frames leaking into the map; the camera model not
    passed to the held-out frames' second score."""
    result, out = runs["mapped"]
    cameras = json.loads((out / "trajectory.json").read_text())
    rendering = result.metrics["rendering"]
    assert sorted(rendering["heldout"]["per_view"]) == sorted(f"frame_{i}" for i in (4, 9, 14, 19))
    assert not {"4", "9", "14", "19"} & set(cameras["frames"]) and len(cameras["frames"]) == 16
    assert result.timings["frames"] == 16
    assert rendering["heldout_tsdf_mesh"]["views"] == 4
    assert rendering["heldout"]["psnr"] > rendering["heldout_tsdf_mesh"]["psnr"] + 1.0
    assert rendering["heldout"]["depth_l1_gt_cm"] > 0
    through = rendering["heldout_camera_model"]
    assert sorted(through["per_view"]) == sorted(rendering["heldout"]["per_view"])
    assert abs(through["psnr"] - rendering["heldout"]["psnr"]) > 0.01


@pytest.mark.slow
def test_the_motion_camera_fits_the_blurred_frames_through_the_trainer(runs):
    """``camera=motion_exposure`` (its default trajectory form) in the per-frame schedule: the
    fitted image motion (the last of each frame's parameters) on blurred frames is >= 1.5 px and
    twice that on sharp ones (2.1 and 0.5 px here; 0 with the loss on the raw render or without
    the frames' poses), and the train views scored through the model beat the raw render by 1 dB
    (3.6 here). The bugs it catches: the trainer or the evaluation calling ``apply`` (which
    raises for this model), the loss on the raw render (nothing fitted), the Mapper not passing
    the frames' poses to the model (``observe_pose``: no motion to scale)."""
    result, out = runs["motion_camera"]
    frames = json.loads((out / "camera_model.json").read_text())["frames"]
    blurred = [v[-1] for k, v in frames.items() if int(k) % 3 == 0]
    sharp = [v[-1] for k, v in frames.items() if int(k) % 3 != 0]
    assert len(blurred) >= 3 and len(sharp) >= 3
    assert np.median(blurred) >= 1.5 and np.median(blurred) >= 2 * np.median(sharp), (blurred, sharp)
    rendering = result.metrics["rendering"]
    assert rendering["train_camera_model"]["psnr"] > rendering["train"]["psnr"] + 1.0, rendering


def translucent_wall_trained(loss_depth: str, geometry_impl: str, train: str = "depths",
                             missing_opacity: float = 1.0) -> tuple[float, float]:
    """A white wall of Gaussians 5 cm behind the sensor's wall at 2 m, with an accumulated opacity
    of ~0.85, trained 300 steps; the image centre's mean (accumulated opacity α, Σwz / α) at the
    end. ``train="depths"``: only their depths, on the depth term alone. ``"opacities"``: only
    their opacities, on the depth term and, at a small weight, the colour against a grey of 0.7 on
    black (where the colour alone would settle α)."""
    width, height, wall = 48, 40, 2.0
    K = torch.tensor([[40.0, 0.0, 23.5], [0.0, 40.0, 19.5], [0.0, 0.0, 1.0]])
    camera = RenderCamera(K, torch.eye(4), width, height)
    u, v = torch.meshgrid(torch.linspace(-1.6, 1.6, 17), torch.linspace(-1.4, 1.4, 15), indexing="ij")
    means = torch.stack([u.flatten(), v.flatten(), torch.full((u.numel(),), wall + 0.05)], dim=1)
    n = len(means)
    start = {"means": means, "quats": torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(n, 1),
             "log_scales": torch.full((n, 3), math.log(0.12)), "opacity_logits": torch.full((n,), 0.5),
             "sh_dc": torch.full((n, 1, 3), 0.5 / SH_C0), "sh_rest": torch.zeros(n, 0, 3)}
    optimizer = IncrementalGaussians(IncrementalGaussiansConfig(
        loss_depth=loss_depth, loss_missing_opacity=missing_opacity, loss_geometry_impl=geometry_impl,
        loss_alpha=0.0 if train == "depths" else 0.02,
        loss_ssim=0.0, loss_normal=0.0, lr_means=2e-3 if train == "depths" else 0.0,
        lr_opacity=0.01 if train == "opacities" else 0.0, lr_colors=0.0, lr_scaling=0.0, lr_rotation=0.0,
        cull_cell_size=None))
    optimizer.bind(CpuKernelRasterizer(CpuKernelRasterizerConfig(threads=1)), IdentityCamera(IdentityCameraConfig()))
    optimizer._replace_parameters(lambda name, old, state: start[name].clone())
    depth = torch.full((height, width), wall)
    view = TrainingView(0, camera, torch.full((height, width, 3), 0.7), depth, normals_from_depth(depth, K))
    for _ in range(300):
        optimizer._iterate([view], "all")
        with torch.no_grad():  # the depths alone: sideways the Gaussians would open or close the wall's gaps
            optimizer.params["means"][:, :2] = means[:, :2]
    with torch.no_grad():
        out = optimizer.rasterizer.render(optimizer.gaussians(), camera, torch.zeros(3))
    centre = (slice(15, 25), slice(18, 30))
    return out.alpha[centre].mean().item(), out.opaque_depth()[centre].mean().item()


@pytest.mark.parametrize("geometry_impl", ["torch", "auto"])
def test_the_separated_depth_loss_puts_translucent_gaussians_on_the_surface(geometry_impl):
    """The depth term on Σwz (the paper's D̂) is met only with the Gaussians z (1 − α) / α behind
    the surface where the accumulated opacity α is short of 1; ``loss_depth=separated`` is met on
    it. Catches the option ignored (the wall then ends near 2 / α) and Σwz in place of D̄ in the
    left-over transmittance's share (Σwz (2 − α) = 2 m: the wall then ends ~5 cm behind)."""
    alpha, expected = translucent_wall_trained("expected", geometry_impl)
    assert 0.8 < alpha < 0.9  # where Σwz (2 − α) = 2 m ends > 1 cm behind: 2 / (α (2 − α)) > 2.01 below α = 0.93
    behind = 2.0 / alpha  # where Σwz = 2 m with the Gaussians at one depth
    assert expected == pytest.approx(behind, abs=0.25 * (behind - 2.0))
    assert translucent_wall_trained("separated", geometry_impl)[1] == pytest.approx(2.0, abs=0.01)


def test_the_separated_depth_loss_charges_a_missing_opacity_as_the_papers_does():
    """Gaussians that cannot move and sit 5 cm behind the surface, their opacities trained: on Σwz
    the depth term pays for more opacity (Σwz = 2.05 α falls short of 2 m below α = 0.98) and
    drives α past what the colour asks (0.7); the separated form's (1 − α) z does the same, and
    with its weight λ = 0 the colour alone settles α. Catches that part left out or its weight
    ignored (the field then turns translucent, or stays opaque at λ = 0)."""
    for loss_depth in ("expected", "separated"):
        assert translucent_wall_trained(loss_depth, "auto", train="opacities")[0] > 0.9, loss_depth
    assert translucent_wall_trained("separated", "auto", train="opacities", missing_opacity=0.0)[0] == pytest.approx(0.7, abs=0.05)


def test_a_bad_depth_term_is_refused_by_name():
    with pytest.raises(ConfigError, match="gaussians.loss_depth"):
        IncrementalGaussians(IncrementalGaussiansConfig(loss_depth="normalised"))
    with pytest.raises(ConfigError, match="gaussians.loss_missing_opacity"):
        IncrementalGaussians(IncrementalGaussiansConfig(loss_depth="separated", loss_missing_opacity=-1.0))


@pytest.mark.skipif(fused_geometry_unavailable() is not None, reason=f"fused depth / normal terms: {fused_geometry_unavailable()}")
def test_the_separated_depth_and_normal_terms_agree_between_torch_and_fused():
    """The separated term's normal term compares the normals of D̄; the torch path computes them
    from the depth it is given, the fused one derives them itself. On a wall whose opacity varies
    from Gaussian to Gaussian (so D̄ and Σwz have different normals), both give the first step's
    gradient of the means (Adam's first moment / (1 − β1)) to float32 rounding. Catches the torch
    path fed the render's own normals (those of Σwz)."""
    width, height = 48, 40
    K = torch.tensor([[40.0, 0.0, 23.5], [0.0, 40.0, 19.5], [0.0, 0.0, 1.0]])
    camera = RenderCamera(K, torch.eye(4), width, height)
    generator = torch.Generator().manual_seed(0)
    u, v = torch.meshgrid(torch.linspace(-1.6, 1.6, 17), torch.linspace(-1.4, 1.4, 15), indexing="ij")
    means = torch.stack([u.flatten(), v.flatten(), 2.0 + 0.3 * u.flatten()], dim=1)  # a wall slanted in x
    n = len(means)
    start = {"means": means, "quats": torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(n, 1),
             "log_scales": torch.full((n, 3), math.log(0.12)), "opacity_logits": 2.0 * torch.randn(n, generator=generator),
             "sh_dc": torch.zeros(n, 1, 3), "sh_rest": torch.zeros(n, 0, 3)}
    depth = 2.0 + 0.01 * torch.randn(height, width, generator=generator)
    view = TrainingView(0, camera, torch.zeros(height, width, 3), depth, normals_from_depth(depth, K))
    gradients = {}
    for impl in ("torch", "fused"):
        optimizer = IncrementalGaussians(IncrementalGaussiansConfig(
            loss_depth="separated", loss_geometry_impl=impl, loss_alpha=0.5, loss_ssim=0.0, loss_normal=1.0,
            cull_cell_size=None))
        optimizer.bind(CpuKernelRasterizer(CpuKernelRasterizerConfig(threads=1)), IdentityCamera(IdentityCameraConfig()))
        optimizer._replace_parameters(lambda name, old, state: start[name].clone())
        optimizer._iterate([view], "all")
        moment = optimizer.optimizer.state[optimizer.params["means"]]["exp_avg"]
        gradients[impl] = moment / (1.0 - optimizer.optimizer.param_groups[0]["betas"][0])
    scale = gradients["torch"].abs().max()
    assert scale > 0
    torch.testing.assert_close(gradients["fused"], gradients["torch"], rtol=0.0, atol=1e-4 * float(scale))


def flattening_gradients(weight: float, cull_cell_size: float | None, views: int) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor]]:
    """The first step's gradient of the log-scales (Adam's first moment / (1 − β1)) on a slanted
    wall of random Gaussians plus a row behind the cameras that no view shows, trained on ``views``
    views side by side (culled into cells of ``cull_cell_size`` or not); also the start's
    log-scales and which Gaussians each view shows."""
    width, height = 48, 40
    K = torch.tensor([[40.0, 0.0, 23.5], [0.0, 40.0, 19.5], [0.0, 0.0, 1.0]])
    generator = torch.Generator().manual_seed(0)
    u, v = torch.meshgrid(torch.linspace(-1.6, 1.6, 17), torch.linspace(-1.4, 1.4, 15), indexing="ij")
    wall = torch.stack([u.flatten(), v.flatten(), 2.0 + 0.3 * u.flatten()], dim=1)
    hidden = torch.stack([torch.linspace(-1.0, 1.0, 20), torch.zeros(20), torch.full((20,), -3.0)], dim=1)
    means = torch.cat([wall, hidden])
    n = len(means)
    log_scales = math.log(0.1) + 0.3 * torch.randn(n, 3, generator=generator)
    start = {"means": means, "quats": torch.nn.functional.normalize(torch.randn(n, 4, generator=generator), dim=1),
             "log_scales": log_scales, "opacity_logits": torch.randn(n, generator=generator),
             "sh_dc": torch.randn(n, 1, 3, generator=generator), "sh_rest": torch.zeros(n, 0, 3)}
    training_views, shown = [], []
    for i in range(views):
        T = torch.eye(4)
        T[0, 3] = 0.8 * i  # the second view sees part of the wall the first does not, and less of it
        camera = RenderCamera(K, T, width, height)
        depth = 2.0 + 0.01 * torch.randn(height, width, generator=generator)
        training_views.append(TrainingView(i, camera, torch.rand(height, width, 3, generator=generator), depth,
                                           normals_from_depth(depth, K)))
    optimizer = IncrementalGaussians(IncrementalGaussiansConfig(loss_flatten=weight, cull_cell_size=cull_cell_size))
    optimizer.bind(CpuKernelRasterizer(CpuKernelRasterizerConfig(threads=1)), IdentityCamera(IdentityCameraConfig()))
    optimizer._replace_parameters(lambda name, old, state: start[name].clone())
    with torch.no_grad():
        for view in training_views:
            shown.append(optimizer.rasterizer.render(optimizer.gaussians(), view.camera, torch.zeros(3)).radii > 0)
    optimizer._iterate(training_views, "all")
    moment = optimizer.optimizer.state[optimizer.params["log_scales"]]["exp_avg"]
    return moment.double() / (1.0 - optimizer.optimizer.param_groups[0]["betas"][0]), log_scales, shown


def test_the_flattening_term_adds_its_weight_times_the_mean_smallest_scale_of_the_shown_gaussians():
    """``loss_flatten`` = w adds w · mean over the Gaussians the view shows of their smallest
    standard deviation: the first step's gradient of the log-scales differs from the same step
    without it by w · s_min / N_shown on each shown Gaussian's smallest axis and by nothing
    elsewhere (the row behind the camera and the wall's edge outside the image). Catches the
    largest axis flattened, a sum for the mean, the term on log-scales rather than scales, every
    rendered Gaussian flattened (the hidden row then moves), and the option ignored."""
    weight = 100.0
    with_term, log_scales, shown = flattening_gradients(weight, None, views=1)
    without, _, _ = flattening_gradients(0.0, None, views=1)
    n = len(log_scales)
    assert not shown[0][-20:].any() and 0 < int(shown[0].sum()) < n - 20  # the hidden row and some of the wall's edge
    expected = torch.zeros(n, 3, dtype=torch.float64)
    expected[torch.arange(n), log_scales.argmin(dim=1)] = weight * torch.exp(log_scales.double()).min(dim=1).values / int(shown[0].sum())
    expected[~shown[0]] = 0.0
    # two float32 gradients subtracted: rounding of the larger, a few ulps of it
    scale = float(without.abs().max() + expected.abs().max())
    torch.testing.assert_close(with_term - without, expected, rtol=0.0, atol=1e-5 * scale)


def test_the_flattening_term_is_the_same_with_and_without_culling():
    """Two views a step, culled into 0.5 m cells or not: the same gradient of the log-scales with
    the flattening term on, as culling promises for the rest of the loss. Catches the term taken
    over the Gaussians a view is rendered with (the whole map unculled, the view's cells culled)."""
    culled, _, _ = flattening_gradients(100.0, 0.5, views=2)
    unculled, _, _ = flattening_gradients(100.0, None, views=2)
    torch.testing.assert_close(culled, unculled, rtol=0.0, atol=1e-5 * float(unculled.abs().max()))


def test_a_negative_flattening_weight_is_refused_by_name():
    with pytest.raises(ConfigError, match="gaussians.loss_flatten"):
        IncrementalGaussians(IncrementalGaussiansConfig(loss_flatten=-1.0))
