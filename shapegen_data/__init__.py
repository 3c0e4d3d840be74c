"""shapegen: training and test data for single-image 3D shape reconstruction (SDFNet)."""

__version__ = "0.1.0"
