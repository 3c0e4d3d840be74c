"""Benchmark: SDFNet training steps per second and samples per second, and the share of each
step spent waiting on data.

    python benchmarks/train.py [--dataset OUT --renders NAME] [--batch-size 8] [--steps 12]
                               [--workers 2] [--image-size 224] [--points 2048]
                               [--input img|gt|est] [--device auto] [--json]

Without --dataset it writes a dataset of synthetic boxes (256 px renders, real HDF5 shards,
read through the reader like any built dataset) into a temporary folder. The first
--warmup steps are left out. A step's time runs from the end of the previous step to the
end of its optimizer update; its data time is how long it waited for its batch. On a GPU
(--device cuda) the trainer uses mixed precision and channels-last, as in training.

``--flops`` also measures what this machine attains (float32, torch's threads): a matmul
(2,048^3) and a ResNet-18-like convolution (3x3, 64 -> 64 channels at 56 px, the batch's
size; NCHW and channels-last), each the best of several timed calls, and counts the SDFNet
step's FLOPs (forward and backward of the network at the batch, image size and points,
torch.utils.flop_counter), so the step's share of the attainable FLOP/s is
step FLOPs / step seconds / the better microbenchmark.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from shapegen_data.sdfnet.checkpoint import read_log  # noqa: E402
from shapegen_data.sdfnet.synthetic import SyntheticDataset  # noqa: E402
from shapegen_data.sdfnet.train import (TrainConfig, describe_device,  # noqa: E402
                                        resolve_device, train)


def _best_seconds(fn, reps: int = 5) -> float:
    fn()  # warm: allocations, kernels chosen
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def attainable_flops(batch: int, device: str = "cpu") -> dict:
    """FLOP/s of a float32 matmul and of a ResNet-18-like 3x3 convolution (NCHW and
    channels-last) on ``device``, best of several calls."""
    import torch
    dev = torch.device(device)
    sync = (lambda: torch.cuda.synchronize()) if dev.type == "cuda" else (lambda: None)
    n = 2048
    a, b = torch.randn(n, n, device=dev), torch.randn(n, n, device=dev)

    def mm():
        a @ b
        sync()
    out = {"matmul_2048": 2 * n ** 3 / _best_seconds(mm)}
    conv = torch.nn.Conv2d(64, 64, 3, padding=1, bias=False).to(dev)
    x = torch.randn(batch, 64, 56, 56, device=dev)
    flops = 2 * batch * 64 * 56 * 56 * 64 * 9
    with torch.no_grad():
        def c():
            conv(x)
            sync()
        out["conv3x3_64_56px"] = flops / _best_seconds(c)
        conv_cl = conv.to(memory_format=torch.channels_last)
        x_cl = x.contiguous(memory_format=torch.channels_last)

        def c_cl():
            conv_cl(x_cl)
            sync()
        out["conv3x3_64_56px_channels_last"] = flops / _best_seconds(c_cl)
    return out


def step_flops(batch: int, image_size: int, points: int, input_kind: str) -> int:
    """FLOPs of one SDFNet training step's forward and backward (torch's flop counter; the
    optimizer's elementwise update left out)."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from shapegen_data.sdfnet.inputs import input_channels
    from shapegen_data.sdfnet.models import SDFNet
    model = SDFNet(in_channels=input_channels(input_kind)).train()
    x = torch.randn(batch, input_channels(input_kind), image_size, image_size)
    p = torch.rand(batch, points, 3) - 0.5
    counter = FlopCounterMode(display=False)
    with counter:
        model(x, p).abs().mean().backward()
    return int(counter.get_total_flops())


