"""``omnimap ask``: viewpoint selection, the ``map_facts`` answers and the VQA plugin interface,
against the synthetic room's ground truth."""

from __future__ import annotations

import hashlib
import importlib
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from omnimap_apps.ask import MapFacts, MapView, ask, candidate_views
from omnimap_apps.objects import SavedMap, match_ground_truth
from omnimap_apps.render import load_camera
from omnimap_apps.viewpoints import DISTINCT_ANGLE_DEG, DISTINCT_DISTANCE_M, rank_viewpoints
from omnimap_core.interfaces import Answer, PluginSpec, Question, RenderCamera, VisualQuestionAnswerer, hookimpl
from omnimap_core.interfaces.errors import OmniMapError
from omnimap_core.registry import PluginRegistry
from omnimap_plugins.datasets.synthetic import SyntheticConfig, SyntheticSource
from omnimap_core.colours import BASIC_COLOURS, colour_distances, colour_name
from omnimap_plugins.vqa.map_facts import parse_question

from .test_measure import FOREGROUND_CLASSES

FIXTURE_PLUGIN = Path(__file__).parent / "fixtures" / "omnimap-vqa-plugin"


@pytest.fixture(scope="module")
def room_source():
    return SyntheticSource(SyntheticConfig())


@pytest.fixture(scope="module")
def foreground(room_map, room_truth):
    """(map object, GT instance) of every foreground object of the room map."""
    saved = SavedMap(room_map)
    return saved, [(obj, gt) for obj, gt, cls in match_ground_truth(saved, room_truth) if cls in FOREGROUND_CLASSES]


# --- reading questions and naming colours ---------------------------------------------------------
@pytest.mark.parametrize("question, kind, words", [
    ("What colour is the chair?", "colour", {"object": "chair"}),
    ("which color are the red balls", "colour", {"object": "red balls"}),
    ("How tall is the lamp?", "size", {"object": "lamp", "measure": "tall"}),
    ("what are the dimensions of the cabinet", "size", {"object": "cabinet"}),
    ("How many chairs are there?", "count", {"object": "chairs"}),
    ("how far is the ball from the wooden table?", "distance", {"object": "ball", "other": "wooden table"}),
    ("What is the distance between the box and a lamp", "distance", {"object": "box", "other": "lamp"}),
    ("Where is the ball?", "where", {"object": "ball"}),
])
def test_map_facts_reads_each_kind_of_question(question, kind, words):
    """Bug caught: a pattern that swallows the article or the other object ("ball from the table"
    as one object), a pattern tried before a more specific one."""
    assert parse_question(question) == (kind, words)


def test_a_question_map_facts_cannot_read_names_what_it_can():
    with pytest.raises(OmniMapError, match="cannot read 'is it broken'.*colour.*distance"):
        parse_question("is it broken")


def test_colour_names():
    """Each survey prototype (light and dark variants included) names its term; light and muted
    colours take their hue's name. Bug caught (checked): RGB given to OpenCV as BGR (red and blue
    swap), the lightness term outweighing the hue (sky blue named pink with the dark blue alone)."""
    for name, codes in BASIC_COLOURS.items():
        for code in codes:
            assert colour_name([int(code[i:i + 2], 16) / 255 for i in (1, 3, 5)]) == name, (name, code)
    assert colour_name([0.40, 0.32, 0.45]) == "purple"  # the room's first chair
    assert colour_name([0.40, 0.77, 0.85]) == "blue"  # a pale blue table of seed 1
    assert colour_name([0.5, 0.3, 0.1]) == "brown"
    assert colour_name([0.3, 0.3, 0.3]) == "grey"
    assert colour_name([0.55, 0.85, 0.95]) == "blue" and colour_name([0.8, 0.7, 0.95]) == "purple"


