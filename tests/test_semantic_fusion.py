"""The fusion equations and the counting sensor model against hand-computed cases."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch

from omnimap_core.interfaces import InstanceMask
from omnimap_core.keytable import pack_keys
from omnimap_core.semantics import fusion_kernel
from omnimap_core.semantics.codebook import Codebook
from omnimap_core.semantics.equations import (
    association_score,
    codebook_update,
    credibility,
    embedding_similarity,
    geometric_similarity,
    visibility_ratio,
)
from omnimap_core.interfaces.errors import ConfigError
from omnimap_core.semantics.export import check_export_settings, exported_instances, required_observations
from omnimap_core.semantics.fusion import FusionConfig, FrameVoxels, InstanceFusion
from omnimap_core.semantics.instance_voxels import InstanceVoxelMap

from .test_volumetric_backends import plane_frame

KERNEL_REASON = fusion_kernel.library()[1]
needs_kernel = pytest.mark.skipif(KERNEL_REASON is not None, reason=f"compiled fusion loops unavailable: {KERNEL_REASON}")


def test_geometric_similarity_is_the_mean_theta_over_the_region():
    ids = torch.tensor([[1, 2, -1], [2, -1, -1], [-1, -1, -1]])  # third voxel: never labelled
    theta = torch.tensor([[0.75, 0.25, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]], dtype=torch.float64)
    s = geometric_similarity(ids, theta, num_instances=3)
    np.testing.assert_allclose(s.numpy(), [0.0, 0.25, 1.25 / 3, 0.0])


def test_embedding_similarity_and_score():
    book = torch.tensor([[1.0, 0.0], [0.0, 2.0], [1.0, 1.0]])
    np.testing.assert_allclose(embedding_similarity(book, torch.tensor([3.0, 0.0])).numpy(), [1.0, 0.0, np.sqrt(0.5)])
    assert association_score(torch.tensor(0.5), torch.tensor(0.9), 0.8, 0.2).item() == pytest.approx(0.58)


def test_visibility_ratio_and_credibility():
    assert visibility_ratio(30, 120) == 0.25
    assert visibility_ratio(200, 100) == 1.0  # clipped
    assert visibility_ratio(10, 0) == 1.0  # an instance without voxels yet
    assert credibility(0.58, 0.25) == pytest.approx(0.145)


def test_codebook_update_is_a_credibility_weighted_mean():
    f, W = codebook_update(torch.tensor([1.0, 0.0]), 2.0, torch.tensor([0.0, 1.0]), 0.5)
    np.testing.assert_allclose(f.numpy(), [0.8, 0.2])
    assert W == 2.5
    book = Codebook(dim=2)
    gid = book.add(torch.tensor([1.0, 0.0]), "a chair")
    book.update(gid, torch.tensor([0.0, 1.0]), 1.0, "a red chair")
    np.testing.assert_allclose(book.embeddings[0].numpy(), [0.5, 0.5])
    assert book.weights == [2.0] and book.observations == [2]
    assert set(book.captions[0]) == {"a chair", "a red chair"}


def keys(*rows):
    return torch.tensor(rows, dtype=torch.long)


class TestCountingSensorModel:
    def test_counts_and_theta(self):
        m = InstanceVoxelMap(slots=3)
        k = keys([1, 2, 3])
        for instance_id in (1, 1, 2, 1, 2, 1, 1):
            m.observe(k, instance_id)
        ids, theta = m.theta(k)
        assert ids[0].tolist() == [1, 2, -1]
        np.testing.assert_allclose(theta[0].numpy(), [5 / 7, 2 / 7, 0])
        _, label, confidence = m.labels()
        assert label.tolist() == [1] and confidence.item() == pytest.approx(5 / 7)

    def test_overflow_slot_policy(self):
        m = InstanceVoxelMap(slots=2)
        k = keys([0, 0, 0])
        for instance_id in (1, 1, 1, 2):
            m.observe(k, instance_id)
        m.observe(k, 3)  # slots full; id 2 has a single count: replaced, its count goes to overflow
        ids, theta = m.theta(k)
        assert ids[0].tolist() == [1, 3] and m.overflow.tolist() == [1]
        np.testing.assert_allclose(theta[0].numpy(), [3 / 5, 1 / 5])
        m.observe(k, 3)  # now both slots hold > 1 ...
        m.observe(k, 4)  # ... so a new id only adds to overflow
        ids, theta = m.theta(k)
        assert ids[0].tolist() == [1, 3] and m.overflow.tolist() == [2]
        np.testing.assert_allclose(theta[0].numpy(), [3 / 7, 2 / 7])
        assert int(m.counts.sum() + m.overflow.sum()) == 7  # Σα = number of observations

    def test_counts_do_not_saturate(self):
        m = InstanceVoxelMap()
        k = keys([5, 5, 5], [6, 6, 6])
        for _ in range(300):
            m.observe(k, 1)
        m.observe(k[:1], 2)
        assert m.counts[:, 0].tolist() == [300, 300]
        _, theta = m.theta(k)
        assert theta[0, 0].item() == pytest.approx(300 / 301)

    def test_unknown_voxels_have_no_instance(self):
        ids, theta = InstanceVoxelMap().theta(keys([9, 9, 9]))
        assert (ids == -1).all() and (theta == 0).all()

    def test_voxels_per_instance(self):
        m = InstanceVoxelMap()
        m.observe(keys([0, 0, 0], [1, 0, 0], [2, 0, 0]), 1)
        m.observe(keys([2, 0, 0]), 2)
        m.observe(keys([2, 0, 0]), 2)
        assert m.voxels_per_instance(2).tolist() == [0, 2, 1]


def unit(v):
    v = np.asarray(v, np.float32)
    return v / np.linalg.norm(v)


def reference_region(frame, mask, voxel_size, sigmas=3.0, min_spread=0.05):
    """V_m of one mask in float64, one pixel at a time: the independent reference of mask_regions."""
    codes = set()
    v, u = np.nonzero(mask & (frame.depth > 0))
    if len(v) == 0:
        return []
    d = frame.depth[v, u].astype(np.float64)
    median = np.median(d)
    spread = max(sigmas * 1.4826 * np.median(np.abs(d - median)), min_spread)
    K, T = frame.K, frame.T_world_cam
    for ui, vi, di in zip(u, v, d):
        if abs(di - median) > spread:
            continue
        camera = np.array([(ui - K[0, 2]) / K[0, 0] * di, (vi - K[1, 2]) / K[1, 1] * di, di])
        key = np.floor((T[:3, :3] @ camera + T[:3, 3]) / voxel_size + 0.5).astype(np.int64)
        codes.add(int(pack_keys(torch.from_numpy(key[None]))[0]))
    return sorted(codes)


def noisy_frame_and_masks(seed: int):
    """Depth with holes and far outliers, a general pose, overlapping random masks and an empty one."""
    rng = np.random.default_rng(seed)
    frame = plane_frame()
    frame.depth[:] = rng.uniform(1.5, 2.5, frame.depth.shape).astype(np.float32)
    frame.depth[rng.random(frame.depth.shape) < 0.1] = 0.0  # no depth
    frame.depth[rng.random(frame.depth.shape) < 0.05] = 9.0  # outliers
    angle = 0.3
    frame.T_world_cam[:3, :3] = [[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]]
    frame.T_world_cam[:3, 3] = [0.4, -0.2, 1.0]
    masks = [rng.random(frame.depth.shape) < 0.3 for _ in range(3)] + [np.zeros(frame.depth.shape, bool)]
    masks[1][:20, :20] = masks[0][:20, :20] = True  # overlapping
    return frame, masks


@pytest.mark.parametrize("compiled", [True, False])
def test_mask_regions_match_a_per_pixel_float64_reference(registry, compiled):
    volume = registry.build("volumetric", {"name": "open3d_tsdf"})
    frame, masks = noisy_frame_and_masks(3)
    fusion = InstanceFusion(FusionConfig(compiled=compiled), embedding_dim=3)
    assert (fusion.kernel is not None) == (compiled and KERNEL_REASON is None)
    codes, owner = fusion.mask_regions(frame, [InstanceMask(m, "x", embedding=unit([1, 0, 0])) for m in masks], volume)
    for k, mask in enumerate(masks):
        reference = reference_region(frame, mask, volume.voxel_size)
        got = codes[owner == k].tolist()
        assert got == sorted(got)
        # float32 back-projection may round a point lying within 1e-6 of a voxel boundary the other way
        assert len(set(got) ^ set(reference)) <= max(1, len(reference) // 500), k
    assert (owner == 3).sum() == 0


@needs_kernel
def test_compiled_loops_equal_their_numpy_reference(registry):
    volume = registry.build("volumetric", {"name": "open3d_tsdf"})
    # a plane: constant depth (median ties, MAD 0) and neighbouring pixels sharing voxels, with
    # block masks on the first row and column, overlapping, and one beyond the plane's edge
    plane = plane_frame()
    plane.depth[:, 70:] = 0.0
    blocks = [np.zeros((60, 80), bool) for _ in range(4)]
    blocks[0][:30, :40] = blocks[1][20:, :] = blocks[2][:, 65:] = blocks[3][0, :] = True
    # the kernel marks the voxels of a box up to 16x the image in a byte map (the whole plane in
    # view: a thin box) and sorts those of larger boxes (the others, whose pixels without depth
    # sit at the camera centre)
    cases = [noisy_frame_and_masks(seed) for seed in range(4)] + [(plane, blocks), (plane_frame(), blocks)]
    byte_map = []
    for frame, masks in cases:
        instance_masks = [InstanceMask(m, "x", embedding=unit([1, 0, 0])) for m in masks]
        compiled, reference = (InstanceFusion(FusionConfig(compiled=c), embedding_dim=3).mask_regions(frame, instance_masks, volume)
                               for c in (True, False))
        assert all(np.array_equal(a, b) for a, b in zip(compiled, reference))
        compiled, reference = (InstanceFusion(FusionConfig(compiled=c), embedding_dim=3).frame_voxels(frame, volume).voxels
                               for c in (True, False))
        linear, _, extent = InstanceFusion(FusionConfig(), embedding_dim=3).pixel_voxels(frame, volume)
        byte_map.append(bool(np.prod(extent) <= 16 * linear.size))
        assert np.array_equal(compiled, reference) and np.array_equal(reference, np.unique(linear[linear >= 0]))
    assert byte_map == [False] * 5 + [True]
    # either side of the kernel's byte-map bound, with repeats far apart in raster order
    kernel = fusion_kernel.library()[0]
    pixels = np.array([7, -1, 3, 7, 0, 3, 11, -1, 7, 0, 11, 5], np.int64)
    for box_size in (16 * len(pixels), 16 * len(pixels) + 1):
        assert fusion_kernel.frame_voxels(kernel, pixels, 4, box_size).tolist() == [0, 3, 5, 7, 11]
    for compiled in (True, False):
        codes, owner = InstanceFusion(FusionConfig(compiled=compiled), embedding_dim=3).mask_regions(plane, [], volume)
        assert len(codes) == len(owner) == 0
    # the counting update: rows repeated within a call, every slot-policy branch (slots 2 and 3)
    g = torch.Generator().manual_seed(2)
    for slots in (2, 3):
        maps = [InstanceVoxelMap(slots, fusion_kernel.library()[0]), InstanceVoxelMap(slots)]
        for _ in range(40):
            rows = torch.randint(0, 30, (50,), generator=g)
            ids = torch.randint(1, 7, (50,), generator=g)
            for m in maps:
                if len(m) < 30:
                    m.append(torch.arange(30))
                m.observe_rows(rows, ids)
        (a, b) = maps
        assert torch.equal(a.ids, b.ids) and torch.equal(a.counts, b.counts) and torch.equal(a.overflow, b.overflow)
        assert torch.equal(a.voxels_per_instance(6), b.voxels_per_instance(6))
        assert int(a.overflow.sum()) > 0  # the overflow branches ran
        rows_and_absent = torch.cat([torch.arange(30), torch.tensor([-1, 3, -1])])
        _, labels, _ = b.labels()
        by_hand = np.bincount(labels[rows_and_absent[rows_and_absent >= 0]].numpy(), minlength=7)
        assert a.label_counts(rows_and_absent, 6).tolist() == b.label_counts(rows_and_absent, 6).tolist() == by_hand.tolist()


def test_without_a_compiler_the_fusion_runs_its_numpy_reference(monkeypatch, registry, caplog):
    monkeypatch.setenv("CXX", "no-such-compiler-omnimap")
    fusion_kernel.library.cache_clear()
    try:
        with caplog.at_level(logging.WARNING):
            fusion = InstanceFusion(FusionConfig(), embedding_dim=3)
    finally:
        monkeypatch.undo()
        fusion_kernel.library.cache_clear()
    assert fusion.kernel is None and fusion.voxels.kernel is None
    assert "compiled loops unavailable (no C++ compiler found ('no-such-compiler-omnimap'" in caplog.text
    volume = registry.build("volumetric", {"name": "open3d_tsdf"})
    frame = plane_frame()
    volume.integrate(frame)
    (association,) = fusion.integrate(frame, [InstanceMask(np.ones((60, 80), bool), "a", embedding=unit([1, 0, 0]))], volume)
    assert association.is_new and association.region_voxels > 0


@pytest.mark.parametrize("strategy", ["probabilistic", "iou"])
def test_fusion_associates_repeated_observations_and_separates_new_ones(registry, strategy):
    volume = registry.build("volumetric", {"name": "open3d_tsdf"})
    frame = plane_frame()
    volume.integrate(frame)
    left = np.zeros((60, 80), bool)
    left[:, :40] = True
    chair, table = unit([1, 0, 0]), unit([0, 1, 0])
    fusion = InstanceFusion(FusionConfig(strategy=strategy), embedding_dim=3)
    first = fusion.integrate(frame, [InstanceMask(left, "chair", embedding=chair), InstanceMask(~left, "table", embedding=table)], volume)
    assert [a.instance_id for a in first] == [1, 2] and all(a.is_new for a in first)
    again = fusion.integrate(frame, [InstanceMask(~left, "a table", embedding=table), InstanceMask(left, "chair", embedding=chair)], volume)
    assert [a.instance_id for a in again] == [2, 1] and not any(a.is_new for a in again)
    # S_geo = 1 for the probabilistic map (every voxel only ever saw id 2), IoU = 1 for the baseline
    assert again[0].score == pytest.approx(0.8 * 1.0 + 0.2 * 1.0)
    assert len(fusion.codebook) == 2 and fusion.codebook.observations == [2, 2]


def test_probabilistic_association_survives_a_one_off_mislabel(registry):
    """A mask merging both halves once (under-segmentation) does not erase the two instances."""
    volume = registry.build("volumetric", {"name": "open3d_tsdf"})
    frame = plane_frame()
    volume.integrate(frame)
    left = np.zeros((60, 80), bool)
    left[:, :40] = True
    a, b = unit([1, 0, 0]), unit([0, 1, 0])
    fusion = InstanceFusion(FusionConfig(), embedding_dim=3)
    for _ in range(3):
        fusion.integrate(frame, [InstanceMask(left, "a", embedding=a), InstanceMask(~left, "b", embedding=b)], volume)
    merged = fusion.integrate(frame, [InstanceMask(np.ones_like(left), "a", embedding=a)], volume)
    assert merged[0].instance_id == 1 and not merged[0].is_new  # S_geo ≈ 0.5 · 0.8 + 0.2 > 0.4
    keys_, labels, _ = fusion.voxels.labels()
    x = keys_[:, 0].numpy() * 0.03
    assert set(labels[x > 0.3].tolist()) == {2}  # right half keeps id 2: counts 3 vs 1


def test_segmentation_metrics_of_a_known_confusion_matrix():
    from omnimap_core.semantics.evaluation import confusion_matrix, segmentation_metrics

    gt = np.array([0, 0, 0, 0, 1, 1, 2, 2, 2, 2])
    pred = np.array([0, 0, 0, 1, 1, 1, 2, 2, 0, -1])  # one unassigned point of class 2
    matrix = confusion_matrix(gt, pred, 3)
    assert matrix.tolist() == [[3, 1, 0], [0, 2, 0], [1, 0, 2]]
    m = segmentation_metrics(matrix, gt_counts=np.bincount(gt))
    iou = [3 / (4 + 4 - 3), 2 / (2 + 3 - 2), 2 / (4 + 2 - 2)]
    acc = [3 / 4, 2 / 2, 2 / 4]
    freq = [0.4, 0.2, 0.4]
    assert m["mIoU"] == pytest.approx(np.mean(iou)) and m["fIoU"] == pytest.approx(np.dot(freq, iou))
    assert m["mAcc"] == pytest.approx(np.mean(acc)) and m["fAcc"] == pytest.approx(np.dot(freq, acc))


def test_label_transfer_nearest_and_vote():
    from omnimap_core.semantics.evaluation import transfer_labels

    map_points = np.array([[0.0, 0, 0], [1.0, 0, 0], [1.1, 0, 0], [1.2, 0, 0]])
    labels = np.array([5, 7, 8, 8])
    gt = np.array([[0.1, 0, 0], [1.05, 0, 0]])
    assert transfer_labels(map_points, labels, gt).tolist() == [5, 7]
    assert transfer_labels(map_points, labels, gt, k=3)[1] == 8


def test_incremental_instance_sizes_match_a_full_recount():
    g = torch.Generator().manual_seed(1)
    m = InstanceVoxelMap(slots=2)
    for _ in range(60):
        region = torch.unique(torch.randint(0, 6, (20, 3), generator=g), dim=0)
        m.observe(region, int(torch.randint(1, 5, (1,), generator=g)))
    _, labels, _ = m.labels()
    assert m.voxels_per_instance(4).tolist() == torch.bincount(labels[labels >= 0], minlength=5).tolist()


def test_bad_fusion_settings_name_their_key():
    from omnimap_core.interfaces.errors import ConfigError

    with pytest.raises(ConfigError, match="fusion.strategy: must be 'probabilistic' or 'iou', got 'vote'"):
        InstanceFusion(FusionConfig(strategy="vote"), embedding_dim=3)
    with pytest.raises(ConfigError, match="fusion.slots: must be >= 1"):
        InstanceFusion(FusionConfig(slots=0), embedding_dim=3)


# --- the wiring between the equations: each case decided by one term -------------------------
def columns(first: int, last: int) -> np.ndarray:
    """A mask of the plane frame's pixel columns first..last-1 (60 x 80 pixels, ~1 voxel each)."""
    mask = np.zeros((60, 80), bool)
    mask[:, first:last] = True
    return mask


