"""Plugin discovery and construction.

:class:`PluginRegistry` loads every entry point of the ``omnimap`` group into a pluggy
``PluginManager``, calls each stage hook of each plugin, checks what comes back, and builds a
stage from its config section (``{name: <plugin>, <param>: <value>, ...}``) after validating the
parameters against the plugin's config dataclass. Nothing is built from a dotted path in a
config: only registered names can be selected.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import logging
from dataclasses import dataclass
from typing import Any

import pluggy
from omegaconf import MISSING, DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from . import hookspecs
from .interfaces.errors import ConfigError, PluginError
from .interfaces.plugin import PROJECT
from .interfaces import (
    PluginSpec,
    CameraModel,
    DatasetSource,
    Detector,
    GaussianOptimizer,
    MapViewer,
    Rasterizer,
    SegmenterCaptioner,
    TextEncoder,
    VisualQuestionAnswerer,
    VolumetricBackend,
)

log = logging.getLogger(__name__)

ENTRY_POINT_GROUP = "omnimap"
#: the config value that switches an optional stage off
DISABLED = "none"
#: the name that picks the usable implementation with the highest ``PluginSpec.auto_priority``
AUTO = "auto"


@dataclass(frozen=True)
class Stage:
    key: str  # config group and top-level config key
    hook: str
    interface: type
    optional: bool
    #: for components chosen inside another stage's section rather than by a top-level config
    #: group: the config key that names them (``gaussians.rasterizer``)
    selected_by: str | None = None

    @property
    def top_level(self) -> bool:
        return self.selected_by is None


STAGES: dict[str, Stage] = {
    s.key: s
    for s in (
        Stage("dataset", "omnimap_dataset_sources", DatasetSource, optional=False),
        Stage("detector", "omnimap_detectors", Detector, optional=True),
        Stage("segmenter", "omnimap_segmenters", SegmenterCaptioner, optional=True),
        Stage("encoder", "omnimap_text_encoders", TextEncoder, optional=True),
        Stage("volumetric", "omnimap_volumetric_backends", VolumetricBackend, optional=False),
        Stage("gaussians", "omnimap_gaussian_optimizers", GaussianOptimizer, optional=True),
        Stage("camera", "omnimap_camera_models", CameraModel, optional=True),
        Stage("viz", "omnimap_map_viewers", MapViewer, optional=True),
        Stage("rasterizer", "omnimap_rasterizers", Rasterizer, optional=True, selected_by="gaussians.rasterizer"),
        Stage("vqa", "omnimap_vqa_models", VisualQuestionAnswerer, optional=True, selected_by="ask.vqa"),
    )
}


@dataclass(frozen=True)
class RegisteredPlugin:
    stage: str
    spec: PluginSpec
    plugin_name: str  # the pluggy plugin (entry point) that provided it
    distribution: str  # "name version" of the installing distribution, or "(not installed)"


class PluginRegistry:
    """All stage implementations available in this environment."""

    def __init__(self, extra_plugins: tuple = (), load_entry_points: bool = True):
        self._pm = pluggy.PluginManager(PROJECT)
        self._pm.add_hookspecs(hookspecs)
        #: id(plugin module) -> "distribution version"
        self._dist_names: dict[int, str] = {}
        #: entry point name -> why its module could not be imported (a missing optional dependency)
        self.unavailable: dict[str, str] = {}
        if load_entry_points:
            self._load_entry_points()
        for plugin in extra_plugins:
            self._pm.register(plugin)
        self._pm.check_pending()
        self._plugins: dict[str, dict[str, RegisteredPlugin]] = {key: {} for key in STAGES}
        self._collect()

    def _load_entry_points(self) -> None:
        """Import every module of the ``omnimap`` entry-point group. A module that fails to import
        (e.g. Open3D not installed) leaves only its own plugins out, with the reason kept in
        :attr:`unavailable`, so that the others still work."""
        for dist in importlib.metadata.distributions():
            for entry_point in dist.entry_points:
                if entry_point.group != ENTRY_POINT_GROUP or self._pm.get_plugin(entry_point.name):
                    continue
                where = f"{dist.metadata['Name']} {dist.version}"
                try:
                    module = entry_point.load()
                except Exception as exc:
                    self.unavailable[entry_point.name] = f"{entry_point.value} ({where}) cannot be imported: {type(exc).__name__}: {exc}"
                    log.debug("plugins: %s", self.unavailable[entry_point.name])
                    continue
                self._pm.register(module, name=entry_point.name)
                self._dist_names[id(module)] = where

    def _collect(self) -> None:
        dists = self._dist_names
        for stage in STAGES.values():
            hook = getattr(self._pm.hook, stage.hook)
            for impl in hook.get_hookimpls():
                specs = impl.function()
                where = f"plugin '{impl.plugin_name}', hook {stage.hook}"
                if not isinstance(specs, (list, tuple)):
                    raise PluginError(f"{where}: must return a list of PluginSpec, got {type(specs).__name__}")
                for spec in specs:
                    self._add(stage, spec, impl.plugin_name, dists.get(id(impl.plugin), "(not installed)"), where)

    def _add(self, stage: Stage, spec, plugin_name: str, dist: str, where: str) -> None:
        if not isinstance(spec, PluginSpec):
            raise PluginError(f"{where}: returned {spec!r}, expected a PluginSpec")
        if not (isinstance(spec.factory, type) and issubclass(spec.factory, stage.interface)):
            raise PluginError(
                f"{where}: '{spec.name}' must be a subclass of {stage.interface.__name__}, got {spec.factory!r}"
            )
        if not dataclasses.is_dataclass(spec.config):
            raise PluginError(f"{where}: '{spec.name}' config must be a dataclass, got {spec.config!r}")
        if spec.name == DISABLED:
            raise PluginError(f"{where}: '{DISABLED}' is reserved for switching a stage off")
        existing = self._plugins[stage.key].get(spec.name)
        if existing is not None:
            raise PluginError(
                f"{where}: {stage.key} plugin name '{spec.name}' is already registered by "
                f"plugin '{existing.plugin_name}' ({existing.distribution})"
            )
        self._plugins[stage.key][spec.name] = RegisteredPlugin(stage.key, spec, plugin_name, dist)

    # --- queries --------------------------------------------------------------------------
    def available(self, stage: str) -> dict[str, RegisteredPlugin]:
        return dict(self._plugins[stage])

    def get(self, stage: str, name: str) -> RegisteredPlugin:
        if stage not in STAGES:
            raise PluginError(f"unknown stage '{stage}'; stages: {', '.join(STAGES)}")
        found = self._plugins[stage].get(name)
        if found is None:
            names = sorted(self._plugins[stage]) + ([DISABLED] if STAGES[stage].optional else [])
            broken = "".join(f"; not importable: {why}" for why in self.unavailable.values())
            raise PluginError(
                f"{stage}: unknown plugin '{name}'. Available: {', '.join(names) or '(none installed)'}{broken}"
            )
        return found

    # --- construction ---------------------------------------------------------------------
    def parse_config(self, stage: str, section: DictConfig | dict | None) -> tuple[str, Any]:
        """Split a stage section into (plugin name, validated config dataclass instance)."""
        section = OmegaConf.create({} if section is None else section)
        if "name" not in section:
            raise ConfigError(f"{stage}: missing 'name' (the plugin to use)")
        name = section.name
        if name in (None, DISABLED):
            if not STAGES[stage].optional:
                raise ConfigError(f"{stage}: this stage is required and cannot be '{DISABLED}'")
            return DISABLED, None
        plugin = self.get(stage, str(name))
        params = {k: v for k, v in OmegaConf.to_container(section, resolve=True).items() if k != "name"}
        schema = OmegaConf.structured(plugin.spec.config)
        # parameters without a default, absent or left "???" (a section from a dict or from Hydra)
        missing = sorted(key for key in OmegaConf.missing_keys(schema) if params.get(key, MISSING) == MISSING)
        if missing:
            raise ConfigError(f"{stage}.{missing[0]}: required by {stage} plugin '{name}'; set it, e.g. {stage}.{missing[0]}=...")
        fields = [f.name for f in dataclasses.fields(plugin.spec.config)]
        for key in params:
            if key not in fields:
                raise ConfigError(
                    f"{stage}.{key}: not a parameter of {stage} plugin '{name}'. "
                    f"Its parameters: {', '.join(fields) or '(none)'}"
                )
        try:
            merged = OmegaConf.merge(schema, params)
            return str(name), OmegaConf.to_object(merged)
        except OmegaConfBaseException as exc:
            raise ConfigError(f"{stage} plugin '{name}': {exc.msg if hasattr(exc, 'msg') else exc}") from exc

    def unavailable_reason(self, stage: str, name: str) -> str | None:
        """Why plugin ``name`` cannot run here (its factory's ``unavailable_reason()``), or None."""
        check = getattr(self.get(stage, name).spec.factory, "unavailable_reason", None)
        return check() if check is not None else None

    def resolve(self, stage: str, name: str) -> str:
        """``name`` checked to be registered and able to run here; for ``auto``, the usable plugin
        with the highest ``auto_priority`` (logging why it skipped the others)."""
        key = STAGES[stage].selected_by or stage
        available = self._plugins[stage]
        if name != AUTO:
            if name not in available:
                raise ConfigError(f"{key}: unknown {stage} '{name}'. Available: {', '.join(sorted([AUTO, *available]))}")
            reason = self.unavailable_reason(stage, name)
            if reason:
                raise ConfigError(f"{key}: '{name}' cannot run here: {reason}")
            return name
        candidates = sorted((p for p in available.values() if p.spec.auto_priority is not None),
                            key=lambda p: -p.spec.auto_priority)
        for plugin in candidates:
            reason = self.unavailable_reason(stage, plugin.spec.name)
            if reason:
                log.info("%s auto: skipping %s (%s)", stage, plugin.spec.name, reason)
                continue
            log.info("%s auto: using %s", stage, plugin.spec.name)
            return plugin.spec.name
        raise ConfigError(f"{key}: auto found none of {', '.join(p.spec.name for p in candidates) or '(none)'} usable; "
                          f"installed: {', '.join(sorted(available)) or '(none)'}")

    def build_default(self, stage: str, name: str) -> tuple[str, Any]:
        """(resolved name, instance with the plugin's default parameters) for ``name`` or ``auto``:
        components selected inside another stage's section (the rasterizer) and by commands."""
        name = self.resolve(stage, name)
        spec = self.get(stage, name).spec
        return name, spec.factory(spec.config())

    def build(self, stage: str, section: DictConfig | dict | None) -> Any:
        """Construct the stage from its config section; None for a switched-off optional stage."""
        name, config = self.parse_config(stage, section)
        if name == DISABLED:
            return None
        plugin = self.get(stage, name)
        log.info("%s: %s (%s)", stage, name, plugin.distribution)
        try:
            return plugin.spec.factory(config)
        except ValueError as exc:  # the plugins' convention for a parameter out of range
            raise ConfigError(f"{stage} '{name}': {exc}") from None
