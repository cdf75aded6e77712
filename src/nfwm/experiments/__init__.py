"""Experiments: each turns a resolved `RunConfig` into a run directory.

    prediction   Experiment 1: blind prediction on ballistic and puck (prediction.py)
    catching     Experiment 2: catching policy learned inside a frozen world model (catching/)
    crowding     Experiment 4: two balls passing close, the paper's open prediction (crowding.py)

Experiment 3 (body schema) has no runs of its own: it is an analysis of the catching runs'
arm world models (`nfwm.analysis.body_schema`).

A run directory is `runs/<experiment>/<world>/<model>/seed<k>/` (`nfwm.runs` owns the layout).
A run is finished when its `metrics.json` exists: it is written last, atomically, so its
presence means every other file of the run is complete.
"""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

from ..runs import METRICS_FILE, run_dir_for

EXPERIMENTS = {
    "prediction": "nfwm.experiments.prediction",
    "catching": "nfwm.experiments.catching",
    "crowding": "nfwm.experiments.crowding",
}
WORLDS = {"prediction": ("ballistic", "puck"), "catching": ("arm",), "crowding": ("balls",)}
"""The worlds each experiment runs on."""
DONE_FILE = METRICS_FILE
"""The file whose presence marks a run finished (`nfwm.runs.METRICS_FILE`)."""

__all__ = [
    "DONE_FILE",
    "EXPERIMENTS",
    "WORLDS",
    "check_buildable",
    "check_pairing",
    "is_finished",
    "run_dir_for",
    "run_experiment",
]


def is_finished(run_dir: str | Path) -> bool:
    """Whether the run in run_dir is finished: its metrics.json, written last, exists."""
    return (Path(run_dir) / DONE_FILE).exists()


def check_pairing(experiment: str, world: str) -> None:
    """A one-line NfwmError if `world` is a world that `experiment` does not run on, saying which it does."""
    from ..io import NfwmError

    if world in WORLDS[experiment]:
        return
    takes = "; ".join(f"{e} takes {' or '.join(ws)}" for e, ws in WORLDS.items())
    others = [e for e, ws in WORLDS.items() if world in ws]
    fix = f"use --world {' or '.join(WORLDS[experiment])}" + (f", or --experiment {others[0]}" if others else "")
    raise NfwmError(f"the {experiment} experiment does not run on the {world} world ({takes}): {fix}")


def check_buildable(cfg) -> None:
    """Build the run's world and model once, so a world the experiment does not run on, a bad
    `data.world`, model name or `model.kwargs` is a one-line NfwmError before anything is written
    (the config layer checks only types)."""
    from ..io import NfwmError
    from ..models import MODELS, build_model
    from ..worlds import make_world, world_class

    if cfg.experiment not in EXPERIMENTS:
        raise NfwmError(f"unknown experiment {cfg.experiment!r}: choose one of {', '.join(EXPERIMENTS)}")
    world_class(cfg.world)  # ParamError for an unknown world
    check_pairing(cfg.experiment, cfg.world)
    world = make_world(cfg.world, **cfg.data.world)  # ParamError names the parameter
    allowed = set(MODELS) | ({"physics", "physics_predictor"} if cfg.experiment == "catching" else set())
    if cfg.model.name not in allowed:
        raise NfwmError(
            f"unknown model {cfg.model.name!r} for {cfg.experiment}: choose one of {', '.join(sorted(allowed))}"
        )
    if cfg.model.name in MODELS:
        try:
            build_model(cfg.model.name, frame_shape=world.frame_shape, motor_dim=world.action_dim, **cfg.model.kwargs)
        except (TypeError, ValueError) as exc:
            raise NfwmError(f"model.kwargs {cfg.model.kwargs} for {cfg.model.name}: {exc}") from exc
    if cfg.train.plateau_every > 0:  # fit needs a validation measure to stop on, and these stages have none
        raise NfwmError(
            f"train.plateau_every={cfg.train.plateau_every}: no stage of a {cfg.experiment} run trained by the "
            "run's train section has a validation measure to stop on; set it to 0 (a catching run's policy "
            "restarts take extra.policy.plateau_every)"
        )


def finished_config_changes(run_dir: str | Path, cfg) -> list[str]:
    """The config keys in which a finished run's config.toml differs from `cfg` (those that change
    results: not train.threads, the progress bar or the like); ["config.toml"] if it cannot be read."""
    from ..config import diff_keys, load_config
    from ..io import NfwmError

    try:
        return diff_keys(load_config(Path(run_dir) / "config.toml"), cfg)
    except NfwmError:
        return ["config.toml"]


def run_experiment(cfg, runs_dir: str | Path, progress: bool = True) -> Path:
    """Run (or resume, or skip if finished) the run that `cfg` describes; returns its directory.
    A finished run is skipped even if its config differs from `cfg`, with a note on stderr naming
    the keys: its results are of its own config."""
    check_buildable(cfg)
    run_dir = run_dir_for(runs_dir, cfg.experiment, cfg.world, cfg.model.name, cfg.seed)
    if not is_finished(run_dir):
        importlib.import_module(EXPERIMENTS[cfg.experiment]).run(cfg, run_dir, progress=progress)
    elif changed := finished_config_changes(run_dir, cfg):
        print(
            f"nfwm: note: {run_dir} is finished, with another config (differs in: {', '.join(changed)}), and is "
            f"kept as it is: to run it with this config, use another --runs directory, or delete its "
            f"{DONE_FILE} (its stages whose config is unchanged then return at once)",
            file=sys.stderr,
        )
    return run_dir
