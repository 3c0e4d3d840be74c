"""Work units: one shard each. Every executor (local, Ray, SLURM) turns a `UnitSpec` into
one `ObjectOutcome` per object, writes them with `write_unit` and hands the `UnitResult` to
the same merge (`merge.merge_unit`), so outputs are identical across backends. The bodies
every executor shares live here too: the objects' geometry and renders, the render workers
of a stage, and the saved form of a result.

Words: a stage's ``key`` is its configuration hash; an object's ``object_key`` is the hash of
that key and its source file (what the index compares to skip finished work).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import logging
import time
import traceback
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from queue import Queue
from typing import Any, Callable, Iterable, Iterator

import numpy as np

from ..config import BuildConfig, replace
from ..errors import MeshError, RenderError, ShapegenError
from ..fileio import write_json_atomic
from ..geometry.stage import compute_geometry
from ..geometry.normalize import load_normalized
from ..render.devices import plan_devices
from ..render.job import RenderJob
from ..render.worker import RenderWorker
from ..shards.writer import ShardWriter
from .stage import Stage

log = logging.getLogger(__name__)

#: Attributes of a render that differ from run to run; kept out of the shards so the same
#: objects give byte-identical shards. The timing goes to the object's index entry instead
#: (``render_timing``: what `shapegen report` summarizes), through `ObjectOutcome.timings`.
RUN_SPECIFIC_ATTRS = ("timing", "rss_mb")
#: The render timings kept per object and scene in the index (seconds, to the ms).
TIMING_KEPT = ("total_s", "cycles_s", "load_s", "post_s")


@dataclass
class ObjectOutcome:
    """What a stage made of one object (plain data: it travels back from worker processes).

    Done (``ok``): ``arrays`` (name -> array, as the shard stores them) and ``attrs`` (the
    object's shard attributes); ``timings`` (seconds per step of a render: total_s,
    cycles_s, ...) go to the index, never into the shard. Failed: ``error``, a message naming
    the file and the cause; ``transient`` when the machinery failed (a crash, a hang, a lost
    worker) rather than the input: a rerun tries those again.
    """

    uid: str
    arrays: dict[str, np.ndarray] | None = None
    attrs: dict[str, Any] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    error: str | None = None
    transient: bool = False

    @property
    def ok(self) -> bool:
        return self.error is None

    @classmethod
    def failure(cls, uid: str, error: str, *, transient: bool = False) -> "ObjectOutcome":
        return cls(uid, error=str(error), transient=transient)


@dataclass(frozen=True)
class ObjectSpec:
    """What a stage needs to know of one object (plain data, picklable)."""

    uid: str
    dataset: str
    category: str
    path: str            # absolute path of the source mesh
    rel_path: str        # relative to the dataset root
    source_sha256: str
    object_key: str      # hash of the stage's key and the source hash (Stage.object_key)
    norm_center: tuple[float, float, float] | None = None
    norm_scale: float | None = None


@dataclass(frozen=True)
class UnitSpec:
    """One shard's worth of work for one stage: everything an executor needs to run it (its
    scene and backgrounds travel in ``stage``, every setting in ``config``, the render
    workers' in ``config.render_worker``: one channel each)."""

    stage: Stage
    out: str                        # dataset folder
    shard_path: str                 # relative to out, e.g. "geometry/shard-00003.h5"
    objects: tuple[ObjectSpec, ...]
    config: BuildConfig
    root: str


@dataclass
class UnitResult:
    """What the merge needs of a finished unit (plain data: it travels back from Ray tasks
    and SLURM jobs, and is saved beside the shard for `build --merge-only`)."""

    shard_path: str
    entry: dict | None                          # index entry of the written shard, or None
    done: dict[str, dict] = field(default_factory=dict)      # uid -> per-object summary
    failed: dict[str, str] = field(default_factory=dict)     # uid -> error
    object_keys: dict[str, str] = field(default_factory=dict)  # uid -> its object_key
    #: failures of the machinery (a worker that died or hung, a lost task), not of the input:
    #: a rerun tries these objects again, while input failures are remembered and skipped.
    transient: list[str] = field(default_factory=list)
    seconds: float = 0.0

    @classmethod
    def lost(cls, spec: UnitSpec, msg: str) -> "UnitResult":
        """A unit whose task was lost (a dead node, a failed array task): every object of it
        failed transiently, with ``msg`` (first line) as the cause."""
        msg = msg.strip().splitlines()[0] if msg.strip() else "unit lost"
        return cls(shard_path=spec.shard_path, entry=None,
                   failed={o.uid: msg for o in spec.objects},
                   object_keys={o.uid: o.object_key for o in spec.objects},
                   transient=[o.uid for o in spec.objects])


#: What an executor hands the driver for each finished unit (the driver merges it).
OnResult = Callable[[UnitSpec, UnitResult], None]
#: Progress: called once per object as it finishes (uid, whether it was done).
OnObject = Callable[[str, bool], None]


