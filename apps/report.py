"""``omnimap report DIR [DIR ...] [out=DIR]``: tables and plots of a sweep or of several runs.

Each DIR is a run directory (it holds ``config.yaml``) or a sweep directory (Hydra's multirun
directory: job subdirectories that hold one). Jobs without ``metrics.json`` (failed or still
running) are skipped and listed in the report. The report, in ``out`` (default: DIR when one is
given), is:

* ``report.csv`` and ``report.md``: one row per run: the swept parameters, then the metrics;
  ``report.md`` adds the mean time per frame of each stage;
* ``metrics_vs_<parameter>.png`` for each numeric swept parameter: each metric (mesh F-score and
  accuracy, mIoU, PSNR, frames/s; those some run has) against it, one line per combination of
  the other swept parameters (the paper's parameter study: voxel size, fusion threshold);
* ``time_per_frame.png``: each run's time per frame (all stages) against the frame index.

The swept parameters are the ``key=value`` overrides (``.hydra/overrides.yaml``) whose values
differ between the runs; runs without Hydra's record are compared by their ``config.yaml``.
"""

from __future__ import annotations

import csv
import io
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from omegaconf import OmegaConf

from omnimap_core.config import FusionSettings, upgrade_saved_config
from omnimap_core.interfaces.errors import ConfigError
from omnimap_core.io import atomic_write, read_json, write_text
from omnimap_core.semantics.cadence import SemanticCadence
from omnimap_core.trajectory import read_trajectory

from .rundir import MARKER, describe, warn_if_unfinished

log = logging.getLogger(__name__)


def _get(tree: dict, *keys):
    for key in keys:
        if not isinstance(tree, dict) or tree.get(key) is None:
            return None
        tree = tree[key]
    return tree


def _percent(value):
    return None if value is None else 100.0 * value


#: report columns: (column name, label in tables and plots, value from (metrics.json, timings.json), plotted)
METRICS = [
    ("mesh_fscore_pct", "mesh F-score (%)", lambda m, t: _percent(_get(m, "mesh", "f_score")), True),
    ("mesh_accuracy_cm", "mesh accuracy (cm)", lambda m, t: _get(m, "mesh", "accuracy_cm"), True),
    ("mesh_completion_cm", "mesh completion (cm)", lambda m, t: _get(m, "mesh", "completion_cm"), False),
    ("mesh_completion_ratio_pct", "mesh completion ratio (%)", lambda m, t: _percent(_get(m, "mesh", "completion_ratio")), False),
    ("mIoU_pct", "mIoU (%)", lambda m, t: _percent(_get(m, "semantics", "mIoU")), True),
    ("fIoU_pct", "fIoU (%)", lambda m, t: _percent(_get(m, "semantics", "fIoU")), False),
    ("mAcc_pct", "mAcc (%)", lambda m, t: _percent(_get(m, "semantics", "mAcc")), False),
    ("fAcc_pct", "fAcc (%)", lambda m, t: _percent(_get(m, "semantics", "fAcc")), False),
    ("psnr_train_db", "train PSNR (dB)", lambda m, t: _get(m, "rendering", "train", "psnr"), True),
    ("psnr_novel_db", "novel PSNR (dB)", lambda m, t: _get(m, "rendering", "novel", "psnr"), True),
    ("ssim_novel", "novel SSIM", lambda m, t: _get(m, "rendering", "novel", "ssim"), False),
    ("gaussian_count", "Gaussians", lambda m, t: _get(m, "gaussians", "count"), False),
    ("frames_per_second", "frames/s", lambda m, t: _get(t, "frames_per_second"), True),
]
#: overrides that say where a run went, not what it computed
NOT_PARAMETERS = ("hydra.", "output_dir")


@dataclass
class Run:
    name: str
    directory: Path
    config: dict  # flattened: dotted key -> value
    overrides: dict  # dotted key -> value, as given on the command line (YAML-parsed)
    metrics: dict
    timings: dict


