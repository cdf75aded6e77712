"""Trained first stages, kept for the runs of other models that train the same first stage.

Two models can train the same first stage bit for bit: the VAE-LSTM and its pixel-loss
variant train the same VAE and differ only in their LSTM stage. A model says so with

    model.shared_stage(stage) -> a description of what decides that stage's training in the
                                 model (equal for the models that share it), or None

and `fit(..., stage_cache=DIR)` then writes, at the end of that first stage, the run's
checkpoint and its metrics lines to DIR/<stage>-<hash>.pt. A fresh run (no checkpoint yet)
whose key is there starts from it instead of training the stage: it reaches the end of the
stage with the weights, RNG state, summary and metrics lines it would have reached itself,
and trains on from there. The key holds everything that decides them: this package's source
(a hash of its .py files), torch's version, the device and thread count, the stage and the
model's shared description, the resolved config without its `model` table, and hashes of the
training frames, motors and validation frames. An entry that cannot be read or was made for
another key is ignored (logged) and the stage is trained.

`nfwm train` and `nfwm reproduce` keep the entries beside the dataset cache, in
$NFWM_CACHE/stages (default ~/.cache/nfwm/stages): about 5.6 MB for a quick-preset VAE-LSTM.
Deleting the folder costs nothing but the time to train those stages again.
"""

from __future__ import annotations

import functools
import hashlib
import io
import json
import logging
from pathlib import Path

import numpy as np
import torch

from . import checkpoint
from .io import atomic_write, read_jsonl

log = logging.getLogger(__name__)

FORMAT_VERSION = 1


@functools.lru_cache(maxsize=1)
def source_fingerprint() -> str:
    """A hash of the package's Python source: an entry is only used by the code that wrote it."""
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()[:20]


def tensor_digest(t: torch.Tensor | None) -> str | None:
    """sha256 of a tensor's shape, dtype and values (None for None)."""
    if t is None:
        return None
    t = t.detach().cpu().contiguous()
    h = hashlib.sha256(f"{tuple(t.shape)} {t.dtype}".encode())
    h.update(memoryview(t.view(-1).view(torch.uint8).numpy() if t.numel() else np.zeros(0, np.uint8)))
    return h.hexdigest()


def key(model, cfg: dict, stage: str, frames, motors, validation, device) -> dict | None:
    """The key of `model`'s `stage` in a run of resolved config `cfg` on these tensors; None when
    the model shares that stage with no other model."""
    shared = getattr(model, "shared_stage", None)
    description = shared(stage) if callable(shared) else None
    if description is None:
        return None
    k = {
        "format_version": FORMAT_VERSION,
        "source": source_fingerprint(),
        "torch": str(torch.__version__),
        "device": str(device),
        "threads": torch.get_num_threads(),
        "stage": stage,
        "shared": description,
        "config": {k: v for k, v in cfg.items() if k != "model"},
        "frames": tensor_digest(frames),
        "motors": tensor_digest(motors),
        "validation": tensor_digest(validation),
    }
    return json.loads(json.dumps(k, default=str))  # plain JSON values, as the entry keeps them


def entry_path(cache_dir: str | Path, k: dict) -> Path:
    digest = hashlib.sha256(json.dumps(k, sort_keys=True).encode()).hexdigest()[:20]
    return Path(cache_dir) / f"{k['stage']}-{digest}.pt"


def store(cache_dir: str | Path, k: dict, ckpt_path: Path, metrics_path: Path) -> Path:
    """Keep the checkpoint just written at the end of the stage, with the metrics lines so far
    (those of the stage). Written atomically, and over an entry of the same key (the same bytes,
    or a damaged entry that `load` refused)."""
    path = entry_path(cache_dir, k)
    buf = io.BytesIO()
    lines = read_jsonl(metrics_path) if metrics_path.exists() else []
    torch.save({"key": k, "checkpoint": ckpt_path.read_bytes(), "metrics": lines}, buf)
    atomic_write(path, buf.getvalue())
    return path


def load(cache_dir: str | Path, k: dict) -> tuple[dict, list[dict], Path] | None:
    """(the checkpoint payload at the end of the stage, its metrics lines, the entry's path), or
    None when no usable entry is there."""
    path = entry_path(cache_dir, k)
    if not path.exists():
        return None
    try:
        entry = torch.load(path, map_location="cpu", weights_only=True)
        if not isinstance(entry, dict) or entry.get("key") != k:
            raise ValueError("made for another key")
        payload = checkpoint.parse(entry["checkpoint"], path)
        if payload["stage_index"] != 0 or payload["stage"] != k["stage"] or payload["complete"]:
            raise ValueError("not the end of the stage")
        return payload, list(entry["metrics"]), path
    except Exception as exc:  # any unusable entry: the stage is trained instead
        log.warning("stage cache entry %s is unusable (%s); training the stage", path, exc)
        return None
