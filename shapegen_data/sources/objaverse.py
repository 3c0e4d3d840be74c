"""Objaverse: ``ROOT/glbs/<shard>/<uid>.glb`` (the layout ``objaverse.load_objects`` writes),
with an optional ``ROOT/object-paths.json`` ({uid: "glbs/<shard>/<uid>.glb"}) and, when given,
an LVIS-style category file ({category: [uid, ...]}, Objaverse's ``lvis-annotations.json``).
Either may be gzipped as Objaverse's cache keeps them (``object-paths.json.gz``,
``lvis-annotations.json.gz``).

Without a category file every object is in the one category ``objaverse``. With one, each
object takes the category that names its uid, and objects the file does not name are left out
(the file chooses the set, as a split file does); the counts are logged.
"""

from __future__ import annotations

import gzip
import json
import logging
from pathlib import Path

from ..errors import InputError
from .record import Record, safe_name

log = logging.getLogger(__name__)

#: The one category of an Objaverse tree read without a category file.
CATEGORY = "objaverse"
GLB_SUFFIXES = (".glb", ".gltf")


def _read_json(path: Path):
    """A JSON file, gunzipped first when its name ends in .gz."""
    if path.suffix == ".gz":
        with gzip.open(path, "rt") as f:
            return json.load(f)
    return json.loads(path.read_text())


def read_categories(path: str | Path) -> dict[str, str]:
    """uid -> category from an LVIS-style file {category: [uid, ...]}.

    A uid named by several categories takes the first in sorted order (a warning says how
    many). Raises InputError naming the file when it is missing, unreadable or not that form.
    """
    path = Path(path)
    try:
        data = _read_json(path)
    except FileNotFoundError as e:
        raise InputError(f"{path}: category file not found") from e
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: unreadable category file ({type(e).__name__}: {e})") from e
    if not isinstance(data, dict) or not all(
            isinstance(c, str) and isinstance(u, list) and all(isinstance(x, str) for x in u)
            for c, u in data.items()):
        raise InputError(f"{path}: not a category file (expected {{category: [uid, ...]}}, "
                         f"as Objaverse's lvis-annotations.json)")
    out: dict[str, str] = {}
    several = 0
    for cat in sorted(data):
        for uid in data[cat]:
            if uid in out:
                several += 1
                continue
            out[uid] = cat
    if several:
        log.warning("%s: %d uid(s) are named by several categories; each takes the first in "
                    "sorted order", path, several)
    return out


def _listed(root: Path) -> dict[str, Path]:
    """uid -> path from ROOT/object-paths.json (entries whose file is missing are skipped,
    with a count), or from the glbs/ tree when there is no such file."""
    paths_file = next((p for p in (root / "object-paths.json", root / "object-paths.json.gz")
                       if p.is_file()), None)
    if paths_file is not None:
        try:
            data = _read_json(paths_file)
        except (OSError, ValueError) as e:
            raise InputError(f"{paths_file}: unreadable ({type(e).__name__}: {e})") from e
        if not isinstance(data, dict) or not all(isinstance(v, str) for v in data.values()):
            raise InputError(f"{paths_file}: expected {{uid: \"glbs/<shard>/<uid>.glb\"}}")
        out, missing = {}, 0
        for uid, rel in data.items():
            p = root / rel
            if p.is_file():
                out[uid] = p
            else:  # object-paths.json lists all 800K objects; a download holds a subset
                missing += 1
        if missing:
            log.info("%s: %d listed object(s) are not downloaded; %d are", paths_file,
                     missing, len(out))
        return out
    glbs = root / "glbs"
    if not glbs.is_dir():
        raise InputError(f"{root}: not an Objaverse tree (expected ROOT/glbs/<shard>/<uid>.glb "
                         f"or ROOT/object-paths.json)")
    return {p.stem: p for shard in sorted(glbs.iterdir()) if shard.is_dir()
            for p in sorted(shard.iterdir())
            if p.is_file() and p.suffix.lower() in GLB_SUFFIXES}


def discover_objaverse(root: Path, categories: str | Path | None = None) -> list[Record]:
    found = _listed(root)
    if not found:
        raise InputError(f"{root}: not an Objaverse tree (no glbs/<shard>/<uid>.glb found)")
    cats = read_categories(categories) if categories is not None else None
    records = []
    for uid, path in found.items():
        cat = CATEGORY if cats is None else cats.get(uid)
        if cat is None:
            continue
        rel = path.relative_to(root).as_posix()
        # Objaverse uids are 32 hex digits: safe as they are, and the id users look up
        records.append(Record(uid=safe_name(uid), dataset="objaverse", category=cat,
                              model_id=uid, path=path, rel_path=rel, category_name=cat))
    if cats is not None:
        log.info("%s: %d of %d objects on disk are named in %s", root, len(records),
                 len(found), categories)
        if not records:
            raise InputError(f"{categories}: names none of the {len(found)} objects under "
                             f"{root}")
    return records
