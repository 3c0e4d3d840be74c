"""What ``shapegen train estimator|sdfnet`` and ``shapegen eval`` call (shapegen_data/cli.py
parses; this turns options into library calls and prints)."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Callable

from ..errors import InputError, NotAvailableError


def _torch():
    try:
        import torch  # noqa: F401
    except ImportError as e:
        raise NotAvailableError("the trainer needs torch: pip install 'shapegen[train]'") from e


def _config(out: Path, task: str, opts: dict):
    from .config import TrainConfig, apply_preset
    opts = apply_preset(opts.pop("preset", None), opts)
    fields = TrainConfig.__dataclass_fields__
    unknown = sorted(k for k in opts if k not in fields)
    if unknown:
        raise InputError(f"unknown trainer option(s): {', '.join(unknown)}")
    from ..shards.reader import require_dataset
    require_dataset(out)
    cfg = TrainConfig(task=task, dataset=str(out), **opts)
    for name in ("steps", "epochs", "batch_size", "image_size", "points"):
        value = getattr(cfg, name)
        if value is not None and value < 1:
            raise InputError(f"--{name.replace('_', '-')} must be at least 1")
    if cfg.val_every is not None and cfg.val_every < 0:
        raise InputError("--val-every must be 0 (never), N steps, or left out (every epoch)")
    if cfg.image_size < 32:
        raise InputError("--image-size must be at least 32 (ResNet-18 downsamples 32x)")
    return cfg


def _train(out, task: str, run_dir, echo: Callable, opts: dict) -> int:
    _torch()
    from .train import train
    cfg = _config(out, task, opts)
    result = train(cfg, run_dir, echo=echo)
    if int(os.environ.get("RANK", "0")) == 0:  # under torchrun, rank 0 speaks
        best = result.get("best")
        echo(f"train: {run_dir}: checkpoint.pt and log.jsonl at step {result['step']}"
             + (f"; best.pt from step {best['step']}" if best else ""))
    return 0


def train_estimator_command(out, *, run_dir, echo: Callable = print, **opts) -> int:
    """``shapegen train estimator OUT --renders NAME --out RUN ...``."""
    return _train(out, "estimator", run_dir, echo, opts)


def train_sdfnet_command(out, *, run_dir, echo: Callable = print, **opts) -> int:
    """``shapegen train sdfnet OUT --renders NAME --out RUN [--input] [--coords] [--rep] ...``."""
    if opts.get("estimator") is not None:
        opts["estimator"] = str(opts["estimator"])
    if opts.get("input_kind") == "est" and not opts.get("estimator"):
        raise InputError("--input est needs --estimator RUN (a trained estimator run)")
    return _train(out, "sdfnet", run_dir, echo, opts)


def eval_command(out, *, checkpoint=None, oracle: bool = False, as_json: bool = False,
                 echo: Callable = print, report=None, **opts) -> int:
    """``shapegen eval OUT (--checkpoint RUN [--last] | --oracle) ...``: prints a table, or
    with --json the object ``{"mean": {...}, "objects": {uid: {...}}, "averages": {...},
    "groups": {...}}`` ("mean" the per-object means; "averages" per-object and
    class-balanced means for all, seen and unseen objects); --report also writes the whole
    result to a JSON file."""
    _torch()
    from .evaluate import evaluate, format_table
    from ..shards.reader import require_dataset
    require_dataset(out)
    if (checkpoint is None) == (not oracle):
        raise InputError("eval needs exactly one of --checkpoint RUN and --oracle")
    if oracle and opts.get("last"):
        raise InputError("--last picks a run's checkpoint; --oracle has no run")
    if (opts.get("resolution") or 64) < 8:
        raise InputError("--resolution must be at least 8")
    opts = {k: v for k, v in opts.items() if v is not None}
    result = evaluate(checkpoint, Path(out), oracle=oracle,
                      progress=False if as_json else None, **opts)
    if report is not None:
        Path(report).parent.mkdir(parents=True, exist_ok=True)
        Path(report).write_text(json.dumps(result, sort_keys=True, indent=1, default=float)
                                + "\n")
    if as_json:
        echo(json.dumps({"mean": result["mean"], "objects": result["objects"],
                         "averages": result["averages"], "groups": result["groups"]},
                        sort_keys=True, default=float))
    else:
        echo(format_table(result))
    return 0
