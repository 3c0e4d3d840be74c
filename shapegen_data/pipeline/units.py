"""Work units: one shard each. Every executor (local, Ray, SLURM) runs `run_unit` on a
`UnitSpec` and hands the `UnitResult` to the same merge (`merge_unit`), so outputs are
identical across backends.
"""

from __future__ import annotations

import logging
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np

from ..config import BuildConfig, SceneConfig
from ..errors import MeshError, RenderError, ShapegenError

log = logging.getLogger(__name__)

#: (uid, arrays, attrs) on success, (uid, None, error) on failure; the error is a message,
#: or a Transient(message) when the machinery failed rather than the input.
ObjectResult = tuple[str, dict[str, np.ndarray] | None, Any]

#: Attributes of a render that differ from run to run; kept out of the shards so the same
#: objects give byte-identical shards.
RUN_SPECIFIC_ATTRS = ("timing", "rss_mb")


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
    """One shard's worth of work for one stage."""

    stage: str                      # "geometry" or "render"
    out: str                        # dataset folder
    shard_path: str                 # relative to out, e.g. "geometry/shard-00003.h5"
    stage_key: str
    objects: tuple[ObjectSpec, ...]
    config: BuildConfig
    root: str
    scene: SceneConfig | None = None
    scene_name: str | None = None
    backgrounds: tuple[str, ...] = ()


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


# --------------------------------------------------------------------------- per object
def geometry_object(obj: ObjectSpec, cfg: BuildConfig) -> ObjectResult:
    """Compute one object's geometry group; failures come back as messages, never raised."""
    from ..geometry import compute_geometry
    try:
        arrays, attrs = compute_geometry(obj.path, cfg.geometry, seed=cfg.seed, uid=obj.uid)
    except (MeshError, ShapegenError) as e:
        return obj.uid, None, str(e)
    except Exception as e:  # noqa: BLE001 - a bug on one mesh must not stop the build
        log.debug("geometry of %s crashed:\n%s", obj.uid, traceback.format_exc())
        return obj.uid, None, f"{obj.path}: {type(e).__name__}: {e}"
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
    from ..render.job import RenderJob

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
        for k in RUN_SPECIFIC_ATTRS:
            if k in attrs:
                log.debug("%s: %s = %s", o.uid, k, attrs.pop(k))
        attrs.update(dataset=o.dataset, category=o.category, source_path=o.rel_path,
                     source_sha256=o.source_sha256)
        return o.uid, out, attrs

    objs = list(objs)
    if len(workers) == 1:
        for o in objs:
            yield one(workers[0], o)
        return
    from concurrent.futures import ThreadPoolExecutor
    from queue import Queue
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
    from ..shards.writer import ShardWriter

    t0 = time.perf_counter()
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
                log.warning("%s failed (%s): %s", uid, spec.stage, attrs)
            else:
                if writer is None:
                    writer = ShardWriter(out / spec.shard_path, kind=spec.stage,
                                         key=spec.stage_key, scene=spec.scene_name,
                                         per_view=spec.stage == "render")
                writer.add(uid, arrays, attrs)
                res.done[uid] = _summary(spec.stage, arrays, attrs)
            if on_object is not None:
                on_object(uid, arrays is not None)
        if writer is not None:
            entry = writer.close()
            entry.update(path=spec.shard_path, kind=spec.stage, key=spec.stage_key)
            if spec.scene_name:
                entry["scene"] = spec.scene_name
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


__all__ = ["ObjectSpec", "UnitSpec", "UnitResult", "Transient", "geometry_object",
           "geometry_results", "render_results", "run_unit"]
