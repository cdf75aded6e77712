"""Experiments: each turns a resolved `RunConfig` into a run directory.

    prediction   Experiment 1: blind prediction on ballistic and puck (prediction.py)
    catching     Experiment 2: catching policy learned inside a frozen world model (catching.py)
    body_schema  Experiment 3: an analysis of the catching runs' arm world models (body_schema.py)

A run directory is `runs/<experiment>/<world>/<model>/seed<k>/`. A run is finished when its
`metrics.json` exists: it is written last, atomically, so its presence means every other
file of the run is complete.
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


def run_experiment(cfg, runs_dir: str | Path, progress: bool = True) -> Path:
    """Run (or resume, or skip if finished) the run that `cfg` describes; returns its directory."""
    from ..io import NfwmError

    if cfg.experiment not in EXPERIMENTS:
        raise NfwmError(f"unknown experiment {cfg.experiment!r}: choose one of {', '.join(EXPERIMENTS)}")
    run_dir = run_dir_for(runs_dir, cfg.experiment, cfg.world, cfg.model.name, cfg.seed)
    if not is_finished(run_dir):
        importlib.import_module(EXPERIMENTS[cfg.experiment]).run(cfg, run_dir, progress=progress)
    return run_dir
