"""A source mesh as the pipeline sees it (the records every layout's discovery returns)."""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True, order=True)
class Record:
    """One source mesh.

    uid: unique, stable, HDF5-safe id; dataset: 'shapenet' | 'abc' | 'folder' | 'objaverse';
    category: synset id (ShapeNet), 'abc', the first-level folder, or the LVIS category
    (Objaverse; 'objaverse' without a category file); model_id: the id the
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
    """Make ``text`` safe as an HDF5 group name and a file name (no '/', '.', spaces): each
    run of characters outside A-Z a-z 0-9 ``_ -`` becomes one ``-``, ``-`` is stripped from
    both ends, and nothing left gives ``x``. uids are made with it, so this rule is part of
    every dataset's uids (the report's file names have their own, ``report_file_name``)."""
    out = _SAFE.sub("-", text).strip("-")
    return out or "x"


__all__ = ["Record", "safe_name"]
