"""``omnimap ask`` against the synthetic room's ground truth: viewpoints, colours, distances, counts.

    .venv/bin/python benchmarks/bench_ask.py [--seeds 0 1 2] [--extra key=value ...] [--write]

Maps the room per seed (320x240, 100 frames, oracle masks; the mesh's colours are what the views
show unless ``--extra gaussians=incremental`` ...), then for every exported instance of a
foreground class: the view ``ask`` chooses, checked with the GT depth there (the share of the
object's voxels in the image with nothing else in front; and with self-occlusion, against the best
candidate by the same test); ``map_facts``' colour against the GT colour of the object's seen
surface (largest channel error; names equal where the GT colour is 0.05 clear of a border between
two names); "how far is the X from the Y" for every pair of foreground classes against the
closest distance between the two GT instances' seen surfaces; "how many Xs" per class.
``--write`` replaces RESULTS.md's "Applications: ask" section.
"""

from __future__ import annotations

import argparse
import itertools
import time

import numpy as np
from results import commit, machine, run_pipeline, write_section
from scipy.spatial import cKDTree

from omnimap_core.config import register_configs
from omnimap_core.registry import PluginRegistry

BASE = ["experiment=clean_masks", "fusion.cadence=frames", "fusion.instance_skip=1", "eval.enabled=false", "gaussians=none"]
FOREGROUND = ("table", "chair", "cabinet", "ball", "lamp", "box")


def score(directory, work, source, registry) -> dict:
    from omnimap_apps.ask import MapFacts, MapView, ask, candidate_views
    from omnimap_apps.objects import SavedMap, match_ground_truth
    from omnimap_apps.render import load_camera
    from omnimap_apps.viewpoints import rank_viewpoints
    from omnimap_core.colours import colour_distances, colour_name

    truth = source.ground_truth()
    saved = SavedMap(directory, registry)
    K, width, height = load_camera(saved.directory)
    view = MapView(saved, registry)
    facts = MapFacts(saved, splats=view.splats)
    up, tolerance = saved.up_axis(), 2 * saved.voxel_size
    rows, times = [], []
    matches = [(obj, gt, truth.class_names[cls]) for obj, gt, cls in match_ground_truth(saved, truth)]
    for obj, gt, name in matches:
        if name not in FOREGROUND:
            continue
        started = time.perf_counter()
        ranked = rank_viewpoints(obj.voxels, candidate_views(saved, obj, up, K, width, height), view.depth, K, width, height,
                                 saved.voxel_size)
        times.append(time.perf_counter() - started)
        chosen = ranked[0].T_world_cam
        best = max(source.unoccluded(obj.voxels, c.T_world_cam, tolerance).mean() for c in ranked)
        facts._found[f"#{obj.instance}"] = obj
        rgb, reference = facts.colour(f"#{obj.instance}"), source.mean_surface_colour(gt)
        gaps = sorted(colour_distances(reference).values())
        rows.append({"name": name, "unoccluded": source.unoccluded(obj.voxels, chosen, tolerance, gt).mean(),
                     "short_of_best": best - source.unoccluded(obj.voxels, chosen, tolerance).mean(),
                     "colour_error": np.abs(rgb - reference).max(), "clear": gaps[1] - gaps[0] > 0.05,
                     "named_alike": colour_name(rgb) == colour_name(reference), "source": ranked[0].source})
    gt_of = {obj.instance: gt for obj, gt, _ in matches}
    distance_errors = []
    for first, second in itertools.combinations(FOREGROUND, 2):
        result = ask(directory, f"how far is the {first} from the {second}", work / f"ask-{first}-{second}", registry=registry)
        a, b = (source.seen_surface(gt_of[facts.find(text).instance])[0] for text in (first, second))
        distance_errors.append(result["evidence"]["surface_distance_m"] - cKDTree(b).query(a)[0].min())
    class_of = {name: i for i, name in truth.class_names.items()}
    counts = {name: (facts.count(name + "s"), len(np.unique(truth.point_instance_ids[truth.point_class_ids == class_of[name]])))
              for name in FOREGROUND}
    return {"rows": rows, "distance_errors": np.array(distance_errors), "counts": counts, "seconds": float(np.median(times))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", nargs="*", type=int, default=[0, 1, 2])
    parser.add_argument("--extra", nargs="*", default=[], metavar="KEY=VALUE")
    parser.add_argument("--write", action="store_true")
    args = parser.parse_args()
    from pathlib import Path
    import tempfile

    from omnimap_plugins.datasets.synthetic import SyntheticConfig, SyntheticSource

    registry = PluginRegistry()
    register_configs(registry)
    lines = [f"Inputs: {' '.join([*BASE, *args.extra])} (oracle masks and captions); commit {commit()}, {machine()}.", "",
             "| seed | objects | unoccluded (min / median) | short of the best view (max) | colour error (max channel) "
             "| colours named alike (clear / all) | distance error, cm (median / max, 15 pairs) | counts right | view choice, s |",
             "|---|---|---|---|---|---|---|---|---|"]
    for seed in args.seeds:
        with tempfile.TemporaryDirectory() as out:
            run_pipeline(registry, [*BASE, f"dataset.seed={seed}", *args.extra], Path(out) / "map")
            result = score(Path(out) / "map", Path(out), SyntheticSource(SyntheticConfig(seed=seed)), registry)
        rows = result["rows"]
        unoccluded = np.array([r["unoccluded"] for r in rows])
        clear = [r for r in rows if r["clear"]]
        errors = np.abs(result["distance_errors"]) * 100
        right = sum(found == expected for found, expected in result["counts"].values())
        lines.append(f"| {seed} | {len(rows)} | {unoccluded.min():.2f} / {np.median(unoccluded):.2f} | "
                     f"{max(r['short_of_best'] for r in rows):.2f} | {max(r['colour_error'] for r in rows):.3f} | "
                     f"{sum(r['named_alike'] for r in clear)} / {len(clear)} ({sum(r['named_alike'] for r in rows)} / {len(rows)}) | "
                     f"{np.median(errors):.1f} / {errors.max():.1f} | {right} / {len(result['counts'])} | {result['seconds']:.2f} |")
        print(lines[-1], {k: v for k, v in result["counts"].items() if v[0] != v[1]}, flush=True)
    body = "\n".join(lines)
    print(body)
    if args.write:
        write_section("bench_ask", "Applications: ask", body + "\n")


if __name__ == "__main__":
    main()
