"""SDFNet: a ResNet-18 shape encoder and an Occupancy-Networks-style decoder with conditional
batch norm (the original SDFNet/model.py). The same network, predicting occupancy logits, is
the paper's OccNet VC baseline (``--rep occ``)."""

from __future__ import annotations

import torch
from torch import nn

from torch.nn import functional as F

from .resnet import ResNet18


def _pointwise(conv: nn.Conv1d, x: torch.Tensor) -> torch.Tensor:
    """A 1x1 Conv1d applied to features-last (B, T, C_in) -> (B, T, C_out): the same
    parameters as a matrix product, about twice as fast on the CPU as the convolution."""
    return F.linear(x, _matrix(conv), conv.bias)


def _matrix(conv: nn.Conv1d) -> torch.Tensor:
    """A 1x1 Conv1d's weight (C_out, C_in, 1) as the matrix (C_out, C_in): a view, so its
    gradient is a reshape (indexing ``[:, :, 0]`` would zero-fill and copy a full-size
    gradient in the backward pass, 34 of them a step)."""
    return conv.weight.flatten(1)


class _FoldedBatchNorm(torch.autograd.Function):
    """Training-mode batch norm over (B, T) of features-last x (B, T, C), folded into a
    per-item scale and shift: ``y = x * scale + shift`` (B, T, C) with ``scale = gamma *
    rsqrt(var + eps)``, ``shift = beta - scale * mean`` for the code's gamma, beta (B, C)
    and the biased batch statistics var, mean (C,), also returned (not differentiable) for
    the running-statistics update.

    The backward pass is batch norm's closed form in two reductions over (B, T) (the sums of
    gy and gy * x per item and channel) and one multiply-add pass for the input's gradient,
    where autograd through ``var_mean`` and ``addcmul`` makes a dozen passes over the
    (B, T, C) features. Same gradients up to float rounding (test against autograd)."""

    @staticmethod
    def forward(ctx, x, gamma, beta, eps: float):
        b, t, ch = x.shape
        var, mean = torch.var_mean(x.reshape(b * t, ch), dim=0, correction=0)
        rstd = torch.rsqrt(var + eps)
        scale = gamma * rstd
        shift = beta - scale * mean
        ctx.save_for_backward(x, gamma, mean, rstd)
        ctx.mark_non_differentiable(var, mean)
        return torch.addcmul(shift[:, None, :], x, scale[:, None, :]), var, mean

    @staticmethod
    def backward(ctx, gy, _gvar, _gmean):
        x, gamma, mean, rstd = ctx.saved_tensors
        n = x.shape[0] * x.shape[1]
        s1 = gy.sum(1)                            # (B, C): sum over T of gy
        s2 = (gy * x).sum(1)                      # (B, C): sum over T of gy * x
        g_gamma = rstd * (s2 - mean * s1)         # sum over T of gy * x_hat
        m1 = (gamma * s1).sum(0) / n              # (C,) mean over (B, T) of d x_hat
        m2 = (gamma * g_gamma).sum(0) / n         # (C,) mean of d x_hat * x_hat
        # dx = rstd * (d x_hat - m1 - x_hat * m2), x_hat = (x - mean) * rstd, written as
        # gy * scale + x * a + c with per-channel a, c: two passes over the features
        a = -(rstd * rstd) * m2
        gx = torch.addcmul(-rstd * m1 - a * mean, x, a)
        gx.addcmul_(gy, (gamma * rstd)[:, None, :])
        return gx, g_gamma, s1, None


