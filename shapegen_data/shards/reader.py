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
from collections import OrderedDict
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from ..errors import ShardError
from .schema import INDEX, RENDER_LIGHTS, SCHEMA, object_group

#: Raw chunk cache per file: a few views' worth (HDF5's default is 1 MiB).
CHUNK_CACHE_BYTES = 16 << 20
MAX_OPEN_FILES = 64


def read_index(out: str | Path) -> dict:
    """The parsed index.json of dataset ``out``; ShardError naming the file if unreadable."""
    path = Path(out) / INDEX
    try:
        index = json.loads(path.read_text())
    except FileNotFoundError as e:
        raise ShardError(f"{path}: not found (is {out} a shapegen dataset?)") from e
    except (OSError, ValueError) as e:
        raise ShardError(f"{path}: unreadable index ({e})") from e
    if index.get("schema") != SCHEMA:
        raise ShardError(f"{path}: schema {index.get('schema')!r}, expected {SCHEMA!r}")
    return index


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


class Dataset:
    """A shapegen dataset on disk, read through ``index.json``."""

    def __init__(self, out: str | Path):
        self.root = Path(out)
        self.index = read_index(self.root)
        self.objects: dict[str, dict] = self.index.get("objects", {})
        self._files: OrderedDict[str, h5py.File] = OrderedDict()
        self._pid = os.getpid()

    # ----------------------------------------------------------------- metadata
    @property
    def uids(self) -> list[str]:
        """Every object with geometry or renders, sorted (objects that failed every stage are
        in index.json and failures.jsonl, not here)."""
        return sorted(u for u, o in self.objects.items()
                      if o.get("geometry") or o.get("renders"))

    @property
    def scenes(self) -> list[str]:
        """Names of the render sets."""
        return sorted(self.index.get("renders", {}))

    def info(self, uid: str) -> dict:
        """The object's index entry (dataset, category, split, shard paths)."""
        try:
            return self.objects[uid]
        except KeyError:
            raise KeyError(f"{uid}: no such object in {self.root / INDEX}") from None

    def subset(self, name: str) -> list[str]:
        """uids of split ``name`` ('train', 'val', 'test', or 'all')."""
        if name == "all":
            return self.uids
        return [u for u in self.uids if self.objects[u].get("split") == name]

    def num_views(self, uid: str, scene: str) -> int:
        return int(self._render_group(uid, scene)["rgb"].shape[0])

    # ----------------------------------------------------------------- files
    def _file(self, rel: str) -> h5py.File:
        if os.getpid() != self._pid:  # inherited across a fork: never reuse those handles
            self._files = OrderedDict()
            self._pid = os.getpid()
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
            _, old = self._files.popitem(last=False)
            old.close()
        return f

    def _group(self, rel: str | None, uid: str, what: str) -> h5py.Group:
        if not rel:
            raise KeyError(f"{uid}: no {what} in {self.root / INDEX}")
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

    def close(self) -> None:
        for f in self._files.values():
            if f.id.valid:
                f.close()
        self._files.clear()

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_files"] = OrderedDict()  # each process opens its own handles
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
        """Every array of one object's render group (all views) plus ``"attrs"``."""
        g = self._render_group(uid, scene)
        out: dict[str, Any] = {k: g[k][()] for k in g.keys()}
        out["attrs"] = _attrs(g)
        return out

    def view(self, uid: str, scene: str, i: int) -> dict[str, np.ndarray]:
        """One view: rgb (H,W,3) uint8, depth (H,W) f32, normal (H,W,3), mask (H,W) bool,
        K (3,3) f32, world_to_camera (4,4) f32, azimuth, elevation (degrees), and the light
        record where the set has one: light_on (2,), light_position (2,3) camera frame,
        light_power (2,) W, light_temperature (2,) K, light_size (2,)."""
        g = self._render_group(uid, scene)
        n = g["rgb"].shape[0]
        if not -n <= i < n:
            raise IndexError(f"{uid}/{scene}: view {i} out of range (0..{n - 1})")
        i = i % n
        out = {k: g[k][i] for k in ("rgb", "depth", "normal", "mask", "world_to_camera",
                                     "azimuth", "elevation")}
        out["K"] = g["K"][()]
        out["object_rotation"] = g["object_rotation"][()]
        if "albedo" in g:
            out["albedo"] = g["albedo"][i]
        for k in RENDER_LIGHTS:  # the lamps that were on (slot 0 area, 1 point)
            if k in g:
                out[k] = g[k][i]
        return out

    def sdf(self, uid: str, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """n SDF samples drawn at random (without replacement where there are enough):
        points (n, 3) f32 in the normalized object frame, values (n,) f32, negative inside."""
        g = self._geometry_group(uid)
        pts, vals = g["sdf_points"], g["sdf_values"]
        total = pts.shape[0]
        if total == 0:
            raise ShardError(f"{uid}: no SDF samples")
        idx = rng.choice(total, size=n, replace=n > total)
        # One contiguous read of each array beats h5py's point selection by far.
        return pts[()][idx], vals[()][idx]


def open_dataset(out: str | Path) -> Dataset:
    """Open the dataset at ``out`` (reads index.json; shards open lazily, per process)."""
    return Dataset(out)


__all__ = ["open_dataset", "Dataset", "read_index"]
