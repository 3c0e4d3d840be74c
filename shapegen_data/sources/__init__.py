"""Dataset trees -> records (uid, dataset, category, path).

Three layouts: ShapeNetCore.v2 (``shapenet``), ABC (``abc``) and a plain folder of meshes
(``folder``). A record's uid is unique within a tree, stable across machines and listing
orders (it derives from the path relative to ROOT alone), and safe as an HDF5 group name.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from ..errors import InputError

SOURCES = ("shapenet", "abc", "folder")


@dataclass(frozen=True, order=True)
class Record:
    """One source mesh.

    uid: unique, stable, HDF5-safe id; dataset: 'shapenet' | 'abc' | 'folder';
    category: synset id (ShapeNet), 'abc', or the first-level folder; model_id: the id the
    split presets and split files use; path: absolute path of the mesh file;
    rel_path: the path relative to ROOT (POSIX form), recorded in the shards.
    """

    uid: str
    dataset: str
    category: str
    model_id: str
    path: Path
    rel_path: str
    category_name: str = ""


_SAFE = re.compile(r"[^A-Za-z0-9_\-]+")


def safe_name(text: str) -> str:
    """Make ``text`` safe as an HDF5 group name and a file name (no '/', '.', spaces)."""
    out = _SAFE.sub("-", text).strip("-")
    return out or "x"


def discover(root: str | Path, source: str) -> list[Record]:
    """All records of the tree at ``root`` in layout ``source``, sorted by uid.

    Raises InputError naming the path and the layout expected when ``root`` is missing or is
    not that layout.
    """
    root = Path(root)
    if source not in SOURCES:
        raise InputError(f"unknown source '{source}' (expected one of {', '.join(SOURCES)})")
    if not root.exists():
        raise InputError(f"{root}: no such directory (expected a {source} dataset tree)")
    if not root.is_dir():
        raise InputError(f"{root}: not a directory (expected a {source} dataset tree)")
    if source == "shapenet":
        from .shapenet import discover_shapenet as fn
    elif source == "abc":
        from .abc import discover_abc as fn
    else:
        from .folder import discover_folder as fn
    records = sorted(fn(root.resolve()))
    uids = [r.uid for r in records]
    if len(set(uids)) != len(uids):  # a layout bug, never expected from real trees
        dup = next(u for u in uids if uids.count(u) > 1)
        raise InputError(f"{root}: two meshes map to the uid '{dup}'")
    return records


__all__ = ["Record", "SOURCES", "discover", "safe_name"]
