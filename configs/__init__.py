"""Hydra configuration groups of omnimap (installed as ``omnimap_configs``; see config.yaml)."""
