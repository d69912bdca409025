"""Which fused instances to export: the official fixed count against the visibility-normalised rule.

    .venv/bin/python benchmarks/bench_export.py [--seeds 0 1 ... 9] [--extra KEY=VALUE ...] [--write]

Maps the synthetic room's 50-, 100- and 300-frame turns and every 3rd frame of the 100 (the
sequences of issue 15's "same defaults on other trajectories") with the default front end
(failure model, realistic captions) for each front-end noise seed, semantics only
(``gaussians=none``). The fusion does not depend on the export rule, so each run is scored under
every rule of ``RULES`` from its saved instance map (``codebook.npz``'s observations and views,
``instances.npz``'s voxels): foreground mIoU, AP@50, and the GT objects no exported instance
matches at IoU 0.25 (docs/EVALUATION.md). ``--write`` replaces this benchmark's section of
RESULTS.md.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

from omnimap_apps.query import build_encoder, load_instance_map, voxel_instances
from omnimap_core.config import FusionSettings, register_configs
from omnimap_core.registry import PluginRegistry
from omnimap_core.semantics.evaluation import semantic_metrics
from omnimap_core.semantics.export import required_observations
from results import commit, machine, run_pipeline, write_section

SEQUENCES = {"50 frames": ["dataset.num_frames=50"], "100 frames": [], "300 frames": ["dataset.num_frames=300"],
             "every 3rd of 100": ["dataset.stride=3"]}
DEFAULT = FusionSettings()
#: (label, min_observations, min_observed_share, min_observations_floor)
RULES = [("fixed 3 (official)", 3, None, 3),
         (f"share {DEFAULT.min_observed_share}, floor {DEFAULT.min_observations_floor}, at most {DEFAULT.min_observations} (default)",
          DEFAULT.min_observations, DEFAULT.min_observed_share, DEFAULT.min_observations_floor),
         ("share 0.5, floor 2, at most 3", 3, 0.5, 2),
         ("share 0.5, floor 2, no cap", 10**6, 0.5, 2),
         ("fixed 2", 2, None, 2)]


def rule_metrics(directory: Path, gt, encode, exclude, k) -> dict[str, dict]:
    """Semantic metrics of the map in ``directory`` under each export rule of RULES."""
    book = np.load(directory / "codebook.npz")
    voxels = np.load(directory / "instances.npz")
    instances = load_instance_map(directory)
    labels = voxel_instances(voxels["slot_ids"], voxels["slot_counts"])
    ids = book["instance_ids"]
    sizes = np.bincount(labels[labels >= 0], minlength=int(ids.max(initial=0)) + 1)[ids]
    out = {}
    for label, min_observations, share, floor in RULES:
        needed = required_observations(book["views"], min_observations, share, floor)
        keep = ids[(book["observations"] >= needed) & (sizes >= DEFAULT.min_voxels)]
        rows = keep - 1
        m = semantic_metrics(instances.centers, np.where(np.isin(labels, keep), labels, -1), keep, book["embeddings"][rows],
                             gt, encode, exclude, k, book["weights"][rows])
        out[label] = {"mIoU": m["mIoU"], "AP50": m["instances"]["AP50"], "exported": len(keep),
                      "unmatched": len(m["instances"]["unmatched_gt_at_25"])}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    parser.add_argument("--sequences", nargs="+", default=list(SEQUENCES), choices=list(SEQUENCES))
    parser.add_argument("--extra", nargs="*", default=[], metavar="KEY=VALUE", help="overrides added to every run")
    parser.add_argument("--write", action="store_true")
    parser.add_argument("--log", type=Path, help="append each run's scores to this JSON-lines file")
    args = parser.parse_args()
    registry = PluginRegistry()
    register_configs(registry)
    scores: dict[tuple[str, str], list[dict]] = {}
    for sequence in args.sequences:
        for seed in args.seeds:
            with tempfile.TemporaryDirectory() as out:
                run_pipeline(registry, ["gaussians=none", f"segmenter.seed={seed}", *SEQUENCES[sequence], *args.extra], out)
                cfg = OmegaConf.load(Path(out) / "config.yaml")
                gt = registry.build("dataset", cfg.dataset).ground_truth()
                encoder = build_encoder(load_instance_map(out), registry)
                per_rule = rule_metrics(Path(out), gt, encoder.encode, list(cfg.eval.semantic_exclude), cfg.eval.label_transfer_k)
            for rule, values in per_rule.items():
                scores.setdefault((sequence, rule), []).append(values)
            print(sequence, seed, json.dumps(per_rule), flush=True)
            if args.log:
                with args.log.open("a") as log:
                    log.write(json.dumps({"sequence": sequence, "seed": seed, "extra": args.extra, "rules": per_rule}) + "\n")
    lines = ["| sequence | export rule | mean mIoU | mean AP@50 | GT objects unmatched at IoU 0.25 (mean; per seed) | exported instances (mean) |",
             "|---|---|---|---|---|---|"]
    for (sequence, rule), rows in scores.items():
        mean = lambda key: statistics.mean(r[key] for r in rows)
        lines.append(f"| {sequence} | {rule} | {100 * mean('mIoU'):.1f} | {100 * mean('AP50'):.1f} | "
                     f"{mean('unmatched'):.1f}; {' / '.join(str(r['unmatched']) for r in rows)} | {mean('exported'):.1f} |")
    body = "\n".join([f"Front-end noise seeds (`segmenter.seed`) {args.seeds}; extra overrides {args.extra or 'none'}; "
                      f"{machine()}, commit {commit()}.", "", *lines])
    print(body)
    if args.write:
        write_section("bench_export", "Instance export: fixed count vs visibility-normalised", body)


if __name__ == "__main__":
    main()
