"""Network inputs from one rendered view: the RGB image (``img``) and the 2.5D sketch
(``gt`` depth and normals, or the estimator's ``est``).

Depth as the paper (after GenRe) and the original: the estimator predicts *normalized* depth
``n = (d - d_min) / (d_max - d_min)`` inside the silhouette, where (d_min, d_max) is the range
of the view's planar depth over its silhouette (the original's ``depth_NPZ`` ``min_max``), and
the consumer turns it back into absolute depth ``d = n (d_max - d_min) + d_min`` on the
ground-truth silhouette, background at BACKGROUND_DEPTH (the original ``dataloader.py``).

8-bit depth, as the original loader (``dataloader.py``): its depth files hold ``1 - n`` as
floats, which it turns into 8 bits (``np.uint8(x * 255)``, truncation) before resizing to
the input size, then back to ``n`` and to absolute depth; :func:`quantize_depth` is that step
(``depth_8bit=True``, the trainer's default; False keeps floats).

Preprocessing is numpy (runs in DataLoader workers); :func:`compose_sketch` is its torch twin
for estimates made on the training device.
"""

from __future__ import annotations

import numpy as np
import torch
from PIL import Image

#: ImageNet statistics, as torchvision's ``Normalize`` in the original.
IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)
#: Depth given to background pixels of the sketch; the original set them to 10 ("max value"),
#: far behind any object (the camera sits a few units from the centre of a unit-sized object).
BACKGROUND_DEPTH = 10.0
INPUT_KINDS = ("img", "gt", "est")
DEFAULT_IMAGE_SIZE = 224


def input_channels(kind: str) -> int:
    """Channels of the shape encoder's input: 3 for ``img``, 4 (depth + normal) otherwise."""
    if kind not in INPUT_KINDS:
        raise ValueError(f"input must be one of {INPUT_KINDS}, not {kind!r}")
    return 3 if kind == "img" else 4


def rgb_input(rgb: np.ndarray, size: int) -> np.ndarray:
    """(H, W, 3) uint8 -> (3, size, size) float32, bilinear resize, ImageNet-normalized."""
    img = Image.fromarray(np.asarray(rgb, dtype=np.uint8))
    if img.size != (size, size):
        img = img.resize((size, size), Image.BILINEAR)
    x = np.asarray(img, dtype=np.float32) / 255.0
    return ((x - IMAGENET_MEAN) / IMAGENET_STD).transpose(2, 0, 1).copy()


def resize_nearest(a: np.ndarray, size: int) -> np.ndarray:
    """(H, W[, C]) -> (size, size[, C]) by nearest pixel centres (no blending of foreground
    with background, which would invent depths between the object and the far plane)."""
    h, w = a.shape[:2]
    if (h, w) == (size, size):
        return a
    rows = np.minimum(((np.arange(size) + 0.5) * h / size).astype(np.int64), h - 1)
    cols = np.minimum(((np.arange(size) + 0.5) * w / size).astype(np.int64), w - 1)
    return a[rows][:, cols]


