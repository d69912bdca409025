"""``omnimap ask``: a question about an object of the map, answered from the view that shows it best.

    omnimap ask map=DIR question="what colour is the chair" out=DIR
    omnimap ask map=DIR question="is it broken" object="chair" vqa=my_mllm vqa.model=weights.onnx out=DIR

The paper's scene Q&A: the object is retrieved from the codebook by text (``object=``, or the
words the question answerer finds in the question), the map chooses the viewpoint that sees most
of the object unoccluded (:mod:`omnimap_apps.viewpoints`: the run's cameras and orbit views), the
map is rendered there (the Gaussian field, or the mesh's colours for a map without one) and the
question answerer (the ``vqa`` stage) answers from that view and the map's measurements
(:class:`MapFacts`). When it answers with a confidence below ``min_confidence``, the next-best
view is tried, up to ``max_views``; the most confident answer is kept.

Writes ``out/view.png`` (the chosen view), ``out/view_depth.png`` (16-bit z-depth in mm, 0 where
nothing was rendered) and ``out/answer.json``; returns what ``answer.json`` holds.
"""

from __future__ import annotations

import json
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np
import torch

from omnimap_core.gaussians.ply import read_gaussians_ply
from omnimap_core.gaussians.projection import SH_C0
from omnimap_core.interfaces import Answer, ObjectView, Question, RenderCamera, SceneFacts
from omnimap_core.interfaces.errors import OmniMapError
from omnimap_core.io import write_json
from omnimap_core.registry import AUTO, DISABLED, PluginRegistry

from .edit import select_gaussians
from .measure import measure_between, measure_object
from .objects import MIN_SIMILARITY, MapObject, SavedMap, horizontal_basis, surface_distance, upright_box
from .render import load_camera, write_png
from .rundir import require_empty_output
from .viewpoints import Viewpoint, orbit_poses, project, rank_viewpoints, visible_voxels, DEPTH_TOLERANCE_VOXELS, MIN_COVERAGE

#: answers below this confidence make ``ask`` try the next-best view
MIN_CONFIDENCE = 0.5
#: the most views the feedback loop renders and asks about
MAX_VIEWS = 3
#: ``count``: instances whose similarity to the words is at least MIN_SIMILARITY and within this
#: of the best match's (the room's instances of one class score alike: 0.82-0.91 against their
#: plural; the next class 0.48 at most, with oracle captions; RESULTS.md "Applications: ask")
COUNT_MARGIN = 0.2
#: an object stands on another when its bottom is within this many voxels of the other's top,
#: above the other's footprint (grown by one voxel)
SUPPORT_GAP_VOXELS = 3.0


def caption(obj: MapObject) -> str:
    """The object's most frequent caption, without a leading article ("a wooden table" -> "wooden table")."""
    if not obj.captions:
        return f"instance {obj.instance}"
    words = max(obj.captions, key=obj.captions.get).split(" ", 1)
    return words[1] if len(words) == 2 and words[0].lower() in ("a", "an", "the") else " ".join(words)


