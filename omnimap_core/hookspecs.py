"""pluggy hook specifications: how a plugin tells omnimap what it provides.

A plugin is a module (or object) named by an entry point in the ``omnimap`` group::

    [project.entry-points.omnimap]
    my_backend = "my_package.my_backend_module"

It implements one or more of the hooks below with ``@omnimap_core.interfaces.hookimpl``. Each
hook is called once, when the registry discovers plugins, and returns a list of
:class:`~omnimap_core.interfaces.PluginSpec` (name, implementing class, config dataclass). All
results are collected (no hook is first-result). Built-in plugins register exactly this way.
"""

from __future__ import annotations

from .interfaces.plugin import hookspec


# --- input --------------------------------------------------------------------------------
@hookspec
def omnimap_dataset_sources() -> list:
    """Dataset sources (:class:`~omnimap_core.interfaces.DatasetSource` subclasses)."""


# --- 2-D front end ------------------------------------------------------------------------
@hookspec
def omnimap_detectors() -> list:
    """Open-vocabulary detectors (:class:`~omnimap_core.interfaces.Detector`)."""


@hookspec
def omnimap_segmenters() -> list:
    """Segmenter-captioners (:class:`~omnimap_core.interfaces.SegmenterCaptioner`)."""


@hookspec
def omnimap_text_encoders() -> list:
    """Caption encoders (:class:`~omnimap_core.interfaces.TextEncoder`)."""


# --- 3-D map ------------------------------------------------------------------------------
@hookspec
def omnimap_volumetric_backends() -> list:
    """TSDF voxel maps (:class:`~omnimap_core.interfaces.VolumetricBackend`)."""


@hookspec
def omnimap_gaussian_optimizers() -> list:
    """3DGS fields (:class:`~omnimap_core.interfaces.GaussianOptimizer`)."""


@hookspec
def omnimap_rasterizers() -> list:
    """Gaussian rasterizers (:class:`~omnimap_core.interfaces.Rasterizer`), selected by the
    Gaussian optimiser's ``rasterizer`` parameter rather than by a config group of their own."""


@hookspec
def omnimap_camera_models() -> list:
    """Image-formation models (:class:`~omnimap_core.interfaces.CameraModel`)."""


@hookspec
def omnimap_map_viewers() -> list:
    """Viewers of the map while it is built (:class:`~omnimap_core.interfaces.MapViewer`), the
    top-level ``viz`` section of the run config."""


# --- using the map ------------------------------------------------------------------------
@hookspec
def omnimap_vqa_models() -> list:
    """Question answerers for ``omnimap ask`` (:class:`~omnimap_core.interfaces.VisualQuestionAnswerer`),
    selected by the command's ``vqa=`` option rather than by the mapping config."""
