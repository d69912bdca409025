"""The paper's ablation study on the synthetic blur / exposure sequence (experiment=sensor_effects).

    .venv/bin/python benchmarks/bench_ablation.py [--rows full no_camera_model ...] [--write]
        [--extra key=value ...]

One row per preset in ``configs/experiment/ablation/``: the full model (incremental 3DGS with the
blur / exposure camera model, probabilistic instance fusion with the room's GT-mask front end) and
one component removed per ablation: the camera model (``camera=identity``), the normal loss
(``gaussians.loss_normal=0``), the keyframe buffer (``gaussians.window_size=0``: only the current
frame is optimised) and the probabilistic fusion (``fusion=iou``). Every row keeps the schedule of
the incremental plugin's defaults (``IncrementalGaussiansConfig``). Reported: PSNR on the training views (every 5th frame,
all pixels, through the frame's camera model, against the blurred / exposure-varying inputs) and
on the clean novel views, mesh F-score at 5 cm (mesh.ply), foreground mIoU and frames/s of the
whole run.

On 2 CPU cores with the torch rasterizer the full schedule takes long (the README's Gaussian
field section gives the cost per view); ``--extra`` overrides, e.g. ``dataset.max_frames=30``, are
appended to every row and recorded in the section header. ``--write`` replaces this benchmark's
section of RESULTS.md.
"""

from __future__ import annotations

import argparse
import time

from results import commit, machine, run_pipeline, write_section

from omnimap_core.config import register_configs
from omnimap_core.registry import PluginRegistry

ROWS = {
    "full": "full model",
    "no_camera_model": "w/o camera model",
    "no_normal_loss": "w/o normal loss",
    "no_keyframe_buffer": "w/o keyframe buffer",
    "iou_association": "IoU association (w/o probabilistic fusion)",
}


def _number(value, spec: str, scale: float = 1.0) -> str:
    return "n/a" if value is None else format(scale * value, spec)


def row(label: str, metrics: dict, timings: dict, seconds: float) -> str:
    rendering = metrics.get("rendering") or {}
    train, novel = rendering.get("train_camera_model") or {}, rendering.get("novel") or {}
    semantics = metrics.get("semantics") or {}
    mesh = metrics.get("mesh") or {}
    return (f"| {label} | {_number(train.get('psnr'), '.2f')} | {_number(novel.get('psnr'), '.2f')} | "
            f"{_number(mesh.get('f_score'), '.1f', 100)} | {_number(semantics.get('mIoU'), '.1f', 100)} | "
            f"{_number(timings.get('frames_per_second'), '.3f')} | {seconds / 60:.1f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rows", nargs="+", default=list(ROWS), choices=list(ROWS))
    parser.add_argument("--extra", nargs="*", default=[], metavar="KEY=VALUE")
    parser.add_argument("--write", action="store_true")
    args = parser.parse_args()
    registry = PluginRegistry()
    register_configs(registry)
    lines = ["| model | train PSNR, Ĉ (dB) | novel PSNR (dB) | mesh F-score @ 5 cm (%) | mIoU (%) | frames/s | wall (min) |",
             "|---|---|---|---|---|---|---|"]
    for name in args.rows:
        start = time.perf_counter()
        result = run_pipeline(registry, [f"experiment=ablation/{name}", *args.extra])
        lines.append(row(ROWS[name], result.metrics, result.timings, time.perf_counter() - start))
        print(lines[-1], flush=True)
    settings = "the presets' settings" if not args.extra else "overrides " + " ".join(f"`{e}`" for e in args.extra)
    header = (f"Machine: {machine()}. Commit: {commit()}. `experiment=ablation/<row>` on the synthetic blur / exposure "
              f"sequence, {settings}; rasterizer {result.metrics['gaussians']['rasterizer']}.")
    section = "\n".join([header, "", *lines])
    print(section)
    if args.write:
        write_section("bench_ablation", "Ablations (the paper's ablation table)", section)


if __name__ == "__main__":
    main()