def fused_plane(registry, config: FusionConfig, masks):
    """The plane frame, its volume, and a fusion that has integrated ``masks`` once."""
    volume = registry.build("volumetric", {"name": "open3d_tsdf"})
    frame = plane_frame()
    volume.integrate(frame)
    fusion = InstanceFusion(config, embedding_dim=3)
    first = fusion.integrate(frame, masks, volume)
    return frame, volume, fusion, first


def test_geometry_outweighs_a_contradicting_caption(registry):
    """A mask over instance 1's voxels whose caption embedding is instance 2's: A(1) = 0.8 * 1 +
    0.2 * 0 = 0.8 against A(2) = 0.2, so it joins instance 1. Bug caught (checked): w_geo and w_emb
    swapped in the association score (it then joins instance 2)."""
    a, b = unit([1, 0, 0]), unit([0, 1, 0])
    frame, volume, fusion, _ = fused_plane(registry, FusionConfig(), [InstanceMask(columns(0, 40), "a", embedding=a),
                                                                     InstanceMask(columns(40, 80), "b", embedding=b)])
    second = fusion.integrate(frame, [InstanceMask(columns(0, 40), "b", embedding=b)], volume)
    assert second[0].instance_id == 1 and second[0].score == pytest.approx(0.8)


def test_a_score_exactly_at_the_threshold_starts_a_new_instance(registry):
    """The paper associates only above ξ (A > ξ). With ξ set to exactly the score a half-overlapping
    mask reaches, it starts a new instance; with ξ one float below, it joins. Bug caught (checked):
    ``>=`` against ξ."""
    a = unit([1, 0, 0])
    overlap = InstanceMask(columns(20, 60), "a", embedding=unit([1, 1, 0]))
    frame, volume, probe, _ = fused_plane(registry, FusionConfig(threshold=0.0), [InstanceMask(columns(0, 40), "a", embedding=a)])
    score = probe.integrate(frame, [overlap], volume)[0].score
    assert 0.3 < score < 0.7  # S_geo ~ 0.5, S_emb = cos 45°
    for threshold, joins in ((score, False), (float(np.nextafter(score, -np.inf)), True)):
        frame, volume, fusion, _ = fused_plane(registry, FusionConfig(threshold=threshold), [InstanceMask(columns(0, 40), "a", embedding=a)])
        result = fusion.integrate(frame, [overlap], volume)[0]
        assert result.score == score or result.is_new
        assert (result.instance_id == 1) == joins and result.is_new != joins


