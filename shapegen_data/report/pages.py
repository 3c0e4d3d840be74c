"""HTML of the report's pages (plain strings; every dynamic value escaped)."""

from __future__ import annotations

import html
import json
from typing import Iterable

from .. import __version__

esc = html.escape


def page(title: str, body: str, *, depth: int = 0, scripts: Iterable[str] = ()) -> str:
    """A whole page; ``depth`` is how many folders below the report's root it sits."""
    up = "../" * depth
    tags = "".join(f'<script src="{esc(s)}"></script>' for s in scripts)
    return (f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8">'
            f'<meta name="viewport" content="width=device-width, initial-scale=1">'
            f'<title>{esc(title)}</title><link rel="icon" href="data:,">'
            f'<link rel="stylesheet" href="{up}assets/report.css">{tags}</head><body>'
            f'<header><a href="{up}index.html">overview</a>'
            f'<a href="{up}failures-1.html">failures</a>'
            f'<span class="muted">shapegen {esc(__version__)} report</span></header>'
            f'<main>{body}</main></body></html>\n')


def table(header: list[str], rows: list[list], *, num_cols: Iterable[int] = (),
          cls: str = "") -> str:
    """A table; cells are escaped unless given as ``("raw", html)``."""
    nums = set(num_cols)

    def cell(i, v, tag):
        if isinstance(v, tuple) and len(v) == 2 and v[0] == "raw":
            text = v[1]
        else:
            text = esc("" if v is None else str(v))
        cls = ' class="num"' if i in nums and tag == "td" else ""
        return f"<{tag}{cls}>{text}</{tag}>"

    head = "".join(cell(i, h, "th") for i, h in enumerate(header))
    body = "".join("<tr>" + "".join(cell(i, v, "td") for i, v in enumerate(r)) + "</tr>"
                   for r in rows)
    c = f' class="{esc(cls)}"' if cls else ""
    return f"<table{c}><tr>{head}</tr>{body}</table>"


def pager(prefix: str, current: int, total: int) -> str:
    """Links to pages 1..total of ``{prefix}{n}.html``."""
    if total <= 1:
        return ""
    items = []
    for n in range(1, total + 1):
        if n == current:
            items.append(f"<span><b>{n}</b></span>")
        elif n in (1, total) or abs(n - current) <= 3:
            items.append(f'<a href="{esc(prefix)}{n}.html">{n}</a>')
        elif abs(n - current) == 4:
            items.append("<span>…</span>")
    return f'<div class="pager">page {current} of {total}: {"".join(items)}</div>'


def card(row: dict, *, up: str) -> str:
    """One object in a listing: thumbnail, uid, category, split."""
    name = esc(row["uid"])
    href = f'{up}objects/{esc(row["file"])}.html'
    img = (f'<img src="{up}objects/{esc(row["file"])}/{esc(row["thumb"])}" alt="{name}">'
           if row.get("thumb") else '<div class="noimg">no renders</div>')
    failed = " failed" if row.get("failed_stages") else ""
    fails = (f'<br><span class="err">failed: {esc(", ".join(row["failed_stages"]))}</span>'
             if row.get("failed_stages") else "")
    return (f'<div class="card{failed}"><a href="{href}">{img}</a><a href="{href}" '
            f'title="{name}">{name}</a><br>{esc(str(row.get("category", "")))} · '
            f'{esc(str(row.get("split", "")))}{fails}</div>')


def light_text(record) -> str:
    """A per-view light record (dict, list or array) as short pretty text."""
    if record is None:
        return ""

    def rnd(x):
        if isinstance(x, float):
            return round(x, 3)
        if isinstance(x, list):
            return [rnd(y) for y in x]
        if isinstance(x, dict):
            return {k: rnd(v) for k, v in x.items()}
        return x
    try:
        return json.dumps(rnd(record), sort_keys=True)
    except (TypeError, ValueError):
        return str(record)


__all__ = ["page", "table", "pager", "card", "light_text", "esc"]
