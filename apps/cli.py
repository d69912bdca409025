"""The ``omnimap`` command: ``omnimap <command> [key=value ...]``.

Commands:
    run       map a dataset (Hydra app: overrides, ``-m`` multirun, ``--cfg job``, ``--help``)
    plugins   list every stage's implementations and the distribution each comes from; with
              overrides, mark the ones the composed config selects
    eval      evaluate a saved map against its dataset's GT: omnimap eval map=DIR [key=value ...]
              (mesh accuracy / completion / F-score; zero-shot segmentation; rendering PSNR / SSIM /
              depth L1, LPIPS with eval.lpips_weights=PATH; frames/s, model size) -> DIR/metrics.json
    query     query a map directory:
                omnimap query map=DIR text="red chair" [top_k=5]     -> JSON, best match first
                omnimap query map=DIR labels=[chair,table] out=FILE.ply
                    -> every map point labelled with its best-matching label (-1: none)
    measure   an object's size and place, or the distance between two objects (metres, map frame):
                omnimap measure map=DIR object="table" [up=[0,0,1]] [min_similarity=0.5]
                omnimap measure map=DIR from="ball" to="lamp"
                    -> JSON: dimensions_m, obb, centroid, height_above_floor_m, footprint_m2
                       (+ centroid_distance_m, surface_distance_m)
    ask       a question about an object, answered from the view that shows it best:
                omnimap ask map=DIR question="what colour is the chair" out=DIR [object="chair"]
                    [vqa=map_facts|none|<plugin> vqa.<param>=...] [min_confidence=0.5] [max_views=3]
                    -> OUT/view.png, view_depth.png (mm), answer.json {question, object, viewpoint,
                       visible_fraction, answer, evidence}
    grasp     a parallel-gripper grasp of an object, and where to put it down (map frame, metres):
                omnimap grasp map=DIR object="box" [place_on="table"] [approach=top|side] [max_width=0.08]
                    -> JSON: grasp.{position, approach, closing_axis, width_m}, place.{position, surface_normal}
    navmap    an occupancy grid for ROS map_server / Nav2 (obstacles between the floor and robot_height):
                omnimap navmap map=DIR out=DIR [resolution=0.05] [robot_height=1.0] [robot_radius=0.2]
                    [floor_clearance=0.05] [up=[0,0,1]]  -> OUT/map.pgm, map.yaml, navmap.json
    navigate  a collision-free path to an object on that grid:
                omnimap navigate map=DIR start=[x,y] goal="table" out=DIR [the navmap options]
                    -> OUT/path.json, path.png (+ the navmap files)
    edit      change one object of a Gaussian map, into a new map directory:
                omnimap edit map=DIR object="chair" op=recolor|remove|duplicate|move [color=[r,g,b]]
                    [offset=[x,y,z]] [yaw_deg=0] [distance=VOXEL] out=NEWDIR  -> NEWDIR (+ edit.json)
    render    render a saved Gaussian map from poses (ScanNet pose/ dir, NICE-SLAM traj.txt or TUM file):
                omnimap render map=DIR poses=P out=OUT [depth=true] [normal=true] [instance=true]
                    [video=true] [fps=10] [width=W height=H] [fx= fy= cx= cy=] [rasterizer=auto]
                    [overwrite=true: replace a non-empty OUT]
                    -> OUT/rgb/<name>.png (+ depth/ mm, normal/, instance/ PNGs, video.mp4); JSON summary
    export    a saved map in other tools' layouts, into a new directory:
                omnimap export map=DIR format=inria|nerfstudio|colmap out=DIR
                    -> inria: cameras.json, point_cloud/iteration_N/point_cloud.ply, cfg_args, images/;
                       nerfstudio: transforms.json, images/, depths/ (mm), sparse_pc.ply;
                       colmap: sparse/0/{cameras,images,points3D}.txt, images/
    bench     time components and the pipeline:
                omnimap bench rasterizer [sizes=20000x160x120,100000x320x240] [repeats=5]
                    -> Markdown table of forward and forward+backward ms of every available rasterizer
                omnimap bench mapping [frames=5] [prefix=60] [overrides=[dataset.width=160,...]]
                    -> frames/s of the main job's pipeline after `prefix` frames, default paths vs the
                       torch reference on the same frames; last line `speedup vs torch reference: X`
    report    tables and plots of a sweep (Hydra multirun directory) or of several run directories:
                omnimap report DIR [DIR ...] [out=DIR]
                    -> report.csv, report.md, metrics_vs_<parameter>.png, time_per_frame.png
"""

