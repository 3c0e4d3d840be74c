"""Read a dataset through its index (never by globbing).

>>> ds = open_dataset(OUT)
>>> v = ds.view(ds.uids[0], "lrbg", 3)       # one view: rgb, depth, normal, mask, K, world_to_camera
>>> p, d = ds.sdf(ds.uids[0], 2048, np.random.default_rng(0))

Files are opened lazily, per process: a Dataset can be pickled and handed to DataLoader
worker processes, each of which opens its own handles on first use (h5py handles survive
neither fork nor pickling).
"""

from __future__ import annotations

import json
import os
import sqlite3
import zlib
from collections import OrderedDict
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Iterator

import h5py
import numpy as np

from ..errors import InputError, ShardError
from ..geometry.sampling import SDF_ORDER_ATTR, SDF_ORDER_SHUFFLED
from . import db
from .schema import (INDEX, INDEX_V1, RENDER_IMAGES, VIEW_META,
                     VIEW_META_PER_OBJECT, VIEW_META_PER_VIEW, object_group)

#: Raw chunk cache per file: a few views' worth (HDF5's default is 1 MiB).
CHUNK_CACHE_BYTES = 16 << 20
MAX_OPEN_FILES = 64


def _connect(root: Path) -> sqlite3.Connection:
    """A read-only connection to ``root``'s index: the database, or a schema-1 index.json
    copied into memory (such datasets open read-only as they are)."""
    if (root / INDEX).is_file():
        return db.connect_reader(root / INDEX)
    v1 = root / INDEX_V1
    if v1.is_file():
        return db.memory_copy(db.read_v1(v1))
    raise ShardError(f"{root / INDEX}: not found (is {root} a shapegen dataset?)")


def is_dataset(out: str | Path) -> bool:
    """Whether ``out`` holds a shapegen index (schema 2, or schema 1 read as it is)."""
    return (Path(out) / INDEX).is_file() or (Path(out) / INDEX_V1).is_file()


def require_dataset(out: str | Path) -> None:
    """InputError naming the folder unless ``out`` holds a shapegen index."""
    if not is_dataset(out):
        raise InputError(f"{out}: not a shapegen dataset (no {INDEX})")


def index_path(out: str | Path) -> Path:
    """The index file of dataset ``out`` (for messages): index.sqlite, or a schema-1
    dataset's index.json."""
    out = Path(out)
    return out / INDEX_V1 if not (out / INDEX).is_file() and (out / INDEX_V1).is_file() \
        else out / INDEX


def read_index(out: str | Path) -> dict:
    """The whole index of dataset ``out`` in the schema-1 ``index.json`` form (objects,
    shards, renders, failures, plans, config, ...); ShardError naming the file if unreadable.
    Reads every row: for people and scripts, not for a training loop."""
    conn = _connect(Path(out))
    try:
        return db.dump(conn)
    except sqlite3.Error as e:
        raise ShardError(f"{index_path(out)}: unreadable index ({e})") from e
    finally:
        conn.close()


def _attrs(obj: h5py.HLObject) -> dict[str, Any]:
    out = {}
    for k, v in obj.attrs.items():
        if isinstance(v, bytes):
            v = v.decode()
        if isinstance(v, str) and v[:1] in "[{":
            try:
                v = json.loads(v)
            except ValueError:
                pass
        elif isinstance(v, np.ndarray):
            v = v.copy()
        elif isinstance(v, np.generic):
            v = v.item()
        out[k] = v
    return out


#: Object entries a reader keeps (a DataLoader worker asks for the same few objects often).
ENTRY_CACHE = 4096
#: Render groups whose metadata and dataset handles a reader keeps (a few KB each).
RENDER_CACHE = 4096
#: Geometry groups whose SDF datasets (handles, length, order, file offsets) a reader keeps.
SDF_CACHE = 4096


