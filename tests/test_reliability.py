"""Fault injection: no work is lost and no result is wrong.

Every test here runs the real command line (`python -m nfwm ...`) in subprocesses on tiny
runs, injects a fault (SIGKILL at random points, SIGTERM / SIGUSR2, a killed report or
sweep, two sweeps at once, a full disk) and checks two things afterwards:

- Nothing half written. Every file a later step reads either parses completely or is
  absent (`check_whole`); the only other files are locks and the hidden temporaries
  `.<name>.<random>.tmp` of `nfwm.io.atomic_write`, which no reader opens.
- Nothing lost, nothing wrong. Rerunning the same command finishes the work, and on the
  CPU the result is bit-identical to an undisturbed run: every checkpoint's model and
  optimiser state, `metrics.json` and the training curves without their timing fields
  (and without `resumed` / `skipped`, which record the interruption itself), and every
  array of `rollouts.npz`.

Kill points and delays come from seeded generators, so a failure can be replayed. Each
test records what it tried in the `reliability` fixture (tests/reliability_log.py);
bench/reliability_table.py turns those records into the table of docs/reliability.md.
Tests given a `bug=` description guard a bug they found, now fixed (see docs/reliability.md).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path

import numpy as np
import pytest
import torch

from cli_argv import NFWM, reproduce_args, train_args
from nfwm import checkpoint
from nfwm import data as datasets
from nfwm.analysis import macros
from nfwm.io import read_jsonl
from nfwm.runs import run_dir_for
from reliability_log import reliability  # noqa: F401  (the fixture)
from test_report import build_runs

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

STEPS = 40  # prediction: optimiser steps of the tiny run
CKPT_EVERY = 4
# A preset small enough for seconds-long runs; shared by `nfwm train` and `nfwm reproduce`,
# so a sweep's seed-0 run and a direct `nfwm train` have the same config.
PRESET = f"""
description = "tiny runs for the reliability tests"

[sweep]
experiments = ["prediction"]
prediction_worlds = ["ballistic"]
prediction_models = ["neural_field"]
seeds = 2

[prediction.data]
n_train = 8
n_test = 8
seq_len = 10
n_observed = 3

[prediction.train]
steps = {STEPS}
batch_size = 4
lr = 3e-3
lr_schedule = "cosine"
warmup_steps = 3
grad_clip = 1.0
horizon_start = 3
horizon_ramp_steps = 20
checkpoint_every = {CKPT_EVERY}
log_every = 1
eval_every = 10
device = "cpu"
threads = 1

[catching.data]
n_train = 4
n_test = 4
seq_len = 8
n_observed = 3

[catching.data.world]
episode_steps = 12

[catching.train]
steps = 8
batch_size = 2
lr = 1e-3
warmup_steps = 2
horizon_ramp_steps = 0
checkpoint_every = 2
log_every = 1
device = "cpu"
threads = 1

[catching.extra]
eval_episodes = 4
figure_episodes = 2
analysis_sequences = 2

[catching.extra.catch_predictor]
n_episodes = 8
n_test_episodes = 4
steps = 16
batch_size = 2
channels = [4]
feature_dim = 8
hidden_dim = 8

[catching.extra.policy]
n_starts = 4
steps = 8
batch_size = 2
eval_every = 4
channels = [4]
feature_dim = 8
hidden_dim = 8

