"""Checks that a mesh is a closed, outward-oriented 2-manifold with positive volume (manifold3d).

manifold3d repairs nothing: it builds its half-edge structure from the triangles and reports
why it cannot (non-manifold edges, open boundaries, NaN vertices). Its status and volume are
what a shard may rely on, so a mesh that fails here never becomes a sample.
"""

from __future__ import annotations

import manifold3d
import numpy as np


class InvalidMesh(ValueError):
    """The mesh is not a closed 2-manifold with positive volume; the message says why."""


#: manifold3d 4 raises this (with the status enum as ``code``) where 3.x returned a Manifold
#: whose status() said the same; both are read the same way below.
_ManifoldError = getattr(manifold3d, "ManifoldError", ())


def _manifold(vertices: np.ndarray, faces: np.ndarray):
    """-> (Manifold or None, status: a manifold3d.Error member)."""
    v = np.array(vertices, dtype=np.float32, order="C", copy=True)
    f = np.array(faces, dtype=np.uint32, order="C", copy=True).reshape(-1, 3)
    try:
        m = manifold3d.Manifold(manifold3d.Mesh(vert_properties=v, tri_verts=f))
    except _ManifoldError as e:
        return None, e.code
    return m, m.status()


def _status_name(status) -> str:
    """The enum member's own name ("NoError", "NotManifold", ...): stable across manifold3d
    releases, unlike str(), whose text changed in 4.0 ("No error")."""
    return status.name


def _report(m, status) -> dict:
    if m is None or status != manifold3d.Error.NoError:
        return {"status": _status_name(status), "volume": 0.0, "area": 0.0, "genus": 0,
                "faces": 0 if m is None else int(m.num_tri())}
    return {"status": _status_name(status), "volume": float(m.volume()),
            "area": float(m.surface_area()), "genus": int(m.genus()), "faces": int(m.num_tri())}


def manifold_report(vertices: np.ndarray, faces: np.ndarray) -> dict:
    """{status, volume, area, genus, faces} of vertices (V, 3), faces (F, 3) as manifold3d
    sees them (float32 positions, as stored in the shards). Raises nothing."""
    if len(faces) == 0:
        return {"status": "Empty", "volume": 0.0, "area": 0.0, "genus": 0, "faces": 0}
    return _report(*_manifold(vertices, faces))


def validate_closed_manifold(vertices: np.ndarray, faces: np.ndarray
                             ) -> tuple[np.ndarray, np.ndarray, dict]:
    """The mesh as manifold3d keeps it -> (vertices (V', 3) float32, faces (F', 3) int64,
    report), or InvalidMesh unless the status is NoError and the volume positive.

    manifold3d drops degenerate triangles (collapsed edges) and renumbers vertices; the
    returned mesh is the one it validated, so it is what must be stored.
    """
    if len(faces) == 0:
        raise InvalidMesh("no triangles")
    m, status = _manifold(vertices, faces)
    rep = _report(m, status)
    if status != manifold3d.Error.NoError:
        raise InvalidMesh(f"not a closed 2-manifold (manifold3d status {rep['status']})")
    if not rep["volume"] > 0:
        raise InvalidMesh(f"non-positive volume {rep['volume']:.3g} (inside out or empty)")
    out = m.to_mesh()
    v = np.array(out.vert_properties, dtype=np.float32)[:, :3].copy()
    f = np.array(out.tri_verts, dtype=np.int64)
    return v, f, rep


__all__ = ["InvalidMesh", "manifold_report", "validate_closed_manifold"]
