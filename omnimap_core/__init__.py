"""omnimap: online RGB-D mapping with appearance (3DGS), geometry (TSDF) and instance semantics.

The shared core: stage interfaces (:mod:`omnimap_core.interfaces`), the plugin registry
(:mod:`omnimap_core.registry`), the configuration schema (:mod:`omnimap_core.config`) and the
mapping pipeline (:mod:`omnimap_core.pipeline`). Concrete stages live in ``omnimap_plugins``.
"""

__version__ = "0.1.0"
