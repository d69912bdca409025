"""LPIPS with the AlexNet backbone (Zhang et al., CVPR 2018, v0.1), from user-supplied weights.

omnimap downloads nothing and LPIPS's weights ship in no package, so the network is built here from
a state dict the user gives by path (``omnimap eval ... eval.lpips_weights=PATH`` or a list of
paths whose entries are merged). It needs two parts:

* the AlexNet features conv1..conv5, under torchvision's names (``features.{0,3,6,8,10}.{weight,bias}``,
  e.g. torchvision's ``alexnet-owt-7be5be79.pth``) or the ``lpips`` package's
  (``net.slice1.0``, ``net.slice2.3``, ``net.slice3.6``, ``net.slice4.8``, ``net.slice5.10``);
* the five learned linear layers ``lin0..lin4`` (``lin{i}.model.1.weight``, as in the ``lpips``
  package's ``weights/v0.1/alex.pth``; ``lin{i}.model.0.weight`` without its dropout layer).

Files load with ``torch.load(..., weights_only=True)`` (no code runs) or, for ``*.safetensors``,
with safetensors. The computation is the reference one: inputs in [0, 1] mapped to [-1, 1] and
through LPIPS's scaling layer, the ReLU outputs of conv1..conv5 normalised to unit length over
channels, squared differences weighted per channel by lin0..lin4, averaged over the image and
summed over the five layers. Channel counts are read from the weights, so a small test network
works the same way; kernel sizes, strides and pooling are AlexNet's.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch
import torch.nn.functional as F

from ..interfaces.errors import ConfigError

#: LPIPS's ScalingLayer: inputs in [-1, 1] are shifted and scaled by these per-channel constants
SHIFT = (-0.030, -0.088, -0.188)
SCALE = (0.458, 0.448, 0.450)
#: AlexNet's conv1..conv5: (stride, padding), kernel sizes come with the weights (11, 5, 3, 3, 3);
#: each is followed by a ReLU, and conv2 and conv3 (indices 1, 2) are preceded by a 3x3 max-pool of stride 2
CONVS = ((4, 2), (1, 2), (1, 1), (1, 1), (1, 1))
POOL_BEFORE = (1, 2)
#: the two naming schemes of the backbone: torchvision's AlexNet and the lpips package's slices
BACKBONE_NAMES = {
    "torchvision": [f"features.{i}" for i in (0, 3, 6, 8, 10)],
    "lpips": ["net.slice1.0", "net.slice2.3", "net.slice3.6", "net.slice4.8", "net.slice5.10"],
}
LIN_NAMES = ("lin{}.model.1.weight", "lin{}.model.0.weight")


def load_state_dict(paths: str | Path | Sequence[str | Path]) -> dict[str, torch.Tensor]:
    """Merge the tensors of one or more weight files (later files win on repeated keys)."""
    paths = [paths] if isinstance(paths, (str, Path)) else list(paths)
    if not paths:
        raise ConfigError("eval.lpips_weights: no file given")
    merged: dict[str, torch.Tensor] = {}
    for path in map(Path, paths):
        if not path.is_file():
            raise ConfigError(f"eval.lpips_weights: {path} does not exist (LPIPS needs the AlexNet + lin0..lin4 "
                              "weights as a local file; nothing is downloaded)")
        try:
            if path.suffix == ".safetensors":
                from safetensors.torch import load_file

                state = load_file(str(path))
            else:
                state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:
            raise ConfigError(f"eval.lpips_weights: cannot read {path} as a state dict ({exc})") from exc
        if not isinstance(state, dict):
            raise ConfigError(f"eval.lpips_weights: {path} holds a {type(state).__name__}, not a state dict")
        merged.update({str(k): v for k, v in state.items() if isinstance(v, torch.Tensor)})
    return merged


class AlexLPIPS:
    """LPIPS-Alex distance of two [H, W, 3] images in [0, 1] (0 = identical; larger = more different)."""

    def __init__(self, state: dict[str, torch.Tensor]):
        self.convs = self._backbone(state)
        self.lins = self._linear_layers(state, [w.shape[0] for w, _ in self.convs])

    @classmethod
    def from_files(cls, paths: str | Path | Sequence[str | Path]) -> AlexLPIPS:
        return cls(load_state_dict(paths))

    @staticmethod
    def _backbone(state: dict[str, torch.Tensor]) -> list[tuple[torch.Tensor, torch.Tensor]]:
        missing_per_scheme = {}
        for scheme, prefixes in BACKBONE_NAMES.items():
            keys = [f"{p}.{part}" for p in prefixes for part in ("weight", "bias")]
            missing = [k for k in keys if k not in state]
            if not missing:
                convs = [(state[f"{p}.weight"].float(), state[f"{p}.bias"].float()) for p in prefixes]
                in_channels = 3
                for i, (weight, bias) in enumerate(convs):
                    if weight.ndim != 4 or weight.shape[1] != in_channels or bias.shape != (weight.shape[0],):
                        raise ConfigError(f"eval.lpips_weights: conv{i + 1} ({prefixes[i]}) has weight {tuple(weight.shape)} and "
                                          f"bias {tuple(bias.shape)}; expected [C, {in_channels}, k, k] and [C]")
                    in_channels = weight.shape[0]
                return convs
            missing_per_scheme[scheme] = missing
        raise ConfigError("eval.lpips_weights: the AlexNet backbone (conv1..conv5) is missing: "
                          + "; ".join(f"{scheme} names lack {', '.join(m)}" for scheme, m in missing_per_scheme.items()))

    @staticmethod
    def _linear_layers(state: dict[str, torch.Tensor], channels: list[int]) -> list[torch.Tensor]:
        lins, missing = [], []
        for i, c in enumerate(channels):
            key = next((name.format(i) for name in LIN_NAMES if name.format(i) in state), None)
            if key is None:
                missing.append(LIN_NAMES[0].format(i))
                continue
            weight = state[key].float()
            if weight.numel() != c:
                raise ConfigError(f"eval.lpips_weights: {key} has {weight.numel()} weights; conv{i + 1} has {c} channels")
            lins.append(weight.reshape(1, c, 1, 1))
        if missing:
            raise ConfigError(f"eval.lpips_weights: the LPIPS linear layers are missing: {', '.join(missing)} "
                              "(the lpips package's weights/v0.1/alex.pth holds them)")
        return lins

    def features(self, image: torch.Tensor) -> list[torch.Tensor]:
        x = image.permute(2, 0, 1)[None].float() * 2.0 - 1.0
        x = (x - torch.tensor(SHIFT).view(1, 3, 1, 1)) / torch.tensor(SCALE).view(1, 3, 1, 1)
        taps = []
        for i, ((weight, bias), (stride, padding)) in enumerate(zip(self.convs, CONVS)):
            if i in POOL_BEFORE:
                x = F.max_pool2d(x, kernel_size=3, stride=2)
            x = F.relu(F.conv2d(x, weight, bias, stride=stride, padding=padding))
            taps.append(x)
        return taps

    @torch.no_grad()
    def __call__(self, prediction: torch.Tensor, target: torch.Tensor) -> float:
        distance = 0.0
        for a, b, lin in zip(self.features(prediction.cpu()), self.features(target.cpu()), self.lins):
            a = a / (a.pow(2).sum(dim=1, keepdim=True).sqrt() + 1e-10)
            b = b / (b.pow(2).sum(dim=1, keepdim=True).sqrt() + 1e-10)
            distance += float((F.conv2d((a - b) ** 2, lin)).mean())
        return distance
