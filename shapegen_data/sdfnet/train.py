"""The training loop for the 2.5D estimator and SDFNet (or OccNet VC with ``rep="occ"``).

A run directory holds ``checkpoint.pt`` and ``log.jsonl``; training into a directory that has
a checkpoint resumes it exactly: the model, the optimizer, the AMP scaler, the step and the
global RNG states come back, and the data of step s is a function of (seed, s) alone
(:class:`~shapegen_data.sdfnet.data.ViewStream`), so the losses after a resume are those of
an uninterrupted run.
"""

from __future__ import annotations

import dataclasses
import logging
import signal
import threading
import time
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import torch
from torch import nn
from torch.utils.data import DataLoader

from ..errors import InputError
from .checkpoint import (append_log, load_checkpoint, read_log, rng_state, save_checkpoint,
                         set_rng_state, truncate_log, checkpoint_path)
from .data import TRAIN_STREAM, VAL_STREAM, ViewDataset, ViewStream, open_reader, select_uids
from .inputs import compose_sketch, input_channels
from .losses import shape_loss, sketch_loss
from .models import SDFNet, SketchEstimator

log = logging.getLogger(__name__)

#: Options that fix what a run computes; a resume must not change them.
FIXED = ("task", "renders", "subset", "batch_size", "seed", "input_kind", "coords", "rep",
         "image_size", "points", "lr")


@dataclass
class TrainConfig:
    """Everything a training run depends on (stored in its checkpoint)."""

    task: str = "sdfnet"            # "sdfnet" or "estimator"
    dataset: str = ""               # the dataset folder OUT
    renders: str = "lrbg"
    subset: str = "train"
    steps: int = 1000
    batch_size: int = 8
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
    log_every: int = 10
    val_every: int = 500
    val_objects: int = 64
    checkpoint_every: int = 500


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


def build_model(cfg: TrainConfig) -> nn.Module:
    if cfg.task == "estimator":
        return SketchEstimator()
    return SDFNet(in_channels=input_channels(cfg.input_kind))


