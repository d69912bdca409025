"""omnimap: online RGB-D mapping with appearance (3DGS), geometry (TSDF) and instance semantics.

The shared core: the plugin SDK (stage interfaces, :mod:`omnimap_core.interfaces`), the plugin
registry (:mod:`omnimap_core.registry`), the configuration schema (:mod:`omnimap_core.config`), the
map (:class:`omnimap_core.mapper.Mapper`) and its saved state (:mod:`omnimap_core.state`).
Concrete stages live in ``omnimap_plugins``; the commands that use the map (``omnimap run``,
``eval``, ``query``, ``render``, ``report``, ``bench``) in ``omnimap_apps``.
"""

import sys

from .runtime import set_openmp_wait_policy

__version__ = "0.1.0"

#: the OpenMP wait policy this process starts with (None: the user's, or libgomp's default);
#: it must be set before torch and Open3D load their OpenMP runtime (omnimap_core/runtime.py)
OPENMP_WAIT_POLICY = set_openmp_wait_policy()

#: the OpenMP libraries already loaded (imported before omnimap), for which the setting came too late
OPENMP_LOADED_BEFORE = tuple(name for name in ("torch", "open3d") if name in sys.modules)
