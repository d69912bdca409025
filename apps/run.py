"""``omnimap run``: a dataset source streamed into a :class:`~omnimap_core.mapper.Mapper`.

Build the dataset and the mapper, hand it every frame (withheld ones skipped, a checkpoint every
``mapping.checkpoint_every`` frames), finish, save the state and the map's files, evaluate.

Output directory (a public contract; see README "Outputs"):
    config.yaml    the resolved run configuration
    mesh.ply       mesh with vertex colours: the TSDF mesh, or with the Gaussian stage the one
                   ``mapping.mesh_source`` names (default: the keyframes' sensor depth fused at
                   ``mapping.render_mesh_voxel_size``)
    mesh_tsdf.ply  with the Gaussian stage: the TSDF-only mesh
    mesh_rendered.ply  with the Gaussian stage: the paper's protocol (rendered keyframe depth
                   fused at ``mapping.render_mesh_voxel_size``)
    gaussians.ply  with the Gaussian stage: the splat field, standard 3DGS layout + ``instance``
    trajectory.json  image size, intrinsics K of the first frame (and of each frame whose camera
                   differs), every frame's camera-to-world pose and the Gaussian stage's keyframe
                   indices (``omnimap render`` reads it)
    camera_model.json  with a parametric camera model: its per-frame parameters
    timings.json   per-stage seconds per frame, frames/s, per-run steps
    metrics.json   mesh accuracy / completion (cm), completion ratio, precision and F-score
                   against the GT surface seen by the cameras (null without GT); with a semantic
                   front end also zero-shot segmentation mIoU / fIoU / mAcc / fAcc; with the
                   Gaussian stage rendering PSNR / SSIM / depth L1 on training views (every 5th
                   frame; all pixels; raw renders and through the camera model), novel views
                   and frames withheld from mapping (``mapping.holdout_every``, with the TSDF
                   mesh's colours rendered at the same poses as the anchor), the Gaussian count,
                   the model size and the surface coverage
    instances.ply, instances.npz, codebook.npz   the instance map (with a semantic front end)
    state/         the whole map state, to load or resume (omnimap_core/state.py)
    run.json       written first and last: status (running, finished, failed, interrupted), start
                   and end, version, commit, command line (apps/rundir.py)
"""

from __future__ import annotations

import logging
import resource
import signal
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from omnimap_core.config import validate
from omnimap_core.gaussians.evaluation import is_withheld
from omnimap_core.interfaces import DatasetSource, Frame, MapViewer
from omnimap_core.io import write_json, write_text
from omnimap_core.mapper import MapState, Mapper
from omnimap_core.registry import PluginRegistry
from omnimap_core.timing import StageTimer

from .evaluate import evaluate_map
from .rundir import FAILED, FINISHED, INTERRUPTED, RunMarker, check_output_dir, lock_run_dir, publish, staging_dir

log = logging.getLogger(__name__)

@contextmanager
def progress(phase: str):
    """Log the start and the duration of a long phase (beside the frame bar)."""
    log.info("%s ...", phase)
    start = time.perf_counter()
    yield
    log.info("%s: %.1f s", phase, time.perf_counter() - start)


@contextmanager
def interrupt_between_frames():
    """Ctrl-C in the main thread asks the frame loop to stop after the current frame (so that the
    map it saves is whole); a second Ctrl-C stops at once. Yields "was Ctrl-C pressed?"."""
    if threading.current_thread() is not threading.main_thread():
        yield lambda: False
        return
    pressed = []

    def handler(signum, frame):
        if pressed:
            raise KeyboardInterrupt
        pressed.append(signum)
        log.warning("Ctrl-C: stopping after this frame (Ctrl-C again to stop at once)")

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield lambda: bool(pressed)
    finally:
        signal.signal(signal.SIGINT, previous)


@dataclass
class RunResult:
    output_dir: Path
    map: MapState
    timings: dict
    metrics: dict


def peak_memory() -> dict:
    """Peak resident memory of this process so far (MB) and, on CUDA, peak allocated GPU memory."""
    return {
        "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,  # ru_maxrss is in KiB on Linux
        "cuda_mb": torch.cuda.max_memory_allocated() / 2**20 if torch.cuda.is_available() else None,
    }


