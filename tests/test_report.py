"""`shapegen report`: the site's pages and files, and the site in a real headless Chromium
(Debian's package; installed with apt-get when absent, the test skipped only where it cannot
be): no console errors, thumbnails load, the 3D view draws the meshes."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from browser import Browser, ensure_chromium
from report_data import BROKEN_UID, dataset_with_failure, demo_dataset
from shapegen_data.cli import main
from shapegen_data.report import images, meshdata
from shapegen_data.shards import open_dataset


pytestmark = pytest.mark.slow  # renders with Cycles or builds datasets

@pytest.fixture(scope="module")
def dataset(tmp_path_factory, worker_id):
    return dataset_with_failure(tmp_path_factory, worker_id)


@pytest.fixture(scope="module")
def site(dataset, tmp_path_factory):
    dest = tmp_path_factory.mktemp("report")
    r = CliRunner().invoke(main, ["report", str(dataset), "--out", str(dest), "--workers", "1",
                                  "--page-size", "1", "--mesh-faces", "1000000"])
    assert r.exit_code == 0, r.output
    return dest


@pytest.fixture(scope="module")
def demo_site(tmp_path_factory, worker_id):
    """The report of the demo's ShapeNet dataset, as `make demo` writes it."""
    ds = demo_dataset(tmp_path_factory, worker_id)
    dest = tmp_path_factory.mktemp("demo_report")
    r = CliRunner().invoke(main, ["report", str(ds), "--out", str(dest), "--workers", "1"])
    assert r.exit_code == 0, r.output
    return ds, dest


def _pixels(path: Path) -> np.ndarray:
    from PIL import Image
    return np.asarray(Image.open(path).convert("L"), np.float64)


@pytest.mark.slow
def test_report_pages_and_files(dataset, site):
    ds = open_dataset(dataset)
    built = ds.uids
    assert len(built) == 2 and BROKEN_UID not in built
    overview = (site / "index.html").read_text()
    for cat in ("03797390", "04379243", "renders/lrbg", "watertight fidelity", "mesh faces"):
        assert cat in overview
    n_fail = len((dataset / "failures.jsonl").read_text().splitlines())
    assert n_fail >= 1 and f"{n_fail} records" in overview and BROKEN_UID in overview
    fails = (site / "failures-1.html").read_text()
    assert BROKEN_UID in fails and "<td>geometry</td>" in fails and "model_normalized.obj" in fails
    # Listings: one page per object at --page-size 1, per shard, with pagers.
    listings = sorted(p.name for p in (site / "shards").glob("*.html"))
    shards = {ds.info(u)["geometry"] for u in built}
    expected = sum(sum(1 for u in built if ds.info(u)["geometry"] == s) for s in shards) + 1
    assert len(listings) == expected, listings  # + the failed object's page ("no shard")
    for uid in built:
        page = (site / "objects" / f"{uid}.html").read_text()
        for scene in ("basic", "lrbg"):
            assert f"scene {scene}" in page and (site / "objects" / uid / f"{scene}.jpg").is_file()
        assert (site / "objects" / uid / "thumb.jpg").is_file()
        n = ds.num_views(uid, "lrbg")
        az = ds.renders(uid, "lrbg")["azimuth"]
        assert all(f"{float(a):.2f}" in page for a in az) and page.count("lrbg view") == n
        # The 3D view's data decode to the stored watertight mesh (not decimated here).
        data = meshdata.read_mesh_script(site / "objects" / uid / "mesh.js")
        g = ds.geometry(uid)
        wt = meshdata.dequantize(data["watertight"]["positions"])
        assert wt.shape == g["mesh_vertices"].shape
        assert np.abs(wt - g["mesh_vertices"]).max() < 2e-5
        assert data["watertight"]["faces"] == len(g["mesh_faces"])
        assert data["source"] is not None and data["source"]["faces_total"] == \
            g["attrs"]["source_faces"]
        pts = meshdata.dequantize(data["points"])
        assert len(pts) == min(4000, len(g["surface_points"]))
    assert (site / "objects" / f"{BROKEN_UID}.html").is_file()  # a stub naming the cause
    for asset in ("three.report.min.js", "LICENSE-three.txt", "viewer.js", "report.css"):
        assert (site / "assets" / asset).stat().st_size > 0
    assert "MIT" in (site / "assets" / "LICENSE-three.txt").read_text()


def _images(tab) -> list:
    return tab.eval("Array.from(document.images).map(i => [i.src, i.complete, i.naturalWidth])")


