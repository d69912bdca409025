"""Zero-shot segmentation and instance AP of the synthetic room, and the cost of instance fusion.

    .venv/bin/python benchmarks/bench_semantics.py [--seeds 0 1 ... 9] [--write]

The default scene (100 frames, 320x240, 3 cm voxels) with the dataset-mask front end: clean
masks with the GT class names as captions (the oracle; one run: it has no noise to seed), and the
default failure model with its realistic captions (``segmenter.captions=realistic``) for each
front-end noise seed, fused with the paper's probabilistic model and with the IoU
baseline. Reports foreground mIoU and instance AP@25 / AP@50 (docs/EVALUATION.md) with the mean
over seeds and its 95 % bootstrap interval (10,000 resamples of the seeds), the paired difference
probabilistic - IoU with its interval, merged / split GT instances, and the time per semantic
frame of the front end, the encoder and the fusion next to the backend's integrate (first three
seeds). ``--write`` replaces this benchmark's section of RESULTS.md.
"""

from __future__ import annotations

import argparse
import statistics

import numpy as np

from omnimap_core.config import register_configs
from omnimap_core.registry import PluginRegistry
from results import commit, machine, run_pipeline, write_section

METRICS = ("mIoU", "AP25", "AP50")
BOOTSTRAP_RESAMPLES = 10_000


def values(metrics: dict) -> dict[str, float]:
    instances = metrics["instances"]
    return {"mIoU": metrics["mIoU"], "AP25": instances["AP25"], "AP50": instances["AP50"],
            "merged": instances["merged_gt_instances"], "split": instances["split_gt_instances"]}


def interval(samples, rng) -> tuple[float, float, float]:
    """(mean, 2.5 %, 97.5 %) of the mean of ``samples`` over bootstrap resamples."""
    samples = np.asarray(samples, np.float64)
    means = samples[rng.integers(0, len(samples), (BOOTSTRAP_RESAMPLES, len(samples)))].mean(axis=1)
    return float(samples.mean()), float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    parser.add_argument("--extra", nargs="*", default=[], metavar="KEY=VALUE", help="overrides added to every run")
    parser.add_argument("--write", action="store_true")
    args = parser.parse_args()
    registry = PluginRegistry()
    register_configs(registry)
    rng = np.random.default_rng(0)
    rows, cost = {}, {}
    for front_end in ("clean_masks", "semantic"):
        for strategy in ("probabilistic", "iou"):
            for seed in args.seeds[:1] if front_end == "clean_masks" else args.seeds:
                result = run_pipeline(registry, [f"experiment={front_end}", f"fusion={strategy}", f"segmenter.seed={seed}", "gaussians=none",
                                                *args.extra])
                rows.setdefault((front_end, strategy), []).append(values(result.metrics["semantics"]))
                if seed in args.seeds[:3]:
                    t = result.timings["per_frame"]
                    sample = {k: statistics.mean(t[k]["per_frame_s"]) for k in ("volumetric", "segmenter", "encoder", "fusion")}
                    sample["masks"] = result.timings["semantic_frames"]["masks_mean"]
                    cost.setdefault(strategy, []).append(sample)
                print(front_end, strategy, seed, {k: round(v, 3) for k, v in rows[(front_end, strategy)][-1].items()}, flush=True)
    for seed in args.seeds[:3]:  # fusion cost with many masks: every mask split in two (~15 per frame)
        for label, extra in (("probabilistic, masks split in two", []),
                             ("probabilistic, masks split in two, numpy loops (fusion.compiled=false)", ["fusion.compiled=false"])):
            result = run_pipeline(registry, ["experiment=clean_masks", "segmenter.split_prob=1.0", f"segmenter.seed={seed}",
                                             "eval.enabled=false", "gaussians=none", *extra, *args.extra])
            t = result.timings["per_frame"]
            sample = {k: statistics.mean(t[k]["per_frame_s"]) for k in ("volumetric", "segmenter", "encoder", "fusion")}
            sample["masks"] = result.timings["semantic_frames"]["masks_mean"]
            cost.setdefault(label, []).append(sample)
    lines = ["| front end | fusion | runs | mIoU (95 % interval) | AP@25 | AP@50 | GT instances merged / split (mean) | mIoU per seed | AP@50 per seed |",
             "|---|---|---|---|---|---|---|---|---|"]
    for (front_end, strategy), samples in rows.items():
        cells = []
        for key in METRICS:
            mean, low, high = interval([100 * v[key] for v in samples], rng)
            cells.append(f"{mean:.1f} ({low:.1f}-{high:.1f})" if len(samples) > 1 else f"{mean:.1f}")
        label = "GT masks, clean" if front_end == "clean_masks" else "GT masks, default noise"
        merged, split = (statistics.mean(v[key] for v in samples) for key in ("merged", "split"))
        per_seed = {key: ", ".join(f"{100 * v[key]:.1f}" for v in samples) for key in ("mIoU", "AP50")}
        lines.append(f"| {label} | {strategy} | {len(samples)} | {' | '.join(cells)} | {merged:.1f} / {split:.1f} | "
                     f"{per_seed['mIoU']} | {per_seed['AP50']} |")
    paired = list(zip(rows[("semantic", "probabilistic")], rows[("semantic", "iou")]))
    diff = []
    for key in METRICS:
        mean, low, high = interval([100 * (p[key] - i[key]) for p, i in paired], rng)
        diff.append(f"{key} {mean:+.1f} ({low:+.1f} to {high:+.1f})")
    lines += ["", f"Probabilistic - IoU, default noise, paired by seed (mean, 95 % bootstrap interval, points): {'; '.join(diff)}."]
    lines += ["", "| fusion | masks per semantic frame | integrate (ms/frame) | front end (ms/semantic frame) | encoder (ms) | association + map evolution (ms) |",
              "|---|---|---|---|---|---|"]
    for strategy, samples in cost.items():
        m = {k: 1e3 * statistics.mean(s[k] for s in samples) for k in samples[0]}
        lines.append(f"| {strategy} | {m['masks'] / 1e3:.1f} | {m['volumetric']:.1f} | {m['segmenter']:.1f} | {m['encoder']:.1f} | {m['fusion']:.1f} |")
    section = "\n".join([f"Machine: {machine()}. Commit: {commit()}. Overrides: {' '.join(args.extra) or 'none'}. "
                         f"Front-end noise seeds: {args.seeds}. Captions: clean masks, the GT class names (oracle); default noise, "
                         "the dataset-mask front end's realistic caption model unless the overrides say otherwise. Foreground "
                         "classes table, chair, cabinet, ball, lamp, box.", "", *lines])
    print(section)
    if args.write:
        write_section("bench_semantics", "Zero-shot segmentation, instance AP and fusion cost", section)


if __name__ == "__main__":
    main()