class MapFacts(SceneFacts):
    """:class:`SceneFacts` measured on a saved map (surface points, gravity and floor as
    :mod:`omnimap_apps.objects` finds them; colours from the Gaussians where the map has them)."""

    def __init__(self, saved: SavedMap, up=None, min_similarity: float = MIN_SIMILARITY, splats=None):
        self.saved = saved
        self.min_similarity = min_similarity
        self.splats = splats
        self._up_given = up
        self._found: dict[str, MapObject] = {}

    def find(self, text: str) -> MapObject:
        if text not in self._found:
            self._found[text] = self.saved.find(text, self.min_similarity)
        return self._found[text]

    @cached_property
    def up(self) -> np.ndarray:
        return self.saved.up_axis(self._up_given)

    @cached_property
    def floor(self) -> float:
        return self.saved.floor_height(self.up)

    def count(self, text: str) -> int:
        similarity = self.saved.similarities(text)
        return int(((similarity >= self.min_similarity) & (similarity >= similarity.max() - COUNT_MARGIN)).sum())

    def colour(self, text: str) -> np.ndarray:
        obj = self.find(text)
        if self.splats is not None:
            chosen = select_gaussians(self.splats, obj.instance, obj.voxels, self.saved.voxel_size)
            if chosen.any():
                rgb = (0.5 + SH_C0 * self.splats.sh[chosen, 0, :].double()).clamp(0.0, 1.0)
                weight = torch.sigmoid(self.splats.opacity_logits[chosen].double())[:, None]
                return ((rgb * weight).sum(0) / weight.sum()).numpy()
        mine = self.saved.vertex_instances == obj.instance
        colours = np.asarray(self.saved.mesh.visual.vertex_colors, np.float64)[mine, :3] / 255.0
        return colours.mean(axis=0)

    def dimensions(self, text: str) -> dict:
        return measure_object(self.saved, self.find(text), self.up, self.floor)

    def distance(self, first: str, second: str) -> dict:
        a, b = self.find(first), self.find(second)
        if a.instance == b.instance:
            raise OmniMapError(f"{first!r} and {second!r} both find instance {a.instance}: name two different objects")
        return measure_between(a, b)

    def location(self, text: str) -> dict:
        obj, up, size = self.find(text), self.up, self.saved.voxel_size
        box = upright_box(obj.surface, up, obj.normals)
        others = []
        for instance in self.saved.instances.instance_ids.tolist():
            if instance == obj.instance:
                continue
            try:
                others.append(self.saved.by_instance(instance))
            except OmniMapError:  # too few surface points to place
                continue
        support, support_top = None, -np.inf
        for other in others:
            other_box = upright_box(other.surface, up, other.normals)
            local = other_box.rotation[:, :2].T @ (box.center - other_box.center)
            above = np.all(np.abs(local) <= other_box.extents[:2] / 2 + size)
            if above and abs(box.bottom - other_box.top) <= SUPPORT_GAP_VOXELS * size and other_box.top > support_top:
                support, support_top = other, other_box.top
        if support is None and box.bottom - self.floor <= SUPPORT_GAP_VOXELS * size:
            support_name = "floor"
        else:
            support_name = None if support is None else caption(support)
        near, near_distance = None, np.inf
        for other in others:
            if other is support:
                continue
            distance = surface_distance(obj, other)[0]
            if distance < near_distance:
                near, near_distance = other, distance
        return {"centroid": obj.surface.mean(axis=0).tolist(), "on": support_name,
                "on_instance": None if support is None else support.instance,
                "near": None if near is None else caption(near), "near_instance": None if near is None else near.instance,
                "near_distance_m": None if near is None else float(near_distance)}


