"""Finding and reading the runs of a runs directory: the one place the analysis reads run directories from.

    find_runs(runs_dir)          every run directory (finished or not) as a Run, sorted
    finished_runs(runs_dir)      {(experiment, world, model): {seed: run directory}} of the finished ones
    runs_of(runs_dir, ...)       the same for one (experiment, world), per model, holding a given file
    load_finished(runs)          the finished runs' metrics.json by group and seed, and notes on unreadable ones
    read_json, read_metrics      a JSON file / a run's metrics.json, or an NfwmError naming the file
    lookup, per_seed             a number at a dotted key of a dict, over one group's seeds

The layout itself (`runs_dir/experiment/world/model/seed<k>`, metrics.json marking a run
finished) belongs to `nfwm.runs`; this module only discovers and reads what it lays out.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..io import NfwmError
from ..runs import METRICS_FILE, run_dir_for, run_key

LABELS = {
    "neural_field": "neural field",
    "vae_lstm": "VAE-LSTM",
    "vae_lstm_pixel": "VAE-LSTM (pixel loss)",
    "conv_lstm": "ConvLSTM",
    "physics": "physics baseline",
    "physics_predictor": "physics, predictor-scored",
}
"""How each model is named in tables, figures and notes."""
ROLLOUTS_FILE = "rollouts.npz"
"""A run's stored evaluation sequences (written by the experiments)."""
SEED_DIR = re.compile(r"seed(\d+)")


@dataclass(frozen=True)
class Run:
    """One run directory runs/<experiment>/<world>/<model>/seed<k>/."""

    experiment: str
    world: str
    model: str
    seed: int
    path: Path

    @property
    def finished(self) -> bool:
        return (self.path / METRICS_FILE).exists()

    @property
    def group(self) -> tuple[str, str, str]:
        return (self.experiment, self.world, self.model)


def group_dir(runs_dir: str | Path, experiment: str, world: str, model: str) -> Path:
    """The directory that holds the seeds of one (experiment, world, model)."""
    return run_dir_for(runs_dir, experiment, world, model, 0).parent


def find_runs(runs_dir: str | Path) -> list[Run]:
    """Every run directory under runs_dir (finished or not), sorted by group then seed."""
    root = Path(runs_dir)
    runs = []
    for d in root.glob(run_key("*", "*", "*", "*")):
        m = SEED_DIR.fullmatch(d.name)
        if m and d.is_dir():
            exp, world, model = d.relative_to(root).parts[:3]
            runs.append(Run(exp, world, model, int(m.group(1)), d))
    return sorted(runs, key=lambda r: (r.group, r.seed))


def finished_runs(runs_dir: str | Path) -> dict[tuple[str, str, str], dict[int, Path]]:
    """{(experiment, world, model): {seed: run directory}} of the finished runs."""
    out: dict = {}
    for r in find_runs(runs_dir):
        if r.finished:
            out.setdefault(r.group, {})[r.seed] = r.path
    return out


def runs_of(runs_dir, experiment: str, world: str, models, need: str = METRICS_FILE) -> dict[str, dict[int, Path]]:
    """{model: {seed: run dir}} of the finished runs that hold the file `need`, models with none left out."""
    found = finished_runs(runs_dir)
    out = {}
    for m in models:
        dirs = {s: d for s, d in found.get((experiment, world, m), {}).items() if (d / need).exists()}
        if dirs:
            out[m] = dirs
    return out


def read_json(path: Path) -> dict:
    """A JSON file as a dict, or an NfwmError naming the file."""
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise NfwmError(f"cannot read {path}: {exc}") from None


def read_metrics(run_dir: Path) -> dict:
    """A run's metrics.json as a dict, or an NfwmError naming the file and the fix."""
    path = Path(run_dir) / METRICS_FILE
    try:
        return read_json(path)
    except NfwmError as exc:
        # metrics.json is written last and atomically: an unreadable one was damaged afterwards
        raise NfwmError(
            f"{exc}; delete it and rerun the run (nfwm train or nfwm reproduce), which evaluates "
            "it again from its finished checkpoints"
        ) from None


def load_finished(runs: Iterable[Run]) -> tuple[dict, dict, list[str]]:
    """The finished runs' metrics: ({group: {seed: metrics}}, {group: {seed: run dir}}, notes).

    A finished run whose metrics.json cannot be read is left out of both and noted.
    """
    metrics_by: dict[tuple, dict[int, dict]] = {}
    dirs_by: dict[tuple, dict[int, Path]] = {}
    notes: list[str] = []
    for r in runs:
        if not r.finished:
            continue
        try:
            metrics_by.setdefault(r.group, {})[r.seed] = read_metrics(r.path)
            dirs_by.setdefault(r.group, {})[r.seed] = r.path
        except NfwmError as exc:
            notes.append(str(exc))
    return metrics_by, dirs_by, notes


def npz_has(path: Path, key: str) -> bool:
    """Whether the .npz file at path stores the array `key`."""
    with np.load(path) as z:
        return key in z.files


def lookup(d, dotted: str):
    """d[dotted] where a mapping holds the dotted key itself, else d["a"]["b"] for "a.b"; None if any part is absent."""
    if isinstance(d, Mapping) and dotted in d:
        return d[dotted]
    for part in dotted.split("."):
        if not isinstance(d, Mapping) or part not in d:
            return None
        d = d[part]
    return d


def per_seed(metrics_by_seed: dict[int, dict], key: str) -> dict[int, float]:
    """{seed: float(metrics[key])} of the seeds whose metrics hold a number at the dotted key."""
    out = {}
    for seed, m in sorted(metrics_by_seed.items()):
        v = lookup(m, key)
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            out[seed] = float(v)
    return out
