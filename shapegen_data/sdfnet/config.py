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

from ..config import setting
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

    task: str = setting("sdfnet", choices=("sdfnet", "estimator"), doc="what is trained")
    dataset: str = setting("", doc="the dataset folder OUT")
    renders: str = setting("lrbg", doc="render set to train on (e.g. lrbg)")
    subset: str = setting("train", doc="subset of the dataset's split to train on")
    steps: int | None = setting(None, doc="stop after N steps (default: no limit; Ctrl-C "
                                          "stops and saves)")
    epochs: int | None = setting(None, doc="stop after N epochs")
    batch_size: int = setting(128, doc="global batch, as the original (split over torchrun's "
                                       "processes)")
    seed: int = setting(0, doc="random seed of the run")
    input_kind: str = setting("img", choices=("img", "est", "gt"),
                              doc="the network's input: the image, the estimator's 2.5D sketches "
                                  "of it, or the true depth and normals")
    coords: str = setting("3dof", choices=("oc", "2dof", "3dof"),
                          doc="the network's frame: object-centred, or viewer-centred (2-DOF, "
                              "3-DOF)")
    rep: str = setting("sdf", choices=("sdf", "occ"),
                       doc="signed distances (SDFNet) or occupancy (the OccNet VC baseline)")
    estimator: str | None = setting(None, doc="run directory of a trained estimator (for "
                                              "--input est)")
    image_size: int = setting(224, doc="side the input image is resized to (px)")
    points: int = setting(2048, doc="SDF points per object per step")
    lr: float = setting(1e-4, doc="Adam learning rate")
    workers: int = setting(2, doc="DataLoader worker processes (0: load in the training "
                                  "process)")
    device: str = setting("auto", choices=("auto", "cpu", "cuda"),
                          doc="training device (auto: CUDA where there is one, else the CPU)")
    threads: int = setting(0, doc="threads of torch in the training process (0: torch's "
                                  "default)")
    amp: bool = setting(False, doc="mixed precision (float16 autocast, gradient scaler) on "
                                   "CUDA; the default is float32, as the original trained. No "
                                   "effect on the CPU")
    depth_8bit: bool = setting(True, doc="for --input gt/est: normalized depth through 8 bits "
                                         "before resizing, as the original loader read its "
                                         "depth files; --depth-float keeps floats")
    log_every: int = setting(10, doc="write a log.jsonl line every N steps")
    val_every: int | None = setting(None, doc="validate (loss and IoU; best.pt by IoU) every N "
                                              "steps (default: every epoch; 0: never)")
    val_objects: int | None = setting(None, doc="at most N val objects per validation "
                                                "(default: all)")
    val_points: int = setting(0, doc="SDF samples per val object (0: all stored samples)")
    checkpoint_every: int = setting(500, doc="write checkpoint.pt every N steps (also at each "
                                             "validation and at the end)")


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


def resolve_device(name: str) -> "torch.device":
    """``auto``: CUDA when present, else the CPU; ``cuda`` without a GPU is an InputError."""
    import torch  # here, so the command line reads TrainConfig without loading torch
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise InputError("--device cuda: no CUDA device is available to torch here")
    if name not in ("cpu", "cuda"):
        raise InputError(f"--device must be auto, cpu or cuda, not {name!r}")
    return torch.device(name)


def describe_device(device: "torch.device") -> str:
    """'cpu (N threads)' or the CUDA device's name."""
    import torch
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"cpu ({torch.get_num_threads()} torch threads)"


__all__ = ["FIXED", "LEGACY", "VAL_BATCH", "TrainConfig", "PRESETS", "apply_preset", "config_from_dict",
           "resolve_device", "describe_device"]
