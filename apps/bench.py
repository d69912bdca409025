"""``omnimap bench``: timings a user can rerun on their own machine.

``omnimap bench rasterizer``: render time of every rasterizer that can run here.

Random scenes (a slab of Gaussians 1-4 m in front of the camera filling the view, standard
deviations 1-3 cm, random rotations and opacities, SH degree 0 as the mapping uses) are rendered
by each available rasterizer: the median over ``repeats`` of the forward pass alone (no autograd
graph) and of forward + backward of a loss on rgb, depth and alpha, with the speed-up over the
``torch`` reference. The table is Markdown; its last line is ``min speedup vs torch: X``, the
smallest forward+backward speed-up of the other rasterizers.

``omnimap bench mapping``: the whole pipeline (:func:`bench_mapping`) with the default compiled
paths against the pure-torch reference paths, on the same frames of the same map.
"""

from __future__ import annotations

import math
import statistics
import tempfile
import time

import torch

from omnimap_core.interfaces import Gaussians, Rasterizer, RenderCamera
from omnimap_core.registry import PluginRegistry

#: (Gaussians, width, height) of the default scenes
DEFAULT_SIZES = ((20_000, 160, 120), (20_000, 320, 240), (100_000, 160, 120), (100_000, 320, 240), (50_000, 640, 480))


def random_scene(n: int, width: int, height: int, seed: int = 0) -> tuple[Gaussians, RenderCamera]:
    gen = torch.Generator().manual_seed(seed)
    focal = 0.9 * width
    K = torch.tensor([[focal, 0.0, (width - 1) / 2], [0.0, focal, (height - 1) / 2], [0.0, 0.0, 1.0]],
                     dtype=torch.float64)
    z = 1.0 + 3.0 * torch.rand(n, generator=gen)
    u, v = width * torch.rand(n, generator=gen), height * torch.rand(n, generator=gen)
    means = torch.stack([(u - K[0, 2]) / focal * z, (v - K[1, 2]) / focal * z, z], dim=-1).float()
    gaussians = Gaussians(
        means=means,
        quats=torch.randn(n, 4, generator=gen),
        log_scales=torch.log(0.01 + 0.02 * torch.rand(n, 3, generator=gen)),
        opacity_logits=-2.0 + 5.0 * torch.rand(n, generator=gen),
        sh=0.5 * torch.randn(n, 1, 3, generator=gen),
    )
    return gaussians, RenderCamera(K, torch.eye(4, dtype=torch.float64), width, height)


def median_ms(step, repeats: int, sync=lambda: None) -> float:
    seconds = []
    for _ in range(repeats):
        sync()
        start = time.perf_counter()
        step()
        sync()
        seconds.append(time.perf_counter() - start)
    return 1e3 * statistics.median(seconds)


def time_rasterizer(rasterizer: Rasterizer, gaussians: Gaussians, camera: RenderCamera, repeats: int,
                    device: str = "cpu") -> tuple[float, float]:
    """(forward ms, forward + backward ms), medians over ``repeats`` after one warm-up of each."""
    leaves = {name: getattr(gaussians, name).to(device).requires_grad_(True)
              for name in ("means", "quats", "log_scales", "opacity_logits", "sh")}
    scene = Gaussians(**leaves)
    background = torch.zeros(3, device=device)
    sync = torch.cuda.synchronize if device == "cuda" else lambda: None

    def forward():
        with torch.no_grad():
            rasterizer.render(scene, camera, background)

    def forward_backward():
        out = rasterizer.render(scene, camera, background)
        (out.rgb.sum() + out.depth.sum() + out.alpha.sum()).backward()
        for leaf in leaves.values():
            leaf.grad = None

    forward()
    forward_backward()
    return median_ms(forward, repeats, sync), median_ms(forward_backward, repeats, sync)


def available_rasterizers(registry: PluginRegistry) -> list[str]:
    """The rasterizers that can run here, the reference (``PluginSpec.reference``) first."""
    plugins = registry.available("rasterizer").values()
    ordered = sorted(plugins, key=lambda p: (not p.spec.reference, p.spec.name))
    return [p.spec.name for p in ordered if registry.unavailable_reason("rasterizer", p.spec.name) is None]


def bench_rasterizer(sizes=DEFAULT_SIZES, repeats: int = 5, registry: PluginRegistry | None = None) -> str:
    """The Markdown table (and last line) described in the module docstring."""
    registry = registry or PluginRegistry()
    names = available_rasterizers(registry)
    lines = [f"{torch.get_num_threads()} torch threads, median of {repeats}; forward without autograd.", "",
             "| rasterizer | Gaussians | image | forward (ms) | forward+backward (ms) | forward speed-up "
             + "| forward+backward speed-up |",
             "|---|---|---|---|---|---|---|"]
    min_speedup = math.inf
    for n, width, height in sizes:
        gaussians, camera = random_scene(n, width, height)
        reference = None
        for name in names:
            plugin = registry.get("rasterizer", name)
            rasterizer = plugin.spec.factory(plugin.spec.config())
            forward, both = time_rasterizer(rasterizer, gaussians, camera, repeats, device=rasterizer.device)
            is_reference = plugin.spec.reference
            if is_reference:
                reference = (forward, both)
            speedups = ("", "") if reference is None else (reference[0] / forward, reference[1] / both)
            if reference is not None and not is_reference:
                min_speedup = min(min_speedup, speedups[1])
            lines.append(f"| {name} | {n} | {width}x{height} | {forward:.1f} | {both:.1f} | "
                         + " | ".join(f"{s:.1f}x" if s else "" for s in speedups) + " |")
    lines += ["", f"min speedup vs torch: {min_speedup:.2f}" if math.isfinite(min_speedup)
              else "min speedup vs torch: n/a (no other rasterizer available)"]
    return "\n".join(lines)


