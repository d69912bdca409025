"""Zero-shot segmentation of the synthetic room and the cost of instance fusion.

    .venv/bin/python benchmarks/bench_semantics.py [--seeds 0 1 2] [--write]

For each front-end noise seed: the default scene (100 frames, 320x240, 3 cm voxels) with the
dataset-mask front end, clean and with the default noise, fused with the paper's probabilistic
model and with the IoU baseline. Reports foreground mIoU / fIoU / mAcc / fAcc, and the time per
semantic frame of the front end, the encoder and the fusion (association + map evolution) next
to the backend's integrate. ``--write`` replaces this benchmark's section of RESULTS.md.
"""

from __future__ import annotations

import argparse
import statistics

from omnimap_core.config import register_configs
from omnimap_core.registry import PluginRegistry
from results import commit, machine, run_pipeline, write_section

def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--write", action="store_true")
    args = parser.parse_args()
    registry = PluginRegistry()
    register_configs(registry)
    rows, cost = {}, {}
    for front_end in ("clean_masks", "semantic"):
        for strategy in ("probabilistic", "iou"):
            for seed in args.seeds:
                result = run_pipeline(registry, [f"experiment={front_end}", f"fusion={strategy}", f"segmenter.seed={seed}", "gaussians=none"])
                rows.setdefault((front_end, strategy), []).append(result.metrics["semantics"])
                t = result.timings["per_frame"]
                sample = {k: statistics.mean(t[k]["per_frame_s"]) for k in ("volumetric", "segmenter", "encoder", "fusion")}
                sample["masks"] = result.timings["semantic_frames"]["masks_mean"]
                cost.setdefault(strategy, []).append(sample)
                print(front_end, strategy, seed, {k: round(result.metrics["semantics"][k], 3) for k in ("mIoU", "fIoU", "mAcc", "fAcc")})
    for seed in args.seeds:  # fusion cost with many masks: every mask split in two (~15 per frame)
        for label, extra in (("probabilistic, masks split in two", []),
                             ("probabilistic, masks split in two, numpy loops (fusion.compiled=false)", ["fusion.compiled=false"])):
            result = run_pipeline(registry, ["experiment=clean_masks", "segmenter.split_prob=1.0", f"segmenter.seed={seed}",
                                             "eval.enabled=false", "gaussians=none", *extra])
            t = result.timings["per_frame"]
            sample = {k: statistics.mean(t[k]["per_frame_s"]) for k in ("volumetric", "segmenter", "encoder", "fusion")}
            sample["masks"] = result.timings["semantic_frames"]["masks_mean"]
            cost.setdefault(label, []).append(sample)
    lines = ["| front end | fusion | mIoU | fIoU | mAcc | fAcc | mIoU per seed |", "|---|---|---|---|---|---|---|"]
    for (front_end, strategy), metrics in rows.items():
        mean = {k: 100 * statistics.mean(m[k] for m in metrics) for k in ("mIoU", "fIoU", "mAcc", "fAcc")}
        per_seed = ", ".join(f"{100 * m['mIoU']:.1f}" for m in metrics)
        label = "GT masks, clean" if front_end == "clean_masks" else "GT masks, default noise"
        lines.append(f"| {label} | {strategy} | {mean['mIoU']:.1f} | {mean['fIoU']:.1f} | {mean['mAcc']:.1f} | {mean['fAcc']:.1f} | {per_seed} |")
    lines += ["", "| fusion | masks per semantic frame | integrate (ms/frame) | front end (ms/semantic frame) | encoder (ms) | association + map evolution (ms) |",
              "|---|---|---|---|---|---|"]
    for strategy, samples in cost.items():
        m = {k: 1e3 * statistics.mean(s[k] for s in samples) for k in samples[0]}
        lines.append(f"| {strategy} | {m['masks'] / 1e3:.1f} | {m['volumetric']:.1f} | {m['segmenter']:.1f} | {m['encoder']:.1f} | {m['fusion']:.1f} |")
    section = "\n".join([f"Machine: {machine()}. Commit: {commit()}. Seeds of the front-end noise: {args.seeds}; "
                         "foreground classes table, chair, cabinet, ball, lamp, box; means over seeds.", "", *lines])
    print(section)
    if args.write:
        write_section("bench_semantics", "Zero-shot segmentation and fusion cost", section)


if __name__ == "__main__":
    main()
