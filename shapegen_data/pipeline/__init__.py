"""Stages over work units, caching, and the local / Ray / SLURM executors."""

from __future__ import annotations

from ..errors import NotAvailableError


def build_dataset(root, out, **opts):
    raise NotAvailableError("shapegen build is not available in this version of shapegen yet "
                            "(the geometry, render and shard stages land in later issues)")


def render_dataset(out, **opts):
    raise NotAvailableError("shapegen render is not available in this version of shapegen yet")