[catching.neural_field.model.kwargs]
channels = 8
"""
CATCHING_STAGES = {"world_model": 8, "catch_predictor": 16, "policy": 8}
# Fields that record time or the history of the run rather than its result.
NOT_RESULTS = {"wall_s", "wall_time_s", "stage_wall_s", "time", "resumed", "skipped"}
TEMPORARY = re.compile(r"^\.(?P<target>.+)\.[a-z0-9_]{8}\.tmp$")  # nfwm.io.atomic_write's mkstemp names
LOCKS = {".train.lock", ".lock", ".sweep.lock"}


# ---------------------------------------------------------------------------
# Running the command line.


@pytest.fixture(scope="module")
def preset(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("preset") / "tiny.toml"
    path.write_text(PRESET)
    return path


def child_env(cache: Path) -> dict:
    return {
        **os.environ,
        "OMP_NUM_THREADS": "1",
        "MKL_NUM_THREADS": "1",
        "NFWM_CACHE": str(cache),
        "PYTHONUNBUFFERED": "1",
    }


def train_argv(
    preset: Path, runs: Path, experiment: str = "prediction", model: str = "neural_field", seed: int = 0, sets=()
) -> list[str]:
    return NFWM + train_args(runs, preset=preset, experiment=experiment, model=model, seed=seed, sets=sets)


def reproduce_argv(preset: Path, runs: Path, *extra: str) -> list[str]:
    return NFWM + reproduce_args(preset, runs, "--set", "train.threads=1", "--jobs", "1", *extra)


_STARTED: list[subprocess.Popen] = []


@pytest.fixture(autouse=True)
def _reap_children():
    """A test that fails midway leaves no process of its own running."""
    yield
    while _STARTED:
        proc = _STARTED.pop()
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)


class Child:
    """A command-line process with its stdout and stderr in files (no pipe can fill up)."""

    def __init__(self, argv: list[str], env: dict, logs: Path, name: str):
        logs.mkdir(parents=True, exist_ok=True)
        self.out_path, self.err_path = logs / f"{name}.out", logs / f"{name}.err"
        self.t0 = time.time()
        with open(self.out_path, "wb") as out, open(self.err_path, "wb") as err:
            self.proc = subprocess.Popen(
                argv, env=env, stdin=subprocess.DEVNULL, stdout=out, stderr=err, start_new_session=True
            )
        _STARTED.append(self.proc)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def wait_for(self, predicate, timeout: float = 180.0, poll: float = 0.003) -> bool:
        """True once predicate() holds while the process lives; False if it exits first."""
        deadline = time.monotonic() + timeout
        while True:
            if predicate():
                return self.alive()
            if not self.alive():
                return False
            if time.monotonic() > deadline:
                self.proc.kill()
                raise AssertionError(f"no progress in {timeout} s: {self.tail()}")
            time.sleep(poll)

    def sleep(self, seconds: float) -> bool:
        """Sleep up to `seconds`; True if the process still lives then."""
        try:
            self.proc.wait(timeout=seconds)
            return False
        except subprocess.TimeoutExpired:
            return True

    def kill(self) -> bool:
        """SIGKILL it if it still runs; True if it was killed, False if it had finished."""
        if not self.alive():
            return False
        self.proc.send_signal(signal.SIGKILL)
        rc = self.proc.wait(timeout=60)
        if rc != -signal.SIGKILL:  # it exited on its own just before the signal
            assert rc == 0, self.tail()
            return False
        return True

    def wait(self, timeout: float = 300.0) -> int:
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            raise AssertionError(f"did not finish in {timeout} s: {self.tail()}") from None

    def stderr(self) -> str:
        return self.err_path.read_text(errors="replace")

    def tail(self) -> str:
        return self.out_path.read_text(errors="replace")[-1500:] + "\n--- stderr ---\n" + self.stderr()[-3000:]


def run_to_end(argv: list[str], env: dict, logs: Path, name: str, timeout: float = 400.0) -> Child:
    child = Child(argv, env, logs, name)
    rc = child.wait(timeout)
    assert rc == 0, f"{name} exited {rc}: {child.tail()}"
    return child


def logged_step(path: Path, since: float = 0.0) -> int:
    """The last step of a metrics.jsonl that a process started at `since` logged (0 if none)."""
    steps = [r["step"] for r in read_jsonl(path) if r.get("time", 0) >= since and isinstance(r.get("step"), int)]
    return max(steps, default=0)


# ---------------------------------------------------------------------------
# Checking what is on disk.


def check_file(path: Path, reference: bytes | None = None) -> None:
    """Raise AssertionError unless `path` is a complete file of its kind."""
    data = path.read_bytes()
    name = path.name
    try:
        if reference is not None:
            assert data == reference, "differs from the complete file"
        elif name == checkpoint.FILENAME:
            checkpoint.read(path)
        elif name.endswith(".pt"):  # a dataset cache: the outer record, its hash and its payload
            outer = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
            assert outer["format_version"] == datasets.FORMAT_VERSION
            assert hashlib.sha256(outer["payload"]).hexdigest() == outer["sha256"], "payload hash"
            torch.load(io.BytesIO(outer["payload"]), map_location="cpu", weights_only=True)
        elif name.endswith(".jsonl"):
            # Append-only: every complete line parses; a torn last line (no newline) is skipped by readers.
            for line in data.split(b"\n")[:-1]:
                json.loads(line)
        elif name.endswith(".json"):
            json.loads(data)
        elif name.endswith(".toml"):
            tomllib.loads(data.decode("utf-8"))
        elif name.endswith(".npz"):
            with np.load(io.BytesIO(data)) as z:
                for key in z.files:
                    z[key]
        elif name.endswith(".png"):
            assert data.startswith(b"\x89PNG\r\n\x1a\n") and data.endswith(b"IEND\xaeB`\x82"), "PNG framing"
        elif name.endswith(".pdf"):
            assert data.startswith(b"%PDF") and data.rstrip().endswith(b"%%EOF"), "PDF framing"
        elif name == "results_macros.tex":
            assert set(macros.parse_macros(data.decode("utf-8"))) == set(macros.MACRO_SPECS), "macro set"
        elif name == "report.md":
            text = data.decode("utf-8")
            assert "## Figures" in text and text.endswith("\n"), "report.md is cut short"
        elif name == "train.log":
            pass  # the training's own stdout, appended to, read by people only
        else:
            raise AssertionError("a file no test knows how to check")
    except AssertionError as exc:
        raise AssertionError(f"{path} is not whole: {exc}") from None
    except Exception as exc:
        raise AssertionError(f"{path} is not whole: {type(exc).__name__}: {exc}") from None


def check_whole(*roots: Path, references: dict | None = None) -> dict:
    """Check every file under roots; returns {"files": n checked, "temporaries": n hidden temporaries}.

    references: {relative path: bytes} a file must equal when present (paths relative to its root).
    """
    stats = {"files": 0, "temporaries": 0}
    for root in roots:
        if not root.exists():
            continue
        for path in sorted(p for p in root.rglob("*") if p.is_file()):
            if path.name in LOCKS:
                continue
            if TEMPORARY.match(path.name):
                stats["temporaries"] += 1
                continue
            assert not path.name.startswith("."), f"unexpected hidden file {path}"
            ref = (references or {}).get(str(path.relative_to(root)))
            check_file(path, ref)
            stats["files"] += 1
    return stats


def strip(obj):
    """obj without the fields that record time or the run's history (NOT_RESULTS), recursively."""
    if isinstance(obj, dict):
        return {k: strip(v) for k, v in obj.items() if k not in NOT_RESULTS}
    if isinstance(obj, list):
        return [strip(v) for v in obj]
    return obj