@pytest.mark.slow
def test_report_in_headless_chromium(demo_site, site, tmp_path):
    """The demo dataset's overview and an object page, and the failed dataset's listing and
    failures pages, in Chromium opened from disk (file://, no server)."""
    exe = ensure_chromium()
    if exe is None:
        pytest.skip(f"headless Chromium cannot be installed here: {ensure_chromium.reason}")
    shots = Path(os.environ.get("SHAPEGEN_SCREENSHOTS", tmp_path))
    shots.mkdir(parents=True, exist_ok=True)
    demo, demo_report = demo_site
    uid = open_dataset(demo).uids[0]
    with Browser(exe) as b:
        overview = b.open((demo_report / "index.html").as_uri())
        overview.settle(0.5)
        overview.screenshot(shots / "report-overview.png", full=True)
        assert overview.errors == [], overview.errors
        assert overview.eval("document.querySelectorAll('svg rect').length") > 0  # histograms

        for listing in sorted((demo_report / "shards").glob("*.html")) + \
                sorted((site / "shards").glob("*.html")):
            tab = b.open(listing.as_uri())
            tab.settle(0.3)
            imgs = _images(tab)
            assert all(ok and w > 0 for _, ok, w in imgs), (listing, imgs)
            assert tab.errors == [], (listing, tab.errors)
        assert imgs or "failed" in tab.eval("document.body.innerText")

        fails = b.open((site / "failures-1.html").as_uri())
        text = fails.eval("document.body.innerText")
        assert BROKEN_UID in text and "no faces" in text
        assert fails.errors == [], fails.errors

        obj = b.open((demo_report / "objects" / f"{uid}.html").as_uri())
        obj.wait_for("document.getElementById('viewer').dataset.ready === '1'", 60)
        obj.settle(1.0)
        imgs = _images(obj)
        assert len(imgs) >= 2 * 6 and all(ok and w > 0 for _, ok, w in imgs), imgs
        assert obj.eval("document.querySelectorAll('#viewer canvas').length") == 1
        obj.screenshot(shots / "report-object.png", full=True)
        drawn = _pixels(obj.screenshot(shots / "report-3d-view.png", "#viewer"))
        # Turn every part off: the same canvas is then the bare background.
        obj.eval("document.querySelectorAll('input[data-part]').forEach(b => b.click())")
        obj.settle(0.3)
        empty = _pixels(obj.screenshot(tmp_path / "empty.png", "#viewer"))
        assert obj.errors == [], obj.errors
    assert drawn.var() > 100, drawn.var()     # meshes and points drawn
    assert empty.var() < 5, empty.var()       # ... and nothing else makes the variance
    assert (drawn != empty).mean() > 0.02


def test_histogram_svg_counts_every_value():
    svg = images.histogram_svg([1, 2, 2, 3, 3, 3, None, float("nan")], "x", bins=3)
    counts = [int(c) for c in re.findall(r": (\d+)</title>", svg)]
    assert sorted(counts) == [1, 2, 3] and "n 6" in svg
    assert "no values" in images.histogram_svg([], "empty")


def test_mesh_quantization_round_trip():
    rng = np.random.default_rng(0)
    p = rng.uniform(-0.5, 0.5, size=(1000, 3)).astype(np.float32)
    q = meshdata.quantize(p)
    back = meshdata.dequantize(json.loads(json.dumps(q)))
    assert np.abs(back - p).max() <= (p.max(0) - p.min(0)).max() / 65535


def test_report_of_a_folder_that_is_no_dataset_exits_2(tmp_path):
    r = CliRunner().invoke(main, ["report", str(tmp_path), "--out", str(tmp_path / "site")])
    assert r.exit_code == 2 and "not a shapegen dataset" in r.output


def test_report_of_a_synthetic_dataset_without_sources(tmp_path):
    """No source tree (root unknown): the pages say so and the 3D view shows the rest."""
    from synthetic import SyntheticDataset
    ds = SyntheticDataset(3, views=2, resolution=16).write(tmp_path / "ds")
    r = CliRunner().invoke(main, ["report", str(ds), "--out", str(tmp_path / "site"),
                                  "--workers", "2"])
    assert r.exit_code == 0, r.output
    data = meshdata.read_mesh_script(tmp_path / "site" / "objects" / "box000" / "mesh.js")
    assert data["source"] is None and "not recorded" in data["note"]
    assert data["watertight"]["faces"] == 12
    page = (tmp_path / "site" / "objects" / "box000.html").read_text()
    assert "scene basic" in page and "not recorded" in page


