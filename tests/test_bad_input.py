"""Bad input: every malformed config, damaged file or wrong array is refused clearly, and nothing is harmed.

- Config and command line (property-based, in-process `nfwm.cli.main`): malformed preset
  TOML, unknown keys, wrong types and out-of-range values, wherever they come from (a
  preset table, selected or not, an override, the preset's [sweep], the world's
  parameters in `data.world`), each end in exit status 2 and one line
  `nfwm: error: ...` that names the key, with no traceback and nothing written to the
  runs directory.
- Damaged or foreign files: a checkpoint that is truncated, has flipped bits, another
  format version, another model, world or config is refused with a one-line error and
  left byte for byte as it was; a dataset cache in that state is regenerated, and the
  data a run gets is always the data it asked for.
- Arrays of the wrong shape or dtype given to the Python API (model.rollout, model.step,
  the Gymnasium envs and World.step) raise ValueError naming the expected shape.

Tests given a `bug=` description guard a bug they found, now fixed (docs/reliability.md
lists them). Each test records what it
tried in the `reliability` fixture (tests/reliability_log.py).
"""

from __future__ import annotations

import dataclasses
import fractions
import io
import itertools
import json
import logging
import math
import shutil
import string
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

import nfwm.envs  # noqa: F401  (registers the envs)
from cli_argv import reproduce_args, train_args
from nfwm import checkpoint, config
from nfwm import data as datasets
from nfwm.cli import main
from nfwm.models import MODELS, build_model
from nfwm.runs import run_dir_for
from nfwm.sweep import SWEEP_DEFAULTS
from nfwm.worlds import make_world
from reliability_log import reliability  # noqa: F401  (the fixture)
from test_reliability import PRESET

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

