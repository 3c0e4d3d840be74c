"""Benchmark: the SDFNet training step's compute with this tree's networks against those of
another commit, alternating in one process (issue 25: a change's speed-up measured beside
its baseline under the same load).

    python benchmarks/train_ab.py [--base 595c764] [--threads 1] [--rounds 5]
                                  [--batch-size 8] [--points 2048] [--image-size 224]

The base's ``shapegen_data/sdfnet/models/sdfnet.py`` is read with ``git show BASE:...`` and
imported beside this tree's (its ResNet-18 is this tree's). Each round times one step of
each (forward, the SDF loss, backward, fused Adam; one fixed random batch, ``--input img``),
then the encoder's forward and backward alone; prints the min and median seconds of each and
the ratio of the mins, with the load average.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _base_module(rev: str):
    src = subprocess.run(["git", "-C", str(ROOT), "show",
                          f"{rev}:shapegen_data/sdfnet/models/sdfnet.py"],
                         check=True, capture_output=True, text=True).stdout
    src = src.replace("from .resnet import", "from shapegen_data.sdfnet.models.resnet import")
    path = Path(tempfile.mkdtemp()) / "base_sdfnet.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("base_sdfnet", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default="595c764")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--points", type=int, default=2048)
    ap.add_argument("--image-size", type=int, default=224)
    args = ap.parse_args(argv)
    import torch  # noqa: PLC0415

    from shapegen_data.sdfnet.losses import shape_loss  # noqa: PLC0415
    from shapegen_data.sdfnet.models import sdfnet as new  # noqa: PLC0415

    torch.set_num_threads(args.threads)
    nets = {}
    for name, mod in (("new", new), ("base", _base_module(args.base))):
        torch.manual_seed(1)
        net = mod.SDFNet(in_channels=3).train()
        nets[name] = (net, torch.optim.Adam(net.parameters(), lr=1e-4, fused=True))
    b, s = args.batch_size, args.image_size
    x = torch.randn(b, 3, s, s)
    p = torch.rand(b, args.points, 3) - 0.5
    v = 0.1 * torch.randn(b, args.points)

    def step(net, opt):
        opt.zero_grad(set_to_none=True)
        shape_loss("sdf", net(x, p), v).backward()
        opt.step()

    def encoder(net, opt):
        opt.zero_grad(set_to_none=True)
        net.encoder(x).sum().backward()

    for pair in nets.values():
        step(*pair)  # warm-up
    rows = {"new": [], "base": [], "encoder": []}
    for _ in range(args.rounds):
        for name, pair in nets.items():
            t = time.perf_counter()
            step(*pair)
            rows[name].append(time.perf_counter() - t)
        t = time.perf_counter()
        encoder(*nets["new"])
        rows["encoder"].append(time.perf_counter() - t)
    mins = {k: min(r) for k, r in rows.items()}
    meds = {k: sorted(r)[len(r) // 2] for k, r in rows.items()}
    for k in rows:
        print(f"  {k:8s} {mins[k]:.3f} s min, {meds[k]:.3f} s median")
    print(f"BENCH train_ab: step {mins['new']:.3f} s against {mins['base']:.3f} s at "
          f"{args.base} ({mins['base'] / mins['new']:.2f}x, min of {args.rounds} alternating "
          f"rounds; {args.threads} torch threads, load average {os.getloadavg()[0]:.1f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