from __future__ import annotations

import json
import logging
import math
import os
import sys
from pathlib import Path

import hydra
import yaml
from hydra import compose, initialize_config_module
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig, OmegaConf

from omnimap_core.config import register_configs
from omnimap_core.interfaces.errors import ConfigError, OmniMapError
from omnimap_core.registry import DISABLED, STAGES, PluginRegistry

from . import rundir
from .evaluate import objective_value
from .run import MappingPipeline
from .rundir import check_output_dir, publish, staging_dir, warn_if_unfinished

log = logging.getLogger("omnimap")

CONFIG_MODULE = "omnimap_configs"
USAGE = __doc__.split("\n", 2)[2]


#: (staging directory, output_dir) when a run replaces the map in its output_dir: Hydra writes its
#: log and .hydra/ into the staging directory too, and the whole of it replaces output_dir at the end
_staged: tuple[Path, Path] | None = None


#: whether Hydra composed a run config (a failed composition never reaches run_app)
_composed = False


@hydra.main(config_path=f"pkg://{CONFIG_MODULE}", config_name="config", version_base="1.3")
def run_app(cfg: DictConfig) -> float | None:
    """One run; returns ``eval.objective``'s value (what an optimising sweeper minimises or maximises)."""
    global _composed
    _composed = True
    limit_threads_per_job(cfg)
    try:
        if cfg.eval.objective and not cfg.eval.enabled:
            raise ConfigError(f"eval.objective={cfg.eval.objective} needs the evaluation: eval.enabled=true")
        pipeline = MappingPipeline(cfg)
        if cfg.resume:
            result = pipeline.run(cfg.resume, resume=True)
        elif _staged is not None:
            result = pipeline.run(_staged[0])
            publish(*_staged)
        else:
            result = pipeline.run(cfg.output_dir or HydraConfig.get().runtime.output_dir, overwrite=cfg.overwrite)
        if cfg.eval.objective:
            value = objective_value(result.metrics, cfg.eval.objective)
            log.info("objective %s = %.6g", cfg.eval.objective, value)
            if not math.isfinite(value):
                if HydraConfig.get().mode != RunMode.MULTIRUN:
                    raise ConfigError(f"eval.objective={cfg.eval.objective} is {value}")
                log.warning("objective %s is %s: the sweeper counts this trial as failed", cfg.eval.objective, value)
                return float("nan")  # Optuna marks a NaN trial failed and goes on with the study
            return value
        return None
    except OmniMapError as exc:
        log.error("%s", exc)
        raise SystemExit(1) from None
    except OSError as exc:  # a full disk, a directory that cannot be written
        log.error("run: %s", exc)
        raise SystemExit(1) from None
    except KeyboardInterrupt:
        log.error("interrupted (Ctrl-C); run.json records how far the run got")
        raise SystemExit(130) from None


