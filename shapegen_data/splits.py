"""Split presets and split files.

Presets are data files in ``splits/`` (``shapenet-13-42.toml``, ``abc-30k.toml``), read and
validated like scene presets (`config.load_split_preset`); copy one to define a split:
- ``shapenet-13-42`` (kind "categories"): the 13 seen synsets (the paper's training classes)
  are split into train/val/test per synset, 70/10/20; the 42 unseen synsets go to test.
- ``abc-30k`` (kind "counts"): 30,000 models, 20,000 train, 2,500 val, 7,500 test (the
  paper's ABC split); a smaller set is split in the same proportions; a larger one keeps the
  first 30,000.
- ``objaverse-counts`` (kind "counts"): 80/10/10 of Objaverse 1.0's 800,000 objects, by a
  hash of each uid; each object keeps its category (LVIS's with ``--categories``).

Assignment depends on the model ids alone: each id is ranked by a hash of the preset name and
the id, and the ranks are cut by exact counts (largest remainder). The same ids give the same
split on any machine, in any listing order.

Split files use the original project's JSON form: ``{"train": {category: [ids]}, "val": ...,
"test": ...}``; a subset may also be a flat list of ids.
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
from collections import defaultdict
from pathlib import Path
from typing import Iterable

from .config import SplitPreset, load_split_preset, split_preset_names, to_dict
from .errors import InputError
from .fileio import write_json_atomic
from .sources import Record

log = logging.getLogger(__name__)

SUBSETS = ("train", "val", "test")

#: Each source's default preset.
DEFAULT_PRESET = {"shapenet": "shapenet-13-42", "abc": "abc-30k",
                  "objaverse": "objaverse-counts"}


@functools.cache
def _shapenet_preset() -> SplitPreset:
    return load_split_preset("shapenet-13-42")


def __getattr__(name: str):
    """The preset-derived names, read from ``splits/`` when first asked for (not when this
    module is imported): ``SHAPENET_SEEN_13`` and ``SHAPENET_UNSEEN_42``, the 13 seen
    (training) and 42 unseen (test) ShapeNetCore.v2 synsets as the original code lists them
    (reference/shapenet_classes.json), from splits/shapenet-13-42.toml; ``PRESETS``, the
    names of the shipped split presets."""
    if name == "SHAPENET_SEEN_13":
        return _shapenet_preset().seen
    if name == "SHAPENET_UNSEEN_42":
        return _shapenet_preset().unseen
    if name == "PRESETS":
        return tuple(split_preset_names())
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _rank_key(preset: str, model_id: str) -> str:
    return hashlib.sha256(f"{preset}\0{model_id}".encode()).hexdigest()


def _counts(n: int, fractions: dict[str, float]) -> dict[str, int]:
    """Exact counts summing to n, proportional to fractions (largest remainder)."""
    raw = {k: n * f for k, f in fractions.items()}
    out = {k: int(v) for k, v in raw.items()}
    left = n - sum(out.values())
    order = sorted(fractions, key=lambda k: (-(raw[k] - out[k]), SUBSETS.index(k)))
    for k in order[:left]:
        out[k] += 1
    return out


def _cut(ids: list[str], preset: str, counts: dict[str, int]) -> dict[str, list[str]]:
    ranked = sorted(set(ids), key=lambda i: _rank_key(preset, i))
    out, start = {}, 0
    for subset in SUBSETS:
        out[subset] = sorted(ranked[start:start + counts.get(subset, 0)])
        start += counts.get(subset, 0)
    return out


def is_preset(split: str | Path) -> bool:
    """Whether ``split`` names a split preset (a shipped name or a .toml file) rather than
    a split file (JSON)."""
    s = str(split)
    return s in split_preset_names() or s.endswith(".toml")


def make_split(records: Iterable[Record], preset: str | Path | SplitPreset
               ) -> dict[str, dict[str, list[str]]]:
    """The split file (original JSON form) that ``preset`` (a name, a .toml file or a
    SplitPreset) gives for these records."""
    if not isinstance(preset, SplitPreset):
        try:
            preset = load_split_preset(preset)
        except InputError as e:
            raise InputError(f"unknown split preset: {e}") from e
    by_cat: dict[str, list[str]] = defaultdict(list)
    for r in records:
        by_cat[r.category].append(r.model_id)
    split: dict[str, dict[str, list[str]]] = {s: {} for s in SUBSETS}
    if preset.kind == "categories":
        fractions = to_dict(preset.fractions)
        for cat, ids in by_cat.items():
            if cat in preset.seen:
                parts = _cut(ids, preset.name, _counts(len(set(ids)), fractions))
            else:
                if cat not in preset.unseen:
                    log.warning("category %s is in neither the seen nor the unseen classes "
                                "of %s; its models go to test", cat, preset.name)
                parts = {"train": [], "val": [], "test": sorted(set(ids))}
            for s in SUBSETS:
                if parts[s]:
                    split[s][cat] = parts[s]
    else:  # counts: every model pooled and cut; each keeps its category in the split file
        ids = [i for cat_ids in by_cat.values() for i in cat_ids]
        cats_of: dict[str, list[str]] = defaultdict(list)
        for cat, cat_ids in sorted(by_cat.items()):
            for i in set(cat_ids):
                cats_of[i].append(cat)
        want = to_dict(preset.counts)
        total = sum(want.values())
        n = min(len(set(ids)), total)
        counts = (dict(want) if n == total
                  else _counts(n, {k: v / total for k, v in want.items()}))
        parts = _cut(ids, preset.name, counts)
        for s in SUBSETS:
            for i in parts[s]:  # ABC's records all have the category "abc"
                for cat in cats_of[i]:
                    split[s].setdefault(cat, []).append(i)
    return split


def write_split(split: dict, path: str | Path) -> None:
    """Write a split file deterministically (sorted keys and ids), atomically."""
    canon = {s: {c: sorted(ids) for c, ids in sorted(split.get(s, {}).items())}
             for s in SUBSETS}
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(path, canon)


def load_split(path: str | Path) -> dict[str, dict[str, list[str]] | list[str]]:
    """Read a split file (ours or the original project's). InputError names the file."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError as e:
        raise InputError(f"{path}: split file not found") from e
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: unreadable split file ({type(e).__name__}: {e})") from e
    if not isinstance(data, dict) or not any(s in data for s in SUBSETS):
        raise InputError(f"{path}: not a split file (expected keys train/val/test, each "
                         f"{{category: [model ids]}} or a list of ids)")
    for s, v in data.items():
        ok = isinstance(v, list) or (isinstance(v, dict) and all(
            isinstance(ids, list) for ids in v.values()))
        if not ok:
            raise InputError(f"{path}: subset '{s}' must be {{category: [ids]}} or [ids]")
    return data


def assign(records: Iterable[Record], split: dict, *, where: str = "split") -> dict[str, str]:
    """uid -> subset for every record the split names; warns (with counts) about ids in the
    split that are not on disk. Records the split does not name are left out."""
    records = list(records)
    by_key = {(r.category, r.model_id): r for r in records}
    by_id: dict[str, list[Record]] = defaultdict(list)
    for r in records:
        by_id[r.model_id].append(r)
    out: dict[str, str] = {}
    missing = 0
    for subset, entry in split.items():
        pairs = ([(cat, i) for cat, ids in entry.items() for i in ids]
                 if isinstance(entry, dict) else [(None, i) for i in entry])
        for cat, mid in pairs:
            hits = [by_key[(cat, mid)]] if (cat, mid) in by_key else (
                by_id.get(mid, []) if cat is None else [])
            if not hits:
                missing += 1
            for r in hits:
                out.setdefault(r.uid, subset)
    if missing:
        log.warning("%s names %d model(s) that are not on disk; %d of %d on disk are in it",
                    where, missing, len(out), len(records))
    return out


def resolve_split(records: list[Record], source: str, split: str | None) -> dict[str, str]:
    """uid -> subset for a build: a split file, a preset name, or the source's preset
    (a folder source puts everything in train)."""
    if split is None:
        if source == "folder":
            return {r.uid: "train" for r in records}
        return assign(records, make_split(records, DEFAULT_PRESET[source]),
                      where=DEFAULT_PRESET[source])
    if is_preset(split):
        return assign(records, make_split(records, split), where=str(split))
    return assign(records, load_split(split), where=str(split))


def select(records: list[Record], subsets: dict[str, str], subset: str) -> list[Record]:
    """The records of ``subset`` ('train', 'val', 'test' or 'all')."""
    if subset == "all":
        return list(records)
    return [r for r in records if subsets.get(r.uid) == subset]


__all__ = ["SUBSETS", "PRESETS", "DEFAULT_PRESET", "SHAPENET_SEEN_13", "SHAPENET_UNSEEN_42",
           "is_preset", "make_split", "write_split", "load_split", "assign", "resolve_split", "select"]
