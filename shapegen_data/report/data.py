"""What the report shows, computed: the survey of the index, the failures it remembers, the
geometry attributes of every object, the sampled objects' listing pages, and one object's
values (its source mesh, per-view records, render seconds, shown surface points).

Nothing here writes HTML or files; ``html.py`` turns these values into pages. Every function
takes an open dataset (``shards.open_dataset``) or a dataset folder and returns plain values.
"""

from __future__ import annotations

from collections import Counter, defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import ReportOptions
from ..geometry.normalize import load_mesh
from ..shards.reader import geometry_attributes

#: Geometry attributes shown as histograms on the overview: (attr, title, log axis).
GEOMETRY_HISTOGRAMS = (("fidelity_within_0_01", "watertight fidelity: share of samples "
                        "within 0.01 of the source", False),
                       ("fidelity_mean", "watertight fidelity: mean distance to the source",
                        False),
                       ("watertight_offset", "watertight offset", False),
                       ("mesh_faces", "watertight mesh faces", True),
                       ("source_faces", "source mesh faces", True))
#: Render group arrays that are not per-view extras (everything else with V rows is shown).
_KNOWN_RENDER = {"rgb", "depth", "normal", "mask", "albedo", "K", "world_to_camera",
                 "azimuth", "elevation", "object_rotation"}


# --------------------------------------------------------------------------- one object
def source_mesh(root: str | None, info: dict, attrs: dict) -> tuple[tuple | None, str]:
    """The source mesh in the normalized frame -> ((vertices (V, 3) float32, faces (F, 3)
    int32) or None, note saying why it is missing)."""
    rel = attrs.get("source_path") or info.get("source_path")
    if not root or not rel:
        return None, "source mesh: not recorded in the dataset"
    path = Path(root) / rel
    if not path.is_file():
        return None, f"source mesh not found at {path}"
    try:
        m = load_mesh(path)
    except Exception as e:  # noqa: BLE001 - the page says why; the report goes on
        return None, f"source mesh unreadable: {e}"
    c = np.asarray(attrs.get("norm_center", info.get("norm_center")), np.float64)
    s = float(attrs.get("norm_scale", info.get("norm_scale")))
    v = (np.asarray(m.vertices, np.float64) - c) / s
    return (v.astype(np.float32), np.asarray(m.faces, np.int32)), ""


def shown_surface_points(points: np.ndarray, n: int) -> np.ndarray:
    """At most ``n`` of the surface points (P, 3), drawn without replacement by a fixed seed
    and kept in stored order, so the same dataset shows the same points."""
    rng = np.random.default_rng(0)
    return points[np.sort(rng.choice(len(points), min(n, len(points)), replace=False))]


def per_view_extras(r: dict, v: int, n: int) -> dict:
    """Per-view records beyond the images: every per-view list attribute named for lights
    (``lights``: the plan's draws, or a fuller light record) and any per-view array a newer
    writer adds; absent ones are skipped. ``r``: one render group as ``ds.renders`` reads
    it; ``v``: the view; ``n``: the views."""
    out = {}
    attrs = r.get("attrs", {})
    for key in sorted(attrs):
        rec = attrs[key]
        if "light" in key.lower() and isinstance(rec, list) and len(rec) == n:
            out[key] = rec[v]
    for k, a in r.items():
        if k in _KNOWN_RENDER or k == "attrs" or not isinstance(a, np.ndarray):
            continue
        if a.ndim >= 1 and a.shape[0] == n and a.size <= n * 64:
            out[k] = a[v].tolist()
    return out


def render_seconds(ds, uid: str, scene: str, attrs: dict) -> dict[str, float]:
    """Render seconds per step of ``uid`` under ``scene``: the shard's attribute where a
    writer keeps it, else the index entry's (run records, so the index holds them)."""
    timing = attrs.get("timing")
    if not isinstance(timing, dict):
        timing = ds.info(uid).get("render_timing", {}).get(scene, {})
    return {k: float(v) for k, v in timing.items() if isinstance(v, (int, float))}


