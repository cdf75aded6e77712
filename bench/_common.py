"""What every benchmark reports about the machine, the CUDA-aware clock barrier, and the
measured child process of the memory benchmarks."""

from __future__ import annotations

import json
import platform
import subprocess
import sys
import time

import torch


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo (Linux), else what platform knows."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def sync(device: torch.device) -> None:
    """Wait for queued CUDA work, so a timer reads the time the work took."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def run_child(code: str, args: dict) -> tuple[dict, float]:
    """Run `code` in a fresh Python with json args as argv[1]; returns (its last stdout line as
    JSON, the wall seconds). A fresh process, because torch's allocator never gives memory
    back: each peak resident set is then the measured configuration's alone."""
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", code, json.dumps(args)], capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"benchmark child failed for {args}:\n{proc.stderr}")
    return json.loads(proc.stdout.strip().splitlines()[-1]), wall
