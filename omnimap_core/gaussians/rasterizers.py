"""Choosing a rasterizer plugin by name, including ``auto``."""

from __future__ import annotations

import logging

from ..errors import ConfigError
from ..interfaces import Rasterizer
from ..registry import PluginRegistry

log = logging.getLogger(__name__)

AUTO = "auto"
#: ``auto`` takes the first available of these: gsplat on CUDA, then the compiled CPU kernel
#: (when installed), then the exact torch reference
AUTO_PREFERENCE = ("gsplat", "cpu_kernel", "torch")


def build_rasterizer(registry: PluginRegistry, name: str) -> tuple[str, Rasterizer]:
    """(chosen name, rasterizer) for ``name`` (a registered rasterizer or ``auto``).

    A named rasterizer that cannot run here fails with its reason; ``auto`` logs why it skipped
    each preferred one.
    """
    available = registry.available("rasterizer")
    if name != AUTO:
        if name not in available:
            raise ConfigError(f"gaussians.rasterizer: unknown rasterizer '{name}'. "
                              f"Available: {', '.join(sorted([AUTO, *available]))}")
        reason = available[name].spec.factory.unavailable_reason()
        if reason:
            raise ConfigError(f"gaussians.rasterizer: '{name}' cannot run here: {reason}")
        return name, _construct(registry, name)
    for candidate in AUTO_PREFERENCE:
        if candidate not in available:
            continue
        reason = available[candidate].spec.factory.unavailable_reason()
        if reason:
            log.info("rasterizer auto: skipping %s (%s)", candidate, reason)
            continue
        log.info("rasterizer auto: using %s", candidate)
        return candidate, _construct(registry, candidate)
    raise ConfigError(f"gaussians.rasterizer: auto found none of {', '.join(AUTO_PREFERENCE)} usable; "
                      f"installed: {', '.join(sorted(available)) or '(none)'}")


def _construct(registry: PluginRegistry, name: str) -> Rasterizer:
    plugin = registry.get("rasterizer", name)
    return plugin.spec.factory(plugin.spec.config())
