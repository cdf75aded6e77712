"""The grid of a sweep: the preset's [sweep] table, checked key by key, and every run it names."""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from ..config import EXPERIMENTS
from ..io import NfwmError
from ..runs import run_dir_for, run_key

CATCHING_WORLD = "arm"
"""The world of the catching experiment (the only one it has)."""
CROWDING_WORLD = "balls"
"""The world of the crowding experiment (the only one it has)."""

SWEEP_DEFAULTS: dict = {
    "experiments": ["prediction", "catching", "crowding"],
    "seeds": 3,
    "prediction_worlds": ["ballistic", "puck"],
    "prediction_models": ["neural_field", "vae_lstm"],
    "catching_models": ["neural_field", "vae_lstm", "physics"],
    "crowding_models": [],
    "skip": [],
}
"""The keys of a preset's [sweep] table and their defaults. `seeds` runs seeds 0..seeds-1; `skip`
lists run groups, "experiment/world/model", that the grid leaves out (each must be in it). The
crowding experiment, beyond the paper, runs only in a preset that lists its `crowding_models`."""

_NAME = re.compile(r"[A-Za-z0-9_\-]+")


@dataclass(frozen=True, order=True)
class RunSpec:
    """One run of the grid."""

    experiment: str
    """prediction, catching or crowding."""
    world: str
    """The world its sequences come from."""
    model: str
    """The world model (or the catching experiment's physics baseline)."""
    seed: int
    """The seed of the run."""

    @property
    def key(self) -> str:
        """The run's path under the runs directory, e.g. prediction/ballistic/neural_field/seed0."""
        return run_key(self.experiment, self.world, self.model, self.seed)

    def run_dir(self, runs_dir: str | Path) -> Path:
        """The run's directory under runs_dir (`nfwm.runs.run_dir_for`)."""
        return run_dir_for(runs_dir, self.experiment, self.world, self.model, self.seed)


def _describe(value) -> str:
    """A value and its type, for an error message: "str '3'"."""
    return f"{type(value).__name__} {value!r}"


def _check_seeds(value, where: str) -> int:
    """A seed count (an integer >= 1), or an NfwmError naming where it came from."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise NfwmError(f"{where} must be an integer >= 1, got {_describe(value)}")
    return value


def _check_names(value, where: str, allowed=None) -> list:
    """A non-empty list of distinct names (from allowed, if given), or an NfwmError naming where."""
    if not isinstance(value, (list, tuple)) or not value:
        raise NfwmError(f"{where} must be a non-empty list of names, got {_describe(value)}")
    for name in value:
        if not isinstance(name, str) or not _NAME.fullmatch(name):
            raise NfwmError(f"{where}: {name!r} is not a name of letters, digits, _ or -")
        if allowed is not None and name not in allowed:
            raise NfwmError(f"{where}: unknown {name!r} (allowed: {', '.join(allowed)})")
    if len(set(value)) != len(value):
        raise NfwmError(f"{where} lists a name twice: {list(value)}")
    return list(value)


def sweep_settings(preset: dict, name: str = "preset") -> dict:
    """The preset's [sweep] table checked key by key, with `SWEEP_DEFAULTS` for missing keys."""
    table = preset.get("sweep", {})
    if not isinstance(table, dict):
        raise NfwmError(f"{name}: [sweep] must be a table, got {_describe(table)}")
    out = {k: (list(v) if isinstance(v, list) else v) for k, v in SWEEP_DEFAULTS.items()}
    for key, value in table.items():
        where = f"{name}: sweep.{key}"
        if key not in SWEEP_DEFAULTS:
            allowed = ", ".join(f"sweep.{k}" for k in SWEEP_DEFAULTS)
            raise NfwmError(f"{name}: unknown key 'sweep.{key}' (allowed: {allowed})")
        if key == "seeds":
            out[key] = _check_seeds(value, where)
        elif key == "skip":
            out[key] = _check_groups(value, where)
        else:
            out[key] = _check_names(value, where, _allowed_names(key))
    return out


def _check_groups(value, where: str) -> list[str]:
    """A list of distinct "experiment/world/model" names (possibly empty), or an NfwmError naming where."""
    if not isinstance(value, (list, tuple)):
        raise NfwmError(f'{where} must be a list of "experiment/world/model" names, got {_describe(value)}')
    for name in value:
        parts = name.split("/") if isinstance(name, str) else []
        if len(parts) != 3 or not all(_NAME.fullmatch(p) for p in parts):
            raise NfwmError(f'{where}: {name!r} is not an "experiment/world/model" name')
    if len(set(value)) != len(value):
        raise NfwmError(f"{where} lists a name twice: {list(value)}")
    return list(value)


def _allowed_names(key: str) -> tuple[str, ...]:
    """The names a [sweep] list may hold: experiments, registered worlds and models."""
    from ..models import MODELS
    from ..worlds import WORLD_NAMES

    return {
        "experiments": tuple(EXPERIMENTS),
        "prediction_worlds": WORLD_NAMES,
        "prediction_models": tuple(MODELS),
        "catching_models": (*MODELS, "physics", "physics_predictor"),
        "crowding_models": tuple(MODELS),
    }[key]


def grid(preset: dict, seeds: int | None = None, experiments=None, name: str = "preset") -> list[RunSpec]:
    """Every run of the preset's grid: experiment x world x model x seed, in that nesting order.

    `seeds` and `experiments` replace the [sweep] table's `seeds` and `experiments`.
    """
    s = sweep_settings(preset, name)
    n_seeds = s["seeds"] if seeds is None else _check_seeds(seeds, "seeds")
    exps = s["experiments"] if experiments is None else _check_names(experiments, "experiments", EXPERIMENTS)
    worlds = {"prediction": s["prediction_worlds"], "catching": [CATCHING_WORLD], "crowding": [CROWDING_WORLD]}
    groups = [(exp, world, model) for exp in EXPERIMENTS for world in worlds[exp] for model in s[f"{exp}_models"]]
    unknown = [g for g in s["skip"] if tuple(g.split("/")) not in groups]
    if unknown:
        raise NfwmError(
            f"{name}: sweep.skip names {unknown[0]!r}, which is not a run group of the grid "
            f"(one of: {', '.join('/'.join(g) for g in groups)})"
        )
    skip = {tuple(g.split("/")) for g in s["skip"]}
    return [
        RunSpec(exp, world, model, k)
        for exp in exps
        for (e, world, model) in groups
        if e == exp and (e, world, model) not in skip
        for k in range(n_seeds)
    ]
