"""Training losses (the original SDFNet/utils.py and train.py)."""

from __future__ import annotations

import torch
from torch.nn import functional as F

#: The isovalue of the surface on the stored values. The original's values were distances to
#: the polygon soup and its surface their 0.003 level set; ours are signed distances to that
#: 0.003 offset surface itself (the watertight mesh), so the same surface is our level 0.
#: Occupancy targets are sdf <= ISO and meshes are extracted there.
ISO = 0.0
#: The original's iso: its values (distances to the polygon soup) are ours + RAW_SHIFT.
RAW_SHIFT = 0.003
#: The loss's 4x band, on the original's raw values: |raw| < 0.01, i.e. -0.013 < ours < 0.007.
NEAR_SURFACE = 0.01
NEAR_WEIGHT = 4.0
#: OccNet extracts meshes at this occupancy probability.
OCC_THRESHOLD = 0.2
REPS = ("sdf", "occ")


def sdf_loss(pred: torch.Tensor, sdf: torch.Tensor, near: float = NEAR_SURFACE,
             weight: float = NEAR_WEIGHT, shift: float = RAW_SHIFT) -> torch.Tensor:
    """L1 between predicted and true SDF (B, T) (our stored values, surface at 0), points
    whose original raw value ``sdf + shift`` has ``|sdf + shift| < near`` weighted by
    ``weight`` (the original's LpLoss weights |raw| < 0.01 on values whose surface is the
    0.003 level); summed over the points, averaged over the batch."""
    w = torch.where((sdf + shift).abs() < near, torch.full_like(sdf, weight),
                    torch.ones_like(sdf))
    return ((pred.float() - sdf).abs() * w).sum(dim=-1).mean()


def occupancy_targets(sdf: torch.Tensor, iso: float = ISO) -> torch.Tensor:
    """1 inside (sdf <= iso), 0 outside, float."""
    return (sdf <= iso).to(torch.float32)


def occ_loss(logits: torch.Tensor, sdf: torch.Tensor, iso: float = ISO) -> torch.Tensor:
    """Binary cross-entropy of occupancy logits (B, T) against sdf <= iso (mean)."""
    return F.binary_cross_entropy_with_logits(logits.float(), occupancy_targets(sdf, iso))


def shape_loss(rep: str, pred: torch.Tensor, sdf: torch.Tensor) -> torch.Tensor:
    if rep == "sdf":
        return sdf_loss(pred, sdf)
    if rep == "occ":
        return occ_loss(pred, sdf)
    raise ValueError(f"rep must be one of {REPS}, not {rep!r}")


def inside(values, rep: str):
    """Where the network's values are inside the shape: SDF <= ISO, or occupancy probability
    >= OCC_THRESHOLD for ``rep="occ"`` (values are probabilities then, not logits). Works on
    numpy arrays and tensors alike."""
    if rep == "sdf":
        return values <= ISO
    if rep == "occ":
        return values >= OCC_THRESHOLD
    raise ValueError(f"rep must be one of {REPS}, not {rep!r}")


def sketch_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The estimator's loss: MSE of normalized depth and normals (pred[:, :4] against
    target (B, 4, H, W)) over the silhouette (B, 1, H, W), plus the binary cross-entropy of
    the silhouette logit pred[:, 4:5] against the mask over every pixel."""
    err = (pred[:, :4].float() - target) ** 2 * mask
    mse = err.sum() / (mask.sum() * 4).clamp_min(1.0)
    if pred.shape[1] < 5:
        return mse
    return mse + F.binary_cross_entropy_with_logits(pred[:, 4:5].float(), mask)


__all__ = ["ISO", "RAW_SHIFT", "NEAR_SURFACE", "NEAR_WEIGHT", "OCC_THRESHOLD", "REPS", "sdf_loss",
           "occ_loss", "occupancy_targets", "shape_loss", "inside", "sketch_loss"]
