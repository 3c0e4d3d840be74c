"""The networks, one per file; each file holds a network and nothing else, and
:func:`build_model`, the network of a run's configuration."""

from __future__ import annotations

from torch import nn

from ..inputs import input_channels
from .estimator import SketchEstimator, SketchFromEstimate
from .resnet import ResNet18
from .sdfnet import CBatchNorm, CResnetBlock, SDFDecoder, SDFNet, ShapeEncoder


def build_model(cfg) -> nn.Module:
    """The network a run trains: the estimator for ``cfg.task == "estimator"``, else SDFNet
    with the input channels of ``cfg.input_kind`` (any object with those attributes, e.g. a
    :class:`~shapegen_data.sdfnet.config.TrainConfig`)."""
    if cfg.task == "estimator":
        return SketchEstimator()
    return SDFNet(in_channels=input_channels(cfg.input_kind))


__all__ = ["ResNet18", "SketchEstimator", "SketchFromEstimate", "ShapeEncoder", "SDFDecoder",
           "SDFNet", "CBatchNorm", "CResnetBlock", "build_model"]
