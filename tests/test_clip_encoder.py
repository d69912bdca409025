"""`encoder=clip`: a CLIP text tower from a local transformers folder, on a tiny model the test writes."""

from __future__ import annotations

import json
from collections import Counter

import numpy as np
import pytest
from scipy.spatial import cKDTree

from omnimap_core.interfaces.errors import PluginError

#: merges of the tiny BPE vocabulary: "chair" -> "chai" + "r</w>"
MERGES = [("c", "h"), ("a", "i"), ("ch", "ai")]
PROJECTION = 16


def byte_symbols() -> list[str]:
    """The 256 printable stand-ins of bytes that CLIP's byte-level BPE works on (GPT-2's table)."""
    printable = [*range(ord("!"), ord("~") + 1), *range(ord("¡"), ord("¬") + 1), *range(ord("®"), ord("ÿ") + 1)]
    codes, extra = list(printable), 0
    for byte in range(256):
        if byte not in printable:
            codes.append(256 + extra)
            extra += 1
    return [chr(c) for c in codes]


@pytest.fixture(scope="module")
def tiny_clip(tmp_path_factory):
    """A full CLIP model (text and vision towers, as hub folders hold them) with a 16-d projection,
    seeded random weights, and a byte-level vocabulary: (folder, the model, vocabulary)."""
    import torch
    from transformers import CLIPConfig, CLIPModel, CLIPTokenizer

    folder = tmp_path_factory.mktemp("tiny_clip")
    symbols = byte_symbols()
    vocab = [*symbols, *(s + "</w>" for s in symbols), *("".join(m) for m in MERGES), "<|startoftext|>", "<|endoftext|>"]
    CLIPTokenizer(vocab={token: i for i, token in enumerate(vocab)}, merges=MERGES).save_pretrained(folder)
    torch.manual_seed(0)
    text = dict(vocab_size=len(vocab), hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
                max_position_embeddings=77, bos_token_id=len(vocab) - 2, eos_token_id=len(vocab) - 1,
                pad_token_id=len(vocab) - 1)
    vision = dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2, image_size=32, patch_size=16)
    # the text config keeps its default projection width (512): the full model's 16 is the one in force
    model = CLIPModel(CLIPConfig(text_config=text, vision_config=vision, projection_dim=PROJECTION)).eval()
    model.save_pretrained(folder)
    return folder, model, vocab


def encoder(folder, **settings):
    from omnimap_plugins.encoders.clip_text import CLIPEncoderConfig, CLIPTextEncoder

    return CLIPTextEncoder(CLIPEncoderConfig(model_path=None if folder is None else str(folder), **settings))


def test_embeddings_are_the_models_normalised_text_features(tiny_clip):
    """Against the full CLIP model's own `get_text_features` on hand-written token ids. Catches:
    weights not loaded (a fresh random tower), the text config's default projection width used
    instead of the model's, no start / end tokens, pooling another token than the end token,
    embeddings not normalised."""
    import torch

    folder, model, vocab = tiny_clip
    texts = ["chair", "a red chair", "sofa"]
    vectors = encoder(folder).encode(texts)
    assert vectors.shape == (3, PROJECTION) and vectors.dtype == np.float32
    start, end = vocab.index("<|startoftext|>"), vocab.index("<|endoftext|>")
    chair = [start, vocab.index("chai"), vocab.index("r</w>"), end]  # by hand, from MERGES
    with torch.no_grad():
        features = model.get_text_features(input_ids=torch.tensor([chair]))
        features = features if torch.is_tensor(features) else features.pooler_output
    expected = (features / features.norm(dim=-1, keepdim=True))[0].numpy()
    np.testing.assert_allclose(vectors[0], expected, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(vectors, axis=1), 1.0, atol=1e-6)
    assert abs(float(vectors[0] @ vectors[2])) < 0.999  # different words, different vectors