# --- viewpoint selection -------------------------------------------------------------------------
def test_the_chosen_view_sees_each_object_unoccluded(foreground, room_source):
    """The view chosen for every foreground object of the room, checked with the GT depth at that
    view: >= 80 % of the object's voxels are in the image with nothing else in front of them (the
    issue's target; measured 82-100 %, the least a lamp in a corner whose framing orbit views lie
    beyond the walls), and it sees (self-occlusion included) within 0.2 of the best rendered
    candidate by the same GT test (measured: 0.15 at most, a chair, whose thin back and legs the
    TSDF mesh renders thicker than they are). Bugs caught (checked): occlusion ignored (a chair's
    view then sees 0.66 where the best sees 0.87), the depth comparison reversed."""
    saved, objects = foreground
    K, width, height = load_camera(saved.directory)
    view = MapView(saved, PluginRegistry())
    tolerance = 2 * saved.voxel_size
    up = saved.up_axis()

    for obj, gt in objects:
        ranked = rank_viewpoints(obj.voxels, candidate_views(saved, obj, up, K, width, height), view.depth, K, width, height,
                                 saved.voxel_size)
        chosen = ranked[0].T_world_cam
        unoccluded = room_source.unoccluded(obj.voxels, chosen, tolerance, instance_id=gt).mean()
        seen = room_source.unoccluded(obj.voxels, chosen, tolerance).mean()
        best = max(room_source.unoccluded(obj.voxels, candidate.T_world_cam, tolerance).mean() for candidate in ranked)
        assert unoccluded >= 0.8, (obj.instance, ranked[0].source, unoccluded)
        assert seen >= best - 0.2, (obj.instance, ranked[0].source, seen, best)


# --- answers from the map ------------------------------------------------------------------------
def assert_colours_match(saved: SavedMap, facts: MapFacts, source: SyntheticSource, truth, clear_objects: int):
    checked = 0
    for obj, gt, cls in match_ground_truth(saved, truth):
        if cls not in FOREGROUND_CLASSES:
            continue
        facts._found[f"#{obj.instance}"] = obj  # ask for this instance, not the best match of a word
        rgb, reference = facts.colour(f"#{obj.instance}"), source.mean_surface_colour(gt)
        assert np.abs(rgb - reference).max() < 0.05, (obj.instance, rgb, reference)
        distances = sorted(colour_distances(reference).values())
        if distances[1] - distances[0] > 0.05:  # not on the border between two names
            assert colour_name(rgb) == colour_name(reference), (obj.instance, rgb, reference)
            checked += 1
    assert checked >= clear_objects


def test_map_facts_colours_are_the_objects_gt_colours_on_a_mesh_map(room_map, room_truth, room_source):
    """The mean colour of each foreground object's mesh vertices against the GT colour of its seen
    surface: within 0.05 per channel (measured <= 0.05), named alike where the GT colour is clear of a
    border (measured: all 10 such objects of 14). Bug caught: colours of all vertices, or of the wrong instance's."""
    saved = SavedMap(room_map)
    assert_colours_match(saved, MapFacts(saved), room_source, room_truth, clear_objects=9)  # measured 10


def test_map_facts_colours_are_the_objects_gt_colours_on_a_gaussian_map(gaussian_map):
    """The same on the Gaussian map: each object's Gaussians' opacity-weighted DC colour. Bug caught:
    the SH DC read without the 0.5 offset or C0 (colours off by ~0.5), other objects' Gaussians in the mean."""
    source = SyntheticSource(SyntheticConfig(width=160, height=120, focal=130.0, num_frames=30, novel_views=2))
    saved = SavedMap(gaussian_map)
    view = MapView(saved, PluginRegistry())
    assert view.kind == "gaussians"
    assert_colours_match(saved, MapFacts(saved, splats=view.splats), source, source.ground_truth(), clear_objects=8)  # measured 9 of 11


@pytest.mark.parametrize("first, second", [("ball", "lamp"), ("table", "chair"), ("box", "cabinet"), ("ball", "box"),
                                           ("lamp", "table"), ("chair", "cabinet")])
