"""How many render workers to start, and on which device (no bpy: the parent process asks).

One worker per GPU; on a machine without one, a single CPU worker using every core. GPUs
are counted from CUDA_VISIBLE_DEVICES when set, else from ``nvidia-smi -L``; the worker
itself then picks OPTIX, CUDA or HIP (see blender.select_device).
"""

from __future__ import annotations

import logging
import os
import shutil
import subprocess

log = logging.getLogger(__name__)


def count_gpus() -> int:
    """NVIDIA GPUs visible to this process (0 when none or unknown)."""
    visible = os.environ.get("CUDA_VISIBLE_DEVICES")
    if visible is not None:
        ids = [v for v in visible.split(",") if v.strip() and v.strip() != "-1"]
        return len(ids)
    smi = shutil.which("nvidia-smi")
    if not smi:
        return 0
    try:
        out = subprocess.run([smi, "-L"], capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired):
        return 0
    return sum(1 for line in out.stdout.splitlines() if line.startswith("GPU "))


def plan_devices(device: str) -> list[str]:
    """Device strings for the render workers of one machine: 'gpu' -> one 'gpu:i' per GPU
    found (each fails loudly if Cycles cannot use it); 'auto' -> one 'auto:i' per GPU found
    (each falls back to the CPU if Cycles cannot use it), or one 'auto' worker when none is
    found; 'cpu' -> one CPU worker; 'gpu:I,J' -> one worker per listed device."""
    if device == "cpu":
        return ["cpu"]
    if device.startswith("gpu:"):
        return [f"gpu:{i.strip()}" for i in device[4:].split(",") if i.strip()]
    n = count_gpus()
    if n:
        log.info("render: one worker per GPU (%d)", n)
        return [f"{device}:{i}" for i in range(n)]
    return [device]  # 'auto' picks OPTIX/CUDA/HIP or the CPU itself; 'gpu' fails loudly


__all__ = ["count_gpus", "plan_devices"]