def test_a_report_written_again_removes_what_the_dataset_no_longer_has(tmp_path):
    """A report into the folder of an earlier one: pages of objects that are gone, old
    listings and failure pages past the count are removed; the rest and foreign files stay."""
    from synthetic import SyntheticDataset
    ds = SyntheticDataset(3, views=2, resolution=16).write(tmp_path / "ds")
    site = tmp_path / "site"
    args = ["report", str(ds), "--out", str(site), "--workers", "1"]
    assert CliRunner().invoke(main, args).exit_code == 0
    before = sorted(p.relative_to(site).as_posix() for p in site.rglob("*"))
    stale = [site / "objects" / "gone.html", site / "shards" / "old-shard-1.html",
             site / "failures-7.html"]
    for p in stale:
        p.write_text("stale")
    (site / "objects" / "gone").mkdir()
    (site / "objects" / "gone" / "thumb.jpg").write_text("stale")
    (site / "notes.txt").write_text("mine")
    (site / "objects" / "notes.txt").write_text("mine too")
    (site / "objects" / "drafts").mkdir()
    (site / "objects" / "drafts" / "plan.md").write_text("a folder with other things")
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 0, r.output
    for p in stale + [site / "objects" / "gone"]:
        assert not p.exists(), p
    assert (site / "notes.txt").read_text() == "mine"
    assert (site / "objects" / "notes.txt").read_text() == "mine too"
    assert (site / "objects" / "drafts" / "plan.md").is_file()
    after = sorted(p.relative_to(site).as_posix() for p in site.rglob("*")
                   if p.name not in ("notes.txt", "drafts", "plan.md"))
    assert after == before  # everything the report writes is still there
    assert (site / "objects" / "box000.html").is_file() and (site / "failures-1.html").is_file()
    # a folder that holds no report is never pruned: a first report into it keeps all
    other = tmp_path / "other"
    (other / "objects").mkdir(parents=True)
    (other / "objects" / "keep.html").write_text("not a report page")
    r = CliRunner().invoke(main, ["report", str(ds), "--out", str(other), "--workers", "1"])
    assert r.exit_code == 0, r.output
    assert (other / "objects" / "keep.html").read_text() == "not a report page"


def test_per_view_light_records_are_found_whatever_their_form():
    """The plan's `lights` attribute, another light attribute and a per-view array are shown;
    image arrays and whole-object arrays are not."""
    from shapegen_data.report.data import per_view_extras
    n = 3
    r = {"rgb": np.zeros((n, 4, 4, 3), np.uint8), "K": np.eye(3),
         "light_power": np.arange(n * 2, dtype=np.float32).reshape(n, 2),
         "attrs": {"lights": [{"type": "AREA", "i": i} for i in range(n)],
                   "light_record": [[{"type": "POINT", "i": i}] for i in range(n)],
                   "backgrounds": [{"photo": i} for i in range(n)], "warnings": []}}
    got = per_view_extras(r, 1, n)
    assert got == {"lights": {"type": "AREA", "i": 1},
                   "light_record": [{"type": "POINT", "i": 1}], "light_power": [2.0, 3.0]}
    assert per_view_extras({"rgb": r["rgb"], "attrs": {}}, 0, n) == {}


# --------------------------------------------------------------------------- the sample
def _dataset_for_sampling(tmp_path: Path) -> Path:
    """15 objects: 12 boxes over 2 categories and 3 splits (render timings in the index, as
    a build records them), one box whose render failed too, and 3 objects that failed every
    stage; the index is edited through DatasetState, the build's own writer of it."""
    from synthetic import SyntheticDataset
    from shapegen_data.shards.index import DatasetState
    out = SyntheticDataset(12, views=1, resolution=8, sdf_points=64, surface_points=64,
                           splits=("train", "val", "test"),
                           categories=("02691156", "03001627")).write(tmp_path / "ds")
    with DatasetState(out, create=False) as st:
        for i, uid in enumerate(sorted(st.objects)):
            st.objects[uid]["render_timing"] = {"basic": {"total_s": 1.0 + i,
                                                          "cycles_s": 0.5 + i}}
        for k in range(3):
            uid = f"lost{k}"
            st.objects[uid] = {"dataset": "synthetic", "category": "03001627",
                               "split": "train", "renders": {}}
            st.record_failure(uid, "geometry", f"/src/{uid}.obj: no faces", "key")
        st.record_failure("box004", "render:basic", "box004: the render worker crashed", "",
                          cls="transient")
        st.save()
    return out


