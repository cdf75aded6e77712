"""The layout of a runs directory: where each run lives and the names of the files it shares.

A run directory is `<runs>/<experiment>/<world>/<model>/seed<k>/`. A run is finished when its
`metrics.json` exists: it is written last, atomically, so its presence means every other
file of the run is complete. This module uses only the standard library, so every layer of
the package (config, experiments, sweep, analysis) can take the layout from it.
"""

from __future__ import annotations

from pathlib import Path

METRICS_FILE = "metrics.json"
"""A run's results, written last: its presence marks the run finished."""
TRAIN_LOG = "train.log"
"""A run's training output (stdout and stderr of `nfwm train`) when a sweep ran it."""
RUN_LOCK = ".lock"
"""The lock a sweep holds on a run's directory while a process of it trains the run."""
SWEEP_LOG = "sweep.jsonl"
"""The sweep's record of every job it started and how it ended, in the runs directory."""
SWEEP_LOG_LOCK = ".sweep.lock"
"""The lock that serialises appends to the sweep log, in the runs directory."""
SUBMITIT_DIR = ".submitit"
"""Where the Slurm executor keeps submitit's job scripts, pickles and Slurm logs by default."""


def run_key(experiment: str, world: str, model: str, seed: int) -> str:
    """The run's path relative to the runs directory, e.g. prediction/ballistic/neural_field/seed0."""
    return f"{experiment}/{world}/{model}/seed{seed}"


def run_dir_for(runs_dir: str | Path, experiment: str, world: str, model: str, seed: int) -> Path:
    """The directory of one run: `runs_dir/experiment/world/model/seed<k>`."""
    return Path(runs_dir) / run_key(experiment, world, model, seed)
