"""The dataset's index as an SQLite database (``OUT/index.sqlite``, schema ``shapegen/2``).

One file, written only by the process that holds ``OUT/.lock`` (``index.DatasetState``), in
WAL mode with full syncing, one transaction per finished unit; any number of readers
(``reader.Dataset``, DataLoader workers, ``verify``, ``report``) read it meanwhile through
read-only connections of their own and see the last committed unit.

Tables (every JSON column holds the same record the schema-1 ``index.json`` held there, so
the whole index can still be printed in that form, :func:`dump`):

- ``meta(key, value)``: the top-level keys (config, config_hash, root, source, versions).
- ``render_sets(name, entry)``: one row per render set (its scene and poses).
- ``objects(uid, split, geometry, live, entry)``: one row per object; ``live`` is 1 when it
  has geometry or a render (what ``Dataset.uids`` lists).
- ``object_shards(uid, stage, shard)``: which shard holds each object's output of each stage
  ("geometry" or "render:<name>"): the rows behind "objects of this shard" and "objects
  with this render set" without reading any object's entry.
- ``shards(path, entry, bytes, objects)``: the listed shards with their checksums.
- ``failures(uid, stage, record)``: the failures still remembered (``failures.jsonl`` is
  their appended log).
- ``plans(name, key)`` and ``plan_units(name, path, uids)``: the unit plan a run left.

Every table is keyed by its natural key, so the work of one commit is a handful of B-tree
updates per object of the unit, whatever the size of the dataset.
"""

from __future__ import annotations

import json
import os
import sqlite3
from pathlib import Path
from typing import Any, Iterator

from ..errors import ShardError
from .schema import SCHEMA_V1

SCHEMA_V2 = "shapegen/2"
DB_NAME = "index.sqlite"

TABLES = """
CREATE TABLE IF NOT EXISTS meta(key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS render_sets(name TEXT PRIMARY KEY, entry TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS objects(uid TEXT PRIMARY KEY, split TEXT NOT NULL DEFAULT '',
    geometry TEXT, live INTEGER NOT NULL, entry TEXT NOT NULL) WITHOUT ROWID;
CREATE INDEX IF NOT EXISTS objects_live ON objects(live, split, uid);
CREATE TABLE IF NOT EXISTS object_shards(uid TEXT NOT NULL, stage TEXT NOT NULL,
    shard TEXT NOT NULL, PRIMARY KEY(uid, stage)) WITHOUT ROWID;
CREATE INDEX IF NOT EXISTS object_shards_shard ON object_shards(shard);
CREATE INDEX IF NOT EXISTS object_shards_stage ON object_shards(stage, uid);
CREATE TABLE IF NOT EXISTS shards(path TEXT PRIMARY KEY, entry TEXT NOT NULL,
    bytes INTEGER NOT NULL DEFAULT 0, objects INTEGER);
CREATE TABLE IF NOT EXISTS failures(uid TEXT NOT NULL, stage TEXT NOT NULL,
    record TEXT NOT NULL, PRIMARY KEY(uid, stage)) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS plans(name TEXT PRIMARY KEY, key TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS plan_units(name TEXT NOT NULL, path TEXT NOT NULL,
    uids TEXT NOT NULL, PRIMARY KEY(name, path));
"""

#: Top-level keys of the schema-1 form that live in their own tables, not in ``meta``.
TABLE_KEYS = ("objects", "shards", "renders", "failures", "plans")



def read_v1(path: Path) -> dict:
    """A schema-1 dataset's whole ``index.json`` (read-only use, or ``migrate``)."""
    try:
        index = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise ShardError(f"{path}: unreadable index ({e})") from e
    if index.get("schema") != SCHEMA_V1:
        raise ShardError(f"{path}: schema {index.get('schema')!r}, expected {SCHEMA_V1!r}")
    return index

