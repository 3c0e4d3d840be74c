"""Executors: who runs the units. All run `run_unit` per shard and hand each result to the
driver's merge, so outputs are identical whichever runs them.

- local (default): geometry on a pool of spawned processes (all cores); rendering on
  persistent Blender workers (one per GPU, or one CPU worker using every core).
- ray, slurm: see `pipeline/ray_executor.py` and `pipeline/slurm_executor.py`.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any, Callable, Iterator

from ..config import BuildConfig
from ..errors import InputError, MeshError
from .units import (ObjectResult, ObjectSpec, Transient, UnitResult, UnitSpec,
                    geometry_object, geometry_results, render_results, run_unit)

log = logging.getLogger(__name__)


def cpu_count() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def with_normalization(o: ObjectSpec) -> ObjectSpec | str:
    """The object with its normalized frame filled in (from the mesh when the geometry stage
    did not record it), or an error message."""
    if o.norm_center is not None:
        return o
    from dataclasses import replace

    from ..geometry.normalize import load_normalized
    try:
        _, center, scale = load_normalized(o.path)  # MeshError names the file
    except MeshError as e:
        return str(e)
    return replace(o, norm_center=tuple(float(c) for c in center), norm_scale=float(scale))


def render_unit_results(spec: UnitSpec, workers: list[Any]) -> Iterator[ObjectResult]:
    """render_results over the unit's objects, normalizing those that need it first."""
    ready = []
    for o in spec.objects:
        n = with_normalization(o)
        if isinstance(n, str):
            yield o.uid, None, n
        else:
            ready.append(n)
    yield from render_results(ready, workers, spec.config.seed, spec.root)


def make_render_workers(spec_scene, cfg: BuildConfig, out: str, name: str,
                        backgrounds: tuple[str, ...], options: dict | None = None) -> list[Any]:
    """Persistent render workers for one scene: one per GPU, or one CPU worker."""
    from ..render.devices import plan_devices
    from ..render.worker import RenderWorker
    logs = Path(out) / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    devices = plan_devices(cfg.device)
    return [RenderWorker(spec_scene, cfg.camera, cfg.poses, device=dev,
                         backgrounds=[Path(b) for b in backgrounds],
                         log_path=logs / f"blender-{name}-{i}.log", **(options or {}))
            for i, dev in enumerate(devices)]


class LocalExecutor:
    """Process pool for geometry, persistent Blender workers for rendering, on this machine."""

    def __init__(self, cfg: BuildConfig, render_options: dict | None = None, **_: Any):
        self.cfg = cfg
        self.workers = cfg.workers or cpu_count()
        self.render_options = render_options or {}
        self._pool: ProcessPoolExecutor | None = None

    def _geometry_pool(self) -> ProcessPoolExecutor:
        if self._pool is None:
            self._pool = ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn"))
        return self._pool

    def _reset_pool(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
        self._pool = None

    def _isolated(self, spec: UnitSpec) -> Iterator[ObjectResult]:
        """After a worker crash: each object alone, so a crash costs that object only."""
        for o in spec.objects:
            try:
                yield self._geometry_pool().submit(geometry_object, o, spec.config).result()
            except BrokenProcessPool:
                self._reset_pool()
                yield o.uid, None, Transient(f"{o.path}: the geometry worker process crashed")

    def run(self, stage, units: list[UnitSpec], on_object: Callable[[str, bool], None],
            on_unit: Callable[[UnitSpec, UnitResult], None]) -> None:
        if stage.kind == "geometry":
            for spec in units:
                try:
                    res = run_unit(spec, geometry_results(spec.objects, spec.config,
                                                          self._geometry_pool()), on_object)
                except BrokenProcessPool:
                    log.warning("a geometry worker crashed in %s; retrying its objects one "
                                "by one", spec.shard_path)
                    self._reset_pool()
                    res = run_unit(spec, self._isolated(spec), on_object)
                on_unit(spec, res)
            return
        workers = make_render_workers(stage.scene, self.cfg, units[0].out, stage.name,
                                      stage.backgrounds, self.render_options)
        try:
            for spec in units:
                on_unit(spec, run_unit(spec, render_unit_results(spec, workers), on_object))
        finally:
            for w in workers:
                w.close()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def __enter__(self) -> "LocalExecutor":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def make_executor(name: str, cfg: BuildConfig, ray_address: str | None = None, **kw: Any):
    """The executor called ``name`` ('local', 'ray' or 'slurm'); ``kw`` are its options."""
    if name == "local":
        return LocalExecutor(cfg, **kw)
    if name == "ray":
        from .ray_executor import RayExecutor
        return RayExecutor(cfg, ray_address=ray_address, **kw)
    if name == "slurm":
        from .slurm_executor import SlurmExecutor
        return SlurmExecutor(cfg, **kw)
    raise InputError(f"unknown executor '{name}' (expected local, ray or slurm)")