def limit_threads_per_job(cfg: DictConfig) -> None:
    """In a multirun whose launcher runs jobs in parallel (``n_jobs``), give each job at most its
    share of the cores, so that the jobs' thread pools do not oversubscribe the machine."""
    hydra_cfg = HydraConfig.get()
    n_jobs = OmegaConf.select(hydra_cfg, "launcher.n_jobs")
    if hydra_cfg.mode != RunMode.MULTIRUN or not isinstance(n_jobs, int) or n_jobs == 1:
        return
    cores = len(os.sched_getaffinity(0))
    parallel = max(1, cores + 1 + n_jobs) if n_jobs < 0 else n_jobs  # joblib: -1 = one job per core
    share = max(1, cores // parallel)
    if cfg.mapping.num_threads > share:
        log.info("multirun: %d parallel jobs on %d cores: mapping.num_threads %d -> %d", parallel, cores, cfg.mapping.num_threads, share)
        cfg.mapping.num_threads = share


def _override_value(overrides: list[str], key: str) -> str | None:
    values = [o.split("=", 1)[1] for o in overrides if o.split("=", 1)[0].lstrip("+~") == key and "=" in o]
    return values[-1] if values else None


def resume_overrides(overrides: list[str]) -> list[str]:
    """``resume=DIR``: the saved run's own overrides (``DIR/.hydra/overrides.yaml``), then the ones
    given now (e.g. ``mapping.num_threads=1``), with Hydra's files in DIR."""
    directory = Path(_override_value(overrides, "resume"))
    if "-m" in overrides or "--multirun" in overrides:
        raise ConfigError("resume: continues one run; it cannot be part of a multirun")
    saved_path = directory / ".hydra" / "overrides.yaml"
    if not saved_path.is_file():
        raise ConfigError(f"resume: {saved_path} is missing (resume=DIR takes the directory of an `omnimap run`)")
    try:
        saved = yaml.safe_load(saved_path.read_text()) or []
    except yaml.YAMLError as exc:
        raise ConfigError(f"resume: {saved_path} is not readable YAML ({exc})") from None
    if not isinstance(saved, list) or not all(isinstance(o, str) for o in saved):
        raise ConfigError(f"resume: {saved_path} is not a list of overrides")
    dropped = ("output_dir", "overwrite", "resume", "hydra.run.dir")
    given = [o for o in overrides if o.split("=", 1)[0].lstrip("+~") not in dropped]
    ignored = [o for o in overrides if o.split("=", 1)[0].lstrip("+~") in ("output_dir", "overwrite", "hydra.run.dir")]
    if ignored:
        raise ConfigError(f"resume: continues the run in {directory} itself; {', '.join(ignored)} cannot go with it")
    kept = [o for o in saved if o.split("=", 1)[0].lstrip("+~") not in dropped]
    # hydra.output_subdir=null: DIR/.hydra keeps the original run's record (a refused resume must not rewrite it)
    return [*kept, *given, f"resume={directory}", f"hydra.run.dir={directory}", "hydra.output_subdir=null"]


def route_output_dir(overrides: list[str]) -> list[str]:
    """Send Hydra's own files (log, .hydra/) to ``output_dir`` too when the user names one; where
    the directory holds a map to be replaced (``overwrite=true``), to a staging sibling instead."""
    global _staged
    _staged = None
    if _override_value(overrides, "resume") not in (None, "null", ""):
        return resume_overrides(overrides)
    given = _override_value(overrides, "output_dir")
    if given in (None, "null", ""):
        return overrides
    if "-m" in overrides or "--multirun" in overrides:
        raise ConfigError("output_dir: every job of a multirun needs its own directory; set hydra.sweep.dir instead")
    if _override_value(overrides, "hydra.run.dir") is not None:
        return overrides
    target = Path(given)
    run_dir = target
    try:
        overwrite = yaml.safe_load(_override_value(overrides, "overwrite") or "false")
    except yaml.YAMLError:
        raise ConfigError(f"overwrite: true or false, got {_override_value(overrides, 'overwrite')!r}") from None
    if check_output_dir(target, overwrite is True):
        run_dir = staging_dir(target)
        _staged = (run_dir, target)
    return [*overrides, f"hydra.run.dir={run_dir}"]


def plugins_command(overrides: list[str]) -> int:
    registry = PluginRegistry()
    register_configs(registry)
    selected = {}
    if overrides:
        with initialize_config_module(config_module=CONFIG_MODULE, version_base="1.3"):
            cfg = compose(config_name="config", overrides=overrides)
        selected = {stage: OmegaConf.select(cfg, info.selected_by or f"{stage}.name") for stage, info in STAGES.items()}
    for stage, info in STAGES.items():
        how = f", chosen by {info.selected_by}" if info.selected_by else ", optional" if info.optional else ""
        print(f"{stage} ({info.interface.__name__}{how}):")
        rows = sorted(registry.available(stage).items())
        if info.optional and info.top_level:
            print(f"  {'*' if selected.get(stage) == DISABLED else ' '} {DISABLED:<14} stage switched off")
        for name, plugin in rows:
            mark = "*" if selected.get(stage) == name else " "
            print(f"  {mark} {name:<14} {plugin.spec.description}  [{plugin.distribution}]")
    return 0


def eval_command(args: list[str]) -> int:
    from .evaluate import evaluate_map, format_table

    maps = [a.split("=", 1)[1] for a in args if a.startswith("map=")]
    if len(maps) != 1:
        raise ConfigError("eval: give exactly one map=DIR (an `omnimap run` output directory)")
    metrics = evaluate_map(maps[0], [a for a in args if not a.startswith("map=")])
    print(format_table(metrics))
    return 0


def query_command(args: list[str]) -> int:
    from .query import build_encoder, label_points, load_instance_map, rank_by_text, write_labelled_points

    options = parse_options("query", args, literal=("text", "labels", "map", "out"), known={"map", "text", "top_k", "labels", "out"})
    if "map" not in options or ("text" in options) == ("labels" in options):
        raise ConfigError("query: give map=DIR and either text=\"...\" or labels=[a,b,...] out=FILE.ply")
    top_k = options.get("top_k")
    if top_k is not None and (isinstance(top_k, bool) or not isinstance(top_k, int) or top_k < 1):
        raise ConfigError(f"query: top_k must be a positive integer, got {top_k!r}")
    if "text" in options and not options["text"].strip():
        raise ConfigError('query: text= is empty; give the words to search for, e.g. text="red chair"')
    labels = None
    if "labels" in options:
        labels = [label.strip() for label in options["labels"].strip().removeprefix("[").removesuffix("]").split(",")]
        if not all(labels):
            raise ConfigError(f"query: labels={options['labels']} has an empty label; give labels=[chair,table,...]")
    warn_if_unfinished(options["map"], "query")
    instances = load_instance_map(options["map"])
    encoder = build_encoder(instances)
    if "text" in options:
        ranked = rank_by_text(instances, encoder.encode([options["text"]])[0], options.get("top_k"))
        print(json.dumps({"query": options["text"], "instances": ranked}, indent=2))
        return 0
    if "out" not in options:
        raise ConfigError("query: labels=[...] needs out=FILE.ply")
    point_labels = label_points(instances, encoder.encode(labels))
    path = write_labelled_points(options["out"], instances, point_labels)
    counts = {label: int((point_labels == i).sum()) for i, label in enumerate(labels)}
    print(json.dumps({"out": str(path), "points": int(len(point_labels)), "labels": counts}, indent=2))
    return 0


def measure_command(args: list[str]) -> int:
    from .measure import measure

    options = parse_options("measure", args, literal=("map", "object", "from", "to"),
                            known={"map", "object", "from", "to", "up", "min_similarity"})
    one, two = "object" in options, ("from" in options, "to" in options)
    if "map" not in options or one == any(two) or (any(two) and not all(two)):
        raise ConfigError('measure: give map=DIR and either object="..." or from="..." to="..."')
    for key in ("object", "from", "to"):
        if key in options and not options[key].strip():
            raise ConfigError(f'measure: {key}= is empty; give the words to search for, e.g. {key}="table"')
    threshold = options.get("min_similarity")
    if threshold is not None and (isinstance(threshold, bool) or not isinstance(threshold, (int, float)) or not -1 <= threshold <= 1):
        raise ConfigError(f"measure: min_similarity must be a number in [-1, 1], got {threshold!r}")
    warn_if_unfinished(options["map"], "measure")
    result = measure(options["map"], options.get("object"), options.get("from"), options.get("to"),
                     up=options.get("up"), min_similarity=threshold)
    print(json.dumps(result, indent=2))
    return 0


def grasp_command(args: list[str]) -> int:
    from .grasp import grasp

    options = parse_options("grasp", args, literal=("map", "object", "place_on", "approach"),
                            known={"map", "object", "place_on", "approach", "max_width", "up"})
    if "map" not in options or "object" not in options:
        raise ConfigError('grasp: give map=DIR object="..." [place_on="..."]')
    for key in ("object", "place_on"):
        if key in options and not options[key].strip():
            raise ConfigError(f'grasp: {key}= is empty; give the words to search for, e.g. {key}="box"')
    width = options.get("max_width")
    if width is not None and (isinstance(width, bool) or not isinstance(width, (int, float)) or not width > 0):
        raise ConfigError(f"grasp: max_width must be a number > 0 (metres), got {width!r}")
    warn_if_unfinished(options["map"], "grasp")
    print(json.dumps(grasp(options["map"], options["object"], options.get("place_on"), options.get("approach", "top"),
                           width, up=options.get("up")), indent=2))
    return 0


def navigation_command(command: str, args: list[str]) -> int:
    from .navigation import NavOptions, navigate, navmap

    grid_keys = {"resolution", "robot_height", "robot_radius", "floor_clearance"}
    options = parse_options(command, args, literal=("map", "out", "goal"),
                            known={"map", "out", "up", *grid_keys} | ({"start", "goal"} if command == "navigate" else set()))
    required = ["map", "out"] + (["start", "goal"] if command == "navigate" else [])
    missing = [key for key in required if options.get(key) in (None, "")]
    if missing:
        raise ConfigError(f"{command}: missing {', '.join(k + '=' for k in missing)}")
    grid = NavOptions(**{key: options[key] for key in grid_keys if key in options})
    out = options["out"]
    warn_if_unfinished(options["map"], command)
    if command == "navmap":
        result = navmap(options["map"], out, grid, up=options.get("up"))
    else:
        result = navigate(options["map"], options["start"], options["goal"], out, grid, up=options.get("up"))
    print(json.dumps(result, indent=2))
    return 0


def ask_command(args: list[str]) -> int:
    from .ask import MAX_VIEWS, MIN_CONFIDENCE, ask
    from .objects import MIN_SIMILARITY

    plugin_args = [arg for arg in args if arg.startswith("vqa.")]
    options = parse_options("ask", [arg for arg in args if not arg.startswith("vqa.")],
                            literal=("map", "question", "object", "out", "vqa", "rasterizer"),
                            known={"map", "question", "object", "out", "vqa", "rasterizer", "min_confidence", "max_views",
                                   "min_similarity", "up"})
    vqa_options = parse_options("ask", [arg.removeprefix("vqa.") for arg in plugin_args], literal=())
    missing = [key for key in ("map", "question", "out") if not str(options.get(key) or "").strip()]
    if missing:
        raise ConfigError(f'ask: missing {", ".join(k + "=" for k in missing)} (e.g. question="what colour is the chair")')
    if "object" in options and not options["object"].strip():
        raise ConfigError('ask: object= is empty; give the words to search for, e.g. object="chair"')
    for key, low, high in (("min_confidence", 0, 1), ("min_similarity", -1, 1)):
        value = options.get(key)
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float)) or not low <= value <= high):
            raise ConfigError(f"ask: {key} must be a number in [{low}, {high}], got {value!r}")
    views = options.get("max_views", MAX_VIEWS)
    if isinstance(views, bool) or not isinstance(views, int) or views < 1:
        raise ConfigError(f"ask: max_views must be a positive integer, got {views!r}")
    warn_if_unfinished(options["map"], "ask")
    result = ask(options["map"], options["question"], options["out"], object_text=options.get("object"),
                 vqa=options.get("vqa", "map_facts"), vqa_options=vqa_options,
                 min_confidence=options.get("min_confidence", MIN_CONFIDENCE), max_views=views, up=options.get("up"),
                 min_similarity=options.get("min_similarity", MIN_SIMILARITY), rasterizer=options.get("rasterizer", "auto"))
    print(json.dumps(result, indent=2))
    return 0


