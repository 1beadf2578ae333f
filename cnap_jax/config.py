"""Training configuration: frozen dataclasses, one docstring per field, parsed by tyro."""

from __future__ import annotations


class ConfigError(ValueError):
    """A configuration value is invalid; the message names the field in one sentence."""
