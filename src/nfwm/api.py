"""The Python entry points: a trained model by name or path, and a whole run directory.

    model = nfwm.from_pretrained("ballistic")     # a shipped name, a run directory or a checkpoint file
    preds = model.rollout(frames, None, n_observed=3)
    run = nfwm.load_run("runs/prediction/ballistic/neural_field/seed0")
    run.config, run.metrics, run.models["world_model"]

Both give models in eval mode; docs/api.md shows them beside the rest of the Python API.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import torch

from . import checkpoint
from .config import RunConfig, load_config
from .io import NfwmError

SHIPPED_ADVICE = "reinstall nfwm, whose package ships it"
RUN_LAYOUT = "runs/<experiment>/<world>/<model>/seed<k>"


def from_pretrained(name_or_path: str | os.PathLike, device: str | torch.device = "cpu") -> torch.nn.Module:
    """The trained model of a shipped name, a run directory or a checkpoint file, in eval mode on `device`.

    name_or_path: "ballistic" or "arm" (`nfwm.animate.PRETRAINED`, small fields trained with the
        quick preset; a directory of that name is "./arm"), a run directory (its world model,
        world_model/checkpoint.pt), a stage directory (its checkpoint.pt) or a checkpoint file.
    The model is a world model (`nfwm.models`), or a stage checkpoint's `CatchPredictor` or `Policy`.
    """
    from .animate import PRETRAINED, pretrained_path

    if isinstance(name_or_path, str) and name_or_path in PRETRAINED:
        return checkpoint.load_model(pretrained_path(name_or_path), device, advice=SHIPPED_ADVICE)
    path = Path(name_or_path)
    if not path.exists():
        if isinstance(name_or_path, str) and len(path.parts) == 1 and not path.suffix:
            raise NfwmError(
                f"unknown pretrained model {name_or_path!r}: choose one of {', '.join(PRETRAINED)}, "
                f"or pass a run directory or checkpoint file that exists"
            )
        raise NfwmError(
            f"no checkpoint file or run directory {path}: pass one that exists, "
            f"or a shipped name ({', '.join(PRETRAINED)})"
        )
    return checkpoint.load_model(path, device)


@dataclass(frozen=True)
class Run:
    """A run directory, loaded: its config, its metrics and the trained model of each stage."""

    path: Path
    config: RunConfig
    """The resolved config of the run (its config.toml)."""
    metrics: dict | None
    """metrics.json, or None while the run is unfinished (every experiment writes it last)."""
    models: dict[str, torch.nn.Module]
    """Stage name -> its model in eval mode, in training order: "world_model" (every run but the
    physics catching baselines), "catch_predictor" (catching runs scored by one) and "policy"
    (catching runs; a `Policy`). Stages still training are left out, and an unfinished catching
    run gives its world model only: which catch predictor and policy it keeps (of the retries and
    restarts) metrics.json says."""

    @property
    def finished(self) -> bool:
        """Whether the run is finished (its metrics.json exists)."""
        return self.metrics is not None

    def __repr__(self) -> str:
        c = self.config
        state = "finished" if self.finished else "unfinished (no metrics.json yet)"
        return (
            f"Run({str(self.path)!r}, {c.experiment}/{c.world}/{c.model.name}/seed{c.seed}, {state}, "
            f"models={list(self.models)})"
        )


def load_run(run_dir: str | os.PathLike, device: str | torch.device = "cpu") -> Run:
    """The config, metrics and trained models of a run directory that `nfwm train` wrote (see `Run`)."""
    path = Path(run_dir)
    if not path.is_dir():
        what = "is a file, not a run directory" if path.exists() else "does not exist"
        raise NfwmError(f"run directory {path} {what}: pass one that nfwm train wrote ({RUN_LAYOUT})")
    if (path / checkpoint.FILENAME).exists():
        raise NfwmError(
            f"{path} is a stage directory (it holds {checkpoint.FILENAME}): pass the run directory above it, "
            f"{path.parent}, or load this stage with nfwm.from_pretrained"
        )
    if not (path / "config.toml").is_file():
        raise NfwmError(f"{path} is not a run directory (it has no config.toml): pass one that nfwm train wrote")
    config = load_config(path / "config.toml")
    metrics = _metrics(path)
    models = {}
    for stage, stage_dir in _stage_dirs(path, metrics).items():
        ckpt = stage_dir / checkpoint.FILENAME
        if ckpt.is_file():
            payload = checkpoint.read(ckpt, checkpoint.LOAD_ADVICE)
            if payload["complete"]:
                models[stage] = checkpoint.build(payload, device)
    return Run(path=path, config=config, metrics=metrics, models=models)


def _metrics(path: Path) -> dict | None:
    """metrics.json of a run directory, or None where it is not written yet."""
    file = path / "metrics.json"
    if not file.exists():
        return None
    try:
        return json.loads(file.read_text())
    except (OSError, ValueError) as exc:
        raise NfwmError(
            f"{file} cannot be read ({type(exc).__name__}): delete it and rerun the run with nfwm train, "
            f"which evaluates its trained stages again"
        ) from None


def _stage_dirs(path: Path, metrics: dict | None) -> dict[str, Path]:
    """The directory of each stage whose model the run keeps: the chosen catch predictor attempt
    and policy restart, once metrics.json names them."""
    dirs = {"world_model": path / checkpoint.WORLD_MODEL_DIR}
    if metrics is None:
        return dirs
    cp, po = metrics.get("catch_predictor"), metrics.get("policy")
    if cp:
        dirs["catch_predictor"] = path / cp["attempts"][cp["chosen_attempt"]]["dir"]
    if po:
        dirs["policy"] = path / po["restarts"][po["chosen_restart"]]["dir"]
    return dirs