def test_an_instance_not_in_view_is_not_joined_by_its_caption_alone(registry):
    """With the embedding weight high enough to pass ξ alone (w_emb = 0.5 > ξ = 0.4), a mask whose
    voxels hold no instance yet (S_geo = 0 for all) and whose caption is instance 1's still starts a
    new instance: the map has not seen instance 1 there. Bug caught (checked): the "seen" check
    (S_geo > 0) removed, which merges it into instance 1 on the caption."""
    a = unit([1, 0, 0])
    frame, volume, fusion, _ = fused_plane(registry, FusionConfig(w_geo=0.5, w_emb=0.5),
                                           [InstanceMask(columns(0, 40), "a", embedding=a)])
    elsewhere = fusion.integrate(frame, [InstanceMask(columns(50, 80), "a", embedding=a)], volume)
    assert elsewhere[0].is_new and elsewhere[0].instance_id == 2


def test_a_partial_view_updates_the_codebook_by_its_visibility(registry):
    """A mask seeing half of instance 1's voxels (R = |V_m| / |V_1| ~ 0.5), with score A = 1:
    credibility w = A R, so the codebook weight becomes 1 + R and the embedding the w-weighted mean
    of the old and the new one. R from the two masks' voxel counts. Bugs caught (checked):
    credibility without R (weight 2), the arguments of visibility_ratio swapped (R clipped to 1:
    weight 2)."""
    a, b = unit([1, 0, 0]), unit([0, 1, 0])
    frame, volume, fusion, first = fused_plane(registry, FusionConfig(), [InstanceMask(columns(0, 40), "a", embedding=a)])
    half = fusion.integrate(frame, [InstanceMask(columns(0, 20), "a", embedding=a)], volume)[0]
    assert half.instance_id == 1 and half.score == pytest.approx(1.0)
    ratio = half.region_voxels / first[0].region_voxels
    assert 0.4 < ratio < 0.6
    assert fusion.codebook.weights[0] == pytest.approx(1.0 + ratio)
    turned = fusion.integrate(frame, [InstanceMask(columns(0, 40), "a", embedding=b)], volume)[0]
    w = turned.score * min(turned.region_voxels / first[0].region_voxels, 1.0)  # instance 1 still holds its 40 columns
    expected = ((1.0 + ratio) * a + w * b) / (1.0 + ratio + w)
    np.testing.assert_allclose(fusion.codebook.embeddings[0].numpy(), expected, atol=1e-6)