def timed_frames(frames: Iterator, timer: StageTimer) -> Iterator:
    """``frames`` with each delivery timed as the ``dataset`` stage."""
    while True:
        with timer.frame("dataset"):
            frame = next(frames, None)
        if frame is None:
            timer.per_frame["dataset"].pop()  # the end-of-stream probe is not a frame
            return
        yield frame


class MappingPipeline:
    """``omnimap run``: a dataset source streamed into a :class:`Mapper`, the map's files, its evaluation."""

    def __init__(self, cfg: DictConfig, registry: PluginRegistry | None = None):
        self.cfg = cfg
        self.registry = registry or PluginRegistry()
        validate(cfg, self.registry)  # every section checked before anything is built
        self.dataset: DatasetSource = self.registry.build("dataset", cfg.dataset)
        self.dataset_stage = f"dataset:{cfg.dataset.name}"
        self.mapper = Mapper(cfg, self.registry, self.dataset.class_names)
        self.viewer: MapViewer | None = self.registry.build("viz", OmegaConf.select(cfg, "viz"))
        self.saves: list[dict] = []  # frames, seconds and MB of each state save
        self.writing = False  # past the stream: writing the products and evaluating

    def run(self, output_dir: str | Path, overwrite: bool = False, resume: bool = False) -> RunResult:
        """Map the dataset into ``output_dir``; ``run.json`` there says how the run ended.

        A directory holding another run's map is refused unless ``overwrite`` (the run then writes
        into a sibling that replaces it once complete, :mod:`omnimap_apps.rundir`) or ``resume``
        (the run continues from the state saved there, with the frames not yet integrated).
        """
        target = Path(output_dir)
        replacing = not resume and check_output_dir(target, overwrite)
        work_dir = staging_dir(target) if replacing else target
        work_dir.mkdir(parents=True, exist_ok=True)
        with lock_run_dir(work_dir):
            if resume:
                self.mapper.restore(work_dir)
            write_text(work_dir / "config.yaml", OmegaConf.to_yaml(self.cfg, resolve=True))
            marker = RunMarker(work_dir)
            try:
                self.map_stream(work_dir)
                result = self.write_outputs(work_dir)
            except BaseException as exc:
                self.save_partial(work_dir, marker, exc, target if replacing else None)
                raise
            marker.close(FINISHED, self.mapper.frames_integrated)
        if replacing:
            publish(work_dir, target)
            result.output_dir = target
        return result

    def map_stream(self, work_dir: Path) -> None:
        """Every frame not yet integrated, withheld ones skipped; a checkpoint every
        ``mapping.checkpoint_every`` mapped frames and before the final refinement; then the
        refinement. Ctrl-C takes effect between frames."""
        mapper, every, holdout = self.mapper, self.cfg.mapping.checkpoint_every, self.cfg.mapping.holdout_every
        frames = timed_frames(self.dataset.frames_from(mapper.stream_position), mapper.timer)
        with tqdm(total=len(self.dataset), initial=mapper.stream_position, unit="frame",
                  disable=not self.cfg.mapping.progress_bar) as bar, interrupt_between_frames() as interrupted, \
                self.viewing(work_dir) as show:
            for frame in frames:
                if is_withheld(mapper.stream_position, holdout):
                    mapper.skip()
                else:
                    mapper.integrate(frame, self.dataset_stage)
                    show(frame)
                    if every and mapper.frames_integrated % every == 0:
                        self.save_state(work_dir)
                bar.update(1)
                if interrupted():
                    raise KeyboardInterrupt
        if every and mapper.frames_integrated % every and not mapper.finished:
            self.save_state(work_dir)  # the refinement takes minutes: keep every frame's work
        with progress("final refinement"):
            mapper.finish()
        log.info("mapped %d frames in %.1f s of mapping (%.2f frames/s)", mapper.frames_integrated, mapper.mapping_seconds,
                 mapper.frames_integrated / max(mapper.mapping_seconds, 1e-9))

    @contextmanager
    def viewing(self, work_dir: Path):
        """A function that shows an integrated frame to the ``viz`` viewer (timed as the ``viz``
        stage; nothing without a viewer), open for the stream, closed however it ends."""
        viewer = self.viewer
        if viewer is None:
            yield lambda frame: None
            return

        def show(frame: Frame) -> None:
            with self.mapper.timer.frame("viz"):
                viewer.frame_integrated(frame, self.mapper.snapshot())

        viewer.open(work_dir)
        completed = False
        try:
            yield show
            completed = True
        finally:
            with self.mapper.timer.run_once("viz_close"):  # the map after the last frame, flushed
                viewer.close(completed)

    def save_state(self, work_dir: Path) -> None:
        """Save the mapper's state (a checkpoint, or the final state), recording its cost."""
        start = time.perf_counter()
        path = self.mapper.save(work_dir)
        self.saves.append({"frames": self.mapper.frames_integrated, "seconds": time.perf_counter() - start,
                           "mb": sum(p.stat().st_size for p in path.iterdir()) / 2**20})

    def save_partial(self, work_dir: Path, marker: RunMarker, exc: BaseException, kept: Path | None) -> None:
        """On an error or Ctrl-C while mapping: the map so far (its state, to resume, and the quick
        products) unless the error stopped a frame half-way (then the last checkpoint stands); then the marker."""
        mapper = self.mapper
        frames = mapper.frames_integrated
        status, reason = (INTERRUPTED, "interrupted (Ctrl-C)") if isinstance(exc, KeyboardInterrupt) else \
            (FAILED, f"{type(exc).__name__}: {exc}")
        try:
            if not mapper.consistent:
                last = self.saves[-1]["frames"] if self.saves else None
                reason += (f"; stopped inside a frame or the refinement: the last checkpoint ({last} mapped frames) stands"
                           if last is not None else "; stopped inside the first frames: nothing saved")
            elif frames and not self.writing and mapper.unsaveable is None:
                self.save_state(work_dir)
                mapper.write_products(work_dir, rendered_mesh=False)
                reason += f"; the map of the first {frames} mapped frames is saved (resume=DIR continues it)"
        except BaseException as save_error:  # a second Ctrl-C included: the original error is the one to report
            log.error("run: could not save the partial map: %s", save_error)
            reason += f"; saving the partial map failed ({type(save_error).__name__}: {save_error})"
        marker.close(status, frames, reason)
        if kept is not None:
            log.error("run: %s still holds the earlier map; this run's partial output is in %s", kept, work_dir)

    def write_outputs(self, work_dir: Path) -> RunResult:
        """The final state, the map's files, timings.json, then metrics.json: the evaluation of the
        saved directory, the same code as ``omnimap eval`` (:func:`omnimap_apps.evaluate.evaluate_map`)."""
        mapper, timer = self.mapper, self.mapper.timer
        self.writing = True
        if mapper.unsaveable:
            log.warning("state: not saved: %s", mapper.unsaveable)
        else:
            self.save_state(work_dir)
        with progress("writing the map"):
            gaussian_stats = mapper.write_products(work_dir)
        metrics = {"dataset": self.mapper.plugins["dataset"][0], "frames": mapper.frames_integrated, "mesh": None}
        if gaussian_stats is not None:
            metrics["gaussians"] = gaussian_stats
            metrics["mesh_source"] = self.cfg.mapping.mesh_source
        write_json(work_dir / "metrics.json", metrics)
        timings = self.write_timings(work_dir)
        if self.cfg.eval.enabled:
            with timer.run_once("evaluation"), progress("evaluation"):
                metrics = evaluate_map(work_dir, registry=self.registry, dataset=self.dataset, during_run=True)
            timings = self.write_timings(work_dir)
        return RunResult(work_dir, mapper.state, timings, metrics)

    def write_timings(self, work_dir: Path) -> dict:
        mapper, timer = self.mapper, self.mapper.timer
        wall = mapper.mapping_seconds + sum(timer.per_frame.get("dataset", []))  # every process's share, on resume
        timings = timer.summary(mapper.frames_integrated, wall)
        timings["memory"] = mapper.volume.memory_stats()
        timings["peak_memory"] = peak_memory()
        timings["state_saves"] = self.saves  # the checkpoints, then the final state
        if mapper.fusion is not None:
            counts = mapper.masks_per_semantic_frame
            timings["semantic_frames"] = {"frames": len(counts), "masks_mean": float(np.mean(counts)) if counts else 0.0,
                                          "instances": len(mapper.fusion.codebook)}
        write_json(work_dir / "timings.json", timings)
        return timings
