"""A plain folder: every mesh file under ROOT; category = its first-level subfolder."""

from __future__ import annotations

import hashlib
from pathlib import Path

from ..errors import InputError
from .record import Record, safe_name

MESH_SUFFIXES = (".obj", ".ply", ".stl", ".off", ".glb", ".gltf")


def discover_folder(root: Path) -> list[Record]:
    records = []
    for path in root.rglob("*"):
        if not path.is_file() or path.suffix.lower() not in MESH_SUFFIXES:
            continue
        rel = path.relative_to(root).as_posix()
        parts = rel.split("/")
        category = parts[0] if len(parts) > 1 else "uncategorized"
        # Readable stem plus a hash of the relative path: unique and stable everywhere.
        digest = hashlib.sha1(rel.encode()).hexdigest()[:8]
        stem = safe_name(Path(rel).stem)[:48]
        records.append(Record(uid=f"{safe_name(category)}_{stem}_{digest}", dataset="folder",
                              category=category, model_id=rel, path=path, rel_path=rel,
                              category_name=category))
    if not records:
        raise InputError(f"{root}: no mesh files ({' '.join(MESH_SUFFIXES)}) under this folder")
    return records
