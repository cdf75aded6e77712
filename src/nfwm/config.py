"""The typed run configuration: dataclasses, TOML presets, layering, overrides, validation.

A run is fully described by a `RunConfig`. It is resolved from a preset (a TOML
file shipped as package data, `nfwm/configs/<name>.toml`, or any path) in layers,
each overriding the one before:

    dataclass defaults
      <- [<experiment>]                     e.g. [prediction]
      <- [<experiment>.<world>]             e.g. [prediction.ballistic]
      <- [<experiment>.<model>]             e.g. [prediction.neural_field]
      <- [<experiment>.<world>.<model>]     e.g. [prediction.ballistic.vae_lstm]
      <- overrides                          e.g. train.lr=3e-4

Each layer holds the sections `data`, `train`, `model` (only `model.kwargs`) and
`extra`. Every key and every value type is checked where it comes from, so a typo
fails at once with a one-line `NfwmError` naming the full key and the file table
or override it came from. `data.world`, `model.kwargs` and `extra` are free
tables: the world, the model and the experiment they configure check them.

`to_toml` writes a resolved config back (`config.toml` of a run directory) and
`from_dict(tomllib.loads(...))` reads it; `config_hash` fingerprints everything
that determines the trained weights, so a checkpoint from another config is refused.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
import re
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

import tomli_w

from .io import NfwmError, atomic_write_text
from .presets import load_preset, parse_override, shipped_presets  # noqa: F401 (the config API)
from .runs import run_dir_for

EXPERIMENTS = ("prediction", "catching", "crowding")
SECTIONS = ("data", "train", "model", "extra")
# Keys a preset may hold at its top level besides the experiment tables.
PRESET_TOP_KEYS = ("sweep", "description")
# Settings that change how a run is executed or logged, never the weights it trains.
NOT_HASHED = {
    "preset": None,
    "train": ("device", "threads", "log_every", "eval_every", "checkpoint_every", "tensorboard"),
}


@dataclass
class DataConfig:
    """The sequences a world model is trained and evaluated on."""

    n_train: int = 256
    """Number of training sequences."""
    n_test: int = 64
    """Number of held-out evaluation sequences."""
    seq_len: int = 50
    """Frames per sequence (observed + blind)."""
    n_observed: int = 3
    """Frames the model sees before it runs blind (the paper: 3)."""
    world: dict = field(default_factory=dict)
    """Overrides of the world's parameter dataclass (checked by the world)."""


