"""Naming colours with the eleven basic colour terms (Berlin & Kay): for answers about objects
(``map_facts``) and for captions (``dataset_masks``' colour words)."""

from __future__ import annotations

import cv2
import numpy as np

#: sRGB values of the eleven basic colour terms (Berlin & Kay) as the xkcd colour survey's
#: respondents named them (xkcd.com/color/rgb, public domain)
BASIC_COLOURS = {
    "red": "#e50000", "orange": "#f97306", "yellow": "#ffff14", "green": "#15b01a", "blue": "#0343df",
    "purple": "#7e1e9c", "pink": "#ff81c0", "brown": "#653700", "grey": "#929591", "black": "#000000",
    "white": "#ffffff",
}

#: CIELAB chroma below which a colour is named by lightness only (black, grey, white); the
#: survey's grey (#929591) has chroma 2, its least saturated chromatic term (brown) 41
ACHROMATIC_CHROMA = 12.0


def _lab(rgb: np.ndarray) -> np.ndarray:
    """CIELAB (L in 0..100) of sRGB colours in [0, 1], [N, 3] -> [N, 3] (OpenCV, D65)."""
    return cv2.cvtColor(np.asarray(rgb, np.float32).reshape(-1, 1, 3), cv2.COLOR_RGB2Lab).reshape(-1, 3).astype(np.float64)


_NAMES = list(BASIC_COLOURS)
_PROTOTYPES_LAB = _lab(np.array([[int(h[i:i + 2], 16) / 255.0 for i in (1, 3, 5)] for h in BASIC_COLOURS.values()]))


def colour_distances(rgb) -> dict[str, float]:
    """How far ``rgb`` (3 numbers in [0, 1]) is from each basic colour term, in CIELAB.

    Muted colours are the rule in real rooms, and the survey's prototypes are saturated: by plain
    CIELAB distance a greyish purple is nearer "grey" than "purple". So a colour with chroma
    C*ab >= ACHROMATIC_CHROMA is compared with the chromatic terms by hue angle (degrees / 180)
    plus lightness (|ΔL*| / 100), which separates brown from orange and pink from red; a colour
    below it with the achromatic terms by lightness alone. The other group is infinitely far."""
    L, a, b = _lab(np.clip(np.asarray(rgb, np.float64), 0.0, 1.0))[0]
    chroma, hue = np.hypot(a, b), np.degrees(np.arctan2(b, a))
    distances = {}
    for name, (pL, pa, pb) in zip(_NAMES, _PROTOTYPES_LAB):
        chromatic = np.hypot(pa, pb) >= ACHROMATIC_CHROMA
        if chromatic != (chroma >= ACHROMATIC_CHROMA):
            distances[name] = float("inf")
        elif chromatic:
            turn = abs((hue - np.degrees(np.arctan2(pb, pa)) + 180.0) % 360.0 - 180.0)
            distances[name] = float(turn / 180.0 + abs(L - pL) / 100.0)
        else:
            distances[name] = float(abs(L - pL) / 100.0)
    return distances


def colour_name(rgb) -> str:
    """The basic colour term nearest ``rgb`` (:func:`colour_distances`)."""
    distances = colour_distances(rgb)
    return min(distances, key=distances.get)