def canonical(obj) -> str:
    """JSON text of obj with sorted keys: equal text is equal content, NaN included."""
    return json.dumps(obj, sort_keys=True, allow_nan=True)


def results_of(run_dir: Path, stages=("world_model",)) -> dict:
    """Everything a run produced that must not depend on interruptions."""
    out = {"metrics": canonical(strip(json.loads((run_dir / "metrics.json").read_text()))), "stages": {}}
    with np.load(run_dir / "rollouts.npz") as z:
        out["rollouts"] = {k: z[k] for k in z.files}
    for stage in stages:
        payload = checkpoint.read(run_dir / stage / checkpoint.FILENAME)
        out["stages"][stage] = {
            "model_state": payload["model_state"],
            "optimizer_state": payload["optimizer_state"],
            "step": payload["step"],
            "complete": payload["complete"],
            "curve": canonical(strip(read_jsonl(run_dir / stage / "metrics.jsonl"))),
        }
    return out


def assert_same_results(got: dict, want: dict) -> None:
    assert got["metrics"] == want["metrics"]
    assert got["rollouts"].keys() == want["rollouts"].keys()
    for k in want["rollouts"]:
        assert np.array_equal(got["rollouts"][k], want["rollouts"][k]), f"rollouts.npz {k}"
    assert got["stages"].keys() == want["stages"].keys()
    for stage, w in want["stages"].items():
        g = got["stages"][stage]
        assert g["step"] == w["step"] and g["complete"] and w["complete"]
        assert g["model_state"].keys() == w["model_state"].keys()
        for k in w["model_state"]:
            assert torch.equal(g["model_state"][k], w["model_state"][k]), f"{stage} weights {k}"
        assert_same_tree(g["optimizer_state"], w["optimizer_state"], f"{stage} optimizer")
        assert g["curve"] == w["curve"], f"{stage}/metrics.jsonl"


