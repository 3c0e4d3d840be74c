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

The machine's limit (issue 25; on by default, ``--no-limit`` skips it): the attainable FLOP/s
of this device at the step's own shapes, the better of two microbenchmarks: the decoder's
fp32 linear layer (--batch-size x --points rows, 256 -> 256; forward, grad input and grad
weight) and ResNet-18's 3x3 convolutions (each stage's shape at batch --batch-size and
--image-size px, forward, grad input and grad weight; the best stage counts). A large square
matrix product (4096 x 1024 by 1024 x 1024), the BLAS peak no layer of the step reaches, is
measured beside them and reported for reference. The FLOPs of one SDFNet training step
(forward and backward of the encoder and the decoder, counted by torch's FlopCounterMode; the
optimizer's update is a few MFLOPs and left out). The microbenchmarks and the trainer's own
compute step on one fixed batch (the model, loss, backward and Adam update exactly as
``train`` runs them, no data loading) alternate --rounds times; each figure is the min and the
median of its rounds, and the step's share of the limit is the FLOPs over its min time over
the better step-shape microbenchmark's best rate. The full loop (data path included) runs
after.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from shapegen_data.sdfnet.checkpoint import read_log  # noqa: E402
from synthetic import SyntheticDataset  # noqa: E402
from shapegen_data.sdfnet.train import (TrainConfig, describe_device,  # noqa: E402
                                        resolve_device, train)


def _time(fn, reps: int) -> float:
    """Seconds per call of fn (mean over reps after one untimed call)."""
    fn()
    t0 = time.perf_counter()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - t0) / reps


