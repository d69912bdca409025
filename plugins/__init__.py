"""Built-in omnimap plugins (installed as ``omnimap_plugins``; the repository folder is ``plugins/``).

One sub-package per stage. Each plugin module implements hooks of
:mod:`omnimap_core.hookspecs` and is named by an entry point in ``pyproject.toml``, exactly as a
third-party plugin package would be.
"""