@dataclass
class TrainConfig:
    """The optimiser, the schedule, the horizon curriculum and the run's cadence."""

    steps: int = 500
    """Optimiser steps per training stage (a two-stage model trains 2 x steps)."""
    batch_size: int = 16
    """Sequences per minibatch."""
    lr: float = 1e-3
    """Peak Adam learning rate."""
    lr_schedule: Literal["constant", "cosine"] = "cosine"
    """After warmup: hold the peak ("constant") or decay it to 0 by a half cosine ("cosine")."""
    warmup_steps: int = 0
    """Linear warmup from lr / warmup_steps to lr over this many steps (0 = none)."""
    grad_clip: float = 1.0
    """Clip the global gradient norm to this value (0 = off)."""
    horizon_start: int = 1
    """Blind steps trained on at the start of the curriculum."""
    horizon_ramp_steps: int = 0
    """Steps over which the blind horizon grows linearly from horizon_start to
    seq_len - n_observed (0 = the full horizon from the start)."""
    checkpoint_every: int = 100
    """Write checkpoint.pt every this many steps (0 = only at the end of each stage)."""
    log_every: int = 10
    """Append a line to metrics.jsonl every this many steps."""
    eval_every: int = 0
    """Call the evaluation function every this many steps (0 = only at the end of each stage)."""
    goal_extend_steps: int = 0
    """A stage whose model sets it a goal on held-out validation data (`stage_goal`; the VAE-LSTM's
    VAE: sharp reconstructions) and ends short of it trains this many steps more, the warmup and
    schedule run again over them (0 = never: every stage runs train.steps)."""
    goal_max_extensions: int = 3
    """At most this many extensions of a stage; one still short of its goal after them is recorded
    as such (its "goal" entries in metrics.json) with a warning."""
    plateau_every: int = 0
    """Every this many steps, measure the stage on held-out validation data (the `plateau_fn` its
    caller gives `fit`, higher better) and end the stage where the measure rose by less than
    `plateau_min_gain` since the previous measurement (so the earliest stop is at 2 x plateau_every).
    The lr schedule stays that of train.steps, so a stage stopped at step k has the weights a full
    one has at step k. 0 = never: every stage runs its steps."""
    plateau_min_gain: float = 0.0
    """The least rise of the plateau measure between two measurements that keeps a stage training."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """Where to train: "auto" takes CUDA when available."""
    threads: int = 0
    """torch.set_num_threads for the run (0 = leave torch's default)."""
    precision: Literal["auto", "float32", "bfloat16"] = "float32"
    """The training step's arithmetic: "bfloat16" runs its forward under torch.autocast (the
    convolutions and matmuls in bfloat16; the weights, the optimiser and the loss stay float32);
    "auto" takes bfloat16 on a CPU with AMX tiles, where it is faster, and float32 elsewhere
    (docs/performance.md). Evaluation always runs in float32. A resumed run keeps its precision."""
    tensorboard: bool = False
    """Also write the metrics.jsonl numbers as TensorBoard scalars into <run_dir>/tensorboard/, at
    the global step (needs the tensorboard package)."""


@dataclass
class ModelConfig:
    """Which world model, and its constructor arguments."""

    name: str = "neural_field"
    """Registered model name, passed to nfwm.models.build_model."""
    kwargs: dict = field(default_factory=dict)
    """Constructor keyword arguments (checked by the model)."""


@dataclass
class RunConfig:
    """Everything that defines one run: what is trained, on what, and how."""

    experiment: Literal["prediction", "catching", "crowding"] = "prediction"
    """Which experiment of the paper (crowding: the paper's open prediction, Experiment 4)."""
    world: str = "ballistic"
    """Which world the sequences come from."""
    seed: int = 0
    """Seeds the data, the model's initialisation and the training order."""
    preset: str = ""
    """The preset this config was resolved from (a name or a path)."""
    data: DataConfig = field(default_factory=DataConfig)
    """The sequences."""
    train: TrainConfig = field(default_factory=TrainConfig)
    """The training loop."""
    model: ModelConfig = field(default_factory=ModelConfig)
    """The world model."""
    extra: dict = field(default_factory=dict)
    """Experiment-specific settings (checked by the experiment)."""

    @property
    def blind_steps(self) -> int:
        return self.data.seq_len - self.data.n_observed

    def identity(self) -> dict:
        """What names the run, as metrics.json opens with it."""
        return {
            "experiment": self.experiment,
            "world": self.world,
            "model": self.model.name,
            "seed": self.seed,
            "preset": self.preset,
        }


SECTION_CLASSES = {"data": DataConfig, "train": TrainConfig, "model": ModelConfig}


# ---------------------------------------------------------------------------
# Type checking of one value against a dataclass field.


def _describe(value) -> str:
    return f"{type(value).__name__} {value!r}"


def _check_value(key: str, value, hint, source: str, finite: bool = False):
    """The value converted to the field's type, or an NfwmError naming the key (floats also finite if `finite`)."""
    where = f"{source}: " if source else ""
    if dataclasses.is_dataclass(hint):
        return parse_dataclass(hint, value, key, source, finite)
    if typing.get_origin(hint) is Literal:
        choices = typing.get_args(hint)
        if not isinstance(value, str) or value not in choices:
            raise NfwmError(f"{where}{key} must be one of {', '.join(map(repr, choices))}, got {_describe(value)}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise NfwmError(f"{where}{key} must be true or false, got {_describe(value)}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise NfwmError(f"{where}{key} must be an integer, got {_describe(value)}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or (finite and not math.isfinite(value)):
            raise NfwmError(f"{where}{key} must be a {'finite ' if finite else ''}number, got {_describe(value)}")
        return float(value)
    if hint is tuple:
        if (
            not isinstance(value, (list, tuple))
            or not value
            or any(isinstance(v, bool) or not isinstance(v, int) or v < 1 for v in value)
        ):
            raise NfwmError(f"{where}{key} must be a non-empty list of integers >= 1, got {_describe(value)}")
        return tuple(value)
    if hint is str:
        if not isinstance(value, str):
            raise NfwmError(f"{where}{key} must be a string, got {_describe(value)}")
        return value
    if hint is dict:
        if not isinstance(value, dict):
            raise NfwmError(f"{where}{key} must be a table, got {_describe(value)}")
        return copy.deepcopy(value)
    raise TypeError(f"unsupported config field type {hint!r} for {key}")


def _unknown(key: str, allowed, source: str) -> NfwmError:
    where = f"{source}: " if source else ""
    return NfwmError(f"{where}unknown key {key!r} (allowed: {', '.join(sorted(allowed))})")


def check_fields(cls, table: dict, prefix: str, source: str = "", allowed=None, finite: bool = False) -> dict:
    """A checked copy of a table of the dataclass `cls`'s fields: every key one of `allowed` (default: all
    fields) and every value of its field's type, as a one-line NfwmError naming `prefix`.key otherwise."""
    hints = typing.get_type_hints(cls)
    allowed = [f.name for f in dataclasses.fields(cls)] if allowed is None else allowed
    out = {}
    for key, value in table.items():
        if key not in allowed:
            raise _unknown(
                f"{prefix}.{key}" if prefix else key, [f"{prefix}.{a}" if prefix else a for a in allowed], source
            )
        out[key] = _check_value(f"{prefix}.{key}" if prefix else key, value, hints[key], source, finite)
    return out


def parse_dataclass(cls, table, prefix: str, source: str = "", finite: bool = True):
    """An instance of the settings dataclass `cls` from a table (an experiment's `extra`), nested settings
    dataclasses included; every key and type checked as `check_fields` does, floats finite by default."""
    if not isinstance(table, dict):
        raise NfwmError(f"{f'{source}: ' if source else ''}{prefix} must be a table, got {_describe(table)}")
    return cls(**check_fields(cls, table, prefix, source, finite=finite))


def _check_layer(layer: dict, source: str) -> dict:
    """Check a preset table or override layer holding only sections (data, train, model, extra); returns a
    checked copy. The model name is the `model` argument of resolve, not a layer setting."""
    out = {}
    for key, table in layer.items():
        if key not in SECTIONS:
            raise _unknown(key, SECTIONS, source)
        if not isinstance(table, dict):
            raise NfwmError(f"{source}: {key} must be a table, got {_describe(table)}")
        out[key] = (
            copy.deepcopy(table)
            if key == "extra"
            else check_fields(SECTION_CLASSES[key], table, key, source, ["kwargs"] if key == "model" else None)
        )
    return out


def _merge(base: dict, top: dict) -> dict:
    """Recursive dict merge: tables merge key by key, anything else is replaced."""
    out = dict(base)
    for key, value in top.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


# ---------------------------------------------------------------------------
# Construction and validation.


def _check_min(key: str, value: int, minimum: int = 1) -> None:
    if value < minimum:
        raise NfwmError(f"{key}={value} is out of range: must be an integer >= {minimum}")


def validate(cfg: RunConfig) -> RunConfig:
    """Range checks across fields; returns cfg. Types are checked when the config is built."""
    d, t = cfg.data, cfg.train
    for key, name in (("world", cfg.world), ("model.name", cfg.model.name)):
        if not name or not re.fullmatch(r"[A-Za-z0-9_\-]+", name):
            raise NfwmError(f"{key}={name!r} is invalid: must be a non-empty name of letters, digits, _ or -")
    _check_min("seed", cfg.seed, 0)
    _check_min("data.n_train", d.n_train)
    _check_min("data.n_test", d.n_test)
    _check_min("data.seq_len", d.seq_len, 2)
    _check_min("data.n_observed", d.n_observed)
    if d.n_observed >= d.seq_len:
        raise NfwmError(
            f"data.n_observed={d.n_observed} is out of range: must be < data.seq_len ({d.seq_len}) "
            "so some steps are blind"
        )
    _check_min("train.steps", t.steps)
    _check_min("train.batch_size", t.batch_size)
    if t.batch_size > d.n_train:
        raise NfwmError(f"train.batch_size={t.batch_size} is out of range: must be <= data.n_train ({d.n_train})")
    if not (math.isfinite(t.lr) and t.lr > 0):
        raise NfwmError(f"train.lr={t.lr} is out of range: must be a finite number > 0")
    _check_min("train.warmup_steps", t.warmup_steps, 0)
    if t.warmup_steps > t.steps:
        raise NfwmError(
            f"train.warmup_steps={t.warmup_steps} is out of range: must be <= train.steps ({t.steps}); "
            "lower train.warmup_steps or raise train.steps"
        )
    if not (math.isfinite(t.grad_clip) and t.grad_clip >= 0):
        raise NfwmError(f"train.grad_clip={t.grad_clip} is out of range: must be a finite number >= 0 (0 = off)")
    _check_min("train.horizon_start", t.horizon_start)
    _check_min("train.horizon_ramp_steps", t.horizon_ramp_steps, 0)
    if t.horizon_ramp_steps > 0 and t.horizon_start > cfg.blind_steps:
        raise NfwmError(
            f"train.horizon_start={t.horizon_start} is out of range: must be <= the blind steps "
            f"(data.seq_len - data.n_observed = {cfg.blind_steps})"
        )
    _check_min("train.checkpoint_every", t.checkpoint_every, 0)
    _check_min("train.log_every", t.log_every)
    _check_min("train.eval_every", t.eval_every, 0)
    _check_min("train.goal_extend_steps", t.goal_extend_steps, 0)
    _check_min("train.goal_max_extensions", t.goal_max_extensions, 0)
    _check_min("train.plateau_every", t.plateau_every, 0)
    if not math.isfinite(t.plateau_min_gain):
        raise NfwmError(f"train.plateau_min_gain={t.plateau_min_gain} is out of range: must be a finite number")
    _check_min("train.threads", t.threads, 0)
    return cfg


def from_dict(d: dict, source: str = "config") -> RunConfig:
    """A validated RunConfig from a nested dict (as `to_toml` writes it); missing keys take defaults."""
    if not isinstance(d, dict):
        raise NfwmError(f"{source}: a config must be a table, got {_describe(d)}")
    return validate(RunConfig(**check_fields(RunConfig, d, "", source)))


def to_dict(cfg: RunConfig) -> dict:
    return dataclasses.asdict(cfg)


# ---------------------------------------------------------------------------
# Presets and overrides, layered (reading them: nfwm.presets).


def _check_preset(preset: dict, name: str) -> None:
    """Check the structure of every table of a preset, selected or not, so typos fail early."""
    for key, value in preset.items():
        if key not in EXPERIMENTS + PRESET_TOP_KEYS:
            raise _unknown(key, EXPERIMENTS + PRESET_TOP_KEYS, f"preset {name}")
        if key == "description":
            continue
        if not isinstance(value, dict):
            raise NfwmError(f"preset {name}: [{key}] must be a table, got {_describe(value)}")
        if key != "sweep":  # the sweep checks its own table
            _check_named_table(value, key, name, depth=0)


def _check_named_table(table: dict, path: str, name: str, depth: int) -> None:
    """An experiment table (depth 0) holds sections and world or model tables (depth 1),
    and a world table holds sections and model tables (depth 2), which hold only sections."""
    _check_layer({k: v for k, v in table.items() if k in SECTIONS}, f"preset {name} [{path}]")
    allowed = list(SECTIONS) + [["<world>", "<model>"], ["<model>"], []][depth]
    for key, value in table.items():
        if key in SECTIONS:
            continue
        if depth == 2 or not isinstance(value, dict):
            raise _unknown(f"{path}.{key}", [f"{path}.{a}" for a in allowed], f"preset {name}")
        _check_named_table(value, f"{path}.{key}", name, depth + 1)


# The schedule lengths that an override of train.steps below them scales down with it.
CURRICULUM = ("warmup_steps", "horizon_ramp_steps")


def _fit_curriculum(train: dict, preset_steps: int, given: set[str], preset: str) -> str | None:
    """Scale the warmup and the horizon ramp in `train` (the merged train table) by the factor by
    which an override lowered train.steps, if the steps are now shorter than either of them; the
    lengths the overrides set themselves are kept. Returns a one-line note of what was scaled."""
    steps = train.get("steps", TrainConfig.steps)
    scalable = [k for k in CURRICULUM if k not in given]
    if "steps" not in given or not 0 < steps < preset_steps:
        return None
    if not any(train.get(k, getattr(TrainConfig, k)) > steps for k in scalable):
        return None
    changes = []
    for key in scalable:
        old = train.get(key, getattr(TrainConfig, key))
        train[key] = old * steps // preset_steps
        if train[key] != old:
            changes.append(f"train.{key} {old} -> {train[key]}")
    return (
        f"train.steps={steps} is shorter than the curriculum of preset {preset}: scaled it by {steps}/{preset_steps} "
        f"({', '.join(changes)}); set train.warmup_steps and train.horizon_ramp_steps to choose otherwise"
    )


def resolve(
    preset: str | Path | dict,
    experiment: str,
    world: str,
    model: str,
    seed: int = 0,
    overrides: typing.Sequence[str] = (),
    notes: list[str] | None = None,
) -> RunConfig:
    """The RunConfig of one run: defaults <- preset layers <- overrides (see the module docstring).

    An override that lowers train.steps below the preset's warmup or horizon ramp scales both
    down in proportion (`_fit_curriculum`); a note saying so is appended to `notes` if given."""
    if experiment not in EXPERIMENTS:
        raise NfwmError(f"unknown experiment {experiment!r} (allowed: {', '.join(EXPERIMENTS)})")
    for what, value in (("world", world), ("model", model)):
        if not isinstance(value, str) or value in SECTIONS or not re.fullmatch(r"[A-Za-z0-9_\-]+", value):
            raise NfwmError(
                f"{what}={value!r} is invalid: must be a name of letters, digits, _ or - "
                f"other than {', '.join(SECTIONS)}"
            )
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise NfwmError(f"seed={seed!r} is invalid: must be an integer >= 0")
    if isinstance(preset, dict):
        name, table = "<dict>", preset
    else:
        name, table = str(preset), load_preset(preset)
    _check_preset(table, name)
    if experiment not in table:
        raise NfwmError(f"preset {name} has no [{experiment}] table: add one, or use a preset that has it")

    exp = table[experiment]
    world_table, model_table = exp.get(world, {}), exp.get(model, {})
    layers = [
        (exp, f"[{experiment}]"),
        (world_table, f"[{experiment}.{world}]"),
        (model_table, f"[{experiment}.{model}]"),
        (world_table.get(model, {}), f"[{experiment}.{world}.{model}]"),
    ]
    merged: dict = {}
    for layer, where in layers:
        sections = {k: v for k, v in layer.items() if k in SECTIONS}
        merged = _merge(merged, _check_layer(sections, f"preset {name} {where}"))
    preset_steps = merged.get("train", {}).get("steps", TrainConfig.steps)
    given: set[str] = set()
    for text in overrides:
        layer = parse_override(text)
        root, value = next(iter(layer.items()))
        if root in ("experiment", "world", "seed", "preset") or (
            root == "model" and (not isinstance(value, dict) or "name" in value)
        ):
            raise NfwmError(
                f"override {text!r}: the experiment, world, model and seed are chosen by their own "
                f"arguments, not by overrides (overrides set data.*, train.*, model.kwargs.*, extra.*)"
            )
        merged = _merge(merged, _check_layer(layer, f"override {text!r}"))
        given.update(layer.get("train", {}))
    note = _fit_curriculum(merged.setdefault("train", {}), preset_steps, given, name)
    if note and notes is not None:
        notes.append(note)

    merged["model"] = {"name": model, **merged.get("model", {})}
    merged.update(experiment=experiment, world=world, seed=seed, preset=name)
    return from_dict(merged, source=f"preset {name}")


# ---------------------------------------------------------------------------
# TOML output, hashing and files.


def _check_writable(value, key: str) -> None:
    """A one-line NfwmError naming the first value under `key` that TOML cannot hold (None, an object, a date)."""
    if isinstance(value, (dict, list, tuple)):
        for k, v in value.items() if isinstance(value, dict) else ((None, v) for v in value):
            _check_writable(v, key if k is None else f"{key}.{k}" if key else str(k))
    elif not isinstance(value, (bool, int, float, str)):
        raise NfwmError(f"config value {key}={value!r} cannot be written as TOML ({type(value).__name__})")


def to_toml(cfg: RunConfig | dict) -> str:
    """The config as TOML text; `from_dict(tomllib.loads(text))` gives it back."""
    d = to_dict(cfg) if isinstance(cfg, RunConfig) else cfg
    _check_writable(d, "")
    return tomli_w.dumps(d)


def config_hash(cfg: RunConfig) -> str:
    """A fingerprint of the settings that determine the trained weights.

    Leaves out the preset's name and the execution settings (device, threads, logging,
    evaluation and checkpoint cadence), so a run can resume on another machine.
    """
    d = to_dict(cfg)
    for section, keys in NOT_HASHED.items():
        if keys is None:
            d.pop(section, None)
        else:
            for k in keys:
                d[section].pop(k, None)
    if d["train"].get("precision") == "float32":
        del d["train"]["precision"]  # the arithmetic before the key existed: those checkpoints still resume
    if d["train"].get("goal_extend_steps") == 0:  # no goal extension, as before the keys existed
        d["train"].pop("goal_extend_steps")
        d["train"].pop("goal_max_extensions", None)
    if d["train"].get("plateau_every") == 0:  # no plateau stop, as before the keys existed
        d["train"].pop("plateau_every")
        d["train"].pop("plateau_min_gain", None)
    text = json.dumps(d, sort_keys=True, separators=(",", ":"), allow_nan=True)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict) and v:
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def diff_keys(a: RunConfig | dict, b: RunConfig | dict, hashed_only: bool = True) -> list[str]:
    """Full keys (train.lr, model.kwargs.channels) whose values differ between two configs."""
    fa, fb = (_flatten(to_dict(c) if isinstance(c, RunConfig) else c) for c in (a, b))
    keys = sorted(k for k in set(fa) | set(fb) if fa.get(k, None) != fb.get(k, None))
    if hashed_only:
        skip = {"preset"} | {f"train.{k}" for k in NOT_HASHED["train"]}
        keys = [k for k in keys if k not in skip]
    return keys


def save_config(cfg: RunConfig, path: str | Path) -> None:
    atomic_write_text(path, to_toml(cfg))


def load_config(path: str | Path) -> RunConfig:
    """A RunConfig from a TOML file written by `save_config`."""
    try:
        d = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise NfwmError(f"no config file {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise NfwmError(f"config file {path} is not valid TOML: {exc}") from None
    return from_dict(d, source=str(path))


def run_path(cfg: RunConfig, root: str | Path = "runs") -> Path:
    """The run directory of the design: <root>/<experiment>/<world>/<model>/seed<k>."""
    return run_dir_for(root, cfg.experiment, cfg.world, cfg.model.name, cfg.seed)
