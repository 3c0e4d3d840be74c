"""Run directories: ``checkpoint.pt`` (the last state, resumable: model, optimizer, step, RNG
states, config), ``best.pt`` (the same payload at the best validation so far) and
``log.jsonl`` (one JSON line per logged step)."""

from __future__ import annotations

import json
import os
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..errors import InputError

CHECKPOINT = "checkpoint.pt"
BEST = "best.pt"
LOG = "log.jsonl"
FORMAT = "shapegen-sdfnet/1"


def checkpoint_path(run: str | Path) -> Path:
    """RUN/checkpoint.pt for a run directory; a path to a .pt file is returned as is."""
    run = Path(run)
    return run if run.suffix == ".pt" or run.is_file() else run / CHECKPOINT


def best_path(run: str | Path) -> Path:
    """RUN/best.pt of a run directory."""
    return Path(run) / BEST


def eval_checkpoint(run: str | Path, last: bool = False) -> Path:
    """The checkpoint ``eval`` reads from RUN: best.pt (the best validation IoU), or with
    ``last`` (or when the run has no best.pt) checkpoint.pt; a .pt path is taken as is."""
    run = Path(run)
    if run.suffix == ".pt" or run.is_file():
        return run
    if not last and best_path(run).is_file():
        return best_path(run)
    return run / CHECKPOINT


def rng_state() -> dict[str, Any]:
    """The global RNG states (torch, CUDA, numpy, python) as tensors and plain values."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    state = {"torch": torch.get_rng_state(),
             "numpy": {"keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                       "has_gauss": int(has_gauss), "cached": float(cached)},
             "python": _to_lists(random.getstate())}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _to_lists(x):
    return [_to_lists(v) for v in x] if isinstance(x, (tuple, list)) else x


def _to_tuples(x):
    return tuple(_to_tuples(v) for v in x) if isinstance(x, list) else x


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"],
                         n["has_gauss"], n["cached"]))
    random.setstate(_to_tuples(state["python"]))
    if "cuda" in state and torch.cuda.is_available():
        if len(state["cuda"]) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(run: str | Path, payload: dict[str, Any]) -> Path:
    """Write RUN/checkpoint.pt (or the .pt path given) atomically (temporary file, then
    rename)."""
    path = checkpoint_path(run)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"format": FORMAT, **payload}, tmp)
    os.replace(tmp, path)
    return path


def load_checkpoint(run: str | Path, map_location="cpu") -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint`; InputError names the file."""
    path = checkpoint_path(run)
    if not path.is_file():
        raise InputError(f"{path}: no checkpoint (train a model into this run directory first)")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unreadable file is the same error to a user
        raise InputError(f"{path}: unreadable checkpoint ({type(e).__name__}: {e})") from e
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise InputError(f"{path}: not a shapegen trainer checkpoint")
    return ckpt


def read_log(run: str | Path) -> list[dict]:
    """The lines of RUN/log.jsonl as dicts (empty when there is none)."""
    path = Path(run) / LOG
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def truncate_log(run: str | Path, step: int) -> None:
    """Drop log lines after ``step`` (logged after the checkpoint a resumed run restarts at)."""
    path = Path(run) / LOG
    if not path.is_file():
        return
    keep = [json.dumps(r, sort_keys=True) for r in read_log(run) if r.get("step", 0) <= step]
    path.write_text("".join(line + "\n" for line in keep))


def append_log(run: str | Path, record: dict) -> None:
    with open(Path(run) / LOG, "a") as f:
        f.write(json.dumps(record, sort_keys=True) + "\n")


__all__ = ["CHECKPOINT", "BEST", "LOG", "checkpoint_path", "best_path", "eval_checkpoint", "rng_state", "set_rng_state",
           "save_checkpoint", "load_checkpoint", "read_log", "truncate_log", "append_log"]
