"""Stages over work units, caching, and the local / Ray / SLURM executors."""

from .build import build_dataset, render_dataset

__all__ = ["build_dataset", "render_dataset"]
