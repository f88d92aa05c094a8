"""Run the quick benchmarks and print one table of all their figures, with the machine they ran on.

    python benchmarks/run_all.py [--only render train ...] [--markdown /tmp/run_all.md]

``BENCHMARKS`` lists the six it runs (render, hand-eye, tracking, dataset, train, eval); the others (clock, hand-eye
over seeds, realism, motion cues, flow truth) need demo folders or run for long and are run on their own.
``--markdown`` writes a new file (it refuses one that exists: BENCHMARKS.md is written by hand around these figures).

Each benchmark script prints its own figures (ratios measured side by side in one run, medians or best-of-N where
it repeats); this runner collects them into one table per machine. Timings on shared machines are noisy: compare
ratios from the same run, not absolute numbers across runs.
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import platform
import shlex
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent

# (name, script, arguments): the figures each issue asks for.
BENCHMARKS: list[tuple[str, str, list[str]]] = [
    ("render", "bench_render.py", []),
    ("handeye", "bench_handeye.py", []),
    ("tracking", "bench_tracking.py", ["--repeat", "1"]),
    ("dataset", "bench_dataset.py", ["--repeat", "1"]),
    ("train", "bench_train.py", ["--threads", "1"]),
    ("eval", "bench_eval.py", ["--threads", "1"]),
]


def machine() -> str:
    """One line describing this machine: CPU, cores, memory, accelerator, library versions."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = ""
    try:
        kb = int(Path("/proc/meminfo").read_text().split()[1])
        mem = f", {kb / 2**20:.0f} GiB RAM"
    except (OSError, ValueError, IndexError):
        pass
    gpu = "no GPU"
    try:
        import torch

        if torch.cuda.is_available():
            gpu = torch.cuda.get_device_name(0)
        versions = f"torch {torch.__version__}"
    except ImportError:
        versions = "torch missing"
    import cv2
    import numpy

    return (f"{cpu}, {os.cpu_count()} cores{mem}, {gpu}; Python {platform.python_version()}, numpy "
            f"{numpy.__version__}, OpenCV {cv2.__version__}, {versions}; load {os.getloadavg()[0]:.1f}")


def run(name: str, script: str, args: list[str], timeout_s: float) -> tuple[list[str], float, int]:
    """Run one benchmark script; return its non-empty output lines, wall seconds and exit code."""
    started = time.perf_counter()
    cmd = [sys.executable, str(HERE / script), *args]
    print(f"$ {shlex.join(cmd)}", flush=True)
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, cwd=HERE.parent)
        lines, code = proc.stdout.splitlines(), proc.returncode
        if code != 0:
            lines += [f"FAILED (exit {code}): {line}" for line in proc.stderr.strip().splitlines()[-3:]]
    except subprocess.TimeoutExpired:
        lines, code = [f"timed out after {timeout_s:.0f} s"], 124
    lines = [line.rstrip() for line in lines if line.strip()]
    for line in lines:
        print(f"  {line}")
    return lines, time.perf_counter() - started, code


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="+", choices=[b[0] for b in BENCHMARKS], help="run only these")
    parser.add_argument("--timeout", type=float, default=1200.0, help="seconds allowed per benchmark")
    parser.add_argument("--markdown", type=Path, help="also write the table as Markdown to this file")
    args = parser.parse_args()
    if args.markdown is not None and args.markdown.exists():
        parser.error(f"{args.markdown} exists; give a new file for --markdown")
    chosen = [b for b in BENCHMARKS if args.only is None or b[0] in args.only]
    host = machine()
    print(f"machine: {host}")
    results = [(name, *run(name, script, extra, args.timeout)) for name, script, extra in chosen]

    rows = [(name, line) for name, lines, _, _ in results for line in lines]
    width = max(len(r[0]) for r in rows) if rows else 8
    print(f"\nall figures ({dt.date.today()}, {host})")
    for name, line in rows:
        print(f"{name:<{width}}  {line}")
    if args.markdown is not None:
        md = ["# Benchmarks", "", f"Measured {dt.date.today()} with `python benchmarks/run_all.py` on: {host}.", "",
              "Timings come from a shared 2-core machine: read ratios measured in the same run, not absolute",
              "numbers across runs.", "", "| benchmark | figure |", "|---|---|"]
        # A literal pipe would end the table cell, also inside a code span (GFM): escape it.
        cells = [(name, line.strip().replace("|", "\\|")) for name, line in rows]
        md += [f"| {name} | `{cell}` |" for name, cell in cells]
        md += ["", "| benchmark | wall s | exit |", "|---|---|---|"]
        md += [f"| {name} | {secs:.0f} | {code} |" for name, _, secs, code in results]
        args.markdown.write_text("\n".join(md) + "\n")
        print(f"wrote {args.markdown}")
    sys.exit(max((code for *_, code in results), default=0))


if __name__ == "__main__":
    main()