def test_how_far_answers_within_5cm(room_map, room_truth, room_source, tmp_path, first, second):
    """"how far is the X from the Y" through ``ask`` and ``map_facts``: the closest distance between
    the two objects' surfaces within 5 cm of the GT distance between their seen surfaces (measured
    0.1-3.8 cm). Bug caught: the centroid distance reported as the surface distance, the two
    objects' points mixed up."""
    result = ask(room_map, f"how far is the {first} from the {second}?", tmp_path / "out")
    saved = SavedMap(room_map)
    gt_of = {obj.instance: gt for obj, gt, _ in match_ground_truth(saved, room_truth)}
    facts = MapFacts(saved)
    a, b = gt_of[facts.find(first).instance], gt_of[facts.find(second).instance]
    reference = cKDTree(room_source.seen_surface(b)[0]).query(room_source.seen_surface(a)[0])[0].min()
    assert abs(result["evidence"]["surface_distance_m"] - reference) < 0.05
    assert f"{result['evidence']['surface_distance_m']:.2f} m from the {second}" in result["answer"]


@pytest.mark.parametrize("min_similarity", [0.5, 0.4])
def test_counts_and_places_match_the_room(room_map, room_truth, tmp_path, min_similarity):
    """Counts by text against the GT instance counts, also with a lower match threshold; each ball
    placed on a table or on the floor as in the room. Bug caught (checked): counting every instance
    above the threshold (at 0.4, "chairs" also counts the tables, 0.48, and the floor, 0.45), the
    support taken below the object's top instead of its bottom."""
    saved = SavedMap(room_map)
    facts = MapFacts(saved, min_similarity=min_similarity)
    for words, class_id in (("chairs", 5), ("balls", 7), ("tables", 4), ("lamps", 8), ("cabinets", 6)):
        assert facts.count(words) == len(np.unique(room_truth.point_instance_ids[room_truth.point_class_ids == class_id]))
    for obj, gt, cls in match_ground_truth(saved, room_truth):
        if cls != 7:
            continue
        facts._found["this ball"] = obj
        height = room_truth.surface_points[room_truth.point_instance_ids == gt][:, 2].min()
        assert facts.location("this ball")["on"] == ("table" if height > 0.5 else "floor")
    answer = ask(room_map, "How many chairs are there?", tmp_path / "count")
    assert answer["answer"] == "There are 3 chairs."