# --------------------------------------------------------------------------- every object
def geometry_values(out: str | Path, part: list[tuple[str, list[str]]]) -> dict:
    """The histogram attributes (GEOMETRY_HISTOGRAMS) of the objects of some geometry
    shards, (shard path, its objects' uids) each, read from the groups' attributes alone:
    -> {attribute: [values]} and "unreadable": [(shard, cause)]. ``mesh_faces`` falls back
    to the stored mesh's face count, which is metadata too."""
    keys = [k for k, *_ in GEOMETRY_HISTOGRAMS]
    vals: dict = {k: [] for k in keys}
    vals["unreadable"] = []
    for rel, uids in part:
        try:
            rows = geometry_attributes(Path(out) / rel, uids, keys)
        except (OSError, KeyError) as e:  # the listings' pages say more; the rest goes on
            vals["unreadable"].append((rel, f"{type(e).__name__}: {e}"))
            continue
        for row in rows:
            for k in keys:
                v = row.get(k)
                if isinstance(v, (int, float, np.integer, np.floating)) and \
                        not isinstance(v, (bool, np.bool_)):
                    vals[k].append(float(v))
    return vals


def failure_records(ds) -> list[dict]:
    """The failures the index still remembers (uid, stage, error, class, attempts), sorted
    by stage then uid; failures.jsonl is their appended log, with the failures since
    retried."""
    recs = [{"uid": uid, "stage": st, "error": f.get("error", ""),
             "class": f.get("class", "input"), "attempts": int(f.get("attempts", 1))}
            for uid, stages in ds.failures().items() for st, f in stages.items()]
    return sorted(recs, key=lambda r: (str(r.get("stage")), str(r.get("uid"))))


@dataclass
class Survey:
    """What the overview counts of every object, from one pass over the index's entries.

    strata: uid -> (category, split, failed at some stage); names: category -> its name;
    by_geometry: geometry shard -> its objects' uids; in_shard: objects per listing shard
    (geometry, else the first render shard, else "no shard"); timing: scene -> step ->
    seconds of every object whose render the index timed."""

    strata: dict[str, tuple[str, str, bool]]
    names: dict[str, str]
    by_geometry: dict[str, list[str]]
    in_shard: Counter
    timing: dict[str, dict[str, list[float]]]


def survey_index(ds, failed: set[str]) -> Survey:
    """One streamed pass over the index's entries (a million objects are read once, and
    no entry is kept); ``failed``: the uids with a failure record."""
    sv = Survey({}, {}, defaultdict(list), Counter(),
                defaultdict(lambda: defaultdict(list)))
    for uid, o in ds.objects.items():
        cat = str(o.get("category") or "?")
        sv.strata[uid] = (cat, str(o.get("split") or "none"), uid in failed)
        sv.names.setdefault(cat, o.get("category_name") or "")
        if o.get("geometry"):
            sv.by_geometry[o["geometry"]].append(uid)
        sv.in_shard[o.get("geometry") or next(iter(sorted(o.get("renders", {}).values())),
                                              None) or "no shard"] += 1
        for scene, steps in (o.get("render_timing") or {}).items():
            for k, v in (steps or {}).items():
                if isinstance(v, (int, float)) and not isinstance(v, bool):
                    sv.timing[scene][k].append(float(v))
    return sv


def listing_pages(ds, page_size: int, sample: set[str]) -> dict[str, list[list[str]]]:
    """shard path -> pages of at most ``page_size`` uids: every sampled object under its
    geometry shard, or its first render shard, or 'no shard' when every stage failed."""
    by_shard: dict[str, list[str]] = defaultdict(list)
    for uid in sorted(sample):
        o = ds.objects[uid]
        shard = o.get("geometry") or next(iter(sorted(o.get("renders", {}).values())), None)
        by_shard[shard or "no shard"].append(uid)
    return {s: [u[i:i + page_size] for i in range(0, len(u), page_size)]
            for s, u in sorted(by_shard.items())}


def views_of(ds, scene: str) -> int | None:
    """Views per object of render set ``scene``, as the index records its poses."""
    poses = (ds.render_sets.get(scene) or {}).get("poses") or ds.config.get("poses") or {}
    v = poses.get("views")
    return int(v) if isinstance(v, (int, float)) and v > 0 else None


__all__ = ["GEOMETRY_HISTOGRAMS", "ReportOptions", "Survey", "failure_records",
           "geometry_values", "listing_pages", "per_view_extras", "render_seconds",
           "shown_surface_points", "source_mesh", "survey_index", "views_of"]