def edit_command(args: list[str]) -> int:
    from .edit import edit

    options = parse_options("edit", args, literal=("map", "object", "op", "out"),
                            known={"map", "object", "op", "out", "color", "offset", "yaw_deg", "distance", "up"})
    missing = [key for key in ("map", "object", "op", "out") if not str(options.get(key) or "").strip()]
    if missing:
        raise ConfigError(f"edit: missing {', '.join(k + '=' for k in missing)}")
    for key in ("yaw_deg", "distance"):
        value = options.get(key)
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value)
                                  or (key == "distance" and value < 0)):
            raise ConfigError(f"edit: {key} must be a {'number >= 0' if key == 'distance' else 'finite number'}, got {value!r}")
    warn_if_unfinished(options["map"], "edit")
    result = edit(options["map"], options["object"], options["op"], options["out"], color=options.get("color"),
                  offset=options.get("offset"), yaw_deg=float(options.get("yaw_deg") or 0.0), distance=options.get("distance"),
                  up=options.get("up"))
    print(json.dumps(result, indent=2))
    return 0


def export_command(args: list[str]) -> int:
    from .export import FORMATS, export

    options = parse_options("export", args, literal=("map", "format", "out"), known={"map", "format", "out"})
    missing = [key for key in ("map", "format", "out") if not str(options.get(key) or "").strip()]
    if missing:
        raise ConfigError(f"export: missing {', '.join(k + '=' for k in missing)} (format: {'|'.join(FORMATS)})")
    warn_if_unfinished(options["map"], "export")
    print(json.dumps(export(options["map"], options["format"], options["out"]), indent=2))
    return 0


