"""The report's worker pool: processes that read the geometry shards' attributes
(``data.geometry_values``) and write the sampled objects' pages (``html.object_page``), each
with its own reader (``open_dataset``); one process does both in turn when one worker is
asked for or there is too little to share.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
from dataclasses import asdict
from pathlib import Path

from tqdm import tqdm

from ..shards import open_dataset
from .data import GEOMETRY_HISTOGRAMS, ReportOptions, geometry_values
from .html import object_page, report_file_name

_WORKER: dict = {}  # one worker process's reader and settings (set by _init_worker)


def object_page_or_error_row(ds, uid: str, dest: Path, opts: ReportOptions,
                             listing: dict[str, str]) -> dict:
    """Write ``uid``'s page (``html.object_page``) -> its row; when its shard cannot be
    read, no page and a row whose ``report_errors`` say why (it is listed, the rest goes
    on). ``listing``: uid -> its listing page."""
    try:
        return object_page(ds, uid, dest, opts, listing.get(uid))
    except Exception as e:  # noqa: BLE001 - an unreadable shard: listed, the rest goes on
        info = ds.objects.get(uid, {})
        return {"uid": uid, "file": report_file_name(uid), "category": info.get("category"),
                "split": info.get("split"), "shard": info.get("geometry"),
                "listing": listing.get(uid), "failed_stages": [],
                "report_errors": [f"{type(e).__name__}: {e}"]}


def _init_worker(out: str, dest: str, opts: dict, listing: dict) -> None:
    _WORKER.update(ds=open_dataset(out), dest=Path(dest), opts=ReportOptions(**opts),
                   listing=listing)


def _write_pages(uids: list[str]) -> list[dict]:
    ds, dest, opts = _WORKER["ds"], _WORKER["dest"], _WORKER["opts"]
    rows = []
    for uid in uids:
        rows.append(object_page_or_error_row(ds, uid, dest, opts, _WORKER["listing"]))
    return rows


def _read_values(part: list[tuple[str, list[str]]]) -> dict:
    return geometry_values(_WORKER["ds"].root, part)


def write_pages_and_read_values(out: Path, ds, dest: Path, opts: ReportOptions,
                                listing_of: dict[str, str], uids: list[str],
                                scan: list[tuple[str, list[str]]], workers: int = 0,
                                progress: bool | None = None) -> tuple[list[dict], dict]:
    """The pages of ``uids`` written and the histogram attributes of every object of the
    geometry shards ``scan`` ((shard, its uids) each) read, by ``workers`` processes (0:
    one per core, at most 8) -> (the pages' rows, {attribute: [values], "unreadable":
    [(shard, cause)]}). ``ds``: the caller's reader, used when one process does it all."""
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
            rows.append(object_page_or_error_row(ds, u, dest, opts, listing_of))
            bar.update(1)
    else:
        ctx = mp.get_context("spawn")  # no inherited h5py handles or threads
        with ctx.Pool(n_workers, initializer=_init_worker,
                      initargs=(str(out), str(dest), asdict(opts), listing_of)) as pool:
            for n, v in zip([len(p) for p in scan_parts],
                            pool.imap(_read_values, scan_parts)):
                add_values(v)
                bar.update(n)
            for part in pool.imap_unordered(_write_pages, chunks):
                rows.extend(part)
                bar.update(len(part))
    bar.close()
    return rows, values


__all__ = ["object_page_or_error_row", "write_pages_and_read_values"]
