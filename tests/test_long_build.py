"""A long build stays flat (issue 14): a smaller run of benchmarks/long_build.py, with real
geometry and real Cycles renders, long enough to see the render worker recycled twice.
Asserts no growth beyond noise in the driver's RSS and open fds, or in the workers', from
the first window to the last."""

from __future__ import annotations

import importlib.util

import pytest

from conftest import REPO


def _bench():
    spec = importlib.util.spec_from_file_location("long_build", REPO / "benchmarks" /
                                                  "long_build.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_long_build_stays_flat(tmp_path):
    lb = _bench()
    window = 4
    rep = lb.run_long_build(3 * window, tmp_path, window=window, views=1, resolution=16,
                            samples=1, grid=32, points=1000, recycle_every=window, workers=2)
    assert rep["exit"] == 0
    # separate files, each its own object, all built
    assert len(list((tmp_path / "meshes").rglob("*.obj"))) == 3 * window
    geo, ren = lb.stage_rows(rep, "geometry"), lb.stage_rows(rep, "render")
    assert [r["objects_done"] for r in geo] == [4, 8, 12]
    assert [r["objects_done"] for r in ren] == [4, 8, 12]
    # the render worker was recycled: a new Blender child per window (a window's reading
    # may catch the next child already started, or the last one just stopped)
    seen = {p for r in ren for p in r["worker_pids"]}
    assert len(seen) == 3 and all(len(r["worker_pids"]) <= 2 for r in ren), ren
    assert max(r["worker_rss_mb_max"] for r in ren) > 50  # it really read the child's RSS
    ren = [r for r in ren if r["worker_pids"]]  # growth: windows that saw a child
    for rows in (geo, ren):
        first, last = rows[0], rows[-1]
        assert last["driver_fds"] <= first["driver_fds"] + 2, rows
        assert last["driver_rss_mb"] <= first["driver_rss_mb"] * 1.1 + 30, rows
        assert last["worker_fds_max"] <= first["worker_fds_max"] + 2, rows
        assert last["worker_rss_mb_max"] <= first["worker_rss_mb_max"] * 1.2 + 40, rows
    g = lb.growth(rep)
    assert set(g) == {"geometry", "render"}


def test_proc_readings_see_this_process_and_its_children(tmp_path):
    import subprocess
    import sys

    lb = _bench()
    s = lb.snapshot()
    assert s["driver_rss_mb"] > 10 and s["driver_fds"] >= 3
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        assert child.pid in lb.descendants(__import__("os").getpid())
    finally:
        child.kill()
        child.wait()
