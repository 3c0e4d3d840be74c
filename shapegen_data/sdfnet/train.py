"""The training loop for the 2.5D estimator and SDFNet (or OccNet VC with ``rep="occ"``).

A run directory holds ``checkpoint.pt`` (the last state), ``best.pt`` (the state with the best
validation IoU so far; lowest validation loss for the estimator) and ``log.jsonl``; training
into a directory that has a checkpoint resumes it exactly: the model, the optimizer, the AMP
scaler, the step, the best validation score and the global RNG states come back, and the data
of step s is a function of (seed, s) alone (:class:`~shapegen_data.sdfnet.data.ViewStream`),
so the losses after a resume are those of an uninterrupted run. Under torchrun the run is
spread over the processes (:mod:`~shapegen_data.sdfnet.distributed`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import random
import signal
import threading
import time
from contextlib import nullcontext
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader
from tqdm import tqdm

from ..errors import InputError
from .checkpoint import (append_log, best_path, checkpoint_path, load_checkpoint, read_log,
                         rng_state, save_checkpoint, set_rng_state, truncate_log)
from .config import FIXED, LEGACY, VAL_BATCH, TrainConfig, describe_device, resolve_device
from .data import TRAIN_STREAM, VAL_STREAM, ViewDataset, ViewStream, open_reader, select_uids
from .distributed import barrier, context, mean_over_ranks, sync_batch_norm
from .losses import inside, shape_loss, sketch_loss
from .models import SketchEstimator, SketchFromEstimate, build_model

log = logging.getLogger(__name__)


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

    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


def _worker_init(_: int) -> None:
    torch.set_num_threads(1)  # workers decode and resize; the main process computes


class Trainer:
    """One training run: ``Trainer(cfg, run_dir).fit()``."""

    def __init__(self, cfg: TrainConfig, run_dir: str | Path, echo: Callable = print,
                 progress: bool | None = None, reader: Any = None):
        self.cfg, self.run, self.progress = cfg, Path(run_dir), progress
        # a reader object (e.g. SyntheticDataset) stands in for the dataset folder
        self.source = reader if reader is not None else cfg.dataset
        if cfg.threads > 0:
            torch.set_num_threads(cfg.threads)
        self.device = resolve_device(cfg.device)
        self.dist = context(self.device.type)
        if self.dist.active and self.device.type == "cuda":
            self.device = torch.device("cuda", self.dist.local_rank)
            torch.cuda.set_device(self.device)
        self.echo = echo if self.dist.main else (lambda *_a, **_k: None)
        self.cuda = self.device.type == "cuda"
        if cfg.task not in ("sdfnet", "estimator"):
            raise InputError(f"unknown task {cfg.task!r}")
        if cfg.task == "sdfnet" and cfg.input_kind == "est" and not cfg.estimator:
            raise InputError("--input est needs --estimator RUN (a trained estimator run)")
        if cfg.batch_size % self.dist.world:
            raise InputError(f"--batch-size {cfg.batch_size} does not split over "
                             f"{self.dist.world} processes")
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
        self.val_uids = select_uids(self.reader, "val", cfg.renders) if cfg.val_every != 0 else []
        if cfg.val_objects is not None:
            self.val_uids = self.val_uids[:cfg.val_objects]
        seed_everything(cfg.seed)  # the initial weights; a resume restores the RNG states
        self.net = build_model(cfg).to(self.device)  # the network itself (no DDP wrapper)
        if self.dist.active:
            self.net = sync_batch_norm(self.net, self.device.type).to(self.device)
        self.model: nn.Module = self.net
        self.adapter: nn.Module | None = None
        self.estimator_state = None
        # CPU: the fused update (one kernel over each parameter instead of a dozen passes;
        # the per-parameter loop took about 15 % of a batch-8 step on 2 cores)
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=cfg.lr,
                                          fused=self.device.type == "cpu" or None)
        self.amp = self.cuda and cfg.amp
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.amp)
        self.step = 0
        self.best: dict | None = None  # {"step", "val_iou" or "val_loss"} of best.pt

    # ------------------------------------------------------------------ state
    def _dataset(self, uids: list[str], stream: int, n_points: int | None = None
                 ) -> ViewDataset:
        c = self.cfg
        return ViewDataset(self.source, uids, c.renders, task=c.task, input_kind=c.input_kind,
                           coords=c.coords, n_points=c.points if n_points is None else n_points,
                           image_size=c.image_size, seed=c.seed, stream=stream,
                           depth_8bit=c.depth_8bit)

    @property
    def epoch_steps(self) -> float:
        """Steps per epoch (one view of every training object)."""
        return len(self.uids) / self.cfg.batch_size

    def end_step(self) -> int | None:
        """The last step of the run: ``steps``, the end of epoch ``epochs``, or None."""
        ends = []
        if self.cfg.steps is not None:
            ends.append(int(self.cfg.steps))
        if self.cfg.epochs is not None:
            ends.append(math.ceil(self.cfg.epochs * len(self.uids) / self.cfg.batch_size))
        return min(ends) if ends else None

    def ends_epoch(self, step: int) -> bool:
        """Whether training step ``step`` (1-based) completes an epoch."""
        n, b = len(self.uids), self.cfg.batch_size
        return (step * b) // n > ((step - 1) * b) // n

    def _restore(self) -> None:
        path = checkpoint_path(self.run)
        if not path.is_file():
            if self.dist.main and (self.run / "log.jsonl").exists():
                (self.run / "log.jsonl").unlink()  # a log without a checkpoint: start afresh
            if self.dist.main and best_path(self.run).exists():
                best_path(self.run).unlink()
            if self.cfg.input_kind == "est" and self.cfg.task == "sdfnet":
                est, est_cfg = load_estimator(self.cfg.estimator)
                if est_cfg.get("image_size") != self.cfg.image_size:
                    log.warning("the estimator in %s was trained on %s px images, this run "
                                "uses %s px", self.cfg.estimator, est_cfg.get("image_size"),
                                self.cfg.image_size)
                self.estimator_state = est.state_dict()
            return
        ckpt = load_checkpoint(path)
        old = {**LEGACY, **ckpt["config"]}
        changed = [k for k in FIXED if old.get(k) != getattr(self.cfg, k)]
        if changed:
            raise InputError(f"{path}: this run was trained with "
                             + ", ".join(f"{k}={old.get(k)!r}" for k in changed)
                             + "; resume with the same options or use a new --out")
        self.net.load_state_dict(ckpt["model"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        if ckpt.get("scaler") and self.amp:
            self.scaler.load_state_dict(ckpt["scaler"])
        self.estimator_state = ckpt.get("estimator")
        self.step = int(ckpt["step"])
        self.best = ckpt.get("best")
        set_rng_state(ckpt["rng"])
        if self.dist.main:
            truncate_log(self.run, self.step)

    def _payload(self) -> dict:
        return {"config": dataclasses.asdict(self.cfg), "step": self.step,
                "model": self.net.state_dict(), "optimizer": self.optimizer.state_dict(),
                "scaler": self.scaler.state_dict() if self.amp else None,
                "estimator": self.estimator_state, "rng": rng_state(), "best": self.best}

    def save(self) -> Path:
        """Write checkpoint.pt (rank 0 only)."""
        path = checkpoint_path(self.run)
        if self.dist.main:
            save_checkpoint(self.run, self._payload())
        return path

    # ------------------------------------------------------------------ steps
    def _to_device(self, batch: dict) -> dict:
        out = {}
        for k, v in batch.items():
            v = v.to(self.device, non_blocking=True)
            if self.cuda and v.dim() == 4:
                v = v.contiguous(memory_format=torch.channels_last)
            out[k] = v
        return out

    def _forward(self, model: nn.Module, batch: dict) -> torch.Tensor:
        x = batch["inputs"]
        if self.adapter is not None:
            x = self.adapter(x, batch["mask"], batch["depth_range"])
        return model(x) if self.cfg.task == "estimator" else model(x, batch["points"])

    def loss(self, batch: dict, model: nn.Module | None = None) -> torch.Tensor:
        """The loss of one batch (already on the device)."""
        amp = torch.autocast("cuda", dtype=torch.float16) if self.amp else nullcontext()
        with amp:
            out = self._forward(model if model is not None else self.model, batch)
            if self.cfg.task == "estimator":
                return sketch_loss(out, batch["target"], batch["mask"])
            return shape_loss(self.cfg.rep, out, batch["values"])

    def val_keys(self, step: int | None = None) -> list[tuple[int, int]]:
        """The validation items of training step ``step`` (default: the current one):
        ``(object index, draw)`` per val object, the draw ``epoch * n_val + j`` for val
        object j in the epoch the step lies in, so each validation draws one random view
        per object per epoch (the original's ``random_view``), seeded by (seed, epoch, j):
        the same after a resume, new in the next epoch."""
        step = self.step if step is None else step
        epoch = max(step * self.cfg.batch_size - 1, 0) // len(self.uids)
        n = len(self.val_uids)
        return [(j, epoch * n + j) for j in range(n)]

    def validate(self) -> dict[str, float] | None:
        """Validation over the val objects (a seeded random view of each per epoch,
        :meth:`val_keys`, and ``val_points`` stored samples each; 0: all of them), eval
        mode: ``val_loss`` (the training loss, per object) and for
        SDFNet ``val_iou``, the mean over objects of the IoU of the network's inside
        (SDF <= 0, or probability >= 0.2) against the samples' (SDF <= 0), as the original."""
        if not self.val_uids:
            return None
        ds = self._dataset(self.val_uids, VAL_STREAM, n_points=self.cfg.val_points)
        keys = self.val_keys()
        self.net.eval()
        losses, ious = [], []
        with torch.no_grad():
            for i in range(0, len(ds), VAL_BATCH):
                items = [ds[k] for k in keys[i:i + VAL_BATCH]]
                try:
                    groups = [torch.utils.data.default_collate(items)]
                except RuntimeError:  # objects with different sample counts: one at a time
                    groups = [torch.utils.data.default_collate([it]) for it in items]
                for batch in groups:
                    batch = self._to_device(batch)
                    out = self._forward(self.net, batch).float()
                    for k in range(out.shape[0]):  # the loss per object, as in training
                        if self.cfg.task == "estimator":
                            one = sketch_loss(out[k:k + 1], batch["target"][k:k + 1],
                                              batch["mask"][k:k + 1])
                        else:
                            one = shape_loss(self.cfg.rep, out[k:k + 1],
                                             batch["values"][k:k + 1])
                        losses.append(float(one))
                    if self.cfg.task == "sdfnet":
                        if self.cfg.rep == "occ":
                            out = torch.sigmoid(out)
                        pred = inside(out, self.cfg.rep)
                        gt = batch["values"] <= 0
                        union = (pred | gt).sum(1).float()
                        inter = (pred & gt).sum(1).float()
                        ious += torch.where(union > 0, inter / union.clamp_min(1),
                                            torch.zeros_like(union)).tolist()
        self.net.train()
        out = {"val_loss": float(np.mean(losses))}
        if ious:
            out["val_iou"] = float(np.mean(ious))
        return out

    def _keep_best(self, val: dict[str, float]) -> bool:
        """Write best.pt when this validation beats the best so far (IoU up, or for the
        estimator loss down)."""
        key = "val_iou" if "val_iou" in val else "val_loss"
        better = self.best is None or (val[key] > self.best[key] if key == "val_iou"
                                       else val[key] < self.best[key])
        if better:
            self.best = {"step": self.step, key: val[key]}
            if self.dist.main:
                save_checkpoint(best_path(self.run), self._payload())
        return better

    def _wants_val(self, last: bool) -> bool:
        every = self.cfg.val_every
        if every == 0 or not self.val_uids:
            return False
        if every is None:
            return self.ends_epoch(self.step) or last
        return self.step % every == 0 or last

    # ------------------------------------------------------------------ fit
    def fit(self) -> dict[str, Any]:
        """Train to the run's end (resuming from its checkpoint); returns a summary:
        ``{"step", "losses" (this call's, one a step), "resumed_from", "best"}``."""
        self._prepare()
        start, end = self.step, self.end_step()
        if end is not None and start >= end:
            self.echo(f"train: {self.run} is already at step {start} (the run ends at {end})")
            return {"step": start, "losses": [], "resumed_from": start}
        self._announce(start)
        losses = self._train_steps(self._loader(start, end), start, end)
        self.echo(f"train: {self.run} step {self.step}, loss {losses[-1]:.5g}")
        return {"step": self.step, "losses": losses, "resumed_from": start, "best": self.best}

    def _prepare(self) -> None:
        """The run directory, the resumed (or fresh) state, the ``est`` adapter, the device's
        memory format and, under torchrun, the DDP wrapper."""
        if self.dist.main:
            self.run.mkdir(parents=True, exist_ok=True)
        barrier(self.dist)
        self._restore()
        if self.estimator_state is not None:
            est = SketchEstimator()
            est.load_state_dict(self.estimator_state)
            self.adapter = SketchFromEstimate(est, self.cfg.depth_8bit).to(self.device)
        if self.cuda:
            self.net.to(memory_format=torch.channels_last)
            if self.adapter is not None:
                self.adapter.to(memory_format=torch.channels_last)
            torch.backends.cudnn.benchmark = True
        if self.dist.active:
            from torch.nn.parallel import DistributedDataParallel
            self.model = DistributedDataParallel(
                self.net, device_ids=[self.device.index] if self.cuda else None,
                broadcast_buffers=False)

    def _announce(self, start: int) -> None:
        if start:
            self.echo(f"train: resuming {self.run} at step {start}")
        if self.dist.active:
            self.echo(f"train: {self.dist.world} processes, "
                      f"{self.cfg.batch_size // self.dist.world} items each per step, "
                      f"{describe_device(self.device)}")

    def _loader(self, start: int, end: int | None) -> DataLoader:
        """The batches of steps start+1 .. end (this rank's share of each)."""
        cfg = self.cfg
        ds = self._dataset(self.uids, TRAIN_STREAM)
        sampler = ViewStream(len(self.uids), cfg.batch_size, cfg.seed, start, end,
                             rank=self.dist.rank, world=self.dist.world)
        return DataLoader(ds, batch_sampler=sampler, num_workers=cfg.workers,
                          worker_init_fn=_worker_init, pin_memory=self.cuda)

    def _train_steps(self, loader: DataLoader, start: int, end: int | None) -> list[float]:
        """Step through the loader to the run's end, each step followed by its log record,
        validation and checkpoint (:meth:`_after_step`); returns the steps' losses. Ctrl-C
        only raises a flag: the loop stops (and saves) between steps, so a checkpoint never
        holds weights of a step its step counter does not count."""
        self.model.train()
        bar = _progress(total=end, initial=start,
                        enabled=self.progress if self.dist.main else False,
                        desc=f"train {self.cfg.task}")
        losses: list[float] = []
        t_start = time.perf_counter()
        t_ready = time.perf_counter()
        it = iter(loader)
        interrupted: list[int] = []
        previous = None
        if threading.current_thread() is threading.main_thread():
            previous = signal.signal(signal.SIGINT, lambda sig, frame: interrupted.append(sig))
        try:
            while end is None or self.step < end:
                batch = next(it)
                t_data = time.perf_counter()
                value = self._train_step(batch)
                losses.append(value)
                t_done = time.perf_counter()
                self._after_step(value, end is not None and self.step == end,
                                 {"data_time": t_data - t_ready, "step_time": t_done - t_ready,
                                  "time": t_done - t_start})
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
            barrier(self.dist)
        return losses

    def _train_step(self, batch: dict) -> float:
        """One optimizer step on a loader batch; returns the global batch's loss (which
        synchronizes, so the step's time is real) and counts the step."""
        batch = self._to_device(batch)
        self.optimizer.zero_grad(set_to_none=True)
        loss = self.loss(batch)
        self.scaler.scale(loss).backward()
        self.scaler.step(self.optimizer)
        self.scaler.update()
        value = float(mean_over_ranks(loss.detach(), self.dist))
        self.step += 1
        return value

    def _after_step(self, value: float, last: bool, times: dict[str, float]) -> None:
        """The step's log record (every ``log_every`` steps, at a validation and at the
        end), its validation (and best.pt) when due, and checkpoint.pt when due."""
        val = self._wants_val(last)
        if val or last or self.step % max(self.cfg.log_every, 1) == 0:
            rec = {"step": self.step, "loss": value,
                   "lr": self.optimizer.param_groups[0]["lr"],
                   "epoch": self.step / self.epoch_steps, **times}
            if val:
                v = self.validate() if self.dist.main else None
                barrier(self.dist)
                if v is not None:
                    rec.update(v)
                    rec["best"] = self._keep_best(v)
            if self.dist.main:
                append_log(self.run, rec)
        if val or self.step % self.cfg.checkpoint_every == 0 or last:
            self.save()


def _progress(total: int, initial: int, enabled: bool | None, desc: str):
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
# TrainConfig, resolve_device, describe_device (config.py), build_model and
# SketchFromEstimate (models/) are re-exported for older callers.
