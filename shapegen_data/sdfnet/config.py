"""What a training run depends on (:class:`TrainConfig`), its presets, and the device.

Kept apart from the training loop so evaluation and the command line read a run's
configuration without importing the trainer.

The defaults are the original's regime (SDFNet ``config.py``, ``train.py``): batch 128,
2,048 SDF points per object, Adam at 1e-4, no step limit (stop by ``--steps``/``--epochs``
or Ctrl-C), validation (loss and IoU) after every epoch, ``best.pt`` kept by validation IoU
beside the last ``checkpoint.pt``. ``PRESETS["small"]`` fits a laptop CPU.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..errors import InputError

#: Options that fix what a run computes; a resume must not change them.
FIXED = ("task", "renders", "subset", "batch_size", "seed", "input_kind", "coords", "rep",
         "image_size", "points", "lr", "depth_8bit")

#: What a checkpoint written before an option existed was trained with (its config lacks
#: the key): float depth, as the trainer then did.
LEGACY = {"depth_8bit": False}

#: Validation batch size (the original's ``batch_size_eval``).
VAL_BATCH = 16


@dataclass
class TrainConfig:
    """Everything a training run depends on (stored in its checkpoint).

    ``steps``/``epochs`` None: no limit. ``val_every`` None: validate after every epoch, 0:
    never, N: every N steps. ``val_objects`` None: every val object; ``val_points`` 0: all
    of each val object's stored SDF samples (the original's ``num_points=-1``).
    """

    task: str = "sdfnet"            # "sdfnet" or "estimator"
    dataset: str = ""               # the dataset folder OUT
    renders: str = "lrbg"
    subset: str = "train"
    steps: int | None = None
    epochs: int | None = None
    batch_size: int = 128
    seed: int = 0
    input_kind: str = "img"         # img | gt | est (sdfnet only)
    coords: str = "3dof"            # oc | 2dof | 3dof (sdfnet only)
    rep: str = "sdf"                # sdf | occ (sdfnet only)
    estimator: str | None = None    # estimator run directory, for input est
    image_size: int = 224
    points: int = 2048
    lr: float = 1e-4
    workers: int = 0
    device: str = "auto"
    threads: int = 0                # torch threads of the training process (0: torch's default)
    amp: bool = False               # float16 autocast on CUDA (original: float32); none on CPU
    depth_8bit: bool = True         # gt/est depth through 8 bits before resizing, as the original
    log_every: int = 10
    val_every: int | None = None
    val_objects: int | None = None
    val_points: int = 0
    checkpoint_every: int = 500


#: Named option sets (``--preset``); options given explicitly win over the preset's.
PRESETS: dict[str, dict] = {
    "paper": {},
    # a CPU or a small GPU: small batches, a finite run, cheap validation
    "small": {"batch_size": 8, "steps": 1000, "val_every": 500, "val_objects": 64,
              "val_points": 2048, "checkpoint_every": 500},
}


def apply_preset(name: str | None, opts: dict) -> dict:
    """``opts`` (options given explicitly, None for the rest) over the preset's values."""
    if name is not None and name not in PRESETS:
        raise InputError(f"--preset must be one of {', '.join(PRESETS)}, not {name!r}")
    out = dict(PRESETS.get(name or "paper", {}))
    out.update({k: v for k, v in opts.items() if v is not None})
    return out


def config_from_dict(d: dict) -> TrainConfig:
    """A TrainConfig from a checkpoint's stored dict (unknown keys of other versions dropped)."""
    fields = TrainConfig.__dataclass_fields__
    d = {**LEGACY, **d}
    return TrainConfig(**{k: v for k, v in d.items() if k in fields})


def resolve_device(name: str) -> torch.device:
    """``auto``: CUDA when present, else the CPU; ``cuda`` without a GPU is an InputError."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise InputError("--device cuda: no CUDA device is available to torch here")
    if name not in ("cpu", "cuda"):
        raise InputError(f"--device must be auto, cpu or cuda, not {name!r}")
    return torch.device(name)


def describe_device(device: torch.device) -> str:
    """'cpu (N threads)' or the CUDA device's name."""
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"cpu ({torch.get_num_threads()} torch threads)"


__all__ = ["FIXED", "LEGACY", "VAL_BATCH", "TrainConfig", "PRESETS", "apply_preset", "config_from_dict",
           "resolve_device", "describe_device"]
