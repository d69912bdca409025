"""What a plugin module returns to register its stage implementations.

A plugin module implements hooks (:mod:`omnimap_core.hookspecs`) marked with :data:`hookimpl`;
each hook returns a list of :class:`PluginSpec`. Together with the stage interfaces and the
error types, this is everything a third-party plugin imports (``omnimap_core.interfaces``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import pluggy

PROJECT = "omnimap"
hookspec = pluggy.HookspecMarker(PROJECT)
hookimpl = pluggy.HookimplMarker(PROJECT)


@dataclass(frozen=True)
class PluginSpec:
    """What a hook returns for one implementation.

    Attributes:
        name: the name configs select it by (``volumetric: open3d_tsdf``); unique per stage.
        factory: the implementing class, a subclass of the stage's interface, constructed as
            ``factory(config)`` with an instance of ``config``.
        config: a dataclass of the implementation's parameters (types and defaults).
        description: one line for ``omnimap plugins``.
        auto_priority: for stages that can be selected as ``auto`` (the rasterizer): ``auto``
            takes the usable implementation with the highest priority (the factory's
            ``unavailable_reason()`` says whether it can run here); None = only by its name.
        reference: the exact implementation the stage's others are tested and benchmarked against.
    """

    name: str
    factory: Callable[[Any], Any]
    config: type
    description: str = ""
    auto_priority: int | None = None
    reference: bool = False
