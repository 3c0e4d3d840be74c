"""A cluster-shaped build: four Ray nodes (Ray's own test utility, real raylets on this
machine) build 200 objects while two of them are removed partway; every object ends up in
exactly one listed shard, the arrays equal a local build's and the dataset verifies.

Geometry only, at tiny settings (boxes made here, 200 SDF points, a 32-cell grid): what is
tested is the scheduling, not the geometry; the whole test took 95-130 s on two shared
cores (about a quarter of it the local build it is compared with).
"""

from __future__ import annotations

import logging
import re
import threading
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from shapegen_data.config import build_config, replace
from shapegen_data.pipeline import build_dataset
from shapegen_data.shards import open_dataset
from shapegen_data.shards.verify import verify_dataset
from test_build import _assert_same_arrays

pytestmark = pytest.mark.slow  # starts four Ray nodes and builds 200 objects twice

N_OBJECTS = 200
SHARD_SIZE = 4
CONFIG = build_config(sdf_points=200, surface_points=100, iou_points=100, grid_resolution=32,
                      shard_size=SHARD_SIZE, seed=5)
GEOMETRY = dict(source="folder", stages="geometry")


def _boxes(root: Path, n: int) -> Path:
    """``n`` boxes of random proportions as OBJ files in 4 category folders."""
    import trimesh
    rng = np.random.default_rng(0)
    for i in range(n):
        folder = root / f"cat{i % 4}"
        folder.mkdir(parents=True, exist_ok=True)
        trimesh.creation.box(extents=rng.uniform(0.3, 1.0, 3)).export(folder / f"b{i:03d}.obj")
    return root


@pytest.mark.xdist_group("ray")  # one xdist worker runs the Ray tests: Ray state is global
def test_four_nodes_two_removed_partway_build_every_object_once(tmp_path, caplog):
    pytest.importorskip("ray")
    from ray.cluster_utils import Cluster
    tree = _boxes(tmp_path / "tree", N_OBJECTS)
    ref = tmp_path / "local"
    assert build_dataset(tree, ref, replace(CONFIG, workers=2), echo=lambda s: None,
                         **GEOMETRY) == 0

    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    out = tmp_path / "ray"
    removed: list[int] = []  # shards on disk when each node went
    try:
        workers = [cluster.add_node(num_cpus=1) for _ in range(3)]
        cluster.wait_for_nodes()
        assert len(cluster.list_all_nodes()) == 4

        def shards_done() -> int:
            return len(list((out / "geometry").glob("shard-*.h5")))

        def remover() -> None:
            deadline = time.time() + 600
            for node, after in zip(workers[:2], (5, 20)):
                while shards_done() < after and time.time() < deadline:
                    time.sleep(0.05)
                if time.time() >= deadline:
                    return
                cluster.remove_node(node, allow_graceful=False)  # its raylet and workers die
                removed.append(shards_done())

        t = threading.Thread(target=remover, daemon=True)
        t.start()
        with caplog.at_level(logging.INFO, logger="shapegen_data.pipeline.ray_executor"):
            code = build_dataset(tree, out, CONFIG, executor="ray",
                                 ray_address=cluster.address, echo=lambda s: None, **GEOMETRY)
        t.join(timeout=60)
    finally:
        cluster.shutdown()
    assert code == 0, (out / "failures.jsonl").read_text()
    units = N_OBJECTS // SHARD_SIZE
    assert len(removed) == 2 and removed[-1] < units, removed  # both went mid-build
    # a bounded window: never every unit in flight at once (2 per CPU of 4 nodes at most)
    peak = [int(x) for x in re.findall(r"geometry: \d+ units, at most (\d+) in flight",
                                       caplog.text)]
    assert peak and max(peak) <= 8 < units, caplog.text

    ds = open_dataset(out)
    assert len(ds.uids) == N_OBJECTS and ds.uids == open_dataset(ref).uids
    seen: dict[str, int] = {}
    for s in ds.shards():
        with h5py.File(out / s["path"], "r") as f:
            for uid in f["objects"]:
                seen[uid] = seen.get(uid, 0) + 1
    assert sorted(seen) == ds.uids and set(seen.values()) == {1}  # each object once
    assert {ds.info(u)["geometry"] for u in ds.uids} == {s["path"] for s in ds.shards()}
    _assert_same_arrays(ref, out)
    assert verify_dataset(out) == []