def _table_after(html_text: str, heading: str) -> list[list[str]]:
    """The cells of the table right after ``<h2>heading</h2>``, row by row (header left)."""
    part = html_text.split(f"<h2>{heading}</h2>", 1)[1]
    table = part.split("<table", 1)[1].split("</table>", 1)[0]
    return [re.findall(r"<td[^>]*>(.*?)</td>", row)
            for row in table.split("<tr>")[1:] if "<td" in row]


@pytest.mark.parametrize("workers", [1, 2])
def test_report_on_a_sample_counts_every_object_and_pages_exactly_the_sample(tmp_path,
                                                                           workers):
    """--objects 9 of 15: the overview's counts and histograms cover all 15 objects, pages
    exist for exactly the stratified sample (every stratum has one), and the failure pages
    list every failure, linking only to pages that exist."""
    from shapegen_data.report.sample import stratified_sample
    out = _dataset_for_sampling(tmp_path)
    site = tmp_path / "site"
    r = CliRunner().invoke(main, ["report", str(out), "--out", str(site), "--workers",
                                  str(workers), "--objects", "9", "--page-size", "1"])
    assert r.exit_code == 0, r.output
    ds = open_dataset(out)
    objects = ds.objects
    failures = [json.loads(x) for x in (out / "failures.jsonl").read_text().splitlines()]
    failed = {f["uid"] for f in failures}
    strata = {u: (o["category"], o["split"], u in failed) for u, o in objects.items()}
    sample = stratified_sample(strata, 9)
    assert len(sample) == 9 and set(strata.values()) == {strata[u] for u in sample}
    pages = {p.stem for p in (site / "objects").glob("*.html")}
    assert pages == sample
    assert {p.name for p in (site / "objects").iterdir() if p.is_dir()} == \
        {u for u in sample if not u.startswith("lost")}  # stubs have no files
    overview = (site / "index.html").read_text()
    # counts per category and split: the whole dataset's
    got = {(row[0], s): int(v) for row in _table_after(overview, "objects per category and "
                                                                 "split")
           for s, v in zip(("test", "train", "val"), row[2:5])}
    for cat in ("02691156", "03001627"):
        for split in ("test", "train", "val"):
            assert got[(cat, split)] == sum(1 for o in objects.values()
                                            if o["category"] == cat and o["split"] == split)
    assert got[("all", "train")] == sum(1 for o in objects.values() if o["split"] == "train")
    # histograms over every object with geometry or render timings, not over the pages
    assert re.search(r"watertight mesh faces</b><br>n 12,", overview)
    assert re.search(r"render time per object, basic \(s\)</b><br>n 12,", overview)
    sample_rows = _table_after(overview, "object pages")
    assert sum(int(row[3]) for row in sample_rows) == 15
    assert sum(int(row[4]) for row in sample_rows) == 9
    assert "9 of 15 objects have a page" in overview
    # failures: every record, across the pages (two per page at --page-size 1)
    listed, links = [], set()
    fail_pages = sorted(site.glob("failures-*.html"))
    assert len(fail_pages) == 2  # 4 records, two per page
    for p in fail_pages:
        text = p.read_text()
        listed += re.findall(r"<tr><td>(?:<a [^>]*>)?([^<]+)(?:</a>)?</td><td>", text)
        links |= set(re.findall(r'href="objects/([^"]+)\.html"', text))
    assert sorted(listed) == sorted(f["uid"] for f in failures)
    assert links == failed & sample and links  # a link only where a page exists


def test_sample_allocation_is_proportional_with_one_page_per_stratum():
    from shapegen_data.report.sample import allocate, stratified_sample
    sizes = {"big": 900, "mid": 90, "small": 9, "one": 1}
    got = allocate(sizes, 100)
    assert sum(got.values()) == 100 and min(got.values()) >= 1
    assert got["big"] > got["mid"] > got["small"] >= got["one"] == 1
    assert abs(got["big"] - (1 + 96 * 899 / 996)) < 1  # one each, the rest by what is left
    assert allocate(sizes, 2) == {"big": 1, "mid": 1, "small": 0, "one": 0}
    assert allocate(sizes, 5000) == sizes
    strata = {f"u{i}": i % 3 for i in range(30)}
    a = stratified_sample(strata, 6)
    assert len(a) == 6 and sorted(strata[u] for u in a) == [0, 0, 1, 1, 2, 2]
    assert a == stratified_sample(dict(reversed(list(strata.items()))), 6)  # order-free
    assert stratified_sample(strata, 0) == set(strata)
