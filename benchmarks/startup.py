"""How long the `shapegen` command takes to start: `--help`, `--version`, and `metrics` on two
tiny closed meshes (a box against an octahedron, 2,000 points a side, the occnet convention so
that scoring itself takes a few milliseconds), each as a whole new process, several runs.

    .venv/bin/python benchmarks/startup.py [--runs 7] [--baseline OTHER/.venv/bin/shapegen]

Also timed: `python -c pass` (the interpreter alone, the floor any command pays) and the
imports `metrics` needs before it scores (`import shapegen_data.cli` and
`shapegen_data.eval.cli`). With --baseline (another checkout's console script, e.g. the
main branch's), its commands run interleaved with ours, round by round, so both see the same
load. Figures are wall seconds (min and median over the runs) and, beside them, the child's
CPU seconds (user + sys, min), which a loaded machine inflates less. Goals: `--help` and
`--version` <= 0.3 s, `metrics` on the two tiny meshes <= 0.8 s.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

GOALS = {"--help": 0.3, "--version": 0.3, "metrics": 0.8}

BOX = """\
v -0.5 -0.4 -0.3
v 0.5 -0.4 -0.3
v 0.5 0.4 -0.3
v -0.5 0.4 -0.3
v -0.5 -0.4 0.3
v 0.5 -0.4 0.3
v 0.5 0.4 0.3
v -0.5 0.4 0.3
f 1 3 2
f 1 4 3
f 5 6 7
f 5 7 8
f 1 2 6
f 1 6 5
f 2 3 7
f 2 7 6
f 3 4 8
f 3 8 7
f 4 1 5
f 4 5 8
"""

OCTAHEDRON = """\
v 0.5 0 0
v -0.5 0 0
v 0 0.5 0
v 0 -0.5 0
v 0 0 0.5
v 0 0 -0.5
f 1 3 5
f 3 2 5
f 2 4 5
f 4 1 5
f 3 1 6
f 2 3 6
f 4 2 6
f 1 4 6
"""


def _child_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def run_once(argv: list[str], cwd: Path) -> tuple[float, float]:
    """(wall s, CPU s) of one process; raises if it fails."""
    cpu0, t0 = _child_cpu(), time.perf_counter()
    p = subprocess.run(argv, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                       text=True)
    wall, cpu = time.perf_counter() - t0, _child_cpu() - cpu0
    if p.returncode != 0:
        raise SystemExit(f"startup benchmark: {' '.join(argv)} exited {p.returncode}: "
                         f"{p.stderr.strip().splitlines()[-1:] or ''}")
    return wall, cpu


def commands(exe: str) -> dict[str, list[str]]:
    """What is timed, for one console script ``exe``."""
    metrics = [exe, "metrics", "octahedron.obj", "box.obj", "--convention", "occnet",
               "--pred-points", "2000", "--gt-points", "2000", "--iou-points", "2000"]
    return {"--help": [exe, "--help"], "--version": [exe, "--version"], "metrics": metrics}


def python_of(exe: str) -> str:
    """The interpreter of a console script (its #! line)."""
    first = Path(exe).read_text().splitlines()[0]
    return first[2:].strip() if first.startswith("#!") else sys.executable


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=7, help="Runs of each command (>= 1).")
    ap.add_argument("--baseline", default=None,
                    help="Another checkout's .venv/bin/shapegen, timed interleaved with ours.")
    a = ap.parse_args(argv)
    if a.runs < 1:
        ap.error("--runs must be at least 1")
    ours = str(Path(sys.executable).with_name("shapegen"))
    if not Path(ours).is_file():
        ap.error(f"{ours}: no shapegen console script beside this interpreter (make install)")
    if a.baseline is not None and not Path(a.baseline).is_file():
        ap.error(f"--baseline {a.baseline}: no such file")

    py = python_of(ours)
    jobs = {("ours", k): v for k, v in commands(ours).items()}
    jobs[("ours", "python -c pass")] = [py, "-c", "pass"]
    jobs[("ours", "metrics' imports")] = [py, "-c", "import shapegen_data.cli, "
                                          "shapegen_data.eval.cli"]
    if a.baseline:
        jobs.update({("baseline", k): v for k, v in commands(a.baseline).items()})
        jobs[("baseline", "metrics' imports")] = [
            python_of(a.baseline), "-c", "import shapegen_data.cli, shapegen_data.eval.cli"]

    times: dict[tuple[str, str], list[tuple[float, float]]] = {k: [] for k in jobs}
    with tempfile.TemporaryDirectory(prefix="shapegen-startup-") as tmp:
        tmp = Path(tmp)
        (tmp / "box.obj").write_text(BOX)
        (tmp / "octahedron.obj").write_text(OCTAHEDRON)
        for k, argv_ in jobs.items():  # one untimed run each: disk cache, .pyc files
            run_once(argv_, tmp)
        for r in range(a.runs):
            order = list(jobs) if r % 2 == 0 else list(reversed(jobs))
            for k in order:
                times[k].append(run_once(jobs[k], tmp))

    def stats(k):
        walls = [w for w, _ in times[k]]
        return min(walls), statistics.median(walls), min(c for _, c in times[k])

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"startup: {a.runs} runs each, load average {load:.1f}, {os.cpu_count()} cores")
    print(f"  {'command':<20} {'who':<9} {'min s':>7} {'median s':>9} {'CPU s':>7}  goal")
    for (who, name) in jobs:
        lo, med, cpu = stats((who, name))
        goal = f"<= {GOALS[name]} s" if name in GOALS and who == "ours" else ""
        print(f"  {name:<20} {who:<9} {lo:7.3f} {med:9.3f} {cpu:7.3f}  {goal}")
    parts = []
    for name in GOALS:
        lo, med, cpu = stats(("ours", name))
        part = f"{name} {lo:.2f}/{med:.2f} s (min/median; CPU {cpu:.2f})"
        if a.baseline:
            blo, bmed, bcpu = stats(("baseline", name))
            part += f" vs baseline {blo:.2f}/{bmed:.2f} s (CPU {bcpu:.2f})"
        parts.append(part)
    lo, med, _ = stats(("ours", "python -c pass"))
    parts.append(f"python -c pass {lo:.2f}/{med:.2f} s")
    print(f"BENCH startup: " + " | ".join(parts) + f" | load {load:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