class MapView:
    """Renders a saved map: its Gaussian field where it has one (``gaussians.ply``), else its mesh."""

    def __init__(self, saved: SavedMap, registry: PluginRegistry, rasterizer: str = AUTO):
        ply = saved.directory / "gaussians.ply"
        self.splats = None
        if ply.is_file():
            self.kind = "gaussians"
            self.splats = read_gaussians_ply(ply)
            self.rasterizer_name, self._rasterizer = registry.build_default("rasterizer", rasterizer)
        else:
            from omnimap_core.mesh_render import MeshRenderer

            self.kind = "mesh"
            self._mesh = MeshRenderer(saved.mesh)

    def render(self, K: np.ndarray, T_world_cam: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rgb float32 [H, W, 3], z-depth [H, W] (0 where coverage < MIN_COVERAGE), coverage [H, W])."""
        if self.kind == "mesh":
            rgb, depth, coverage = self._mesh.render(K, T_world_cam, width, height)
            return rgb.numpy(), depth.numpy(), coverage.numpy()
        camera = RenderCamera(torch.as_tensor(K, dtype=torch.float64), torch.as_tensor(T_world_cam, dtype=torch.float64), width, height)
        with torch.no_grad():
            view = self._rasterizer.render(self.splats, camera, torch.zeros(3))
        return view.rgb.clamp(0, 1).numpy(), view.opaque_depth(MIN_COVERAGE).numpy(), view.alpha.numpy()

    def depth(self, K, T_world_cam, width, height) -> tuple[np.ndarray, np.ndarray]:
        _, depth, coverage = self.render(K, T_world_cam, width, height)
        return depth, coverage


def object_view(renderer: MapView, voxels: np.ndarray, view: Viewpoint, K: np.ndarray, width: int, height: int,
                voxel_size: float) -> ObjectView:
    """The full-size render at ``view``, with the object's mask: its visible voxels' footprints
    (discs of a voxel's projected size) where the render holds surface."""
    rgb, depth, coverage = renderer.render(K, view.T_world_cam, width, height)
    seen = visible_voxels(voxels, depth, coverage, K, view.T_world_cam, DEPTH_TOLERANCE_VOXELS * voxel_size)
    u, v, z, _ = project(voxels[seen], K, view.T_world_cam, width, height)
    mask = np.zeros((height, width), np.uint8)
    for x, y, radius in zip(u, v, np.ceil(0.75 * K[0, 0] * voxel_size / z).astype(int)):
        cv2.circle(mask, (int(x), int(y)), max(int(radius), 1), 1, thickness=-1)
    return ObjectView(rgb=rgb, depth=depth, mask=(mask > 0) & (coverage >= MIN_COVERAGE), K=K.copy(),
                      T_world_cam=view.T_world_cam.copy(), visible_fraction=float(seen.mean()))


def candidate_views(saved: SavedMap, obj: MapObject, up: np.ndarray, K: np.ndarray, width: int, height: int) -> list[tuple[str, np.ndarray]]:
    """The run's cameras and orbit views framing the object's voxels (95 % of them, plus a voxel).
    Orbit views beside the map's voxels (outside their horizontal extent, a voxel in) or below
    them are left out: behind a wall the map never saw from the back, a render would look through
    the holes in it. Above is free: cameras look down, and the map often ends below the ceiling."""
    center = obj.voxels.mean(axis=0)
    radius = float(np.percentile(np.linalg.norm(obj.voxels - center, axis=1), 95)) + saved.voxel_size
    axes = np.vstack([horizontal_basis(up), up])  # rows: two horizontal axes, then up
    extent = saved.instances.centers @ axes.T
    low, high = extent.min(axis=0) + saved.voxel_size, extent.max(axis=0) - saved.voxel_size
    high[2] = np.inf
    orbit = [(name, T) for name, T in orbit_poses(center, radius, up, K, width, height)
             if np.all((axes @ T[:3, 3] >= low) & (axes @ T[:3, 3] <= high))]
    frames = saved.camera_frames or {}
    return [(f"frame {name}", T) for name, T in frames.items()] + orbit


def ask(directory, question: str, out, object_text: str | None = None, vqa: str = "map_facts", vqa_options: dict | None = None,
        min_confidence: float = MIN_CONFIDENCE, max_views: int = MAX_VIEWS, up=None, min_similarity: float = MIN_SIMILARITY,
        rasterizer: str = AUTO, registry: PluginRegistry | None = None) -> dict:
    """What ``omnimap ask`` does (module docstring); ``vqa="none"``: retrieval and view only."""
    if not question or not question.strip():
        raise OmniMapError('ask: question= is empty; e.g. question="what colour is the chair"')
    if not 0 <= min_confidence <= 1 or max_views < 1:
        raise OmniMapError(f"ask: need 0 <= min_confidence <= 1 and max_views >= 1, got {min_confidence}, {max_views}")
    require_empty_output(out, "ask")
    registry = registry or PluginRegistry()
    if vqa == DISABLED and vqa_options:
        raise OmniMapError(f"ask: vqa.{sorted(vqa_options)[0]}= is given, but vqa=none has no parameters")
    answerer = None if vqa == DISABLED else registry.build("vqa", {"name": vqa, **(vqa_options or {})})
    saved = SavedMap(directory, registry)
    if object_text is None:
        object_text = answerer.object_of(question) if answerer is not None else None
        if not object_text:
            raise OmniMapError(f"ask: give object=\"...\" (vqa '{vqa}' does not find the object in the question)")
    K, width, height = load_camera(saved.directory)
    renderer = MapView(saved, registry, rasterizer)
    facts = MapFacts(saved, up, min_similarity, renderer.splats)
    obj = saved.find(object_text, min_similarity, surface=False)
    if len(obj.voxels) == 0:
        raise OmniMapError(f"instance {obj.instance} ({object_text!r}) has no voxels to look at")
    candidates = candidate_views(saved, obj, facts.up, K, width, height)
    ranked = rank_viewpoints(obj.voxels, candidates, renderer.depth, K, width, height, saved.voxel_size)
    if not ranked:
        raise OmniMapError(f"no candidate view sees instance {obj.instance} ({object_text!r})")
    attempts: list[tuple[Viewpoint, ObjectView, Answer | None]] = []
    for view in ranked:
        if len(attempts) == (max_views if answerer is not None else 1):
            break
        seen = object_view(renderer, obj.voxels, view, K, width, height, saved.voxel_size)
        reply = None if answerer is None else checked_answer(answerer.answer(Question(question, object_text, seen, facts)), vqa)
        attempts.append((view, seen, reply))
        if reply is None or reply.confidence >= min_confidence:
            break
    chosen, seen, reply = max(attempts, key=lambda attempt: -1.0 if attempt[2] is None else attempt[2].confidence)
    result = {
        "question": question,
        "object": {**obj.summary(), "text": object_text},
        "viewpoint": chosen.T_world_cam.tolist(),
        "visible_fraction": seen.visible_fraction,
        "answer": None if reply is None else reply.text,
        "confidence": None if reply is None else reply.confidence,
        "evidence": {**({} if reply is None else reply.evidence), "vqa": vqa, "renderer": renderer.kind,
                     "viewpoint_source": chosen.source,
                     "views_tried": [{**view.as_dict(), "confidence": None if r is None else r.confidence} for view, _, r in attempts],
                     "candidates": len(candidates)},
    }
    _write(Path(out), seen, result)
    return result


def checked_answer(answer, vqa: str) -> Answer:
    """``answer`` if it is an Answer with text, a confidence in [0, 1] and JSON-serialisable evidence."""
    where = f"vqa '{vqa}'"
    if not isinstance(answer, Answer):
        raise OmniMapError(f"{where}: answer() must return an Answer, got {type(answer).__name__}")
    if not isinstance(answer.text, str):
        raise OmniMapError(f"{where}: Answer.text must be a string, got {type(answer.text).__name__}")
    confidence = answer.confidence
    if isinstance(confidence, bool) or not isinstance(confidence, (int, float)) or not 0.0 <= confidence <= 1.0:
        raise OmniMapError(f"{where}: Answer.confidence must be a number in [0, 1], got {confidence!r}")
    try:
        json.dumps(answer.evidence, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise OmniMapError(f"{where}: Answer.evidence must be a JSON object of finite values ({exc})") from None
    if not isinstance(answer.evidence, dict):
        raise OmniMapError(f"{where}: Answer.evidence must be a dict, got {type(answer.evidence).__name__}")
    return answer


def _write(out: Path, view: ObjectView, result: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    write_png(out / "view.png", cv2.cvtColor((np.clip(view.rgb, 0, 1) * 255).round().astype(np.uint8), cv2.COLOR_RGB2BGR))
    write_png(out / "view_depth.png", np.clip(np.round(view.depth * 1000.0), 0, 65535).astype(np.uint16))
    write_json(out / "answer.json", result)