# --- the command and its files -------------------------------------------------------------------
def tree_digest(directory: Path) -> dict[str, str]:
    return {str(p.relative_to(directory)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(directory.rglob("*")) if p.is_file()}


def test_ask_writes_the_rendered_view_and_answer(gaussian_map, registry, tmp_path, omnimap_command):
    """The command's files: view.png / view_depth.png are the Gaussian render at answer.json's
    viewpoint (checked by rendering it again), the answer names the cabinet's colour, the map is
    unchanged. Bug caught: the view rendered at another pose than the one reported, depth
    written unnormalised by alpha (view_depth off by the coverage), the mask or view of another object."""
    before = tree_digest(gaussian_map)
    code, out, err = omnimap_command("ask", f"map={gaussian_map}", "question=What colour is the cabinet?", f"out={tmp_path / 'q'}")
    assert code == 0, err
    result = json.loads(out)
    assert result == json.loads((tmp_path / "q" / "answer.json").read_text())
    assert set(result) >= {"question", "object", "viewpoint", "visible_fraction", "answer", "evidence"}
    assert result["object"]["captions"] and "cabinet" in result["object"]["captions"]
    assert result["answer"] == f"The cabinet is {result['evidence']['colour']}."
    assert result["visible_fraction"] >= 0.8
    K, width, height = load_camera(gaussian_map)
    _, rasterizer = registry.build_default("rasterizer", "cpu_kernel")
    from omnimap_core.gaussians.ply import read_gaussians_ply

    with torch.no_grad():
        again = rasterizer.render(read_gaussians_ply(gaussian_map / "gaussians.ply"),
                                  RenderCamera.from_numpy(K, np.array(result["viewpoint"]), width, height), torch.zeros(3))
    rgb = cv2.cvtColor(cv2.imread(str(tmp_path / "q" / "view.png")), cv2.COLOR_BGR2RGB) / 255.0
    assert np.abs(rgb - again.rgb.clamp(0, 1).numpy()).max() <= 1.0 / 255 + 1e-6
    depth = cv2.imread(str(tmp_path / "q" / "view_depth.png"), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16
    alpha = again.alpha.numpy()
    solid = alpha >= 0.5
    expected_mm = again.depth.numpy()[solid] / alpha[solid] * 1000.0
    assert np.abs(depth[solid] - expected_mm).max() <= 0.5 + 1e-3 * expected_mm.max()
    assert (depth[~solid] == 0).all()
    assert tree_digest(gaussian_map) == before


def test_ask_refuses_what_it_cannot_do(room_map, tmp_path, omnimap_command):
    code, _, err = omnimap_command("ask", f"map={room_map}", "question=is it broken", f"out={tmp_path / 'a'}")
    assert code == 1 and "give object=" in err
    code, _, err = omnimap_command("ask", f"map={room_map}", "question=what colour is the spaceship", f"out={tmp_path / 'b'}")
    assert code == 1 and "no object matches 'spaceship'" in err
    code, _, err = omnimap_command("ask", f"map={room_map}", "question=is it broken", "object=chair", f"out={tmp_path / 'c'}")
    assert code == 1 and "cannot read 'is it broken'" in err
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    code, _, err = omnimap_command("ask", f"map={room_map}", "question=what colour is the chair", f"out={tmp_path / 'full'}")
    assert code == 1 and "not an empty directory" in err
    code, _, err = omnimap_command("ask", f"map={room_map}", "question=what colour is the chair", "vqa=oracle", f"out={tmp_path / 'd'}")
    assert code == 1 and "vqa: unknown plugin 'oracle'" in err and "map_facts" in err
    code, _, err = omnimap_command("ask", f"map={room_map}", "question=x", "max_views=0", f"out={tmp_path / 'e'}")
    assert code == 1 and "max_views" in err


@pytest.mark.parametrize("answer, problem", [
    (None, "must return an Answer"), (Answer("x", None), "confidence must be a number in \\[0, 1\\], got None"),
    (Answer("x", float("nan")), "confidence"), (Answer("x", 1.5), "confidence"), (Answer(3, 1.0), "text must be a string"),
    (Answer("x", 1.0, {"view": np.zeros(2)}), "evidence must be a JSON object"), (Answer("x", 1.0, [1]), "evidence must be a dict"),
])
def test_a_plugins_malformed_answer_is_refused_naming_the_plugin(answer, problem):
    from omnimap_apps.ask import checked_answer

    with pytest.raises(OmniMapError, match=f"vqa 'mine': .*{problem}"):
        checked_answer(answer, "mine")


def test_vqa_none_gives_the_view_without_an_answer(room_map, tmp_path):
    result = ask(room_map, "is it broken", tmp_path / "v", object_text="table", vqa="none")
    assert result["answer"] is None and result["evidence"]["renderer"] == "mesh"
    assert (tmp_path / "v" / "view.png").is_file() and (tmp_path / "v" / "view_depth.png").is_file()
    assert len(result["evidence"]["views_tried"]) == 1
    with pytest.raises(OmniMapError, match="vqa.model= is given, but vqa=none"):
        ask(room_map, "x", tmp_path / "w", object_text="table", vqa="none", vqa_options={"model": "m.onnx"})


# --- a third-party answerer: an ONNX model reads the view ----------------------------------------
class MaskedMean(torch.nn.Module):
    def forward(self, image, mask):
        return (image * mask).sum(dim=(2, 3)) / mask.sum(dim=(2, 3)).clamp_min(1.0)


@pytest.fixture(scope="module")
def colour_reader(tmp_path_factory):
    """(registry with the fixture plugin, path of its ONNX model)."""
    sys.path.insert(0, str(FIXTURE_PLUGIN))
    try:
        plugin = importlib.import_module("omnimap_vqa_plugin")
    finally:
        sys.path.remove(str(FIXTURE_PLUGIN))
    path = tmp_path_factory.mktemp("vqa") / "colour.onnx"
    torch.onnx.export(MaskedMean(), (torch.rand(1, 3, 8, 8), torch.ones(1, 1, 8, 8)), str(path), input_names=["image", "mask"],
                      output_names=["rgb"], dynamic_axes={"image": {2: "h", 3: "w"}, "mask": {2: "h", 3: "w"}}, dynamo=False)
    return PluginRegistry(extra_plugins=(plugin,)), path


def test_a_third_party_onnx_answerer_reads_the_objects_colour_from_the_view(gaussian_map, colour_reader, tmp_path):
    """The fixture plugin's model sees the rendered view and the object's mask: the colour it reads
    is the object's (within 0.06 of its Gaussians' colour; a mask of the wrong pixels or an image in
    BGR order fails). The object is found in the question by the plugin's own ``object_of``."""
    registry, model = colour_reader
    result = ask(gaussian_map, "What colour is the cabinet?", tmp_path / "q", vqa="colour_reader",
                 vqa_options={"model": str(model)}, registry=registry)
    assert result["object"]["text"] == "cabinet"
    saved = SavedMap(gaussian_map, registry)
    colour = MapFacts(saved, splats=MapView(saved, registry).splats).colour("cabinet")
    assert np.abs(np.array(result["evidence"]["rgb"]) - colour).max() < 0.06


@dataclass
class ScriptedConfig:
    confidences: list = field(default_factory=lambda: [0.3, 0.9, 0.5])


class ScriptedAnswerer(VisualQuestionAnswerer):
    """Answers with the next of ``confidences`` each time it is asked, naming the view it saw."""

    def __init__(self, config: ScriptedConfig):
        self.confidences = list(config.confidences)

    def answer(self, question: Question) -> Answer:
        return Answer(f"view {question.view.T_world_cam[:3, 3].round(3).tolist()}", self.confidences.pop(0))


class ScriptedPlugin:
    @hookimpl
    def omnimap_vqa_models(self):
        return [PluginSpec("scripted", ScriptedAnswerer, ScriptedConfig)]


def test_a_low_confidence_answer_makes_ask_try_other_views(gaussian_map, tmp_path):
    """The feedback loop: answers of confidence 0.3, 0.9, 0.5 below min_confidence=0.95 make ask try
    max_views=3 distinct views and keep the second's answer and view; with min_confidence=0.2 the
    first answer is kept. Bug caught: the loop re-asking about the same view (or a near copy),
    keeping the last answer instead of the most confident, or going on after a confident one."""
    registry = PluginRegistry(extra_plugins=(ScriptedPlugin(),))
    result = ask(gaussian_map, "what is on the table", tmp_path / "loop", object_text="table", vqa="scripted",
                 min_confidence=0.95, max_views=3, registry=registry)
    tried = result["evidence"]["views_tried"]
    assert [view["confidence"] for view in tried] == [0.3, 0.9, 0.5]
    for i in range(3):
        for j in range(i):
            a, b = np.array(tried[i]["T_world_cam"]), np.array(tried[j]["T_world_cam"])
            turned = np.degrees(np.arccos(np.clip(a[:3, 2] @ b[:3, 2], -1, 1)))
            assert turned > DISTINCT_ANGLE_DEG or np.linalg.norm(a[:3, 3] - b[:3, 3]) > DISTINCT_DISTANCE_M
    assert result["confidence"] == 0.9 and result["viewpoint"] == tried[1]["T_world_cam"]
    assert result["answer"] == f"view {np.round(np.array(tried[1]['T_world_cam'])[:3, 3], 3).tolist()}"
    once = ask(gaussian_map, "what is on the table", tmp_path / "once", object_text="table", vqa="scripted",
               min_confidence=0.2, registry=registry)
    assert [view["confidence"] for view in once["evidence"]["views_tried"]] == [0.3]


def test_a_missing_plugin_parameter_names_the_key(colour_reader, gaussian_map, tmp_path):
    registry, _ = colour_reader
    with pytest.raises(OmniMapError, match=r"vqa\.model: required by vqa plugin 'colour_reader'"):
        ask(gaussian_map, "what colour is the table", tmp_path / "m", vqa="colour_reader", registry=registry)