# --- which frames are semantic -------------------------------------------------------------------
def poses_along(steps: int, step_m: float = 0.0, turn_deg: float = 0.0) -> list[np.ndarray]:
    """Camera-to-world poses moving ``step_m`` along x and turning ``turn_deg`` about z per frame."""
    poses = []
    for k in range(steps):
        a = np.radians(turn_deg * k)
        T = np.eye(4)
        T[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
        T[0, 3] = step_m * k
        poses.append(T)
    return poses


def test_the_motion_cadence_takes_a_frame_per_distance_or_turn_and_replays_its_state():
    """5 cm steps against a 20 cm threshold: every 4th frame; 6 degree turns against 15: every 3rd
    (18 degrees); the frame cadence counts indices. After a replay of the first frames, the rest
    are chosen as without it (a resumed map). Bug caught: the turn taken from the translation, the
    threshold compared the wrong way, the replay not restoring the last semantic pose."""
    from omnimap_core.semantics.cadence import SemanticCadence

    walk = SemanticCadence("motion", 5, 0.2, 15.0)
    assert [k for k, T in enumerate(poses_along(13, step_m=0.05)) if walk.due(k, T)] == [0, 4, 8, 12]
    turn = SemanticCadence("motion", 5, 0.2, 15.0)
    assert [k for k, T in enumerate(poses_along(10, turn_deg=6.0)) if turn.due(k, T)] == [0, 3, 6, 9]
    frames = SemanticCadence("frames", 5, 0.2, 15.0)
    assert [k for k, T in enumerate(poses_along(11)) if frames.due(k, T)] == [0, 5, 10]
    poses = poses_along(20, step_m=0.03, turn_deg=2.0)
    live = SemanticCadence("motion", 5, 0.2, 15.0)
    chosen = [k for k, T in enumerate(poses) if live.due(k, T)]
    resumed = SemanticCadence("motion", 5, 0.2, 15.0)
    resumed.replay(range(9), poses[:9])
    assert [k for k in range(9, 20) if resumed.due(k, poses[k])] == [k for k in chosen if k >= 9]
    with pytest.raises(Exception, match="fusion.cadence: must be one of frames, motion"):
        SemanticCadence("sometimes", 5, 0.2, 15.0)


@pytest.mark.parametrize("cadence", ["motion", "frames"])
def test_the_motion_cadence_fuses_as_many_views_of_a_sparser_sequence(registry, cadence):
    """The same turn of the room sampled with 30 and 60 frames (12 and 6 degrees a frame): the
    frame cadence fuses twice as many semantic frames of the denser one (6, 12); the motion cadence
    one every 15 degrees or more, i.e. every 2nd frame (24 degrees: 15) and every 3rd (18 degrees:
    20), a ratio the sampling bounds by (15 + 12) / (15 + 6). Bug caught: the motion cadence
    counting frames, or its state reset every frame (every frame semantic)."""
    from omnimap_core.mapper import Mapper
    from omnimap_plugins.datasets.synthetic import SyntheticConfig, SyntheticSource

    counts = []
    for frames in (30, 60):
        mapper = Mapper.from_overrides(["experiment=tiny", f"dataset.num_frames={frames}", "segmenter=dataset_masks", "encoder=sbert",
                                        f"fusion.cadence={cadence}"], registry)
        for frame in SyntheticSource(SyntheticConfig(width=160, height=120, focal=130.0, num_frames=frames, novel_views=0)):
            mapper.integrate(frame)
        counts.append(len(mapper.masks_per_semantic_frame))
    if cadence == "motion":
        assert counts == [15, 20], counts
    else:
        assert counts == [6, 12], counts


def test_a_resumed_map_keeps_the_motion_cadence(registry, tmp_path):
    """Saved after 7 of 40 frames (9 degrees a frame: every 2nd is semantic), loaded and continued:
    the same semantic frames as one run.
    Bug caught (checked): the cadence not rebuilt from the camera track on load (the first frame
    after loading then counts as semantic)."""
    from omnimap_core.mapper import Mapper
    from omnimap_plugins.datasets.synthetic import SyntheticConfig, SyntheticSource

    overrides = ["experiment=tiny", "dataset.num_frames=40", "segmenter=dataset_masks", "encoder=sbert", "fusion.cadence=motion",
                 "eval.enabled=false"]
    frames = list(SyntheticSource(SyntheticConfig(width=160, height=120, focal=130.0, num_frames=40, novel_views=0)))
    whole = Mapper.from_overrides(overrides, registry)
    for frame in frames:
        whole.integrate(frame)
    first = Mapper.from_overrides(overrides, registry)
    for frame in frames[:7]:
        first.integrate(frame)
    first.save(tmp_path / "map")
    resumed = Mapper.load(tmp_path / "map", registry)
    for frame in frames[7:]:
        resumed.integrate(frame)
    assert resumed.masks_per_semantic_frame == whole.masks_per_semantic_frame
    assert len(whole.masks_per_semantic_frame) == 20


# --- views and the visibility-normalised export ---------------------------------------------------

def test_required_observations_by_hand():
    views = np.array([1, 2, 3, 4, 5, 6, 40])
    # ceil(0.5 v) = 1, 1, 2, 2, 3, 3, 20 -> at least 2, at most 3
    assert required_observations(views, 3, 0.5, 2).tolist() == [2, 2, 2, 2, 3, 3, 3]
    assert required_observations(views, 3, None, 2).tolist() == [3] * 7  # the official fixed count
    assert required_observations(np.array([10]), 5, 0.3, 1).tolist() == [3]  # 0.3 * 10 is 3, not 3.0000000000000004
    with pytest.raises(ConfigError, match=r"fusion.min_observations_floor: must be in \[1, fusion.min_observations=3\], got 4"):
        check_export_settings(3, 0.5, 4)
    with pytest.raises(ConfigError, match=r"fusion.min_observed_share: must be in \(0, 1\] or null, got 0"):
        check_export_settings(3, 0, 2)


class Settings:
    """The export keys of a run's ``fusion`` section."""

    def __init__(self, min_observed_share=0.5, min_observations=3, min_observations_floor=2, min_voxels=15):
        self.min_observed_share, self.min_observations = min_observed_share, min_observations
        self.min_observations_floor, self.min_voxels = min_observations_floor, min_voxels


def half(side: str) -> np.ndarray:
    mask = np.zeros((60, 80), bool)
    mask[:, :40] = True
    return mask if side == "left" else ~mask


@pytest.mark.parametrize("strategy, compiled", [("probabilistic", True), ("probabilistic", False), ("iou", True)])
def test_views_count_the_semantic_frames_that_could_see_an_instance_and_decide_its_export(registry, strategy, compiled):
    """A plane seen by a camera that pans away (plane_frame: 2.67 m of the plane in view).
    Frames 0-1 at x = 0: A (left half) masked in both, B (right half) in frame 0 only. Frames
    2-7 at x = 2.7, which sees neither: C (left half there) masked in frames 2-3 but visible in
    all six (frame 4 has no mask at all), E (right half) masked in frames 5-7. So A has 2
    observations of 2 views (exported by the share rule, not by the fixed 3), B 1 of 2 (never:
    the floor), C 2 of 6 (not: it was missed where it could be seen), E 3 of 3.

    Bugs caught: views not counted on a frame without masks, or without a mask that associates
    (C's views), a view counted for every instance of the map (A's), the rule's cap or floor
    dropped, the share ignored (A not exported); the same for the numpy loops and the IoU
    baseline's hard labels."""
    volume = registry.build("volumetric", {"name": "open3d_tsdf"})
    fusion = InstanceFusion(FusionConfig(strategy=strategy, compiled=compiled), embedding_dim=3)
    a, b, c, e = unit([1, 0, 0]), unit([0, 1, 0]), unit([0, 0, 1]), unit([1, 1, 0])
    schedule = [(0.0, [("left", a), ("right", b)]), (0.0, [("left", a)]),
                (2.7, [("left", c)]), (2.7, [("left", c)]), (2.7, []), (2.7, [("right", e)]), (2.7, [("right", e)]), (2.7, [("right", e)])]
    for index, (x, masks) in enumerate(schedule):
        frame = plane_frame(x, index)
        volume.integrate(frame)
        fusion.integrate(frame, [InstanceMask(half(side), "x", embedding=f) for side, f in masks], volume)
    assert len(fusion.codebook) == 4  # A, B, C, E: ids 1-4
    assert fusion.codebook.observations == [2, 1, 2, 3]
    assert fusion.codebook.views == [2, 2, 6, 3]
    assert exported_instances(fusion, Settings()).tolist() == [1, 4]
    assert exported_instances(fusion, Settings(min_observed_share=None)).tolist() == [4]  # official: 3 observations
    assert exported_instances(fusion, Settings(min_observed_share=None, min_observations=2,
                                               min_observations_floor=2)).tolist() == [1, 3, 4]
    state = fusion.codebook.state_dict()
    restored = Codebook(3)
    restored.load_state_dict(state)
    assert restored.views == [2, 2, 6, 3]
    del state["views"]  # saved before views were counted: its observed frames are the views known
    restored.load_state_dict(state)
    assert restored.views == [2, 1, 2, 3]


@pytest.mark.parametrize("fraction, viewed", [(0.25, []), (0.1, [1])])
def test_a_frame_views_an_instance_when_its_depth_lands_in_enough_of_its_voxels(registry, fraction, viewed):
    """Instance 1 is the left half of the plane seen from x = 0 (x in [-1.33, 0]); the camera at
    x = 1.1 sees x in [-0.23, 2.43]: about 17 % of it. Bugs caught: the fraction's comparison
    turned round, the frame's voxels counted whatever their instance. Then a mask of the
    image's first six columns (x < 0 there: instance 1's part in view) is associated with it:
    that frame is a view whatever the fraction, and only one (a view not counted for an
    associated instance the depth covers too little of, or counted twice where it does)."""
    volume = registry.build("volumetric", {"name": "open3d_tsdf"})
    fusion = InstanceFusion(FusionConfig(view_fraction=fraction), embedding_dim=3)
    first = plane_frame(0.0, 0)
    volume.integrate(first)
    fusion.integrate(first, [InstanceMask(half("left"), "x", embedding=unit([1, 0, 0]))], volume)
    moved = plane_frame(1.1, 1)
    volume.integrate(moved)
    assert fusion.instances_in_view(fusion.frame_voxels(moved, volume)).tolist() == viewed
    assert fusion.instances_in_view(fusion.frame_voxels(first, volume)).tolist() == [1]
    edge = np.zeros((60, 80), bool)
    edge[:, :6] = True
    (association,) = fusion.integrate(moved, [InstanceMask(edge, "x", embedding=unit([1, 0, 0]))], volume)
    assert association.instance_id == 1 and not association.is_new
    assert fusion.codebook.observations == [2] and fusion.codebook.views == [2]


@pytest.mark.parametrize("strategy, compiled", [("probabilistic", True), ("probabilistic", False), ("iou", True)])
def test_a_view_needs_the_fraction_of_an_instance_and_min_region_voxels(strategy, compiled):
    """Hand-labelled voxels: instance 1 has 20, 2 has 8, 3 has 40; the frame's voxels are 5 of
    1's (exactly a quarter: a view), 4 of 2's (half of it, but below min_region_voxels = 5),
    9 of 3's (0.225) and 6 the map does not have. Bugs caught: > for >=, min_region_voxels
    left out, unknown voxels counted, labels of the IoU baseline's map misread."""
    fusion = InstanceFusion(FusionConfig(strategy=strategy, compiled=compiled, view_fraction=0.25, min_region_voxels=5),
                            embedding_dim=3)
    codes = pack_keys(torch.stack([torch.arange(80), torch.zeros(80, dtype=torch.long), torch.zeros(80, dtype=torch.long)], 1))
    owners = torch.tensor([1] * 20 + [2] * 8 + [3] * 40)
    for _ in range(3):
        fusion.codebook.add(torch.zeros(3), "x")
    fusion.voxels.observe_rows(fusion.voxels.append(codes[:68]), owners)
    seen = torch.cat([codes[:5], codes[20:24], codes[28:37], codes[70:76]])
    frame = FrameVoxels(np.zeros(0, np.int64), 0, np.zeros(0, np.int64), seen)
    assert fusion.instances_in_view(frame).tolist() == [1]
