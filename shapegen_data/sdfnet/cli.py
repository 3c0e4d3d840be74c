"""What ``shapegen train estimator|sdfnet`` and ``shapegen eval`` call (shapegen_data/cli.py
parses; this turns options into library calls and prints)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

from ..errors import InputError, NotAvailableError


def _torch():
    try:
        import torch  # noqa: F401
    except ImportError as e:
        raise NotAvailableError("the trainer needs torch: pip install 'shapegen[train]'") from e


def _config(out: Path, task: str, opts: dict):
    from .train import TrainConfig
    fields = TrainConfig.__dataclass_fields__
    unknown = sorted(k for k in opts if k not in fields)
    if unknown:
        raise InputError(f"unknown trainer option(s): {', '.join(unknown)}")
    if not (Path(out) / "index.json").is_file():
        raise InputError(f"{out}: not a shapegen dataset (no index.json)")
    cfg = TrainConfig(task=task, dataset=str(out), **opts)
    for name in ("steps", "batch_size", "image_size", "points"):
        if getattr(cfg, name) < 1:
            raise InputError(f"--{name.replace('_', '-')} must be at least 1")
    if cfg.image_size < 32:
        raise InputError("--image-size must be at least 32 (ResNet-18 downsamples 32x)")
    return cfg


def _train(out, task: str, run_dir, echo: Callable, opts: dict) -> int:
    _torch()
    from .train import train
    cfg = _config(out, task, opts)
    result = train(cfg, run_dir, echo=echo)
    echo(f"train: {run_dir}: checkpoint.pt and log.jsonl at step {result['step']}")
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


def eval_command(out, *, checkpoint, as_json: bool = False, echo: Callable = print,
                 report=None, **opts) -> int:
    """``shapegen eval OUT --checkpoint RUN ...``: prints a table, or with --json the object
    ``{"mean": {...}, "objects": {uid: {...}}}``; --report also writes the means per
    category and seen/unseen class to a JSON file."""
    _torch()
    from .evaluate import evaluate, format_table
    if not (Path(out) / "index.json").is_file():
        raise InputError(f"{out}: not a shapegen dataset (no index.json)")
    if opts.get("resolution", 128) < 8:
        raise InputError("--resolution must be at least 8")
    result = evaluate(checkpoint, Path(out), progress=False if as_json else None, **opts)
    if report is not None:
        Path(report).parent.mkdir(parents=True, exist_ok=True)
        Path(report).write_text(json.dumps(result, sort_keys=True, indent=1, default=float)
                                + "\n")
    if as_json:
        echo(json.dumps({"mean": result["mean"], "objects": result["objects"]},
                        sort_keys=True, default=float))
    else:
        echo(format_table(result))
    return 0
