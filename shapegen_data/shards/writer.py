"""Write shards: one HDF5 file per work unit, written under a temporary name and renamed
into place when complete, so a shard on disk under its final name is always whole.

Views are chunked one per chunk (reading one view reads about one view's bytes) and
compressed with gzip (shuffled), which every HDF5 reader decodes, where that saves at least
two thirds of the bytes (depth, normals and masks keep under a fifth, RGB over a plain
background about as little); other per-view arrays (RGB over photographs keeps half to
four fifths) are stored raw: inflating a chunk costs a reader about 5 ms per MB it yields,
more than reading the bytes it saved from a disk; float point arrays are
stored contiguous and uncompressed, so a training sample reads them in one go. A render
group also holds its per-view metadata (poses, angles, lights, K) gathered in one compound
dataset, ``view_meta``, beside the separate datasets the schema names. Files carry
no timestamps, so the same objects give byte-identical shards.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import socket
import zlib
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from ..errors import ShardError
from ..fileio import file_sha256
from .schema import (SHARD_SCHEMA, VIEW_META, VIEW_META_PER_OBJECT, VIEW_META_PER_VIEW,
                     object_group)

COMPRESSION = "gzip"
COMPRESSION_LEVEL = 3
#: Free space kept in reserve beyond an object's uncompressed size before writing it. HDF5
#: does not report a full disk as an error it can recover from (it fails on close, or
#: crashes), so the writer refuses to start an object that might not fit.
RESERVE_BYTES = 64 << 20
#: A per-view array is compressed when gzip keeps at most this share of its first view.
GZIP_KEEPS_AT_MOST = 1 / 3


def _attr_value(v: Any) -> Any:
    if isinstance(v, (dict, list, tuple)) and not (
            isinstance(v, (list, tuple)) and v and all(isinstance(x, (int, float)) for x in v)):
        return json.dumps(v, sort_keys=True)
    if v is None:
        return ""
    return v


def _layout(arr: np.ndarray, per_view: bool) -> dict:
    """h5py storage options: per-view arrays in chunks of one view, gzip-compressed where
    that pays (_compresses: depth and masks compress well); float point arrays contiguous and uncompressed, since
    random floats hardly compress and training reads them whole (``Dataset.sdf``)."""
    if arr.ndim == 0 or arr.size == 0:
        return {}
    if per_view and arr.ndim >= 3:
        if not _compresses(arr[0]):
            return dict(chunks=(1,) + arr.shape[1:])
        return dict(chunks=(1,) + arr.shape[1:], compression=COMPRESSION,
                    compression_opts=COMPRESSION_LEVEL, shuffle=arr.dtype.itemsize > 1)
    if arr.dtype.kind == "f":
        return {}
    # Integer and boolean arrays (faces, occupancy): chunks of about 256 KiB, compressed.
    row = max(1, int(np.prod(arr.shape[1:])) * arr.dtype.itemsize)
    rows = max(1, min(arr.shape[0], (256 << 10) // row))
    return dict(chunks=(rows,) + arr.shape[1:], compression=COMPRESSION,
                compression_opts=COMPRESSION_LEVEL, shuffle=arr.dtype.itemsize > 1)


def _compresses(view: np.ndarray) -> bool:
    """Whether gzip (after HDF5's byte shuffle) keeps at most GZIP_KEEPS_AT_MOST of one
    view's bytes: the same answer for the same pixels, so shards stay byte-identical."""
    raw = np.ascontiguousarray(view).view(np.uint8).reshape(-1, view.dtype.itemsize)
    packed = zlib.compress(np.ascontiguousarray(raw.T).tobytes(), COMPRESSION_LEVEL)
    return len(packed) <= GZIP_KEEPS_AT_MOST * raw.size


def view_meta(arrays: dict[str, np.ndarray]) -> np.ndarray | None:
    """The render group's per-view metadata as one (V,) compound array (schema.VIEW_META):
    a field per per-view array present (its row shape and dtype) and K and object_rotation
    repeated in every row; None when the arrays hold no ``world_to_camera``."""
    if "world_to_camera" not in arrays:
        return None
    n = len(arrays["world_to_camera"])
    fields, values = [], {}
    for name in VIEW_META_PER_VIEW + VIEW_META_PER_OBJECT:
        if name not in arrays:
            continue
        a = np.asarray(arrays[name])
        if name in VIEW_META_PER_OBJECT:
            a = np.broadcast_to(a, (n,) + a.shape)
        elif len(a) != n:
            return None  # not one row per view: leave the separate datasets alone
        fields.append((name, a.dtype, a.shape[1:]))
        values[name] = a
    out = np.zeros(n, dtype=np.dtype(fields))
    for name, a in values.items():
        out[name] = a
    return out


def temp_name(name: str) -> str:
    """Temporary name of a file being written: hidden, with this host and process in it, so
    a cleanup removes only what a dead process on this host left."""
    return f".{name}.tmp-{socket.gethostname()}-{os.getpid()}"


class ShardWriter:
    """Append objects to a shard; ``close()`` renames it into place and returns its entry.

    >>> with ShardWriter(out / "geometry/shard-00000.h5", kind="geometry", key=k) as w:
    ...     w.add(uid, arrays, attrs)
    """

    def __init__(self, path: str | Path, *, kind: str, key: str, scene: str | None = None,
                 per_view: bool = False):
        self.path = Path(path)
        self.tmp = self.path.with_name(temp_name(self.path.name))
        self.kind, self.key, self.scene, self.per_view = kind, key, scene, per_view
        self.uids: list[str] = []
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self.file = h5py.File(self.tmp, "w", libver=("earliest", "v110"),
                                  track_order=False)
        except OSError as e:
            raise ShardError(f"{self.tmp}: cannot create shard ({e})") from e
        self.file.attrs["schema"] = SHARD_SCHEMA
        self.file.attrs["kind"] = kind
        self.file.attrs["key"] = key
        if scene is not None:
            self.file.attrs["scene"] = scene
        self.file.create_group("objects")

    def _check_space(self, uid: str, arrays: dict[str, np.ndarray]) -> None:
        need = sum(np.asarray(a).nbytes for a in arrays.values()) + RESERVE_BYTES
        free = shutil.disk_usage(self.tmp.parent).free
        if free < need:
            self.abort()
            raise ShardError(f"{self.path}: disk full ({free / 1e6:.0f} MB free, object {uid} "
                             f"needs up to {need / 1e6:.0f} MB); finished shards are intact")

    def add(self, uid: str, arrays: dict[str, np.ndarray], attrs: dict[str, Any]) -> None:
        self._check_space(uid, arrays)
        try:
            g = self.file.create_group(object_group(uid))
            for name in sorted(arrays):
                arr = np.ascontiguousarray(arrays[name])
                g.create_dataset(name, data=arr, track_times=False,
                                 **_layout(arr, self.per_view))
            meta = view_meta(arrays) if self.per_view and VIEW_META not in arrays else None
            if meta is not None:  # one small object a reader reads instead of ten
                g.create_dataset(VIEW_META, data=meta, track_times=False)
            for k in sorted(attrs):
                g.attrs[k] = _attr_value(attrs[k])
        except (OSError, RuntimeError) as e:
            self.abort()
            if getattr(e, "errno", None) == errno.ENOSPC or "No space" in str(e):
                raise ShardError(f"{self.path}: disk full while writing object {uid}; "
                                 f"finished shards are intact") from e
            raise ShardError(f"{self.path}: cannot write object {uid} ({e})") from e
        self.uids.append(uid)

    def close(self) -> dict:
        """Finish the file, fsync, rename into place; -> the index entry of the shard."""
        try:
            self.file.attrs["uids"] = json.dumps(self.uids)
            self.file.close()
            with open(self.tmp, "rb") as f:
                os.fsync(f.fileno())
            os.replace(self.tmp, self.path)
        except (OSError, RuntimeError) as e:
            self.abort()
            if getattr(e, "errno", None) == errno.ENOSPC or "No space" in str(e):
                raise ShardError(f"{self.path}: disk full; finished shards are intact") from e
            raise ShardError(f"{self.path}: cannot finish shard ({e})") from e
        return {"sha256": file_sha256(self.path), "bytes": self.path.stat().st_size,
                "objects": len(self.uids)}

    def abort(self) -> None:
        try:
            if self.file.id.valid:
                self.file.close()
        except Exception:  # noqa: BLE001 - best effort cleanup on an error path
            pass
        self.tmp.unlink(missing_ok=True)

    def __enter__(self) -> "ShardWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort()

