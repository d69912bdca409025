"""Per-view cost against the map's size: the same visible Gaussians in maps of 1x, 4x and 20x them.

    .venv/bin/python benchmarks/bench_scaling.py [--copies 1 4 20] [--write]

The Gaussians of the synthetic room (the README's main job's seeding, 100 frames at 320x240:
one Gaussian per surface voxel, untrained) are the visible set; the bigger maps add copies of
the room 20 m apart straight below it (floors of a building none of the views sees: every
view composites the same Gaussians in every map, checked). One optimiser iteration as the
mapping runs it (20 of the room's keyframes, losses summed, one Adam step) is timed without
visible-set culling (``gaussians.cull_cell_size``), with it, and with it and Adam stepping only
the Gaussians the views show (``gaussians.adam_rows=visible``, the mapping's default: no O(N)
step), and one iteration over 1 view, as the final refinement runs them, with the same rows
stepped (the refinement's default, ``post_adam_rows=all``, is the ``all`` rows: an O(N) step
paid per view). Medians of
``--repeats`` after a warm-up iteration; the ratio is each map's time over the 1x map's in the
same run.
"""

from __future__ import annotations

import argparse
import statistics

import torch
from omnimap_apps.bench import median_ms

from omnimap_core.config import register_configs
from omnimap_core.gaussians.projection import project_gaussians
from omnimap_core.interfaces import Gaussians
from omnimap_core.mapper import Mapper
from omnimap_core.registry import PluginRegistry
from results import commit, machine, write_section

FLOOR_SPACING_M = 20.0
SEEDING_ONLY = ["dataset.num_frames=100", "gaussians.warmup_iters=0", "gaussians.frame_iters=0", "gaussians.post_iters=0",
                "segmenter=none", "encoder=none", "detector=none", "eval.enabled=false"]


def seeded_room(registry: PluginRegistry):
    """(the mapper's Gaussian optimiser after seeding the room, its first 20 keyframe views)."""
    from omnimap_apps.run import MappingPipeline
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    GlobalHydra.instance().clear()
    with initialize_config_module(config_module="omnimap_configs", version_base="1.3"):
        cfg = compose(config_name="config", overrides=SEEDING_ONLY)
    pipeline = MappingPipeline(cfg, registry)
    mapper: Mapper = pipeline.mapper
    for frame in pipeline.dataset.frames_from(0):
        mapper.integrate(frame)
    optimiser = mapper.gaussians
    views = [optimiser.views[i] for i in list(optimiser.views)[:20]]
    return optimiser, views


def building(optimiser, copies: int) -> dict[str, torch.Tensor]:
    """The room's parameters and ``copies - 1`` copies of them, each a floor further down."""
    room = {name: param.detach() for name, param in optimiser.params.items()}
    floors = []
    for k in range(copies):
        floor = dict(room)
        floor["means"] = room["means"] - torch.tensor([0.0, 0.0, FLOOR_SPACING_M * k])
        floors.append(floor)
    return {name: torch.cat([f[name] for f in floors]) for name in room}


def composited(params: dict[str, torch.Tensor], view) -> int:
    g = Gaussians(params["means"], params["quats"], params["log_scales"], params["opacity_logits"],
                  torch.cat([params["sh_dc"], params["sh_rest"]], 1))
    with torch.no_grad():
        return int((project_gaussians(g, view.camera).radii > 0).sum())


def optimiser_with(template, params: dict[str, torch.Tensor], cull_cell_size, adam_rows: str):
    """A fresh optimiser of the template's class and settings (culling and Adam's rows as asked)
    holding ``params``."""
    from dataclasses import replace

    fresh = type(template)(replace(template.config, cull_cell_size=cull_cell_size, adam_rows=adam_rows))
    fresh.bind(template.rasterizer, template.camera)
    fresh._replace_parameters(lambda name, old, state: params[name].clone())
    if fresh.cells is not None:
        fresh.cells.append(fresh.params["means"])
    return fresh


def warm_median_ms(function, repeats: int) -> float:
    function()
    return median_ms(function, repeats)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--copies", type=int, nargs="+", default=[1, 4, 20])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--write", action="store_true")
    args = parser.parse_args()
    registry = PluginRegistry()
    register_configs(registry)
    room, views = seeded_room(registry)
    cell_size = room.config.cull_cell_size
    visible = [composited(room.params, view) for view in views]
    rows = ["| map Gaussians | composited per view (mean) | culling | Adam's rows | ms per view, 20-view iteration "
            "| ratio to 1x | ms, 1-view iteration | ratio to 1x |", "|---|---|---|---|---|---|---|---|"]
    first: dict = {}
    for copies in args.copies:
        params = building(room, copies)
        check = [composited(params, view) for view in views[::5]]
        if check != visible[::5]:
            raise SystemExit(f"{copies} floors: the views composite {check} Gaussians, the room alone {visible[::5]}")
        for cull, adam_rows in ((None, "all"), (cell_size, "all"), (cell_size, "visible")):
            optimiser = optimiser_with(room, params, cull, adam_rows)
            mapping = warm_median_ms(lambda: optimiser._iterate(views, adam_rows), args.repeats) / len(views)
            refinement = warm_median_ms(lambda: optimiser._iterate(views[:1], adam_rows), args.repeats)
            base = first.setdefault((cull, adam_rows), (mapping, refinement))
            label = f"cells of {cull} m" if cull else "none"
            rows.append(f"| {len(params['means']):,} | {statistics.mean(visible):,.0f} | {label} | {adam_rows} | {mapping:.1f} | "
                        f"{mapping / base[0]:.2f} | {refinement:.1f} | {refinement / base[1]:.2f} |")
            print(rows[-1], flush=True)
    section = (f"Machine: {machine()}. Commit: {commit()}. The synthetic room's seeded Gaussians (100 frames, 320x240, "
               f"untrained), its first {len(views)} keyframes as the views, rasterizer {type(room.rasterizer).__name__}, "
               f"camera model {type(room.camera).__name__}; bigger maps add copies of the room {FLOOR_SPACING_M:.0f} m below "
               f"it, which no view sees; medians of {args.repeats}.\n\n" + "\n".join(rows))
    print(section)
    if args.write:
        write_section("bench_scaling", "Per-view cost against the map's size (visible-set culling)", section)


if __name__ == "__main__":
    main()
