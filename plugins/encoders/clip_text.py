"""``clip``: CLIP text-tower embeddings through Hugging Face transformers, from a local folder.

An alternative to SBERT for the captions and the queries, so users can compare embedding models
(OmniMap uses SBERT; CLIP's text tower is what many open-vocabulary 3-D maps use). The folder is
a transformers CLIP model as published on the Hugging Face hub (``config.json`` of model type
``clip`` or ``clip_text_model``, the weights, the tokenizer files), fetched once by the user, e.g.
``hf download openai/clip-vit-base-patch32 --include "*.json" "*.txt" model.safetensors --local-dir DIR``.
Nothing is downloaded: everything is read with ``local_files_only`` (``HF_HUB_OFFLINE=1`` is set
too, which only takes effect where huggingface_hub is not imported yet), and weights through
transformers' safetensors / ``weights_only`` loaders, as float32. Only the text tower is loaded;
a folder that lacks any of its weights is refused (transformers would initialise them randomly).

open_clip checkpoints are not read: open-clip-torch imports torchvision, whose wheels are built
against CUDA builds of torch, so it cannot be imported beside the CPU torch this project pins.

Embeddings (the projected end-of-text token, ``text_embeds``) are L2-normalised and cached per
caption; captions longer than the model's context (77 tokens for CLIP) are truncated.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from omnimap_core.interfaces import CachedTextEncoder, PluginSpec, hookimpl
from omnimap_core.interfaces.errors import PluginError

STAGE = "encoder 'clip'"
MODEL_TYPES = ("clip", "clip_text_model")


@dataclass
class CLIPEncoderConfig:
    #: folder of a transformers CLIP model (config.json, weights, tokenizer files)
    model_path: Optional[str] = None
    #: captions encoded per batch. 1 keeps a caption's embedding independent of which captions
    #: share its batch down to the last bit (as for sbert), so a resumed map encodes exactly as an
    #: uninterrupted run; each caption is encoded once (cached)
    batch_size: int = 1
    device: str = "cpu"


def _model_folder(config: CLIPEncoderConfig) -> tuple[Path, str]:
    """The folder and its model type, checked before transformers is imported (~6 s)."""
    if not config.model_path:
        raise PluginError(f"{STAGE}: set encoder.model_path to a local CLIP model folder (nothing is downloaded)")
    path = Path(config.model_path).expanduser()
    config_file = path / "config.json"
    if not config_file.is_file():
        raise PluginError(f"{STAGE}: encoder.model_path={path} is not a transformers model folder (no config.json); "
                          "a hub name is not accepted: nothing is downloaded")
    try:
        model_type = json.loads(config_file.read_text()).get("model_type")
    except (OSError, ValueError, AttributeError) as exc:
        raise PluginError(f"{STAGE}: {config_file} is not a readable JSON object: {exc}") from exc
    if model_type not in MODEL_TYPES:
        raise PluginError(f"{STAGE}: {config_file} has model_type {model_type!r}; expected one of {MODEL_TYPES}")
    return path, model_type


class CLIPTextEncoder(CachedTextEncoder):
    def __init__(self, config: CLIPEncoderConfig):
        if isinstance(config.batch_size, bool) or not isinstance(config.batch_size, int) or config.batch_size < 1:
            raise PluginError(f"{STAGE}: encoder.batch_size must be a positive integer, got {config.batch_size!r}")
        path, model_type = _model_folder(config)
        os.environ["HF_HUB_OFFLINE"] = "1"  # never reach for the network
        from transformers import AutoConfig, AutoTokenizer, CLIPTextModelWithProjection
        from transformers.utils import logging as transformers_logging

        verbosity = transformers_logging.get_verbosity()
        transformers_logging.set_verbosity_error()  # a full CLIP folder's vision weights are "unexpected" here
        try:
            model_config = AutoConfig.from_pretrained(path, local_files_only=True)
            text_config = model_config
            if model_type == "clip":
                # the full model's projection width is authoritative (its text_config may keep the default)
                text_config = model_config.text_config
                text_config.projection_dim = model_config.projection_dim
            model, loading = CLIPTextModelWithProjection.from_pretrained(
                path, config=text_config, local_files_only=True, dtype=torch.float32, output_loading_info=True)
            self._tokenizer = AutoTokenizer.from_pretrained(path, local_files_only=True)
        except Exception as exc:  # transformers and safetensors raise many kinds (OSError, SafetensorError, ...)
            raise PluginError(f"{STAGE}: could not load {path}: {exc}") from exc
        finally:
            transformers_logging.set_verbosity(verbosity)
        if loading["missing_keys"]:
            raise PluginError(f"{STAGE}: {path} lacks weights of the text tower: {sorted(loading['missing_keys'])[:5]}")
        self._model = model.to(config.device).eval()
        self._context = int(text_config.max_position_embeddings)
        self._dim = int(text_config.projection_dim)
        self.config = config

    def _embed(self, texts: list[str]) -> np.ndarray:
        vectors = []
        for start in range(0, len(texts), self.config.batch_size):
            tokens = self._tokenizer(texts[start:start + self.config.batch_size], padding=True, truncation=True,
                                     max_length=self._context, return_tensors="pt")
            with torch.no_grad():
                embeds = self._model(**tokens.to(self.config.device)).text_embeds.float()
                vectors.append(torch.nn.functional.normalize(embeds, dim=-1).cpu().numpy())
        return np.concatenate(vectors)


@hookimpl
def omnimap_text_encoders():
    return [PluginSpec("clip", CLIPTextEncoder, CLIPEncoderConfig,
                       "CLIP text tower (transformers), from a local model folder (nothing downloaded)")]
