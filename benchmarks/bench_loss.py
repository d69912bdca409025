"""Forward + backward time of the Gaussian mapping loss with each SSIM and depth / normal implementation.

    .venv/bin/python benchmarks/bench_loss.py [--repeats 30] [--threads 2] [--write]
    .venv/bin/python benchmarks/bench_loss.py --pipeline [--frames 100] [--write]

``mapping_loss`` on a random render against a random target at 320x240 and 640x480, as one
training iteration calls it, the render's normals from its depth included: all in torch
(pytorch_msssim and the depth / normal terms under autograd), with the compiled SSIM (against the
target's statistics, cached per keyframe as in training, so not timed; their one-off cost per
keyframe is its own column), and with the compiled depth / normal terms as well (the default);
and the SSIM term and the depth / normal terms alone each way. Median over
``--repeats`` after two warm-up calls; ``--write`` replaces this benchmark's section of
benchmarks/RESULTS.md.

``--pipeline``: the README's main job (the synthetic room at 320x240, the paper's schedule and
the 4000-iteration refinement, eval on) with the loss all in torch and all fused, one after the
other in one process: the Gaussian stage's time per frame, the refinement's time and the train /
novel PSNR (the fused terms must change the speed, not the map). Section ``bench_loss_pipeline``.
"""

from __future__ import annotations

import argparse
import statistics

import torch
from results import commit, machine, median_ms, run_pipeline, write_section

from omnimap_core.gaussians.fused_ssim import TargetStatistics, fused_ssim, unavailable_reason
from omnimap_core.gaussians.fused_geometry import fused_geometry_loss
from omnimap_core.gaussians.losses import LossWeights, geometry_terms, mapping_loss, ssim_rgb
from omnimap_core.gaussians.normals import normals_from_depth

NAME, TITLE = "bench_loss", "Mapping loss: fused SSIM vs torch"
SIZES = [(320, 240), (640, 480)]


def loss_step(width: int, height: int, impl: str, geometry: str = "torch"):
    """A function running one forward + backward of mapping_loss (SSIM ``impl``, depth / normal
    terms ``geometry``), and (for the fused SSIM) the target's statistics it uses."""
    generator = torch.Generator().manual_seed(0)
    K = torch.tensor([[0.8 * width, 0.0, width / 2], [0.0, 0.8 * width, height / 2], [0.0, 0.0, 1.0]])
    target_rgb = torch.rand(height, width, 3, generator=generator)
    target_depth = 1.0 + torch.rand(height, width, generator=generator)
    target_normals = normals_from_depth(target_depth, K)
    render_rgb = torch.rand(height, width, 3, generator=generator).requires_grad_(True)
    render_depth = (target_depth + 0.01 * torch.randn(height, width, generator=generator)).requires_grad_(True)
    target = TargetStatistics.of(target_rgb) if impl == "fused" else None

    def step():
        render_rgb.grad = render_depth.grad = None
        # the rasterizers return the normals with every render; the fused depth / normal terms
        # compute their own from the depth (these are then not read, nor differentiated)
        total, _ = mapping_loss(render_rgb, render_depth, normals_from_depth(render_depth, K), target_rgb, target_depth,
                                target_normals, LossWeights(), impl, target, geometry, K)
        total.backward()

    return step, render_rgb, target_rgb


def geometry_step(width: int, height: int, impl: str):
    """A function running the depth and normal terms' forward + backward alone (the render's
    normals from its depth included for the torch path)."""
    generator = torch.Generator().manual_seed(0)
    K = torch.tensor([[0.8 * width, 0.0, width / 2], [0.0, 0.8 * width, height / 2], [0.0, 0.0, 1.0]])
    target_depth = 1.0 + torch.rand(height, width, generator=generator)
    target_normals = normals_from_depth(target_depth, K)
    render_depth = (target_depth + 0.01 * torch.randn(height, width, generator=generator)).requires_grad_(True)

    def step():
        render_depth.grad = None
        if impl == "fused":
            depth_l1, normal = fused_geometry_loss(render_depth, K, target_depth, target_normals)
        else:
            depth_l1, normal = geometry_terms(render_depth, normals_from_depth(render_depth, K), target_depth, target_normals)
        (0.1 * depth_l1 + 0.05 * normal).backward()

    return step


