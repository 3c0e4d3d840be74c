"""`--executor ray`: the same units on a Ray cluster (Ray Core; an optional extra).

Geometry units run as tasks (retried when a worker dies); render units run in actors that
each own a persistent Blender worker and ask Ray for one GPU where the cluster has GPUs
(CPU-only clusters work too); actors restart, and their tasks retry, when a worker is lost.
Every task writes its unit with `write_unit`, with the stage and settings the unit carries
(an actor's device and cores are the one thing Ray places), and the driver merges each
result into the index as it arrives, exactly as the local executor does.

The driver never holds the cluster up: geometry units are submitted in a bounded window (a
few per CPU of the live cluster, ``window`` to fix it), not all at once (a unit pickles to
about 47 KB, all of a stage's units to gigabytes at a million objects), and the merges run
on a thread of their own (`merge.Committer`, as the local executor's do), so the loop that
hands out units keeps the window full while the index commits.

A CPU cluster gets one render actor per node (sized to that node's cores, or one per
``render_cpus`` cores), pinned to it. A cluster that dies does not hang the build: a
heartbeat asks Ray for its live nodes every few seconds, and when Ray stops answering, no node
is alive, or no unit finishes within ``stall_timeout_s``, the build stops with
`ClusterLost` (exit 1, one line); finished shards stay listed, and a rerun with any executor
completes the rest.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
import time
from collections import deque
from typing import Any

from ..config import BuildConfig, replace
from ..errors import InputError, ShapegenError
from .merge import Committer
from .stage import Stage
from .units import (OnObject, OnResult, UnitResult, UnitSpec, compute_unit_geometry,
                    cpu_render_config, make_render_workers, render_unit, same_settings_runs,
                    write_unit)

log = logging.getLogger(__name__)

TASK_RETRIES = 3
#: Seconds between the driver's questions to Ray about its live nodes.
HEARTBEAT_S = 5.0
#: Ray unanswered for this long = the cluster is gone (Ray's own client gives up after 60 s
#: and ends the process with a page of log; this comes first, with one line).
UNANSWERED_S = 25.0
#: No unit finished for this long = stalled (a render unit of 128 objects at 25 views takes
#: well under an hour on one GPU); SHAPEGEN_RAY_STALL_S overrides it.
STALL_S = 4 * 3600.0
#: Geometry units in flight per CPU of the live cluster: one running and one queued, so a
#: core that finishes a unit finds its next one already on the node.
UNITS_PER_CPU = 2


class ClusterLost(ShapegenError):
    """The Ray cluster died or stalled: the build stops (exit 1); finished shards stay."""

    #: the command line exits at once: Ray's exit handlers would wait on the dead cluster
    exit_now = True


class _Heartbeat:
    """Asks Ray for its live nodes every HEARTBEAT_S in a thread of its own, so a call that
    never returns (a dead cluster) cannot block the driver's loop.

    The driver's loop calls `check` between waits and raises ClusterLost. If the driver is
    itself stuck inside a Ray call when the cluster goes (creating an actor, fetching a
    result), nothing would return to it: Ray's client ends the process 60 s after losing
    its cluster with a page of log. The heartbeat comes first: GRACE_S after it found the
    cluster gone, it prints the one-line cause and ends the process with exit status 1,
    which is as safe as kill -9 here (shards and the index are only ever renamed into
    place)."""

    GRACE_S = 10.0

    def __init__(self, ray):
        self.ray = ray
        self.last_answer = time.monotonic()
        self.alive: int | None = None
        self.cpus: int | None = None  # CPUs of the alive nodes, at the last answer
        self.cause: str | None = None
        self.acknowledged = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True, name="ray-heartbeat")
        self._watch = threading.Thread(target=self._watchdog, daemon=True, name="ray-watchdog")
        self._thread.start()
        self._watch.start()

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                alive = [n for n in self.ray.nodes() if n.get("Alive")]
                self.alive = len(alive)
                self.cpus = sum(int(n.get("Resources", {}).get("CPU", 0)) for n in alive)
                self.last_answer = time.monotonic()
            except Exception as e:  # noqa: BLE001 - an unreachable GCS raises or hangs
                log.debug("ray heartbeat: %s", e)
            self._stop.wait(HEARTBEAT_S)

    def _diagnose(self) -> str | None:
        quiet = time.monotonic() - self.last_answer
        if quiet > UNANSWERED_S:
            return (f"the Ray cluster stopped answering ({quiet:.0f} s without a reply); "
                    f"finished shards are kept, rerun to resume")
        if self.alive == 0:
            return "no Ray node is alive; finished shards are kept, rerun to resume"
        return None

    def _watchdog(self) -> None:
        while not self._stop.wait(1.0):
            if self.cause is None:
                self.cause = self._diagnose()
                found = time.monotonic()
            elif not self.acknowledged and time.monotonic() - found > self.GRACE_S:
                sys.stdout.flush()
                print(f"shapegen: failed: {self.cause}", file=sys.stderr, flush=True)
                os._exit(1)

    def check(self) -> None:
        cause = self.cause or self._diagnose()
        if cause:
            self.cause, self.acknowledged = cause, True
            raise ClusterLost(cause)

    def close(self) -> None:
        self._stop.set()


def _import_ray():
    try:
        import ray
    except ImportError as e:  # pragma: no cover - depends on the install
        raise InputError("--executor ray needs Ray: pip install 'shapegen[ray]'") from e
    return ray


def geometry_unit_task(spec: UnitSpec) -> UnitResult:
    """Body of the Ray geometry task: one shard, its objects in sequence. The task holds one
    CPU, so its distance queries get one thread (Ray runs a task per core) unless the
    config names a count."""
    if not spec.config.geometry_threads:
        spec = replace(spec, config=replace(spec.config, geometry_threads=1))
    return write_unit(spec, compute_unit_geometry(spec))


class RenderActorBody:
    """Body of the Ray render actor: persistent Blender workers for one render stage.
    ``cfg``: the stage's units' config, placed on the actor's GPU or cores."""

    def __init__(self, stage: Stage, cfg: BuildConfig, out: str, index: int):
        self.workers = make_render_workers(stage, cfg, out, f"{stage.name}-ray{index}")

    def pid(self) -> int:
        return os.getpid()

    def node(self) -> str:
        """The id of the Ray node this actor runs on, as Ray tells the actor itself."""
        import ray
        return ray.get_runtime_context().get_node_id()

    def run(self, spec: UnitSpec) -> UnitResult:
        return write_unit(spec, render_unit(spec, self.workers))

    def close(self) -> None:
        for w in self.workers:
            w.close()


