"""Where and in which arithmetic a run trains: the device, AMX detection, bfloat16 autocast, compiling."""

from __future__ import annotations

import importlib.util
import os
import shutil

import torch

from .io import NfwmError


def resolve_device(name: str) -> torch.device:
    """ "auto" -> CUDA when available, else the CPU; "cuda" without CUDA is an error."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda":
        if not torch.cuda.is_available():
            raise NfwmError('train.device="cuda" but torch sees no CUDA device: use train.device=auto or cpu')
        return torch.device("cuda")
    if name == "cpu":
        return torch.device("cpu")
    raise NfwmError(f"train.device={name!r} is invalid: must be one of 'auto', 'cpu', 'cuda'")


def cpu_has_amx() -> bool:
    """Whether this CPU has AMX tiles (Intel Sapphire Rapids and later) that oneDNN may use for bfloat16.

    ONEDNN_MAX_CPU_ISA set to an instruction set below AMX (AVX2, AVX512_CORE_BF16, ...) caps
    oneDNN there, and then this is False too: bfloat16 would be emulated, which is slower.
    """
    isa = os.environ.get("ONEDNN_MAX_CPU_ISA", "").strip().upper()
    if isa and isa not in ("ALL", "DEFAULT") and "AMX" not in isa:
        return False
    try:
        return bool(torch.cpu._is_amx_tile_supported())
    except (AttributeError, RuntimeError):  # an older torch, or a CPU torch cannot query
        return False


def resolve_precision(name: str, device: torch.device) -> str:
    """train.precision -> "float32" or "bfloat16" on `device`; "auto" takes bfloat16 only where it measured faster.

    That is a CPU with AMX tiles: without them oneDNN emulates bfloat16, which is slower
    (bench/precision.py, docs/performance.md). CUDA: unmeasured, float32.
    """
    if name == "auto":
        return "bfloat16" if device.type == "cpu" and cpu_has_amx() else "float32"
    if name in ("float32", "bfloat16"):
        return name
    raise NfwmError(f"train.precision={name!r} is invalid: must be one of 'auto', 'float32', 'bfloat16'")


def autocast(device: torch.device, precision: str):
    """The context a training step's forward runs in: bfloat16 autocast, or nothing for float32."""
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bfloat16")


def can_compile(device: torch.device) -> bool:
    """Whether torch.compile's default backend can build code for `device` here: a C++ compiler
    (the CXX environment variable, else g++, c++ or clang++ on the PATH) for the CPU, Triton for CUDA."""
    if device.type == "cuda":
        return importlib.util.find_spec("triton") is not None
    compilers = [os.environ["CXX"]] if os.environ.get("CXX") else ["g++", "c++", "clang++"]
    return any(shutil.which(c) for c in compilers)


def resolve_compile(name: str, device: torch.device, key: str) -> bool:
    """An "off"/"on"/"auto" compile setting `key` -> whether to compile on `device`."""
    if name == "auto":
        return can_compile(device)
    if name in ("on", "off"):
        return name == "on"
    raise NfwmError(f"{key}={name!r} is invalid: must be one of 'off', 'on', 'auto'")
