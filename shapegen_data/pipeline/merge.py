"""Cutting into units and merging: the driver's side of every executor.

`cut_into_units` cuts a stage's pending objects into units of one shard each (reusing the
unit list a killed run left, so a resumed build has the same shards); `merge_unit` records
a finished unit in the index; `merge_pending` merges the saved results of units that
finished while no driver was there (SLURM array tasks); `Committer` runs the merges on a
thread of their own, so an executor goes on dispatching while the index commits. The index
itself (the unit lists, which its tables call plans; failures; shards) belongs to
`shards.index.DatasetState`; this file only says what to record.
"""

from __future__ import annotations

import logging
import queue
import threading
from typing import Any

from ..config import BuildConfig
from ..shards.index import DatasetState
from ..shards.schema import shard_name
from .stage import Stage
from .units import ObjectSpec, OnResult, UnitResult, UnitSpec, load_result, result_path

log = logging.getLogger(__name__)

#: Tries of an object whose failures are transient (crashes, hangs, lost workers) before the
#: failure is remembered like an input failure (until `build --retry-failed`).
MAX_ATTEMPTS = 3


def cut_into_units(state: DatasetState, stage: Stage, pending: list[ObjectSpec],
                   cfg: BuildConfig, root: str) -> list[UnitSpec]:
    """Cut the pending objects into units of ``cfg.shard_size`` objects, one shard each,
    reusing the unit list a killed run left (so a resumed build has the same shards as an
    uninterrupted one); the list is recorded in the index before any unit runs."""
    shard_size = cfg.shard_size
    by_uid = {o.uid: o for o in pending}
    left = state.plan(stage.index_name)  # the unit list of a run that did not finish
    units: list[tuple[str, list[str]]] = []
    if left and left.get("key") == stage.key:
        listed = {u for unit in left["units"] for u in unit["uids"]}
        for unit in left["units"]:
            uids = [u for u in unit["uids"] if u in by_uid]
            if uids:
                units.append((unit["path"], uids))
        rest = [o.uid for o in pending if o.uid not in listed]
    else:
        rest = [o.uid for o in pending]
    if rest:
        # Number new units after every listed shard and every unit of any stage's list (the
        # old one included, whose unfinished units are reused above), so no path is given
        # twice.
        start = state.next_shard_number(stage.directory)
        rest.sort()
        for i in range(0, len(rest), shard_size):
            units.append((f"{stage.directory}/{shard_name(start + i // shard_size)}",
                          rest[i:i + shard_size]))
    state.set_plan(stage.index_name, stage.key, units)
    state.save()
    return [UnitSpec(stage=stage, out=str(state.out), shard_path=p,
                     objects=tuple(by_uid[u] for u in uids), config=cfg, root=root)
            for p, uids in units]


def merge_unit(state: DatasetState, stage: Stage, res: UnitResult) -> None:
    """Record a finished unit in the index (the same merge for every executor) and save:
    one transaction, whose work is proportional to the unit, not to the dataset."""
    state.objects.prefetch(list(res.done) + list(res.failed))
    for uid, summary in res.done.items():
        entry = state.objects[uid]
        if stage.kind == "geometry":
            entry["geometry"] = res.shard_path
            entry["geometry_key"] = res.object_keys[uid]
            entry["norm_center"] = summary["norm_center"]
            entry["norm_scale"] = summary["norm_scale"]
        else:
            entry.setdefault("renders", {})[stage.name] = res.shard_path
            entry.setdefault("render_keys", {})[stage.name] = res.object_keys[uid]
            if "timing" in summary:  # seconds per step of this render (not in the shards)
                entry.setdefault("render_timing", {})[stage.name] = summary["timing"]
        state.clear_failure(uid, stage.index_name)
    transient = set(res.transient)
    for uid, error in res.failed.items():
        # A failed recompute must not leave the old output standing in for the new.
        entry = state.objects[uid]
        if stage.kind == "geometry":
            for k in ("geometry", "geometry_key", "norm_center", "norm_scale"):
                entry.pop(k, None)
        else:
            entry.get("renders", {}).pop(stage.name, None)
            entry.get("render_keys", {}).pop(stage.name, None)
        # Input failures keep their key (skipped while the input is the same); failures of
        # the machinery get none, so the next run tries again, until MAX_ATTEMPTS.
        # Attempts count tries of the same input (the same object key) failing the same
        # way; a changed source or stage setting starts again at 1.
        prev = state.failure(uid, stage.index_name) or {}
        object_key = res.object_keys.get(uid, "")
        cls = "transient" if uid in transient else "input"
        same = prev.get("class") == cls and prev.get("tried_key") == object_key
        attempts = int(prev.get("attempts", 0)) + 1 if same else 1
        remembered = cls == "input" or attempts >= MAX_ATTEMPTS
        state.record_failure(uid, stage.index_name, error, object_key if remembered else "",
                             cls=cls, attempts=attempts, tried_key=object_key)
    if res.entry is not None:
        state.add_shard(res.entry)
    state.finish_unit(stage.index_name, res.shard_path)
    state.save()


class Committer:
    """Runs the driver's merge of each finished unit (``on_result``) on one thread of its own,
    in the order handed over, so the executor goes on dispatching while the index commits.

    ``commit(spec, res)`` hands a unit over (waiting only when ``depth`` units are already
    queued); leaving the ``with`` block waits until every unit handed over is committed. A
    merge that raises stops the merges; the error is raised in the executor's thread (at
    the next hand-over, or on leaving the block)."""

    _DONE = object()

    def __init__(self, on_result: OnResult, depth: int = 64):
        self._on_result = on_result
        self._queue: queue.Queue = queue.Queue(maxsize=depth)
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._loop, name="shapegen-commit",
                                        daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while True:
            item = self._queue.get()
            if item is self._DONE:
                return
            if self._error is None:
                try:
                    self._on_result(*item)
                except BaseException as e:  # noqa: BLE001 - re-raised in the caller's thread
                    self._error = e

    def __call__(self, spec: UnitSpec, res: UnitResult) -> None:
        if self._error is not None:
            raise self._error
        self._queue.put((spec, res))

    def close(self) -> None:
        if self._thread.is_alive():
            self._queue.put(self._DONE)
            # Until the thread has ended, whatever comes: the state's connection is closed
            # after this, and a merge cut off half-way would commit half a unit.
            while self._thread.is_alive():
                try:
                    self._thread.join()
                except KeyboardInterrupt:
                    continue
        if self._error is not None:
            err, self._error = self._error, None
            raise err

    def __enter__(self) -> "Committer":
        return self

    def __exit__(self, *exc: Any) -> None:
        if exc[0] is None:
            self.close()
            return
        try:  # leaving on an error: that error is the one to see, not a commit's after it
            self.close()
        except Exception:  # noqa: BLE001
            log.warning("a commit failed while the build was stopping", exc_info=True)


def merge_pending(state: DatasetState) -> int:
    """Merge the saved results of listed units whose tasks finished; -> units merged."""
    merged = 0
    for index_name, unit_list in state.plans():
        stage = Stage.from_index_name(index_name, unit_list["key"])
        for unit in list(unit_list["units"]):
            path = result_path(state.out, unit["path"])
            if not path.is_file():
                continue
            res = load_result(path)
            if res.entry is not None and not (state.out / res.shard_path).is_file():
                continue
            merge_unit(state, stage, res)
            path.unlink(missing_ok=True)
            merged += 1
    return merged


__all__ = ["MAX_ATTEMPTS", "cut_into_units", "merge_unit", "merge_pending", "Committer"]
