"""A digest of the trainer's and evaluator's outputs on fixed seeds, to show that a refactor of
``Trainer.fit`` or ``evaluate`` leaves them identical (issue 26).

    python benchmarks/train_digest.py OUT.json          # write the digest
    python benchmarks/train_digest.py A.json B.json     # compare two: prints `identical`
    python benchmarks/train_digest.py                   # print the digest's SHA-256

Runs on 6 synthetic boxes (32 px, written through the shard writer into a temporary folder):
an estimator run; SDFNet runs with the ``img``, ``gt`` and ``est`` inputs (validation every
2 steps, so ``best.pt`` is written); one of them stopped at step 2 and resumed to step 4; an
occupancy run; then ``evaluate`` of the SDFNet run (paper convention) and of the oracle. The
digest holds each run's log records without their timings, the SHA-256 of every tensor and
the plain values of ``checkpoint.pt`` and ``best.pt``, and every number of the evaluations
but the seconds. One thread, so the sums run in one order.
"""

from __future__ import annotations

import hashlib
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

TIMINGS = ("data_time", "step_time", "time", "seconds")


def _synthetic():
    sys.path.insert(0, str(Path(__file__).resolve().parent))  # benchmarks/synthetic.py
    from synthetic import SyntheticDataset  # noqa: PLC0415
    return SyntheticDataset


def _plain(x):
    """Tensors and arrays -> their dtype, shape and SHA-256; containers recursively."""
    import numpy as np  # noqa: PLC0415
    import torch  # noqa: PLC0415

    if isinstance(x, torch.Tensor):
        t = x.detach().cpu().contiguous().reshape(-1)
        return {"dtype": str(t.dtype), "shape": list(x.shape),
                "sha256": hashlib.sha256(t.view(torch.uint8).numpy().tobytes()
                                         if t.numel() else b"").hexdigest()}
    if isinstance(x, np.ndarray):
        return {"dtype": str(x.dtype), "shape": list(x.shape),
                "sha256": hashlib.sha256(np.ascontiguousarray(x).tobytes()).hexdigest()}
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in sorted(x.items(), key=lambda kv: str(kv[0]))
                if k not in TIMINGS}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, float):
        return repr(x)  # nan-safe, exact
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return _plain(x.item())
    return x


def _run_digest(run: Path) -> dict:
    import torch  # noqa: PLC0415

    from shapegen_data.sdfnet.checkpoint import read_log  # noqa: PLC0415

    out = {"log": _plain(read_log(run))}
    for name in ("checkpoint.pt", "best.pt"):
        if (run / name).is_file():
            ckpt = torch.load(run / name, map_location="cpu", weights_only=False)
            ckpt["config"].pop("dataset", None)  # the temporary folder's name
            ckpt["config"].pop("estimator", None)
            out[name] = _plain(ckpt)
    return out


def digest() -> dict:
    import torch  # noqa: PLC0415

    from shapegen_data.sdfnet.evaluate import evaluate  # noqa: PLC0415
    from shapegen_data.sdfnet.train import TrainConfig, train  # noqa: PLC0415

    torch.set_num_threads(1)
    result = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        data = _synthetic()(6, views=3, resolution=32, sdf_points=2048, surface_points=2048,
                            splits=("train", "train", "train", "val", "test", "test"),
                            categories=("03001627", "02691156")).write(tmp / "boxes")
        base = dict(dataset=str(data), renders="basic", subset="train", batch_size=2,
                    image_size=32, points=64, val_points=128, workers=0, device="cpu",
                    log_every=1, val_every=2, checkpoint_every=3, seed=3)
        echo = lambda *_: None  # noqa: E731
        est = tmp / "estimator"
        train(TrainConfig(task="estimator", steps=3, **base), est, echo=echo, progress=False)
        result["estimator"] = _run_digest(est)
        for name, kw in (("img", dict(input_kind="img")), ("gt", dict(input_kind="gt")),
                         ("est", dict(input_kind="est", estimator=str(est))),
                         ("occ", dict(input_kind="gt", rep="occ", coords="oc"))):
            run = tmp / name
            cfg = TrainConfig(task="sdfnet", steps=4, **kw, **base)
            if name == "gt":  # stopped at step 2, resumed to 4
                train(TrainConfig(**{**cfg.__dict__, "steps": 2}), run, echo=echo,
                      progress=False)
            summary = train(cfg, run, echo=echo, progress=False)
            result[name] = {"summary": _plain(summary), **_run_digest(run)}
        ev = dict(subset="test", resolution=12, device="cpu", pred_points=2000,
                  gt_points=1000, iou_points=1000, seed=1, progress=False)
        result["eval_gt"] = _plain(evaluate(tmp / "gt", data, **ev))
        result["eval_est_last"] = _plain(evaluate(tmp / "est", data, last=True, **ev))
        result["eval_occ"] = _plain(evaluate(tmp / "occ", data, **ev))
        result["eval_oracle"] = _plain(evaluate(None, data, oracle=True, coords="3dof",
                                                write_meshes=tmp / "meshes", **ev))
        result["eval_written"] = sorted(p.name for p in (tmp / "meshes").iterdir())
    return result


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv:  # as `make bench` runs it: the digest's own hash, to compare across trees
        text = json.dumps(digest(), indent=1, sort_keys=True) + "\n"
        print(f"BENCH train_digest: sha256 {hashlib.sha256(text.encode()).hexdigest()[:16]} "
              "of the fixed-seed runs and evaluations (no baseline: equal to an earlier "
              "tree's means identical outputs)")
        return 0
    if len(argv) == 1:
        Path(argv[0]).write_text(json.dumps(digest(), indent=1, sort_keys=True) + "\n")
        return 0
    if len(argv) == 2:
        a, b = (json.loads(Path(p).read_text()) for p in argv)
        if a == b:
            print("identical")
            return 0
        for k in sorted(set(a) | set(b)):
            if a.get(k) != b.get(k):
                print(f"differs: {k}")
        return 1
    print(__doc__)
    return 2


if __name__ == "__main__":
    sys.exit(main())
