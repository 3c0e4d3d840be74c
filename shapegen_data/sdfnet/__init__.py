"""The bundled SDFNet trainer: the only place that imports torch.

- ``models/``: the networks (ResNet-18, the U-Net 2.5D estimator, SDFNet's encoder and CBN
  decoder), one per file, nothing else in them.
- ``frames.py``, ``inputs.py``: the network's frame (oc / 2dof / 3dof) and inputs (img / gt /
  est) from one view (numpy).
- ``data.py``: torch Datasets over the dataset reader and the step-indexed sampler.
- ``config.py``: ``TrainConfig`` (the original's regime), presets, ``resolve_device``.
- ``losses.py``, ``train.py``, ``checkpoint.py``: losses, the loop, run directories
  (checkpoint.pt, best.pt, log.jsonl).
- ``distributed.py``: torchrun / DistributedDataParallel, synchronized batch norm.
- ``evaluate.py``: grid prediction (the grid itself: ``shapegen_data/eval/extract.py``),
  marching cubes, scoring, the oracle, per-category means.
- ``cli.py``: what ``shapegen train`` and ``shapegen eval`` call.

Importing this package does not import torch; the modules above do.
"""