class ShapeEncoder(nn.Module):
    """ResNet-18 with its first convolution taking ``in_channels`` (3 for RGB, 4 for depth and
    normals), then a linear layer to the shape code: (B, C, H, W) -> (B, latent_dim)."""

    def __init__(self, in_channels: int = 3, latent_dim: int = 256):
        super().__init__()
        self.features = ResNet18(in_channels=in_channels, num_classes=None)
        self.fc = nn.Linear(512, latent_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc(self.features(x))


class CBatchNorm(nn.Module):
    """Batch norm over (B, C, T) features (no affine of its own) whose scale and shift are
    1x1 convolutions of the code c (B, latent_dim); initialized to the identity map."""

    def __init__(self, latent_dim: int, channels: int):
        super().__init__()
        self.conv_gamma = nn.Conv1d(latent_dim, channels, 1)
        self.conv_beta = nn.Conv1d(latent_dim, channels, 1)
        self.bn = nn.BatchNorm1d(channels, affine=False)
        nn.init.zeros_(self.conv_gamma.weight)
        nn.init.zeros_(self.conv_beta.weight)
        nn.init.ones_(self.conv_gamma.bias)
        nn.init.zeros_(self.conv_beta.bias)

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """x (B, C, T), c (B, latent_dim) -> (B, C, T)."""
        c = c.unsqueeze(2)
        return self.conv_gamma(c) * self.bn(x) + self.conv_beta(c)

    def forward_last(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """The same on features-last x (B, T, C) -> (B, T, C)."""
        b, t, ch = x.shape
        gamma = F.linear(c, _matrix(self.conv_gamma), self.conv_gamma.bias)
        beta = F.linear(c, _matrix(self.conv_beta), self.conv_beta.bias)
        if not self.training and self.bn.track_running_stats and self.bn.running_var is not None:
            # eval: the normalization folds into the code's scale and shift (one pass)
            s = torch.rsqrt(self.bn.running_var + self.bn.eps)
            scale = gamma * s
            shift = beta - scale * self.bn.running_mean
            return torch.addcmul(shift[:, None, :], x, scale[:, None, :])
        # (a synchronized batch norm under DDP keeps its own forward: its statistics span
        # the ranks)
        if not (self.training and type(self.bn) is nn.BatchNorm1d
                and self.bn.track_running_stats and b * t > 1):
            xn = self.bn(x.reshape(b * t, ch)).reshape(b, t, ch)
            return gamma[:, None, :] * xn + beta[:, None, :]
        # train: the batch statistics folded into the code's scale and shift: one pass for
        # the statistics and one multiply-add, where BatchNorm1d then the code's scale and
        # shift make three passes over the (B * T, C) features (and three back)
        bn = self.bn
        y, var, mean = _FoldedBatchNorm.apply(x, gamma, beta, bn.eps)
        with torch.no_grad():  # BatchNorm1d's own running-statistics update
            bn.num_batches_tracked.add_(1)
            m = (1.0 / float(bn.num_batches_tracked) if bn.momentum is None
                 else bn.momentum)
            bn.running_mean.lerp_(mean, m)
            bn.running_var.lerp_(var * (b * t / (b * t - 1)), m)
        return y


class CResnetBlock(nn.Module):
    """CBN-ReLU-conv1x1-CBN-ReLU-conv1x1 with a residual connection; the last conv starts at
    zero so every block starts as the identity."""

    def __init__(self, latent_dim: int, width: int):
        super().__init__()
        self.bn_0 = CBatchNorm(latent_dim, width)
        self.bn_1 = CBatchNorm(latent_dim, width)
        self.fc_0 = nn.Conv1d(width, width, 1)
        self.fc_1 = nn.Conv1d(width, width, 1)
        self.actvn = nn.ReLU()
        nn.init.zeros_(self.fc_1.weight)

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """x (B, width, T), c (B, latent_dim) -> (B, width, T)."""
        net = self.fc_0(self.actvn(self.bn_0(x, c)))
        return x + self.fc_1(self.actvn(self.bn_1(net, c)))

    def forward_last(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """The same on features-last x (B, T, width)."""
        # ReLU in place: the CBN's output is a fresh tensor no backward formula reads
        net = _pointwise(self.fc_0, F.relu(self.bn_0.forward_last(x, c), inplace=True))
        return x + _pointwise(self.fc_1, F.relu(self.bn_1.forward_last(net, c), inplace=True))


class SDFDecoder(nn.Module):
    """Query points (B, T, 3) and codes (B, latent_dim) -> one value per point (B, T): a 1x1
    conv lifts xyz to ``width``, five conditional ResNet blocks, a final CBN, ReLU, and a 1x1
    conv to one value (SDF, or occupancy logit). The 1x1 convolutions run as matrix
    products on features-last tensors (same parameters, faster)."""

    def __init__(self, point_dim: int = 3, latent_dim: int = 256, width: int = 256,
                 blocks: int = 5):
        super().__init__()
        self.fc_p = nn.Conv1d(point_dim, width, 1)
        self.blocks = nn.ModuleList(CResnetBlock(latent_dim, width) for _ in range(blocks))
        self.bn = CBatchNorm(latent_dim, width)
        self.fc_out = nn.Conv1d(width, 1, 1)

    def forward(self, points: torch.Tensor, code: torch.Tensor) -> torch.Tensor:
        net = _pointwise(self.fc_p, points)
        for block in self.blocks:
            net = block.forward_last(net, code)
        return _pointwise(self.fc_out, F.relu(self.bn.forward_last(net, code), inplace=True)
                          ).squeeze(-1)


class SDFNet(nn.Module):
    """Image-like input (B, C, H, W) and query points (B, T, 3) -> (B, T) values."""

    def __init__(self, in_channels: int = 4, latent_dim: int = 256, width: int = 256):
        super().__init__()
        self.encoder = ShapeEncoder(in_channels, latent_dim)
        self.decoder = SDFDecoder(3, latent_dim, width)

    def forward(self, inputs: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        return self.decoder(points, self.encoder(inputs))
