"""Work units: one shard each. Every executor (local, Ray, SLURM) runs `run_unit` on a
`UnitSpec` and hands the `UnitResult` to the same merge (`merge.merge_unit`), so outputs are
identical across backends. The bodies every executor shares live here too: the objects'
geometry and renders, the render workers of a stage, and the saved form of a result.
"""

from __future__ import annotations

import dataclasses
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
from ..geometry import compute_geometry
from ..geometry.normalize import load_normalized
from ..render.devices import plan_devices
from ..render.job import RenderJob
from ..render.worker import RenderWorker
from ..shards.writer import ShardWriter
from .stage import Stage

log = logging.getLogger(__name__)

#: (uid, arrays, attrs) on success, (uid, None, error) on failure; the error is a message,
#: or a Transient(message) when the machinery failed rather than the input.
ObjectResult = tuple[str, dict[str, np.ndarray] | None, Any]

#: Attributes of a render that differ from run to run; kept out of the shards so the same
#: objects give byte-identical shards. The timing goes to the object's index entry instead
#: (``render_timing``: what `shapegen report` summarizes).
RUN_SPECIFIC_ATTRS = ("timing", "rss_mb")
RUN_KEY = "_run"  # where an ObjectResult's attrs carry them to run_unit
#: The render timings kept per object and scene in the index (seconds, to the ms).
TIMING_KEPT = ("total_s", "cycles_s", "load_s", "post_s")


class Transient(str):
    """A failure message for a failure of the machinery (retried by the next run)."""


@dataclass(frozen=True)
class ObjectSpec:
    """What a stage needs to know of one object (plain data, picklable)."""

    uid: str
    dataset: str
    category: str
    path: str            # absolute path of the source mesh
    rel_path: str        # relative to the dataset root
    source_sha256: str
    key: str             # the object's stage key (stage config hash + source hash)
    norm_center: tuple[float, float, float] | None = None
    norm_scale: float | None = None


@dataclass(frozen=True)
class UnitSpec:
    """One shard's worth of work for one stage (its scene and backgrounds travel in the
    stage, its worker settings in ``config.render_worker``: one channel each)."""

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
    keys: dict[str, str] = field(default_factory=dict)       # uid -> the object's stage key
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
                   keys={o.uid: o.key for o in spec.objects},
                   transient=[o.uid for o in spec.objects])


# --------------------------------------------------------------------------- per object
def geometry_object(obj: ObjectSpec, cfg: BuildConfig) -> ObjectResult:
    """Compute one object's geometry group; failures come back as messages, never raised."""
    try:
        arrays, attrs = compute_geometry(obj.path, cfg.geometry, seed=cfg.seed, uid=obj.uid)
    except (MeshError, ShapegenError) as e:
        return obj.uid, None, str(e)
    except Exception as e:  # noqa: BLE001 - a bug on one mesh must not stop the build
        # Not a MeshError: the machinery, not (known to be) the mesh; retried, then capped.
        log.debug("geometry of %s crashed:\n%s", obj.uid, traceback.format_exc())
        return obj.uid, None, Transient(f"{obj.path}: {type(e).__name__}: {e}")
    attrs = dict(attrs)
    attrs.update(dataset=obj.dataset, category=obj.category, source_path=obj.rel_path,
                 source_sha256=obj.source_sha256)
    return obj.uid, arrays, attrs


def geometry_results(objs: Iterable[ObjectSpec], cfg: BuildConfig,
                     pool: Any | None = None) -> Iterator[ObjectResult]:
    """Geometry of each object, in order; on ``pool`` (an executor with ``map``) if given."""
    objs = list(objs)
    if pool is None:
        for o in objs:
            yield geometry_object(o, cfg)
    else:
        yield from pool.map(geometry_object, objs, [cfg] * len(objs))


