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
