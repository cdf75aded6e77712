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

A weights-only checkpoint (`export_weights`; the shipped `nfwm/pretrained/*.pt`) keeps
the model's identity (model_name, model_hparams, frame_shape, motor_dim, stages), the
config and config_hash, model_state, `complete` True and `weights_only` True, and
nothing else: no optimiser, sampler, RNG or log state. It loads (`load_model`,
`nfwm.from_pretrained`) but training refuses to resume from it.

`load_model` rebuilds the model of any stage checkpoint: a world model
(`nfwm.models.build_model`), a catch predictor (`CatchPredictor`) or a policy (`Policy`,
the network of a policy stage without its frozen simulator and scorer).
"""

from __future__ import annotations

import io
import re
import warnings
from pathlib import Path

import torch

from . import __version__
from .config import diff_keys
from .io import NfwmError, atomic_write, sha256_bytes

FORMAT_VERSION = 1
FILENAME = "checkpoint.pt"
MAGIC = b"NFWM-CHECKPOINT"
WHAT_TO_DO = "delete it to train from scratch, or use another run directory"
LOAD_ADVICE = "delete it and train the run again, or load another checkpoint"
WORLD_MODEL_DIR = "world_model"
"""The stage directory of a run that holds its world model (prediction and catching runs alike)."""
# What a weights-only checkpoint keeps of a training checkpoint's payload (besides format_version,
# nfwm_version and torch_version, which `save` writes).
WEIGHTS_KEYS = ("model_name", "model_hparams", "frame_shape", "motor_dim", "stages", "config", "config_hash")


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


def read(path: str | Path, advice: str = WHAT_TO_DO) -> dict:
    """The verified payload of a checkpoint file, tensors on the CPU.

    `advice` ends the message of a file that exists but is refused (what the user can do about it).
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise NfwmError(f"no checkpoint {path}: pass the path of an existing checkpoint file") from None
    except OSError as exc:
        raise NfwmError(f"checkpoint {path} cannot be read ({exc.strerror}): {advice}") from None
    return parse(data, path, advice)