def assert_same_tree(a, b, where: str) -> None:
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and torch.equal(a, b), where
    elif isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), where
        for k in a:
            assert_same_tree(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same_tree(x, y, f"{where}[{i}]")
    else:
        assert a == b, where


def run_dir_of(runs: Path, experiment="prediction", world="ballistic", model="neural_field", seed=0) -> Path:
    return run_dir_for(runs, experiment, world, model, seed)


def checkpoint_step(path: Path) -> int:
    return checkpoint.read(path)["step"] if path.exists() else 0


@pytest.fixture(scope="module")
def reference(preset, tmp_path_factory) -> dict:
    """An undisturbed tiny prediction run through the command line (seed 0)."""
    root = tmp_path_factory.mktemp("reference")
    runs = root / "runs"
    run_to_end(train_argv(preset, runs), child_env(root / "cache"), root / "logs", "reference")
    run = run_dir_of(runs)
    return {"results": results_of(run), "checkpoint_bytes": (run / "world_model" / checkpoint.FILENAME).stat().st_size}


# ---------------------------------------------------------------------------
# SIGKILL at random points of `nfwm train`, resuming each time.


def kill_and_resume(argv, env, logs, plan, curve_of, check_roots) -> list[dict]:
    """Run `argv` once per entry of plan, SIGKILLing it at that point; returns what each kill saw.

    plan entries: ("startup", delay s): that long after the run printed its config (the data is
    being generated) / ("step", (stage, k)): once the process logged step k of
    that stage / ("end", (stage, last step, delay s)): that long after it logged the stage's last step.
    curve_of(stage) -> that stage's metrics.jsonl.
    """
    seen = []
    for i, (kind, arg) in enumerate(plan):
        child = Child(argv, env, logs, f"kill{i}")
        if kind == "startup":
            if child.wait_for(lambda: "# run " in child.out_path.read_text(errors="replace")):
                child.sleep(arg)
        elif kind == "step":
            stage, k = arg
            child.wait_for(lambda: logged_step(curve_of(stage), child.t0) >= k)
        else:
            stage, last, delay = arg
            if child.wait_for(lambda: logged_step(curve_of(stage), child.t0) >= last):
                child.sleep(delay)
        logged = {s: logged_step(curve_of(s), child.t0) for s in ("world_model", *CATCHING_STAGES)}
        killed = child.kill()
        stats = check_whole(*check_roots)
        seen.append(
            {
                "plan": [kind, arg],
                "killed": killed,
                **stats,
                "logged_before_kill": {s: n for s, n in logged.items() if n},
                "checkpoints": {
                    s: checkpoint_step(curve_of(s).parent / checkpoint.FILENAME)
                    for s in ("world_model", *CATCHING_STAGES)
                    if curve_of(s).parent.exists()
                },
            }
        )
    return seen


@pytest.mark.slow
def test_sigkill_at_ten_random_points_then_resume_is_bit_identical(preset, reference, tmp_path, reliability):
    rng = random.Random(20261214)
    # One kill while the data is generated, one in each eighth of the 40 steps, one after the last step.
    plan = (
        [("startup", round(rng.uniform(0.0, 0.2), 3))]
        + [("step", ("world_model", rng.randint(5 * i + 1, 5 * i + 4))) for i in range(8)]
        + [("end", ("world_model", STEPS, round(rng.uniform(0.0, 0.3), 3)))]
    )
    runs, cache = tmp_path / "runs", tmp_path / "cache"
    run = run_dir_of(runs)
    argv, env = train_argv(preset, runs), child_env(cache)
    with reliability.record(
        "fault",
        "SIGKILL of `nfwm train --experiment prediction` at 10 seeded random "
        "points (data generation, each eighth of training, evaluation)",
    ) as r:
        seen = kill_and_resume(
            argv, env, tmp_path / "logs", plan, lambda stage: run / stage / "metrics.jsonl", (runs, cache)
        )
        steps = [s["checkpoints"].get("world_model", 0) for s in seen]
        assert steps == sorted(steps), f"a kill lost a checkpoint: {steps}"
        assert sum(s["killed"] for s in seen) >= 9, seen  # at most the last one may find the run finished
        r.trials = sum(s["killed"] for s in seen)
        r.outcome = "every file whole after each kill"
        run_to_end(argv, env, tmp_path / "logs", "final")
        assert_same_results(results_of(run), reference["results"])
        r.outcome = (
            "every file whole after each kill (checkpoint steps after the kills: "
            f"{', '.join(map(str, steps))}; {seen[-1]['temporaries']} hidden temporaries left); resumed to "
            "weights, Adam state, metrics.json, curve and rollouts bit-identical to an undisturbed run"
        )
        r.details = {
            "kills": [
                {
                    "at": s["plan"],
                    "logged_step_before_kill": s["logged_before_kill"].get("world_model", 0),
                    "checkpoint_step_after_kill": s["checkpoints"].get("world_model", 0),
                }
                for s in seen
            ],
            "hidden_temporaries_left": seen[-1]["temporaries"],
        }


@pytest.mark.slow
def test_sigkill_in_every_catching_stage_then_resume_is_bit_identical(preset, tmp_path, reliability):
    rng = random.Random(2)
    plan = [("step", (stage, rng.randint(1, n - 1))) for stage, n in CATCHING_STAGES.items()]
    # The last kill: after the policy's last step (deployment, rollouts.npz, metrics.json).
    plan.append(("end", ("policy", CATCHING_STAGES["policy"], round(rng.uniform(0.0, 0.5), 3))))
    argv_of = lambda runs: train_argv(preset, runs, experiment="catching")  # noqa: E731
    ref_runs, runs, cache = tmp_path / "ref" / "runs", tmp_path / "runs", tmp_path / "cache"
    stages = tuple(CATCHING_STAGES)
    with reliability.record(
        "fault", "SIGKILL of `nfwm train --experiment catching` in each of its three stages and in deployment"
    ) as r:
        run_to_end(argv_of(ref_runs), child_env(tmp_path / "ref" / "cache"), tmp_path / "logs", "reference")
        want = results_of(run_dir_of(ref_runs, "catching", "arm"), stages)
        run = run_dir_of(runs, "catching", "arm")
        seen = kill_and_resume(
            argv_of(runs),
            child_env(cache),
            tmp_path / "logs",
            plan,
            lambda stage: run / stage / "metrics.jsonl",
            (runs, cache),
        )
        r.trials = sum(s["killed"] for s in seen)
        assert r.trials >= len(plan) - 1, seen
        run_to_end(argv_of(runs), child_env(cache), tmp_path / "logs", "final")
        assert_same_results(results_of(run, stages), want)
        at = ", ".join(
            "deployment"
            if k["plan"][0] == "end"
            else f"{k['plan'][1][0]} step {k['logged_before_kill'].get(k['plan'][1][0], 0)}"
            for k in seen
        )
        r.outcome = (
            f"every file whole after each kill (killed at: {at}); all three stages' weights and Adam "
            "state, metrics.json, curves and rollouts bit-identical to an undisturbed run"
        )
        r.details = {
            "kills": [
                {
                    "at": s["plan"],
                    "logged_steps_before_kill": s["logged_before_kill"],
                    "checkpoint_steps_after_kill": s["checkpoints"],
                }
                for s in seen
            ]
        }


# ---------------------------------------------------------------------------
# SIGTERM and SIGUSR2: checkpoint, exit 143, resume.


@pytest.mark.slow
def test_sigterm_and_sigusr2_during_training_checkpoint_and_exit_143_within_10_s(
    preset, reference, tmp_path, reliability
):
    rng = random.Random(15)
    runs, cache = tmp_path / "runs", tmp_path / "cache"
    run = run_dir_of(runs)
    curve = run / "world_model" / "metrics.jsonl"
    argv, env = train_argv(preset, runs), child_env(cache)
    with reliability.record(
        "fault", "SIGTERM, then SIGUSR2, to `nfwm train` while it trains (a rerun after each)"
    ) as r:
        seen = []
        for signum, k in zip((signal.SIGTERM, signal.SIGUSR2), sorted(rng.sample(range(5, STEPS - 5), 2))):
            name = signal.Signals(signum).name
            child = Child(argv, env, tmp_path / "logs", name)
            assert child.wait_for(lambda: logged_step(curve, child.t0) >= k)
            t0 = time.monotonic()
            child.proc.send_signal(signum)
            rc = child.wait(timeout=30)
            took = time.monotonic() - t0
            assert rc == 143 and took < 10, (name, rc, took, child.tail())
            last = child.stderr().strip().splitlines()[-1]
            assert last.startswith(f"nfwm: {name}: training stopped") and "rerun the same command" in last, last
            saved = checkpoint.read(run / "world_model" / checkpoint.FILENAME)
            assert not saved["complete"] and k <= saved["step"] < STEPS
            assert logged_step(curve) <= saved["step"]  # the curve never runs ahead of the checkpoint
            check_whole(runs, cache)
            seen.append(f"{name}: exit 143 after {took:.1f} s, checkpoint at step {saved['step']}")
            r.trials += 1
        run_to_end(argv, env, tmp_path / "logs", "resumed")
        assert_same_results(results_of(run), reference["results"])
        r.outcome = "; ".join(seen) + "; the rerun resumed to bit-identical results"


SIGNAL_OUTSIDE_FIT = (
    "`nfwm train` installs its SIGTERM/SIGUSR2 handlers only inside training.fit: a signal "
    "while the data is generated or the model evaluated kills it with the default action "
    "(status -15 / -12, not 143)"
)


@pytest.mark.parametrize(
    "signum, phase",
    [(signal.SIGTERM, "data generation"), (signal.SIGUSR2, "evaluation")],
    ids=["SIGTERM-data", "SIGUSR2-evaluation"],
)
def test_signal_outside_training_also_exits_143(preset, tmp_path, signum, phase, reliability):
    # Large sets make the phase before training (data) and after it (evaluation) last seconds.
    sets = ["data.n_train=2000", "data.n_test=1000", "train.steps=4", "train.eval_every=0"]
    runs = tmp_path / "runs"
    run = run_dir_of(runs)
    name = signal.Signals(signum).name
    with reliability.record("fault", f"{name} to `nfwm train` during {phase}", bug=SIGNAL_OUTSIDE_FIT) as r:
        child = Child(train_argv(preset, runs, sets=sets), child_env(tmp_path / "cache"), tmp_path / "logs", "sig")
        if phase == "data generation":
            assert child.wait_for(lambda: "# run " in child.out_path.read_text(errors="replace"))
        else:
            assert child.wait_for(lambda: logged_step(run / "world_model" / "metrics.jsonl") >= 4)
            child.sleep(0.3)
        assert child.alive()
        t0 = time.monotonic()
        child.proc.send_signal(signum)
        rc = child.wait(timeout=60)
        took = time.monotonic() - t0
        r.trials = 1
        check_whole(runs, tmp_path / "cache")
        how = f"killed by {signal.Signals(-rc).name}" if rc < 0 else f"exit {rc}"
        r.outcome = f"{how} after {took:.1f} s"
        assert rc == 143 and took < 10, f"{how} after {took:.1f} s, not exit 143"


# ---------------------------------------------------------------------------
# Killing `nfwm report` and `nfwm reproduce` midway.


@pytest.mark.slow
def test_sigkill_of_nfwm_report_leaves_no_half_written_file(tmp_path, reliability):
    runs = build_runs(tmp_path / "runs", conv_lstm=True)
    env = child_env(tmp_path / "cache")

    def report_argv(out):
        return [sys.executable, "-m", "nfwm", "report", str(runs), "--out", str(out), "--n-boot", "50"]

    with reliability.record(
        "fault", "SIGKILL of `nfwm report` at seeded random times over a synthetic runs directory"
    ) as r:
        t0 = time.monotonic()
        run_to_end(report_argv(tmp_path / "complete"), env, tmp_path / "logs", "complete")
        duration = time.monotonic() - t0
        complete = {
            str(p.relative_to(tmp_path / "complete")): p.read_bytes()
            for p in (tmp_path / "complete").rglob("*")
            if p.is_file()
        }
        assert {"results.json", "results_macros.tex", "report.md"} <= complete.keys()
        rng = random.Random(7)
        present = []
        for i in range(3):
            out = tmp_path / f"killed{i}"
            child = Child(report_argv(out), env, tmp_path / "logs", f"kill{i}")
            child.sleep(rng.uniform(0.35, 1.0) * duration)
            r.trials += child.kill()
            stats = check_whole(out, references=complete)  # each file present equals the complete one
            present.append(stats["files"])
        r.details = {"files_present_after_each_kill": present, "of": len(complete)}
        r.outcome = (
            f"after each kill every file present was byte-identical to the complete report's "
            f"({present} of {len(complete)} files present)"
        )


def _kill_training_processes(runs: Path, since: float) -> int:
    """SIGKILL the `nfwm train` processes a sweep started since `since` (their pids are in sweep.jsonl)."""
    n = 0
    for rec in read_jsonl(runs / "sweep.jsonl"):
        if rec.get("event") != "start" or not rec.get("pid"):
            continue
        if datetime.fromisoformat(rec["time"]).timestamp() < since - 1:
            continue
        try:  # still the training this sweep started (not a reused pid)?
            cmdline = Path(f"/proc/{rec['pid']}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"train" in cmdline and str(runs).encode() in cmdline:
            with contextlib.suppress(ProcessLookupError):
                os.kill(rec["pid"], signal.SIGKILL)
                n += 1
    return n


def _wait_unlocked(runs: Path, timeout: float = 120.0) -> None:
    """Wait until no training holds a run's lock (an orphan whose pid was not logged yet finishes)."""
    from nfwm.sweep import _is_locked

    deadline = time.monotonic() + timeout
    for lock in runs.rglob(".lock"):
        while _is_locked(lock.parent):
            assert time.monotonic() < deadline, f"{lock.parent} stayed locked"
            time.sleep(0.1)


@pytest.mark.slow
def test_sigkill_of_nfwm_reproduce_leaves_no_half_written_file(preset, reference, tmp_path, reliability):
    runs, cache = tmp_path / "runs", tmp_path / "cache"
    env = child_env(cache)
    rng = random.Random(11)
    plan = [("time", round(rng.uniform(4.0, 9.0), 2)), ("report", round(rng.uniform(0, 4), 2))]
    with reliability.record(
        "fault",
        "SIGKILL of `nfwm reproduce` and its trainings at seeded random times "
        "(a crashed node), then the same command again",
    ) as r:
        seen = []
        for i, (kind, arg) in enumerate(plan):
            child = Child(reproduce_argv(preset, runs), env, tmp_path / "logs", f"kill{i}")
            if kind == "time":
                child.sleep(arg)
            elif child.wait_for(lambda: all((run_dir_of(runs, seed=s) / "metrics.json").exists() for s in (0, 1))):
                child.sleep(arg)  # the sweep is writing the report
            killed = child.kill()
            trainings = _kill_training_processes(runs, child.t0)
            _wait_unlocked(runs)
            stats = check_whole(runs, cache)
            r.trials += killed
            seen.append({"plan": [kind, arg], "launcher_killed": killed, "trainings_killed": trainings, **stats})
        run_to_end(reproduce_argv(preset, runs), env, tmp_path / "logs", "final")
        check_whole(runs, cache)
        assert json.loads((runs / "report" / "results.json").read_text())["runs"]
        assert_same_results(results_of(run_dir_of(runs, seed=0)), reference["results"])
        r.outcome = (
            "every file whole after each kill; the rerun finished both runs (seed 0 bit-identical to "
            "an undisturbed run) and a whole report"
        )
        r.details = {"kills": seen}


@pytest.mark.slow
def test_two_concurrent_reproduce_train_each_run_once_and_write_a_whole_report(preset, tmp_path, reliability):
    runs, cache = tmp_path / "runs", tmp_path / "cache"
    env = child_env(cache)
    n = 2
    with reliability.record("fault", f"two `nfwm reproduce` at once on one runs directory ({n} tiny real runs)") as r:
        children = [Child(reproduce_argv(preset, runs), env, tmp_path / "logs", f"sweep{i}") for i in (0, 1)]
        rcs = [c.wait(timeout=400) for c in children]
        assert rcs == [0, 0], [c.tail() for c in children]
        keys = [f"prediction/ballistic/neural_field/seed{s}" for s in range(n)]
        log = read_jsonl(runs / "sweep.jsonl")
        starts = sorted(rec["run"] for rec in log if rec["event"] == "start")
        done = sorted(rec["run"] for rec in log if rec["event"] == "end" and rec["status"] == "done")
        assert starts == keys and done == keys, (starts, done)
        for key in keys:
            text = (runs / key / "train.log").read_text()
            assert text.count("\n=== ") == 1, f"{key} was trained {text.count(chr(10) + '=== ')} times"
            assert logged_step(runs / key / "world_model" / "metrics.jsonl") == STEPS
        assert sum(rec["event"] == "sweep_end" and rec["returncode"] == 0 for rec in log) == 2
        check_whole(runs, cache)
        doc = json.loads((runs / "report" / "results.json").read_text())
        assert [ln for ln in doc["missing"]["runs"] if "ballistic/neural_field" in ln] == []
        r.trials = 1
        r.outcome = (
            f"each of the {n} runs trained exactly once (train.log, sweep.jsonl); both sweeps exit 0; report whole"
        )


# ---------------------------------------------------------------------------
# A full disk.


@pytest.fixture
def small_fs(tmp_path):
    """A 4 MiB tmpfs mounted in tmp_path (skipped where mounting is not allowed)."""
    mnt = tmp_path / "fs"
    mnt.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a size-limited tmpfs needs root and mount(8)")
    p = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "nfwm-test", str(mnt)], capture_output=True, text=True)
    if p.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {p.stderr.strip() or p.returncode}")
    try:
        yield mnt
    finally:
        if subprocess.run(["umount", str(mnt)], capture_output=True).returncode != 0:
            subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def fill(mnt: Path, leave: int) -> Path:
    """Fill the file system but `leave` bytes; returns the filler file."""
    st = os.statvfs(mnt)
    free = st.f_bavail * st.f_frsize
    filler = mnt / "filler"
    with open(filler, "wb") as f:
        f.write(b"\0" * max(0, free - leave))
    return filler


