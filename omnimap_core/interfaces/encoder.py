"""TextEncoder: captions -> fixed-size embeddings (the paper uses SBERT)."""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np


class TextEncoder(ABC):
    @property
    @abstractmethod
    def dim(self) -> int:
        """Embedding dimension D."""

    @abstractmethod
    def encode(self, texts: list[str]) -> np.ndarray:
        """float32 [len(texts), D], each row L2-normalised."""


class CachedTextEncoder(TextEncoder):
    """A TextEncoder that embeds each distinct caption once: captions repeat from frame to frame.
    Subclasses set ``self._dim`` and implement :meth:`_embed`."""

    _dim: int

    @property
    def dim(self) -> int:
        return self._dim

    @abstractmethod
    def _embed(self, texts: list[str]) -> np.ndarray:
        """float32 [len(texts), D], L2-normalised rows, for captions not embedded before."""

    def encode(self, texts: list[str]) -> np.ndarray:
        cache = self.__dict__.setdefault("_cache", {})  # created here: subclasses need not call __init__
        missing = sorted({t for t in texts if t not in cache})
        if missing:
            cache.update(zip(missing, np.asarray(self._embed(missing), dtype=np.float32), strict=True))
        if not texts:
            return np.zeros((0, self._dim), np.float32)
        return np.stack([cache[t] for t in texts])
