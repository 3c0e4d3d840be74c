"""`shapegen inspect OUT`: counts per split and category, sizes, failures, and a preview
contact sheet (RGB, depth as a colour map, normals, mask) a person can look at."""

from __future__ import annotations

import json
import sys
from collections import Counter, defaultdict
from pathlib import Path
from typing import Callable, TextIO

import numpy as np
from PIL import Image, ImageDraw

from ..errors import InputError
from . import db
from .reader import index_path, open_dataset


def summary(out: str | Path) -> dict:
    """Counts per split and category, bytes per kind of shard, failures per stage: grouped
    queries on the index (no object's entry is loaded into Python)."""
    ds = open_dataset(out)
    per_split: Counter = Counter()
    per_cat: dict[str, Counter] = defaultdict(Counter)
    for cat, split, n in ds._query(
            "SELECT COALESCE(json_extract(entry, '$.category'), '?'), split, COUNT(*) "
            "FROM objects GROUP BY 1, 2"):
        per_split[split or "none"] += n
        per_cat[str(cat)][split or "none"] += n
    bytes_by: Counter = Counter()
    n_shards = 0
    for path, b in ds._query("SELECT path, bytes FROM shards"):
        bytes_by[path.rsplit("/", 1)[0]] += b
        n_shards += 1
    fails = Counter({st: n for st, n in ds._query(
        "SELECT stage, COUNT(*) FROM failures GROUP BY stage")})
    with_set = {st: n for st, n in ds._query(
        "SELECT stage, COUNT(*) FROM object_shards WHERE stage LIKE 'render:%' GROUP BY stage")}
    return {
        "objects": sum(per_split.values()),
        "splits": dict(per_split),
        "categories": {c: dict(v) for c, v in sorted(per_cat.items())},
        "render_sets": {n: with_set.get(f"render:{n}", 0) for n in ds.scenes},
        "shards": n_shards,
        "bytes": dict(bytes_by),
        "failures": dict(fails),
        "config_hash": ds.meta.get("config_hash"),
        "versions": ds.meta.get("versions", {}),
    }


def write_index_json(out: str | Path, fp: TextIO) -> None:
    """The whole index as one JSON object on ``fp``, in the schema-1 ``index.json`` form
    (objects, shards, renders, failures, plans, config, ...), streamed row by row."""
    ds = open_dataset(out)
    with ds:
        db.write_dump(ds._connection(), fp)


def object_detail(out: str | Path, uid: str) -> dict:
    ds = open_dataset(out)
    if uid not in ds.objects:
        raise InputError(f"{out}: no object '{uid}' in {index_path(out)}")
    info = dict(ds.info(uid))
    g = ds.geometry(uid) if info.get("geometry") else None
    detail = {"uid": uid, "index": info}
    if g is not None:
        detail["geometry"] = {k: list(v.shape) for k, v in g.items() if k != "attrs"}
        detail["geometry_attrs"] = g["attrs"]
    detail["renders"] = {}
    for scene in info.get("renders", {}):
        r = ds.renders(uid, scene)
        detail["renders"][scene] = {k: list(v.shape) for k, v in r.items() if k != "attrs"}
    detail["failures"] = ds.failures_of(uid)
    return detail


def _depth_colors(depth: np.ndarray) -> np.ndarray:
    from matplotlib import colormaps  # the preview's alone: `inspect` starts without it

    on = depth > 0
    img = np.ones(depth.shape + (3,))
    if on.any():
        lo, hi = depth[on].min(), depth[on].max()
        t = (depth - lo) / max(hi - lo, 1e-9)
        img[on] = colormaps["viridis"](1 - t[on])[:, :3]
    return (img * 255).astype(np.uint8)


def write_preview(out: str | Path, path: str | Path, objects: int = 4, views: int = 3,
                  scene: str | None = None) -> Path:
    """A PNG grid: one row per (object, view), columns RGB | depth | normals | mask."""
    ds = open_dataset(out)
    scenes = [scene] if scene else ds.scenes
    rows = []
    labels = []
    for sc in scenes:
        uids = [u for u in ds.uids if sc in ds.info(u).get("renders", {})][:objects]
        for uid in uids:
            n = ds.num_views(uid, sc)
            for i in np.linspace(0, n - 1, min(views, n)).astype(int):
                v = ds.view(uid, sc, int(i))
                normal = v["normal"].astype(np.float32)
                nimg = np.where(v["mask"][..., None], (normal * [1, -1, -1] + 1) / 2, 1.0)
                tiles = [v["rgb"], _depth_colors(v["depth"]), (nimg * 255).astype(np.uint8),
                         np.repeat((~v["mask"][..., None]) * 255, 3, axis=2).astype(np.uint8)]
                rows.append(np.concatenate(tiles, axis=1))
                labels.append(f"{sc} {uid} view {i}")
    if not rows:
        raise InputError(f"{out}: no rendered views to preview (build with the render stage)")
    h = max(r.shape[0] for r in rows)
    w = max(r.shape[1] for r in rows)
    pad = 14
    sheet = Image.new("RGB", (w, (h + pad) * len(rows)), "white")
    draw = ImageDraw.Draw(sheet)
    for k, (r, lab) in enumerate(zip(rows, labels)):
        y = k * (h + pad)
        draw.text((2, y + 1), lab, fill=(0, 0, 0))
        sheet.paste(Image.fromarray(r), (0, y + pad))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(path)
    return path