def interleaved_share(batch: int, image_size: int, points: int, input_kind: str,
                      rounds: int = 3) -> dict:
    """The SDFNet forward + backward (no optimizer, no data) timed in rounds alternating with
    the matmul and the channels-last convolution in this process (a load spike hits all
    alike): best seconds of each, the step's GFLOP/s and its share of the better one."""
    import torch

    from shapegen_data.sdfnet.inputs import input_channels
    from shapegen_data.sdfnet.models import SDFNet
    model = SDFNet(in_channels=input_channels(input_kind)).train()
    x = torch.randn(batch, input_channels(input_kind), image_size, image_size)
    p = torch.rand(batch, points, 3) - 0.5
    n = 2048
    a, b = torch.randn(n, n), torch.randn(n, n)
    conv = torch.nn.Conv2d(64, 64, 3, padding=1, bias=False).to(
        memory_format=torch.channels_last)
    xc = torch.randn(batch, 64, 56, 56).contiguous(memory_format=torch.channels_last)

    def step():
        model.zero_grad(set_to_none=True)
        model(x, p).abs().mean().backward()

    def cv():
        with torch.no_grad():
            conv(xc)
    fns = {"step": step, "matmul": lambda: a @ b, "conv": cv}
    for fn in fns.values():
        fn()
    best = {k: float("inf") for k in fns}
    for _ in range(rounds):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            best[k] = min(best[k], time.perf_counter() - t0)
    flops = step_flops(batch, image_size, points, input_kind)
    rate = {"step": flops / best["step"], "matmul": 2 * n ** 3 / best["matmul"],
            "conv": 2 * batch * 64 * 56 * 56 * 64 * 9 / best["conv"]}
    return {"best_seconds": best, "flops_per_s": rate,
            "share": rate["step"] / max(rate["matmul"], rate["conv"])}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", type=Path, default=None)
    ap.add_argument("--renders", default="basic")
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--image-size", type=int, default=224)
    ap.add_argument("--points", type=int, default=2048)
    ap.add_argument("--input", dest="input_kind", default="img", choices=["img", "gt"])
    ap.add_argument("--coords", default="3dof", choices=["oc", "2dof", "3dof"])
    ap.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--flops", action="store_true",
                    help="also the machine's attainable FLOP/s and the step's share of it")
    args = ap.parse_args(argv)

    with tempfile.TemporaryDirectory() as tmp:
        dataset = args.dataset
        if dataset is None:
            t = time.perf_counter()
            dataset = SyntheticDataset(16, views=4, resolution=256).write(Path(tmp) / "boxes")
            if not args.json:
                print(f"wrote 16 synthetic boxes (4 views, 256 px) in "
                      f"{time.perf_counter() - t:.1f}s")
        cfg = TrainConfig(task="sdfnet", dataset=str(dataset), renders=args.renders,
                          subset="all" if args.dataset is None else "train",
                          steps=args.warmup + args.steps, batch_size=args.batch_size,
                          input_kind=args.input_kind, coords=args.coords,
                          image_size=args.image_size, points=args.points,
                          workers=args.workers, device=args.device, threads=args.threads,
                          log_every=1,
                          val_every=0, checkpoint_every=10**9)
        run = Path(tmp) / "run"
        train(cfg, run, echo=lambda *_: None, progress=False)
        device = describe_device(resolve_device(args.device))  # after the threads are set
        log = [r for r in read_log(run) if r["step"] > args.warmup]
    step_time = sum(r["step_time"] for r in log)
    data_time = sum(r["data_time"] for r in log)
    result = {
        "device": device, "workers": args.workers,
        "batch_size": args.batch_size, "points": args.points, "image_size": args.image_size,
        "input": args.input_kind, "steps": len(log),
        "steps_per_s": len(log) / step_time,
        "samples_per_s": len(log) * args.batch_size / step_time,
        "data_wait_share": data_time / step_time,
        "seconds_per_step": step_time / len(log),
    }
    if args.flops:
        import os
        dev_type = "cuda" if "cuda" in str(resolve_device(args.device)) else "cpu"
        result["load_average"] = os.getloadavg()[0]
        result["attainable_flops"] = attainable_flops(args.batch_size, dev_type)
        result["step_flops"] = step_flops(args.batch_size, args.image_size, args.points,
                                          args.input_kind)
        best = max(result["attainable_flops"].values())
        result["step_flops_per_s"] = result["step_flops"] / result["seconds_per_step"]
        result["share_of_attainable"] = result["step_flops_per_s"] / best
        result["interleaved"] = interleaved_share(args.batch_size, args.image_size,
                                                  args.points, args.input_kind)
    if args.json:
        print(json.dumps(result, sort_keys=True))
    else:
        print(f"SDFNet training on {result['device']}, {args.workers} loader workers, batch "
              f"{args.batch_size}, {args.points} points, {args.image_size} px "
              f"{args.input_kind} input:")
        print(f"  {result['steps_per_s']:.3f} steps/s, {result['samples_per_s']:.2f} samples/s "
              f"({result['seconds_per_step']:.2f} s/step over {len(log)} steps)")
        print(f"  waiting on data: {100 * result['data_wait_share']:.1f}% of step time")
        if args.flops:
            for k, v in result["attainable_flops"].items():
                print(f"  attainable, {k}: {v / 1e9:.1f} GFLOP/s")
            print(f"  SDFNet step: {result['step_flops'] / 1e9:.1f} GFLOP (forward + backward)"
                  f", {result['step_flops_per_s'] / 1e9:.1f} GFLOP/s, "
                  f"{100 * result['share_of_attainable']:.1f}% of the best microbenchmark "
                  f"(load average {result['load_average']:.1f}; the step from the run "
                  "above, the microbenchmarks after it)")
            il = result["interleaved"]
            print(f"  interleaved in this process (forward + backward alone, best of rounds): "
                  f"step {il['best_seconds']['step']:.2f} s, "
                  f"{il['flops_per_s']['step'] / 1e9:.1f} GFLOP/s vs matmul "
                  f"{il['flops_per_s']['matmul'] / 1e9:.1f}, conv (channels-last) "
                  f"{il['flops_per_s']['conv'] / 1e9:.1f}: {100 * il['share']:.1f}% of the "
                  "better")
        print(f"BENCH train: {result['samples_per_s']:.2f} samples/s on {result['device']} | "
              f"no baseline of the original's trainer here; {100 * result['data_wait_share']:.1f}"
              "% of each step spent waiting on data")
    return 0


if __name__ == "__main__":
    sys.exit(main())
