"""The report's HTML: one object's page, the shard listings, the failure pages, the
overview and the stub page of an object with nothing built; each written into the report
folder DEST from the values ``data.py`` computes (file layout: ``site.py``'s docstring).
"""

from __future__ import annotations

import json
import re
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from . import images, meshdata
from .data import (GEOMETRY_HISTOGRAMS, ReportOptions, Survey, per_view_extras,
                   render_seconds, shown_surface_points, source_mesh, views_of)
from .pages import card, esc, light_text, page, pager, table

#: The overview's title starts with this: how an earlier report in a folder is known.
REPORT_TITLE = "shapegen report: "


def report_file_name(text: str) -> str:
    """A file name for a uid, scene or shard stem in the report: every character outside
    A-Z a-z 0-9 ``_ . -`` becomes ``_`` (one for one; ``_`` for an empty name). uids are
    HDF5-safe already (``sources.safe_name``), so this only guards an odd one."""
    return re.sub(r"[^A-Za-z0-9_.-]", "_", text) or "_"


def listing_name(shard: str, n: int) -> str:
    """The file of page ``n`` (from 1) of a shard's listing, relative to DEST."""
    stem = report_file_name(shard.replace("/", "-").removesuffix(".h5"))
    return f"shards/{stem}-{n}.html"


# --------------------------------------------------------------------------- one object
def _scene_section(ds, uid: str, scene: str, obj_dir: Path, opts: ReportOptions,
                   row: dict) -> str:
    """One scene's part of an object's page (its view sheet and thumbnail written into
    ``obj_dir``); records the scene's views and render seconds in ``row``."""
    r = ds.renders(uid, scene)
    n = int(r["rgb"].shape[0])
    sheet = obj_dir / f"{report_file_name(scene)}.jpg"
    tile, ranges = images.view_sheet(r["rgb"], r["depth"], r["normal"], r["mask"], opts.tile,
                                     sheet)
    if "thumb" not in row:
        images.thumbnail(r["rgb"][0], 112, obj_dir / "thumb.jpg")
        row["thumb"] = "thumb.jpg"
    row.setdefault("timing", {})[scene] = render_seconds(ds, uid, scene, r.get("attrs", {}))
    row.setdefault("views", {})[scene] = n
    src = f"{report_file_name(row['file'])}/{sheet.name}"
    rows = []
    for v in range(n):
        strip = (f'<div class="strip" style="width:{4 * tile}px;height:{tile}px">'
                 f'<img src="{esc(src)}" alt="{esc(scene)} view {v}" '
                 f'style="margin-top:-{v * tile}px"></div>')
        lo, hi = ranges[v]
        scale = (f'{lo:.3f} <span class="scale" title="near (yellow) to far (purple)"></span>'
                 f' {hi:.3f}' if hi > 0 else '<span class="muted">no object pixels</span>')
        extras = per_view_extras(r, v, n)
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
    fname = report_file_name(uid)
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
            src, note = (source_mesh(ds.meta.get("root"), info, attrs) if opts.source
                         else (None, "source mesh: left out (--no-source)"))
            src_entry = meshdata.mesh_entry(*src, opts.mesh_faces) if src else None
            sp = g["surface_points"]
            pts = shown_surface_points(sp, opts.points)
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


# --------------------------------------------------------------------------- whole site
def write_stub(dest: Path, row: dict, fails: dict) -> None:
    """The page of a sampled object that failed every stage: its failures alone."""
    body = (f"<h1>{esc(row['uid'])}</h1><p>category {esc(str(row.get('category')))} · split "
            f"{esc(str(row.get('split')))}: nothing was built for this object.</p>"
            + table(["stage", "cause"], [[s, f.get("error", "")] for s, f in
                                         sorted(fails.items())]))
    (dest / "objects" / f"{row['file']}.html").write_text(page(row["uid"], body, depth=1))


def write_listings(dest: Path, listings: dict, by_uid: dict) -> None:
    """Every shard's listing pages (``data.listing_pages``), a card per object of
    ``by_uid`` (uid -> its row)."""
    for shard, pages_ in listings.items():
        for k, uids in enumerate(pages_):
            name = listing_name(shard, k + 1)
            prefix = Path(listing_name(shard, 1)).name.removesuffix("1.html")
            cards = "".join(card(by_uid[u], up="../") for u in uids if u in by_uid)
            body = (f"<h1>shard {esc(shard)}</h1><p>{sum(len(p) for p in pages_)} objects"
                    f"</p>{pager(prefix, k + 1, len(pages_))}<div class=cards>{cards}</div>"
                    f"{pager(prefix, k + 1, len(pages_))}")
            (dest / name).write_text(page(f"shard {shard}", body, depth=1))


def write_failures(dest: Path, fails: list[dict], by_uid: dict, opts: ReportOptions) -> int:
    """The failure pages failures-1.html ...; -> how many were written."""
    per = max(opts.page_size * 2, 1)
    chunks = [fails[i:i + per] for i in range(0, len(fails), per)] or [[]]
    for k, recs in enumerate(chunks):
        rows = []
        for f in recs:
            uid = str(f.get("uid"))
            link = (f'<a href="objects/{esc(report_file_name(uid))}.html">{esc(uid)}</a>'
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


def _sample_rows(strata: dict, by_uid: dict) -> list[list]:
    """One row per stratum (category, split, failed): objects, and pages in the sample."""
    total, pages_ = Counter(strata.values()), Counter(strata[u] for u in by_uid if u in strata)
    return [[c, sp, "yes" if f else "no", n, pages_.get((c, sp, f), 0)]
            for (c, sp, f), n in sorted(total.items())]


def write_overview(dest: Path, out: Path, ds, by_uid: dict, listings: dict,
                    fails: list[dict], values: dict, survey: Survey, seconds: float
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
        return (("raw", f'<a href="objects/{esc(report_file_name(uid))}.html">{esc(uid)}</a>')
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
        views = views_of(ds, sc)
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
    shard_rows = [[("raw", f'<a href="{listing_name(s, 1)}">{esc(s)}</a>') if s in listings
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
    (dest / "index.html").write_text(page(f"{REPORT_TITLE}{out}", body))


__all__ = ["REPORT_TITLE", "listing_name", "object_page", "report_file_name",
           "write_failures", "write_listings", "write_overview", "write_stub"]