def _text(v) -> str:
    """One attribute or index value as text: floats to 6 significant digits, arrays and
    lists in brackets, bytes decoded."""
    if isinstance(v, np.ndarray):
        v = v.tolist()
    elif isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, bytes):
        v = v.decode("utf-8", errors="replace")
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_text(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k}: {_text(x)}" for k, x in sorted(v.items())) + "}"
    return str(v)


def _shape(shape) -> str:
    """An array's shape as text, e.g. '4096 x 3' ('scalar' for shape ())."""
    return " x ".join(str(int(n)) for n in shape) or "scalar"


def _rows(items, indent: str) -> list[str]:
    items = list(items)
    width = max((len(str(k)) for k, _ in items), default=0)
    return [f"{indent}{str(k):<{width}}  {v}" for k, v in items]


def format_detail(out, detail: dict) -> list[str]:
    """`inspect --uid` as text lines: the object's index entry, its geometry arrays (shapes)
    and attributes, each render set's arrays, and its remembered failures."""
    info = detail["index"]
    lines = [f"{out}: object {detail['uid']}"]
    lines += _rows(((k, _text(v)) for k, v in sorted(info.items())
                    if k not in ("geometry", "renders")), "  ")
    if "geometry" in detail:
        lines.append(f"geometry ({info.get('geometry')}):")
        lines += _rows(((k, _shape(s)) for k, s in sorted(detail["geometry"].items())), "  ")
        attrs = detail.get("geometry_attrs") or {}
        if attrs:
            lines.append("  attributes:")
            lines += _rows(((k, _text(v)) for k, v in sorted(attrs.items())), "    ")
    else:
        lines.append("geometry: none")
    for scene, arrays in sorted(detail["renders"].items()):
        lines.append(f"render set {scene} ({info.get('renders', {}).get(scene)}):")
        lines += _rows(((k, _shape(s)) for k, s in sorted(arrays.items())), "  ")
    if not detail["renders"]:
        lines.append("render sets: none")
    fails = detail.get("failures") or {}
    if fails:
        lines.append("failures:")
        for stage, f in sorted(fails.items()):
            extra = ", ".join(x for x in (f.get("class"), f"attempts {f['attempts']}"
                                          if "attempts" in f else None) if x)
            lines.append(f"  {stage}: {f.get('error', '')}" + (f" ({extra})" if extra else ""))
    else:
        lines.append("failures: none")
    return lines


def inspect_dataset(out, *, uid=None, preview=None, as_json=False, as_index=False,
                    echo: Callable[[str], None] = print, stream: TextIO | None = None) -> int:
    if as_index:  # the whole index, for people and scripts that read index.json's form
        write_index_json(out, stream or sys.stdout)
        return 0
    result = object_detail(out, uid) if uid else summary(out)
    if preview:
        result["preview"] = str(write_preview(out, preview))
    if as_json:
        echo(json.dumps(result, sort_keys=True, default=str))
        return 0
    if uid:
        for line in format_detail(out, result):
            echo(line)
        if preview:
            echo(f"preview: {result['preview']}")
        return 0
    echo(f"{out}: {result['objects']} objects in {result['shards']} shards")
    echo("splits: " + ", ".join(f"{k} {v}" for k, v in sorted(result["splits"].items())))
    for cat, counts in result["categories"].items():
        echo(f"  {cat}: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
    for name, n in result["render_sets"].items():
        echo(f"render set {name}: {n} objects")
    for kind, b in sorted(result["bytes"].items()):
        echo(f"{kind}: {b / 1e6:.2f} MB")
    if result["failures"]:
        echo("failures: " + ", ".join(f"{k} {v}" for k, v in result["failures"].items()))
    if preview:
        echo(f"preview: {result['preview']}")
    return 0
