"""ABC: ``ROOT/abc_NNNN_obj_vNN/<id>/<id>_<hash>_trimesh_NNN.obj``, any number of chunks."""

from __future__ import annotations

import re
from pathlib import Path

from ..errors import InputError
from .record import Record, safe_name

_CHUNK = re.compile(r"^abc_\d{4}_obj_v\d{2}$")
_OBJ = re.compile(r"^(?P<id>\d+)_(?P<hash>[0-9a-f]+)_trimesh_(?P<part>\d+)\.obj$")


def discover_abc(root: Path) -> list[Record]:
    chunks = [d for d in root.iterdir() if d.is_dir() and _CHUNK.match(d.name)]
    if not chunks:
        raise InputError(f"{root}: not an ABC tree (expected "
                         f"ROOT/abc_NNNN_obj_vNN/<id>/<id>_<hash>_trimesh_NNN.obj)")
    records = []
    for chunk in chunks:
        for model in chunk.iterdir():
            if not model.is_dir():
                continue
            parts = sorted(p for p in model.iterdir() if (m := _OBJ.match(p.name))
                           and m["id"] == model.name)
            for obj in parts:
                part = _OBJ.match(obj.name)["part"]
                # A model folder holds one part file in practice; keep the part in the uid so
                # two never collide, and in the model id only where a folder holds several.
                model_id = model.name if len(parts) == 1 else f"{model.name}_{part}"
                records.append(Record(uid=f"abc_{safe_name(model.name)}_{part}", dataset="abc",
                                      category="abc", model_id=model_id, path=obj,
                                      rel_path=obj.relative_to(root).as_posix(),
                                      category_name="abc"))
    if not records:
        raise InputError(f"{root}: not an ABC tree (no <id>/<id>_<hash>_trimesh_NNN.obj found)")
    return records