class _SdfArrays:
    """One object's ``sdf_points`` (N, 3) and ``sdf_values`` (N,) in an open shard: the
    dataset handles, N, whether the rows are stored in uniformly random order (the group's
    ``sdf_order`` attribute), and, where HDF5 keeps a dataset as one plain run of
    native-order bytes (contiguous, unfiltered: how the writer stores float arrays), the
    file descriptor and byte offset that let a row window be read with ``os.preadv``
    straight into the caller's array, without HDF5's per-call selection overhead."""

    __slots__ = ("group", "points", "values", "total", "shuffled", "fd", "raw")

    def __init__(self, group: h5py.Group):
        self.group = group
        self.points, self.values = group["sdf_points"], group["sdf_values"]
        self.total = int(self.points.shape[0])
        if self.values.shape[0] != self.total or self.points.shape[1:] != (3,):
            raise ShardError(f"{group.file.filename}: {group.name} sdf_points "
                             f"{self.points.shape} and sdf_values {self.values.shape} differ")
        order = group.attrs.get(SDF_ORDER_ATTR)
        if isinstance(order, bytes):
            order = order.decode()
        self.shuffled = order == SDF_ORDER_SHUFFLED
        self.fd = _vfd(group.file)
        self.raw = tuple(_raw_offset(d) if self.fd is not None else None
                         for d in (self.points, self.values))

    def _pieces(self, start: int, n: int) -> list[tuple[int, int, int]]:
        """The window's contiguous pieces (out_lo, out_hi, first stored row): one, or two
        where it wraps past row N - 1."""
        first = min(n, self.total - start)
        return [(lo, hi, src) for lo, hi, src in ((0, first, start), (first, n, 0)) if hi > lo]

    def read(self, start: int, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Rows start, start + 1, ... (mod N), n <= N of them: points (n, 3) f32, values
        (n,) f32; at most two contiguous reads per array (the window may wrap). The disk was
        asked for them by ``prefetch`` when the draw was made (``Dataset.sdf_draw``)."""
        out = []
        for d, raw in zip((self.points, self.values), self.raw):
            a = np.empty((n,) + d.shape[1:], dtype=np.float32)
            for lo, hi, src in self._pieces(start, n):
                if raw is None:
                    d.read_direct(a, np.s_[src:src + hi - lo], np.s_[lo:hi])
                else:
                    self._pread(a[lo:hi], raw + src * a.strides[0])
            out.append(a)
        return out[0], out[1]

    def prefetch(self, start: int, n: int) -> None:
        """Ask the disk for the window's pieces at once (it reads them side by side)."""
        for d, raw in zip((self.points, self.values), self.raw):
            if raw is not None:
                row = d.dtype.itemsize * int(np.prod(d.shape[1:], dtype=np.int64))
                for lo, hi, src in self._pieces(start, n):
                    os.posix_fadvise(self.fd, raw + src * row, (hi - lo) * row,
                                     os.POSIX_FADV_WILLNEED)

    def _pread(self, a: np.ndarray, offset: int) -> None:
        got = os.preadv(self.fd, [memoryview(a).cast("B")], offset)
        if got != a.nbytes:
            raise ShardError(f"{self.group.file.filename}: {self.group.name} SDF samples end "
                             f"early (read {got} of {a.nbytes} bytes at {offset}): truncated?")


def _vfd(f: h5py.File) -> int | None:
    """The OS file descriptor HDF5 reads ``f`` through (its default sec2 driver), else None."""
    if f.driver != "sec2":
        return None
    try:
        fd = f.id.get_vfd_handle()
    except Exception:  # a driver without one: read through HDF5
        return None
    return fd if isinstance(fd, int) and fd >= 0 else None


def _raw_offset(d: h5py.Dataset) -> int | None:
    """Byte offset in its file of ``d``'s data where it is one plain run of native float32
    (contiguous, no filters, no external storage), else None (then HDF5 reads it)."""
    if d.chunks is not None or d.compression is not None or d.external \
            or d.dtype != np.dtype("=f4"):
        return None
    off = d.id.get_offset()
    if off is None or d.id.get_storage_size() != d.size * 4:
        return None
    return int(off)


#: HDF5's filter ids (H5Z_FILTER_DEFLATE, H5Z_FILTER_SHUFFLE): the writer's pipeline, which
#: the reader decodes itself; a dataset with any other filter is read through HDF5.
_DEFLATE, _SHUFFLE = 1, 2
#: The pipelines decoded here, in HDF5's order (shuffle before deflate, as h5py writes them).
_PIPELINES = ((), (_DEFLATE,), (_SHUFFLE,), (_SHUFFLE, _DEFLATE))

try:  # libdeflate inflates a view's chunks 2-4x faster than zlib (the same bytes out)
    import deflate as _libdeflate
except ImportError:  # an environment without it (a bare GPU node): zlib, slower
    _libdeflate = None


def _inflate(data: bytes, size: int) -> bytes:
    """The zlib stream ``data`` inflated; ``size``: the bytes it must yield."""
    if _libdeflate is not None:
        return _libdeflate.zlib_decompress(data, size)
    return zlib.decompress(data, bufsize=size)


class _Where:
    """'file: dataset view i', formatted only when an error message asks for it."""

    __slots__ = ("dset", "i")

    def __init__(self, dset: h5py.Dataset, i: int):
        self.dset, self.i = dset, i

    def __str__(self) -> str:
        return f"{self.dset.file.filename}: {self.dset.name} view {self.i}"

    def __format__(self, spec: str) -> str:
        return format(str(self), spec)


class _ViewChunks:
    """Reads view i of a dataset stored one view per chunk straight from the file: the
    chunk's place from HDF5's chunk index (kept per view), its bytes with ``os.pread``, gzip
    undone with libdeflate (zlib without it) and the byte shuffle with numpy. HDF5's own read
    of a chunk costs a selection, its zlib inflate and copies (about twice libdeflate's
    inflate for the normals, ten times for a mask); ``prefetch`` lets the disk fetch a view's
    chunks at once."""

    __slots__ = ("dset", "fd", "filters", "shape", "dtype", "places")

    def __init__(self, dset: h5py.Dataset, fd: int, filters: tuple[int, ...]):
        self.dset, self.fd, self.filters = dset, fd, filters
        self.shape, self.dtype = dset.shape[1:], dset.dtype
        self.places: dict[int, tuple[int, int, int] | None] = {}

    @classmethod
    def of(cls, dset: h5py.Dataset, fd: int | None) -> "_ViewChunks | None":
        """The direct reader of ``dset``, or None where HDF5 must read it (not one view per
        chunk, another filter, a foreign byte order, no file descriptor)."""
        if fd is None or dset.chunks != (1,) + dset.shape[1:] or dset.external \
                or not dset.dtype.isnative or dset.dtype.kind not in "biuf":
            return None
        plist = dset.id.get_create_plist()
        filters = tuple(plist.get_filter(k)[0] for k in range(plist.get_nfilters()))
        if filters not in _PIPELINES:
            return None
        return cls(dset, fd, filters)

    def place(self, i: int) -> tuple[int, int, int] | None:
        """(byte offset, stored bytes, filter mask) of view i's chunk; None if unwritten."""
        if i not in self.places:
            info = self.dset.id.get_chunk_info_by_coord((i,) + (0,) * len(self.shape))
            self.places[i] = None if info.byte_offset is None else (
                int(info.byte_offset), int(info.size), int(info.filter_mask))
        return self.places[i]

    def prefetch(self, i: int) -> None:
        where = self.place(i)
        if where is not None:
            os.posix_fadvise(self.fd, where[0], where[1], os.POSIX_FADV_WILLNEED)

    def read(self, i: int) -> np.ndarray:
        where = self.place(i)
        if where is None:  # never written: HDF5 gives the fill value
            return self.dset[i]
        offset, size, skipped = where
        name = _Where(self.dset, i)  # named only for an error (h5py's .file costs ~50 us)
        want = int(np.prod(self.shape)) * self.dtype.itemsize
        active = [f for k, f in enumerate(self.filters) if not skipped >> k & 1]
        if not active and size == want:  # stored raw: straight into the caller's array
            out = np.empty(self.shape, self.dtype)
            got = os.preadv(self.fd, [memoryview(out.reshape(-1).view(np.uint8))], offset)
            if got != size:
                raise ShardError(f"{name}: chunk ends early (read {got} of {size} bytes at "
                                 f"{offset}): truncated?")
            return out
        data = os.pread(self.fd, size, offset)
        if len(data) != size:
            raise ShardError(f"{name}: chunk ends early (read {len(data)} of {size} bytes at "
                             f"{offset}): truncated?")
        # the pipeline runs in order when writing; undo it backwards, skipping the filters
        # HDF5 left out for this chunk (a bit per filter in the mask)
        out = None
        for k in reversed(range(len(self.filters))):
            if skipped >> k & 1:
                continue
            if self.filters[k] == _DEFLATE:
                try:
                    data = _inflate(data, want)
                except Exception as e:  # zlib.error, deflate.DeflateError
                    raise ShardError(f"{name}: corrupt gzip chunk ({e})") from None
            elif len(data) == want:  # shuffle: byte j of every element, then byte j + 1
                item = self.dtype.itemsize
                planes = np.frombuffer(data, np.uint8).reshape(item, -1)
                out = np.empty(self.shape, self.dtype)
                rows = out.reshape(-1).view(np.uint8).reshape(-1, item)
                for j in range(item):  # a plane at a time: far faster than one transpose
                    rows[:, j] = planes[j]
        if len(data) != want:
            raise ShardError(f"{name}: chunk decodes to {len(data)} bytes, not {want}")
        if out is None:
            out = np.frombuffer(data, self.dtype).reshape(self.shape).copy()
        return out


class _RenderObject:
    """One object's render group in an open shard: its per-view metadata read once (the
    compound ``view_meta`` in one read; a shard written before it, from its separate
    datasets), and its image datasets opened as asked for."""

    __slots__ = ("group", "meta", "shared", "views", "images", "_datasets", "_direct", "_fd")

    def __init__(self, group: h5py.Group):
        self.group = group
        self._datasets: dict[str, h5py.Dataset] = {}
        self._direct: dict[str, _ViewChunks | None] = {}
        self._fd = _vfd(group.file)
        names = set(group.keys())
        self.images = tuple(k for k in RENDER_IMAGES if k in names)
        if VIEW_META in names:
            packed = group[VIEW_META][()]
            fields = packed.dtype.names
            self.meta = {k: np.ascontiguousarray(packed[k]) for k in VIEW_META_PER_VIEW
                         if k in fields}
            self.shared = {k: np.array(packed[k][0]) for k in VIEW_META_PER_OBJECT
                           if k in fields}
            self.views = len(packed)
        else:  # written before view_meta: the same arrays from their own datasets
            self.meta = {k: group[k][()] for k in VIEW_META_PER_VIEW if k in names}
            self.shared = {k: group[k][()] for k in VIEW_META_PER_OBJECT if k in names}
            self.views = int(self.dataset("rgb").shape[0])

    def direct(self, name: str) -> "_ViewChunks | None":
        """The direct chunk reader of image dataset ``name`` (None: read through HDF5)."""
        if name not in self._direct:
            self._direct[name] = _ViewChunks.of(self.dataset(name), self._fd)
        return self._direct[name]

    def read_views(self, i: int, fields: tuple[str, ...]) -> dict[str, np.ndarray]:
        """View i of each image dataset in ``fields``: the disk is asked for all their
        chunks first, so its reads overlap instead of following one another."""
        direct = {k: self.direct(k) for k in fields}
        for r in direct.values():
            if r is not None:
                r.prefetch(i)
        return {k: self.dataset(k)[i] if r is None else r.read(i) for k, r in direct.items()}

    def dataset(self, name: str) -> h5py.Dataset:
        d = self._datasets.get(name)
        if d is None:
            try:
                d = self._datasets[name] = self.group[name]
            except KeyError:
                raise KeyError(f"{self.group.file.filename}: {self.group.name} has no "
                               f"dataset '{name}'") from None
        return d


class Objects(Mapping):
    """uid -> index entry of every object (those that failed every stage included), read
    row by row from the index: ``len`` and ``in`` are one query, iteration streams."""

    def __init__(self, ds: "Dataset"):
        self._ds = ds

    def __getitem__(self, uid: str) -> dict:
        entry = self._ds._entry(uid)
        if entry is None:
            raise KeyError(uid)
        return entry

    def __contains__(self, uid: object) -> bool:
        return isinstance(uid, str) and self._ds._entry(uid) is not None

    def __iter__(self) -> Iterator[str]:
        for (uid,) in self._ds._query("SELECT uid FROM objects ORDER BY uid"):
            yield uid

    def __len__(self) -> int:
        return int(self._ds._query("SELECT COUNT(*) FROM objects")[0][0])

    def items(self) -> Iterator[tuple[str, dict]]:  # type: ignore[override]
        """(uid, entry) of every object, by uid, one row at a time."""
        for uid, e in self._ds._cursor("SELECT uid, entry FROM objects ORDER BY uid"):
            yield uid, json.loads(e)

    def values(self) -> Iterator[dict]:  # type: ignore[override]
        for _, e in self.items():
            yield e


class Dataset:
    """A shapegen dataset on disk, read through its index (``index.sqlite``; a schema-1
    dataset's ``index.json`` is read as it is).

    Opening reads nothing but the index's small top-level records; each process (every
    DataLoader worker) opens its own read-only connection on first use and reads only the
    rows it asks for, so readers work while a build writes (they see its committed units).
    """

    def __init__(self, out: str | Path):
        self.root = Path(out)
        self._pid = os.getpid()
        self._conn: sqlite3.Connection | None = None
        self._files: OrderedDict[str, h5py.File] = OrderedDict()
        self._entries: OrderedDict[str, dict] = OrderedDict()
        self._renders: OrderedDict[tuple[str, str], _RenderObject] = OrderedDict()
        self._sdfs: OrderedDict[tuple[str, str], _SdfArrays] = OrderedDict()
        self._uids: list[str] | None = None
        try:
            meta = db.read_meta(self._connection())
            render_sets = db.read_render_sets(self._connection())
        except sqlite3.Error as e:
            raise ShardError(f"{index_path(self.root)}: unreadable index ({e})") from e
        self.config: dict = meta.get("config", {})
        self.meta: dict = meta   # the top-level records: config, root, source, versions, ...
        self.render_sets: dict[str, dict] = render_sets
        self.objects = Objects(self)

    # ----------------------------------------------------------------- the index
    def _connection(self) -> sqlite3.Connection:
        self._check_pid()
        if self._conn is None:
            self._conn = _connect(self.root)
        return self._conn

    def _check_pid(self) -> None:
        if os.getpid() != self._pid:  # inherited across a fork: never reuse those handles
            self._files, self._entries, self._conn = OrderedDict(), OrderedDict(), None
            self._renders, self._sdfs = OrderedDict(), OrderedDict()
            self._pid = os.getpid()

    def _cursor(self, sql: str, args: tuple = ()) -> sqlite3.Cursor:
        try:
            return self._connection().execute(sql, args)
        except sqlite3.Error as e:
            raise ShardError(f"{index_path(self.root)}: unreadable index ({e})") from e

    def _query(self, sql: str, args: tuple = ()) -> list[tuple]:
        try:
            return self._cursor(sql, args).fetchall()
        except sqlite3.Error as e:
            raise ShardError(f"{index_path(self.root)}: unreadable index ({e})") from e

    def _entry(self, uid: str) -> dict | None:
        if uid in self._entries:
            self._entries.move_to_end(uid)
            return self._entries[uid]
        rows = self._query("SELECT entry FROM objects WHERE uid = ?", (uid,))
        if not rows:  # not remembered: a build may list it by the next question
            return None
        entry = json.loads(rows[0][0])
        self._entries[uid] = entry
        while len(self._entries) > ENTRY_CACHE:
            self._entries.popitem(last=False)
        return entry

    # ----------------------------------------------------------------- metadata
    @property
    def uids(self) -> list[str]:
        """Every object with geometry or renders, sorted (objects that failed every stage are
        in the index and failures.jsonl, not here). Read once per Dataset."""
        if self._uids is None:
            self._uids = [u for (u,) in self._query(
                "SELECT uid FROM objects WHERE live = 1 ORDER BY uid")]
        return self._uids

    @property
    def scenes(self) -> list[str]:
        """Names of the render sets."""
        return sorted(self.render_sets)

    def info(self, uid: str) -> dict:
        """The object's index entry (dataset, category, split, shard paths)."""
        entry = self._entry(uid)
        if entry is None:
            raise KeyError(f"{uid}: no such object in {index_path(self.root)}")
        return entry

    def subset(self, name: str) -> list[str]:
        """uids of split ``name`` ('train', 'val', 'test', or 'all')."""
        if name == "all":
            return self.uids
        return [u for (u,) in self._query(
            "SELECT uid FROM objects WHERE live = 1 AND split = ? ORDER BY uid", (name,))]

    def select(self, subset: str = "all", renders: str | None = None,
               geometry: bool = True) -> list[str]:
        """Sorted uids of ``subset`` ('all': any split) with geometry (if ``geometry``) and
        the render set ``renders`` (if given): one indexed query, no entry parsed."""
        sql = "SELECT o.uid FROM objects o"
        args: list = []
        if renders is not None:
            sql += " JOIN object_shards r ON r.uid = o.uid AND r.stage = ?"
            args.append(f"render:{renders}")
        sql += " WHERE o.live = 1"
        if geometry:
            sql += " AND o.geometry IS NOT NULL"
        if subset != "all":
            sql += " AND o.split = ?"
            args.append(subset)
        return [u for (u,) in self._query(sql + " ORDER BY o.uid", tuple(args))]

    def count(self, stage: str | None = None) -> int:
        """Objects in the index (``stage`` None), or objects with output of ``stage``
        ("geometry" or "render:<name>")."""
        if stage is None:
            return len(self.objects)
        return int(self._query("SELECT COUNT(*) FROM object_shards WHERE stage = ?",
                               (stage,))[0][0])

    def shards(self) -> list[dict]:
        """Every listed shard's entry (path, sha256, bytes, objects, kind, ...), by path."""
        return [json.loads(e) for (e,) in self._query(
            "SELECT entry FROM shards ORDER BY path")]

    def shard_objects(self, path: str) -> list[str]:
        """uids of the objects the index places in shard ``path``, sorted."""
        return [u for (u,) in self._query(
            "SELECT uid FROM object_shards WHERE shard = ? ORDER BY uid", (path,))]

    def failures(self) -> dict[str, dict[str, dict]]:
        """uid -> stage -> failure record (error, class, attempts, ...) still remembered."""
        conn = self._connection()
        try:
            return db.read_failures(conn)
        except sqlite3.Error as e:
            raise ShardError(f"{index_path(self.root)}: unreadable index ({e})") from e

    def failures_of(self, uid: str) -> dict[str, dict]:
        """stage -> failure record of one object."""
        return {st: json.loads(r) for st, r in self._query(
            "SELECT stage, record FROM failures WHERE uid = ? ORDER BY stage", (uid,))}

    def num_views(self, uid: str, scene: str) -> int:
        return self._render_object(uid, scene).views

    # ----------------------------------------------------------------- files
    def _file(self, rel: str) -> h5py.File:
        self._check_pid()
        f = self._files.get(rel)
        if f is not None and f.id.valid:
            self._files.move_to_end(rel)
            return f
        path = self.root / rel
        try:
            f = h5py.File(path, "r", rdcc_nbytes=CHUNK_CACHE_BYTES, rdcc_nslots=1009)
        except (OSError, FileNotFoundError) as e:
            raise ShardError(f"{path}: cannot open shard ({e})") from e
        self._files[rel] = f
        while len(self._files) > MAX_OPEN_FILES:
            gone, old = self._files.popitem(last=False)
            old.close()
            for key in [k for k in self._renders if k[0] == gone]:
                del self._renders[key]  # its handles closed with the file
            for key in [k for k in self._sdfs if k[0] == gone]:
                del self._sdfs[key]
        return f

    def _group(self, rel: str | None, uid: str, what: str) -> h5py.Group:
        if not rel:
            raise KeyError(f"{uid}: no {what} in {index_path(self.root)}")
        f = self._file(rel)
        try:
            return f[object_group(uid)]
        except KeyError:
            raise ShardError(f"{self.root / rel}: object {uid} missing from the shard") from None

    def _geometry_group(self, uid: str) -> h5py.Group:
        return self._group(self.info(uid).get("geometry"), uid, "geometry")

    def _render_group(self, uid: str, scene: str) -> h5py.Group:
        return self._group(self.info(uid).get("renders", {}).get(scene), uid,
                           f"render set '{scene}'")

    def _render_object(self, uid: str, scene: str) -> _RenderObject:
        """The cached render group of ``uid`` in set ``scene`` (metadata read once per open
        shard)."""
        self._check_pid()
        rel = self.info(uid).get("renders", {}).get(scene)
        key = (rel or "", uid)
        r = self._renders.get(key)
        if r is not None and r.group.id.valid:
            self._renders.move_to_end(key)
            return r
        r = _RenderObject(self._group(rel, uid, f"render set '{scene}'"))
        self._renders[key] = r
        while len(self._renders) > RENDER_CACHE:
            self._renders.popitem(last=False)
        return r

    def _sdf_arrays(self, uid: str) -> _SdfArrays:
        """The cached SDF datasets of ``uid`` (attributes and offsets read once per open
        shard)."""
        self._check_pid()
        rel = self.info(uid).get("geometry")
        key = (rel or "", uid)
        s = self._sdfs.get(key)
        if s is not None and s.group.id.valid:
            self._sdfs.move_to_end(key)
            return s
        s = _SdfArrays(self._group(rel, uid, "geometry"))
        self._sdfs[key] = s
        while len(self._sdfs) > SDF_CACHE:
            self._sdfs.popitem(last=False)
        return s

    def close(self) -> None:
        self._renders.clear()
        self._sdfs.clear()
        for f in self._files.values():
            if f.id.valid:
                f.close()
        self._files.clear()
        if self._conn is not None and os.getpid() == self._pid:
            self._conn.close()
        self._conn = None

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        # each process opens its own handles and its own index connection
        state["_files"], state["_conn"], state["_entries"] = OrderedDict(), None, OrderedDict()
        state["_renders"], state["_sdfs"] = OrderedDict(), OrderedDict()
        state["_uids"] = None  # read again where asked for, not shipped to every worker
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._pid = os.getpid()

    def __enter__(self) -> "Dataset":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ----------------------------------------------------------------- arrays
    def geometry(self, uid: str, names: tuple[str, ...] | None = None) -> dict[str, Any]:
        """The geometry arrays of ``uid`` (all, or ``names``) plus ``"attrs"``."""
        g = self._geometry_group(uid)
        out: dict[str, Any] = {k: g[k][()] for k in (names or g.keys())}
        out["attrs"] = _attrs(g)
        return out

    def renders(self, uid: str, scene: str) -> dict[str, Any]:
        """Every array of one object's render group (all views) plus ``"attrs"`` (the
        packed ``view_meta`` left out: its fields are the separate arrays)."""
        g = self._render_group(uid, scene)
        out: dict[str, Any] = {k: g[k][()] for k in g.keys() if k != VIEW_META}
        out["attrs"] = _attrs(g)
        return out

    def view(self, uid: str, scene: str, i: int,
             fields: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        """One view: rgb (H,W,3) uint8, depth (H,W) f32, normal (H,W,3), mask (H,W) bool
        (and albedo where the set has it), K (3,3) f32, world_to_camera (4,4) f32,
        object_rotation (3,3) f32, azimuth, elevation (degrees), and the light record where
        the set has one: light_on (2,), light_position (2,3) camera frame, light_power (2,) W,
        light_temperature (2,) K, light_size (2,).

        ``fields`` names the image arrays to read (e.g. ``("rgb",)``; None: every one the set
        has); the metadata comes with every view, read once per object and open shard (one
        read of its ``view_meta``), so a view read touches the image datasets asked for and
        nothing else."""
        r = self._render_object(uid, scene)
        n = r.views
        if not -n <= i < n:
            raise IndexError(f"{uid}/{scene}: view {i} out of range (0..{n - 1})")
        i = i % n
        if fields is None:
            fields = r.images
        out = r.read_views(i, tuple(fields))
        for k, v in r.meta.items():
            out[k] = v[i].copy()  # the caller's own: the cache stays as read
        for k, v in r.shared.items():
            out[k] = v.copy()
        return out

    def sdf_draw(self, uid: str, n: int, rng: np.random.Generator) -> "SdfDraw":
        """``sdf(uid, n, rng)`` in two halves: the rows are chosen now (the same draws from
        ``rng``) and the disk asked for them; ``.read()`` returns them. A caller that reads a
        view in between (the trainer) has the SDF rows' disk reads overlap its decoding."""
        s = self._sdf_arrays(uid)
        total = s.total
        if total == 0:
            raise ShardError(f"{self.root / self.info(uid)['geometry']}: {uid} has no SDF "
                             "samples")
        if s.shuffled and n < total:
            start = int(rng.integers(total))
            s.prefetch(start, n)
            return SdfDraw(s, start, n, None)
        return SdfDraw(s, 0, n, rng.choice(total, size=n, replace=n > total))

    def sdf(self, uid: str, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """n SDF samples drawn at random (without replacement where there are enough):
        points (n, 3) f32 in the normalized object frame, values (n,) f32, negative inside.

        Samples stored in random order (the group's ``sdf_order = "shuffled"``, every
        geometry stage's output) are read as a window of n consecutive rows, wrapping at the
        end, from a uniform random offset: each draw is a uniform random n-subset, and it
        reads n rows, not N. Other groups (written before the attribute) and n >= N draw
        from all N rows, read whole (n > N: with replacement)."""
        return self.sdf_draw(uid, n, rng).read()


class SdfDraw:
    """SDF rows chosen by ``Dataset.sdf_draw``, read by ``read()`` -> (points (n, 3) f32,
    values (n,) f32): a window of n rows from ``start`` (``index`` None), or the rows
    ``index`` of the whole arrays."""

    __slots__ = ("_arrays", "_start", "_n", "_index")

    def __init__(self, arrays: _SdfArrays, start: int, n: int, index: np.ndarray | None):
        self._arrays, self._start, self._n, self._index = arrays, start, n, index

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        s = self._arrays
        if self._index is None:
            return s.read(self._start, self._n)
        # One contiguous read of each array beats h5py's point selection by far.
        return s.points[()][self._index], s.values[()][self._index]


def geometry_attributes(shard: str | Path, uids: list[str], keys: list[str]
                        ) -> list[dict[str, Any]]:
    """The attributes ``keys`` of the geometry groups of ``uids`` in the geometry shard
    ``shard``, read from the groups' attributes alone (no array is read), one dict per uid
    in order; ``mesh_faces``, where a group has no such attribute, is its stored mesh's face
    count, which is metadata too. Raises OSError or KeyError for a shard that cannot be read
    or a uid it does not hold."""
    rows = []
    with h5py.File(shard, "r") as f:
        groups = f["objects"]
        for uid in uids:
            g = groups[uid]
            row = {k: g.attrs[k] for k in keys if k in g.attrs}
            if "mesh_faces" in keys and "mesh_faces" not in row and "mesh_faces" in g:
                row["mesh_faces"] = g["mesh_faces"].shape[0]
            rows.append(row)
    return rows


def open_dataset(out: str | Path) -> Dataset:
    """Open the dataset at ``out`` (reads the index's top-level records; objects are read
    as asked for, shards open lazily, per process)."""
    return Dataset(out)


__all__ = ["open_dataset", "Dataset", "SdfDraw", "read_index", "is_dataset", "index_path",
           "require_dataset", "geometry_attributes"]
