"""Training data from a shapegen dataset (geometry shards + one render set) as torch Datasets.

Items are addressed by keys ``(object index, draw)``: every random choice of an item (its
view, its SDF points) comes from ``numpy.random.default_rng((seed, stream, draw))``, so an
item depends on its key alone, never on the worker that loads it or on what was loaded
before. :class:`ViewStream` hands out the keys of training step ``s`` from the epochs of
shuffled objects; that is what makes a resumed run continue exactly (CONTRACT: one random
view per object per epoch).

The reader (``shapegen_data.shards.open_dataset``) is opened lazily, once per process, so a
dataset can be handed to DataLoader worker processes.
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Iterator

import numpy as np
from torch.utils.data import Dataset, Sampler

from ..errors import InputError
from ..shards import open_dataset
from .frames import frame_rotation, to_frame
from .inputs import (depth_range, estimator_target, input_channels, resize_nearest, rgb_input,
                     sketch_input)

TRAIN_STREAM, VAL_STREAM, EVAL_STREAM = 0, 1, 2
TASKS = ("sdfnet", "estimator")


def open_reader(source: Any):
    """A dataset reader from a path (``open_dataset``) or a reader object (returned as is)."""
    if isinstance(source, (str, Path)):
        return open_dataset(source)
    return source


def object_table(reader) -> Mapping[str, dict]:
    """uid -> its index entry (category, split, renders, ...); for a dataset on disk a
    mapping that reads each entry from the index as asked for."""
    objects = getattr(reader, "objects", None)
    if isinstance(objects, Mapping):
        return objects
    root = getattr(reader, "root", None) or getattr(reader, "path", None)
    if root is not None:
        return open_dataset(root).objects
    return {uid: {} for uid in reader.uids}


def select_uids(reader, subset: str, renders: str | None) -> list[str]:
    """Sorted uids of ``subset`` (train/val/test/all) that have geometry and the render set
    ``renders`` (objects whose geometry or render stage failed are left out). A dataset on
    disk answers with one indexed query (no object's entry is read)."""
    select = getattr(reader, "select", None)
    if callable(select):
        return select(subset, renders, geometry=True)
    table = object_table(reader)
    out = []
    for uid in reader.uids:
        entry = table.get(uid, {})
        if entry and not entry.get("geometry"):
            continue
        if subset != "all" and entry.get("split", "train") != subset:
            continue
        if renders is not None and "renders" in entry and renders not in entry["renders"]:
            continue
        out.append(uid)
    return sorted(out)


def _takes(method, name: str) -> bool:
    """Whether a reader's method accepts keyword ``name`` (asked of its signature, never by
    catching a TypeError, which the real read may raise for reasons of its own)."""
    try:
        params = inspect.signature(method).parameters
    except (TypeError, ValueError):  # a builtin without a signature
        return False
    return name in params or any(p.kind is p.VAR_KEYWORD for p in params.values())


def geometry_arrays(reader, uid: str, names: tuple[str, ...]) -> dict[str, Any]:
    """Some of an object's geometry arrays (a reader that cannot select reads them all)."""
    if _takes(reader.geometry, "names"):
        return reader.geometry(uid, names=names)
    return reader.geometry(uid)


def view_arrays(reader, uid: str, renders: str, v: int, fields: tuple[str, ...]) -> dict:
    """View ``v`` with the image arrays ``fields`` (and its metadata); a reader that cannot
    select reads them all."""
    if _takes(reader.view, "fields"):
        return reader.view(uid, renders, v, fields=fields)
    return reader.view(uid, renders, v)


def num_views(reader, uid: str, renders: str) -> int:
    """How many views object ``uid`` has in the render set ``renders``."""
    for name in ("num_views", "n_views", "views"):
        fn = getattr(reader, name, None)
        if callable(fn):
            return int(fn(uid, renders))
    cfg = getattr(reader, "config", None)
    if cfg is None:
        root = getattr(reader, "root", None) or getattr(reader, "path", None)
        cfg = open_dataset(root).config
    return int(cfg["poses"]["views"])


class ViewStream(Sampler):
    """Batches of keys ``(object index, draw)`` for training steps ``start .. end - 1``
    (``end`` None: without end); under ``world`` > 1 processes, rank ``rank``'s part of each
    step's global batch (its ``batch_size / world`` consecutive keys).

    The stream concatenates epochs; epoch e is a permutation of the objects drawn from
    (seed, e), and the item at stream position p has draw p. Step s holds positions
    s * batch_size .. (s + 1) * batch_size - 1, so every batch is full even when there are
    fewer objects than the batch size, and the batches of a step never depend on earlier ones.
    """

    def __init__(self, n_objects: int, batch_size: int, seed: int, start: int,
                 end: int | None, rank: int = 0, world: int = 1):
        if n_objects <= 0:
            raise InputError("no objects to train on")
        if batch_size % world:
            raise InputError(f"batch size {batch_size} does not split over {world} processes")
        self.n, self.b, self.seed, self.start, self.end = n_objects, batch_size, seed, start, end
        self.rank, self.world = rank, world
        self._perm_epoch, self._perm = -1, None

    def object_at(self, position: int) -> int:
        epoch, j = divmod(position, self.n)
        if epoch != self._perm_epoch:
            rng = np.random.default_rng((self.seed, 3, epoch))
            self._perm, self._perm_epoch = rng.permutation(self.n), epoch
        return int(self._perm[j])

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        local = self.b // self.world
        step = self.start
        while self.end is None or step < self.end:
            first = step * self.b + self.rank * local
            yield [(self.object_at(p), p) for p in range(first, first + local)]
            step += 1

    def __len__(self) -> int:
        if self.end is None:
            raise TypeError("an endless stream has no length")
        return max(0, self.end - self.start)


class ViewDataset(Dataset):
    """One rendered view of an object and, for ``task="sdfnet"``, SDF samples around it.

    ``dataset[(i, draw)]`` -> dict of numpy arrays (collated to tensors by DataLoader):
    - ``inputs`` (C, S, S) float32: for input ``img`` and ``est`` the RGB image resized to
      S = ``image_size`` and ImageNet-normalized; for ``gt`` depth + normals
      (:func:`~shapegen_data.sdfnet.inputs.sketch_input`; ``depth_8bit``: the depth through
      the original's 8 bits before resizing).
    - ``mask`` (1, S, S) float32: the silhouette (the ``est`` input keeps the estimate there).
    - sdfnet: ``points`` (T, 3) float32 and ``values`` (T,) float32 signed distances, T =
      ``n_points`` (0: all stored samples), in the frame of ``coords`` (see :mod:`~shapegen_data.sdfnet.frames`).
    - estimator: ``target`` (4, S, S) float32, normalized depth and camera-frame normals, 0
      off the mask (:func:`~shapegen_data.sdfnet.inputs.estimator_target`).
    - ``depth_range`` (2,) float32: the view's (d_min, d_max) over its silhouette, which
      turns normalized depth back into absolute depth (the ``est`` input).
    - ``index`` (object index) and ``view`` (the view drawn).
    """

    def __init__(self, source: Any, uids: list[str], renders: str, *, task: str = "sdfnet",
                 input_kind: str = "gt", coords: str = "3dof", n_points: int = 2048,
                 image_size: int = 224, seed: int = 0, stream: int = TRAIN_STREAM,
                 depth_8bit: bool = False):
        if task not in TASKS:
            raise ValueError(f"task must be one of {TASKS}, not {task!r}")
        input_channels(input_kind)  # validates
        frame_rotation(np.eye(4), coords)  # validates
        self.source = source if isinstance(source, (str, Path)) else None
        self._reader = None if self.source is not None else source
        self.uids, self.renders, self.task = list(uids), renders, task
        self.input_kind, self.coords, self.n_points = input_kind, coords, n_points
        self.image_size, self.seed, self.stream = image_size, seed, stream
        self.depth_8bit = bool(depth_8bit)
        self._views: dict[str, int] = {}

    # the reader is opened on first use in each process (workers included)
    @property
    def reader(self):
        if self._reader is None:
            self._reader = open_reader(self.source)
        return self._reader

    def __getstate__(self):
        state = dict(self.__dict__)
        if self.source is not None:
            state["_reader"] = None
        return state

    def __len__(self) -> int:
        return len(self.uids)

    def views_of(self, uid: str) -> int:
        if uid not in self._views:
            self._views[uid] = num_views(self.reader, uid, self.renders)
        return self._views[uid]

    def __getitem__(self, key) -> dict[str, np.ndarray]:
        if isinstance(key, (tuple, list)):
            index, draw = int(key[0]), int(key[1])
        else:  # a plain index: a fixed draw per object
            index, draw = int(key), int(key)
        rng = np.random.default_rng((self.seed, self.stream, draw))
        uid = self.uids[index]
        v = int(rng.integers(self.views_of(uid)))
        return self.item(uid, v, rng, index=index)

    def item(self, uid: str, v: int, rng: np.random.Generator | None = None, *,
             index: int = -1, with_sdf: bool = True) -> dict[str, np.ndarray]:
        """The item of view ``v`` of ``uid`` (SDF points drawn from ``rng``); with
        ``with_sdf=False`` only the image-side arrays, plus ``rotation`` (3, 3), the rotation
        from the object frame to the frame of ``coords``, ``camera_rotation`` (3, 3), that of
        ``world_to_camera``, ``camera_translation`` (3,), ``K`` (3, 3) and ``rgb``, the view as
        stored."""
        rgb_in = self.task == "estimator" or self.input_kind in ("img", "est")
        # the image arrays this item uses and no others (normals: the estimator's target
        # and the gt input; rgb: the image inputs and the evaluation's view)
        normals = self.task == "estimator" or not rgb_in
        fields = ("depth", "mask") + (("rgb",) if rgb_in or not with_sdf else ()) + (
            ("normal",) if normals else ())
        pending = None  # the SDF rows chosen first, so their disk reads overlap the view's
        if self.task != "estimator" and with_sdf and self.n_points > 0:
            if rng is None:
                rng = np.random.default_rng((self.seed, self.stream, index))
            draw = getattr(self.reader, "sdf_draw", None)
            if callable(draw):
                pending = draw(uid, self.n_points, rng)
        view = view_arrays(self.reader, uid, self.renders, v, fields)
        s = self.image_size
        out: dict[str, np.ndarray] = {"index": np.int64(index), "view": np.int64(v)}
        if normals:
            target, mask, rng_d = estimator_target(view["depth"], view["normal"],
                                                   view["mask"], s)
        else:  # the same mask and depth range as estimator_target's
            silhouette = np.asarray(view["mask"], dtype=bool)
            mask = resize_nearest(silhouette, s)[None].astype(np.float32)
            rng_d = depth_range(view["depth"], silhouette)
        out["mask"] = mask
        out["depth_range"] = rng_d
        if self.task == "estimator" or self.input_kind in ("img", "est"):
            out["inputs"] = rgb_input(view["rgb"], s)
        else:
            out["inputs"] = sketch_input(view["depth"], view["normal"], view["mask"], s,
                                         self.depth_8bit)
        if self.task == "estimator":
            out["target"] = target
            return out
        rot = frame_rotation(view["world_to_camera"], self.coords)
        if not with_sdf:
            out["rotation"] = rot
            out["camera_rotation"] = np.asarray(view["world_to_camera"], np.float32)[:3, :3]
            out["camera_translation"] = np.asarray(view["world_to_camera"], np.float32)[:3, 3]
            out["K"] = np.asarray(view["K"], np.float32)
            out["rgb"] = np.asarray(view["rgb"])
            return out
        if rng is None:
            rng = np.random.default_rng((self.seed, self.stream, index))
        if pending is not None:
            points, values = pending.read()
        elif self.n_points > 0:
            points, values = self.reader.sdf(uid, self.n_points, rng)
        else:  # every stored sample, in stored order (validation, as the original's -1)
            g = geometry_arrays(self.reader, uid, ("sdf_points", "sdf_values"))
            points, values = g["sdf_points"], g["sdf_values"]
        out["points"] = to_frame(points, rot)
        out["values"] = np.asarray(values, dtype=np.float32)
        return out


__all__ = ["ViewDataset", "ViewStream", "open_reader", "object_table", "select_uids",
           "geometry_arrays",
           "num_views", "TRAIN_STREAM", "VAL_STREAM", "EVAL_STREAM"]
