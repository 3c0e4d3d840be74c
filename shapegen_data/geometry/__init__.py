"""Normalize, watertight, SDF samples, surface and IoU points (numpy only).

``compute_geometry`` (stage.py) is the geometry stage for one object: source mesh
-> the CONTRACT geometry datasets, as named steps. The steps' work, one module each:

- normalize.py: load the soup, centre and scale it into the normalized frame
- watertight.py: narrow-band offset surface of the unsigned distance (marching cubes)
- validate.py: closed 2-manifold with positive volume (manifold3d), else MeshError
- simplify.py: quadric simplification to the face budget where fidelity holds
- sampling.py: SDF samples ("paper" or "sdfnet-code" layout) and IoU points
- surface.py: area-uniform surface points with unit outward normals
- distance.py, sdf.py: exact distances and signs
"""

from __future__ import annotations

from .stage import compute_geometry

__all__ = ["compute_geometry"]
