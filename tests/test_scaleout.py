"""The same build through the local executor, a local Ray cluster and submitit's local
executor gives identical arrays; a Ray worker killed mid-build does not change the result."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from conftest import make_tree
from shapegen_data.config import build_config
from shapegen_data.pipeline import build_dataset
from shapegen_data.shards import open_dataset, read_index
from shapegen_data.shards.verify import verify_dataset
from test_build import _assert_same_arrays

CONFIG = build_config(views=2, resolution=32, sdf_points=3000, surface_points=1000,
                      iou_points=1000, grid_resolution=64, shard_size=1, workers=2, seed=3,
                      dof=3)
SMALL = dict(source="shapenet", scenes=("basic",), samples=2)


pytestmark = pytest.mark.slow  # renders with Cycles or builds datasets

@pytest.fixture(scope="module")
def local_reference(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("scaleout")
    tree = make_tree(tmp / "tree")
    out = tmp / "local"
    assert build_dataset(tree, out, CONFIG, echo=lambda s: None, **SMALL) == 0
    return tree, out


def test_slurm_local_executor_matches_local(local_reference, tmp_path):
    tree, ref = local_reference
    out = tmp_path / "slurm"
    code = build_dataset(tree, out, CONFIG, executor="slurm", echo=lambda s: None,
                         executor_options={"cluster": "local", "poll_s": 0.5}, **SMALL)
    assert code == 0
    _assert_same_arrays(ref, out)
    assert verify_dataset(out) == []
    assert not list((out / ".units").glob("*.json"))  # every result merged


def test_slurm_driver_killed_then_merge_only_then_resume(local_reference, tmp_path):
    """Array tasks outlive their driver; `--merge-only` merges what they wrote, and a rerun
    submits only what is missing. With arrays of at most 2 tasks (the cluster's MaxArraySize
    overridden), the 3 units go out as two arrays, and the merge takes the results of both."""
    tree, ref = local_reference
    out = tmp_path / "merge"
    cmd = [sys.executable, "-m", "shapegen_data.cli", "build", str(tree), "--out", str(out),
           "--executor", "slurm", "--slurm-cluster", "local", "--scene", "basic",
           "--views", "2", "--resolution", "32", "--samples", "2", "--sdf-points", "3000",
           "--surface-points", "1000", "--iou-points", "1000", "--grid-resolution", "64",
           "--shard-size", "1", "--workers", "2", "--seed", "3"]
    env = {**os.environ, "SHAPEGEN_SLURM_MAX_ARRAY_SIZE": "2"}
    driver = subprocess.Popen(cmd + ["--stages", "geometry"], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, env=env)
    jobs = out / "logs" / "slurm"
    arrays_file = jobs / "arrays.jsonl"

    def arrays() -> list[dict]:
        text = arrays_file.read_text() if arrays_file.is_file() else ""
        return [json.loads(x) for x in text.splitlines() if x.endswith("}")]

    deadline = time.time() + 120
    while (len(list(jobs.glob("*/*_submitted.pkl"))) < 3 or len(arrays()) < 2) and \
            time.time() < deadline:
        time.sleep(0.05)
    driver.kill()  # the driver dies right after submitting; its array tasks go on
    driver.wait()
    deadline = time.time() + 240
    while len(list(jobs.glob("*/*_result.pkl"))) < 3 and time.time() < deadline:
        time.sleep(0.2)
    assert len(list(jobs.glob("*/*_result.pkl"))) == 3
    assert [len(a["tasks"]) for a in arrays()] == [2, 1]
    array_shards = {shard for a in arrays() for _, shard in a["tasks"]}
    saved = len(list((out / ".units").glob("*.json")))
    assert saved >= 1
    r = subprocess.run(cmd + ["--merge-only"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert f"merged {saved} finished unit(s)" in r.stdout + r.stderr
    ds = open_dataset(out)
    assert all(ds.info(u).get("geometry") for u in ds.uids)
    assert {ds.info(u)["geometry"] for u in ds.uids} == array_shards  # both arrays' units
    r = subprocess.run(cmd, capture_output=True, text=True)  # renders only: geometry is done
    assert r.returncode == 0, r.stderr
    assert "geometry: 0 built, 3 already done" in r.stdout + r.stderr
    _assert_same_arrays(ref, out)


def test_max_array_size_from_scontrol_and_arrays_cut_at_it(monkeypatch):
    from shapegen_data.errors import InputError
    from shapegen_data.pipeline.slurm_executor import (DEFAULT_MAX_ARRAY_SIZE,
                                                       env_max_array_size,
                                                       parse_max_array_size, split_arrays)
    text = ("Configuration data as of 2026-01-01T00:00:00\nMaxArraySize            = 5001\n"
            "MaxJobCount             = 10000\nMaxStepCount            = 40000\n")
    assert parse_max_array_size(text) == 5001
    assert parse_max_array_size("MaxJobCount = 10000\n") is None
    assert DEFAULT_MAX_ARRAY_SIZE == 1001
    parts = split_arrays(list(range(2500)), 1001)
    assert [len(p) for p in parts] == [1001, 1001, 498]
    assert [x for p in parts for x in p] == list(range(2500))
    monkeypatch.setenv("SHAPEGEN_SLURM_MAX_ARRAY_SIZE", "0")
    with pytest.raises(InputError, match="SHAPEGEN_SLURM_MAX_ARRAY_SIZE"):
        env_max_array_size()
    monkeypatch.setenv("SHAPEGEN_SLURM_MAX_ARRAY_SIZE", "64")
    assert env_max_array_size() == 64


def _ray_build_cmd(tree: Path, out: Path) -> list[str]:
    return [sys.executable, "-m", "shapegen_data.cli", "build", str(tree), "--out", str(out),
            "--executor", "ray", "--scene", "basic", "--views", "2", "--resolution", "32",
            "--samples", "2", "--sdf-points", "3000", "--surface-points", "1000",
            "--iou-points", "1000", "--grid-resolution", "64", "--shard-size", "1",
            "--workers", "2", "--seed", "3"]


def _ray_worker_pids(task_name: str) -> list[int]:
    out = subprocess.run(["ps", "-eo", "pid=,args="], capture_output=True, text=True).stdout
    pids = []
    for line in out.splitlines():
        pid, _, args = line.strip().partition(" ")
        if f"ray::{task_name}" in args:
            pids.append(int(pid))
    return pids


@pytest.mark.xdist_group("ray")  # one xdist worker runs the Ray tests: `ray stop` is global
def test_ray_matches_local_even_when_a_worker_is_killed(local_reference, tmp_path):
    pytest.importorskip("ray")
    tree, ref = local_reference
    out = tmp_path / "ray"
    env = {**os.environ, "RAY_ADDRESS": "", "PYTHONUNBUFFERED": "1"}
    env.pop("RAY_ADDRESS")
    p = subprocess.Popen(_ray_build_cmd(tree, out), env=env, stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True, start_new_session=True)
    killed: list[str] = []

    def killer():
        deadline = time.time() + 240
        while p.poll() is None and time.time() < deadline and len(killed) < 2:
            for name in ("geometry_unit_task", "RenderActorBody"):
                if name in {k for k, _ in killed}:
                    continue
                pids = _ray_worker_pids(name)
                if pids:
                    time.sleep(0.3)  # let it get into the unit
                    try:
                        os.kill(pids[0], signal.SIGKILL)
                        killed.append((name, pids[0]))
                    except ProcessLookupError:
                        pass
            time.sleep(0.05)

    t = threading.Thread(target=killer)
    t.start()
    try:
        output, _ = p.communicate(timeout=600)
    finally:
        t.join()
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    assert p.returncode == 0, output
    assert killed, "no Ray worker was seen to kill"
    _assert_same_arrays(ref, out)
    assert verify_dataset(out) == []


def _free_port() -> int:
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.xdist_group("ray")
def test_ray_build_whose_cluster_is_stopped_exits_1_then_local_rerun_completes(
        local_reference, tmp_path):
    """`ray stop --force` mid-build: the driver stops within 2 minutes with exit 1 and one
    line naming the cause (it used to wait in ray.wait for ever); the finished shards stay
    listed and a rerun with the local executor gives the uninterrupted build's arrays."""
    pytest.importorskip("ray")
    tree, ref = local_reference
    out = tmp_path / "ray-dies"
    ray_cli = str(Path(sys.executable).parent / "ray")
    port = _free_port()
    subprocess.run([ray_cli, "start", "--head", "--node-ip-address", "127.0.0.1",
                    "--port", str(port), "--num-cpus", "2", "--include-dashboard=false",
                    "--disable-usage-stats"], check=True, capture_output=True, timeout=120)
    try:
        p = subprocess.Popen(_ray_build_cmd(tree, out) + ["--ray-address",
                                                          f"127.0.0.1:{port}"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             start_new_session=True)
        deadline = time.time() + 300
        while p.poll() is None and time.time() < deadline and \
                not list((out / "geometry").glob("shard-*.h5")):
            time.sleep(0.1)
        assert p.poll() is None, p.communicate()
        subprocess.run([ray_cli, "stop", "--force"], capture_output=True, timeout=120)
        t_stop = time.time()
        try:
            _, err = p.communicate(timeout=150)
        finally:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
        waited = time.time() - t_stop
    finally:
        subprocess.run([ray_cli, "stop", "--force"], capture_output=True, timeout=120)
    assert p.returncode == 1, err
    assert waited < 120, waited
    last = err.strip().splitlines()[-1]
    assert last.startswith("shapegen: failed:") and "Ray" in last, err[-2000:]
    index = read_index(out)
    assert index["shards"], "the shards finished before the stop are listed"
    for s in index["shards"]:
        assert (out / s["path"]).is_file()
    assert build_dataset(tree, out, CONFIG, echo=lambda s: None, **SMALL) == 0
    _assert_same_arrays(ref, out)
    assert verify_dataset(out) == []


@pytest.mark.xdist_group("ray")
def test_cpu_ray_cluster_gets_a_render_actor_on_every_node(local_reference, tmp_path, caplog):
    """Two Ray nodes on this machine (Ray's own test utility): each renders."""
    pytest.importorskip("ray")
    import logging
    import re

    from ray.cluster_utils import Cluster
    tree, ref = local_reference
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    try:
        cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        nodes = {n.node_id for n in cluster.list_all_nodes()}
        assert len(nodes) == 2
        out = tmp_path / "two-nodes"
        with caplog.at_level(logging.INFO, logger="shapegen_data.pipeline.ray_executor"):
            code = build_dataset(tree, out, CONFIG, executor="ray",
                                 ray_address=cluster.address, echo=lambda s: None, **SMALL)
        assert code == 0
        seen = set(re.findall(r"render actor on node (\w+)", caplog.text))
        assert seen == nodes
    finally:
        cluster.shutdown()
    _assert_same_arrays(ref, out)