def parse_options(command: str, args: list[str], literal: tuple[str, ...], known: set[str] | None = None) -> dict:
    """``key=value`` arguments: values of ``literal`` keys exactly as typed (text is never YAML:
    ``text=on`` searches for "on", not True); the others typed as YAML scalars. With ``known``,
    any other key is an error listing the options."""
    options = {}
    for arg in args:
        key, equals, value = arg.partition("=")
        if not equals or not key:
            raise ConfigError(f"{command}: expected key=value, got {arg!r}")
        if key in literal:
            options[key] = value
            continue
        try:
            options[key] = yaml.safe_load(value) if value else None
        except yaml.YAMLError as exc:
            raise ConfigError(f"{command}: cannot read {arg!r} ({exc})") from None
    if known is not None and set(options) - known:
        raise ConfigError(f"{command}: unknown option(s) {sorted(set(options) - known)}; options: {', '.join(sorted(known))}")
    return options


def render_command(args: list[str]) -> int:
    from .render import INTRINSIC_KEYS, MODALITIES, read_poses, render_views

    try:
        options = OmegaConf.from_dotlist(args)
    except Exception as exc:
        raise ConfigError(f"render: cannot parse {args} as key=value ({exc})") from exc
    known = ["map", "poses", "out", *MODALITIES, "video", "overwrite", "fps", "rasterizer", *INTRINSIC_KEYS]
    unknown = set(options) - set(known)
    if unknown:
        raise ConfigError(f"render: unknown option(s) {sorted(unknown)}; options: {', '.join(known)}")
    missing = [key for key in ("map", "poses", "out") if options.get(key) in (None, "")]
    if missing:
        raise ConfigError(f"render: give map=DIR poses=FILE_OR_DIR out=DIR (missing: {', '.join(missing)})")
    for flag in (*MODALITIES, "video", "overwrite"):
        if not isinstance(options.get(flag, False), bool):
            raise ConfigError(f"render: {flag} must be true or false, got {options.get(flag)!r}")
    summary = render_views(
        str(options.map), read_poses(str(options.poses)), str(options.out),
        modalities=[m for m in MODALITIES if options.get(m, False)],
        intrinsics={key: options.get(key) for key in INTRINSIC_KEYS},
        rasterizer=str(options.get("rasterizer", "auto")),
        video=options.get("video", False), fps=options.get("fps", 10), overwrite=options.get("overwrite", False),
    )
    print(json.dumps(summary, indent=2))
    return 0


