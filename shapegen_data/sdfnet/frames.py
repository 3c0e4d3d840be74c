"""Which frame the network sees points in (numpy only).

- ``oc`` (object-centred): the normalized object frame of the geometry shards.
- ``2dof`` / ``3dof`` (viewer-centred): the object frame turned by the rotation part of the
  view's ``world_to_camera`` (which includes the per-object 3-DOF rotation; identity for
  2-DOF data). Rotation only, no translation, so the object stays centred on the origin and
  signed distances are unchanged.
"""

from __future__ import annotations

import numpy as np

COORDS = ("oc", "2dof", "3dof")


def frame_rotation(world_to_camera: np.ndarray, coords: str) -> np.ndarray:
    """(3, 3) rotation taking normalized-object-frame vectors into the network's frame."""
    if coords not in COORDS:
        raise ValueError(f"coords must be one of {COORDS}, not {coords!r}")
    if coords == "oc":
        return np.eye(3, dtype=np.float32)
    return np.asarray(world_to_camera, dtype=np.float64)[:3, :3].astype(np.float32)


def to_frame(points: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """(N, 3) points or unit normals in the object frame -> (N, 3) float32 in the frame of
    ``rotation`` (from :func:`frame_rotation`)."""
    return (np.asarray(points, dtype=np.float32) @ np.asarray(rotation, np.float32).T
            ).astype(np.float32)


__all__ = ["COORDS", "frame_rotation", "to_frame"]
