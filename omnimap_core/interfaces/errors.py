"""Errors raised at stage, plugin, config and file boundaries.

Every message names what was wrong and where (stage, config key or file), so that a user can fix
the input without reading a traceback.
"""

from __future__ import annotations


class OmniMapError(Exception):
    """Base class of every error omnimap raises on purpose."""


class StageInputError(OmniMapError, ValueError):
    """Data handed across a stage boundary has the wrong shape, dtype or value range."""

    def __init__(self, stage: str, field: str, problem: str):
        self.stage, self.field, self.problem = stage, field, problem
        super().__init__(f"[{stage}] {field}: {problem}")


class DatasetError(OmniMapError):
    """A dataset on disk is missing, unreadable or inconsistent; the message names the file."""


class PluginError(OmniMapError):
    """A plugin could not be found, registered or built."""


class ConfigError(OmniMapError, ValueError):
    """A configuration value or key is invalid; the message names the config key."""
