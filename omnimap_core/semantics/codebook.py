"""The embedding codebook B: one fused caption embedding per instance (Algorithm 2)."""

from __future__ import annotations

import json
from collections import Counter

import numpy as np
import torch

from .equations import codebook_update


class Codebook:
    """Instance ids are 1, 2, 3, ... in creation order; row γ-1 holds instance γ."""

    #: weight W of a new instance's first feature (it is the only evidence: A = R = 1)
    INITIAL_WEIGHT = 1.0

    def __init__(self, dim: int):
        self.dim = dim
        self.embeddings = torch.zeros((0, dim), dtype=torch.float64)
        self.weights: list[float] = []
        self.captions: list[Counter] = []
        self.observations: list[int] = []
        #: semantic frames that viewed each instance (InstanceFusion.instances_in_view) or observed it, its first included
        self.views: list[int] = []

    def __len__(self) -> int:
        return len(self.weights)

    def add(self, embedding: torch.Tensor, caption: str) -> int:
        """Create an instance initialised with f^k (Algorithm 1's new-instance branch); return its id."""
        self.embeddings = torch.cat([self.embeddings, embedding.double()[None]])
        self.weights.append(self.INITIAL_WEIGHT)
        self.captions.append(Counter([caption]))
        self.observations.append(1)
        self.views.append(1)
        return len(self.weights)

    def update(self, instance_id: int, embedding: torch.Tensor, credibility_w: float, caption: str) -> None:
        i = instance_id - 1
        self.embeddings[i], self.weights[i] = codebook_update(self.embeddings[i], self.weights[i], embedding.double(), credibility_w)
        self.captions[i][caption] += 1
        self.observations[i] += 1

    def count_views(self, instance_ids) -> None:
        """One more view of each of these (distinct) instance ids."""
        for instance_id in np.asarray(instance_ids, np.int64).tolist():
            self.views[instance_id - 1] += 1

    def state(self) -> dict[str, np.ndarray]:
        """Arrays for ``codebook.npz``."""
        return {
            "instance_ids": np.arange(1, len(self) + 1, dtype=np.int64),
            "embeddings": self.embeddings.float().numpy(),
            "weights": np.asarray(self.weights, np.float64),
            "observations": np.asarray(self.observations, np.int64),
            "views": np.asarray(self.views, np.int64),
            # JSON object per instance: caption -> times seen, most frequent first
            "captions": np.array([json.dumps(dict(caps.most_common())) for caps in self.captions], dtype=str),
        }

    def state_dict(self) -> dict[str, np.ndarray]:
        """Everything, exactly: float64 embeddings, and the captions' counts in first-seen order
        (which breaks ties of ``most_common``)."""
        return {"embeddings": self.embeddings.numpy(), "weights": np.asarray(self.weights, np.float64),
                "observations": np.asarray(self.observations, np.int64),
                "views": np.asarray(self.views, np.int64),
                "captions": np.array(json.dumps([list(caps.items()) for caps in self.captions]))}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        self.embeddings = torch.from_numpy(state["embeddings"]).double().reshape(-1, self.dim)
        self.weights = [float(w) for w in state["weights"]]
        self.observations = [int(o) for o in state["observations"]]
        # states saved before views were counted: the observed frames are the views known
        self.views = [int(v) for v in state["views"]] if "views" in state else list(self.observations)
        self.captions = [Counter(dict(pairs)) for pairs in json.loads(str(state["captions"][()]))]
