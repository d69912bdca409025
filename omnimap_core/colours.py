"""Naming colours with the eleven basic colour terms (Berlin & Kay): for answers about objects
(``map_facts``) and for captions (``dataset_masks``' colour words)."""

from __future__ import annotations

import cv2
import numpy as np

#: the eleven basic colour terms (Berlin & Kay), each with the sRGB values the xkcd colour survey's
#: respondents gave it and its light and dark variants (xkcd.com/color/rgb, public domain): a
#: colour takes the term of its nearest prototype, so "sky blue" is blue, not pink
BASIC_COLOURS = {
    "red": ["#e50000", "#840000", "#ff474c"],
    "orange": ["#f97306", "#c65102", "#fdaa48"],
    "yellow": ["#ffff14", "#d5b60a", "#fffe7a", "#ceb301"],
    "green": ["#15b01a", "#033500", "#96f97b", "#89fe05", "#677a04"],
    "blue": ["#0343df", "#00035b", "#95d0fc", "#75bbfd", "#00ffff"],
    "purple": ["#7e1e9c", "#35063e", "#bf77f6", "#c79fef"],
    "pink": ["#ff81c0", "#cb416b", "#ffd1df", "#ff028d"],
    "brown": ["#653700", "#341c02", "#ad8150", "#d1b26f"],
    "grey": ["#929591", "#363737", "#d8dcd6"],
    "black": ["#000000"],
    "white": ["#ffffff"],
}

#: CIELAB chroma below which a colour is named by lightness only (black, grey, white); the
#: survey's greys have chroma <= 4, its least saturated chromatic prototype (light pink) 18
ACHROMATIC_CHROMA = 12.0
#: chroma by which a colour is one unit further from the prototypes on the other side of ACHROMATIC_CHROMA
CHROMA_SCALE = 40.0


def _lab(rgb: np.ndarray) -> np.ndarray:
    """CIELAB (L in 0..100) of sRGB colours in [0, 1], [N, 3] -> [N, 3] (OpenCV, D65)."""
    return cv2.cvtColor(np.asarray(rgb, np.float32).reshape(-1, 1, 3), cv2.COLOR_RGB2Lab).reshape(-1, 3).astype(np.float64)


def _rgb(hexcode: str) -> list[float]:
    return [int(hexcode[i:i + 2], 16) / 255.0 for i in (1, 3, 5)]


_NAMES = [name for name, codes in BASIC_COLOURS.items() for _ in codes]
_PROTOTYPES_LAB = _lab(np.array([_rgb(code) for codes in BASIC_COLOURS.values() for code in codes]))


def colour_distances(rgb) -> dict[str, float]:
    """How far ``rgb`` (3 numbers in [0, 1]) is from each basic colour term's nearest prototype.

    Muted colours are the rule in real rooms, and the survey's prototypes are saturated: by plain
    CIELAB distance a greyish purple is nearer "grey" than "purple". So chromatic prototypes are
    compared by hue angle (degrees / 180) plus lightness (|ΔL*| / 100), which separates brown from
    orange and pink from red, and achromatic ones (black, greys, white) by lightness alone; a colour
    on the other side of ACHROMATIC_CHROMA from a prototype pays |C*ab - ACHROMATIC_CHROMA| /
    CHROMA_SCALE more, so that names change continuously across it."""
    L, a, b = _lab(np.clip(np.asarray(rgb, np.float64), 0.0, 1.0))[0]
    chroma, hue = np.hypot(a, b), np.degrees(np.arctan2(b, a))
    distances = {name: float("inf") for name in BASIC_COLOURS}
    for name, (pL, pa, pb) in zip(_NAMES, _PROTOTYPES_LAB):
        chromatic = np.hypot(pa, pb) >= ACHROMATIC_CHROMA
        distance = abs(L - pL) / 100.0
        if chromatic:
            distance += abs((hue - np.degrees(np.arctan2(pb, pa)) + 180.0) % 360.0 - 180.0) / 180.0
        if chromatic != (chroma >= ACHROMATIC_CHROMA):
            distance += abs(chroma - ACHROMATIC_CHROMA) / CHROMA_SCALE
        distances[name] = min(distances[name], float(distance))
    return distances


def colour_name(rgb) -> str:
    """The basic colour term nearest ``rgb`` (:func:`colour_distances`)."""
    distances = colour_distances(rgb)
    return min(distances, key=distances.get)