class SketchFromEstimate(nn.Module):
    """The ``est`` input made on the device: a frozen estimator's depth and normals over the
    ground-truth silhouette (background depth as in the ``gt`` input)."""

    def __init__(self, estimator: nn.Module):
        super().__init__()
        self.estimator = estimator.eval().requires_grad_(False)

    def train(self, mode: bool = True):  # the estimator stays in eval mode
        return self

    @torch.no_grad()
    def forward(self, rgb: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        return compose_sketch(self.estimator(rgb).float(), mask)


def load_estimator(run: str | Path) -> tuple[SketchEstimator, dict]:
    """A trained estimator (eval mode, on the CPU) and its checkpoint's config."""
    ckpt = load_checkpoint(run)
    if ckpt["config"].get("task") != "estimator":
        raise InputError(f"{checkpoint_path(run)}: not an estimator run (--estimator needs "
                         f"the run directory of `shapegen train estimator`)")
    model = SketchEstimator()
    model.load_state_dict(ckpt["model"])
    return model.eval(), ckpt["config"]


def dataset_dof(reader) -> int | None:
    """2 or 3: the rotational degrees of freedom of the dataset's views (None if unknown)."""
    cfg = getattr(reader, "config", None)
    if cfg is None:
        cfg = (getattr(reader, "index", None) or {}).get("config", {})
    try:
        return int(cfg["poses"]["dof"])
    except (KeyError, TypeError, ValueError):
        return None


def seed_everything(seed: int) -> None:
    """Seed torch (CPU and CUDA), numpy's and python's global generators."""
    import random

    import numpy as np
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


def _worker_init(_: int) -> None:
    torch.set_num_threads(1)  # workers decode and resize; the main process computes


class Trainer:
    """One training run: ``Trainer(cfg, run_dir).fit()``."""

    def __init__(self, cfg: TrainConfig, run_dir: str | Path, echo: Callable = print,
                 progress: bool | None = None, reader: Any = None):
        self.cfg, self.run, self.echo, self.progress = cfg, Path(run_dir), echo, progress
        # a reader object (e.g. SyntheticDataset) stands in for the dataset folder
        self.source = reader if reader is not None else cfg.dataset
        if cfg.threads > 0:
            torch.set_num_threads(cfg.threads)
        self.device = resolve_device(cfg.device)
        self.cuda = self.device.type == "cuda"
        if cfg.task not in ("sdfnet", "estimator"):
            raise InputError(f"unknown task {cfg.task!r}")
        if cfg.task == "sdfnet" and cfg.input_kind == "est" and not cfg.estimator:
            raise InputError("--input est needs --estimator RUN (a trained estimator run)")
        self.reader = open_reader(self.source)
        self.uids = select_uids(self.reader, cfg.subset, cfg.renders)
        if not self.uids:
            raise InputError(f"{cfg.dataset}: no objects in subset '{cfg.subset}' with render "
                             f"set '{cfg.renders}'")
        dof = dataset_dof(self.reader)
        if cfg.task == "sdfnet" and cfg.coords != "oc" and dof and int(cfg.coords[0]) != dof:
            raise InputError(f"--coords {cfg.coords}: {cfg.dataset or 'the dataset'} has "
                             f"{dof}-DOF views (build it with --dof {cfg.coords[0]}, or use "
                             f"--coords {dof}dof)")
        self.val_uids = select_uids(self.reader, "val", cfg.renders) if cfg.val_every else []
        self.val_uids = self.val_uids[:cfg.val_objects]
        seed_everything(cfg.seed)  # the initial weights; a resume restores the RNG states
        self.model = build_model(cfg).to(self.device)
        self.adapter: nn.Module | None = None
        self.estimator_state = None
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=cfg.lr)
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.cuda)
        self.step = 0

    # ------------------------------------------------------------------ state
    def _dataset(self, uids: list[str], stream: int) -> ViewDataset:
        c = self.cfg
        return ViewDataset(self.source, uids, c.renders, task=c.task, input_kind=c.input_kind,
                           coords=c.coords, n_points=c.points, image_size=c.image_size,
                           seed=c.seed, stream=stream)

    def _restore(self) -> None:
        path = checkpoint_path(self.run)
        if not path.is_file():
            if (self.run / "log.jsonl").exists():
                (self.run / "log.jsonl").unlink()  # a log without a checkpoint: start afresh
            if self.cfg.input_kind == "est" and self.cfg.task == "sdfnet":
                est, est_cfg = load_estimator(self.cfg.estimator)
                if est_cfg.get("image_size") != self.cfg.image_size:
                    log.warning("the estimator in %s was trained on %s px images, this run "
                                "uses %s px", self.cfg.estimator, est_cfg.get("image_size"),
                                self.cfg.image_size)
                self.estimator_state = est.state_dict()
            return
        ckpt = load_checkpoint(path)
        old = ckpt["config"]
        changed = [k for k in FIXED if old.get(k) != getattr(self.cfg, k)]
        if changed:
            raise InputError(f"{path}: this run was trained with "
                             + ", ".join(f"{k}={old.get(k)!r}" for k in changed)
                             + "; resume with the same options or use a new --out")
        self.model.load_state_dict(ckpt["model"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        if ckpt.get("scaler") and self.cuda:
            self.scaler.load_state_dict(ckpt["scaler"])
        self.estimator_state = ckpt.get("estimator")
        self.step = int(ckpt["step"])
        set_rng_state(ckpt["rng"])
        truncate_log(self.run, self.step)

    def save(self) -> Path:
        return save_checkpoint(self.run, {
            "config": dataclasses.asdict(self.cfg), "step": self.step,
            "model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
            "scaler": self.scaler.state_dict() if self.cuda else None,
            "estimator": self.estimator_state, "rng": rng_state()})

    # ------------------------------------------------------------------ steps
    def _to_device(self, batch: dict) -> dict:
        out = {}
        for k, v in batch.items():
            v = v.to(self.device, non_blocking=True)
            if self.cuda and v.dim() == 4:
                v = v.contiguous(memory_format=torch.channels_last)
            out[k] = v
        return out

    def loss(self, batch: dict) -> torch.Tensor:
        """The loss of one batch (already on the device)."""
        amp = torch.autocast("cuda", dtype=torch.float16) if self.cuda else nullcontext()
        with amp:
            if self.cfg.task == "estimator":
                return sketch_loss(self.model(batch["inputs"]), batch["target"], batch["mask"])
            x = batch["inputs"]
            if self.adapter is not None:
                x = self.adapter(x, batch["mask"])
            return shape_loss(self.cfg.rep, self.model(x, batch["points"]), batch["values"])

    def validate(self) -> float | None:
        """Mean loss over the val objects (a fixed view and point set each), eval mode."""
        if not self.val_uids:
            return None
        ds = self._dataset(self.val_uids, VAL_STREAM)
        loader = DataLoader(ds, batch_size=self.cfg.batch_size, num_workers=self.cfg.workers,
                            worker_init_fn=_worker_init, pin_memory=self.cuda)
        self.model.eval()
        total, n = 0.0, 0
        with torch.no_grad():
            for batch in loader:
                batch = self._to_device(batch)
                b = batch["inputs"].shape[0]
                total += float(self.loss(batch)) * b
                n += b
        self.model.train()
        return total / max(n, 1)

    def fit(self) -> dict[str, Any]:
        """Train to ``cfg.steps`` (resuming from the run's checkpoint); returns a summary."""
        cfg = self.cfg
        self.run.mkdir(parents=True, exist_ok=True)
        self._restore()
        if self.estimator_state is not None:
            est = SketchEstimator()
            est.load_state_dict(self.estimator_state)
            self.adapter = SketchFromEstimate(est).to(self.device)
        if self.cuda:
            self.model.to(memory_format=torch.channels_last)
            if self.adapter is not None:
                self.adapter.to(memory_format=torch.channels_last)
            torch.backends.cudnn.benchmark = True
        start = self.step
        if start >= cfg.steps:
            self.echo(f"train: {self.run} is already at step {start} (--steps {cfg.steps})")
            return {"step": start, "losses": [], "resumed_from": start}
        if start:
            self.echo(f"train: resuming {self.run} at step {start}")
        ds = self._dataset(self.uids, TRAIN_STREAM)
        sampler = ViewStream(len(self.uids), cfg.batch_size, cfg.seed, start, cfg.steps)
        loader = DataLoader(ds, batch_sampler=sampler, num_workers=cfg.workers,
                            worker_init_fn=_worker_init, pin_memory=self.cuda)
        self.model.train()
        bar = _progress(total=cfg.steps, initial=start, enabled=self.progress,
                        desc=f"train {cfg.task}")
        losses: list[float] = []
        t_start = time.perf_counter()
        t_ready = time.perf_counter()
        it = iter(loader)
        # Ctrl-C only raises a flag; the loop stops (and saves) between steps, so a checkpoint
        # never holds weights of a step its step counter does not count.
        interrupted: list[int] = []
        previous = None
        if threading.current_thread() is threading.main_thread():
            previous = signal.signal(signal.SIGINT, lambda sig, frame: interrupted.append(sig))
        try:
            while self.step < cfg.steps:
                batch = next(it)
                t_data = time.perf_counter()
                batch = self._to_device(batch)
                self.optimizer.zero_grad(set_to_none=True)
                loss = self.loss(batch)
                self.scaler.scale(loss).backward()
                self.scaler.step(self.optimizer)
                self.scaler.update()
                value = float(loss.detach())  # synchronizes, so the step time below is real
                self.step += 1
                losses.append(value)
                t_done = time.perf_counter()
                last = self.step == cfg.steps
                val = cfg.val_every and (self.step % cfg.val_every == 0 or last)
                if val or last or self.step % max(cfg.log_every, 1) == 0:
                    rec = {"step": self.step, "loss": value,
                           "lr": self.optimizer.param_groups[0]["lr"],
                           "epoch": self.step * cfg.batch_size / len(self.uids),
                           "data_time": t_data - t_ready, "step_time": t_done - t_ready,
                           "time": t_done - t_start}
                    if val:
                        v = self.validate()
                        if v is not None:
                            rec["val_loss"] = v
                    append_log(self.run, rec)
                if self.step % cfg.checkpoint_every == 0 or last:
                    self.save()
                bar.update(1)
                bar.set_postfix(loss=f"{value:.4g}")
                t_ready = time.perf_counter()
                if interrupted:
                    raise KeyboardInterrupt
        except KeyboardInterrupt:
            self.save()
            raise
        finally:
            if previous is not None:
                signal.signal(signal.SIGINT, previous)
            bar.close()
        self.echo(f"train: {self.run} step {self.step}, loss {losses[-1]:.5g}")
        return {"step": self.step, "losses": losses, "resumed_from": start}


def _progress(total: int, initial: int, enabled: bool | None, desc: str):
    from tqdm import tqdm
    # enabled None: a bar only on a terminal
    return tqdm(total=total, initial=initial, desc=desc, disable=None if enabled is None
                else not enabled, dynamic_ncols=True)


def train(cfg: TrainConfig, run_dir: str | Path, echo: Callable = print,
          progress: bool | None = None, reader: Any = None) -> dict[str, Any]:
    """Train (or resume) the run in ``run_dir``; see :class:`TrainConfig`. ``reader``: a
    reader object to use instead of opening ``cfg.dataset``."""
    return Trainer(cfg, run_dir, echo=echo, progress=progress, reader=reader).fit()


def read_losses(run_dir: str | Path) -> dict[int, float]:
    """step -> training loss from RUN/log.jsonl."""
    return {r["step"]: r["loss"] for r in read_log(run_dir) if "loss" in r}


__all__ = ["TrainConfig", "Trainer", "train", "resolve_device", "describe_device",
           "build_model", "load_estimator", "SketchFromEstimate", "read_losses"]