def same_settings_runs(units: Iterable[UnitSpec]) -> Iterator[list[UnitSpec]]:
    """``units`` in order, cut where the stage or the config changes: each run can share
    one set of render workers (they are made for a stage and a config)."""
    for _, run in itertools.groupby(units, key=lambda u: (u.stage, u.config)):
        yield list(run)


# --------------------------------------------------------------------------- per object
def compute_object_geometry(obj: ObjectSpec, cfg: BuildConfig) -> ObjectOutcome:
    """One object's geometry group; failures come back in the outcome, never raised. The
    distance queries get cfg.geometry_threads threads (0: distance.default_threads())."""
    try:
        arrays, attrs = compute_geometry(obj.path, cfg.geometry, seed=cfg.seed, uid=obj.uid,
                                         threads=cfg.geometry_threads or None)
    except (MeshError, ShapegenError) as e:
        return ObjectOutcome.failure(obj.uid, str(e))
    except Exception as e:  # noqa: BLE001 - a bug on one mesh must not stop the build
        # Not a MeshError: the machinery, not (known to be) the mesh; retried, then capped.
        log.debug("geometry of %s crashed:\n%s", obj.uid, traceback.format_exc())
        return ObjectOutcome.failure(obj.uid, f"{obj.path}: {type(e).__name__}: {e}",
                                     transient=True)
    attrs = dict(attrs)
    attrs.update(dataset=obj.dataset, category=obj.category, source_path=obj.rel_path,
                 source_sha256=obj.source_sha256)
    return ObjectOutcome(obj.uid, arrays, attrs)


def compute_unit_geometry(spec: UnitSpec) -> Iterator[ObjectOutcome]:
    """Geometry of each of the unit's objects, in order, in this process, with its config."""
    for o in spec.objects:
        yield compute_object_geometry(o, spec.config)


def render_objects(objs: Iterable[ObjectSpec], workers: list[Any], seed: int, root: str
                   ) -> Iterator[ObjectOutcome]:
    """Renders of each object, in order, spread over persistent render workers."""

    def render_one(worker: Any, o: ObjectSpec) -> ObjectOutcome:
        job = RenderJob(uid=o.uid, mesh_path=o.path, root=root,
                        norm_center=tuple(o.norm_center), norm_scale=float(o.norm_scale),
                        seed=seed)
        try:
            out = worker.render(job)
        except MeshError as e:  # the input: remembered, not retried
            return ObjectOutcome.failure(o.uid, str(e))
        except (RenderError, ShapegenError) as e:  # a crash, a hang, a dead worker: retried
            return ObjectOutcome.failure(o.uid, str(e), transient=True)
        except Exception as e:  # noqa: BLE001 - one object's trouble must not stop the build
            log.debug("render of %s raised:\n%s", o.uid, traceback.format_exc())
            return ObjectOutcome.failure(o.uid, f"{o.path}: {type(e).__name__}: {e}",
                                         transient=True)
        attrs = dict(out.pop("attrs", {}) or {})
        run_specific = {k: attrs.pop(k) for k in RUN_SPECIFIC_ATTRS if k in attrs}
        attrs.update(dataset=o.dataset, category=o.category, source_path=o.rel_path,
                     source_sha256=o.source_sha256)
        return ObjectOutcome(o.uid, out, attrs, timings=run_specific.get("timing") or {})

    objs = list(objs)
    if len(workers) == 1:
        for o in objs:
            yield render_one(workers[0], o)
        return
    free: Queue = Queue()
    for w in workers:
        free.put(w)

    def render_on_a_free_worker(o: ObjectSpec) -> ObjectOutcome:
        w = free.get()
        try:
            return render_one(w, o)
        finally:
            free.put(w)

    with ThreadPoolExecutor(len(workers)) as tp:
        yield from tp.map(render_on_a_free_worker, objs)


# --------------------------------------------------------------------------- per unit
def write_unit(spec: UnitSpec, outcomes: Iterable[ObjectOutcome],
               on_object: OnObject | None = None) -> UnitResult:
    """Write the done objects of ``outcomes`` into the unit's shard (temporary name, renamed
    when complete) and return what the merge needs. Failed objects are reported, not
    written."""
    t0 = time.perf_counter()
    stage = spec.stage
    out = Path(spec.out)
    res = UnitResult(shard_path=spec.shard_path, entry=None,
                     object_keys={o.uid: o.object_key for o in spec.objects})
    writer = None
    try:
        for oc in outcomes:
            if not oc.ok:
                res.failed[oc.uid] = oc.error
                if oc.transient:
                    res.transient.append(oc.uid)
                log.warning("%s failed (%s): %s", oc.uid, stage.kind, oc.error)
            else:
                if writer is None:
                    writer = ShardWriter(out / spec.shard_path, kind=stage.kind,
                                         key=stage.key, scene=stage.scene_name,
                                         per_view=stage.kind == "render")
                writer.add(oc.uid, oc.arrays, dict(oc.attrs))
                res.done[oc.uid] = _summary(stage.kind, oc.arrays, oc.attrs)
                if oc.timings:  # what the report shows, in ms: the index stays small
                    res.done[oc.uid]["timing"] = {k: round(float(oc.timings[k]), 3)
                                                  for k in TIMING_KEPT if k in oc.timings}
            if on_object is not None:
                on_object(oc.uid, oc.ok)
        if writer is not None:
            entry = writer.close()
            entry.update(path=spec.shard_path, kind=stage.kind, key=stage.key)
            if stage.scene_name:
                entry["scene"] = stage.scene_name
            res.entry = entry
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    res.seconds = time.perf_counter() - t0
    return res


