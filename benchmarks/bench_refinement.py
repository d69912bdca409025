"""Choosing the final refinement by views it never trains on.

    .venv/bin/python benchmarks/bench_refinement.py --post-views 1 [--renders 0 1000 2000 4000 8000]
        [--extra key=value ...] [--out FILE.json]

Maps ``experiment=sensor_effects`` (default: ``dataset.seed=1``, the selection seed, not one
of those the results are reported on) with every 10th frame withheld (``mapping.holdout_every=10``)
and no refinement, then refines in steps of ``post_views`` random keyframes an iteration and,
after every budget of rendered views in ``--renders``, scores the raw renders on the withheld
frames (all pixels) and on the scene's clean novel views (observed pixels). One process per
schedule: run the schedules side by side with one thread each.
"""

from __future__ import annotations

import argparse
import json
import time

import torch
from results import commit, machine

from omnimap_core.config import register_configs
from omnimap_core.gaussians.evaluation import ReferenceView, novel_reference, render_quality
from omnimap_core.registry import PluginRegistry


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--post-views", type=int, required=True)
    parser.add_argument("--renders", type=int, nargs="+", default=[0, 1000, 2000, 4000, 8000])
    parser.add_argument("--extra", nargs="*", default=[], metavar="KEY=VALUE")
    parser.add_argument("--out")
    args = parser.parse_args()

    import tempfile

    from hydra import compose, initialize_config_module

    from omnimap_core.gaussians.evaluation import is_withheld
    from omnimap_apps.run import MappingPipeline

    registry = PluginRegistry()
    register_configs(registry)
    overrides = ["experiment=sensor_effects", "dataset.seed=1", "mapping.holdout_every=10", "segmenter=none", "encoder=none",
                 "camera=blur_exposure", *args.extra, "gaussians.post_iters=0", "mapping.progress_bar=false"]
    with initialize_config_module(config_module="omnimap_configs", version_base="1.3"):
        cfg = compose(config_name="config", overrides=overrides)
    pipeline = MappingPipeline(cfg, registry)
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as out:
        pipeline.run(out)
    mapping_seconds = time.perf_counter() - start
    every = int(cfg.mapping.holdout_every)
    heldout = [ReferenceView(f"frame_{f.index}", f.K, f.T_world_cam, f.rgb, f.depth)
               for position, f in enumerate(pipeline.dataset) if is_withheld(position, every)]
    novel = [novel_reference(f"novel_{i}", v) for i, v in enumerate(pipeline.dataset.ground_truth().novel_views)]
    optimizer = pipeline.mapper.gaussians
    optimizer.config.post_views = args.post_views
    rows, done = [], 0
    for budget in args.renders:
        optimizer.config.post_iters = max(0, (budget - done) // args.post_views)
        refine_start = time.perf_counter()
        optimizer.finish()
        done += optimizer.config.post_iters * args.post_views
        splats = optimizer.gaussians()
        background = torch.zeros(3)
        scores = {split: render_quality(optimizer.rasterizer, splats, views, background)
                  for split, views in (("heldout", heldout), ("novel", novel))}
        rows.append({"renders": done, "iterations": done // args.post_views, "refine_seconds": time.perf_counter() - refine_start,
                     **{f"{split}_{key}": scores[split][key] for split in scores for key in ("psnr", "ssim", "depth_l1_cm")}})
        print(json.dumps(rows[-1]), flush=True)
    result = {"post_views": args.post_views, "overrides": overrides, "mapping_seconds": mapping_seconds,
              "machine": machine(), "commit": commit(), "rows": rows}
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