def machine_limit(cfg: TrainConfig, rounds: int) -> dict:
    """Attainable FLOP/s (matmul, conv) and the SDFNet step's FLOPs and time, interleaved."""
    import torch  # noqa: PLC0415
    from torch.utils.flop_counter import FlopCounterMode  # noqa: PLC0415

    from shapegen_data.sdfnet.train import Trainer  # noqa: PLC0415

    torch.manual_seed(0)
    a, b = torch.randn(4096, 1024), torch.randn(1024, 1024)
    peak_flops = 2 * 4096 * 1024 * 1024
    n, width = cfg.batch_size * cfg.points, 256
    lin = torch.nn.Linear(width, width)
    h = torch.randn(n, width, requires_grad=True)
    mm_flops = 3 * 2 * n * width * width  # forward, grad input, grad weight

    def mm_step():
        lin.weight.grad = lin.bias.grad = h.grad = None
        lin(h).sum().backward()

    convs = []  # (conv, input, FLOPs) of each ResNet-18 stage's 3x3 convolution
    for stage, ch in enumerate((64, 128, 256, 512)):
        side = cfg.image_size // (4 * 2 ** stage)
        conv = torch.nn.Conv2d(ch, ch, 3, 1, 1, bias=False)
        x = torch.randn(cfg.batch_size, ch, side, side, requires_grad=True)
        convs.append((conv, x, 3 * 2 * cfg.batch_size * ch * ch * 9 * side * side))

    def conv_step(conv, x):
        conv.weight.grad = None
        x.grad = None
        conv(x).sum().backward()

    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(cfg, Path(tmp) / "run", echo=lambda *_: None, progress=False)
        ds = trainer._dataset(trainer.uids, 0)
        items = [ds[(i % len(trainer.uids), 0)] for i in range(cfg.batch_size)]
        batch = trainer._to_device({k: torch.stack([torch.as_tensor(it[k]) for it in items])
                                    for k in items[0]})
        trainer.model.train()

        def train_step():
            trainer.optimizer.zero_grad(set_to_none=True)
            loss = trainer.loss(batch)
            loss.backward()
            trainer.optimizer.step()

        with FlopCounterMode(display=False) as counter:
            trainer.loss(batch).backward()
        step_flops = counter.get_total_flops()
        trainer.optimizer.zero_grad(set_to_none=True)
        names = [f"conv{i + 1}" for i in range(len(convs))]
        flops = {"peak_matmul": peak_flops, "matmul": mm_flops, "step": step_flops,
                 **{k: c[2] for k, c in zip(names, convs)}}
        rows = {k: [] for k in flops}
        for _ in range(rounds):
            rows["peak_matmul"].append(_time(lambda: torch.mm(a, b), 8))
            rows["matmul"].append(_time(mm_step, 3))
            for k, (conv, x, _) in zip(names, convs):
                rows[k].append(_time(lambda: conv_step(conv, x), 3))
            rows["step"].append(_time(train_step, 1))
    best = {k: min(v) for k, v in rows.items()}
    med = {k: float(sorted(v)[len(v) // 2]) for k, v in rows.items()}
    rate = {k: flops[k] / best[k] for k in flops}
    rate_med = {k: flops[k] / med[k] for k in flops}
    conv_best = max(names, key=rate.get)
    rate["conv"], flops["conv"] = rate[conv_best], flops[conv_best]
    best["conv"], med["conv"] = best[conv_best], med[conv_best]
    limit = max(rate["matmul"], rate["conv"])
    return {"rounds": rounds, "seconds_min": best, "seconds_median": med, "flops": flops,
            "flop_per_s": rate, "attainable_flop_per_s": limit, "conv_stage": conv_best,
            "step_share_of_limit": rate["step"] / limit,
            "step_share_of_limit_median": rate_med["step"]
            / max(rate_med["matmul"], *(rate_med[k] for k in names)),
            "step_share_of_peak_matmul": rate["step"] / rate["peak_matmul"]}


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
    ap.add_argument("--rounds", type=int, default=5,
                    help="rounds of the interleaved machine-limit measurement")
    ap.add_argument("--no-limit", dest="limit", action="store_false",
                    help="skip the machine-limit measurement")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    limit = None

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
        if args.limit:
            limit = machine_limit(cfg, args.rounds)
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
        "load_average": os.getloadavg()[0], "machine_limit": limit,
    }
    if args.json:
        print(json.dumps(result, sort_keys=True))
    else:
        print(f"SDFNet training on {result['device']}, {args.workers} loader workers, batch "
              f"{args.batch_size}, {args.points} points, {args.image_size} px "
              f"{args.input_kind} input:")
        print(f"  {result['steps_per_s']:.3f} steps/s, {result['samples_per_s']:.2f} samples/s "
              f"({result['seconds_per_step']:.2f} s/step over {len(log)} steps)")
        print(f"  waiting on data: {100 * result['data_wait_share']:.1f}% of step time")
        if limit is not None:
            fl, r = limit["flops"], limit["flop_per_s"]
            print(f"  machine limit at the step's shapes ({limit['rounds']} interleaved rounds, "
                  f"min | median s): linear {args.batch_size * args.points} x 256 -> 256 "
                  f"fwd+bwd {r['matmul'] / 1e9:.1f} GFLOP/s "
                  f"({limit['seconds_min']['matmul']:.4f} | "
                  f"{limit['seconds_median']['matmul']:.4f}), conv 3x3 fwd+bwd "
                  + ", ".join(f"{k} {r[k] / 1e9:.1f}" for k in r if k.startswith("conv")
                              and k != "conv") + " GFLOP/s (best "
                  f"{limit['conv_stage']}: {limit['seconds_min']['conv']:.4f} | "
                  f"{limit['seconds_median']['conv']:.4f})")
            print(f"  for reference, a 4096 x 1024 by 1024 x 1024 matmul: "
                  f"{r['peak_matmul'] / 1e9:.1f} GFLOP/s; the step is "
                  f"{100 * limit['step_share_of_peak_matmul']:.0f}% of that")
            print(f"  SDFNet step: {fl['step'] / 1e9:.1f} GFLOP (forward + backward), "
                  f"{limit['seconds_min']['step']:.3f} | {limit['seconds_median']['step']:.3f} "
                  f"s compute-only = {r['step'] / 1e9:.1f} GFLOP/s")
            print(f"BENCH train limit: SDFNet step {r['step'] / 1e9:.1f} GFLOP/s | attainable "
                  f"{limit['attainable_flop_per_s'] / 1e9:.1f} GFLOP/s (best of linear, conv at "
                  f"the step's shapes; same run, interleaved) | "
                  f"{100 * limit['step_share_of_limit']:.0f}% of the limit (median rounds "
                  f"{100 * limit['step_share_of_limit_median']:.0f}%; "
                  f"load average {result['load_average']:.1f})")
        print(f"BENCH train: {result['samples_per_s']:.2f} samples/s on {result['device']} | "
              f"no baseline of the original's trainer here; {100 * result['data_wait_share']:.1f}"
              "% of each step spent waiting on data")
    return 0


if __name__ == "__main__":
    sys.exit(main())