def _summary(stage: str, arrays: dict, attrs: dict) -> dict:
    if stage == "geometry":
        return {"norm_center": [float(x) for x in np.asarray(attrs["norm_center"])],
                "norm_scale": float(attrs["norm_scale"])}
    return {"views": int(np.asarray(arrays["rgb"]).shape[0])}


# --------------------------------------------------------------------------- shared bodies
def fill_normalization(o: ObjectSpec) -> ObjectSpec | ObjectOutcome:
    """The object with its normalized frame filled in (from the mesh when the geometry stage
    did not record it), or its failed outcome when the mesh cannot be read."""
    if o.norm_center is not None:
        return o
    try:
        _, center, scale = load_normalized(o.path)  # MeshError names the file
    except MeshError as e:
        return ObjectOutcome.failure(o.uid, str(e))
    return dataclasses.replace(o, norm_center=tuple(float(c) for c in center),
                               norm_scale=float(scale))


def render_unit(spec: UnitSpec, workers: list[Any]) -> Iterator[ObjectOutcome]:
    """Renders of the unit's objects on ``workers``, normalizing those that need it first;
    the seed and the source root come from the unit's config."""
    ready = []
    for o in spec.objects:
        n = fill_normalization(o)
        if isinstance(n, ObjectOutcome):
            yield n
        else:
            ready.append(n)
    yield from render_objects(ready, workers, spec.config.seed, spec.root)


def make_render_workers(stage: Stage, cfg: BuildConfig, out: str, log_name: str
                        ) -> list[RenderWorker]:
    """Persistent render workers for a render stage: one per GPU, or one CPU worker; their
    settings come from ``cfg.render_worker`` (a unit's config, or the one an executor placed
    for a node: `cpu_render_config`), Blender's log goes to
    ``OUT/logs/blender-<log_name>-<i>.log``."""
    logs = Path(out) / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    w = cfg.render_worker
    return [RenderWorker(stage.scene, cfg.camera, cfg.poses, device=dev,
                         backgrounds=[Path(b) for b in stage.backgrounds],
                         log_path=logs / f"blender-{log_name}-{i}.log",
                         recycle_every=w.recycle_every, memory_limit_mb=w.memory_limit_mb,
                         timeout_s=w.timeout_s, threads=w.threads)
            for i, dev in enumerate(plan_devices(cfg.device))]


def render_unit_alone(spec: UnitSpec, log_name: str) -> UnitResult:
    """A render unit written with workers of its own, closed afterwards (one SLURM array
    task); stage and settings from the unit."""
    workers = make_render_workers(spec.stage, spec.config, spec.out, log_name)
    try:
        return write_unit(spec, render_unit(spec, workers))
    finally:
        for w in workers:
            w.close()


def cpu_render_config(cfg: BuildConfig, threads: int) -> BuildConfig:
    """``cfg`` for a CPU render worker limited to ``threads`` cores."""
    return replace(cfg, device="cpu", render_worker=replace(cfg.render_worker,
                                                             threads=int(threads)))


# --------------------------------------------------------------------------- saved results
#: Results of units run away from the driver (SLURM array tasks), saved for the merge.
UNITS_DIR = ".units"


def result_path(out: str | Path, shard_path: str) -> Path:
    return Path(out) / UNITS_DIR / (shard_path.replace("/", "__") + ".json")


def save_result(out: str | Path, res: UnitResult) -> Path:
    path = result_path(out, res.shard_path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(path, dataclasses.asdict(res))
    return path


def load_result(path: Path) -> UnitResult:
    return UnitResult(**json.loads(path.read_text()))


__all__ = ["ObjectSpec", "UnitSpec", "UnitResult", "ObjectOutcome", "OnResult", "OnObject",
           "same_settings_runs", "compute_object_geometry", "compute_unit_geometry",
           "render_objects", "write_unit", "fill_normalization", "render_unit",
           "make_render_workers", "render_unit_alone", "cpu_render_config",
           "UNITS_DIR", "result_path", "save_result", "load_result"]
