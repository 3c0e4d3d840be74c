"""torchrun: two CPU processes (gloo) train what one process trains at the same global batch
and seed, the same loss curve within float tolerance, through a resume."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from shapegen_data.sdfnet.checkpoint import load_checkpoint  # noqa: E402
from synthetic import SyntheticDataset  # noqa: E402

ARGS = ("train", "sdfnet", "--renders", "basic", "--batch-size", "4", "--image-size", "32",
        "--points", "64", "--device", "cpu", "--workers", "0", "--log-every", "1",
        "--val-every", "0", "--input", "gt", "--coords", "3dof", "--threads", "1")


def _train(ds, run, steps, nproc):
    launcher = [sys.executable, "-m", "torch.distributed.run", "--standalone",
                "--nproc-per-node", str(nproc)] if nproc > 1 else [sys.executable]
    cmd = launcher + ["-m", "shapegen_data.cli", ARGS[0], ARGS[1], str(ds), *ARGS[2:],
                      "--out", str(run), "--steps", str(steps)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    return r


def _losses(run):
    return [json.loads(x)["loss"] for x in (run / "log.jsonl").read_text().splitlines()]


def test_two_gloo_processes_match_one_process(tmp_path):
    ds = SyntheticDataset(5, views=2, resolution=32,
                          splits=("train",) * 4 + ("val",)).write(tmp_path / "ds")
    _train(ds, tmp_path / "one", 6, 1)
    _train(ds, tmp_path / "two", 3, 2)   # two processes, 2 items each per step ...
    r = _train(ds, tmp_path / "two", 6, 2)  # ... stopped at step 3 and resumed
    assert "resuming" in r.stdout and "2 processes" in r.stdout
    one, two = _losses(tmp_path / "one"), _losses(tmp_path / "two")
    assert len(one) == len(two) == 6
    # The first steps agree to float precision (below 1e-5 here); from step 4 the two
    # processes' gradient sums, added in another order, move Adam's early steps apart: 2e-3
    # by step 6 with torch's portable kernels, 8e-4 with AVX2. A wrong split of the batch
    # shows at step 1, a wrong exchange of gradients from step 2.
    np.testing.assert_allclose(two[:3], one[:3], rtol=1e-4)
    np.testing.assert_allclose(two, one, rtol=2e-2)
    assert len(set(np.round(one, 3))) == 6  # the curve moves: the comparison is not trivial
    a, b = load_checkpoint(tmp_path / "one")["model"], load_checkpoint(tmp_path / "two")["model"]
    assert a.keys() == b.keys()  # rank 0 wrote the plain network, no DDP prefixes
    # (weights are not compared: Adam's first steps move a parameter by about lr times
    # the sign of its gradient, so float noise in near-zero gradients shows at 1e-4)
