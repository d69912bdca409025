"""The dataset-mask front end, mask post-processing and the SBERT encoder."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from omnimap_core.interfaces.errors import PluginError, StageInputError
from omnimap_core.interfaces import InstanceMask
from omnimap_core.semantics.masks import mask_filter_pixels, postprocess_masks
from omnimap_core.colours import colour_name
from omnimap_plugins.segmenters.dataset_masks import DatasetMasks, DatasetMasksConfig


def segmenter(source, **noise):
    s = DatasetMasks(DatasetMasksConfig(**noise))
    s.bind_dataset(source.class_names)
    return s


def test_clean_masks_are_the_gt_instances_without_ids(tiny_frames):
    source, frames = tiny_frames
    frame = frames[0]
    masks = segmenter(source).segment(frame, [])
    ids = [i for i in np.unique(frame.gt_instance_mask) if i != 0]
    assert len(masks) == len(ids)
    objects = {o.instance_id: o for o in source.renderer.objects}
    union = np.zeros_like(masks[0].mask)
    for m in masks:
        instance = np.unique(frame.gt_instance_mask[m.mask])
        assert len(instance) == 1  # each mask is exactly one GT instance ...
        assert m.caption == source.class_names[objects[int(instance[0])].class_id]  # ... captioned by its class
        union |= m.mask
    assert union.all()
    assert all(not hasattr(m, "instance_id") for m in masks)


def test_noise_model_is_seeded_and_produces_each_failure(tiny_frames):
    source, frames = tiny_frames
    clean = sum(len(segmenter(source).segment(f, [])) for f in frames)
    missed = sum(len(segmenter(source, miss_prob=0.5).segment(f, [])) for f in frames)
    split = sum(len(segmenter(source, split_prob=1.0).segment(f, [])) for f in frames)
    merged = sum(len(segmenter(source, merge_prob=1.0).segment(f, [])) for f in frames)
    assert missed < 0.75 * clean and split == 2 * clean and merged < clean
    a = segmenter(source, miss_prob=0.3, wrong_caption_prob=0.5, seed=4).segment(frames[1], [])
    b = segmenter(source, miss_prob=0.3, wrong_caption_prob=0.5, seed=4).segment(frames[1], [])
    assert [m.caption for m in a] == [m.caption for m in b] and all((x.mask == y.mask).all() for x, y in zip(a, b))
    wrong = segmenter(source, wrong_caption_prob=1.0).segment(frames[1], [])
    right = segmenter(source).segment(frames[1], [])
    assert all(w.caption != r.caption for w, r in zip(wrong, right))
    jittered = segmenter(source, boundary_jitter_px=3).segment(frames[1], [])
    assert any((j.mask != r.mask).any() for j, r in zip(jittered, right))


def test_boundary_jitter_is_relative_to_the_image_width(tiny_frames):
    """The jitter is a fraction of the image width, rounded half up (2 px at 320 wide, 1 at 160),
    unless given in pixels; the masks move by at most that many pixels. Catches a jitter that
    stays in pixels whatever the resolution (the same setting then being twice the noise at
    160x120) and a px override that does not win."""
    default = DatasetMasks(DatasetMasksConfig(boundary_jitter=0.00625))
    assert [default.jitter_pixels(w) for w in (160, 320, 1200)] == [1, 2, 8]
    assert DatasetMasks(DatasetMasksConfig(boundary_jitter=0.00625, boundary_jitter_px=3)).jitter_pixels(160) == 3
    assert DatasetMasks(DatasetMasksConfig()).jitter_pixels(320) == 0
    source, frames = tiny_frames
    width = frames[1].rgb.shape[1]
    right = segmenter(source).segment(frames[1], [])
    jittered = segmenter(source, boundary_jitter=1.0 / width, seed=2).segment(frames[1], [])
    one_px = np.ones((3, 3), np.uint8)
    for j, r in zip(jittered, right):
        inner = cv2.erode(r.mask.astype(np.uint8), one_px).astype(bool)
        outer = cv2.dilate(r.mask.astype(np.uint8), one_px).astype(bool)
        assert (inner <= j.mask).all() and (j.mask <= outer).all()
    assert any((j.mask != r.mask).any() for j, r in zip(jittered, right))
    with pytest.raises(StageInputError, match="boundary_jitter"):
        DatasetMasks(DatasetMasksConfig(boundary_jitter=-0.1))


def test_split_halves_cover_the_mask(tiny_frames):
    source, frames = tiny_frames
    clean = segmenter(source).segment(frames[0], [])
    halves = segmenter(source, split_prob=1.0).segment(frames[0], [])
    for i, whole in enumerate(clean):
        a, b = halves[2 * i].mask, halves[2 * i + 1].mask
        assert not (a & b).any() and ((a | b) == whole.mask).all()


def test_dataset_masks_need_gt_masks(tiny_frames):
    source, frames = tiny_frames
    frame = frames[0]
    bare = type(frame)(frame.index, frame.timestamp, frame.rgb, frame.depth, frame.K, frame.T_world_cam)
    with pytest.raises(StageInputError, match="segmenter:dataset_masks.*no GT instance/class masks"):
        segmenter(source).segment(bare, [])


def test_colour_words_name_the_masks_mean_colour(tiny_frames):
    """Bug caught: the colour of the whole frame, or of the unsplit mask, named."""
    source, frames = tiny_frames
    masks = segmenter(source, captions="realistic", paraphrase_prob=0.0, colour_word_prob=1.0, material_word_prob=0.0,
                      generic_caption_prob=0.0, split_prob=1.0)
    for frame in frames[:3]:
        for mask in masks.segment(frame, []):
            article, colour, noun = mask.caption.split(" ", 2)
            assert colour == colour_name(frame.rgb[mask.mask].mean(axis=0)) and article == ("an" if colour[0] in "aeiou" else "a")


def test_realistic_captions_follow_their_rates(tiny_frames):
    """Over ~1,000 captions of eight frames (twelve seeds), each kind of caption comes at its rate
    within 4 binomial standard deviations: generic ones at g, paraphrases at (1 - g) p, colour words at
    (1 - g) c; every paraphrase is one of its class's. Bug caught: a rate ignored or applied to the
    wrong kind, paraphrases of another class."""
    from omnimap_plugins.segmenters.dataset_masks import GENERIC_CAPTIONS, MATERIALS, PARAPHRASES

    source, frames = tiny_frames
    rates = {"paraphrase_prob": 0.5, "colour_word_prob": 0.3, "material_word_prob": 0.1, "generic_caption_prob": 0.05}
    objects = {o.instance_id: source.class_names[o.class_id] for o in source.renderer.objects}
    counts, total = {"generic": 0, "paraphrase": 0, "colour": 0}, 0
    colours = {colour_name(np.array([r, g, b])) for r in (0, .5, 1) for g in (0, .5, 1) for b in (0, .5, 1)} | {"brown", "pink", "orange", "purple"}
    for seed in range(12):
        model = segmenter(source, captions="realistic", seed=seed, **rates)
        for frame in frames:
            for mask in model.segment(frame, []):
                total += 1
                name = objects[int(np.bincount(frame.gt_instance_mask[mask.mask]).argmax())]
                if mask.caption in GENERIC_CAPTIONS:
                    counts["generic"] += 1
                    continue
                words = mask.caption.split(" ")[1:]  # after the article: [colour] [material] noun
                counts["colour"] += words[0] in colours
                words = words[int(words[0] in colours):]
                # "wooden table" reads as a material and the name, or as a paraphrase: either may be meant
                readings = {" ".join(words)} | ({" ".join(words[1:])} if words[0] in MATERIALS and len(words) > 1 else set())
                assert readings & {name, *PARAPHRASES[name]}, mask.caption
                counts["paraphrase"] += name not in readings
    g = rates["generic_caption_prob"]
    for kind, p in (("generic", g), ("paraphrase", (1 - g) * rates["paraphrase_prob"]), ("colour", (1 - g) * rates["colour_word_prob"])):
        assert abs(counts[kind] / total - p) <= 4 * np.sqrt(p * (1 - p) / total), (kind, counts[kind], total)
    oracle = segmenter(source, seed=3, **rates)  # captions=class_names: the rates do nothing
    assert all(mask.caption in objects.values() for frame in frames for mask in oracle.segment(frame, []))


def test_postprocessing_small_masks_first_erosion_and_min_area():
    big = np.zeros((40, 40), bool)
    big[5:35, 5:35] = True
    small = np.zeros((40, 40), bool)
    small[10:20, 10:20] = True
    tiny = np.zeros((40, 40), bool)
    tiny[30:33, 30:33] = True
    out = postprocess_masks([InstanceMask(big, "table"), InstanceMask(small, "cup"), InstanceMask(tiny, "speck")],
                            erosion_px=3, min_area=4)
    assert [m.caption for m in out] == ["table", "cup"]  # the speck erodes away
    table, cup = out[0].mask, out[1].mask
    assert not (table & cup).any()
    assert cup.sum() == 8 * 8  # 10x10 eroded by a 3x3 kernel
    assert not table[10:20, 10:20].any()  # the smaller mask keeps its pixels
    assert table[6:34, 6:9].all() and not table[5].any()  # the big one is eroded at its edge


def test_mask_filters_are_the_official_ones_at_replicas_size_and_scale_with_the_image():
    """Bug caught: the erosion radius scaled by the image area, or the area by the width (checked at
    four sizes); Python's round (halves to even: radius 0.5 px would mean no erosion at 300 wide)."""
    from omnimap_core.config import FusionSettings
    from omnimap_core.interfaces.errors import ConfigError

    defaults = FusionSettings()
    sizes = {size: mask_filter_pixels(defaults.mask_erosion_radius, defaults.min_mask_area, *size)
             for size in ((1200, 680), (640, 480), (320, 240), (160, 120))}
    assert sizes == {(1200, 680): (5, 100), (640, 480): (3, 38), (320, 240): (3, 9), (160, 120): (1, 2)}
    assert mask_filter_pixels(defaults.mask_erosion_radius, 0.5 / (300 * 200), 300, 200) == (3, 1)  # halves round up
    with pytest.raises(ConfigError, match="fusion.mask_erosion_radius / fusion.min_mask_area: must be >= 0"):
        mask_filter_pixels(-0.01, 0.0, 320, 240)


@pytest.fixture(scope="module")
def sbert():
    from omnimap_plugins.encoders.sbert import SBERTConfig, SBERTEncoder

    return SBERTEncoder(SBERTConfig())


def test_sbert_embeddings_are_normalised_and_semantic(sbert):
    v = sbert.encode(["a wooden chair", "chair", "sofa", "lamp"])
    assert v.shape == (4, 384) and v.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-5)
    cos = v[1] @ v.T
    assert cos[0] == pytest.approx(0.81, abs=0.03)  # the value measured with the reference model
    assert cos[0] > cos[2] > cos[3]
    np.testing.assert_array_equal(sbert.encode(["chair"])[0], v[1])  # cached, identical
    assert sbert.encode([]).shape == (0, 384)


def test_sbert_rejects_a_folder_that_is_not_a_model(tmp_path):
    from omnimap_plugins.encoders.sbert import SBERTConfig, SBERTEncoder

    with pytest.raises(PluginError, match="is not a local sentence-transformers model folder"):
        SBERTEncoder(SBERTConfig(model_path=str(tmp_path)))
