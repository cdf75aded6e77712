"""What a viewer can show: the worlds of a source and the trained models of each.

    catalog = load()                            # the shipped ballistic and arm fields
    catalog = load(pretrained="arm")            # one shipped field
    catalog = load("runs")                      # seed 0 of every model of every world under runs/
    catalog = load("runs/catching/arm/neural_field/seed0")   # one run: its field, policy, catch predictor

A run directory gives its world and world model (and a catching run's policy and catch
predictor); a directory above run directories (a runs root, an experiment or a world directory)
gives every `<world>/<model>/seed<k>` under it, seed 0 of each model (else its lowest seed).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import torch

from ..io import NfwmError
from ..worlds import WORLD_NAMES, World, make_world

SEED_DIR = re.compile(r"seed(\d+)$")
MODEL_ORDER = ("neural_field", "vae_lstm", "vae_lstm_pixel", "conv_lstm")
"""The order of the model selector: the field first, then its baselines."""


@dataclass
class ModelEntry:
    """One trained world model, and the catching run's policy and catch predictor where it has them."""

    model: torch.nn.Module
    source: str
    policy: torch.nn.Module | None = None
    catch_predictor: torch.nn.Module | None = None


@dataclass
class WorldEntry:
    """One world as its models were trained on it: parameters, observation protocol, models."""

    name: str
    world: World
    n_observed: int
    steps: int
    """States per episode of a ball or puck: the sequence length the models were trained on."""
    models: dict[str, ModelEntry] = field(default_factory=dict)

    @property
    def has_policy(self) -> bool:
        return any(m.policy is not None for m in self.models.values())


Catalog = dict[str, WorldEntry]


def load(run_dir: str | Path | None = None, pretrained: str | None = None, device: str = "cpu") -> Catalog:
    """The catalog of a run directory or a shipped name (module docstring); neither gives both shipped fields."""
    from ..animate import PRETRAINED

    if pretrained is not None or run_dir is None:
        names = [pretrained] if pretrained is not None else list(PRETRAINED)
        return {entry.name: entry for entry in (_pretrained(name, device) for name in names)}
    path = Path(run_dir)
    if not path.is_dir():
        raise NfwmError(
            f"no run directory {path}: pass a run directory, a runs root (runs/prediction/<world>/<model>/seed<k>) "
            f"or --pretrained {'|'.join(PRETRAINED)}"
        )
    runs = [path] if (path / "config.toml").is_file() else _run_dirs(path)
    catalog: Catalog = {}
    for run_dir in runs:
        _add_run(catalog, run_dir, device)
    if not catalog:
        raise NfwmError(
            f"{path} holds no finished world model (looked for <world>/<model>/seed<k>/world_model/checkpoint.pt): "
            f"train one with nfwm train, or pass --pretrained ballistic"
        )
    return {name: catalog[name] for name in sorted(catalog, key=_world_rank)}


def _pretrained(name: str, device: str) -> WorldEntry:
    from .. import checkpoint
    from ..animate import pretrained_path

    path = pretrained_path(name)
    cfg = checkpoint.load_config(path)
    model = checkpoint.load_model(path, device)
    entry = _world_entry(cfg)
    entry.models[cfg.model.name] = ModelEntry(model, f"pretrained {name}")
    return entry


def _world_entry(cfg) -> WorldEntry:
    return WorldEntry(cfg.world, make_world(cfg.world, **cfg.data.world), cfg.data.n_observed, cfg.data.seq_len)


def _run_dirs(root: Path) -> list[Path]:
    """Seed 0 (else the lowest seed) of every <world>/<model>/seed<k> at most 4 levels under root."""
    best: dict[Path, tuple[int, Path]] = {}
    for depth in range(1, 5):
        for cfg in root.glob("/".join(["*"] * (depth - 1) + ["seed*", "config.toml"])):
            match = SEED_DIR.match(cfg.parent.name)
            if match:
                seed, model_dir = int(match.group(1)), cfg.parent.parent
                if model_dir not in best or seed < best[model_dir][0]:
                    best[model_dir] = (seed, cfg.parent)
    return [run for _, run in sorted(best.values(), key=lambda s: str(s[1]))]


def _add_run(catalog: Catalog, run_dir: Path, device: str) -> None:
    from ..api import load_run

    run = load_run(run_dir, device)
    if "world_model" not in run.models:
        print(f"nfwm serve: skipped {run_dir}: it has no finished world model")
        return
    cfg = run.config
    entry = catalog.setdefault(cfg.world, _world_entry(cfg))
    if cfg.model.name in entry.models:
        return
    entry.models[cfg.model.name] = ModelEntry(
        run.models["world_model"], str(run_dir), run.models.get("policy"), run.models.get("catch_predictor")
    )
    entry.models = {k: entry.models[k] for k in sorted(entry.models, key=_model_rank)}


def _world_rank(name: str) -> tuple[int, str]:
    return (WORLD_NAMES.index(name) if name in WORLD_NAMES else len(WORLD_NAMES), name)


def _model_rank(name: str) -> tuple[int, str]:
    return (MODEL_ORDER.index(name) if name in MODEL_ORDER else len(MODEL_ORDER), name)
