"""omnimap: online RGB-D mapping with appearance (3DGS), geometry (TSDF) and instance semantics.

The shared core: stage interfaces (:mod:`omnimap_core.interfaces`), the plugin registry
(:mod:`omnimap_core.registry`), the configuration schema (:mod:`omnimap_core.config`) and the
mapping pipeline (:mod:`omnimap_core.pipeline`). Concrete stages live in ``omnimap_plugins``.
"""

import os
import sys

__version__ = "0.1.0"

#: OpenMP runtimes (torch's and Open3D's libgomp) read their wait policy once, when they load.
#: Their default spins a waiting thread for a while, which on a machine shared with other
#: processes turns every parallel region into a fight for the cores (benchmarks/RESULTS.md,
#: "Busy machine"). A user's own setting wins.
OPENMP_WAIT_POLICY = "PASSIVE"
os.environ.setdefault("OMP_WAIT_POLICY", OPENMP_WAIT_POLICY)

#: the OpenMP libraries already loaded (imported before omnimap), for which the setting came too late
OPENMP_LOADED_BEFORE = tuple(name for name in ("torch", "open3d") if name in sys.modules)
