"""Cameras and poses: the one definition of every frame the datasets use (numpy only).

Frames (CONTRACT.md):
- normalized object frame: the source mesh centred on its bounding-box centre and scaled so
  the longest side is 1; up is +y (ShapeNet's convention).
- camera frame: OpenCV's, x right, y down, z forward (into the scene).
- ``world_to_camera`` (4, 4) maps the normalized object frame to the camera frame and includes
  the per-object 3-DOF rotation: ``world_to_camera = view @ [R_obj 0; 0 1]``.
- ``K`` (3, 3) maps a camera-frame point to continuous image coordinates (x, y) in which the
  centre of the pixel in row r, column c is (c + 0.5, r + 0.5).
- 2-DOF view (azimuth a, elevation e, degrees): the camera sits at
  ``distance * (cos e sin a, sin e, cos e cos a)``, looks at the origin, and its up vector is
  the projection of +y; azimuth turns it about +y, elevation raises it toward +y.
- the original's scene frame (light positions in scene presets): the camera at
  (0, 0, frame_distance) looking down -z with +y up, the object at the origin; it turns with
  the camera, and ``original_to_camera`` maps it (scaled to the render's camera distance) to
  the camera frame: (x, y, z) -> s * (x, -y, frame_distance - z), s = distance / frame_distance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import CameraConfig, PoseConfig
from .seeding import rng_for

#: Blender's camera looks along its local -z with +y up; OpenCV's along +z with y down.
CV_TO_BLENDER_CAMERA = np.diag([1.0, -1.0, -1.0, 1.0])


def intrinsics(cam: CameraConfig) -> np.ndarray:
    """K (3, 3) float64 in pixels for a square image, the sensor fitted to its width."""
    w = h = cam.resolution
    f = cam.focal_length_mm / cam.sensor_mm * w
    return np.array([[f, 0.0, w / 2.0], [0.0, f, h / 2.0], [0.0, 0.0, 1.0]])


def camera_position(azimuth: float, elevation: float, distance: float) -> np.ndarray:
    """(3,) camera centre in the (rotated) object frame for a 2-DOF view, degrees."""
    a, e = np.radians(azimuth), np.radians(elevation)
    return distance * np.array([np.cos(e) * np.sin(a), np.sin(e), np.cos(e) * np.cos(a)])


def look_at(azimuth: float, elevation: float, distance: float) -> np.ndarray:
    """(4, 4) view matrix: object frame (after any object rotation) -> OpenCV camera frame."""
    c = camera_position(azimuth, elevation, distance)
    forward = -c / np.linalg.norm(c)
    up = np.array([0.0, 1.0, 0.0])
    up = up - forward * (forward @ up)  # projection of +y onto the image plane
    norm = np.linalg.norm(up)
    if norm < 1e-9:  # looking straight down or up: any up in the plane will do
        up = np.array([0.0, 0.0, -np.sign(forward[1])])
    else:
        up = up / norm
    down = -up
    right = np.cross(down, forward)
    rot = np.stack([right, down, forward])
    m = np.eye(4)
    m[:3, :3] = rot
    m[:3, 3] = -rot @ c
    return m


def rotation_matrix(axis: str, degrees: float) -> np.ndarray:
    """(3, 3) right-handed rotation about 'x', 'y' or 'z'."""
    t = np.radians(degrees)
    c, s = np.cos(t), np.sin(t)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    if axis == "z":
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    raise ValueError(f"axis must be x, y or z, not {axis!r}")


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """(3, 3) rotation uniform over SO(3) (a normalized Gaussian quaternion)."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


@dataclass(frozen=True)
class Views:
    """The sampled poses of one object.

    azimuth, elevation: (V,) float64 degrees; object_rotation: (3, 3);
    world_to_camera: (V, 4, 4) normalized object frame -> camera frame; K: (3, 3).
    """

    azimuth: np.ndarray
    elevation: np.ndarray
    object_rotation: np.ndarray
    world_to_camera: np.ndarray
    K: np.ndarray


def object_rotation(seed: int, uid: str, poses: PoseConfig) -> np.ndarray:
    """(3, 3) the per-object rotation applied before the views (identity for 2-DOF)."""
    if poses.dof == 2:
        return np.eye(3)
    rng = rng_for(seed, uid, "object_rotation")
    if poses.rotation == "uniform":
        return random_rotation(rng)
    # The original: azimuth in [0, 360) about the vertical axis, then elevation in [-90, 90].
    az = rng.uniform(0.0, 360.0)
    el = rng.uniform(-90.0, 90.0)
    return rotation_matrix("x", el) @ rotation_matrix("y", az)


