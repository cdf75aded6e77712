"""What every benchmark reports about the machine, and the CUDA-aware clock barrier."""

from __future__ import annotations

import platform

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