def dumps(obj: Any) -> str:
    """The compact, key-sorted JSON every row holds (so equal records give equal text)."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=_default)


def _default(o: Any) -> Any:
    from ..fileio import json_default  # numpy scalars in summaries
    return json_default(o)


def connect_writer(path: Path) -> sqlite3.Connection:
    """The one writing connection: WAL (readers never wait for it), full sync (a committed
    unit survives a power cut), transactions opened and committed by hand."""
    try:
        conn = sqlite3.connect(path, isolation_level=None, timeout=60, check_same_thread=False)
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("PRAGMA synchronous=FULL")
        conn.executescript(TABLES)
    except sqlite3.Error as e:
        raise ShardError(f"{path}: cannot open the index database ({e})") from e
    return conn


def connect_reader(path: Path) -> sqlite3.Connection:
    """A read-only connection (one per process). A dataset on a read-only medium, where
    SQLite cannot make the WAL's shared-memory file, is opened as immutable."""
    if not path.is_file():
        raise ShardError(f"{path}: not found (is {path.parent} a shapegen dataset?)")
    uri = path.resolve().as_uri()
    try:
        conn = sqlite3.connect(f"{uri}?mode=ro", uri=True, isolation_level=None, timeout=60,
                               check_same_thread=False)
        conn.execute("SELECT 1 FROM meta LIMIT 1").fetchall()
    except sqlite3.OperationalError as e:
        if "locked" in str(e):  # a writer holds it: never read around its locks (immutable)
            raise ShardError(f"{path}: index database busy ({e})") from e
        try:
            conn = sqlite3.connect(f"{uri}?mode=ro&immutable=1", uri=True,
                                   isolation_level=None, check_same_thread=False)
            conn.execute("SELECT 1 FROM meta LIMIT 1").fetchall()
        except sqlite3.Error as e:
            raise ShardError(f"{path}: unreadable index database ({e})") from e
    except sqlite3.DatabaseError as e:
        raise ShardError(f"{path}: unreadable index database ({e})") from e
    return conn


def object_row(uid: str, entry: dict, text: str | None = None) -> tuple:
    """(uid, split, geometry, live, entry JSON) of one object's row (``text``: the entry's
    JSON where the caller has it already)."""
    live = 1 if entry.get("geometry") or entry.get("renders") else 0
    return (uid, entry.get("split") or "", entry.get("geometry") or None, live,
            dumps(entry) if text is None else text)


def object_shard_rows(uid: str, entry: dict) -> list[tuple[str, str, str]]:
    rows = [(uid, "geometry", entry["geometry"])] if entry.get("geometry") else []
    rows += [(uid, f"render:{name}", rel) for name, rel in sorted(entry.get("renders", {})
                                                                    .items()) if rel]
    return rows


UPSERT_OBJECT = ("INSERT INTO objects(uid, split, geometry, live, entry) VALUES (?, ?, ?, ?, ?) "
                 "ON CONFLICT(uid) DO UPDATE SET split = excluded.split, "
                 "geometry = excluded.geometry, live = excluded.live, entry = excluded.entry")


def write_objects(conn: sqlite3.Connection, entries: list[tuple[str, dict, str]]) -> None:
    """Insert or update the rows of (uid, entry, entry JSON) and their shard rows, inside
    the caller's transaction: three batched statements, whatever their number."""
    conn.executemany(UPSERT_OBJECT, [object_row(u, e, t) for u, e, t in entries])
    conn.executemany("DELETE FROM object_shards WHERE uid = ?", [(u,) for u, _, _ in entries])
    conn.executemany("INSERT INTO object_shards(uid, stage, shard) VALUES (?, ?, ?)",
                     [r for u, e, _ in entries for r in object_shard_rows(u, e)])


def shard_row(entry: dict) -> tuple:
    return entry["path"], dumps(entry), int(entry.get("bytes") or 0), entry.get("objects")


def import_v1(conn: sqlite3.Connection, index: dict) -> None:
    """Fill an empty database with a schema-1 ``index.json``'s records (one transaction)."""
    conn.execute("BEGIN")
    for k, v in index.items():
        if k not in TABLE_KEYS and k != "schema":
            conn.execute("INSERT OR REPLACE INTO meta VALUES (?, ?)", (k, dumps(v)))
    conn.execute("INSERT OR REPLACE INTO meta VALUES ('schema', ?)", (dumps(SCHEMA_V2),))
    conn.executemany("INSERT OR REPLACE INTO render_sets VALUES (?, ?)",
                     [(n, dumps(e)) for n, e in index.get("renders", {}).items()])
    objects = index.get("objects", {})
    conn.executemany("INSERT OR REPLACE INTO objects(uid, split, geometry, live, entry) "
                     "VALUES (?, ?, ?, ?, ?)", [object_row(u, e) for u, e in objects.items()])
    conn.executemany("INSERT OR REPLACE INTO object_shards VALUES (?, ?, ?)",
                     [r for u, e in objects.items() for r in object_shard_rows(u, e)])
    conn.executemany("INSERT OR REPLACE INTO shards VALUES (?, ?, ?, ?)",
                     [shard_row(s) for s in index.get("shards", [])])
    conn.executemany("INSERT OR REPLACE INTO failures VALUES (?, ?, ?)",
                     [(u, st, dumps(f)) for u, fs in index.get("failures", {}).items()
                      for st, f in fs.items()])
    for name, plan in index.get("plans", {}).items():
        conn.execute("INSERT OR REPLACE INTO plans VALUES (?, ?)", (name, plan["key"]))
        conn.executemany("INSERT OR REPLACE INTO plan_units VALUES (?, ?, ?)",
                         [(name, u["path"], dumps(list(u["uids"]))) for u in plan["units"]])
    conn.execute("COMMIT")


