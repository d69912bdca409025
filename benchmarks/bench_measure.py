"""``omnimap measure`` against the synthetic room's ground truth, and the text-match threshold.

    .venv/bin/python benchmarks/bench_measure.py [--extra key=value ...] [--label NAME] [--write]

Maps the room (320x240, 100 frames, oracle masks; ``--extra`` adds overrides, e.g.
``gaussians=none`` or the sensor effects' dataset keys; ``experiment=sensor_effects`` would also
replace the oracle masks with realistic ones, as the last experiment wins), then measures every exported instance of
a foreground class and compares its sizes (horizontal sides, larger first, then the height) and
box centre with the smallest z-up box around its GT surface that an input camera saw (sampled
densely: ``object_rows``; ``objects.brute_force_box_sides``; the GT instance is the one most of its surface points lie on). Also: the cosine similarity of the
encoder between the room's class names and paraphrases / unrelated words, which
``objects.MIN_SIMILARITY`` must separate. ``--write`` appends the run's rows to RESULTS.md's
"Applications: measure" section (rows of earlier runs are kept).
"""

from __future__ import annotations

import argparse
import re

import numpy as np
from results import HERE, commit, machine

from omnimap_core.config import register_configs
from omnimap_core.registry import PluginRegistry

BASE = ["experiment=clean_masks", "fusion.cadence=frames", "fusion.instance_skip=1", "eval.enabled=false"]
WORDS = {"paraphrases": ["the red chair", "a wooden table", "orange ball", "small box", "tall lamp"],
         "unrelated": ["banana", "car", "river", "guitar", "sky"]}


def object_rows(directory, truth, dataset) -> list[dict]:
    """One row per exported foreground instance: its measured sides and box centre against the
    smallest z-up box around its GT surface that an input camera saw, sampled at 10000 points per
    m² (``dataset.seen_surface``): the GT's 1000 per m² leave each end of a side up to a sample
    spacing (3 cm) short, which a mesh at 1 cm resolves."""
    from omnimap_apps.measure import measure_object
    from omnimap_apps.objects import SavedMap, brute_force_box_sides, match_ground_truth

    saved = SavedMap(directory)
    up = saved.up_axis()
    floor = saved.floor_height(up)
    rows = []
    for obj, gt, gt_class_id in match_ground_truth(saved, truth):
        gt_class = truth.class_names[gt_class_id]
        if gt_class in ("wall", "floor", "ceiling"):
            continue
        sides, centre = brute_force_box_sides(dataset.seen_surface(gt)[0])
        measured = measure_object(saved, obj, up, floor)
        rows.append({"gt_instance": gt, "class": gt_class, "caption": max(obj.captions, key=obj.captions.get),
                     "error_cm": 100 * (np.array(measured["dimensions_m"]) - sides),
                     "centre_error_cm": 100 * float(np.linalg.norm(np.array(measured["obb"]["center"][:2]) - centre[:2]))})
    return rows


def similarity_lines(directory) -> list[str]:
    from omnimap_apps.query import build_encoder, load_instance_map

    encoder = build_encoder(load_instance_map(directory))
    names = ["wall", "floor", "ceiling", "table", "chair", "cabinet", "ball", "lamp", "box"]
    unit = lambda e: e / np.linalg.norm(e, axis=1, keepdims=True)
    classes = unit(encoder.encode(names))
    between = classes @ classes.T
    np.fill_diagonal(between, -1)
    i, j = np.unravel_index(np.argmax(between), between.shape)
    lines = [f"Text match threshold (`objects.MIN_SIMILARITY` = 0.5), cosine similarity of the map's encoder: "
             f"between two different class names at most {between.max():.2f} ({names[i]} / {names[j]})"]
    for kind, words in WORDS.items():
        best = (unit(encoder.encode(words)) @ classes.T).max(axis=1)
        lines.append(f"; {kind}, best class: " + ", ".join(f"'{w}' {s:.2f}" for w, s in zip(words, best)))
    return ["".join(lines) + "."]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--extra", nargs="*", default=[], metavar="KEY=VALUE")
    parser.add_argument("--label", default=None)
    parser.add_argument("--write", action="store_true")
    args = parser.parse_args()
    import tempfile

    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    from omnimap_apps.run import MappingPipeline

    registry = PluginRegistry()
    register_configs(registry)
    overrides = [*BASE, *args.extra]
    GlobalHydra.instance().clear()
    with initialize_config_module(config_module="omnimap_configs", version_base="1.3"):
        cfg = compose(config_name="config", overrides=[*overrides, "mapping.progress_bar=false"])
    with tempfile.TemporaryDirectory() as out:
        pipeline = MappingPipeline(cfg, registry)
        pipeline.run(out)
        truth = pipeline.dataset.ground_truth()
        rows = object_rows(out, truth, pipeline.dataset)
        similarity = similarity_lines(out)
    label = args.label or " ".join(overrides)
    errors = np.array([r["error_cm"] for r in rows])
    lines = [f"**{label}** (commit {commit()}, {machine()}): error of the measured sides against the smallest "
             "z-up box around the GT surface the cameras saw, cm (long side, short side, height); box centre error horizontally, cm", "",
             "| GT instance | class | caption | long | short | height | centre |", "|---|---|---|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: (r["class"], r["gt_instance"])):
        e = r["error_cm"]
        lines.append(f"| {r['gt_instance']} | {r['class']} | {r['caption']} | {e[0]:+.1f} | {e[1]:+.1f} | {e[2]:+.1f} | {r['centre_error_cm']:.1f} |")
    lines += ["", f"Largest |side error| {np.abs(errors).max():.1f} cm; objects within 3 cm on every side: "
              f"{int((np.abs(errors) <= 3).all(axis=1).sum())} of {len(rows)}; within 5 cm: {int((np.abs(errors) <= 5).all(axis=1).sum())}.", ""]
    body = "\n".join(lines + similarity)
    print(body)
    if args.write:
        path = HERE / "RESULTS.md"
        text = path.read_text()
        block = re.search(r"<!-- bench_measure:begin -->\n(.*?)<!-- bench_measure:end -->", text, re.S)
        kept = block.group(1) if block else ""
        new = f"<!-- bench_measure:begin -->\n{kept}{body}\n\n<!-- bench_measure:end -->"
        text = text.replace(block.group(0), new) if block else text + f"\n## Applications: measure\n\n`benchmarks/bench_measure.py --write`.\n\n{new}\n"
        path.write_text(text)


if __name__ == "__main__":
    main()
