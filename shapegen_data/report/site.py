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

Modules: ``data.py`` computes what is shown (the survey of the index, failures, geometry
values, the sample's listing pages), ``html.py`` writes the pages, ``workers.py`` is the
pool; this module writes the whole site and prunes what an earlier report left.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path
from typing import Callable

from ..shards import open_dataset, require_dataset
from .data import ReportOptions, failure_records, listing_pages, survey_index
from .html import (REPORT_TITLE, listing_name, object_page, report_file_name, write_failures,
                   write_listings, write_overview, write_stub)
from .sample import stratified_sample
from .workers import write_pages_and_read_values

ASSETS = Path(__file__).resolve().parent / "assets"
ASSET_FILES = ("three.report.min.js", "LICENSE-three.txt", "viewer.js", "report.css")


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

    fails = failure_records(ds)
    survey = survey_index(ds, {str(f.get("uid")) for f in fails})
    sample = stratified_sample(survey.strata, opts.objects)
    listings = listing_pages(ds, opts.page_size, sample)
    listing_of = {u: listing_name(s, k + 1) for s, pages_ in listings.items()
                  for k, p in enumerate(pages_) for u in p}
    uids = [u for u in sorted(sample) if ds.objects[u].get("geometry")
            or ds.objects[u].get("renders")]
    scan = sorted(survey.by_geometry.items())
    rows, values = write_pages_and_read_values(out, ds, dest, opts, listing_of, uids, scan,
                                               workers, progress)
    ds.close()
    by_uid = {r["uid"]: r for r in rows}
    for uid in sorted(sample):  # sampled objects that failed every stage: a stub page
        if uid not in by_uid:
            o = ds.objects[uid]
            by_uid[uid] = {"uid": uid, "file": report_file_name(uid),
                           "category": o.get("category"), "split": o.get("split"), "shard": None,
                           "failed_stages": sorted(ds.failures_of(uid)),
                           "listing": listing_of.get(uid), "no_page": True}
    write_listings(dest, listings, by_uid)
    n_failure_pages = write_failures(dest, fails, by_uid, opts)
    write_overview(dest, out, ds, by_uid, listings, fails, values, survey,
                   time.perf_counter() - t0)
    for uid in by_uid:
        if by_uid[uid].get("no_page"):
            write_stub(dest, by_uid[uid], ds.failures_of(uid))
    if earlier:
        _prune(dest, {r["file"] for r in by_uid.values()},
               {listing_name(s, k + 1) for s, pages_ in listings.items()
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


def _is_report(dest: Path) -> bool:
    """Whether ``dest`` holds a report written here before (its overview names itself)."""
    index = dest / "index.html"
    try:
        return index.is_file() and REPORT_TITLE in index.read_text(errors="replace")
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


__all__ = ["write_report", "ReportOptions", "object_page", "report_file_name"]