def _flatten(tree: dict, prefix: str = "") -> dict:
    flat = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            flat.update(_flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def _read_overrides(directory: Path) -> dict:
    path = directory / ".hydra" / "overrides.yaml"
    if not path.is_file():
        return {}
    overrides = {}
    for item in yaml.safe_load(path.read_text()) or []:
        key, _, value = str(item).partition("=")
        key = key.lstrip("+~")
        if not key.startswith(NOT_PARAMETERS):
            overrides[key] = yaml.safe_load(value) if value else None
    return overrides


def find_runs(paths: list[str | Path]) -> tuple[list[Run], list[str]]:
    """The runs under ``paths`` in order (a sweep's jobs by number), and the skipped jobs with why."""
    directories = []
    for path in map(Path, paths):
        if (path / "config.yaml").is_file():
            directories.append(path)
        elif path.is_dir():
            jobs = [d for d in path.iterdir() if d.is_dir() and (d / "config.yaml").is_file()]
            if not jobs:
                raise ConfigError(f"report: {path} is neither a run directory (config.yaml) nor a sweep directory "
                                  "(job subdirectories with config.yaml)")
            directories += sorted(jobs, key=lambda d: (0, int(d.name), "") if d.name.isdigit() else (1, 0, d.name))
        else:
            raise ConfigError(f"report: {path} does not exist")
    runs, skipped = [], []
    for directory in directories:
        if not (directory / "metrics.json").is_file():
            skipped.append(f"{directory}: no metrics.json (the job failed or has not finished)")
            continue
        if (directory / MARKER).is_file() and not warn_if_unfinished(directory, "report"):
            skipped.append(f"{directory}: not a finished run ({describe(directory)})")
            continue
        timings_path = directory / "timings.json"
        name = directory.name if len(paths) == 1 and directory.parent == Path(paths[0]) else str(directory)
        runs.append(Run(name=name, directory=directory,
                        config=_flatten(OmegaConf.to_container(upgrade_saved_config(OmegaConf.load(directory / "config.yaml")))),
                        overrides=_read_overrides(directory),
                        metrics=read_json(directory / "metrics.json"),
                        timings=read_json(timings_path) if timings_path.is_file() else {}))
    for reason in skipped:
        log.warning("report: skipped %s", reason)
    if not runs:
        raise ConfigError("report: no finished run (with metrics.json) to report")
    return runs, skipped


def parameter_value(run: Run, key: str):
    """A parameter's value in a run: the resolved config leaf, else the override as given (a group
    choice such as ``volumetric=torch_tsdf``), else the stage's plugin name."""
    if key in run.config:
        return run.config[key]
    if key in run.overrides:
        return run.overrides[key]
    return run.config.get(f"{key}.name")


def swept_parameters(runs: list[Run]) -> list[str]:
    """Parameters whose value differs between the runs: the overridden ones where Hydra recorded
    overrides, else every differing config.yaml entry (``output_dir`` aside)."""
    candidates = list(dict.fromkeys(key for run in runs for key in run.overrides))
    if not candidates:
        candidates = [key for key in dict.fromkeys(key for run in runs for key in run.config) if not key.startswith(NOT_PARAMETERS)]
    return [key for key in candidates if len({json.dumps(parameter_value(run, key), default=str) for run in runs}) > 1]


def report_rows(runs: list[Run], parameters: list[str]) -> tuple[list[str], list[dict]]:
    """(columns, rows): run, the parameters, then the metrics at least one run has."""
    metrics = [(column, get) for column, _, get, _ in METRICS
               if any(get(run.metrics, run.timings) is not None for run in runs)]
    rows = [{"run": run.name, **{key: parameter_value(run, key) for key in parameters},
             **{column: get(run.metrics, run.timings) for column, get in metrics}} for run in runs]
    return ["run", *parameters, *(column for column, _ in metrics)], rows


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _cell(value) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def _markdown_table(columns: list[str], rows: list[dict]) -> str:
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(_cell(row.get(c)) or "n/a" for c in columns) + " |" for row in rows]
    return "\n".join(lines)


