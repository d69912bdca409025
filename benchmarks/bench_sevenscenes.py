"""The Gaussian field on real Kinect v1 frames: 7-Scenes redkitchen, frames 0-399 (../shared/data).

    .venv/bin/python benchmarks/bench_sevenscenes.py [--stride 2] [--resize 320 240] [--extra key=value ...]
        [--out runs.jsonl] [--write]

Maps every ``stride``-th frame with the default Gaussian preset (``gaussians=incremental``, the
default camera model), withholding every 10th of them from mapping (``mapping.holdout_every=10``),
and scores the withheld frames' renders (all pixels; depth L1 where the sensor has depth) against
the anchor a user has without the field: the TSDF mesh's voxel colours rendered at the same poses.
Also train-view PSNR (every 5th mapped frame, all pixels, raw and through the camera model), each
of the map's meshes rendered at the withheld frames against their own depth, and the run's wall
time. ``--write`` replaces this benchmark's section of RESULTS.md with the runs in ``--out`` (one
row each).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from results import commit, depth_agreement, machine, run_pipeline, write_section

from omnimap_core.config import register_configs
from omnimap_core.registry import PluginRegistry

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "7scenes-redkitchen-0-399"


def mesh_rows(registry: PluginRegistry, directory: Path) -> dict:
    """Each of the map's meshes against the withheld frames' own Kinect depth (:func:`results.depth_agreement`)."""
    import trimesh
    from omegaconf import OmegaConf

    from omnimap_core.trajectory import read_trajectory

    mapped = {int(index) for index in read_trajectory(directory).frames}
    withheld = [f for f in registry.build("dataset", OmegaConf.load(directory / "config.yaml").dataset) if f.index not in mapped]
    return {name: depth_agreement(trimesh.load(directory / f"{name}.ply", process=False, force="mesh"), withheld)
            for name in ("mesh", "mesh_rendered", "mesh_tsdf")}


def mesh_cell(meshes: dict | None) -> str:
    if meshes is None:
        return "-"
    return "; ".join(f"{m['median_depth_error_cm']:.2f} / {100 * m['within_5cm']:.1f} / {100 * m['sensor_pixels_covered']:.1f}"
                     for m in (meshes[name] for name in ("mesh", "mesh_rendered", "mesh_tsdf")))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--stride", type=int, default=2)
    parser.add_argument("--resize", type=int, nargs=2, default=[320, 240], metavar=("W", "H"))
    parser.add_argument("--extra", nargs="*", default=[], metavar="KEY=VALUE")
    parser.add_argument("--out", default=None)
    parser.add_argument("--write", action="store_true")
    parser.add_argument("--map", default=None, metavar="DIR", help="keep the map in DIR (default: a temporary directory)")
    args = parser.parse_args()
    if not DATA.is_dir():
        raise SystemExit(f"{DATA} is not present (the shared real data lives in ../shared/data beside the checkout)")
    registry = PluginRegistry()
    register_configs(registry)
    overrides = ["dataset=sevenscenes", f"dataset.root={DATA}", f"dataset.stride={args.stride}",
                 f"dataset.resize=[{args.resize[0]},{args.resize[1]}]", "gaussians=incremental", "mapping.holdout_every=10",
                 *args.extra]
    with tempfile.TemporaryDirectory() as scratch:
        directory = args.map or scratch
        start = time.perf_counter()
        result = run_pipeline(registry, overrides, directory)
        seconds = time.perf_counter() - start
        meshes = mesh_rows(registry, Path(directory))
    r = result.metrics["rendering"]
    row = {"overrides": overrides, "seconds": seconds, "frames": result.metrics["frames"], "commit": commit(), "machine": machine(),
           **{f"{split}_{key}": (r.get(split) or {}).get(key) for split in ("heldout", "heldout_camera_model", "heldout_tsdf_mesh", "train", "train_camera_model")
              for key in ("views", "psnr", "psnr_valid_depth", "ssim", "depth_l1_cm")},
           "gaussians": result.metrics["gaussians"]["count"], "coverage": result.metrics["gaussians"]["surface_coverage"],
           # the per-frame stages' time (the stream's mapping) and the final refinement's, apart
           "mapping_s": sum(sum(stage["per_frame_s"]) for stage in result.timings["per_frame"].values()),
           "refinement_s": result.timings["per_run_s"]["gaussian_refinement"], "meshes": meshes}
    print(json.dumps(row), flush=True)
    if args.out:
        with open(args.out, "a") as f:
            f.write(json.dumps(row) + "\n")
    if args.write:
        rows = [json.loads(line) for line in open(args.out)] if args.out else [row]
        lines = ["| run (overrides beyond `dataset=sevenscenes gaussians=incremental mapping.holdout_every=10`) | mapped / held-out frames "
                 "| held-out PSNR | held-out PSNR through the camera model | held-out PSNR, TSDF colours | gain dB | held-out PSNR on pixels with sensor depth (field / TSDF) "
                 "| held-out SSIM (field / TSDF) | held-out depth L1 cm (field / TSDF) | train PSNR raw / Ĉ "
                 "| meshes at the held-out frames, median cm / within 5 cm % / sensor pixels covered %: mesh.ply; mesh_rendered.ply; mesh_tsdf.ply "
                 "| minutes | commit |",
                 "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for x in rows:
            extra = " ".join(o for o in x["overrides"] if not o.startswith(("dataset=", "dataset.root", "gaussians=", "mapping.holdout")))
            through = x.get("heldout_camera_model_psnr")  # rows written before the metric existed lack it
            lines.append(f"| `{extra}` | {x['frames']} / {x['heldout_views']} | {x['heldout_psnr']:.2f} | "
                         f"{'-' if through is None else f'{through:.2f}'} | {x['heldout_tsdf_mesh_psnr']:.2f} | "
                         f"{x['heldout_psnr'] - x['heldout_tsdf_mesh_psnr']:+.2f} | "
                         f"{x['heldout_psnr_valid_depth']:.2f} / {x['heldout_tsdf_mesh_psnr_valid_depth']:.2f} | "
                         f"{x['heldout_ssim']:.3f} / {x['heldout_tsdf_mesh_ssim']:.3f} | "
                         f"{x['heldout_depth_l1_cm']:.2f} / {x['heldout_tsdf_mesh_depth_l1_cm']:.2f} | "
                         f"{x['train_psnr']:.2f} / {x['train_camera_model_psnr']:.2f} | {mesh_cell(x.get('meshes'))} | "
                         f"{x['seconds'] / 60:.1f} | {x['commit']} |")
        lines.append(f"\nMachine: {rows[-1]['machine']}. Every 10th mapped frame withheld. PSNR on all pixels of the withheld "
                     "frames (black where nothing is mapped: the sensor's depth holes, and once registered the ring of the colour "
                     "image the depth camera does not see) and on the pixels with sensor depth; depth L1 where the sensor has "
                     "depth and the render covers the pixel. Through the camera model: each withheld frame at the "
                     "exposure the model predicts from the mapped frames around it (`rendering.heldout_camera_model`). Meshes: "
                     "rendered at the withheld frames against their own Kinect depth where it has some (`results.depth_agreement`; "
                     "no GT mesh exists, so the reference carries the sensor's noise); '-' for rows from before the column.")
        write_section("bench_sevenscenes", "Real data: 7-Scenes redkitchen 0-399", "\n".join(lines))


if __name__ == "__main__":
    main()
