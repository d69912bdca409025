"""``map_facts`` question answerer: answers from the map's own measurements, not from pixels.

It understands five kinds of English question (case and a trailing "?" ignored):

* colour: "what colour is the chair", "which color are the balls"
* size: "how big / large / tall / high / wide / long is the table", "what size is the box",
  "what are the dimensions of the cabinet"
* count: "how many chairs are there"
* distance: "how far is the ball from the lamp", "what is the distance between the box and the table"
* where: "where is the ball"

and answers from :class:`~omnimap_core.interfaces.SceneFacts`: the object's surface colour, named
by the nearest basic colour term; its gravity-aligned box; the number of instances matching the
words; the closest distance between two objects' surfaces; what it stands on and is nearest to.
The answers do not depend on the view, so their confidence is 1.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from omnimap_core.colours import colour_name
from omnimap_core.interfaces import Answer, PluginSpec, Question, VisualQuestionAnswerer, hookimpl
from omnimap_core.interfaces.errors import OmniMapError

_ARTICLE = r"(?:the |a |an )?"
_OBJECT = r"(?P<object>.+?)"
#: (kind, pattern) in the order tried; each pattern matches a whole question
QUESTION_PATTERNS = [
    ("distance", rf"how far (?:away )?(?:is|are) {_ARTICLE}{_OBJECT} from {_ARTICLE}(?P<other>.+)"),
    ("distance", rf"(?:what is |what's )?(?:the )?distance between {_ARTICLE}{_OBJECT} and {_ARTICLE}(?P<other>.+)"),
    ("colour", rf"(?:what|which) colou?r (?:is|are) {_ARTICLE}{_OBJECT}"),
    ("size", rf"how (?P<measure>big|large|tall|high|wide|long) (?:is|are) {_ARTICLE}{_OBJECT}"),
    ("size", rf"what (?:size|are the dimensions of|is the size of) (?:is |are )?{_ARTICLE}{_OBJECT}"),
    ("count", rf"how many {_OBJECT}(?: (?:are|is) (?:there|in [\w ]+)| do you see| can you see)?"),
    ("where", rf"where (?:is|are) {_ARTICLE}{_OBJECT}"),
]


def parse_question(question: str) -> tuple[str, dict[str, str]]:
    """(kind, {"object": ..., ["other": ...], ["measure": ...]}) of a question; OmniMapError if
    it is none of the kinds above."""
    text = question.strip().rstrip("?.! ").strip().lower()
    for kind, pattern in QUESTION_PATTERNS:
        match = re.fullmatch(pattern, text)
        if match:
            return kind, {key: value.strip() for key, value in match.groupdict().items() if value}
    raise OmniMapError(f"vqa 'map_facts': cannot read {question!r}; it answers colour ('what colour is the X'), size "
                       "('how big is the X'), count ('how many Xs are there'), distance ('how far is the X from the Y') "
                       "and location ('where is the X') questions")


@dataclass
class MapFactsConfig:
    pass


class MapFactsAnswerer(VisualQuestionAnswerer):
    def __init__(self, config: MapFactsConfig):
        self.config = config

    def object_of(self, question: str) -> str | None:
        try:
            return parse_question(question)[1]["object"]
        except OmniMapError:
            return None

    def answer(self, question: Question) -> Answer:
        kind, words = parse_question(question.text)
        facts, name = question.facts, question.object_text
        if kind == "colour":
            rgb = facts.colour(name)
            colour = colour_name(rgb)
            return Answer(f"The {name} is {colour}.", 1.0,
                          {"kind": kind, "rgb": rgb.tolist(), "colour": colour})
        if kind == "size":
            box = facts.dimensions(name)
            length, width, height = box["dimensions_m"]
            text = {"tall": f"The {name} is {height:.2f} m tall.", "high": f"The {name} is {height:.2f} m high."}.get(
                words.get("measure"), f"The {name} is {length:.2f} m x {width:.2f} m and {height:.2f} m tall.")
            return Answer(text, 1.0, {"kind": kind, **{k: box[k] for k in ("dimensions_m", "height_above_floor_m", "footprint_m2")}})
        if kind == "count":
            count = facts.count(words["object"])
            return Answer(f"There {'is' if count == 1 else 'are'} {count} {words['object']}.", 1.0,
                          {"kind": kind, "count": count})
        if kind == "distance":
            other = words["other"]
            between = facts.distance(name, other)
            return Answer(f"The {name} is {between['surface_distance_m']:.2f} m from the {other} (closest surfaces; "
                          f"{between['centroid_distance_m']:.2f} m between their centres).", 1.0,
                          {"kind": kind, "other": other,
                           **{k: between[k] for k in ("surface_distance_m", "centroid_distance_m")}})
        place = facts.location(name)
        support = {None: "", "floor": " on the floor"}.get(place["on"], f" on the {place['on']}")
        near = f", {place['near_distance_m']:.2f} m from the {place['near']}" if place["near"] else ""
        x, y, z = place["centroid"]
        return Answer(f"The {name} is{support}{near}, at ({x:.2f}, {y:.2f}, {z:.2f}) m in the map frame.", 1.0,
                      {"kind": kind, **place})


@hookimpl
def omnimap_vqa_models():
    return [PluginSpec("map_facts", MapFactsAnswerer, MapFactsConfig,
                       "answers colour, size, count, distance and where-is questions from the map's measurements")]