def sample_views(seed: int, uid: str, poses: PoseConfig, cam: CameraConfig) -> Views:
    """The views of object ``uid``; every draw derives from (seed, uid, view) alone."""
    az = np.empty(poses.views)
    el = np.empty(poses.views)
    for v in range(poses.views):
        rng = rng_for(seed, uid, "pose", v)
        az[v] = rng.uniform(*poses.azimuth_range)
        el[v] = rng.uniform(*poses.elevation_range)
    r_obj = object_rotation(seed, uid, poses)
    m_obj = np.eye(4)
    m_obj[:3, :3] = r_obj
    w2c = np.stack([look_at(a, e, cam.distance) @ m_obj for a, e in zip(az, el)])
    return Views(az, el, r_obj, w2c, intrinsics(cam))


def original_to_camera(frame_distance: float, distance: float) -> np.ndarray:
    """(4, 4) the original's scene frame (camera at (0, 0, frame_distance) looking down -z, +y
    up) -> the OpenCV camera frame, scaled by ``distance / frame_distance`` so that the camera
    ends up at ``distance`` from the origin: (x, y, z) -> s * (x, -y, frame_distance - z)."""
    s = distance / frame_distance
    m = np.eye(4)
    m[:3, :3] = np.diag([s, -s, -s])
    m[:3, 3] = [0.0, 0.0, distance]
    return m


#: A lamp's local frame (Blender: it emits along its local -z) -> the OpenCV camera frame, at
#: the original's orientation (no rotation in the original's frame, so an area lamp faces -z
#: there, i.e. +z, forward, in the camera frame).
LAMP_TO_CAMERA_ROTATION = np.diag([1.0, -1.0, -1.0])


def lamp_matrix_world(world_to_camera: np.ndarray, position_camera: np.ndarray) -> np.ndarray:
    """(4, 4) Blender ``matrix_world`` of a lamp at ``position_camera`` (camera frame) facing
    forward along the camera's view, for the view ``world_to_camera``."""
    m = np.eye(4)
    m[:3, :3] = LAMP_TO_CAMERA_ROTATION
    m[:3, 3] = position_camera
    return np.linalg.inv(world_to_camera) @ m


def blender_camera_matrix(world_to_camera: np.ndarray) -> np.ndarray:
    """(4, 4) Blender camera ``matrix_world`` (Blender world = normalized object frame)."""
    return np.linalg.inv(world_to_camera) @ CV_TO_BLENDER_CAMERA


def transform(m: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) transform to (N, 3) points."""
    return points @ m[:3, :3].T + m[:3, 3]


def project(points: np.ndarray, K: np.ndarray, world_to_camera: np.ndarray) -> np.ndarray:
    """(N, 3) object-frame points -> (N, 3): image x, image y (continuous), camera z."""
    pc = transform(world_to_camera, points)
    uv = pc @ K.T
    return np.column_stack([uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2], pc[:, 2]])


def back_project(depth: np.ndarray, K: np.ndarray, world_to_camera: np.ndarray,
                 mask: np.ndarray | None = None) -> np.ndarray:
    """(H, W) planar depth -> (N, 3) points in the normalized object frame for the pixels of
    ``mask`` (default: depth > 0), row-major: pixel (r, c) -> d * inv(K) @ [c+.5, r+.5, 1]."""
    if mask is None:
        mask = depth > 0
    r, c = np.nonzero(mask)
    d = depth[r, c].astype(np.float64)
    pix = np.column_stack([c + 0.5, r + 0.5, np.ones_like(d)])
    pc = (pix @ np.linalg.inv(K).T) * d[:, None]
    return transform(np.linalg.inv(world_to_camera), pc)


__all__ = ["intrinsics", "camera_position", "look_at", "rotation_matrix", "random_rotation",
           "Views", "object_rotation", "sample_views", "original_to_camera",
           "lamp_matrix_world", "LAMP_TO_CAMERA_ROTATION",
           "blender_camera_matrix", "transform", "project", "back_project",
           "CV_TO_BLENDER_CAMERA"]