def memory_copy(index: dict) -> sqlite3.Connection:
    """An in-memory database holding a schema-1 index (how a schema-1 dataset is read,
    read-only, as it is)."""
    conn = sqlite3.connect(":memory:", isolation_level=None, check_same_thread=False)
    conn.executescript(TABLES)
    import_v1(conn, index)
    return conn


# --------------------------------------------------------------------------- queries
def read_meta(conn: sqlite3.Connection) -> dict:
    return {k: json.loads(v) for k, v in conn.execute("SELECT key, value FROM meta")}


def read_render_sets(conn: sqlite3.Connection) -> dict[str, dict]:
    return {n: json.loads(e) for n, e in
            conn.execute("SELECT name, entry FROM render_sets ORDER BY name")}


def read_failures(conn: sqlite3.Connection) -> dict[str, dict[str, dict]]:
    out: dict[str, dict[str, dict]] = {}
    for uid, stage, rec in conn.execute("SELECT uid, stage, record FROM failures "
                                        "ORDER BY uid, stage"):
        out.setdefault(uid, {})[stage] = json.loads(rec)
    return out


def read_plans(conn: sqlite3.Connection) -> dict[str, dict]:
    plans = {n: {"key": k, "units": []} for n, k in
             conn.execute("SELECT name, key FROM plans ORDER BY name")}
    for name, path, uids in conn.execute("SELECT name, path, uids FROM plan_units "
                                         "ORDER BY name, path"):
        if name in plans:
            plans[name]["units"].append({"path": path, "uids": json.loads(uids)})
    return plans


def iter_shards(conn: sqlite3.Connection) -> Iterator[dict]:
    for (e,) in conn.execute("SELECT entry FROM shards ORDER BY path"):
        yield json.loads(e)


def iter_objects(conn: sqlite3.Connection) -> Iterator[tuple[str, dict]]:
    for uid, e in conn.execute("SELECT uid, entry FROM objects ORDER BY uid"):
        yield uid, json.loads(e)


def dump(conn: sqlite3.Connection) -> dict:
    """The whole index in the schema-1 ``index.json`` form (``schema`` says 2)."""
    out = read_meta(conn)
    out["schema"] = SCHEMA_V2
    out["renders"] = read_render_sets(conn)
    out["objects"] = dict(iter_objects(conn))
    out["shards"] = list(iter_shards(conn))
    out["failures"] = read_failures(conn)
    out["plans"] = read_plans(conn)
    return out


def write_dump(conn: sqlite3.Connection, fp) -> None:
    """:func:`dump` as one JSON object on ``fp``, written object by object (a 1M-object
    index never sits in memory whole); equal to ``json.dump(dump(conn), fp,
    sort_keys=True)`` parsed."""
    head = read_meta(conn)
    head["schema"] = SCHEMA_V2
    head["renders"] = read_render_sets(conn)
    head["failures"] = read_failures(conn)
    head["plans"] = read_plans(conn)
    fp.write(json.dumps(head, sort_keys=True)[:-1])
    fp.write(', "objects": {')
    for i, (uid, e) in enumerate(conn.execute("SELECT uid, entry FROM objects ORDER BY uid")):
        fp.write(("" if i == 0 else ", ") + json.dumps(uid) + ": " + e)
    fp.write('}, "shards": [')
    for i, (e,) in enumerate(conn.execute("SELECT entry FROM shards ORDER BY path")):
        fp.write(("" if i == 0 else ", ") + e)
    fp.write("]}\n")


def fsync_dir(path: Path) -> None:
    """Make a rename in ``path`` durable."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


__all__ = ["SCHEMA_V2", "DB_NAME", "connect_writer", "connect_reader", "import_v1",
           "memory_copy", "dump", "write_dump", "dumps", "write_objects"]
