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
    if args.json:
        print(json.dumps(result, sort_keys=True))
    else:
        print(f"SDFNet training on {result['device']}, {args.workers} loader workers, batch "
              f"{args.batch_size}, {args.points} points, {args.image_size} px "
              f"{args.input_kind} input:")
        print(f"  {result['steps_per_s']:.3f} steps/s, {result['samples_per_s']:.2f} samples/s "
              f"({result['seconds_per_step']:.2f} s/step over {len(log)} steps)")
        print(f"  waiting on data: {100 * result['data_wait_share']:.1f}% of step time")
        print(f"BENCH train: {result['samples_per_s']:.2f} samples/s on {result['device']} | "
              f"no baseline of the original's trainer here; {100 * result['data_wait_share']:.1f}"
              "% of each step spent waiting on data")
    return 0


if __name__ == "__main__":
    sys.exit(main())