def parse(data: bytes, path: str | Path, advice: str = WHAT_TO_DO) -> dict:
    """The verified payload of a checkpoint file's bytes `data` (`path` names them in errors)."""
    first, _, rest = data.partition(b"\n")
    digest, _, body = rest.partition(b"\n")
    parts = first.split(b" ")
    if len(parts) != 2 or parts[0] != MAGIC or not parts[1].isdigit():
        raise NfwmError(f"checkpoint {path} is corrupt or not an nfwm checkpoint (bad header): {advice}")
    version = int(parts[1])
    if version != FORMAT_VERSION:
        raise NfwmError(
            f"checkpoint {path} has format version {version}, this nfwm reads version {FORMAT_VERSION}: "
            f"{advice}, or use the nfwm that wrote it"
        )
    if sha256_bytes(body) != digest.decode("ascii", errors="replace"):
        raise NfwmError(f"checkpoint {path} is corrupt (its sha256 does not match; truncated or damaged): {advice}")
    try:
        payload = torch.load(io.BytesIO(body), map_location="cpu", weights_only=True)
    except Exception as exc:  # the hash matched, so something else wrote this file
        found = re.search(r"Unsupported global: GLOBAL (\S+)", str(exc))
        why = f"it holds a {found.group(1)}, which is not plain data" if found else type(exc).__name__
        raise NfwmError(f"checkpoint {path} is corrupt (cannot be unpickled: {why}): {advice}") from None
    if not isinstance(payload, dict) or payload.get("format_version") != FORMAT_VERSION:
        raise NfwmError(
            f"checkpoint {path} is corrupt (its payload is not a version {FORMAT_VERSION} checkpoint): {advice}"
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
    """Refuse a checkpoint written for another model or another config, or one without the state to resume."""
    if payload.get("weights_only"):
        raise NfwmError(
            f"checkpoint {path} holds weights only (no optimiser, sampler or RNG state), so training cannot "
            f"resume from it: {WHAT_TO_DO} (load it with nfwm.from_pretrained)"
        )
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


def find(path: str | Path) -> Path:
    """The checkpoint file of `path`: a checkpoint file itself, a stage directory's checkpoint.pt,
    or a run directory's world model (world_model/checkpoint.pt)."""
    path = Path(path)
    if not path.exists():
        raise NfwmError(f"no checkpoint file or run directory {path}: pass one that exists")
    if not path.is_dir():
        return path
    for p in (path / FILENAME, path / WORLD_MODEL_DIR / FILENAME):
        if p.is_file():
            return p
    raise NfwmError(
        f"{path} holds no {FILENAME} nor {WORLD_MODEL_DIR}/{FILENAME}: pass a run directory whose world model "
        f"has begun training, a stage directory or a checkpoint file (nfwm.load_run loads every stage of a run)"
    )


def build(payload: dict, device: str | torch.device = "cpu") -> torch.nn.Module:
    """The model of a checkpoint payload, its weights loaded, in eval mode on `device`.

    A world model is built with nfwm.models.build_model(name, frame_shape, motor_dim, **hparams);
    hparams holding frame_shape or motor_dim themselves take precedence over the stored ones.
    A catch predictor is a `CatchPredictor`, a policy stage's the `Policy` it trained.
    """
    from . import models

    name, kwargs, state = payload["model_name"], dict(payload["model_hparams"]), payload["model_state"]
    if name == "catch_predictor":
        from .models.catch_predictor import CatchPredictor

        model = CatchPredictor(**kwargs)
    elif name == "policy":
        from .models.policy import Policy

        model = Policy(**kwargs)
        # A policy stage trains a PolicyTrainer, whose state is the policy's under "policy.".
        state = {k.removeprefix("policy."): v for k, v in state.items()}
    else:
        frame_shape = tuple(kwargs.pop("frame_shape", payload["frame_shape"]))
        motor_dim = kwargs.pop("motor_dim", payload["motor_dim"])
        model = models.build_model(name, frame_shape, motor_dim, **kwargs)
    model.load_state_dict(state)
    try:
        model = model.to(device)
    except (RuntimeError, AssertionError, ValueError) as exc:
        why = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise NfwmError(f"cannot put the model on device {device!r} ({why}): pass device='cpu'") from None
    return model.eval()


def load_model(path: str | Path, device: str | torch.device = "cpu", advice: str = LOAD_ADVICE) -> torch.nn.Module:
    """The trained model of a checkpoint file, a stage directory or a run directory (its world
    model), in eval mode on `device` (see `build`). A checkpoint whose training has not finished
    loads its weights so far, with a warning. `advice` ends the message of a refused file."""
    path = find(path)
    payload = read(path, advice)
    if not payload["complete"]:
        warnings.warn(
            f"checkpoint {path} is mid-training (stage {payload['stage']!r}, step {payload['step']}): "
            f"these are its weights so far",
            stacklevel=2,
        )
    return build(payload, device)


def load_config(path: str | Path):
    """The RunConfig a checkpoint (file, stage directory or run directory) was trained with."""
    from .config import from_dict

    path = find(path)
    return from_dict(read(path, LOAD_ADVICE)["config"], source=str(path))


def export_weights(src: str | Path, dst: str | Path) -> Path:
    """Write the weights-only checkpoint of the finished checkpoint `src` to `dst`; returns dst.

    It keeps what rebuilds the model and says how it was trained (see the module docstring), so
    a model loaded from dst is the model loaded from src, bit for bit; src is left as it is.
    """
    src, dst = find(src), Path(dst)
    payload = read(src, LOAD_ADVICE)
    if not payload["complete"]:
        raise NfwmError(
            f"checkpoint {src} is mid-training (stage {payload['stage']!r}, step {payload['step']}): "
            f"finish the run (rerun nfwm train), then export its weights"
        )
    kept = {k: payload[k] for k in ("nfwm_version", "torch_version", *WEIGHTS_KEYS)}
    save(dst, {**kept, "complete": True, "weights_only": True, "model_state": payload["model_state"]})
    return dst
