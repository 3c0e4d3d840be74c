"""Dataset trees -> records (uid, dataset, category, path).

Four layouts: ShapeNetCore.v2 (``shapenet``), ABC (``abc``), Objaverse's download tree
(``objaverse``: glTF binaries) and a plain folder of meshes (``folder``). A record's uid is unique within a tree, stable across machines and listing
orders (it derives from the path relative to ROOT alone), and safe as an HDF5 group name.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import InputError
from .abc import discover_abc
from .folder import discover_folder
from .objaverse import discover_objaverse
from .record import Record, safe_name
from .shapenet import discover_shapenet

SOURCES = ("shapenet", "abc", "folder", "objaverse")


def discover(root: str | Path, source: str, categories: str | Path | None = None
             ) -> list[Record]:
    """All records of the tree at ``root`` in layout ``source``, sorted by uid.

    categories: an LVIS-style category file ({category: [uid, ...]}) for ``objaverse``; an
    InputError for any other source.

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
    if categories is not None and source != "objaverse":
        raise InputError(f"--categories {categories}: only the objaverse source reads a "
                         f"category file (the {source} source has its own categories)")
    if source == "objaverse":
        records = sorted(discover_objaverse(root.resolve(), categories))
    else:
        fn = {"shapenet": discover_shapenet, "abc": discover_abc,
              "folder": discover_folder}[source]
        records = sorted(fn(root.resolve()))
    uids = [r.uid for r in records]
    if len(set(uids)) != len(uids):  # a layout bug, never expected from real trees
        dup = next(u for u in uids if uids.count(u) > 1)
        raise InputError(f"{root}: two meshes map to the uid '{dup}'")
    return records


__all__ = ["Record", "SOURCES", "discover", "safe_name"]
