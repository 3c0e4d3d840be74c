"""The dataset schema ``shapegen/2`` (CONTRACT.md): the index's file names and the one
definition of every shard dataset's shape and dtype, used by the writer, the reader and verify.

Schema 2 changed the index only (``index.json`` became the SQLite database ``index.sqlite``);
the shards' layout is that of schema 1, and their ``schema`` attribute still says so.

A geometry group may also carry ``sdf_order = "shuffled"`` (every geometry stage's output
since the attribute was added; ``geometry.sampling.SDF_ORDER_ATTR``): its ``sdf_points`` and
``sdf_values`` rows are in one uniformly random order, so n consecutive rows from a uniform
offset are a uniform random n-subset, which is how ``Dataset.sdf`` draws them. A group
without it (written before) is drawn from all its rows. The samples' values and multiset are
the same either way; storage options (chunking, compression) are the writer's and not part
of the schema: readers must take what HDF5 reports."""

from __future__ import annotations

import numpy as np

SCHEMA = "shapegen/2"
INDEX = "index.sqlite"
#: The schema-1 index (read-only as it is; `shapegen migrate` or `build` converts it).
SCHEMA_V1 = "shapegen/1"
INDEX_V1 = "index.json"
#: The ``schema`` attribute of every shard file (their layout is unchanged since schema 1).
SHARD_SCHEMA = "shapegen/1"
FAILURES = "failures.jsonl"
GEOMETRY_DIR = "geometry"
RENDERS_DIR = "renders"

#: name -> (trailing shape, allowed dtypes); a leading None is the per-object length.
GEOMETRY = {
    "sdf_points": ((None, 3), (np.float32,)),
    "sdf_values": ((None,), (np.float32,)),
    "surface_points": ((None, 3), (np.float32,)),
    "surface_normals": ((None, 3), (np.float32,)),
    "iou_points": ((None, 3), (np.float32,)),
    "iou_occupancy": ((None,), (np.bool_,)),
    "mesh_vertices": ((None, 3), (np.float32,)),
    "mesh_faces": ((None, 3), (np.int32,)),
}
GEOMETRY_ATTRS = ("dataset", "category", "source_path", "source_sha256", "norm_center",
                  "norm_scale")

#: Per-view datasets (leading V); "H", "W" stand for the image size.
RENDER_VIEWS = {
    "rgb": (("V", "H", "W", 3), (np.uint8,)),
    "depth": (("V", "H", "W"), (np.float32,)),
    "normal": (("V", "H", "W", 3), (np.float32, np.float16)),
    "mask": (("V", "H", "W"), (np.bool_,)),
    "albedo": (("V", "H", "W", 3), (np.uint8, np.float16, np.float32)),
}
RENDER_OTHER = {
    "K": ((3, 3), (np.float32,)),
    "world_to_camera": (("V", 4, 4), (np.float32,)),
    "azimuth": (("V",), (np.float32,)),
    "elevation": (("V",), (np.float32,)),
    "object_rotation": ((3, 3), (np.float32,)),
    # the per-view light record: slot 0 the area lamp, 1 the point lamp (zeros when off)
    "light_on": (("V", 2), (np.bool_,)),
    "light_position": (("V", 2, 3), (np.float32,)),
    "light_power": (("V", 2), (np.float32,)),
    "light_temperature": (("V", 2), (np.float32,)),
    "light_size": (("V", 2), (np.float32,)),
}
#: The light record's datasets (render sets written before it lack them).
RENDER_LIGHTS = ("light_on", "light_position", "light_power", "light_temperature",
                 "light_size")
#: The per-view metadata of a render group gathered in one compound dataset of V rows (written
#: beside the datasets above, which stay: a reader reads one small object instead of ten).
#: Its fields: the per-view arrays below and the object's K and object_rotation (in each row).
VIEW_META = "view_meta"
VIEW_META_PER_VIEW = ("world_to_camera", "azimuth", "elevation") + RENDER_LIGHTS
VIEW_META_PER_OBJECT = ("K", "object_rotation")
#: The image datasets of a view (read only when asked for).
RENDER_IMAGES = ("rgb", "depth", "normal", "mask", "albedo")
RENDER_REQUIRED = ("rgb", "depth", "normal", "mask", "K", "world_to_camera", "azimuth",
                   "elevation", "object_rotation")


def shard_name(number: int) -> str:
    return f"shard-{number:05d}.h5"


def object_group(uid: str) -> str:
    return f"objects/{uid}"


def check_shape(name: str, arr_shape: tuple, arr_dtype, spec: tuple, dims: dict) -> str | None:
    """None if (shape, dtype) fits the spec, else a short description of the mismatch.

    ``dims`` binds the symbolic sizes (V, H, W) across one object's datasets."""
    want, dtypes = spec
    if np.dtype(arr_dtype) not in [np.dtype(d) for d in dtypes]:
        return f"{name}: dtype {np.dtype(arr_dtype)}, expected {'/'.join(np.dtype(d).name for d in dtypes)}"
    if len(arr_shape) != len(want):
        return f"{name}: shape {arr_shape}, expected {len(want)} dimensions"
    for got, w in zip(arr_shape, want):
        if w is None:
            continue
        if isinstance(w, str):
            if dims.setdefault(w, got) != got:
                return f"{name}: {w} = {got}, elsewhere {dims[w]}"
        elif got != w:
            return f"{name}: shape {arr_shape}, expected {want}"
    return None
