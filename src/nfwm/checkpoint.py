"""checkpoint.pt: the whole training state of a run, written atomically and verified on read.

File layout (a header that can be checked before anything is unpickled):

    NFWM-CHECKPOINT <format version>\\n
    <sha256 hex of the payload>\\n
    <payload: torch.save of a dict of tensors and plain values>

The payload (format version 1):

    format_version    int
    nfwm_version, torch_version   str, for the record
    model_name        str, the config's model.name
    model_hparams     dict, the model's constructor kwargs (model.hparams)
    frame_shape       [C, H, W] and motor_dim int, the remaining build_model arguments
    stages            list of stage names, in training order
    config            dict, the resolved RunConfig
    config_hash       str, config.config_hash of it
    stage_index, stage, step   where training stands: `step` optimiser steps of that stage done
    complete          bool, every stage finished
    model_state       the model's state_dict (CPU tensors)
    optimizer_state   the current stage's Adam state_dict
    sampler_state     the minibatch order: generator state, epoch permutation, position
    rng               torch (and CUDA), numpy and python global RNG states
    log_accum         the partial averages of the next metrics.jsonl line
    wall_s, stage_wall_s   training wall time so far (whole run, current stage)
    summary           per finished stage: final loss, steps, wall time, last evaluation

A file whose header, hash or unpickling fails is refused as corrupt; one from
another format version, model or config is refused as foreign. Refusals never
touch the file.
"""

from __future__ import annotations

import io
import re
from pathlib import Path

import torch

from . import __version__
from .config import diff_keys
from .io import NfwmError, atomic_write, sha256_bytes

FORMAT_VERSION = 1
FILENAME = "checkpoint.pt"
MAGIC = b"NFWM-CHECKPOINT"
WHAT_TO_DO = "delete it to train from scratch, or use another run directory"


def save(path: str | Path, payload: dict) -> None:
    """Write a payload atomically: a reader sees the previous checkpoint or this one, whole."""
    payload = {
        "format_version": FORMAT_VERSION,
        "nfwm_version": __version__,
        "torch_version": str(torch.__version__),
        **payload,
    }
    buf = io.BytesIO()
    torch.save(payload, buf)
    body = buf.getvalue()
    header = MAGIC + b" %d\n" % FORMAT_VERSION + sha256_bytes(body).encode("ascii") + b"\n"
    atomic_write(path, header + body)


def read(path: str | Path) -> dict:
    """The verified payload of a checkpoint file, tensors on the CPU."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise NfwmError(f"checkpoint {path} cannot be read ({exc.strerror}): {WHAT_TO_DO}") from None
    first, _, rest = data.partition(b"\n")
    digest, _, body = rest.partition(b"\n")
    parts = first.split(b" ")
    if len(parts) != 2 or parts[0] != MAGIC or not parts[1].isdigit():
        raise NfwmError(f"checkpoint {path} is corrupt or not an nfwm checkpoint (bad header): {WHAT_TO_DO}")
    version = int(parts[1])
    if version != FORMAT_VERSION:
        raise NfwmError(
            f"checkpoint {path} has format version {version}, this nfwm reads version {FORMAT_VERSION}: "
            f"{WHAT_TO_DO}, or resume it with the nfwm that wrote it"
        )
    if sha256_bytes(body) != digest.decode("ascii", errors="replace"):
        raise NfwmError(f"checkpoint {path} is corrupt (its sha256 does not match; truncated or damaged): {WHAT_TO_DO}")
    try:
        payload = torch.load(io.BytesIO(body), map_location="cpu", weights_only=True)
    except Exception as exc:  # the hash matched, so something else wrote this file
        found = re.search(r"Unsupported global: GLOBAL (\S+)", str(exc))
        why = f"it holds a {found.group(1)}, which is not plain data" if found else type(exc).__name__
        raise NfwmError(f"checkpoint {path} is corrupt (cannot be unpickled: {why}): {WHAT_TO_DO}") from None
    if not isinstance(payload, dict) or payload.get("format_version") != FORMAT_VERSION:
        raise NfwmError(
            f"checkpoint {path} is corrupt (its payload is not a version {FORMAT_VERSION} checkpoint): {WHAT_TO_DO}"
        )
    return payload


def check_compatible(
    payload: dict,
    path: str | Path,
    *,
    model_name: str,
    hparams: dict,
    stages: list[str],
    config: dict,
    config_hash: str,
) -> None:
    """Refuse a checkpoint written for another model or another config."""
    if payload["model_name"] != model_name or payload["model_hparams"] != hparams:
        raise NfwmError(
            f"checkpoint {path} is of model {payload['model_name']!r} "
            f"with hparams {payload['model_hparams']}, "
            f"not {model_name!r} with {hparams}: {WHAT_TO_DO}"
        )
    if list(payload["stages"]) != list(stages):
        raise NfwmError(f"checkpoint {path} has stages {payload['stages']}, this model trains {stages}: {WHAT_TO_DO}")
    if payload["config_hash"] != config_hash:
        changed = diff_keys(payload["config"], config)
        raise NfwmError(
            f"checkpoint {path} was trained with another config "
            f"(differs in: {', '.join(changed) or 'unknown'}): "
            f"{WHAT_TO_DO}, or rerun with the config it was trained with"
        )


def load_model(path: str | Path, device: str | torch.device = "cpu"):
    """The trained model of a checkpoint (or of a run directory), in eval mode.

    Built with nfwm.models.build_model(name, frame_shape, motor_dim, **hparams); hparams
    holding frame_shape or motor_dim themselves take precedence over the stored ones.
    """
    from . import models

    path = Path(path)
    if path.is_dir():
        path = path / FILENAME
    payload = read(path)
    kwargs = dict(payload["model_hparams"])
    frame_shape = tuple(kwargs.pop("frame_shape", payload["frame_shape"]))
    motor_dim = kwargs.pop("motor_dim", payload["motor_dim"])
    model = models.build_model(payload["model_name"], frame_shape, motor_dim, **kwargs)
    model.load_state_dict(payload["model_state"])
    return model.to(device).eval()


def load_config(path: str | Path):
    """The RunConfig a checkpoint was trained with."""
    from .config import from_dict

    return from_dict(read(path)["config"], source=str(path))