def ssim_step(render_rgb: torch.Tensor, target_rgb: torch.Tensor, impl: str):
    """A function running the SSIM term's forward + backward alone."""
    target = TargetStatistics.of(target_rgb)

    def step():
        render_rgb.grad = None
        (fused_ssim(render_rgb, target) if impl == "fused" else ssim_rgb(render_rgb, target_rgb)).backward()

    return step


def pipeline(frames: int, write: bool) -> None:
    from omnimap_core.config import register_configs
    from omnimap_core.registry import PluginRegistry

    registry = PluginRegistry()
    register_configs(registry)
    rows = ["| SSIM and depth / normal terms | Gaussian stage s a frame | refinement s | mapping frames/s | train PSNR "
            "| novel PSNR / SSIM | Gaussians |", "|---|---|---|---|---|---|---|"]
    for impl in ("torch", "fused"):
        result = run_pipeline(registry, [f"dataset.num_frames={frames}", f"gaussians.loss_ssim_impl={impl}",
                                         f"gaussians.loss_geometry_impl={impl}"])
        timings, rendering = result.timings, result.metrics["rendering"]
        per_frame = statistics.mean(timings["per_frame"]["gaussians"]["per_frame_s"])
        refinement = timings["per_run_s"]["gaussian_refinement"]
        mapping_fps = frames / sum(sum(stage["per_frame_s"]) for stage in timings["per_frame"].values())
        rows.append(f"| {impl} | {per_frame:.2f} | {refinement:.0f} | {mapping_fps:.2f} | {rendering['train']['psnr']:.2f} | "
                    f"{rendering['novel']['psnr']:.2f} / {rendering['novel']['ssim']:.3f} | "
                    f"{result.metrics['gaussians']['count']:,} |")
        print(rows[-1], flush=True)
    section = (f"Machine: {machine()}. Commit: {commit()}. The README's main job (`omnimap run`: synthetic room 320x240, "
               f"{frames} frames, the paper's schedule, 4000 refinement iterations), `gaussians.loss_ssim_impl` and "
               "`gaussians.loss_geometry_impl` both `torch`, then both `fused`, one after the other in one process; "
               "mapping frames/s over the per-frame stages (refinement "
               "excluded); PSNR on all pixels.\n\n" + "\n".join(rows))
    print(section)
    if write:
        write_section("bench_loss_pipeline", "Mapping loss: the main job with each SSIM", section)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--pipeline", action="store_true", help="the main job with each implementation")
    parser.add_argument("--frames", type=int, default=100, help="--pipeline: frames of the room")
    parser.add_argument("--write", action="store_true", help="update benchmarks/RESULTS.md")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    reason = unavailable_reason()
    if reason:
        raise SystemExit(f"the fused SSIM is unavailable here: {reason}")
    if args.pipeline:
        pipeline(args.frames, args.write)
        return
    rows = ["| image | loss, all torch (ms) | loss, fused SSIM (ms) | loss, fused SSIM and depth / normal terms (ms) "
            "| speed-up over all torch | SSIM alone, torch / fused (ms) | depth / normal terms alone, torch / fused (ms) "
            "| target statistics, once per keyframe (ms) |",
            "|---|---|---|---|---|---|---|---|"]
    for width, height in SIZES:
        torch_ms = median_ms(loss_step(width, height, "torch")[0], args.repeats)
        step, render_rgb, target_rgb = loss_step(width, height, "fused")
        fused_ms = median_ms(step, args.repeats)
        both_ms = median_ms(loss_step(width, height, "fused", "fused")[0], args.repeats)
        alone = [median_ms(ssim_step(render_rgb, target_rgb, impl), args.repeats) for impl in ("torch", "fused")]
        geometry = [median_ms(geometry_step(width, height, impl), args.repeats) for impl in ("torch", "fused")]
        statistics_ms = median_ms(lambda: TargetStatistics.of(target_rgb), args.repeats)
        rows.append(f"| {width}x{height} | {torch_ms:.1f} | {fused_ms:.1f} | {both_ms:.1f} | {torch_ms / both_ms:.1f}x "
                    f"| {alone[0]:.1f} / {alone[1]:.1f} | {geometry[0]:.1f} / {geometry[1]:.1f} | {statistics_ms:.1f} |")
    section = (f"Machine: {machine()}. Commit: {commit()}. `mapping_loss` forward + backward (all four terms, the render's "
               f"normals from its depth included), median of {args.repeats} after two warm-up calls.\n\n" + "\n".join(rows))
    print(section)
    if args.write:
        write_section(NAME, TITLE, section)


if __name__ == "__main__":
    main()