def test_batching_caching_and_truncation(tiny_clip):
    """A caption's vector must not depend on the captions it is batched with (padding) nor on when
    it was first seen: a resumed map re-encodes its captions and must get the same codebook. A
    caption beyond the 77-token context keeps its end token. Bugs caught: pooling a padding
    token, truncation that cuts the end token off (the start token pooled instead)."""
    import torch

    folder, model, vocab = tiny_clip
    long_caption = " ".join(["chair"] * 200)
    texts = ["a", "chair", "a very long caption about a wooden chair by the window", long_caption]
    one = encoder(folder).encode(texts)
    batched = encoder(folder, batch_size=3)
    np.testing.assert_allclose(batched.encode(texts), one, atol=1e-6)
    np.testing.assert_array_equal(encoder(folder).encode(["chair"])[0], one[1])  # a fresh encoder, alone
    assert batched.encode([]).shape == (0, PROJECTION)
    start, end, chai, r = (vocab.index(t) for t in ("<|startoftext|>", "<|endoftext|>", "chai", "r</w>"))
    truncated = [start, *[chai, r] * 37, chai, end]  # 77 tokens: 75 of the caption between start and end
    with torch.no_grad():
        features = model.get_text_features(input_ids=torch.tensor([truncated]))
        features = features if torch.is_tensor(features) else features.pooler_output
    np.testing.assert_allclose(one[3], (features / features.norm(dim=-1, keepdim=True))[0].numpy(), atol=1e-6)


def test_what_is_not_a_local_clip_folder_is_refused_by_name(tiny_clip, tmp_path):
    folder, _, _ = tiny_clip
    with pytest.raises(PluginError, match="set encoder.model_path"):
        encoder(None)
    with pytest.raises(PluginError, match="openai/clip-vit-base-patch32 is not a transformers model folder.*nothing is downloaded"):
        encoder("openai/clip-vit-base-patch32")
    (tmp_path / "config.json").write_text(json.dumps({"model_type": "bert"}))
    with pytest.raises(PluginError, match="model_type 'bert'"):
        encoder(tmp_path)
    (tmp_path / "config.json").write_text("{not json")
    with pytest.raises(PluginError, match="config.json is not a readable JSON object"):
        encoder(tmp_path)
    with pytest.raises(PluginError, match="batch_size must be a positive integer"):
        encoder(folder, batch_size=0)
    weights_missing = tmp_path / "no_weights"
    weights_missing.mkdir()
    (weights_missing / "config.json").write_text((folder / "config.json").read_text())
    with pytest.raises(PluginError, match="could not load"):
        encoder(weights_missing)


def test_a_text_tower_without_its_projection_is_refused(tiny_clip, tmp_path):
    """A folder saved from a CLIPTextModel (no text_projection) would otherwise embed through a
    randomly initialised projection, silently."""
    from transformers import CLIPTextModel, CLIPTokenizer

    folder, model, _ = tiny_clip
    CLIPTextModel(model.config.text_config).save_pretrained(tmp_path)
    CLIPTokenizer.from_pretrained(folder).save_pretrained(tmp_path)
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["model_type"] == "clip_text_model"
    with pytest.raises(PluginError, match="lacks weights of the text tower.*text_projection"):
        encoder(tmp_path)


@pytest.mark.slow
def test_a_map_built_with_clip_is_queried_with_clip(tiny_clip, registry, compose_config, tmp_path):
    """Mapping with `encoder=clip` and querying the saved map. With oracle captions (the class names)
    a query for a class name equals those captions' embedding, so the instance it ranks first must
    be of that class by GT geometry. Catches: the query built with another encoder than the map's
    (sbert's 384-d vectors against a 16-d codebook), the plugin's settings not saved with the map."""
    from omnimap_apps.query import build_encoder, load_instance_map, rank_by_text
    from omnimap_apps.run import MappingPipeline

    folder, _, _ = tiny_clip
    cfg = compose_config(["experiment=clean_masks", "gaussians=none", "dataset.width=160", "dataset.height=120",
                          "dataset.focal=130", "dataset.num_frames=30", "fusion.cadence=frames", "fusion.instance_skip=1", "eval.enabled=false",
                          "mapping.progress_bar=false", "encoder=clip", f"encoder.model_path={folder}"])
    pipeline = MappingPipeline(cfg, registry)
    pipeline.run(tmp_path)
    gt = pipeline.dataset.ground_truth()
    instances = load_instance_map(tmp_path)
    query = build_encoder(instances)
    assert query.dim == PROJECTION
    tree = cKDTree(gt.surface_points)
    captions = {name for entry in instances.captions for name in entry}
    names = sorted(captions & set(gt.class_names.values()) - {"floor", "wall", "ceiling"})
    assert len(names) >= 3
    for name in names:
        best = rank_by_text(instances, query.encode([name])[0], top_k=1)[0]
        _, nearest = tree.query(instances.centers[instances.voxel_ids == best["instance"]])
        assert gt.class_names[Counter(gt.point_class_ids[nearest].tolist()).most_common(1)[0][0]] == name
