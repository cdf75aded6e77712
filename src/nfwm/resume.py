"""What `fit` writes into checkpoint.pt and what it restores from it to resume exactly.

`nfwm.checkpoint` owns the file (header, hash, verified read); this module owns the payload
`fit` fills it with (`checkpoint_payload`, written through a `CheckpointWriter` that holds what
stays the same for the whole run), the model hparams a checkpoint can record and compare, the
global RNG states (dropout, VAE sampling) that travel with it, the precision a resumed run
keeps, and the metrics.jsonl lines after the checkpoint, dropped because those steps are
trained again.
"""

from __future__ import annotations

import random
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from . import checkpoint
from . import precision as _precision
from .io import NfwmError, atomic_write_jsonl, read_jsonl
from .precision import resolve_precision


def run_precision(name: str, device: torch.device, resumed: dict | None, checkpoint_path: Path) -> str:
    """The precision a run trains in: train.precision resolved when it begins (`resumed` None); on
    resume the one its checkpoint records in `resumed` (float32 for checkpoints from before the
    setting), so a run goes on in the arithmetic it began with, on any machine."""
    if resumed is None:
        return resolve_precision(name, device)
    precision = resumed.get("precision", "float32")
    if precision == "bfloat16" and device.type == "cpu" and not _precision.cpu_has_amx():
        warnings.warn(
            f"{checkpoint_path} began in bfloat16, which this CPU has no AMX for: it goes on in bfloat16, "
            f'emulated and several times slower (docs/training.md, "Precision")',
            stacklevel=4,
        )
    return precision


# ---------------------------------------------------------------------------
# Global RNG states (dropout, VAE sampling) travel with the checkpoint.


def rng_state() -> dict:
    np_state = np.random.get_state(legacy=False)
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() and torch.cuda.is_initialized() else None,
        "numpy": {
            "key": np_state["state"]["key"].tolist(),
            "pos": int(np_state["state"]["pos"]),
            "has_gauss": int(np_state["has_gauss"]),
            "gauss": float(np_state["gauss"]),
        },
        "python": random.getstate(),
    }


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    if state["cuda"] is not None and torch.cuda.is_available() and len(state["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(state["cuda"])
    n = state["numpy"]
    np.random.set_state(("MT19937", np.array(n["key"], dtype=np.uint32), n["pos"], n["has_gauss"], n["gauss"]))
    random.setstate(state["python"])


# ---------------------------------------------------------------------------
# The payload.


def checkpoint_payload(
    identity: dict,
    frame_shape,
    motor_dim: int,
    cfg_dict: dict,
    cfg_hash: str,
    *,
    stage_index: int,
    stage: str,
    step: int,
    complete: bool,
    model_state: dict,
    optimizer_state: dict,
    sampler_state: dict,
    log_accum: dict,
    wall_s: float,
    stage_wall_s: float,
    summary: dict,
) -> dict:
    """A run's checkpoint.pt payload (the format nfwm.checkpoint documents), as fit resumes from it."""
    return {
        "model_name": identity["model_name"],
        "model_hparams": identity["hparams"],
        "stages": identity["stages"],
        "frame_shape": list(frame_shape),
        "motor_dim": motor_dim,
        "config": cfg_dict,
        "config_hash": cfg_hash,
        "stage_index": stage_index,
        "stage": stage,
        "step": step,
        "complete": complete,
        "model_state": model_state,
        "optimizer_state": optimizer_state,
        "sampler_state": sampler_state,
        "rng": rng_state(),
        "log_accum": log_accum,
        "wall_s": wall_s,
        "stage_wall_s": stage_wall_s,
        "summary": summary,
    }


def plain_hparams(hparams) -> dict:
    """The model's hparams, checked to be plain values a checkpoint can record and compare."""

    def check(value, key):
        if isinstance(value, dict):
            for k, v in value.items():
                check(v, f"{key}.{k}")
        elif isinstance(value, (list, tuple)):
            for i, v in enumerate(value):
                check(v, f"{key}[{i}]")
        elif value is not None and not isinstance(value, (bool, int, float, str)):
            raise NfwmError(
                f"model.hparams{key} is a {type(value).__name__}: hparams must hold only numbers, strings, "
                f"booleans, None, lists and dicts"
            )

    if not isinstance(hparams, dict):
        raise NfwmError(
            f"model.hparams must be a dict of the constructor's keyword arguments, got {type(hparams).__name__}"
        )
    check(hparams, "")
    return dict(hparams)


@dataclass(frozen=True)
class CheckpointWriter:
    """Writes a run's checkpoint.pt: what stays the same for the whole run (the model's identity,
    the data's frame shape and motor dimension, the config and its hash) is given once, the
    training state at each `save`."""

    path: Path
    identity: dict
    frame_shape: tuple
    motor_dim: int
    cfg_dict: dict
    cfg_hash: str

    def save(self, model, opt, sampler, accum, stage_index, stage, step, complete, wall_s, stage_wall_s, summary):
        """Write the payload of `model`, its optimiser `opt`, the minibatch `sampler` and the log
        sums `accum` at `step` of `stage` (the CPU copy of the weights; the global RNG states now)."""
        checkpoint.save(
            self.path,
            checkpoint_payload(
                self.identity,
                self.frame_shape,
                self.motor_dim,
                self.cfg_dict,
                self.cfg_hash,
                stage_index=stage_index,
                stage=stage,
                step=step,
                complete=complete,
                model_state={k: v.detach().cpu() for k, v in model.state_dict().items()},
                optimizer_state=opt.state_dict(),
                sampler_state=sampler.state_dict(),
                log_accum=accum.state(),
                wall_s=wall_s,
                stage_wall_s=stage_wall_s,
                summary=summary,
            ),
        )


# ---------------------------------------------------------------------------
# Resume.


def truncate_metrics(path: Path, stage_index: int, step: int) -> None:
    """Keep the lines up to the checkpoint: the steps after it are trained (and logged) again."""
    if not path.exists():
        return
    keep = [
        r
        for r in read_jsonl(path)
        if isinstance(r.get("stage_index"), int)
        and isinstance(r.get("step"), int)
        and (r["stage_index"], r["step"]) <= (stage_index, step)
    ]
    atomic_write_jsonl(path, keep)
