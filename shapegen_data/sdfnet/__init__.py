"""The bundled SDFNet trainer: the only place that imports torch.

- ``models/``: the networks (ResNet-18, the U-Net 2.5D estimator, SDFNet's encoder and CBN
  decoder), one per file, nothing else in them.
- ``frames.py``, ``inputs.py``: the network's frame (oc / 2dof / 3dof) and inputs (img / gt /
  est) from one view (numpy).
- ``data.py``: torch Datasets over the dataset reader and the step-indexed sampler.
- ``losses.py``, ``train.py``, ``checkpoint.py``: losses, the loop, run directories.
- ``evaluate.py``: grid prediction, marching cubes, scoring, per-category means.
- ``synthetic.py``: an in-memory box dataset behind the reader API (tests, benchmark).
- ``cli.py``: what ``shapegen train`` and ``shapegen eval`` call.

Importing this package does not import torch; the modules above do.
"""