def parse_sizes(text: str) -> tuple[tuple[int, int, int], ...]:
    """"20000x160x120,100000x320x240" -> ((20000, 160, 120), (100000, 320, 240))."""
    try:
        sizes = tuple(tuple(int(part) for part in size.split("x")) for size in text.split(","))
    except ValueError:
        sizes = ()
    if not sizes or any(len(size) != 3 or min(size) <= 0 for size in sizes):
        raise ValueError(f"sizes: expected NxWxH[,NxWxH...] (Gaussians x width x height), got {text!r}")
    return sizes


#: the pure-torch paths every compiled one is tested against: rasterizer, SSIM, depth / normal terms, no culling
TORCH_REFERENCE = ("gaussians.rasterizer=torch", "gaussians.loss_ssim_impl=torch", "gaussians.loss_geometry_impl=torch",
                   "gaussians.cull_cell_size=null")
MAPPING_STAGES = ("volumetric", "segmenter", "encoder", "fusion", "gaussians")


def bench_mapping(frames: int = 5, prefix: int = 60, overrides: list[str] = (), registry: PluginRegistry | None = None) -> str:
    """The README's main job (the synthetic room at 320x240, the paper's schedule: 1000 warm-up
    iterations, then one iteration a frame over it and 19 random keyframes) mapped for ``prefix``
    frames, so that the keyframe window is full, and saved; then the next ``frames`` frames
    mapped twice from that state, with the default paths and with :data:`TORCH_REFERENCE`
    (run-only keys: the same map either way). Markdown: frames/s and ms per frame per stage of each;
    the last line is ``speedup vs torch reference: X``, the ratio of their mapping times."""
    from omnimap_core.interfaces.errors import ConfigError
    from omnimap_core.mapper import Mapper

    registry = registry or PluginRegistry()
    config = [*overrides, "eval.enabled=false"]
    mapper = Mapper.from_overrides(config, registry)
    dataset = registry.build("dataset", mapper.cfg.dataset)
    if len(dataset) < prefix + frames:
        raise ConfigError(f"bench mapping: the dataset has {len(dataset)} frames, prefix + frames = {prefix + frames}")
    stream = iter(dataset)
    for _ in range(prefix):
        mapper.integrate(next(stream))
    timed = [next(stream) for _ in range(frames)]
    views = 1 + min(mapper.cfg.gaussians.window_size, len(mapper.gaussians.keyframe_indices()))
    lines = [f"{torch.get_num_threads()} torch threads; {type(dataset).__name__} {timed[0].width}x{timed[0].height}, "
             f"frames {prefix}-{prefix + frames - 1} after {prefix} mapped ({len(mapper.gaussians.gaussians())} Gaussians, "
             f"{views} views a frame at the start).", "",
             "| paths | " + " | ".join(f"{stage} (ms / frame)" for stage in MAPPING_STAGES) + " | total (ms / frame) | frames/s |",
             "|---|" + "---|" * (len(MAPPING_STAGES) + 2)]
    seconds = {}
    with tempfile.TemporaryDirectory() as saved:
        mapper.save(saved)
        del mapper
        for label, paths in (("default", ()), ("torch reference", TORCH_REFERENCE)):
            run = Mapper.from_overrides([*config, *paths], registry, dataset.class_names)
            run.restore(saved)
            before = {stage: len(times) for stage, times in run.timer.per_frame.items()}  # the prefix's, restored
            start = time.perf_counter()
            for frame in timed:
                run.integrate(frame)
            seconds[label] = time.perf_counter() - start
            per_frame = run.timer.per_frame
            stages = [1e3 * sum(per_frame.get(stage, [])[before.get(stage, 0):]) / frames for stage in MAPPING_STAGES]
            optimiser = run.gaussians
            cells = f"cells of {optimiser.cells.cell_size:g} m" if getattr(optimiser, "cells", None) else "no culling"
            row = (f"{label}: {run.rasterizer_name}, {getattr(optimiser, 'ssim_impl', '?')} SSIM, "
                   f"{getattr(optimiser, 'geometry_impl', '?')} depth / normal terms, {cells}")
            lines.append(f"| {row} | " + " | ".join(f"{ms:.1f}" for ms in stages)
                         + f" | {1e3 * seconds[label] / frames:.1f} | {frames / seconds[label]:.2f} |")
    lines += ["", f"speedup vs torch reference: {seconds['torch reference'] / seconds['default']:.2f}"]
    return "\n".join(lines)
