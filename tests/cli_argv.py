"""The argument lists of `nfwm train` and `nfwm reproduce` the tests run, built in one place.

The lists start at the subcommand, as `nfwm.cli.main` takes them; a subprocess puts
`NFWM` (this Python's `python -m nfwm`) in front.
"""

from __future__ import annotations

import sys
from pathlib import Path

NFWM = [sys.executable, "-m", "nfwm"]


def train_args(
    runs: Path,
    *,
    preset=None,
    experiment: str = "prediction",
    world: str | None = None,
    model: str = "neural_field",
    seed: int = 0,
    sets=(),
    progress: bool = False,
) -> list[str]:
    """`train` of one run into runs, each of `sets` as a `--set` override."""
    argv = ["train", "--experiment", experiment, "--model", model, "--seed", str(seed), "--runs", str(runs)]
    if preset is not None:
        argv += ["--preset", str(preset)]
    if world:
        argv += ["--world", world]
    if not progress:
        argv.append("--no-progress")
    for text in sets:
        argv += ["--set", text]
    return argv


def reproduce_args(preset, runs: Path, *extra: str) -> list[str]:
    """`reproduce` of preset into runs without progress bars, then `extra`."""
    return ["reproduce", "--preset", str(preset), "--runs", str(runs), "--no-progress", *extra]