def sketch_target(depth: np.ndarray, normal: np.ndarray, mask: np.ndarray, size: int
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Depth (H, W), normal (H, W, 3), mask (H, W) -> raw sketch (4, size, size) float32
    (depth then camera-frame normal, 0 off the object) and mask (1, size, size) float32."""
    m = resize_nearest(np.asarray(mask, dtype=bool), size)
    d = resize_nearest(np.asarray(depth, dtype=np.float32), size)
    n = resize_nearest(np.asarray(normal, dtype=np.float32), size)
    sketch = np.concatenate([d[None], n.transpose(2, 0, 1)], axis=0).astype(np.float32)
    sketch *= m[None]
    return sketch, m[None].astype(np.float32)


def depth_range(depth: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(2,) float32 (d_min, d_max): the planar depth's range over the silhouette of one view
    (H, W) at its stored resolution; (0, 1) for an empty silhouette, and d_max > d_min."""
    d = np.asarray(depth, dtype=np.float32)[np.asarray(mask, dtype=bool)]
    if d.size == 0:
        return np.array([0.0, 1.0], np.float32)
    lo, hi = float(d.min()), float(d.max())
    return np.array([lo, max(hi, lo + 1e-6)], np.float32)


def normalize_depth(depth: np.ndarray, mask: np.ndarray, rng: np.ndarray) -> np.ndarray:
    """Planar depth (..., H, W) -> normalized depth in [0, 1] on ``mask``, 0 elsewhere, with
    ``rng`` = (d_min, d_max) from :func:`depth_range`."""
    lo, hi = float(rng[0]), float(rng[1])
    n = (np.asarray(depth, np.float32) - lo) / (hi - lo)
    return np.where(np.asarray(mask, bool), np.clip(n, 0.0, 1.0), 0.0).astype(np.float32)


def estimator_target(depth: np.ndarray, normal: np.ndarray, mask: np.ndarray, size: int
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The estimator's target (4, size, size) float32 (normalized depth, camera-frame normal;
    0 off the object), the mask (1, size, size) float32 and the view's depth range (2,)."""
    rng = depth_range(depth, mask)
    sketch, m = sketch_target(depth, normal, mask, size)
    sketch[0] = normalize_depth(sketch[0], m[0] > 0, rng)
    return sketch, m, rng


def quantize_depth(normalized):
    """Normalized depth n in [0, 1] (numpy array or tensor, any shape) -> n as the
    original's 8-bit files give it back: ``1 - floor((1 - n) * 255) / 255``, in float32 as
    it computed (``convert_exr.py`` stored ``1 - n`` as float32, ``dataloader.py`` cast
    ``x * 255`` to uint8, which truncates). Values in [0, 1], steps of 1/255; the result's
    type is the input's (float32 for numpy, the input dtype for tensors)."""
    if isinstance(normalized, torch.Tensor):
        x = 1.0 - normalized.clamp(0.0, 1.0).float()
        return (1.0 - torch.floor(x * 255.0) / 255.0).to(normalized.dtype)
    x = np.float32(1.0) - np.clip(np.asarray(normalized, np.float32), 0.0, 1.0)
    return (1.0 - np.floor(x * np.float32(255.0)).astype(np.float64) / 255.0).astype(np.float32)


def sketch_input(depth: np.ndarray, normal: np.ndarray, mask: np.ndarray, size: int,
                 depth_8bit: bool = False) -> np.ndarray:
    """The ``gt`` input (4, size, size) float32: depth with the background at
    BACKGROUND_DEPTH, then the camera-frame unit normal (0 on the background).

    ``depth_8bit``: as the original loader, the view's depth (H, W) is normalized over its
    silhouette (:func:`depth_range`), quantized to 8 bits (:func:`quantize_depth`) at the
    stored resolution, resized, and made absolute again; False: the float depth, resized."""
    sketch, m = sketch_target(depth, normal, mask, size)
    if depth_8bit:
        rng = depth_range(depth, mask)
        n = quantize_depth(normalize_depth(depth, mask, rng))
        d = resize_nearest(n, size) * (rng[1] - rng[0]) + rng[0]
        sketch[0] = d.astype(np.float32)
    sketch[0][m[0] == 0] = BACKGROUND_DEPTH
    return sketch


def absolute_depth(normalized: torch.Tensor, mask: torch.Tensor, rng: torch.Tensor
                   ) -> torch.Tensor:
    """Normalized depth (B, 1, H, W), the ground-truth silhouette (B, 1, H, W) and each
    view's (d_min, d_max) (B, 2) -> absolute planar depth (B, 1, H, W) on the silhouette,
    BACKGROUND_DEPTH elsewhere (the original's de-normalization)."""
    lo = rng[:, :1, None, None].to(normalized.dtype)
    hi = rng[:, 1:, None, None].to(normalized.dtype)
    d = normalized * (hi - lo) + lo
    return torch.where(mask > 0.5, d, torch.full_like(d, BACKGROUND_DEPTH))


def compose_sketch(estimate: torch.Tensor, mask: torch.Tensor, rng: torch.Tensor,
                   depth_8bit: bool = False) -> torch.Tensor:
    """The ``est`` input: estimator output (B, 5, H, W) (normalized depth, normal,
    silhouette logit), the ground-truth silhouette (B, 1, H, W) and each view's depth range
    (B, 2), as the paper uses them to make absolute depth -> (B, 4, H, W), laid out as
    :func:`sketch_input` (background depth BACKGROUND_DEPTH, normals 0 there).
    ``depth_8bit``: the normalized depth quantized as the original's files
    (:func:`quantize_depth`) first."""
    fg = mask > 0.5
    n = estimate[:, :1]
    if depth_8bit:
        n = quantize_depth(n)
    depth = absolute_depth(n, mask, rng)
    normal = estimate[:, 1:4] * fg
    return torch.cat([depth, normal], dim=1)


__all__ = ["IMAGENET_MEAN", "IMAGENET_STD", "BACKGROUND_DEPTH", "INPUT_KINDS",
           "DEFAULT_IMAGE_SIZE", "input_channels", "rgb_input", "resize_nearest",
           "sketch_target", "sketch_input", "quantize_depth", "depth_range", "normalize_depth",
           "estimator_target",
           "absolute_depth", "compose_sketch"]