APPEND_JSONL_ENOSPC = (
    "nfwm.io.append_jsonl does not turn ENOSPC into NfwmError: a full disk while a "
    "metrics.jsonl line is appended ends `nfwm train` with a traceback and exit 1"
)


@pytest.mark.slow
@pytest.mark.parametrize("where", ["checkpoint", "dataset cache", "metrics line"])
def test_full_disk_is_a_one_line_error_and_the_run_resumes_after_freeing_space(
    preset, reference, small_fs, tmp_path, where, reliability
):
    page = 4096
    if where == "checkpoint":  # room for the first checkpoint, not for the second beside it
        runs, cache, leave = small_fs / "runs", tmp_path / "cache", int(1.5 * reference["checkpoint_bytes"]) + 4 * page
    elif where == "dataset cache":
        runs, cache, leave = tmp_path / "runs", small_fs / "cache", 0
    else:  # the two config.toml files fit, the first metrics line does not
        runs, cache, leave = small_fs / "runs", tmp_path / "cache", 2 * page
    run = run_dir_of(runs)
    argv, env = train_argv(preset, runs), child_env(cache)
    bug = APPEND_JSONL_ENOSPC if where == "metrics line" else None
    with reliability.record("fault", f"disk full while writing the {where} (size-limited tmpfs)", bug=bug) as r:
        filler = fill(small_fs, leave)
        child = Child(argv, env, tmp_path / "logs", "full")
        rc = child.wait(timeout=300)
        err = child.stderr().strip()
        last = err.splitlines()[-1] if err else ""
        r.trials = 1
        assert rc == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, (
            f"exit {rc}{' with a traceback' if 'Traceback' in err else ''}, ending `{last}`"
        )
        assert err.startswith("nfwm: error: no space left to write"), err
        ckpt = run / "world_model" / checkpoint.FILENAME
        kept = "nothing else written"
        if where == "checkpoint":
            assert str(ckpt) in err
            saved = checkpoint.read(ckpt)  # the last good one: whole, loadable
            assert saved["step"] == CKPT_EVERY and not saved["complete"]
            checkpoint.load_model(ckpt)
            kept = f"the last good checkpoint (step {saved['step']}) whole and loadable"
        elif where == "dataset cache":
            assert str(cache) in err and not ckpt.exists()
            kept = "no cache file, no checkpoint"
        assert not (run / "metrics.json").exists()
        check_whole(runs, cache)
        filler.unlink()  # free the space, then the same command
        run_to_end(argv, env, tmp_path / "logs", "after")
        assert_same_results(results_of(run), reference["results"])
        file = err[len("nfwm: error: no space left to write ") :].split(":")[0]
        r.outcome = (
            f"exit 2, one line `no space left to write {Path(file).name}: free some disk space and "
            f"rerun`; {kept}; after freeing space the same command finished with bit-identical results"
        )