def _save(figure: Figure, path: Path) -> Path:
    FigureCanvasAgg(figure)
    return atomic_write(path, lambda tmp: figure.savefig(tmp, format="png", dpi=100, bbox_inches="tight"))


def plot_metric_sweeps(rows: list[dict], parameters: list[str], out: Path) -> dict:
    """``metrics_vs_<p>.png`` for each numeric swept parameter p; returns, per parameter, the file and
    the plotted series: {metric label: {line label: [(x, y), ...]}}."""
    label_of = {column: label for column, label, _, plotted in METRICS if plotted}
    metrics = [c for c in label_of if any(row.get(c) is not None for row in rows)]
    plotted = {}
    for x_key in (p for p in parameters if all(_is_number(row[p]) for row in rows)):
        others = [p for p in parameters if p != x_key]
        series: dict[str, dict[str, list[tuple]]] = {}
        for metric in metrics:
            lines: dict[str, list[tuple]] = {}
            for row in rows:
                if row.get(metric) is not None:
                    line = ", ".join(f"{p}={_cell(row[p])}" for p in others) or "all runs"
                    lines.setdefault(line, []).append((row[x_key], row[metric]))
            series[label_of[metric]] = {line: sorted(points) for line, points in lines.items()}
        figure = Figure(figsize=(4.2 * len(series), 3.4))
        for i, (label, lines) in enumerate(series.items()):
            axes = figure.add_subplot(1, len(series), i + 1)
            for line, points in lines.items():
                axes.plot(*zip(*points), marker="o", label=line)
            axes.set_xlabel(x_key)
            axes.set_ylabel(label)
            axes.grid(alpha=0.3)
            if others:
                axes.legend(fontsize="small")
        path = _save(figure, out / f"metrics_vs_{x_key}.png")
        plotted[x_key] = {"file": path, "series": series}
    return plotted


def semantic_frame_positions(run: Run, frames: int) -> np.ndarray:
    """Stream positions of the frames the semantic stages ran on: the run's cadence replayed
    over its cameras (``trajectory.json``, in frame-index order: the stream's order for the
    datasets' increasing indices; runs from before ``fusion.cadence`` used frames)."""
    config = run.config
    skip = int(config.get("fusion.instance_skip") or 1)
    mode = config.get("fusion.cadence", "frames")
    translation = float(config.get("fusion.semantic_translation_m", FusionSettings.semantic_translation_m))
    rotation = float(config.get("fusion.semantic_rotation_deg", FusionSettings.semantic_rotation_deg))
    trajectory = read_trajectory(run.directory)
    if trajectory is None:
        if mode != "frames":
            raise ConfigError(f"{run.directory}: no trajectory.json to replay the {mode} cadence's semantic frames")
        return np.arange(0, frames, skip)
    cadence = SemanticCadence(mode, skip, translation, rotation)
    return np.flatnonzero([cadence.due(int(index), pose) for index, pose in trajectory.frames.items()])


def frame_times(run: Run) -> np.ndarray | None:
    """Seconds each frame took, all stages together (None without timings): stages timed on every
    frame add up directly, the semantic front end's add to the frames it ran on."""
    frames = run.timings.get("frames")
    if not frames:
        return None
    total = np.zeros(frames)
    semantic_frames = semantic_frame_positions(run, frames)
    for stage, timing in run.timings.get("per_frame", {}).items():
        seconds = np.asarray(timing["per_frame_s"], np.float64)
        if len(seconds) == frames:
            total += seconds
        elif len(seconds) == len(semantic_frames):
            total[semantic_frames] += seconds
        else:
            log.warning("report: %s: stage %s has %d timings for %d frames; left out of the time per frame",
                        run.name, stage, len(seconds), frames)
    return total


