"""`shapegen report OUT --out DIR`: a static site of a dataset that opens from disk.

Layout of DIR:
    index.html                     overview of every object: counts per category and split,
                                   size, failures, histograms of geometry attributes and
                                   render timings, the sample of object pages
    failures-<n>.html              every failure (stage, class, cause), paginated
    shards/<kind>-<stem>-<n>.html  the sampled objects of one shard, paginated, thumbnails
    objects/<uid>.html             one sampled object: geometry attributes, 3D view, each
                                   scene's views (RGB, depth with its scale, normals, mask,
                                   angles, lights)
    objects/<uid>/                 thumb.jpg, <scene>.jpg (a sheet of every view), mesh.js
    assets/                        three.js (MIT, LICENSE-three.txt), viewer.js, report.css

Object pages go to a stratified sample (`sample.py`; ``ReportOptions.objects``, every object
of a dataset no larger than that): a page costs tens of milliseconds and about 180 kB, and a
million of them would take hours and a disk. The overview's counts come from the index and
its histograms from the shards' group attributes (read per shard, no array decoded), so they
cover every object whatever the sample. Worker processes, each with its own reader
(``open_dataset``), read the shards' attributes and write the object pages; the overview and
listings are written last from what they return.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import re
import shutil
import time
from collections import Counter, defaultdict
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import h5py
import numpy as np
from tqdm import tqdm

from ..geometry.normalize import load_mesh
from ..shards import open_dataset, require_dataset
from . import images, meshdata
from .pages import card, esc, light_text, page, pager, table
from .sample import DEFAULT_OBJECTS, stratified_sample

ASSETS = Path(__file__).resolve().parent / "assets"
ASSET_FILES = ("three.report.min.js", "LICENSE-three.txt", "viewer.js", "report.css")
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


@dataclass(frozen=True)
class ReportOptions:
    """tile: pixels per image in the view sheets; mesh_faces: faces shown per mesh (display
    decimation); points: surface points shown; page_size: objects per listing page;
    objects: object pages (a stratified sample; 0: one for every object)."""

    tile: int = 96
    mesh_faces: int = 10_000
    points: int = 4000
    page_size: int = 200
    source: bool = True
    objects: int = DEFAULT_OBJECTS


def safe_name(uid: str) -> str:
    """A file name for ``uid`` (uids are HDF5-safe already; this keeps any odd one safe)."""
    return re.sub(r"[^A-Za-z0-9_.-]", "_", uid) or "_"


# --------------------------------------------------------------------------- one object
def _source_mesh(root: str | None, info: dict, attrs: dict) -> tuple[tuple | None, str]:
    """The source mesh in the normalized frame -> ((vertices, faces) or None, note)."""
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


def _per_view_extras(r: dict, v: int, n: int) -> dict:
    """Per-view records beyond the images: every per-view list attribute named for lights
    (``lights``: the plan's draws, or a fuller light record) and any per-view array a newer
    writer adds; absent ones are skipped."""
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


def _scene_section(ds, uid: str, scene: str, obj_dir: Path, opts: ReportOptions,
                   row: dict) -> str:
    r = ds.renders(uid, scene)
    n = int(r["rgb"].shape[0])
    sheet = obj_dir / f"{safe_name(scene)}.jpg"
    tile, ranges = images.view_sheet(r["rgb"], r["depth"], r["normal"], r["mask"], opts.tile,
                                     sheet)
    if "thumb" not in row:
        images.thumbnail(r["rgb"][0], 112, obj_dir / "thumb.jpg")
        row["thumb"] = "thumb.jpg"
    attrs = r.get("attrs", {})
    # Render seconds: the shard's attribute where a writer keeps it, else the index entry's.
    timing = attrs.get("timing")
    if not isinstance(timing, dict):
        timing = ds.info(uid).get("render_timing", {}).get(scene, {})
    row.setdefault("timing", {})[scene] = {k: float(v) for k, v in timing.items()
                                           if isinstance(v, (int, float))}
    row.setdefault("views", {})[scene] = n
    src = f"{safe_name(row['file'])}/{sheet.name}"
    rows = []
    for v in range(n):
        strip = (f'<div class="strip" style="width:{4 * tile}px;height:{tile}px">'
                 f'<img src="{esc(src)}" alt="{esc(scene)} view {v}" '
                 f'style="margin-top:-{v * tile}px"></div>')
        lo, hi = ranges[v]
        scale = (f'{lo:.3f} <span class="scale" title="near (yellow) to far (purple)"></span>'
                 f' {hi:.3f}' if hi > 0 else '<span class="muted">no object pixels</span>')
        extras = _per_view_extras(r, v, n)
        lights = "".join(f"<pre class=light>{esc(k)}: {esc(light_text(x))}</pre>"
                         for k, x in extras.items())
        rows.append([v, ("raw", strip), f"{float(r['azimuth'][v]):.2f}",
                     f"{float(r['elevation'][v]):.2f}", ("raw", scale),
                     ("raw", lights or '<span class="muted">none recorded</span>')])
    K = np.asarray(r["K"])
    t = ", ".join(f"{k} {v:.2f} s" for k, v in row["timing"][scene].items())
    head = (f'<h2 id="scene-{esc(scene)}">scene {esc(scene)}</h2><p>{n} views of '
            f'{r["rgb"].shape[1]}×{r["rgb"].shape[2]} px; focal length {K[0, 0]:.1f} px; '
            f'render time: {esc(t) or "not recorded"}. Columns: RGB | depth (planar z, '
            f'colour over the view\'s own min to max) | normals (camera frame) | mask.</p>')
    return head + table(["view", "RGB | depth | normals | mask", "azimuth °", "elevation °",
                         "depth min … max", "light record"], rows, cls="views")


def _num(v) -> str:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return str(v)
    return f"{v:,}" if isinstance(v, int) else f"{v:.6g}"


def object_page(ds, uid: str, dest: Path, opts: ReportOptions, listing: str | None = None
                ) -> dict:
    """Write objects/<uid>.html and its files; -> the row the overview and listings use."""
    info = ds.info(uid)
    fname = safe_name(uid)
    obj_dir = dest / "objects" / fname
    obj_dir.mkdir(parents=True, exist_ok=True)
    row: dict = {"uid": uid, "file": fname, "category": info.get("category"),
                 "category_name": info.get("category_name"), "split": info.get("split"),
                 "shard": info.get("geometry") or next(iter(info.get("renders", {}).values()),
                                                       None),
                 "failed_stages": sorted(ds.failures_of(uid)),
                 "listing": listing}
    parts, errors = [], []
    geo_html = '<p class="muted">no geometry (see the failures below)</p>'
    viewer = ""
    if info.get("geometry"):
        try:
            g = ds.geometry(uid, ("mesh_vertices", "mesh_faces", "surface_points"))
            attrs = g["attrs"]
            row["attrs"] = {k: attrs[k] for k, *_ in GEOMETRY_HISTOGRAMS if k in attrs
                            and isinstance(attrs[k], (int, float))}
            wt = meshdata.mesh_entry(g["mesh_vertices"], g["mesh_faces"], opts.mesh_faces)
            src, note = (_source_mesh(ds.meta.get("root"), info, attrs) if opts.source
                         else (None, "source mesh: left out (--no-source)"))
            src_entry = meshdata.mesh_entry(*src, opts.mesh_faces) if src else None
            sp = g["surface_points"]
            rng = np.random.default_rng(0)
            pts = sp[np.sort(rng.choice(len(sp), min(opts.points, len(sp)), replace=False))]
            meshdata.write_mesh_script(obj_dir / "mesh.js", wt, src_entry, pts, note)
            shown = [f"watertight {wt['faces']:,} of {wt['faces_total']:,} faces"]
            if src_entry:
                shown.append(f"source {src_entry['faces']:,} of {src_entry['faces_total']:,}")
            shown.append(f"{len(pts):,} of {len(sp):,} surface points")
            viewer = (
                '<h2>3D view</h2><div class="toggles">'
                '<label><input type="checkbox" data-part="watertight" checked> watertight</label>'
                '<label><input type="checkbox" data-part="source" checked> source</label>'
                '<label><input type="checkbox" data-part="points" checked> surface points'
                '</label><label><input type="checkbox" data-layout="beside" checked> side by '
                f'side</label></div><div id="viewer" class="viewer"></div>'
                f'<p class="muted">{esc("; ".join(shown))}. {esc(note)} Drag to turn, '
                'scroll to zoom. Normalized object frame (longest side 1, +y up).</p>'
                f'<script src="{esc(fname)}/mesh.js"></script>'
                '<script>shapegenViewer("viewer");</script>')
            keys = sorted(k for k, v in attrs.items() if isinstance(v, (int, float, str))
                          and k not in ("source_sha256",))
            key_attrs = [(k, attrs[k]) for k in ("fidelity_within_0_01", "fidelity_mean",
                                                 "watertight_offset", "mesh_faces",
                                                 "source_faces", "mesh_genus") if k in attrs]
            geo_html = ("<p>" + " · ".join(f"{esc(k)} <b>{esc(_num(v))}</b>"
                                          for k, v in key_attrs) + "</p>"
                        + f"<details><summary>all {len(keys)} geometry attributes</summary>"
                        + table(["attribute", "value"], [[k, _num(attrs[k])] for k in keys])
                        + "</details>")
        except Exception as e:  # noqa: BLE001 - one broken object must not stop the report
            errors.append(f"geometry: {type(e).__name__}: {e}")
    parts.append(f"<h2>geometry</h2>{geo_html}{viewer}")
    for scene in sorted(info.get("renders", {})):
        try:
            parts.append(_scene_section(ds, uid, scene, obj_dir, opts, row))
        except Exception as e:  # noqa: BLE001
            errors.append(f"scene {scene}: {type(e).__name__}: {e}")
    fails = ds.failures_of(uid)
    if fails:
        parts.append("<h2>failures</h2>" + table(
            ["stage", "cause"], [[st, f.get("error", "")] for st, f in sorted(fails.items())]))
    if errors:
        row["report_errors"] = errors
        parts.append('<h2 class="err">could not be shown</h2>'
                     + "".join(f"<p class=err>{esc(e)}</p>" for e in errors))
    shard_link = (f'<a href="../{esc(row["listing"])}">{esc(str(row["shard"]))}</a>'
                  if row.get("listing") else esc(str(row["shard"])))
    head = (f"<h1>{esc(uid)}</h1><p>{esc(str(info.get('dataset', '')))} · category "
            f"{esc(str(info.get('category', '')))} {esc(str(info.get('category_name') or ''))}"
            f" · split {esc(str(info.get('split', '')))} · shard {shard_link} · source "
            f"{esc(str(info.get('source_path', '')))}</p>")
    (dest / "objects" / f"{fname}.html").write_text(
        page(uid, head + "".join(parts), depth=1,
             scripts=["../assets/three.report.min.js", "../assets/viewer.js"]))
    return row


# --------------------------------------------------------------------------- workers
_WORKER: dict = {}


def _init_worker(out: str, dest: str, opts: dict, listing: dict) -> None:
    _WORKER.update(ds=open_dataset(out), dest=Path(dest), opts=ReportOptions(**opts),
                   listing=listing)


def _run_chunk(uids: list[str]) -> list[dict]:
    ds, dest, opts = _WORKER["ds"], _WORKER["dest"], _WORKER["opts"]
    rows = []
    for uid in uids:
        rows.append(_one(ds, uid, dest, opts, _WORKER["listing"]))
    return rows


def _scan_worker(part: list[tuple[str, list[str]]]) -> dict:
    return geometry_values(_WORKER["ds"].root, part)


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
            with h5py.File(Path(out) / rel, "r") as f:
                groups = f["objects"]
                for uid in uids:
                    g = groups[uid]
                    a = g.attrs
                    for k in keys:
                        v = a.get(k)
                        if v is None and k == "mesh_faces" and "mesh_faces" in g:
                            v = g["mesh_faces"].shape[0]
                        if isinstance(v, (int, float, np.integer, np.floating)) and \
                                not isinstance(v, (bool, np.bool_)):
                            vals[k].append(float(v))
        except (OSError, KeyError) as e:  # the listings' pages say more; the rest goes on
            vals["unreadable"].append((rel, f"{type(e).__name__}: {e}"))
    return vals


def _one(ds, uid, dest, opts, listing) -> dict:
    try:
        return object_page(ds, uid, dest, opts, listing.get(uid))
    except Exception as e:  # noqa: BLE001 - an unreadable shard: listed, the rest goes on
        info = ds.objects.get(uid, {})
        return {"uid": uid, "file": safe_name(uid), "category": info.get("category"),
                "split": info.get("split"), "shard": info.get("geometry"),
                "listing": listing.get(uid), "failed_stages": [],
                "report_errors": [f"{type(e).__name__}: {e}"]}


# --------------------------------------------------------------------------- whole site
def _failures(ds) -> list[dict]:
    """The failures the index still remembers (uid, stage, error, class, attempts);
    failures.jsonl is their appended log, with the failures since retried."""
    recs = [{"uid": uid, "stage": st, "error": f.get("error", ""),
             "class": f.get("class", "input"), "attempts": int(f.get("attempts", 1))}
            for uid, stages in ds.failures().items() for st, f in stages.items()]
    return sorted(recs, key=lambda r: (str(r.get("stage")), str(r.get("uid"))))


@dataclass
class _Survey:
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


def _survey(ds, failed: set[str]) -> _Survey:
    """One streamed pass over the index's entries (a million objects are read once, and
    no entry is kept)."""
    sv = _Survey({}, {}, defaultdict(list), Counter(),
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


def _listing_pages(ds, opts: ReportOptions, sample: set[str]) -> dict[str, list[list[str]]]:
    """shard path -> pages of uids: every sampled object under its geometry shard, or its
    first render shard, or 'no shard' when every stage failed."""
    by_shard: dict[str, list[str]] = defaultdict(list)
    for uid in sorted(sample):
        o = ds.objects[uid]
        shard = o.get("geometry") or next(iter(sorted(o.get("renders", {}).values())), None)
        by_shard[shard or "no shard"].append(uid)
    return {s: [u[i:i + opts.page_size] for i in range(0, len(u), opts.page_size)]
            for s, u in sorted(by_shard.items())}


def _listing_name(shard: str, n: int) -> str:
    stem = safe_name(shard.replace("/", "-").removesuffix(".h5"))
    return f"shards/{stem}-{n}.html"


def write_report(out: str | Path, dest: str | Path, *, workers: int = 0,
                 options: ReportOptions | None = None, progress: bool | None = None,
                 echo: Callable[[str], None] = print) -> int:
    """Write the report of dataset ``out`` into ``dest``; -> exit status (1 if some object
    could not be shown, its page says why)."""
    out, dest = Path(out), Path(dest)
    opts = options or ReportOptions()
    require_dataset(out)
    t0 = time.perf_counter()
    ds = open_dataset(out)
    earlier = _is_report(dest)  # only then is what this run does not write pruned
    dest.mkdir(parents=True, exist_ok=True)
    (dest / "assets").mkdir(exist_ok=True)
    (dest / "shards").mkdir(exist_ok=True)
    (dest / "objects").mkdir(exist_ok=True)
    for name in ASSET_FILES:
        shutil.copyfile(ASSETS / name, dest / "assets" / name)

    fails = _failures(ds)
    survey = _survey(ds, {str(f.get("uid")) for f in fails})
    sample = stratified_sample(survey.strata, opts.objects)
    listings = _listing_pages(ds, opts, sample)
    listing_of = {u: _listing_name(s, k + 1) for s, pages_ in listings.items()
                  for k, p in enumerate(pages_) for u in p}
    uids = [u for u in sorted(sample) if ds.objects[u].get("geometry")
            or ds.objects[u].get("renders")]
    scan = sorted(survey.by_geometry.items())
    n_workers = workers or min(os.cpu_count() or 1, 8)
    chunk = max(1, min(16, math.ceil(len(uids) / max(n_workers * 4, 1))))
    chunks = [uids[i:i + chunk] for i in range(0, len(uids), chunk)]
    per = max(1, min(32, math.ceil(len(scan) / max(n_workers * 4, 1))))
    scan_parts = [scan[i:i + per] for i in range(0, len(scan), per)]
    rows: list[dict] = []
    values: dict = {k: [] for k, *_ in GEOMETRY_HISTOGRAMS}
    values["unreadable"] = []

    def add_values(v: dict) -> None:
        for k, x in v.items():
            values[k].extend(x)

    bar = tqdm(total=len(uids) + len(scan), desc="report", unit="item", dynamic_ncols=True,
               disable=None if progress is None else not progress)
    if n_workers <= 1 or len(chunks) + len(scan_parts) <= 1:
        for part in scan_parts:
            add_values(geometry_values(out, part))
            bar.update(len(part))
        for u in uids:
            rows.append(_one(ds, u, dest, opts, listing_of))
            bar.update(1)
    else:
        ctx = mp.get_context("spawn")  # no inherited h5py handles or threads
        with ctx.Pool(n_workers, initializer=_init_worker,
                      initargs=(str(out), str(dest), asdict(opts), listing_of)) as pool:
            for n, v in zip([len(p) for p in scan_parts],
                            pool.imap(_scan_worker, scan_parts)):
                add_values(v)
                bar.update(n)
            for part in pool.imap_unordered(_run_chunk, chunks):
                rows.extend(part)
                bar.update(len(part))
    bar.close()
    ds.close()
    by_uid = {r["uid"]: r for r in rows}
    for uid in sorted(sample):  # sampled objects that failed every stage: a stub page
        if uid not in by_uid:
            o = ds.objects[uid]
            by_uid[uid] = {"uid": uid, "file": safe_name(uid), "category": o.get("category"),
                           "split": o.get("split"), "shard": None,
                           "failed_stages": sorted(ds.failures_of(uid)),
                           "listing": listing_of.get(uid), "no_page": True}
    _write_listings(dest, listings, by_uid)
    n_failure_pages = _write_failures(dest, fails, by_uid, opts)
    _write_overview(dest, out, ds, by_uid, listings, fails, values, survey,
                    time.perf_counter() - t0)
    for uid in by_uid:
        if by_uid[uid].get("no_page"):
            _write_stub(dest, by_uid[uid], ds.failures_of(uid))
    if earlier:
        _prune(dest, {r["file"] for r in by_uid.values()},
               {_listing_name(s, k + 1) for s, pages_ in listings.items()
                for k in range(len(pages_))}, n_failure_pages)
    broken = [r for r in by_uid.values() if r.get("report_errors")]
    for r in broken[:10]:
        echo(f"report: {r['uid']}: {'; '.join(r['report_errors'])}")
    for rel, cause in values["unreadable"][:10]:
        echo(f"report: {out / rel}: attributes unreadable ({cause})")
    echo(f"report: {len(uids)} object pages (of {len(survey.strata)} objects), "
         f"{len(fails)} failures, "
         f"{sum(len(p) for p in listings.values())} listing pages in "
         f"{time.perf_counter() - t0:.1f} s -> {dest / 'index.html'}")
    return 1 if broken or values["unreadable"] else 0


_REPORT_TITLE = "shapegen report: "  # the overview's title: how an earlier report is known


def _is_report(dest: Path) -> bool:
    """Whether ``dest`` holds a report written here before (its overview names itself)."""
    index = dest / "index.html"
    try:
        return index.is_file() and _REPORT_TITLE in index.read_text(errors="replace")
    except OSError:
        return False


def _prune(dest: Path, files: set[str], listings: set[str], failure_pages: int) -> None:
    """Remove what an earlier report into ``dest`` left that this one did not write: the
    pages (objects/<name>.html) and folders (objects/<name>/ holding only .jpg and mesh.js
    files) of objects no longer in the dataset, shard listings (shards/*-N.html) and failure
    pages (failures-N.html) past the current count. Nothing else is touched: other files,
    folders with anything else in them, links."""
    def ours(folder: Path) -> bool:
        return all(p.is_file() and not p.is_symlink()
                   and (p.suffix == ".jpg" or p.name == "mesh.js") for p in folder.iterdir())

    for path in (dest / "objects").iterdir():
        if path.is_symlink():
            continue
        if path.is_file() and path.suffix == ".html" and path.stem not in files:
            path.unlink()
        elif path.is_dir() and path.name not in files and ours(path):
            shutil.rmtree(path)
    for path in (dest / "shards").glob("*-*.html"):
        if (path.is_file() and not path.is_symlink()
                and path.stem.rsplit("-", 1)[-1].isdigit()
                and f"shards/{path.name}" not in listings):
            path.unlink()
    for path in dest.glob("failures-*.html"):
        n = path.name.removeprefix("failures-").removesuffix(".html")
        if path.is_file() and not path.is_symlink() and n.isdigit() and \
                not 1 <= int(n) <= failure_pages:
            path.unlink()


def _write_stub(dest: Path, row: dict, fails: dict) -> None:
    body = (f"<h1>{esc(row['uid'])}</h1><p>category {esc(str(row.get('category')))} · split "
            f"{esc(str(row.get('split')))}: nothing was built for this object.</p>"
            + table(["stage", "cause"], [[s, f.get("error", "")] for s, f in
                                         sorted(fails.items())]))
    (dest / "objects" / f"{row['file']}.html").write_text(page(row["uid"], body, depth=1))


def _write_listings(dest: Path, listings: dict, by_uid: dict) -> None:
    for shard, pages_ in listings.items():
        for k, uids in enumerate(pages_):
            name = _listing_name(shard, k + 1)
            prefix = Path(_listing_name(shard, 1)).name.removesuffix("1.html")
            cards = "".join(card(by_uid[u], up="../") for u in uids if u in by_uid)
            body = (f"<h1>shard {esc(shard)}</h1><p>{sum(len(p) for p in pages_)} objects"
                    f"</p>{pager(prefix, k + 1, len(pages_))}<div class=cards>{cards}</div>"
                    f"{pager(prefix, k + 1, len(pages_))}")
            (dest / name).write_text(page(f"shard {shard}", body, depth=1))


def _write_failures(dest: Path, fails: list[dict], by_uid: dict, opts: ReportOptions) -> int:
    """The failure pages failures-1.html ...; -> how many were written."""
    per = max(opts.page_size * 2, 1)
    chunks = [fails[i:i + per] for i in range(0, len(fails), per)] or [[]]
    for k, recs in enumerate(chunks):
        rows = []
        for f in recs:
            uid = str(f.get("uid"))
            link = (f'<a href="objects/{esc(safe_name(uid))}.html">{esc(uid)}</a>'
                    if uid in by_uid else esc(uid))
            rows.append([("raw", link), f.get("stage"), f.get("class", ""),
                         f.get("attempts", ""), f.get("error", "")])
        body = (f"<h1>failures</h1><p>{len(fails)} failure records (one per object and "
                f"stage)</p>{pager('failures-', k + 1, len(chunks))}"
                + (table(["object", "stage", "class", "attempts", "cause"], rows)
                   if rows else "<p>none</p>")
                + pager("failures-", k + 1, len(chunks)))
        (dest / f"failures-{k + 1}.html").write_text(page("failures", body))
    return len(chunks)


def _size(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB", "TB"):
        if n < 1000 or unit == "TB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1000
    return str(n)


def _views_of(ds, scene: str) -> int | None:
    """Views per object of render set ``scene``, as the index records its poses."""
    poses = (ds.render_sets.get(scene) or {}).get("poses") or ds.config.get("poses") or {}
    v = poses.get("views")
    return int(v) if isinstance(v, (int, float)) and v > 0 else None


def _sample_rows(strata: dict, by_uid: dict) -> list[list]:
    """One row per stratum (category, split, failed): objects, and pages in the sample."""
    total, pages_ = Counter(strata.values()), Counter(strata[u] for u in by_uid if u in strata)
    return [[c, sp, "yes" if f else "no", n, pages_.get((c, sp, f), 0)]
            for (c, sp, f), n in sorted(total.items())]


def _write_overview(dest: Path, out: Path, ds, by_uid: dict, listings: dict,
                    fails: list[dict], values: dict, survey: "_Survey", seconds: float
                    ) -> None:
    """The overview: counts from the index (``survey``, every object) and histograms of
    ``values`` (every object's geometry attributes) and of the index's render timings,
    whatever the sample (``by_uid``)."""
    shards = ds.shards()
    n_objects = len(survey.strata)
    splits = sorted({sp for _, sp, _ in survey.strata.values()})
    per_cat: dict[str, Counter] = defaultdict(Counter)
    for cat, sp, _ in survey.strata.values():
        per_cat[cat][sp] += 1
    names = survey.names
    cat_rows = [[c, names.get(c, "")] + [per_cat[c].get(s, 0) for s in splits]
                + [sum(per_cat[c].values())] for c in sorted(per_cat)]
    cat_rows.append(["all", ""] + [sum(per_cat[c].get(s, 0) for c in per_cat) for s in splits]
                    + [n_objects])
    size = Counter()
    for s in shards:
        size[s["path"].rsplit("/", 1)[0]] += int(s.get("bytes", 0))
    size_rows = [[k, sum(1 for s in shards if s["path"].startswith(k + "/")),
                  _size(v)] for k, v in sorted(size.items())]
    size_rows.append(["all", len(shards), _size(sum(size.values()))])
    rendered = {sc: ds.count(f"render:{sc}") for sc in ds.scenes}

    stage_counts = Counter((f.get("stage"), f.get("class", "")) for f in fails)
    fail_rows = [[st, cl, n] for (st, cl), n in sorted(stage_counts.items(),
                                                        key=lambda x: str(x))]
    def uid_link(uid: str) -> tuple | str:
        return (("raw", f'<a href="objects/{esc(safe_name(uid))}.html">{esc(uid)}</a>')
                if uid in by_uid else uid)

    first = [[uid_link(str(f.get("uid"))), f.get("stage"), f.get("error", "")]
             for f in fails[:15]]

    hists = []
    for key, title, logx in GEOMETRY_HISTOGRAMS:
        hists.append(images.histogram_svg(values.get(key, []), title, log=logx))
    timing_rows = []
    for sc in ds.scenes:
        # Render seconds per step, as the build recorded them in the index (run-specific,
        # so not in the shards); every rendered object, not only the sampled ones.
        steps = survey.timing.get(sc, {})
        views = _views_of(ds, sc)
        if steps.get("total_s"):
            hists.append(images.histogram_svg(steps["total_s"],
                                              f"render time per object, {sc} (s)", log=True))
            if views:
                hists.append(images.histogram_svg([t / views for t in steps["total_s"]],
                                                  f"render time per view, {sc} (s)",
                                                  log=True))
        for k in sorted(steps):
            vals = np.asarray(steps[k], np.float64)
            if vals.size:
                timing_rows.append([sc, k, vals.size, f"{vals.mean():.3f}",
                                    f"{np.median(vals):.3f}", f"{np.percentile(vals, 95):.3f}",
                                    f"{vals.sum() / 3600:.2f}"])
    shard_rows = [[("raw", f'<a href="{_listing_name(s, 1)}">{esc(s)}</a>') if s in listings
                   else s, n, sum(len(p) for p in listings.get(s, [])), len(listings.get(s, []))]
                  for s, n in sorted(survey.in_shard.items())]
    idx = ds.meta  # config, config_hash, source, root, versions
    cfg = idx.get("config", {})
    body = (
        f"<h1>dataset {esc(str(out))}</h1>"
        f"<p>{n_objects} objects ({len(ds.uids)} with data), source "
        f"{esc(str(idx.get('source', '')))}, root {esc(str(idx.get('root', '')))}, config "
        f"{esc(str(idx.get('config_hash', '')))}; render sets: "
        + esc(", ".join(f"{k} ({v} objects)" for k, v in rendered.items()) or "none")
        + f". Report written in {seconds:.1f} s.</p>"
        "<h2>objects per category and split</h2>"
        + table(["category", "name"] + splits + ["all"], cat_rows,
                num_cols=range(2, 3 + len(splits)))
        + "<h2>dataset size</h2>" + table(["shards in", "shards", "bytes"], size_rows,
                                          num_cols=(1, 2))
        + f'<h2>failures</h2><p>{len(fails)} records; <a href="failures-1.html">all '
          f'failures</a></p>'
        + (table(["stage", "class", "count"], fail_rows, num_cols=(2,))
           + table(["object", "stage", "cause"], first) if fails else "<p>none</p>")
        + "<h2>geometry and render time</h2><div class=hists>" + "".join(hists) + "</div>"
        + ("<h3>render timings (seconds per object)</h3>" + table(
            ["scene", "step", "objects", "mean", "median", "p95", "total (h)"], timing_rows,
            num_cols=range(2, 7)) if timing_rows else
           "<p class=muted>render timings: not recorded in this dataset (no index entry "
           "has a <code>render_timing</code>)</p>")
        + f"<h2>object pages</h2><p>{len(by_uid)} of {n_objects} objects have a page: a "
          f"sample stratified by category, split and failure (counts and histograms above "
          f"cover every object).</p>"
        + table(["category", "split", "failed", "objects", "pages"],
                _sample_rows(survey.strata, by_uid), num_cols=(3, 4))
        + "<h2>shards</h2>" + table(["shard", "objects", "sampled", "pages"], shard_rows,
                                    num_cols=(1, 2, 3))
        + "<h2>build configuration</h2><pre>"
        + esc(json.dumps(cfg, indent=1, sort_keys=True, default=str)[:20000]) + "</pre>")
    (dest / "index.html").write_text(page(f"{_REPORT_TITLE}{out}", body))


__all__ = ["write_report", "ReportOptions", "object_page", "safe_name"]