def bench_command(args: list[str]) -> int:
    from .bench import DEFAULT_SIZES, bench_mapping, bench_rasterizer, parse_sizes

    options_of = {"rasterizer": {"sizes", "repeats"}, "mapping": {"frames", "prefix", "overrides"}}
    if not args or args[0] not in options_of:
        raise ConfigError(f"bench: give what to time; available: {', '.join(options_of)}")
    try:
        options = OmegaConf.from_dotlist(args[1:])
    except Exception as exc:
        raise ConfigError(f"bench: cannot parse {args[1:]} as key=value ({exc})") from exc
    unknown = set(options) - options_of[args[0]]
    if unknown:
        raise ConfigError(f"bench {args[0]}: unknown option(s) {sorted(unknown)}; options: {', '.join(sorted(options_of[args[0]]))}")
    counts = {key: options.get(key, default) for key, default in (("repeats", 5), ("frames", 5), ("prefix", 60))}
    for key, value in counts.items():
        if not isinstance(value, int) or value < (0 if key == "prefix" else 1):
            raise ConfigError(f"bench: {key} must be a {'non-negative' if key == 'prefix' else 'positive'} integer, got {value!r}")
    if args[0] == "mapping":
        overrides = options.get("overrides", [])
        if not OmegaConf.is_list(overrides) and not isinstance(overrides, list):
            raise ConfigError(f"bench mapping: overrides must be a list of omnimap run overrides, e.g. '[dataset.width=160]', got {overrides!r}")
        print(bench_mapping(counts["frames"], counts["prefix"], [str(o) for o in overrides]))
        return 0
    try:
        sizes = parse_sizes(str(options.sizes)) if "sizes" in options else DEFAULT_SIZES
    except ValueError as exc:
        raise ConfigError(f"bench: {exc}") from None
    print(bench_rasterizer(sizes, counts["repeats"]))
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(f"usage: omnimap <command> [key=value ...]\n\n{USAGE}")
        return 0
    command, rest = argv[0], argv[1:]
    try:
        if command == "plugins":
            return plugins_command(rest)
        if command == "query":
            return query_command(rest)
        if command == "eval":
            return eval_command(rest)
        if command == "measure":
            return measure_command(rest)
        if command == "grasp":
            return grasp_command(rest)
        if command == "edit":
            return edit_command(rest)
        if command == "ask":
            return ask_command(rest)
        if command == "export":
            return export_command(rest)
        if command in ("navmap", "navigate"):
            return navigation_command(command, rest)
        if command == "render":
            return render_command(rest)
        if command == "bench":
            return bench_command(rest)
        if command == "report":
            from .report import report_command

            return report_command(rest)
        if command == "run":
            rundir.command_line = ["omnimap", *argv]
            registry = PluginRegistry()
            register_configs(registry)
            sys.argv = ["omnimap run", *route_output_dir(rest)]
            try:
                run_app()
            except SystemExit as stop:
                if stop.code and not _composed and registry.unavailable:  # e.g. the default open3d_tsdf without Open3D
                    print("omnimap run: these plugin modules could not be imported, so their options are missing:\n  "
                          + "\n  ".join(registry.unavailable.values()), file=sys.stderr)
                raise
            return 0
    except OmniMapError as exc:
        print(f"omnimap {command}: {exc}", file=sys.stderr)
        return 1
    print(f"omnimap: unknown command '{command}'. Commands: run, plugins, eval, query, measure, ask, grasp, navmap, navigate, edit, export, render, bench, report", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
