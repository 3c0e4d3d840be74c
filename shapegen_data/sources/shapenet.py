"""ShapeNetCore.v2: ``ROOT/<synset>/<model_id>/models/model_normalized.obj``."""

from __future__ import annotations

import json
import logging
import re
from pathlib import Path

from ..errors import InputError
from .record import Record, safe_name

log = logging.getLogger(__name__)
_SYNSET = re.compile(r"^\d{8}$")
MESH = Path("models") / "model_normalized.obj"


def read_taxonomy(root: Path) -> dict[str, str]:
    """synset id -> category name from ``ROOT/taxonomy.json``; {} (and a warning) if missing.

    Raises InputError naming the file when it exists but cannot be read.
    """
    path = root / "taxonomy.json"
    if not path.exists():
        log.warning("%s: no taxonomy.json; categories are named by their synset ids", root)
        return {}
    try:
        entries = json.loads(path.read_text())
        names = {}
        for e in entries:
            names[str(e["synsetId"])] = str(e.get("name", e["synsetId"])).split(",")[0]
        return names
    except (OSError, ValueError, TypeError, KeyError) as e:
        raise InputError(f"{path}: unreadable taxonomy.json ({type(e).__name__}: {e})") from e


def discover_shapenet(root: Path) -> list[Record]:
    synsets = [d for d in root.iterdir() if d.is_dir() and _SYNSET.match(d.name)]
    if not synsets:
        raise InputError(f"{root}: not a ShapeNetCore.v2 tree (expected "
                         f"ROOT/<8-digit synset>/<model_id>/{MESH.as_posix()})")
    names = read_taxonomy(root)
    records = []
    for syn in synsets:
        for model in syn.iterdir():
            mesh = model / MESH
            if not mesh.is_file():
                continue
            rel = mesh.relative_to(root).as_posix()
            records.append(Record(uid=f"{syn.name}_{safe_name(model.name)}", dataset="shapenet",
                                  category=syn.name, model_id=model.name, path=mesh,
                                  rel_path=rel, category_name=names.get(syn.name, syn.name)))
    if not records:
        raise InputError(f"{root}: not a ShapeNetCore.v2 tree (no "
                         f"<synset>/<model_id>/{MESH.as_posix()} found)")
    return records