def render_results(objs: Iterable[ObjectSpec], workers: list[Any], seed: int, root: str
                   ) -> Iterator[ObjectResult]:
    """Renders of each object, in order, spread over persistent render workers."""

    def one(worker: Any, o: ObjectSpec) -> ObjectResult:
        job = RenderJob(uid=o.uid, mesh_path=o.path, root=root,
                        norm_center=tuple(o.norm_center), norm_scale=float(o.norm_scale),
                        seed=seed)
        try:
            out = worker.render(job)
        except MeshError as e:  # the input: remembered, not retried
            return o.uid, None, str(e)
        except (RenderError, ShapegenError) as e:  # a crash, a hang, a dead worker: retried
            return o.uid, None, Transient(str(e))
        except Exception as e:  # noqa: BLE001 - one object's trouble must not stop the build
            log.debug("render of %s raised:\n%s", o.uid, traceback.format_exc())
            return o.uid, None, Transient(f"{o.path}: {type(e).__name__}: {e}")
        attrs = dict(out.pop("attrs", {}) or {})
        attrs[RUN_KEY] = {k: attrs.pop(k) for k in RUN_SPECIFIC_ATTRS if k in attrs}
        attrs.update(dataset=o.dataset, category=o.category, source_path=o.rel_path,
                     source_sha256=o.source_sha256)
        return o.uid, out, attrs

    objs = list(objs)
    if len(workers) == 1:
        for o in objs:
            yield one(workers[0], o)
        return
    free: Queue = Queue()
    for w in workers:
        free.put(w)

    def run(o: ObjectSpec) -> ObjectResult:
        w = free.get()
        try:
            return one(w, o)
        finally:
            free.put(w)

    with ThreadPoolExecutor(len(workers)) as tp:
        yield from tp.map(run, objs)


# --------------------------------------------------------------------------- per unit
def run_unit(spec: UnitSpec, results: Iterable[ObjectResult],
             on_object: Callable[[str, bool], None] | None = None) -> UnitResult:
    """Write the objects of ``results`` into the unit's shard (temporary name, renamed when
    complete) and return what the merge needs. Failed objects are reported, not written."""
    t0 = time.perf_counter()
    stage = spec.stage
    out = Path(spec.out)
    res = UnitResult(shard_path=spec.shard_path, entry=None,
                     keys={o.uid: o.key for o in spec.objects})
    writer = None
    try:
        for uid, arrays, attrs in results:
            if arrays is None:
                res.failed[uid] = str(attrs)
                if isinstance(attrs, Transient):
                    res.transient.append(uid)
                log.warning("%s failed (%s): %s", uid, stage.kind, attrs)
            else:
                if writer is None:
                    writer = ShardWriter(out / spec.shard_path, kind=stage.kind,
                                         key=stage.key, scene=stage.scene_name,
                                         per_view=stage.kind == "render")
                attrs = dict(attrs)
                run = attrs.pop(RUN_KEY, {})
                writer.add(uid, arrays, attrs)
                res.done[uid] = _summary(stage.kind, arrays, attrs)
                if run.get("timing"):  # what the report shows, in ms: the index stays small
                    res.done[uid]["timing"] = {k: round(float(run["timing"][k]), 3)
                                               for k in TIMING_KEPT if k in run["timing"]}
            if on_object is not None:
                on_object(uid, arrays is not None)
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
def with_normalization(o: ObjectSpec) -> ObjectSpec | str:
    """The object with its normalized frame filled in (from the mesh when the geometry stage
    did not record it), or an error message."""
    if o.norm_center is not None:
        return o
    try:
        _, center, scale = load_normalized(o.path)  # MeshError names the file
    except MeshError as e:
        return str(e)
    return dataclasses.replace(o, norm_center=tuple(float(c) for c in center),
                               norm_scale=float(scale))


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


def make_render_workers(stage: Stage, cfg: BuildConfig, out: str, log_name: str
                        ) -> list[RenderWorker]:
    """Persistent render workers for a render stage: one per GPU, or one CPU worker; their
    settings come from ``cfg.render_worker``, Blender's log goes to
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


def run_render_unit(spec: UnitSpec, log_name: str) -> UnitResult:
    """A render unit with workers of its own, closed afterwards (one SLURM array task)."""
    workers = make_render_workers(spec.stage, spec.config, spec.out, log_name)
    try:
        return run_unit(spec, render_unit_results(spec, workers))
    finally:
        for w in workers:
            w.close()


def with_cpu_threads(cfg: BuildConfig, threads: int) -> BuildConfig:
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


__all__ = ["ObjectSpec", "UnitSpec", "UnitResult", "Transient", "geometry_object",
           "geometry_results", "render_results", "run_unit", "with_normalization",
           "render_unit_results", "make_render_workers", "run_render_unit", "with_cpu_threads",
           "UNITS_DIR", "result_path", "save_result", "load_result"]
