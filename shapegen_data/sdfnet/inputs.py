"""Network inputs from one rendered view: the RGB image (``img``) and the 2.5D sketch
(``gt`` depth and normals, or the estimator's ``est``).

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


def sketch_input(depth: np.ndarray, normal: np.ndarray, mask: np.ndarray, size: int
                 ) -> np.ndarray:
    """The ``gt`` input (4, size, size) float32: depth with the background at
    BACKGROUND_DEPTH, then the camera-frame unit normal (0 on the background)."""
    sketch, m = sketch_target(depth, normal, mask, size)
    sketch[0][m[0] == 0] = BACKGROUND_DEPTH
    return sketch


def compose_sketch(estimate: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The ``est`` input: estimator output (B, 4, H, W) and the ground-truth silhouette
    (B, 1, H, W), as the paper uses to make absolute depth -> (B, 4, H, W), laid out as
    :func:`sketch_input` (background depth BACKGROUND_DEPTH, normals 0 there)."""
    fg = mask > 0.5
    depth = torch.where(fg, estimate[:, :1], torch.full_like(estimate[:, :1], BACKGROUND_DEPTH))
    normal = estimate[:, 1:] * fg
    return torch.cat([depth, normal], dim=1)


__all__ = ["IMAGENET_MEAN", "IMAGENET_STD", "BACKGROUND_DEPTH", "INPUT_KINDS",
           "DEFAULT_IMAGE_SIZE", "input_channels", "rgb_input", "resize_nearest",
           "sketch_target", "sketch_input", "compose_sketch"]
