"""Error types a caller can catch. Every message names the file and the cause."""

from __future__ import annotations


class ShapegenError(Exception):
    """Base class of every error shapegen raises on purpose."""


class InputError(ShapegenError):
    """Bad input or bad usage: a missing path, a wrong layout, an invalid preset (exit 2)."""


class ConfigError(InputError):
    """A configuration or scene preset that does not validate (names file, key and value)."""


class MeshError(ShapegenError):
    """A mesh that cannot be loaded or made watertight (names the file and the cause)."""


class RenderError(ShapegenError):
    """A render that failed, crashed or timed out (names the object and the cause)."""


class ShardError(ShapegenError):
    """A shard or index that is missing, truncated, or fails its checks (names the shard)."""


class NotAvailableError(InputError):
    """A capability that needs an optional extra that is not installed (exit 2)."""
