"""The Gaussian field learns: short runs on the blurred, exposure-varying synthetic room against
the same frames' initialisation, so a dead or miswired optimiser fails (absolute PSNR floors do
not: the voxel-coloured initialisation alone renders the room at ~22 dB).

Four runs of the first 20 frames of ``experiment=sensor_effects`` at 160x120, every 5th frame
withheld: initialisation only (no iteration), the paper's per-frame schedule without the final
refinement, the same with it, and the schedule without refinement through ``motion_exposure``.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from omnimap_apps.run import MappingPipeline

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
