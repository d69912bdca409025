"""Forward + backward time of the camera model on one training view, per model and motion samples.

    .venv/bin/python benchmarks/bench_camera.py [--repeats 30] [--threads 2] [--write]

``apply_view`` of each camera model on a random 320x240 and 640x480 render with a depth of 1-4 m,
and the backward of an L1 against a random target into the render and the model's parameters, as
one training iteration calls it: ``identity``, ``blur_exposure`` (the paper's one shift) and
``motion_exposure`` (``trajectory`` form, after one observed motion) at 2, 4 and 8 motion samples.
Median over ``--repeats`` after two warm-up calls; ``--write`` replaces this benchmark's section of
benchmarks/RESULTS.md.
"""

from __future__ import annotations

import argparse
import math

import numpy as np
import torch
from omnimap_plugins.cameras.blur_exposure import BlurExposureCamera, BlurExposureCameraConfig
from omnimap_plugins.cameras.identity import IdentityCamera, IdentityCameraConfig
from omnimap_plugins.cameras.motion_exposure import MotionExposureCamera, MotionExposureCameraConfig
from results import commit, machine, median_ms, write_section

NAME, TITLE = "bench_camera", "Camera model: cost per training view"
SIZES = [(320, 240), (640, 480)]
MOTION_SAMPLES = (2, 4, 8)


def models() -> dict[str, object]:
    """Fresh models; the trajectory-form ones have seen frame 1 move 2 cm and 0.5° from frame 0."""
    step = np.eye(4)
    angle = math.radians(0.5)
    step[:3, :3] = [[math.cos(angle), 0.0, math.sin(angle)], [0.0, 1.0, 0.0], [-math.sin(angle), 0.0, math.cos(angle)]]
    step[:3, 3] = [0.02, 0.0, 0.0]
    out = {"identity": IdentityCamera(IdentityCameraConfig()), "blur_exposure": BlurExposureCamera(BlurExposureCameraConfig())}
    for samples in MOTION_SAMPLES:
        camera = MotionExposureCamera(MotionExposureCameraConfig(motion_samples=samples))
        camera.observe_pose(0, np.eye(4))
        camera.observe_pose(1, step)
        out[f"motion_exposure, {samples} samples"] = camera
    return out


def time_model(camera, width: int, height: int, repeats: int) -> float:
    gen = torch.Generator().manual_seed(0)
    render = torch.rand(height, width, 3, generator=gen).requires_grad_()
    target = torch.rand(height, width, 3, generator=gen)
    depth = 1.0 + 3.0 * torch.rand(height, width, generator=gen)
    focal = 0.9 * width
    K = torch.tensor([[focal, 0.0, (width - 1) / 2], [0.0, focal, (height - 1) / 2], [0.0, 0.0, 1.0]])
    parameters = [p for group in camera.param_groups(1) for p in group["params"]]
    for p in parameters:  # a fitted frame's motion, not the start's zero
        with torch.no_grad():
            p.add_(0.3)

    def step():
        render.grad = None
        for p in parameters:
            p.grad = None
        (camera.apply_view(render, 1, depth, K) - target).abs().mean().backward()

    return median_ms(step, repeats)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--write", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    times: dict[str, list[float]] = {}
    for width, height in SIZES:  # fresh models for each size: time_model moves their parameters once
        for name, camera in models().items():
            times.setdefault(name, []).append(time_model(camera, width, height, args.repeats))
            print(f"{name}: {times[name][-1]:.1f} ms at {width}x{height}", flush=True)
    rows = [(name, *values) for name, values in times.items()]
    header = "| camera model | " + " | ".join(f"{w}x{h} ms" for w, h in SIZES) + " |"
    table = [header, "|" + "---|" * (len(SIZES) + 1)]
    table += [f"| {name} | " + " | ".join(f"{ms:.1f}" for ms in times) + " |" for name, *times in rows]
    body = (f"{machine()}, commit {commit()}; median of {args.repeats} forward + backward "
            "passes of `apply_view` on one view (an L1 against a random target):\n\n" + "\n".join(table))
    print(body)
    if args.write:
        write_section(NAME, TITLE, body)


if __name__ == "__main__":
    main()
