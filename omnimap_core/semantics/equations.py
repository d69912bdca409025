"""The paper's fusion equations, one function each (Section "Probabilistic Voxel Reconstructor").

Notation: G instances, D embedding dimensions, a mask's voxel region V_m with |V_m| = N voxels,
each voxel j with S (instance id, θ) slots.
"""

from __future__ import annotations

import torch


def geometric_similarity(
    slot_ids: torch.Tensor,
    slot_theta: torch.Tensor,
    num_instances: int,
    region: torch.Tensor | None = None,
    num_regions: int = 1,
) -> torch.Tensor:
    """Eq. (geo_sim): S_geo[γ] = mean over j in V_m of θ^j[γ].

    slot_ids: int64 [N, S] instance ids (-1 = empty slot); slot_theta: float [N, S] θ of those ids.
    Voxels of V_m without any count contribute θ = 0 to the mean. With ``region`` (int64 [N], the
    mask each voxel belongs to) the similarities of ``num_regions`` masks are computed at once.
    Returns float64 [G + 1] (or [num_regions, G + 1]) indexed by instance id (ids run 1..G;
    index 0 is unused).
    """
    width = num_instances + 1
    owner = torch.zeros(len(slot_ids), dtype=torch.long) if region is None else region
    valid = slot_ids >= 0
    flat = (owner[:, None] * width + slot_ids)[valid]
    sums = torch.bincount(flat, weights=slot_theta[valid].double(), minlength=num_regions * width)
    voxels = torch.bincount(owner, minlength=num_regions).double().clamp(min=1)
    result = sums.reshape(num_regions, width) / voxels[:, None]
    return result[0] if region is None else result


def embedding_similarity(codebook: torch.Tensor, embedding: torch.Tensor) -> torch.Tensor:
    """Eq. (fea_sim): S_emb[γ] = cos(f^γ, f^k). codebook float [G, D], embedding float [D] -> [G]
    (or embeddings [K, D] -> [K, G])."""
    c = codebook.double()
    e = embedding.double()
    if len(c) == 0:
        return torch.zeros(e.shape[:-1] + (0,), dtype=torch.float64)
    c = c / c.norm(dim=1, keepdim=True).clamp(min=1e-12)
    e = e / e.norm(dim=-1, keepdim=True).clamp(min=1e-12)
    return e @ c.T


def association_score(s_geo: torch.Tensor, s_emb: torch.Tensor, w_geo: float, w_emb: float) -> torch.Tensor:
    """A[γ] = w_geo S_geo[γ] + w_emb S_emb[γ] (the paper's weighted fusion; official weights 0.8 / 0.2)."""
    return w_geo * s_geo + w_emb * s_emb


def visibility_ratio(region_voxels: int, instance_voxels: int) -> float:
    """Eq. (vis_ratio): R = |V_m| / |{j : argmax θ^j = I}|, clipped to [0, 1].

    An instance with no voxel yet (``instance_voxels`` = 0) is fully visible: R = 1.
    """
    if instance_voxels <= 0:
        return 1.0
    return min(max(region_voxels / instance_voxels, 0.0), 1.0)


def credibility(score: float, ratio: float) -> float:
    """Eq. (credibility): w = A · R."""
    return score * ratio


def codebook_update(feature: torch.Tensor, weight: float, observation: torch.Tensor, credibility_w: float):
    """Eqs. (codebook_updating, codebook_weight): f ← (W f + w f^k) / (W + w); W ← W + w."""
    new_weight = weight + credibility_w
    if new_weight <= 0:
        return feature, weight
    return (weight * feature + credibility_w * observation) / new_weight, new_weight
