"""Executors: who runs the units. Every executor has one protocol (`Executor`):
``run(units, on_result, on_object=None)``, where each unit carries its stage and its config;
each writes its units with `write_unit` and hands every result to the driver's merge, so
outputs are identical whichever runs them.

- local (default, here): geometry on a pool of spawned processes (all cores); rendering on
  persistent Blender workers (one per GPU, or one CPU worker using every core).
- ray, slurm: `ray_executor.py` and `slurm_executor.py`.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
from collections import deque
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Iterator, Protocol

from ..config import BuildConfig, replace
from ..errors import InputError
from .merge import Committer
from .ray_executor import RayExecutor
from .slurm_executor import SlurmExecutor
from .units import (ObjectOutcome, OnObject, OnResult, UnitSpec,
                    compute_object_geometry, make_render_workers, render_unit,
                    same_settings_runs, write_unit)

log = logging.getLogger(__name__)


class Executor(Protocol):
    """What the driver asks of an executor (a context manager: leaving it closes it)."""

    def run(self, units: list[UnitSpec], on_result: OnResult,
            on_object: OnObject | None = None) -> None:
        """Run ``units`` (stage and settings read from each) and hand each finished unit's
        result to ``on_result(unit, result)``, one unit at a time, in an order the executor
        chooses; ``on_object(uid, done)`` once per object, for progress."""

    def close(self) -> None:
        """Give back what the executor holds (processes, a cluster it started)."""

    def __enter__(self) -> "Executor": ...

    def __exit__(self, *exc: Any) -> None: ...


def cpu_count() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


class LocalExecutor:
    """Process pool for geometry, persistent Blender workers for rendering, on this machine.
    ``workers``: geometry processes (0: one per core)."""

    def __init__(self, workers: int = 0):
        self.workers = workers or cpu_count()
        self._pool: ProcessPoolExecutor | None = None

    def _geometry_pool(self) -> ProcessPoolExecutor:
        if self._pool is None:
            self._pool = ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn"))
        return self._pool

    def _geometry_config(self, cfg: BuildConfig) -> BuildConfig:
        """The unit's config with its geometry thread count settled: the config's, else
        each process's share of the cores, not all of them (the outputs are the same for any
        count)."""
        threads = cfg.geometry_threads or max(1, cpu_count() // self.workers)
        return cfg if threads == cfg.geometry_threads else replace(cfg, geometry_threads=threads)

    def _reset_pool(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
        self._pool = None

    def _isolated(self, spec: UnitSpec) -> Iterator[ObjectOutcome]:
        """After a worker crash: each object alone, so a crash costs that object only."""
        for o in spec.objects:
            try:
                yield self._geometry_pool().submit(compute_object_geometry, o,
                                                   self._geometry_config(spec.config)).result()
            except BrokenProcessPool:
                self._reset_pool()
                yield ObjectOutcome.failure(
                    o.uid, f"{o.path}: the geometry worker process crashed", transient=True)

    def _submit(self, spec: UnitSpec) -> list[Future]:
        pool, cfg = self._geometry_pool(), self._geometry_config(spec.config)
        return [pool.submit(compute_object_geometry, o, cfg) for o in spec.objects]

    def run(self, units: list[UnitSpec], on_result: OnResult,
            on_object: OnObject | None = None) -> None:
        on_object = on_object or (lambda uid, ok: None)
        # The driver's commits run on a thread of their own, in order, so the next unit's
        # shard is written (and, for geometry, its objects computed) while the last commits.
        with Committer(on_result) as commit:
            for run in same_settings_runs(units):
                if run[0].stage.kind == "geometry":
                    self._run_geometry(run, on_object, commit)
                else:
                    self._run_render(run, on_object, commit)

    def _run_render(self, units: list[UnitSpec], on_object: OnObject,
                    commit: OnResult) -> None:
        """Units of one stage and config, on one set of persistent render workers."""
        first = units[0]
        workers = make_render_workers(first.stage, first.config, first.out, first.stage.name)
        try:
            for spec in units:
                commit(spec, write_unit(spec, render_unit(spec, workers), on_object))
        finally:
            for w in workers:
                w.close()

    def _run_geometry(self, units: list[UnitSpec], on_object: OnObject,
                      commit: OnResult) -> None:
        """The units' objects go to the pool ahead of the unit being written (at least two
        objects per worker queued), so the pool never drains while a shard is written or
        committed; shards are still written, and committed, in the units' order."""
        ahead = max(2 * self.workers, 1)
        inflight: deque[tuple[UnitSpec, list[Future]]] = deque()
        todo = deque(units)
        queued = 0
        while todo or inflight:
            while todo and (not inflight or queued < ahead):
                spec = todo.popleft()
                inflight.append((spec, self._submit(spec)))
                queued += len(spec.objects)
            spec, futures = inflight.popleft()
            queued -= len(spec.objects)
            seen: set[str] = set()

            def report_once(uid: str, ok: bool) -> None:  # a retried unit reports each once
                if uid not in seen:
                    seen.add(uid)
                    on_object(uid, ok)

            try:
                res = write_unit(spec, (f.result() for f in futures), report_once)
            except BrokenProcessPool:
                log.warning("a geometry worker crashed in %s; retrying its objects one "
                            "by one", spec.shard_path)
                self._reset_pool()
                res = write_unit(spec, self._isolated(spec), report_once)
                # the units queued behind it died with the pool: queue them again
                inflight = deque((s, self._submit(s)) for s, _ in inflight)
            commit(spec, res)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def __enter__(self) -> "LocalExecutor":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def make_executor(name: str, cfg: BuildConfig, ray_address: str | None = None,
                  **options: Any) -> Executor:
    """The executor called ``name`` ('local', 'ray' or 'slurm'); ``options`` are its own
    keyword arguments (an unknown one is an error, not ignored). Of ``cfg`` only the local
    executor's process count is read here: every other setting travels in the units."""
    if name == "local":
        return LocalExecutor(cfg.workers, **options)
    if name == "ray":
        return RayExecutor(ray_address=ray_address, **options)
    if name == "slurm":
        return SlurmExecutor(**options)
    raise InputError(f"unknown executor '{name}' (expected local, ray or slurm)")


__all__ = ["Executor", "LocalExecutor", "make_executor", "cpu_count"]