def plot_frame_times(runs: list[Run], labels: list[str], out: Path) -> dict:
    """``time_per_frame.png``: one line per run; returns the file and {line label: seconds per frame}."""
    series = {}
    figure = Figure(figsize=(7, 3.6))
    axes = figure.add_subplot(1, 1, 1)
    for run, label in zip(runs, labels):
        seconds = frame_times(run)
        if seconds is None:
            continue
        series[label] = seconds.tolist()
        axes.plot(np.arange(len(seconds)), 1000.0 * seconds, label=label, linewidth=1)
    axes.set_xlabel("frame index")
    axes.set_ylabel("time per frame (ms)")
    axes.grid(alpha=0.3)
    if len(series) > 1:
        axes.legend(fontsize="small", loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return {"file": _save(figure, out / "time_per_frame.png"), "series": series}


def stage_table(runs: list[Run], labels: list[str]) -> str:
    stages = list(dict.fromkeys(stage for run in runs for stage in run.timings.get("per_frame", {})))
    rows = [{"run": label, **{stage: 1000.0 * run.timings["per_frame"][stage]["mean_s"]
                              for stage in stages if stage in run.timings.get("per_frame", {})}}
            for run, label in zip(runs, labels)]
    return _markdown_table(["run", *stages], rows)


def write_report(paths: list[str | Path], out: str | Path | None = None) -> dict:
    """Write report.csv, report.md and the plots for the runs under ``paths``; returns what it wrote."""
    if out is None:
        if len(paths) != 1:
            raise ConfigError("report: with several directories, say where the report goes: out=DIR")
        out = paths[0]
    out = Path(out)
    runs, skipped = find_runs(paths)
    parameters = swept_parameters(runs)
    columns, rows = report_rows(runs, parameters)
    labels = [", ".join(f"{p}={_cell(row[p])}" for p in parameters) or row["run"] for row in rows]

    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    writer.writerows([{c: "" if row.get(c) is None else row[c] for c in columns} for row in rows])
    csv_path = write_text(out / "report.csv", buffer.getvalue())

    sweeps = plot_metric_sweeps(rows, parameters, out)
    times = plot_frame_times(runs, labels, out)
    label_of = {column: label for column, label, _, _ in METRICS}
    md = ["# omnimap report", "",
          f"{len(runs)} runs from {', '.join(str(p) for p in paths)}; swept: {', '.join(parameters) or 'nothing (no parameter differs)'}.",
          "", "## Metrics", "", _markdown_table(columns, rows), "",
          "Columns: " + "; ".join(f"`{c}` {label_of[c]}" for c in columns if c in label_of) + ".",
          "", "## Mean time per frame of each stage (ms)", "", stage_table(runs, labels), "", "## Plots", ""]
    md += [f"![{p}]({s['file'].name})" for p, s in sweeps.items()] or ["(no numeric swept parameter to plot the metrics against)"]
    md += ["", f"![time per frame]({times['file'].name})"]
    if skipped:
        md += ["", "## Skipped", "", *(f"- {reason}" for reason in skipped)]
    md_path = write_text(out / "report.md", "\n".join(md) + "\n")
    return {"runs": len(runs), "skipped": skipped, "parameters": parameters, "csv": csv_path, "markdown": md_path,
            "metric_plots": sweeps, "time_plot": times, "rows": rows}


def report_command(args: list[str]) -> int:
    """``omnimap report DIR [DIR ...] [out=DIR]``: prints the metrics table and the files written."""
    outs = [a.split("=", 1)[1] for a in args if a.startswith("out=")]
    others = [a for a in args if not a.startswith("out=")]
    options = [a for a in others if "=" in a and not Path(a).exists()]
    if options:
        raise ConfigError(f"report: unknown option(s) {options}; usage: omnimap report DIR [DIR ...] [out=DIR]")
    if not others or len(outs) > 1:
        raise ConfigError("report: usage: omnimap report DIR [DIR ...] [out=DIR] (a sweep directory or run directories)")
    result = write_report(others, outs[0] if outs else None)
    columns = list(result["rows"][0])
    print(_markdown_table(columns, result["rows"]))
    files = [result["csv"], result["markdown"], *(s["file"] for s in result["metric_plots"].values()), result["time_plot"]["file"]]
    print("\nwrote " + ", ".join(str(f) for f in files))
    return 0
