"""One object to render: what the pipeline hands the render worker (no bpy here)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class RenderJob:
    """An object to render.

    uid: the object's id (keys every random draw with ``seed``).
    mesh_path: the source OBJ (ShapeNet layout: textures in ``../images/``).
    root: the dataset root; a material library or texture whose path resolves outside it is
        refused and never read.
    norm_center, norm_scale: the normalized frame of the geometry stage,
        ``normalized = (source - norm_center) / norm_scale``.
    seed: the build seed.
    """

    uid: str
    mesh_path: str
    root: str
    norm_center: tuple[float, float, float]
    norm_scale: float
    seed: int = 0


__all__ = ["RenderJob"]