EXAMPLES = settings(
    max_examples=30,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
FEW = settings(EXAMPLES, max_examples=12)
# Known bugs: stop at the first falsifying example, so the record shows it.
FIRST_BUG = settings(FEW, report_multiple_bugs=False)
# Overrides that keep a run that starts by mistake down to a second. A bad value under
# test is passed after them, so it wins.
TINY = [
    "train.steps=2",
    "data.n_train=4",
    "data.n_test=2",
    "data.seq_len=6",
    "train.batch_size=2",
    "train.warmup_steps=0",
    "train.horizon_ramp_steps=0",
    "train.checkpoint_every=0",
    "train.eval_every=0",
]
BASE = tomllib.loads(PRESET)
NAME = st.from_regex(r"\A[a-z][a-z0-9_]{0,14}\Z")


@pytest.fixture(autouse=True)
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("NFWM_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


class Dirs:
    """A fresh directory per hypothesis example (the tmp_path fixture is one per test)."""

    def __init__(self, root: Path):
        self.root, self.n = root, itertools.count()

    def new(self) -> Path:
        d = self.root / f"ex{next(self.n)}"
        d.mkdir(parents=True)
        return d


@pytest.fixture
def dirs(tmp_path) -> Dirs:
    return Dirs(tmp_path / "examples")


def train_argv(
    runs: Path,
    *sets: str,
    preset="quick",
    experiment="prediction",
    world=None,
    model="neural_field",
    seed: int = 0,
    tiny: bool = True,
) -> list[str]:
    return train_args(
        runs,
        preset=preset,
        experiment=experiment,
        world=world,
        model=model,
        seed=seed,
        sets=(TINY if tiny else []) + list(sets),
    )


def written(runs: Path) -> list[str]:
    return sorted(str(p.relative_to(runs)) for p in runs.rglob("*")) if runs.exists() else []


def cli_error(capsys, argv: list[str], runs: Path, nothing_written: bool = True) -> str:
    """Run the command in-process; assert exit 2, one line `nfwm: error: ...`, no traceback and
    (by default) nothing under runs. Returns the message without its prefix."""
    capsys.readouterr()
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse
        rc = exc.code
    except BaseException as exc:  # what the command line would show as a traceback
        raise AssertionError(f"traceback: {type(exc).__name__}: {exc}") from exc
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert rc == 2, f"exit {rc}" + (f": {lines[-1]}" if lines else " (accepted without an error)")
    assert len(lines) == 1 and lines[0].startswith("nfwm: error: "), err
    assert "Traceback" not in err
    if nothing_written:
        assert written(runs) == [], f"written to the runs directory: {written(runs)[:6]}"
    return lines[0][len("nfwm: error: ") :]


def write_preset(folder: Path, table: dict | None = None, text: str | bytes | None = None) -> Path:
    path = folder / "preset.toml"
    if table is not None:
        text = config.to_toml(table)
    path.write_bytes(text if isinstance(text, bytes) else text.encode("utf-8"))
    return path


def literal(value) -> str:
    """A Python value as a TOML literal (for --set)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return (
            repr(value)
            if not (isinstance(value, float) and not math.isfinite(value))
            else ("nan" if math.isnan(value) else ("inf" if value > 0 else "-inf"))
        )
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list):
        return "[" + ", ".join(literal(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k} = {literal(v)}" for k, v in value.items()) + "}"
    raise TypeError(value)


# ---------------------------------------------------------------------------
# Malformed preset files.

BREAKERS = [
    "[prediction.train",
    "steps = ",
    "= 3",
    "steps = 3 3",
    'lr = "unterminated',
    "lr = 1e-",
    "k = [1, 2",
    "a.b = {",
    "steps = 1\nsteps = 2",
    "[prediction.data]",
    "x = 07",
    "y = 1__0",
    "z = tru",
    "[]",
    "\x00 = 1",
    "w = 'a\nb'",
    "[prediction.train]\nsteps = 1",
]


def _breaks(text: bytes) -> bool:
    try:
        tomllib.loads(text.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError):
        return True
    return False


def test_malformed_preset_toml_is_one_line_naming_the_position(capsys, dirs, reliability):
    lines = PRESET.splitlines()

    @EXAMPLES
    @given(
        where=st.integers(0, len(lines)),
        breaker=st.sampled_from(BREAKERS + ["\udcff"]),
        command=st.sampled_from(["train", "reproduce"]),
    )
    def check(where, breaker, command):
        text = "\n".join(lines[:where] + [breaker] + lines[where:]).encode("utf-8", errors="surrogateescape")
        assume(_breaks(text))
        folder = dirs.new()
        path, runs = write_preset(folder, text=text), folder / "runs"
        argv = train_argv(runs, preset=path) if command == "train" else reproduce_args(path, runs)
        msg = cli_error(capsys, argv, runs)
        assert str(path) in msg and "not valid TOML" in msg
        assert any(w in msg for w in ("line", "position", "end of document")), msg
        r.trials += 1

    with reliability.record(
        "bad input",
        "malformed preset TOML (17 syntax errors and a non-UTF-8 byte at random lines; train and reproduce)",
    ) as r:
        check()
        r.outcome = "exit 2, one line naming the file and the line (or byte position), nothing written"


# ---------------------------------------------------------------------------
# Unknown keys, in every kind of table and in overrides.

UNKNOWN_PLACES = {
    # place -> (how to put `key = 1` there, the name the error must quote, the allowed names)
    "top level": (lambda d, k: d.__setitem__(k, 1), "{k}", config.EXPERIMENTS + config.PRESET_TOP_KEYS),
    "[prediction]": (lambda d, k: d["prediction"].__setitem__(k, 1), "prediction.{k}", config.SECTIONS),
    "[prediction.train]": (lambda d, k: d["prediction"]["train"].__setitem__(k, 1), "train.{k}", None),
    "[prediction.data]": (lambda d, k: d["prediction"]["data"].__setitem__(k, 1), "data.{k}", None),
    "[prediction.ballistic.train]": (
        lambda d, k: d["prediction"].setdefault("ballistic", {}).__setitem__("train", {k: 1}),
        "train.{k}",
        None,
    ),
    "[prediction.neural_field.model]": (
        lambda d, k: d["prediction"].setdefault("neural_field", {}).__setitem__("model", {k: 1}),
        "model.{k}",
        ("kwargs",),
    ),
    "[catching.train] (not selected)": (lambda d, k: d["catching"]["train"].__setitem__(k, 1), "train.{k}", None),
    "[sweep]": (lambda d, k: d["sweep"].__setitem__(k, 1), "sweep.{k}", tuple(SWEEP_DEFAULTS)),
}


def _allowed(section: str) -> set:
    return {f.name for f in dataclasses.fields(config.SECTION_CLASSES[section])}


def test_unknown_keys_are_named_in_one_line(capsys, dirs, reliability):
    @EXAMPLES
    @given(
        place=st.sampled_from(sorted(UNKNOWN_PLACES) + ["--set train.*", "--set data.*"]),
        key=NAME,
        command=st.sampled_from(["train", "reproduce"]),
    )
    def check(place, key, command):
        folder = dirs.new()
        runs = folder / "runs"
        if place.startswith("--set"):
            section = place.split()[1][:-2]
            assume(key not in _allowed(section))
            sets, path, named = [f"{section}.{key}=1"], "quick", f"{section}.{key}"
        else:
            put, named, allowed = UNKNOWN_PLACES[place]
            section = named.split(".")[0]
            allowed = allowed if allowed is not None else _allowed(section)
            assume(key not in allowed)
            table = json.loads(json.dumps(BASE))
            put(table, key)
            sets, path, named = [], write_preset(folder, table), named.format(k=key)
        if place == "[sweep]":
            command = "reproduce"  # `train` does not read the sweep table
        if command == "train":
            argv = train_argv(runs, *sets, preset=path)
        else:
            argv = reproduce_args(path, runs)
            for text in sets:
                argv += ["--set", text]
        msg = cli_error(capsys, argv, runs)
        assert f"'{named}'" in msg and "unknown key" in msg, msg
        r.trials += 1

    with reliability.record(
        "bad input",
        "unknown key (in 8 kinds of preset table, selected or not, and in --set overrides; train and reproduce)",
    ) as r:
        check()
        r.outcome = "exit 2, one line quoting the full key and listing the allowed ones, nothing written"


# ---------------------------------------------------------------------------
# Wrong types.

INT_KEYS = [
    "data.n_train",
    "data.n_test",
    "data.seq_len",
    "data.n_observed",
    "train.steps",
    "train.batch_size",
    "train.warmup_steps",
    "train.horizon_start",
    "train.horizon_ramp_steps",
    "train.checkpoint_every",
    "train.log_every",
    "train.eval_every",
    "train.threads",
]
FLOAT_KEYS = ["train.lr", "train.grad_clip"]
CHOICE_KEYS = {"train.lr_schedule": ("constant", "cosine"), "train.device": ("auto", "cpu", "cuda")}
TABLE_KEYS = ["data.world", "model.kwargs", "extra"]
WORD = st.text(alphabet=string.ascii_letters + string.digits + " _-", min_size=0, max_size=8)
SMALL_INT = st.integers(-5, 5)


def wrong_value(key: str):
    strings, bools = WORD, st.booleans()
    arrays = st.lists(SMALL_INT, max_size=3)
    tables = st.dictionaries(st.sampled_from(["a", "b"]), SMALL_INT, min_size=1, max_size=2)
    if key in INT_KEYS:
        return st.one_of(strings, bools, arrays, tables, st.floats(-1e3, 1e3, allow_nan=False))
    if key in FLOAT_KEYS:
        return st.one_of(strings, bools, arrays, tables)
    if key in CHOICE_KEYS:
        return st.one_of(SMALL_INT, bools, arrays, WORD.filter(lambda s: s not in CHOICE_KEYS[key]))
    return st.one_of(SMALL_INT, strings, bools, arrays, st.floats(-1e3, 1e3, allow_nan=False))


def test_wrong_types_are_named_in_one_line(capsys, dirs, reliability):
    keys = INT_KEYS + FLOAT_KEYS + list(CHOICE_KEYS) + TABLE_KEYS

    @EXAMPLES
    @given(st.data())
    def check(draw):
        key = draw.draw(st.sampled_from(keys), label="key")
        value = draw.draw(wrong_value(key), label="value")
        carrier = draw.draw(st.sampled_from(["override", "preset [prediction]", "preset [prediction.ballistic]"]))
        folder = dirs.new()
        runs = folder / "runs"
        section, name = key.split(".") if "." in key else (key, None)
        if carrier == "override" or key == "extra":
            argv = train_argv(runs, f"{key}={literal(value)}")
        else:
            table = json.loads(json.dumps(BASE))
            layer = (
                table["prediction"]
                if carrier == "preset [prediction]"
                else table["prediction"].setdefault("ballistic", {})
            )
            layer.setdefault(section, {})[name] = value
            argv = train_argv(runs, preset=write_preset(folder, table), tiny=False)
        msg = cli_error(capsys, argv, runs)
        assert f"{key} must be" in msg, msg
        r.trials += 1

    with reliability.record(
        "bad input",
        "wrong type (string, boolean, float, array, table for every typed key; via --set and preset tables)",
    ) as r:
        check()
        r.outcome = "exit 2, one line `<key> must be <type>, got <value>`, nothing written"


# ---------------------------------------------------------------------------
# Out-of-range values.

MINIMUM = {
    "data.n_train": 1,
    "data.n_test": 1,
    "data.seq_len": 2,
    "data.n_observed": 1,
    "train.steps": 1,
    "train.batch_size": 1,
    "train.warmup_steps": 0,
    "train.horizon_start": 1,
    "train.horizon_ramp_steps": 0,
    "train.checkpoint_every": 0,
    "train.log_every": 1,
    "train.eval_every": 0,
    "train.threads": 0,
}


def test_out_of_range_values_are_named_in_one_line(capsys, dirs, reliability):
    @EXAMPLES
    @given(st.data())
    def check(draw):
        kind = draw.draw(st.sampled_from(["integer", "float", "n_observed >= seq_len", "batch > n_train", "seed"]))
        folder = dirs.new()
        runs = folder / "runs"
        extra_argv = []
        if kind == "integer":
            key = draw.draw(st.sampled_from(sorted(MINIMUM)))
            value = draw.draw(st.integers(-(10**6), MINIMUM[key] - 1))
            sets, named = [f"{key}={value}"], f"{key}={value} is out of range"
        elif kind == "float":
            key = draw.draw(st.sampled_from(FLOAT_KEYS))
            bad = st.floats(max_value=0.0) if key == "train.lr" else st.floats(max_value=-1e-9)
            value = draw.draw(st.one_of(bad, st.sampled_from([math.inf, -math.inf, math.nan])))
            sets, named = [f"{key}={literal(value)}"], f"{key}={value}"
        elif kind == "n_observed >= seq_len":
            seq_len = draw.draw(st.integers(2, 60))
            n_obs = draw.draw(st.integers(seq_len, seq_len + 50))
            sets, named = [f"data.seq_len={seq_len}", f"data.n_observed={n_obs}"], f"data.n_observed={n_obs}"
        elif kind == "batch > n_train":
            n = draw.draw(st.integers(1, 20))
            b = draw.draw(st.integers(n + 1, n + 100))
            sets, named = [f"data.n_train={n}", f"train.batch_size={b}"], f"train.batch_size={b}"
        else:
            seed = draw.draw(st.integers(-(10**6), -1))
            sets, named, extra_argv = [], f"seed={seed}", ["--seed", str(seed)]
        msg = cli_error(capsys, train_argv(runs, *sets) + extra_argv, runs)
        assert msg.startswith(named), (msg, named)
        r.trials += 1

    with reliability.record(
        "bad input",
        "out-of-range value (every integer below its minimum, lr <= 0, negative "
        "grad_clip, inf/nan, n_observed >= seq_len, batch > n_train, seed < 0)",
    ) as r:
        check()
        r.outcome = "exit 2, one line starting `<key>=<value> is out of range` (or invalid), nothing written"


# ---------------------------------------------------------------------------
# The world's parameters (data.world), including the arm's catch radius.

WORLD_CASES = st.one_of(
    st.tuples(
        st.just("catching"),
        st.just("arm"),
        st.just("catch_radius_m"),
        st.one_of(st.just(0.0), st.floats(max_value=0.0, allow_nan=False), st.just(math.nan)),
    ),
    st.tuples(
        st.just("prediction"),
        st.sampled_from(["ballistic", "puck"]),
        st.sampled_from(["height", "width", "episode_steps"]),
        st.integers(-1000, 0),
    ),
    st.tuples(
        st.just("catching"),
        st.just("arm"),
        st.sampled_from(["height", "width", "episode_steps"]),
        st.integers(-1000, 0),
    ),
)


def _world_argv(runs, experiment, world, param, value):
    return train_argv(
        runs,
        f"data.world={{{param} = {literal(value)}}}",
        experiment=experiment,
        world=world if experiment == "prediction" else None,
    )


def test_bad_world_parameters_are_named_in_one_line(capsys, dirs, reliability):
    @FEW
    @given(case=WORLD_CASES)
    def check(case):
        experiment, world, param, value = case
        runs = dirs.new() / "runs"
        msg = cli_error(capsys, _world_argv(runs, experiment, world, param, value), runs, nothing_written=False)
        assert f"world parameter {param}=" in msg and "invalid" in msg, msg
        r.trials += 1

    with reliability.record(
        "bad input",
        "bad world parameter in data.world (zero or negative catch radius, negative or zero sizes and episode length)",
    ) as r:
        check()
        r.outcome = "exit 2, one line naming the parameter and its allowed range"


WORLD_WRITES = (
    "a bad data.world is only checked when the experiment builds its world, after it has written "
    "<run>/config.toml (prediction.py run(), catching.py run()); `nfwm reproduce` does not check it "
    "before launching its trainings"
)


@pytest.mark.parametrize(
    "experiment, world, param, value",
    [("catching", "arm", "catch_radius_m", 0.0), ("prediction", "ballistic", "height", -3)],
)
def test_bad_world_parameters_write_nothing(capsys, tmp_path, experiment, world, param, value, reliability):
    runs = tmp_path / "runs"
    with reliability.record(
        "bad input", f"{param}={value} in data.world ({experiment}): nothing written", bug=WORLD_WRITES
    ) as r:
        r.trials = 1
        cli_error(capsys, _world_argv(runs, experiment, world, param, value), runs)
        r.outcome = "nothing written"


def test_reproduce_refuses_a_bad_world_parameter_before_training(capsys, tmp_path, reliability):
    table = json.loads(json.dumps(BASE))
    table["prediction"]["data"]["world"] = {"height": -3}
    table["sweep"]["seeds"] = 1
    path, runs = write_preset(tmp_path, table), tmp_path / "runs"
    with reliability.record(
        "bad input", "height=-3 in a preset's data.world, through `nfwm reproduce`", bug=WORLD_WRITES
    ) as r:
        r.trials = 1
        cli_error(capsys, reproduce_args(path, runs, "--no-report", "--set", "train.threads=1"), runs)
        r.outcome = "exit 2 before any training, nothing written"


SWEEP_NAMES = (
    "the [sweep] table's world and model lists are checked for their spelling only (sweep.py "
    "_check_names, reproduce()): an unknown model or world is launched, and each training fails"
)


def test_reproduce_refuses_an_unknown_model_in_the_sweep_table(capsys, tmp_path, reliability):
    table = json.loads(json.dumps(BASE))
    table["sweep"].update(prediction_models=["transformer"], seeds=1)
    path, runs = write_preset(tmp_path, table), tmp_path / "runs"
    with reliability.record(
        "bad input", "unknown model name in a preset's [sweep] table, through `nfwm reproduce`", bug=SWEEP_NAMES
    ) as r:
        r.trials = 1
        msg = cli_error(capsys, reproduce_args(path, runs, "--no-report", "--set", "train.threads=1"), runs)
        assert "transformer" in msg
        r.outcome = "exit 2 before any training, nothing written"


# ---------------------------------------------------------------------------
# The preset's [sweep] table and `--seeds`.


def test_bad_sweep_settings_are_named_in_one_line(capsys, dirs, reliability):
    names = st.lists(st.sampled_from(["neural_field", "vae_lstm", "ballistic", "bad name", ""]), max_size=3)

    @EXAMPLES
    @given(st.data())
    def check(draw):
        key = draw.draw(
            st.sampled_from(["seeds", "seeds", "prediction_models", "prediction_worlds", "experiments", "--seeds"])
        )
        folder = dirs.new()
        runs = folder / "runs"
        table = json.loads(json.dumps(BASE))
        argv_extra = []
        if key == "--seeds":
            n = draw.draw(st.integers(-1000, 0))
            argv_extra, named = ["--seeds", str(n)], "seeds must be an integer >= 1"
        elif key == "seeds":
            value = draw.draw(
                st.one_of(
                    st.integers(-1000, 0),
                    WORD,
                    st.booleans(),
                    st.floats(-5, 5, allow_nan=False),
                    st.lists(SMALL_INT, max_size=2),
                )
            )
            table["sweep"]["seeds"], named = value, "sweep.seeds"
        else:
            value = draw.draw(st.one_of(names, SMALL_INT, WORD))
            if key == "experiments":
                value = value if not isinstance(value, list) else value + ["dreaming"]
            assume(
                not (
                    isinstance(value, list)
                    and value
                    and len(set(value)) == len(value)
                    and all(v in ("neural_field", "vae_lstm", "ballistic") for v in value)
                )
            )
            table["sweep"][key], named = value, f"sweep.{key}"
        path = write_preset(folder, table)
        msg = cli_error(capsys, reproduce_args(path, runs, *argv_extra), runs)
        assert named in msg, msg
        r.trials += 1

    with reliability.record(
        "bad input",
        "bad [sweep] table (0 or negative seeds, wrong types, empty, duplicate or "
        "malformed name lists) and --seeds <= 0",
    ) as r:
        check()
        r.outcome = "exit 2, one line naming sweep.<key> (or --seeds), runs directory not created"


# ---------------------------------------------------------------------------
# Known gaps of the command line's input checks.

MODEL_ARGS = (
    "model.kwargs and --model are only checked when the experiment builds the model, after it has "
    "written <run>/config.toml, and the model's ValueError/TypeError is not an NfwmError: the command "
    "line shows a traceback and exits 1 (prediction.py run(), cli.py main())"
)
EXTRA_UNCHECKED = "the prediction experiment never checks cfg.extra: an unknown extra.* key is accepted silently"


@pytest.mark.parametrize(
    "args, named",
    [
        (["--set", "model.kwargs.channels=-1"], "channels"),
        (["--set", "model.kwargs.bogus=1"], "bogus"),
        (["--model", "transformer"], "transformer"),
    ],
    ids=["channels=-1", "unknown-kwarg", "unknown-model"],
)
def test_bad_model_arguments_are_one_line_errors(capsys, tmp_path, args, named, reliability):
    runs = tmp_path / "runs"
    with reliability.record("bad input", f"bad model argument `{' '.join(args)}`", bug=MODEL_ARGS) as r:
        r.trials = 1
        argv = train_argv(runs, model=args[1]) if args[0] == "--model" else train_argv(runs) + args
        msg = cli_error(capsys, argv, runs)
        assert named in msg
        r.outcome = "exit 2, one line, nothing written"


def test_unknown_extra_key_of_the_prediction_experiment_is_refused(capsys, tmp_path, reliability):
    runs = tmp_path / "runs"
    with reliability.record(
        "bad input", "unknown key extra.bogus for the prediction experiment", bug=EXTRA_UNCHECKED
    ) as r:
        r.trials = 1
        assert "extra.bogus" in cli_error(capsys, train_argv(runs, "extra.bogus=1"), runs)
        r.outcome = "exit 2, one line naming extra.bogus"


# ---------------------------------------------------------------------------
# Damaged and foreign checkpoints: refused, never replaced.


def run_dir(runs: Path, experiment="prediction", world="ballistic", model="neural_field", seed=0) -> Path:
    return run_dir_for(runs, experiment, world, model, seed)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """Tiny finished runs: ballistic and puck neural fields, a ballistic VAE-LSTM (in-process)."""
    root = tmp_path_factory.mktemp("trained")
    mp = pytest.MonkeyPatch()
    mp.setenv("NFWM_CACHE", str(root / "cache"))
    try:
        for world, model in (("ballistic", "neural_field"), ("puck", "neural_field"), ("ballistic", "vae_lstm")):
            assert main(train_argv(root / "runs", world=world, model=model)) == 0
    finally:
        mp.undo()
    return root


def staged_run(trained: Path, target: Path, source=("ballistic", "neural_field")) -> Path:
    """A copy of a trained run's world_model/ as the unfinished ballistic neural-field run under target."""
    src = run_dir(trained / "runs", world=source[0], model=source[1]) / "world_model"
    dst = run_dir(target) / "world_model"
    shutil.copytree(src, dst)
    return dst / checkpoint.FILENAME


def files_of(folder: Path) -> dict:
    return {
        str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file() and p.name != ".train.lock"
    }


def damage():
    def flip(d, i, bit):
        i %= len(d)
        return d[:i] + bytes([d[i] ^ (1 << bit)]) + d[i + 1 :]

    return st.one_of(
        st.builds(lambda n: ("truncated", lambda d: d[: n % len(d)]), st.integers(0, 10**7)),
        st.builds(lambda i, b: ("bit flipped", lambda d: flip(d, i, b)), st.integers(0, 10**7), st.integers(0, 7)),
        st.builds(lambda g: ("garbage appended", lambda d: d + g), st.binary(min_size=1, max_size=64)),
        st.builds(
            lambda i, g: ("overwritten", lambda d: d[: i % len(d)] + g + d[i % len(d) + len(g) :]),
            st.integers(0, 10**7),
            st.binary(min_size=1, max_size=32),
        ),
        st.builds(lambda g: ("replaced by other bytes", lambda d: g), st.binary(max_size=300)),
        st.builds(
            lambda v: (
                "another format version",
                lambda d: d.replace(b"NFWM-CHECKPOINT 1\n", b"NFWM-CHECKPOINT %d\n" % v, 1),
            ),
            st.integers(0, 10**6).filter(lambda v: v != checkpoint.FORMAT_VERSION),
        ),
    )


def test_damaged_checkpoints_are_refused_and_left_as_they_are(capsys, trained, dirs, reliability):
    kinds = {}

    @EXAMPLES
    @given(how=damage())
    def check(how):
        name, fn = how
        target = dirs.new() / "runs"
        path = staged_run(trained, target)
        bad = fn(path.read_bytes())
        assume(bad != path.read_bytes())
        path.write_bytes(bad)
        before = files_of(path.parent)
        msg = cli_error(capsys, train_argv(target), target, nothing_written=False)
        assert str(path) in msg and "delete it" in msg, msg
        assert "corrupt" in msg or "format version" in msg, msg
        assert files_of(path.parent) == before, "the refused checkpoint or its run files changed"
        assert not (run_dir(target) / "metrics.json").exists()
        kinds[name] = kinds.get(name, 0) + 1
        r.trials += 1

    with reliability.record(
        "bad input",
        "damaged checkpoint.pt (truncated, bit flips, garbage, overwritten, "
        "other bytes, another format version) under `nfwm train`",
    ) as r:
        check()
        r.details = {"damage": kinds}
        r.outcome = "exit 2, one line naming the file and saying to delete it; every file byte-identical after"


def _with_payload(data: bytes, edit) -> bytes:
    """A checkpoint whose payload dict was changed by edit, with a header that matches it."""
    _, _, rest = data.partition(b"\n")
    _, _, body = rest.partition(b"\n")
    payload = torch.load(io.BytesIO(body), weights_only=True)
    edit(payload)
    buf = io.BytesIO()
    torch.save(payload, buf)
    body = buf.getvalue()
    return b"NFWM-CHECKPOINT %d\n" % checkpoint.FORMAT_VERSION + checkpoint.sha256_bytes(body).encode() + b"\n" + body


@pytest.mark.parametrize(
    "case, needle",
    [
        ("another model (a VAE-LSTM's)", "is of model 'vae_lstm'"),
        ("another world (a puck run's)", "differs in: world"),
        ("another config (train.lr)", "differs in: train.lr"),
        ("a payload of another format version", "not a version 1 checkpoint"),
        ("a payload that is not plain data", "not plain data"),
    ],
)
def test_foreign_checkpoints_are_refused_and_left_as_they_are(capsys, trained, tmp_path, case, needle, reliability):
    target = tmp_path / "runs"
    sets = []
    if case.startswith("another model"):
        path = staged_run(trained, target, ("ballistic", "vae_lstm"))
    elif case.startswith("another world"):
        path = staged_run(trained, target, ("puck", "neural_field"))
    else:
        path = staged_run(trained, target)
        if case.startswith("another config"):
            sets = ["train.lr=0.5"]
        elif "format version" in case:
            path.write_bytes(_with_payload(path.read_bytes(), lambda p: p.update(format_version=2)))
        else:
            path.write_bytes(_with_payload(path.read_bytes(), lambda p: p.update(extra=fractions.Fraction(1, 3))))
    with reliability.record("bad input", f"foreign checkpoint.pt: {case}") as r:
        r.trials = 1
        before = files_of(path.parent)
        msg = cli_error(capsys, train_argv(target, *sets), target, nothing_written=False)
        assert str(path) in msg and needle in msg, msg
        assert files_of(path.parent) == before
        r.outcome = "exit 2, one line naming the file and the difference; every file byte-identical after"


# ---------------------------------------------------------------------------
# Damaged and foreign dataset caches: regenerated, and the data is always right.


def _same_rollout(a, b) -> bool:
    return all(
        (x is None and y is None) or torch.equal(x, y)
        for x, y in ((getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a))
    )


@pytest.fixture(scope="module")
def good_cache(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cache")
    world = make_world("ballistic")
    fresh = datasets.generate(world, 16, 10, 3)
    datasets.load_or_generate(world, 16, 10, 3, cache_dir=folder)
    (path,) = folder.iterdir()
    return world, fresh, path.name, path.read_bytes()


def test_damaged_dataset_caches_are_regenerated(dirs, good_cache, caplog, reliability):
    world, fresh, name, good = good_cache
    outcomes = {"regenerated": 0, "harmless damage (same data loaded)": 0}

    @EXAMPLES
    @given(how=damage())
    def check(how):
        folder = dirs.new()
        path = folder / name
        bad = how[1](good)
        assume(bad != good)
        path.write_bytes(bad)
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="nfwm.data"):
            got = datasets.load_or_generate(world, 16, 10, 3, cache_dir=folder)
        assert _same_rollout(got, fresh), "the data differs from the data asked for"
        if path.read_bytes() == good:
            assert str(path) in caplog.text and "regenerating" in caplog.text
            outcomes["regenerated"] += 1
        else:  # untouched: the damage fell where the loader does not look, and the data is right
            assert path.read_bytes() == bad
            outcomes["harmless damage (same data loaded)"] += 1
        r.trials += 1

    with reliability.record(
        "bad input", "damaged dataset cache (truncated, bit flips, garbage, overwritten, other bytes)"
    ) as r:
        check()
        r.details = outcomes
        r.outcome = (
            f"the data returned always equals a fresh simulation; {outcomes['regenerated']} regenerated "
            f"(warning naming the file), {outcomes['harmless damage (same data loaded)']} loaded unchanged "
            f"(damage outside what the loader reads)"
        )


@pytest.mark.parametrize(
    "case",
    [
        "another world's cache",
        "another size's cache",
        "another format version",
        "a torch file of other content",
        "an empty file",
    ],
)
def test_foreign_dataset_caches_are_regenerated(tmp_path, good_cache, caplog, case, reliability):
    world, fresh, name, good = good_cache
    path = tmp_path / name
    if case == "another world's cache":
        datasets.load_or_generate(make_world("puck"), 16, 10, 3, cache_dir=tmp_path / "other")
        (other,) = (tmp_path / "other").iterdir()
        path.write_bytes(other.read_bytes())
    elif case == "another size's cache":
        datasets.load_or_generate(world, 8, 10, 3, cache_dir=tmp_path / "other")
        (other,) = (tmp_path / "other").iterdir()
        path.write_bytes(other.read_bytes())
    elif case == "another format version":
        outer = torch.load(io.BytesIO(good), weights_only=True)
        outer["format_version"] = 99
        buf = io.BytesIO()
        torch.save(outer, buf)
        path.write_bytes(buf.getvalue())
    elif case == "a torch file of other content":
        torch.save({"states": torch.zeros(3)}, path)
    else:
        path.write_bytes(b"")
    with reliability.record("bad input", f"foreign dataset cache: {case}") as r:
        r.trials = 1
        with caplog.at_level(logging.WARNING, logger="nfwm.data"):
            got = datasets.load_or_generate(world, 16, 10, 3, cache_dir=tmp_path)
        assert _same_rollout(got, fresh)
        assert path.read_bytes() == good and str(path) in caplog.text
        r.outcome = "regenerated (warning naming the file); the data equals a fresh simulation"


def test_nfwm_train_regenerates_a_truncated_cache(capsys, tmp_path, cache, caplog, reliability):
    runs = tmp_path / "runs"
    with reliability.record("bad input", "truncated dataset cache under `nfwm train`") as r:
        assert main(train_argv(runs)) == 0
        first = json.loads((run_dir(runs) / "metrics.json").read_text())
        files = sorted(cache.glob("*.pt"))
        for f in files:
            f.write_bytes(f.read_bytes()[:100])
        shutil.rmtree(runs)
        with caplog.at_level(logging.WARNING, logger="nfwm.data"):
            assert main(train_argv(runs)) == 0
        again = json.loads((run_dir(runs) / "metrics.json").read_text())
        assert files and all(str(f) in caplog.text for f in files) and "regenerating" in caplog.text
        assert again["blind_mse"] == first["blind_mse"] and again["mse_per_blind_step"] == first["mse_per_blind_step"]
        r.trials = len(files)
        r.outcome = "the run regenerated both caches (a warning names each) and got the same numbers"


# ---------------------------------------------------------------------------
# Arrays of the wrong shape or dtype through the Python API.

SETTINGS = {"ballistic": ((1, 32, 32), 0), "arm": ((1, 45, 120), 4)}
WRONG_DTYPES = [torch.float64, torch.float16, torch.bfloat16, torch.int64, torch.uint8, torch.bool]


@pytest.fixture(scope="module")
def models():
    torch.manual_seed(0)
    small = {"neural_field": {"channels": 8}, "conv_lstm": {"hidden_channels": 4}, "vae_lstm": {"hidden_dim": 16}}
    return {
        (name, w): build_model(name, frame_shape=shape, motor_dim=m, **small.get(name, {}))
        for name in sorted(MODELS)
        for w, (shape, m) in SETTINGS.items()
    }


def _mutated_shape(draw, shape: tuple, protected: tuple = ()) -> tuple:
    """shape with one dimension changed, dropped or added (never only the free ones, `protected`)."""
    how = draw(st.sampled_from(["change", "drop", "add"]))
    dims = list(shape)
    if how == "change":
        i = draw(st.sampled_from([i for i in range(len(dims)) if i not in protected]))
        dims[i] = draw(st.integers(1, 130).filter(lambda v: v != shape[i]))
    elif how == "drop":
        del dims[draw(st.integers(0, len(dims) - 1))]
    else:
        dims.insert(draw(st.integers(0, len(dims))), draw(st.integers(1, 3)))
    return tuple(dims)


def test_wrong_frames_and_motors_raise_value_error_naming_the_shape(models, reliability):
    counts = {}

    @settings(EXAMPLES, max_examples=60)
    @given(st.data())
    def check(data):
        draw = data.draw
        name, world = draw(st.sampled_from(sorted(models)))
        model = models[(name, world)]
        (c, h, w), m = SETTINGS[world]
        B, T = 2, 3
        frames, motors = torch.rand(B, T, c, h, w), (torch.rand(B, T, m) if m else None)
        api = draw(st.sampled_from(["rollout frames", "rollout motors", "step frame", "step motor"]))
        wrong = draw(st.sampled_from(["shape", "dtype"]))
        assume(not (api.endswith("motor") or api.endswith("motors")) or m)
        if api == "rollout frames":
            bad = (
                torch.rand(_mutated_shape(draw, (B, T, c, h, w), protected=(0,)))
                if wrong == "shape"
                else frames.to(draw(st.sampled_from(WRONG_DTYPES)))
            )
            if wrong == "shape" and bad.dim() == 5 and tuple(bad.shape[2:]) == (c, h, w) and bad.shape[1] >= 2:
                assume(False)  # only T or B changed: still valid
            call, expected = (lambda: model.rollout(bad, motors, 1)), f"(B, T, {c}, {h}, {w})"
        elif api == "rollout motors":
            bad = (
                torch.rand(_mutated_shape(draw, (B, T, m)))
                if wrong == "shape"
                else motors.to(draw(st.sampled_from(WRONG_DTYPES)))
            )
            call, expected = (
                (lambda: model.rollout(frames, bad, 1)),
                (f"(B={B}, T={T}, {m})" if wrong == "shape" else f"(B, T, {m})"),
            )
        elif api == "step frame":
            bad = (
                torch.rand(_mutated_shape(draw, (B, c, h, w), protected=(0,)))
                if wrong == "shape"
                else frames[:, 0].to(draw(st.sampled_from(WRONG_DTYPES)))
            )
            call = lambda: model.step(model.init_state(B), bad, motors[:, 0] if m else None)  # noqa: E731
            expected = f"(B, {c}, {h}, {w})" if wrong == "shape" else "torch.float32"
        else:
            bad = (
                torch.rand(_mutated_shape(draw, (B, m)))
                if wrong == "shape"
                else motors[:, 0].to(draw(st.sampled_from(WRONG_DTYPES)))
            )
            call = lambda: model.step(model.init_state(B), frames[:, 0], bad)  # noqa: E731
            expected = f"(B={B}, {m})" if wrong == "shape" else "torch.float32"
        with pytest.raises(ValueError) as err:
            call()
        assert expected in str(err.value), (str(err.value), expected)
        counts[f"{api} {wrong}"] = counts.get(f"{api} {wrong}", 0) + 1
        r.trials += 1

    with reliability.record(
        "bad input",
        "frames / motors of the wrong shape or dtype to model.rollout and model.step (3 models x ballistic and arm)",
    ) as r:
        check()
        r.details = counts
        r.outcome = "ValueError naming the expected shape (the dtype for model.step's dtype errors)"


ENV_ACTIONS = (
    "the arm's World.step and the ArmCatch-v0 env do not check the action: a (B, 3) command is used "
    "silently (worlds/arm.py step(), command_gains()), a wrong-size env action raises RuntimeError from "
    "reshape, a (2, 2) or NaN action is accepted (envs.py NfwmEnv.step)"
)


def test_wrong_actions_to_the_arm_env_raise_value_error_naming_the_shape(reliability):
    env = gym.make("nfwm/ArmCatch-v0")

    @FIRST_BUG
    @given(shape=st.lists(st.integers(1, 5), max_size=3).map(tuple).filter(lambda s: s != (4,)), nan=st.booleans())
    def check(shape, nan):
        env.reset(seed=0)
        action = np.full(shape, np.nan if nan else 0.5, np.float32)
        r.trials += 1
        what = f"action of shape {shape}{' (NaN)' if nan else ''}"
        try:
            env.step(action)
        except ValueError as exc:
            assert "(4,)" in str(exc), f"{what}: {exc}"
            return
        except Exception as exc:
            raise AssertionError(f"{what}: {type(exc).__name__}: {exc}") from None
        raise AssertionError(f"{what}: accepted")

    with reliability.record(
        "bad input", "ArmCatch-v0 env.step with an action of the wrong shape", bug=ENV_ACTIONS
    ) as r:
        check()
        r.outcome = "ValueError naming (4,)"


def test_wrong_actions_to_the_arm_world_raise_value_error_naming_the_shape(reliability):
    world = make_world("arm")
    state = world.initial_state(2, torch.Generator().manual_seed(0))

    @FIRST_BUG
    @given(st.data())
    def check(data):
        kind = data.draw(st.sampled_from(["action shape", "action dtype", "state shape"]))
        if kind == "action shape":
            shape = data.draw(st.tuples(st.integers(1, 4), st.integers(1, 6)).filter(lambda s: s != (2, 4)))
            args, expected, what = (state, torch.zeros(shape)), "(B, 4)", f"action of shape {shape}"
        elif kind == "action dtype":
            dtype = data.draw(st.sampled_from(WRONG_DTYPES))
            args, expected, what = (state, torch.zeros(2, 4, dtype=dtype)), "float32", f"action of dtype {dtype}"
        else:
            n = data.draw(st.integers(1, 8))
            args, expected, what = (state[:, :n], torch.zeros(2, 4)), "(B, 9)", f"state of shape (2, {n})"
        r.trials += 1
        try:
            world.step(*args)
        except ValueError as exc:
            assert expected in str(exc), f"{what}: {exc}"
            return
        except Exception as exc:
            raise AssertionError(f"{what}: {type(exc).__name__}: {exc}") from None
        raise AssertionError(f"{what}: accepted")

    with reliability.record(
        "bad input", "arm World.step with an action or state of the wrong shape or dtype", bug=ENV_ACTIONS
    ) as r:
        check()
        r.outcome = "ValueError naming the expected shape"


# ---------------------------------------------------------------------------
# The rough edges of a first session: each a one-line error naming the fix, nothing written.


@pytest.mark.parametrize(
    "flag, value", [("--fps", "0"), ("--episodes", "0"), ("--steps", "-3"), ("--scale", "0"), ("--fps", "-1")]
)
def test_preview_out_of_range_numbers_are_one_line_errors(capsys, tmp_path, flag, value):
    out = tmp_path / "out" / "ballistic.gif"
    msg = cli_error(capsys, ["preview", "ballistic", "--out", str(out), flag, value], tmp_path / "out")
    assert msg.startswith(f"{flag} {value} is out of range") and "give an integer >=" in msg


@pytest.mark.parametrize(
    "experiment, world, fix",
    [
        ("catching", "ballistic", "use --world arm, or --experiment prediction"),
        ("catching", "puck", "use --world arm, or --experiment prediction"),
        ("prediction", "arm", "use --world ballistic or puck, or --experiment catching"),
    ],
)
def test_a_world_the_experiment_does_not_run_on_names_the_pairing(capsys, tmp_path, experiment, world, fix):
    runs = tmp_path / "runs"
    msg = cli_error(capsys, train_argv(runs, experiment=experiment, world=world), runs)
    assert f"the {experiment} experiment does not run on the {world} world" in msg
    assert "prediction takes ballistic or puck; catching takes arm" in msg and msg.endswith(fix)
    assert "world parameter" not in msg


def test_device_cuda_without_cuda_is_refused_before_anything_is_written(capsys, tmp_path, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    runs = tmp_path / "runs"
    msg = cli_error(capsys, [*train_argv(runs), "--device", "cuda"], runs)
    assert "no CUDA device" in msg and "auto or cpu" in msg
    assert not runs.exists()


def test_mp4_without_the_ffmpeg_backend_names_the_package(capsys, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # `import imageio_ffmpeg` raises ImportError
    out = tmp_path / "out"
    msg = cli_error(capsys, ["preview", "ballistic", "--out", str(out / "b.mp4"), "--steps", "3"], out)
    assert "pip install imageio-ffmpeg" in msg and "or write a .gif" in msg and "(None)" not in msg
    from nfwm import viz
    from nfwm.io import NfwmError

    with pytest.raises(NfwmError, match="pip install imageio-ffmpeg"):
        viz.write_animation(out / "c.mp4", [np.zeros((4, 4, 3), np.uint8)])
    assert not out.exists()


@pytest.mark.parametrize("experiment, world", [("prediction", "ballistic"), ("catching", "arm"), ("crowding", "balls")])
def test_a_plateau_stop_for_stages_without_a_validation_measure_is_refused_before_anything_is_written(
    capsys, tmp_path, experiment, world
):
    runs = tmp_path / "runs"
    argv = [*train_argv(runs, experiment=experiment, world=world), "--set", "train.plateau_every=100"]
    msg = cli_error(capsys, argv, runs)
    assert msg.startswith("train.plateau_every=100: no stage of a") and "extra.policy.plateau_every" in msg
