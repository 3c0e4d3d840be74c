"""The 3D view's data file for one object: ``window.SHAPEGEN_MESH = {...}`` in a classic
script (pages opened from ``file://`` may load scripts but not fetch JSON).

Meshes are decimated for display only (``max_faces``) and positions quantized to uint16 per
axis over the mesh's bounding box (error below 1e-5 of the unit object), so that a 10,000
object report stays a few hundred kB per object.
"""

from __future__ import annotations

import base64
import json
from pathlib import Path

import fast_simplification
import numpy as np


def decimate(vertices: np.ndarray, faces: np.ndarray, max_faces: int
             ) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3), (F, 3) -> a mesh of at most about ``max_faces`` faces, for display only."""
    vertices = np.asarray(vertices, np.float32)
    faces = np.asarray(faces, np.int32)
    if len(faces) <= max_faces:
        return vertices, faces
    v, f = fast_simplification.simplify(vertices, faces, 1.0 - max_faces / len(faces))
    return np.asarray(v, np.float32), np.asarray(f, np.int32)


def _b64(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a).tobytes()).decode("ascii")


def quantize(points: np.ndarray) -> dict:
    """(N, 3) float -> {"lo", "hi", "data"}: uint16 little-endian per coordinate, base64."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    if len(p) == 0:
        return {"lo": [0, 0, 0], "hi": [1, 1, 1], "data": ""}
    lo, hi = p.min(axis=0), p.max(axis=0)
    span = np.where(hi > lo, hi - lo, 1.0)
    q = np.round((p - lo) / span * 65535).astype("<u2")
    return {"lo": lo.tolist(), "hi": (lo + span).tolist(), "data": _b64(q)}


def dequantize(q: dict) -> np.ndarray:
    """Inverse of :func:`quantize` -> (N, 3) float32 (for tests)."""
    u = np.frombuffer(base64.b64decode(q["data"]), "<u2").reshape(-1, 3).astype(np.float64)
    lo, hi = np.asarray(q["lo"]), np.asarray(q["hi"])
    return (lo + (hi - lo) * u / 65535).astype(np.float32)


def mesh_entry(vertices: np.ndarray, faces: np.ndarray, max_faces: int) -> dict:
    v, f = decimate(vertices, faces, max_faces)
    dtype = "uint16" if len(v) < 65536 else "uint32"
    return {"positions": quantize(v), "indices": {"dtype": dtype,
                                                  "data": _b64(f.astype("<u2" if dtype ==
                                                                        "uint16" else "<u4"))},
            "faces": int(len(f)), "faces_total": int(len(faces))}


def write_mesh_script(path: Path, watertight: dict | None, source: dict | None,
                      points: np.ndarray | None, note: str = "") -> Path:
    """Write ``path`` (.js) with the entries from :func:`mesh_entry` and the points."""
    data = {"watertight": watertight, "source": source,
            "points": quantize(points) if points is not None and len(points) else None,
            "note": note}
    path.write_text("window.SHAPEGEN_MESH = " + json.dumps(data, separators=(",", ":"))
                    + ";\n")
    return path


def read_mesh_script(path: Path) -> dict:
    """The dict a .mesh.js file assigns (for tests)."""
    text = Path(path).read_text()
    return json.loads(text[text.index("=") + 1:].strip().rstrip(";"))


__all__ = ["decimate", "quantize", "dequantize", "mesh_entry", "write_mesh_script",
           "read_mesh_script"]