class RayExecutor:
    """Joins the cluster at ``ray_address`` (or RAY_ADDRESS, or one already running on this
    machine) and otherwise starts a local one, which it shuts down again when closed."""

    def __init__(self, ray_address: str | None = None,
                 num_cpus: int | None = None, render_cpus: int | None = None,
                 stall_timeout_s: float | None = None, window: int | None = None):
        """``window``: geometry units in flight at most (default UNITS_PER_CPU per CPU of the
        live cluster, following nodes that come and go)."""
        self.ray = _import_ray()
        self.render_cpus = render_cpus
        if window is not None and window < 1:
            raise InputError(f"--ray-window {window}: expected at least 1 unit in flight")
        self.window = window
        #: the most units in flight at once in the last run (what the window allowed)
        self.peak_in_flight = 0
        self.stall_s = float(stall_timeout_s or os.environ.get("SHAPEGEN_RAY_STALL_S")
                             or STALL_S)
        self._lost = False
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
        self._cpus = int(resources.get("CPU", 0))
        self._heartbeat = _Heartbeat(self.ray)
        log.info("ray: %d CPUs, %d GPUs", int(resources.get("CPU", 0)), self.gpus)

    def _cpu_actor_slots(self) -> list[tuple[str, int]]:
        """(node id, cores) of each CPU render actor: one per alive node using its cores, or
        one per ``render_cpus`` cores of each node."""
        slots = []
        for n in self.ray.nodes():
            cpus = int(n.get("Resources", {}).get("CPU", 0)) if n.get("Alive") else 0
            if cpus < 1:
                continue
            per = min(cpus, self.render_cpus) if self.render_cpus else cpus
            slots += [(n["NodeID"], per)] * max(1, cpus // per)
        return slots

    def _wait_one(self, pending: dict, last_progress: list[float]):
        """The next finished ref of ``pending``; ClusterLost when the cluster is gone or no
        unit has finished for stall_s."""
        while True:
            done, _ = self.ray.wait(list(pending), num_returns=1, timeout=HEARTBEAT_S)
            if done:
                last_progress[0] = time.monotonic()
                return done[0]
            self._check()
            stalled = time.monotonic() - last_progress[0]
            if stalled > self.stall_s:
                self._lost = True
                raise ClusterLost(f"no unit finished in {stalled:.0f} s on the Ray cluster "
                                  f"(stalled); finished shards are kept, rerun to resume")

    def _check(self) -> None:
        try:
            self._heartbeat.check()
        except ClusterLost:
            self._lost = True
            raise

    def _window(self) -> int:
        if self.window:
            return self.window
        return UNITS_PER_CPU * max(1, self._heartbeat.cpus or self._cpus)

    def _fetch(self, ref, spec: UnitSpec, *, requeue_if_actor_died: bool = False
               ) -> UnitResult | None:
        """The result of one finished unit; a unit whose task failed on every retry becomes a
        failure of each of its objects, and the build goes on. With
        ``requeue_if_actor_died``, a unit whose actor is gone for good (restarts used up) ->
        None, and the caller gives it to another actor."""
        try:
            return self.ray.get(ref)
        except self.ray.exceptions.ActorDiedError as e:
            if requeue_if_actor_died:
                log.warning("ray: a render actor died for good (%s); %s goes to another",
                            str(e).splitlines()[0][:120], spec.shard_path)
                return None
            return UnitResult.lost(spec, f"ray task for {spec.shard_path} failed: "
                                         f"{type(e).__name__}: {e}")
        except Exception as e:  # noqa: BLE001 - RayTaskError, WorkerCrashedError, ...
            return UnitResult.lost(spec, f"ray task for {spec.shard_path} failed: "
                                         f"{type(e).__name__}: {e}")

    def run(self, units: list[UnitSpec], on_result: OnResult,
            on_object: OnObject | None = None) -> None:
        self._check()
        self.peak_in_flight = 0

        def merge(spec: UnitSpec, res: UnitResult) -> None:
            if on_object is not None:  # a task's objects are known only when it is back
                for o in spec.objects:
                    on_object(o.uid, o.uid in res.done)
            on_result(spec, res)

        # Leaving the block merges what finished, whatever stopped the loop (a lost cluster
        # too: its finished shards are kept).
        with Committer(merge) as commit:
            for run in same_settings_runs(units):
                if run[0].stage.kind == "geometry":
                    self._run_geometry(run, commit)
                else:
                    self._run_render(run, commit)

    def _run_geometry(self, units: list[UnitSpec], commit: OnResult) -> None:
        task = self.ray.remote(num_cpus=1, max_retries=TASK_RETRIES,
                               retry_exceptions=False)(geometry_unit_task)
        todo, pending = deque(units), {}
        progress = [time.monotonic()]
        while todo or pending:
            window = self._window()
            while todo and len(pending) < window:
                spec = todo.popleft()
                pending[task.remote(spec)] = spec
            self.peak_in_flight = max(self.peak_in_flight, len(pending))
            ref = self._wait_one(pending, progress)
            spec = pending.pop(ref)
            commit(spec, self._fetch(ref, spec))
        log.info("ray: %s: %d units, at most %d in flight (window %d)",
                 units[0].stage.index_name, len(units), self.peak_in_flight, self._window())

    def _run_render(self, units: list[UnitSpec], commit: OnResult) -> None:
        """Units of one stage and config, on render actors made for them."""
        ray = self.ray
        actors = self._render_actors(units)
        try:
            todo, pending, idle = deque(units), {}, list(actors)
            progress = [time.monotonic()]
            while todo or pending:
                while idle and todo:
                    spec, actor = todo.popleft(), idle.pop()
                    pending[actor.run.remote(spec)] = (spec, actor)
                self.peak_in_flight = max(self.peak_in_flight, len(pending))
                ref = self._wait_one(pending, progress)
                spec, actor = pending.pop(ref)
                res = self._fetch(ref, spec, requeue_if_actor_died=True)
                if res is not None:
                    idle.append(actor)  # its next unit goes out before this one is merged
                    commit(spec, res)
                    continue
                todo.appendleft(spec)  # its actor is gone for good: another one takes it
                if not idle and not pending:
                    self._lost = True
                    raise ClusterLost("every render actor died (restarts used up); finished "
                                      "shards are kept, rerun to resume")
        finally:
            if not self._lost:  # a dead cluster answers no call: leave the actors be
                for a in actors:
                    try:
                        ray.get(a.close.remote(), timeout=60)
                    except Exception:  # noqa: BLE001 - the actor may already be gone
                        pass
                    ray.kill(a)

    def _render_actors(self, units: list[UnitSpec]) -> list:
        """Actors for units of one stage and config, with that config placed: one actor per
        GPU on GPU clusters; on CPU clusters one per node (or per render_cpus cores), pinned
        to that node and using its cores."""
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy
        ray = self.ray
        stage, cfg = units[0].stage, units[0].config

        def make(i: int, placed: BuildConfig, **ray_opts):
            cls = ray.remote(max_restarts=TASK_RETRIES, max_task_retries=TASK_RETRIES,
                             **ray_opts)(RenderActorBody)
            return cls.remote(stage, placed, units[0].out, i)

        if self.gpus and cfg.device != "cpu":
            gpu_cfg = replace(cfg, device="gpu")
            return [make(i, gpu_cfg, num_gpus=1) for i in range(min(self.gpus, len(units)))]
        actors = []
        for i, (node, cpus) in enumerate(self._cpu_actor_slots()[:len(units)]):
            strategy = NodeAffinitySchedulingStrategy(node_id=node, soft=False)
            actors.append(make(i, cpu_render_config(cfg, cpus), num_cpus=cpus,
                               scheduling_strategy=strategy))
        refs = {a.node.remote(): a for a in actors}
        progress = [time.monotonic()]
        while refs:
            ref = self._wait_one(refs, progress)
            refs.pop(ref)
            log.info("ray: render actor on node %s", ray.get(ref))
        return actors

    def close(self) -> None:
        self._heartbeat.close()
        if self._started and not self._lost:  # shutdown would wait on the dead cluster
            self.ray.shutdown()

    def __enter__(self) -> "RayExecutor":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
