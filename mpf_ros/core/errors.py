"""Error types of the MPF core. All derive from ``MPFError`` (itself a ``ValueError``)."""

from __future__ import annotations


class MPFError(ValueError):
    """Base class of every error the core raises on bad input."""


class ConfigError(MPFError):
    """A parameter is out of range or inconsistent."""


class MapFormatError(MPFError):
    """A template store cannot be read: truncated, corrupted or not a map at all."""


class MapCompatibilityError(MPFError):
    """A template store is valid but does not fit the requested configuration."""


class ImageError(MPFError):
    """An image has the wrong shape, type or size."""


class ModelError(MPFError):
    """A CNN model cannot be loaded or gives an output of the wrong shape."""
