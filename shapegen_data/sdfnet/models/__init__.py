"""The networks, one per file; each file holds a network and nothing else."""

from .estimator import SketchEstimator
from .resnet import ResNet18
from .sdfnet import CBatchNorm, CResnetBlock, SDFDecoder, SDFNet, ShapeEncoder

__all__ = ["ResNet18", "SketchEstimator", "ShapeEncoder", "SDFDecoder", "SDFNet",
           "CBatchNorm", "CResnetBlock"]
