"""Experiments: each turns a resolved `RunConfig` into a run directory.

    prediction   Experiment 1: blind prediction on ballistic and puck (prediction.py)
    catching     Experiment 2: catching policy learned inside a frozen world model (catching.py)
    body_schema  Experiment 3: an analysis of the catching runs' arm world models (body_schema.py)

A run directory is `runs/<experiment>/<world>/<model>/seed<k>/`. A run is finished when its
`metrics.json` exists: it is written last, atomically, so its presence means every other
file of the run is complete.

Seeds batched: `run_experiment_seeds` runs several seeds of one prediction cell with their
training batched as one model (`nfwm.batched.fit_seeds`); each seed still gets its own run
directory, as `run_experiment` writes it, and the batch's checkpoint lives in
`runs/<experiment>/<world>/<model>/batched-seeds-<k1>-<k2>.../`.
"""

from __future__ import annotations

import importlib
from pathlib import Path

EXPERIMENTS = {"prediction": "nfwm.experiments.prediction", "catching": "nfwm.experiments.catching"}
DONE_FILE = "metrics.json"


def run_dir_for(runs_dir: str | Path, experiment: str, world: str, model: str, seed: int) -> Path:
    return Path(runs_dir) / experiment / world / model / f"seed{seed}"


def is_finished(run_dir: str | Path) -> bool:
    return (Path(run_dir) / DONE_FILE).exists()


def check_buildable(cfg) -> None:
    """Build the run's world and model once, so a bad `data.world`, model name or `model.kwargs`
    is a one-line NfwmError before anything is written (the config layer checks only types)."""
    from ..io import NfwmError
    from ..models import MODELS, build_model
    from ..worlds import make_world

    if cfg.experiment not in EXPERIMENTS:
        raise NfwmError(f"unknown experiment {cfg.experiment!r}: choose one of {', '.join(EXPERIMENTS)}")
    world = make_world(cfg.world, **cfg.data.world)  # ParamError names the parameter
    allowed = set(MODELS) | ({"physics", "physics_predictor"} if cfg.experiment == "catching" else set())
    if cfg.model.name not in allowed:
        raise NfwmError(f"unknown model {cfg.model.name!r} for {cfg.experiment}: choose one of {', '.join(sorted(allowed))}")
    if cfg.model.name in MODELS:
        try:
            build_model(cfg.model.name, frame_shape=world.frame_shape, motor_dim=world.action_dim, **cfg.model.kwargs)
        except (TypeError, ValueError) as exc:
            raise NfwmError(f"model.kwargs {cfg.model.kwargs} for {cfg.model.name}: {exc}") from exc


def run_experiment(cfg, runs_dir: str | Path, progress: bool = True) -> Path:
    """Run (or resume, or skip if finished) the run that `cfg` describes; returns its directory."""
    check_buildable(cfg)
    run_dir = run_dir_for(runs_dir, cfg.experiment, cfg.world, cfg.model.name, cfg.seed)
    if not is_finished(run_dir):
        importlib.import_module(EXPERIMENTS[cfg.experiment]).run(cfg, run_dir, progress=progress)
    return run_dir


BATCHED_EXPERIMENTS = ("prediction",)
"""The experiments whose seeds `run_experiment_seeds` can batch (one training stage per run)."""
BATCHED_MODELS = ("neural_field",)
"""The models whose seeds it can batch: those `nfwm.batched.fit_seeds` is written and tested for."""


def batch_dir_for(runs_dir: str | Path, experiment: str, world: str, model: str, seeds) -> Path:
    return Path(runs_dir) / experiment / world / model / ("batched-seeds-" + "-".join(str(s) for s in seeds))


def run_experiment_seeds(cfgs, runs_dir: str | Path, progress: bool = True) -> list[Path]:
    """Run (or resume) the unfinished runs of `cfgs`, seeds of one cell, training them as one batch.

    The configs must differ only in their seed. A single unfinished seed is simply
    `run_experiment`. Returns every run's directory, in the order of cfgs.
    """
    from ..io import NfwmError

    if not cfgs:
        raise NfwmError("run_experiment_seeds needs at least one config")
    first = cfgs[0]
    cell = (first.experiment, first.world, first.model.name)
    for cfg in cfgs:
        check_buildable(cfg)
        if (cfg.experiment, cfg.world, cfg.model.name) != cell:
            raise NfwmError(f"seeds batched together must be of one experiment, world and model: "
                            f"{'/'.join(cell)} and {cfg.experiment}/{cfg.world}/{cfg.model.name}")
    if first.experiment not in BATCHED_EXPERIMENTS:
        raise NfwmError(f"the {first.experiment} experiment cannot batch seeds (only "
                        f"{', '.join(BATCHED_EXPERIMENTS)}): train its seeds one at a time")
    if first.model.name not in BATCHED_MODELS:
        raise NfwmError(f"cannot batch the seeds of {first.model.name} (only {', '.join(BATCHED_MODELS)}): "
                        f"train its seeds one at a time")
    dirs = [run_dir_for(runs_dir, cfg.experiment, cfg.world, cfg.model.name, cfg.seed) for cfg in cfgs]
    todo = [(cfg, d) for cfg, d in zip(cfgs, dirs) if not is_finished(d)]
    if len(todo) == 1:
        run_experiment(todo[0][0], runs_dir, progress=progress)
    elif todo:
        seeds = [cfg.seed for cfg, _ in todo]
        batch_dir = batch_dir_for(runs_dir, *cell, seeds)
        importlib.import_module(EXPERIMENTS[first.experiment]).run_seeds(
            [cfg for cfg, _ in todo], [d for _, d in todo], batch_dir, progress=progress)
    return dirs
