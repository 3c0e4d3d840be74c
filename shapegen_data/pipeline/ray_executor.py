"""`--executor ray`: the same units on a Ray cluster (Ray Core; an optional extra).

Geometry units run as tasks (retried when a worker dies); render units run in actors that
each own a persistent Blender worker and ask Ray for one GPU where the cluster has GPUs
(CPU-only clusters work too); actors restart, and their tasks retry, when a worker is lost.
Every task runs `run_unit`, and the driver merges each result into the index as it arrives,
exactly as the local executor does.
"""

from __future__ import annotations

import logging
import os
from typing import Any, Callable

from ..config import BuildConfig
from ..errors import InputError
from .units import UnitResult, UnitSpec, geometry_results, run_unit

log = logging.getLogger(__name__)

TASK_RETRIES = 3


def _import_ray():
    try:
        import ray
    except ImportError as e:  # pragma: no cover - depends on the install
        raise InputError("--executor ray needs Ray: pip install 'shapegen[ray]'") from e
    return ray


def geometry_unit_task(spec: UnitSpec) -> UnitResult:
    """Body of the Ray geometry task: one shard, its objects in sequence."""
    return run_unit(spec, geometry_results(spec.objects, spec.config))


class RenderActorBody:
    """Body of the Ray render actor: a persistent Blender worker for one scene."""

    def __init__(self, scene, cfg: BuildConfig, out: str, name: str, backgrounds, index: int,
                 device: str, options: dict | None = None):
        from dataclasses import replace

        from .executors import make_render_workers
        self.workers = make_render_workers(scene, replace(cfg, device=device), out,
                                           f"{name}-ray{index}", backgrounds, options)

    def pid(self) -> int:
        return os.getpid()

    def run(self, spec: UnitSpec) -> UnitResult:
        from .executors import render_unit_results
        return run_unit(spec, render_unit_results(spec, self.workers))

    def close(self) -> None:
        for w in self.workers:
            w.close()


class RayExecutor:
    """Joins the cluster at ``ray_address`` (or RAY_ADDRESS, or one already running on this
    machine) and otherwise starts a local one, which it shuts down again when closed."""

    def __init__(self, cfg: BuildConfig, ray_address: str | None = None,
                 render_options: dict | None = None, num_cpus: int | None = None, **_: Any):
        self.ray = _import_ray()
        self.cfg = cfg
        self.render_options = render_options or {}
        self._started = False
        if not self.ray.is_initialized():
            kw: dict[str, Any] = {"log_to_driver": False, "include_dashboard": False}
            address = ray_address or os.environ.get("RAY_ADDRESS")
            if address:
                self.ray.init(address=address, **kw)
            else:
                try:  # a cluster already running on this machine
                    self.ray.init(address="auto", **kw)
                except ConnectionError:  # none: start a local one
                    self.ray.init(num_cpus=num_cpus, **kw)
            self._started = True
        resources = self.ray.cluster_resources()
        self.gpus = int(resources.get("GPU", 0))
        # A CPU render actor lives on one node: size it by the largest node, not the cluster.
        nodes = [n.get("Resources", {}) for n in self.ray.nodes() if n.get("Alive")]
        self.cpus = max([1] + [int(n.get("CPU", 0)) for n in nodes])
        log.info("ray: %d CPUs, %d GPUs", self.cpus, self.gpus)

    def _collect(self, ref, spec: UnitSpec, on_object, on_unit) -> None:
        """Merge one finished unit; a unit whose task failed on every retry is recorded as a
        failure of each of its objects, and the build goes on."""
        try:
            res = self.ray.get(ref)
        except Exception as e:  # noqa: BLE001 - RayTaskError, WorkerCrashedError, ...
            msg = f"ray task for {spec.shard_path} failed: {type(e).__name__}: {e}"
            res = UnitResult(shard_path=spec.shard_path, entry=None,
                             failed={o.uid: msg.splitlines()[0] for o in spec.objects},
                             keys={o.uid: o.key for o in spec.objects},
                             transient=[o.uid for o in spec.objects])
        for o in spec.objects:
            on_object(o.uid, o.uid in res.done)
        on_unit(spec, res)

    def run(self, stage, units: list[UnitSpec], on_object: Callable[[str, bool], None],
            on_unit: Callable[[UnitSpec, UnitResult], None]) -> None:
        ray = self.ray
        if stage.kind == "geometry":
            task = ray.remote(num_cpus=1, max_retries=TASK_RETRIES,
                              retry_exceptions=False)(geometry_unit_task)
            pending = {task.remote(spec): spec for spec in units}
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                self._collect(done[0], pending.pop(done[0]), on_object, on_unit)
            return
        if self.gpus:
            n_actors, opts, device = self.gpus, {"num_gpus": 1}, "gpu"
        else:  # one CPU renderer using the cores of its node
            n_actors, opts, device = 1, {"num_cpus": self.cpus}, "cpu"
        actor_cls = ray.remote(max_restarts=TASK_RETRIES, max_task_retries=TASK_RETRIES,
                               **opts)(RenderActorBody)
        actors = [actor_cls.remote(stage.scene, self.cfg, units[0].out, stage.name,
                                   stage.backgrounds, i, device, self.render_options)
                  for i in range(min(n_actors, len(units)))]
        try:
            queue, pending, idle = list(units), {}, list(actors)
            while queue or pending:
                while idle and queue:
                    spec, actor = queue.pop(0), idle.pop()
                    pending[actor.run.remote(spec)] = (spec, actor)
                done, _ = ray.wait(list(pending), num_returns=1)
                spec, actor = pending.pop(done[0])
                self._collect(done[0], spec, on_object, on_unit)
                idle.append(actor)
        finally:
            for a in actors:
                try:
                    ray.get(a.close.remote(), timeout=60)
                except Exception:  # noqa: BLE001 - the actor may already be gone
                    pass
                ray.kill(a)

    def close(self) -> None:
        if self._started:
            self.ray.shutdown()

    def __enter__(self) -> "RayExecutor":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
