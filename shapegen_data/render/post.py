"""From Cycles' passes to the arrays of the render group (numpy only; no bpy here).

One render per view gives: Combined (linear, premultiplied, transparent film), Depth (planar
z of the first sample's hit, 1e10 off the object), Normal (world space, averaged over samples)
and Diffuse Color. Definitions:

- mask: the pixels whose first sample hit the object (the Depth pass is finite); depth and
  normals are defined exactly there and are 0 elsewhere, so mask == (depth > 0). (Alpha, which
  anti-aliases, differs from it on some edge pixels.)
- depth: the Depth pass as is: planar z of the first sample, which Cycles traces through the
  pixel centre (checked: back-projected pixel centres lie within 2e-5 of the mesh at 64 px).
- normal: the world normal rotated into the OpenCV camera frame, made unit, and turned to face
  the camera (any component along the view ray removed; Cycles already flips back faces).
- rgb: Combined composited over the background in linear light, then the sRGB curve (the
  Standard view transform), 8 bits.
"""

from __future__ import annotations

import numpy as np

BACKGROUND_DEPTH = 1e9   # Cycles writes 1e10 where no object is hit


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """Linear [0, 1] -> sRGB-encoded [0, 1] (IEC 61966-2-1), as Blender's Standard view."""
    x = np.clip(linear, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def srgb_decode(encoded: np.ndarray) -> np.ndarray:
    """sRGB-encoded [0, 1] -> linear [0, 1]."""
    x = np.clip(encoded, 0.0, 1.0)
    return np.where(x <= 0.04045, x / 12.92, np.power((x + 0.055) / 1.055, 2.4))


def to_uint8(x: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(x * 255.0), 0, 255).astype(np.uint8)


def pixel_rays(K: np.ndarray, h: int, w: int) -> np.ndarray:
    """(H, W, 3) camera-frame rays through pixel centres, scaled so z = 1."""
    c, r = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    pix = np.stack([c, r, np.ones_like(c)], axis=-1)
    return pix @ np.linalg.inv(K).T


def composite(combined: np.ndarray, background_linear: np.ndarray) -> np.ndarray:
    """(H, W, 4) premultiplied linear RGBA over (H, W, 3) linear background -> (H, W, 3)
    uint8 sRGB."""
    a = np.clip(combined[..., 3:4], 0.0, 1.0)
    lin = combined[..., :3] + (1.0 - a) * background_linear
    return to_uint8(srgb_encode(lin))


def data_passes(depth_pass: np.ndarray, normal_world: np.ndarray, K: np.ndarray,
                world_to_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mask (H,W) bool, depth (H,W) float32, normal (H,W,3) float32) in the camera frame."""
    h, w = depth_pass.shape
    mask = np.isfinite(depth_pass) & (depth_pass > 0) & (depth_pass < BACKGROUND_DEPTH)
    R = world_to_camera[:3, :3]
    n = normal_world.astype(np.float64) @ R.T
    unit = n / np.maximum(np.linalg.norm(n, axis=-1), 1e-12)[..., None]
    # face the camera: drop any component along the view direction (smooth normals
    # interpolated near a silhouette can lean slightly away)
    rays = pixel_rays(K, h, w)
    d = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    along = np.sum(unit * d, axis=-1)
    unit = unit - np.maximum(along, 0.0)[..., None] * d
    length = np.linalg.norm(unit, axis=-1)
    unit /= np.maximum(length, 1e-12)[..., None]
    mask &= length > 1e-6  # a pixel without a usable normal is not on the object
    depth = np.where(mask, depth_pass, 0.0).astype(np.float32)
    normal = np.where(mask[..., None], unit, 0.0).astype(np.float32)
    return mask, depth, normal


__all__ = ["srgb_encode", "srgb_decode", "to_uint8", "pixel_rays", "composite",
           "data_passes", "BACKGROUND_DEPTH"]
