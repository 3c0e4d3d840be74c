"""Load a source mesh and put it in the normalized object frame.

The normalized frame (CONTRACT.md): the source mesh translated so its bounding-box centre is
the origin and scaled so the longest side of the box is 1, source axes kept (ShapeNet is
y-up). ``normalized = (source - norm_center) / norm_scale``. Both the geometry and the render
stage take the frame from here, so their coordinates agree.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from ..config import GLTF_MAX_FACES
from ..errors import MeshError
from ..fileio import file_sha256
from .gltf import check_gltf, is_gltf, load_gltf_scene


def load_mesh(path: str | Path, *, max_faces: int | None = None) -> trimesh.Trimesh:
    """The source mesh as one Trimesh in source units and axes (no processing, no materials).

    Scenes are merged with their node transforms. A glTF scene (.glb, .gltf) is every mesh
    node of its default scene at its own world transform, once per node that uses the mesh
    (instances), animations ignored, skinned meshes in their bind pose as Blender places
    them (geometry/gltf.py, load_gltf_scene); its
    container is checked first, and a scene of more than ``max_faces`` triangles is refused
    before it is decoded. Raises MeshError naming the file for an unreadable, truncated or
    malformed file, too many faces, no faces, NaN or infinite vertices, or zero surface area.
    """
    path = Path(path)
    if not path.is_file():
        raise MeshError(f"{path}: mesh file not found")
    if is_gltf(path):
        # our own reader: the scene as Blender's importer places it (skins), which the
        # render stage must match (geometry/gltf.py)
        check_gltf(path, max_faces if max_faces is not None else GLTF_MAX_FACES)
        vertices, faces = load_gltf_scene(path)
    else:
        vertices, faces = _load_trimesh(path)
    if len(faces) == 0:
        raise MeshError(f"{path}: no faces")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise MeshError(f"{path}: face indices out of range")
    used = vertices[np.unique(faces)]
    if not np.isfinite(used).all():
        raise MeshError(f"{path}: NaN or infinite vertex coordinates")
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    if not np.isfinite(mesh.area) or mesh.area <= 0:
        raise MeshError(f"{path}: zero surface area")
    return mesh


def _load_trimesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    try:
        kwargs = {"skip_materials": True} if path.suffix.lower() == ".obj" else {}
        loaded = trimesh.load(str(path), process=False, force=None, **kwargs)
    except Exception as e:  # trimesh raises many types for malformed files
        raise MeshError(f"{path}: unreadable mesh ({type(e).__name__}: {e})") from e
    if isinstance(loaded, trimesh.Scene):
        meshes = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
        if not meshes:
            raise MeshError(f"{path}: no faces (the file holds no triangle mesh)")
        loaded = trimesh.util.concatenate(meshes)
    if not isinstance(loaded, trimesh.Trimesh):
        raise MeshError(f"{path}: no faces (loaded a {type(loaded).__name__})")
    vertices = np.asarray(loaded.vertices, dtype=np.float64)
    faces = np.asarray(loaded.faces, dtype=np.int64).reshape(-1, 3)
    return vertices, faces


def normalization(vertices: np.ndarray, faces: np.ndarray | None = None
                  ) -> tuple[np.ndarray, float]:
    """(norm_center (3,), norm_scale) of the bounding box of the vertices the faces use."""
    v = np.asarray(vertices, dtype=np.float64)
    if faces is not None and len(faces):
        v = v[np.unique(np.asarray(faces).ravel())]
    lo, hi = v.min(axis=0), v.max(axis=0)
    scale = float((hi - lo).max())
    if not np.isfinite(scale) or scale <= 0:
        raise MeshError("degenerate bounding box (all vertices coincide)")
    return (lo + hi) / 2.0, scale


def normalize(mesh: trimesh.Trimesh) -> tuple[trimesh.Trimesh, np.ndarray, float]:
    """(mesh in the normalized frame, norm_center, norm_scale)."""
    center, scale = normalization(mesh.vertices, mesh.faces)
    v = (np.asarray(mesh.vertices) - center) / scale
    return trimesh.Trimesh(v, mesh.faces, process=False), center, scale


def load_normalized(path: str | Path, *, max_faces: int | None = None
                    ) -> tuple[trimesh.Trimesh, np.ndarray, float]:
    """load_mesh then normalize; MeshError names the file."""
    mesh = load_mesh(path, max_faces=max_faces)
    try:
        return normalize(mesh)
    except MeshError as e:
        raise MeshError(f"{path}: {e}") from e


__all__ = ["file_sha256", "load_mesh", "normalization", "normalize", "load_normalized"]
