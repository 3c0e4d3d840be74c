"""The dataset's index while it is built: ``DatasetState`` over ``OUT/index.sqlite``.

Every change a merge makes (object entries, the shard, failures, the unit struck from the
plan) is held in one open transaction and committed by :meth:`DatasetState.save`: one
transaction per finished unit, fully synced, so a build killed at any moment leaves an
index that lists exactly the shards that are whole. The work of a commit is proportional to
the unit (its objects' rows), never to the dataset: nothing is rewritten whole.
``failures.jsonl`` is the failures' log, appended (one line per failure recorded).

A schema-1 dataset (``index.json``) is converted once, atomically, by :func:`migrate`
(``shapegen migrate OUT``, or the first ``DatasetState`` a build opens on it).
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import sqlite3
from collections.abc import MutableMapping
from pathlib import Path
from typing import Any, Iterator

from ..errors import InputError, ShardError
from . import db
from .schema import FAILURES, INDEX, INDEX_V1, SCHEMA

#: The top-level records ``DatasetState.index`` holds (the small ones, kept in memory).
META_DEFAULTS = {"schema": SCHEMA, "config": {}, "config_hash": ""}


def migrate(out: str | Path) -> bool:
    """Convert a schema-1 dataset (``index.json``) to schema 2 (``index.sqlite``) in place,
    atomically: the database is built under a temporary name, synced and renamed into place
    (a reader sees the old index or the new one), then ``index.json`` is renamed to
    ``index.json.schema1`` (kept, not read). -> True if it converted, False if ``out`` was
    already schema 2. The caller holds ``OUT/.lock`` (``DatasetState`` does)."""
    out = Path(out)
    new, old = out / INDEX, out / INDEX_V1
    if new.is_file():
        if old.is_file():  # a migration killed after its rename: finish it
            os.replace(old, out / (INDEX_V1 + ".schema1"))
        return False
    if not old.is_file():
        raise InputError(f"{out}: not a shapegen dataset (no {INDEX} or {INDEX_V1})")
    write_index(out, db.read_v1(old))
    os.replace(old, out / (INDEX_V1 + ".schema1"))
    db.fsync_dir(out)
    return True


def write_index(out: str | Path, index: dict) -> Path:
    """Write ``index`` (the schema-1 form: objects, shards, renders, failures, plans, and
    the top-level records) as ``out``'s index database, atomically: built under a temporary
    name, synced, renamed into place. -> its path. For converters and synthetic datasets;
    a build goes through ``DatasetState``."""
    out = Path(out)
    new = out / INDEX
    tmp = out / f".{INDEX}.tmp-{socket.gethostname()}-{os.getpid()}"
    for p in (tmp, Path(f"{tmp}-wal"), Path(f"{tmp}-shm"), Path(f"{tmp}-journal")):
        p.unlink(missing_ok=True)
    try:
        conn = sqlite3.connect(tmp, isolation_level=None)
        conn.execute("PRAGMA synchronous=FULL")
        conn.executescript(db.TABLES)
        db.import_v1(conn, index)
        conn.execute("PRAGMA journal_mode=WAL")  # persistent: every later opener uses WAL
        conn.close()  # a clean close checkpoints the WAL into the file and removes it
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, new)
        db.fsync_dir(out)
    except (OSError, sqlite3.Error) as e:
        tmp.unlink(missing_ok=True)
        raise ShardError(f"{new}: cannot write the index ({e})") from e
    return new


class ObjectTable(MutableMapping):
    """uid -> object entry (dict), read from the database on first use and written back by
    the next ``save()`` where changed. An entry handed out may be changed in place until then
    (the entries are the schema-1 form: dataset, category, split, geometry, renders, ...)."""

    def __init__(self, state: "DatasetState"):
        self._state = state
        self._cache: dict[str, dict] = {}
        self._stored: dict[str, str | None] = {}   # uid -> the row's JSON when read (None: new)

    def _load(self, uid: str) -> dict | None:
        got = self._cache.get(uid)
        if got is not None:
            return got
        row = self._state._conn.execute("SELECT entry FROM objects WHERE uid = ?",
                                        (uid,)).fetchone()
        if row is None:
            return None
        entry = json.loads(row[0])
        self._cache[uid], self._stored[uid] = entry, row[0]
        return entry

    def prefetch(self, uids: list[str]) -> None:
        """Read the entries of ``uids`` not in hand in batched queries (a merge reads its
        unit's objects so: one query, not one per object)."""
        want = [u for u in uids if u not in self._cache]
        conn = self._state._conn
        for i in range(0, len(want), 500):
            part = want[i:i + 500]
            rows = conn.execute("SELECT uid, entry FROM objects WHERE uid IN "
                                f"({','.join('?' * len(part))})", part).fetchall()
            for uid, text in rows:
                self._cache[uid], self._stored[uid] = json.loads(text), text

    def read_many(self, uids: list[str]) -> Iterator[dict | None]:
        """The entries of ``uids`` in order (None where absent), read in batched queries and
        not kept: for a scan that only reads (the plan's pass over every object). An entry
        changed and not yet saved is given as changed."""
        conn = self._state._conn
        for i in range(0, len(uids), 500):
            part = uids[i:i + 500]
            rows = dict(conn.execute("SELECT uid, entry FROM objects WHERE uid IN "
                                     f"({','.join('?' * len(part))})", part).fetchall())
            for uid in part:
                got = self._cache.get(uid)
                if got is None and uid in rows:
                    got = json.loads(rows[uid])
                yield got

    def __getitem__(self, uid: str) -> dict:
        entry = self._load(uid)
        if entry is None:
            raise KeyError(uid)
        return entry

    def __setitem__(self, uid: str, entry: dict) -> None:
        if uid not in self._stored:
            row = self._state._conn.execute("SELECT entry FROM objects WHERE uid = ?",
                                            (uid,)).fetchone()
            self._stored[uid] = row[0] if row else None
        self._cache[uid] = entry

    def __delitem__(self, uid: str) -> None:
        if uid not in self:
            raise KeyError(uid)
        self._cache.pop(uid, None)
        self._stored.pop(uid, None)
        self._state._begin()
        self._state._conn.execute("DELETE FROM objects WHERE uid = ?", (uid,))
        self._state._conn.execute("DELETE FROM object_shards WHERE uid = ?", (uid,))

    def __contains__(self, uid: object) -> bool:
        return isinstance(uid, str) and self._load(uid) is not None

    def _new(self) -> list[str]:
        return [u for u, t in self._stored.items() if t is None and u in self._cache]

    def __iter__(self) -> Iterator[str]:
        new = set(self._new())
        for (uid,) in self._state._conn.execute("SELECT uid FROM objects ORDER BY uid"):
            new.discard(uid)
            yield uid
        yield from sorted(new)

    def __len__(self) -> int:
        (n,) = self._state._conn.execute("SELECT COUNT(*) FROM objects").fetchone()
        return int(n) + len(self._new())

    def get(self, uid: str, default: Any = None) -> Any:
        entry = self._load(uid)
        return default if entry is None else entry

    def setdefault(self, uid: str, default: Any = None) -> Any:
        entry = self._load(uid)
        if entry is None:
            entry = {} if default is None else default
            self[uid] = entry
        return entry

    def flush(self) -> int:
        """Write the entries that changed since read (inside the open transaction) and
        forget the cache; -> rows written."""
        changed = []
        for uid, entry in self._cache.items():
            text = db.dumps(entry)
            if text != self._stored.get(uid):
                changed.append((uid, entry, text))
        if changed:
            self._state._begin()
            db.write_objects(self._state._conn, changed)
        self._cache.clear()
        self._stored.clear()
        return len(changed)


class DatasetState:
    """The index of one dataset being built, held under an exclusive lock on ``OUT/.lock``.

    ``objects``: uid -> entry (:class:`ObjectTable`); ``index``: the small top-level records
    (``config``, ``config_hash``, ``root``, ``source``, ``versions``, and ``renders``: name ->
    render set entry), changed in place and written by ``save()``. Shards, failures and plans
    have methods of their own. Opening a schema-1 dataset converts it (:func:`migrate`).
    """

    def __init__(self, out: str | Path, *, create: bool = True):
        self.out = Path(out)
        if self.out.exists() and not self.out.is_dir():
            raise InputError(f"{self.out}: exists and is not a directory")
        if not create and not (self.out / INDEX).exists() and \
                not (self.out / INDEX_V1).exists():
            raise InputError(f"{self.out}: not a shapegen dataset (no {INDEX})")
        self.out.mkdir(parents=True, exist_ok=True)
        self._lock = open(self.out / ".lock", "w")
        try:
            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._lock.close()
            raise InputError(f"{self.out}: another shapegen process is writing this dataset")
        self.migrated = False  # whether opening converted a schema-1 index
        try:
            if (self.out / INDEX_V1).exists():
                self.migrated = migrate(self.out)
            self._conn = db.connect_writer(self.out / INDEX)
        except BaseException:
            self.close()
            raise
        self._in_tx = False
        self.objects = ObjectTable(self)
        self._failures: dict[str, dict[str, dict]] = db.read_failures(self._conn)
        self._failures_dirty: set[tuple[str, str]] = set()
        self._log: list[str] = []   # failures.jsonl lines of the open transaction
        meta = db.read_meta(self._conn)
        self.index: dict[str, Any] = {**META_DEFAULTS, **meta}
        self.index["schema"] = SCHEMA
        self.index["renders"] = db.read_render_sets(self._conn)
        self._saved_meta = {k: db.dumps(v) for k, v in meta.items()}
        self._saved_renders = {k: db.dumps(v) for k, v in self.index["renders"].items()}

    def _begin(self) -> None:
        if not self._in_tx:
            self._conn.execute("BEGIN IMMEDIATE")
            self._in_tx = True

    # ----------------------------------------------------------------- shards
    def shard_entries(self, directory: str) -> list[dict]:
        """The listed shards under ``directory`` (e.g. "geometry"), by path."""
        lo = directory.rstrip("/") + "/"
        return [json.loads(e) for (e,) in self._conn.execute(
            "SELECT entry FROM shards WHERE path >= ? AND path < ? ORDER BY path",
            (lo, lo[:-1] + "0"))]

    def shard(self, path: str) -> dict | None:
        row = self._conn.execute("SELECT entry FROM shards WHERE path = ?", (path,)).fetchone()
        return json.loads(row[0]) if row else None

    def shard_totals(self) -> tuple[int, int]:
        """(listed shards, their bytes)."""
        n, b = self._conn.execute("SELECT COUNT(*), COALESCE(SUM(bytes), 0) FROM shards"
                                  ).fetchone()
        return int(n), int(b)

    def next_shard_number(self, directory: str) -> int:
        lo = directory.rstrip("/") + "/"
        paths = [p for (p,) in self._conn.execute(
            "SELECT path FROM shards WHERE path >= ? AND path < ?", (lo, lo[:-1] + "0"))]
        paths += [p for (p,) in self._conn.execute(
            "SELECT path FROM plan_units WHERE substr(path, 1, ?) = ?", (len(lo), lo))]
        nums = [int(Path(p).stem.split("-")[1]) for p in paths
                if "/" not in p[len(lo):]]
        return max(nums, default=-1) + 1

    def add_shard(self, entry: dict) -> None:
        """List a finished shard (replacing any entry of the same path)."""
        self._begin()
        self._conn.execute("INSERT OR REPLACE INTO shards VALUES (?, ?, ?, ?)",
                           db.shard_row(entry))

    # ----------------------------------------------------------------- plans
    def plan(self, name: str) -> dict | None:
        """The unit plan of stage ``name`` (geometry | render:<scene>) a run left: {key,
        units: [{path, uids}]}, or None."""
        row = self._conn.execute("SELECT key FROM plans WHERE name = ?", (name,)).fetchone()
        if row is None:
            return None
        units = [{"path": p, "uids": json.loads(u)} for p, u in self._conn.execute(
            "SELECT path, uids FROM plan_units WHERE name = ? ORDER BY path", (name,))]
        return {"key": row[0], "units": units}

    def plans(self) -> list[tuple[str, dict]]:
        """(stage name, plan) of every plan with units still to finish."""
        return sorted(db.read_plans(self._conn).items())

    def pending_units(self) -> int:
        return int(self._conn.execute("SELECT COUNT(*) FROM plan_units").fetchone()[0])

    def set_plan(self, name: str, key: str, units: list[tuple[str, list[str]]]) -> None:
        """Replace stage ``name``'s plan by ``units``, (shard path, uids) each (once per
        stage and run: the merges then strike units one row at a time)."""
        self._begin()
        self._conn.execute("DELETE FROM plan_units WHERE name = ?", (name,))
        self._conn.execute("INSERT OR REPLACE INTO plans VALUES (?, ?)", (name, key))
        self._conn.executemany("INSERT INTO plan_units VALUES (?, ?, ?)",
                               [(name, p, db.dumps(list(u))) for p, u in units])
        if not units:
            self._conn.execute("DELETE FROM plans WHERE name = ?", (name,))

    def finish_unit(self, name: str, shard_path: str) -> None:
        """Strike a finished unit from stage ``name``'s plan (the plan goes when empty)."""
        self._begin()
        self._conn.execute("DELETE FROM plan_units WHERE name = ? AND path = ?",
                           (name, shard_path))
        if self._conn.execute("SELECT 1 FROM plan_units WHERE name = ? LIMIT 1",
                              (name,)).fetchone() is None:
            self._conn.execute("DELETE FROM plans WHERE name = ?", (name,))

    # ----------------------------------------------------------------- failures
    def record_failure(self, uid: str, stage: str, error: str, key: str, *,
                       cls: str = "input", attempts: int = 1, tried_key: str = "") -> None:
        """Remember that ``uid`` failed at ``stage``. ``key`` is the input's stage key while
        the failure is remembered (skipped until the input changes or ``--retry-failed``),
        "" while a later run should try again. ``cls``: "input" (the object's own fault) or
        "transient" (a crash, a hang, a lost worker); ``attempts``: tries so far of the input
        whose stage key is ``tried_key``. The failure is appended to ``failures.jsonl`` by
        the next ``save()``."""
        if cls not in ("input", "transient"):
            raise ValueError(f"failure class must be input or transient, not {cls!r}")
        self._failures.setdefault(uid, {})[stage] = {
            "error": error, "key": key, "class": cls, "attempts": int(attempts),
            "tried_key": tried_key}
        self._failures_dirty.add((uid, stage))
        self._log.append(json.dumps({"uid": uid, "stage": stage, "error": error,
                                     "class": cls, "attempts": int(attempts)},
                                    sort_keys=True))

    def clear_failure(self, uid: str, stage: str) -> None:
        f = self._failures.get(uid)
        if f and stage in f:
            del f[stage]
            if not f:
                del self._failures[uid]
            self._failures_dirty.add((uid, stage))

    def failure(self, uid: str, stage: str) -> dict | None:
        return self._failures.get(uid, {}).get(stage)

    def failures(self) -> dict[str, dict[str, dict]]:
        """uid -> stage -> failure record, of every failure still remembered."""
        return self._failures

    # ----------------------------------------------------------------- garbage
    def collect_garbage(self) -> list[str]:
        """Unlist and delete shards no object points to any more; -> their paths."""
        self.save()
        dead = [p for (p,) in self._conn.execute(
            "SELECT path FROM shards WHERE NOT EXISTS "
            "(SELECT 1 FROM object_shards WHERE object_shards.shard = shards.path)")]
        if dead:
            self._begin()
            self._conn.executemany("DELETE FROM shards WHERE path = ?", [(p,) for p in dead])
            self.save()
            for p in dead:
                (self.out / p).unlink(missing_ok=True)
        return dead

    # ----------------------------------------------------------------- persistence
    def _flush_meta(self) -> None:
        for k, v in self.index.items():
            if k == "renders":
                continue
            text = db.dumps(v)
            if self._saved_meta.get(k) != text:
                self._begin()
                self._conn.execute("INSERT OR REPLACE INTO meta VALUES (?, ?)", (k, text))
                self._saved_meta[k] = text
        renders = self.index.get("renders", {})
        for name, e in renders.items():
            text = db.dumps(e)
            if self._saved_renders.get(name) != text:
                self._begin()
                self._conn.execute("INSERT OR REPLACE INTO render_sets VALUES (?, ?)",
                                   (name, text))
                self._saved_renders[name] = text
        for name in [n for n in self._saved_renders if n not in renders]:
            self._begin()
            self._conn.execute("DELETE FROM render_sets WHERE name = ?", (name,))
            del self._saved_renders[name]

    def save(self) -> None:
        """Commit every change since the last save as one fully synced transaction, after
        appending the failures recorded since to ``failures.jsonl``."""
        try:
            self._flush_meta()
            self.objects.flush()
            for uid, stage in sorted(self._failures_dirty):
                self._begin()
                rec = self._failures.get(uid, {}).get(stage)
                if rec is None:
                    self._conn.execute("DELETE FROM failures WHERE uid = ? AND stage = ?",
                                       (uid, stage))
                else:
                    self._conn.execute("INSERT OR REPLACE INTO failures VALUES (?, ?, ?)",
                                       (uid, stage, db.dumps(rec)))
            self._failures_dirty.clear()
            if self._log:
                # Appended before the commit, so a failure the index holds is in the log
                # after any kill; not fsynced (the index, fully synced, is the record).
                with open(self.out / FAILURES, "a") as f:
                    f.write("".join(line + "\n" for line in self._log))
                self._log.clear()
            elif not (self.out / FAILURES).exists():
                (self.out / FAILURES).touch()
            if self._in_tx:
                self._conn.execute("COMMIT")
                self._in_tx = False
        except sqlite3.Error as e:
            raise ShardError(f"{self.out / INDEX}: cannot write the index ({e})") from e
        except OSError as e:
            raise ShardError(f"{self.out / FAILURES}: cannot append ({e})") from e

    def close(self) -> None:
        """Release the lock; changes not saved are dropped (rolled back)."""
        conn = getattr(self, "_conn", None)
        if conn is not None:
            if self._in_tx:
                conn.execute("ROLLBACK")
                self._in_tx = False
            conn.close()
            self._conn = None
        if not self._lock.closed:
            fcntl.flock(self._lock, fcntl.LOCK_UN)
            self._lock.close()

    def __enter__(self) -> "DatasetState":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def remove_stale_temporaries(self) -> None:
        """Delete temporary files that dead processes of this host left (never a listed
        shard, never a file another live process or another node is still writing)."""
        host = socket.gethostname()
        for tmp in self.out.rglob(".*.tmp-*"):
            owner, _, pid = tmp.name.rpartition(".tmp-")[2].rpartition("-")
            if owner != host or not pid.isdigit() or _alive(int(pid)):
                continue
            tmp.unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


__all__ = ["DatasetState", "ObjectTable", "migrate", "write_index"]
