"""The sweep: the grid of a preset, skipping and resuming runs, locking between sweeps, failures.

A small script stands in for `nfwm train` (FAKE_TRAIN): it takes the same arguments,
records each invocation, trains in steps it checkpoints on SIGTERM/SIGUSR2 (exit 143),
resumes from that checkpoint, and writes metrics.json last, atomically.
"""

import importlib
import json
import pickle
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from nfwm import sweep
from nfwm.config import load_preset
from nfwm.io import NfwmError, file_lock, read_jsonl

FAKE_TRAIN = r"""
import argparse, json, os, signal, sys, time

p = argparse.ArgumentParser()
for name in ("--experiment", "--world", "--model", "--preset", "--runs", "--device"):
    p.add_argument(name)
p.add_argument("--seed", type=int)
p.add_argument("--set", action="append", default=[])
p.add_argument("--no-progress", action="store_true")
a = p.parse_args()
sets = {k: v.strip('"') for k, _, v in (s.partition("=") for s in a.set)}
key = f"{a.experiment}/{a.world}/{a.model}/seed{a.seed}"
run = os.path.join(a.runs, key)
os.makedirs(run, exist_ok=True)

with open(sets["extra.fake_calls"], "a") as f:
    f.write(json.dumps({"run": key, "pid": os.getpid(), "threads": sets.get("train.threads"),
                        "omp": os.environ.get("OMP_NUM_THREADS"), "preset": a.preset}) + "\n")
if key in sets.get("extra.fake_fail", "").split(","):
    print(f"fake failure of {key}", file=sys.stderr)
    sys.exit(1)

stop = []
signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
signal.signal(signal.SIGUSR2, lambda *_: stop.append(1))
ckpt = os.path.join(run, "checkpoint.json")
start = json.load(open(ckpt))["step"] if os.path.exists(ckpt) else 0
slow = key in sets.get("extra.fake_slow", "").split(",")
steps = int(sets.get("extra.fake_steps", "3")) * (4 if slow else 1)
for step in range(start, steps):
    if stop:
        json.dump({"step": step}, open(ckpt + ".tmp", "w"))
        os.replace(ckpt + ".tmp", ckpt)
        print(f"checkpointed at step {step}", flush=True)
        sys.exit(143)
    print(f"step {step}", flush=True)
    time.sleep(float(sets.get("extra.fake_step_s", "0.05")))
json.dump({"run": key, "resumed_from": start, "steps": steps}, open(os.path.join(run, ".m.tmp"), "w"))
os.replace(os.path.join(run, ".m.tmp"), os.path.join(run, "metrics.json"))
"""

PRESET = """
[sweep]
experiments = ["prediction"]
prediction_worlds = ["ballistic"]
prediction_models = ["neural_field", "vae_lstm"]
seeds = {seeds}

[prediction]
[catching]
"""


def write_fake_train(folder: Path) -> list[str]:
    """The fake `nfwm train` script in folder; returns the command that runs it."""
    path = folder / "fake_train.py"
    path.write_text(FAKE_TRAIN)
    return [sys.executable, str(path)]


def calls_of(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


@pytest.fixture
def setup(tmp_path):
    """A preset file, a runs directory, the fake train command and the overrides it reads."""
    preset = tmp_path / "preset.toml"
    preset.write_text(PRESET.format(seeds=2))
    calls = tmp_path / "calls.jsonl"
    return {
        "preset": preset,
        "runs": tmp_path / "runs",
        "calls": calls,
        "train_cmd": write_fake_train(tmp_path),
        "overrides": [f'extra.fake_calls="{calls}"'],
    }


def run_sweep(s, **kwargs):
    kwargs.setdefault("overrides", s["overrides"])
    return sweep.reproduce(
        s["preset"], s["runs"], train_cmd=s["train_cmd"], progress=False, report=False, poll_s=0.05, **kwargs
    )


def cli_command(s, *extra):
    """`python -m nfwm.sweep` (the same as `nfwm reproduce`) with the fake train command."""
    cmd = [
        sys.executable,
        "-m",
        "nfwm.sweep",
        "--preset",
        str(s["preset"]),
        "--runs",
        str(s["runs"]),
        "--train-cmd",
        " ".join(s["train_cmd"]),
        "--no-progress",
        "--no-report",
    ]
    for text in s["overrides"]:
        cmd += ["--set", text]
    return cmd + list(extra)


# ---------------------------------------------------------------------------
# The grid.


def test_default_grid_is_the_papers():
    specs = sweep.grid({})
    keys = {s.key for s in specs}
    assert len(specs) == len(keys) == 2 * 2 * 3 + 3 * 3
    assert "prediction/puck/vae_lstm/seed2" in keys
    assert "catching/arm/physics/seed0" in keys
    assert {s.world for s in specs if s.experiment == "catching"} == {"arm"}
    assert {s.model for s in specs if s.experiment == "prediction"} == {"neural_field", "vae_lstm"}
    assert {s.seed for s in specs} == {0, 1, 2}


def test_grid_reads_the_sweep_table_and_arguments_replace_it():
    preset = {
        "sweep": {
            "seeds": 10,
            "prediction_worlds": ["puck"],
            "prediction_models": ["conv_lstm"],
            "catching_models": ["neural_field"],
        }
    }
    specs = sweep.grid(preset)
    assert len(specs) == 10 + 10
    assert {s.key for s in specs if s.seed == 9} == {
        "prediction/puck/conv_lstm/seed9",
        "catching/arm/neural_field/seed9",
    }
    only = sweep.grid(preset, seeds=2, experiments=["catching"])
    assert [s.key for s in only] == ["catching/arm/neural_field/seed0", "catching/arm/neural_field/seed1"]
    assert only[0].run_dir("runs") == Path("runs/catching/arm/neural_field/seed0")


def test_skip_leaves_run_groups_out_of_the_grid():
    preset = {
        "sweep": {
            "prediction_models": ["neural_field", "vae_lstm_pixel"],
            "catching_models": ["physics"],
            "skip": ["prediction/puck/vae_lstm_pixel"],
        }
    }
    groups = {(s.experiment, s.world, s.model) for s in sweep.grid(preset)}
    assert groups == {
        ("prediction", "ballistic", "neural_field"),
        ("prediction", "puck", "neural_field"),
        ("prediction", "ballistic", "vae_lstm_pixel"),
        ("catching", "arm", "physics"),
    }
    assert len(sweep.grid(preset, seeds=10)) == 4 * 10


def test_the_quick_grid_runs_the_baselines_beyond_the_paper():
    quick = load_preset("quick")
    specs = sweep.grid(quick)
    by = {
        (s.experiment, s.world): {t.model for t in specs if (t.experiment, t.world) == (s.experiment, s.world)}
        for s in specs
    }
    assert by[("prediction", "ballistic")] == {"neural_field", "vae_lstm", "vae_lstm_pixel", "conv_lstm"}
    assert by[("prediction", "puck")] == {"neural_field", "vae_lstm", "conv_lstm"}
    assert by[("catching", "arm")] == {"neural_field", "vae_lstm", "conv_lstm", "physics", "physics_predictor"}
    assert {s.seed for s in specs} == {0, 1, 2}
    assert {s.seed for s in sweep.grid(quick, seeds=10)} == set(range(10))


def test_the_queue_runs_catching_first_and_the_runs_that_take_a_shared_stage_last():
    from nfwm.sweep.reproduce import _run_order

    specs = sweep.grid(load_preset("quick"))
    queue = sorted(specs, key=_run_order)
    kinds = [s.experiment for s in queue]
    assert kinds[: kinds.count("catching")] == ["catching"] * kinds.count("catching")
    pixel = [s for s in specs if s.model == "vae_lstm_pixel"]
    assert len(pixel) == 3 and queue[-3:] == pixel
    # The rest keep the grid's order (a stable sort).
    assert [s for s in queue if s.experiment != "catching" and s not in pixel] == [
        s for s in specs if s.experiment != "catching" and s not in pixel
    ]


def test_make_reproduce_passes_seeds_through():
    import shutil

    if shutil.which("make") is None:
        pytest.skip("no make")
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run(["make", "-n", "-C", str(root), "reproduce", "SEEDS=10"], capture_output=True, text=True)
    line = [ln for ln in out.stdout.splitlines() if "nfwm reproduce" in ln][-1]
    assert "--preset quick" in line and line.rstrip().endswith("--seeds 10")
    out = subprocess.run(["make", "-n", "-C", str(root), "reproduce"], capture_output=True, text=True)
    assert "--seeds" not in [ln for ln in out.stdout.splitlines() if "nfwm reproduce" in ln][-1]


@pytest.mark.parametrize(
    "table, named",
    [
        ({"seed": 3}, "sweep.seed"),
        ({"skip": "prediction/puck/vae_lstm"}, "sweep.skip"),
        ({"skip": ["prediction/puck"]}, "sweep.skip"),
        ({"skip": ["prediction/puck/conv_lstm"]}, "sweep.skip"),  # not a group of this grid
        ({"skip": ["catching/arm/physics", "catching/arm/physics"]}, "sweep.skip"),
        ({"prediction_world": ["ballistic"]}, "sweep.prediction_world"),
        ({"seeds": 0}, "sweep.seeds"),
        ({"seeds": "3"}, "sweep.seeds"),
        ({"seeds": True}, "sweep.seeds"),
        ({"prediction_models": []}, "sweep.prediction_models"),
        ({"prediction_models": "neural_field"}, "sweep.prediction_models"),
        ({"catching_models": ["physics", "physics"]}, "sweep.catching_models"),
        ({"prediction_worlds": ["ball istic"]}, "sweep.prediction_worlds"),
        ({"experiments": ["predict"]}, "sweep.experiments"),
    ],
)
def test_bad_sweep_keys_name_the_key(table, named):
    with pytest.raises(NfwmError, match=named.replace(".", r"\.")):
        sweep.grid({"sweep": table})


def test_bad_arguments_are_one_line_errors(setup):
    with pytest.raises(NfwmError, match="seeds"):
        sweep.grid({}, seeds=0)
    with pytest.raises(NfwmError, match="experiments"):
        sweep.grid({}, experiments=["body"])
    with pytest.raises(NfwmError, match="jobs"):
        run_sweep(setup, jobs=0)
    with pytest.raises(NfwmError, match="train.lrr"):  # checked before anything is launched
        run_sweep(setup, overrides=[*setup["overrides"], "train.lrr=1"])
    assert not setup["calls"].exists()


# ---------------------------------------------------------------------------
# The local executor.


def test_runs_every_run_then_skips_finished_ones(setup):
    done_before = setup["runs"] / "prediction/ballistic/vae_lstm/seed1"
    done_before.mkdir(parents=True)
    (done_before / "metrics.json").write_text("{}")

    result = run_sweep(setup, jobs=2)
    assert result.returncode == 0
    assert result.statuses == {
        "prediction/ballistic/neural_field/seed0": "done",
        "prediction/ballistic/neural_field/seed1": "done",
        "prediction/ballistic/vae_lstm/seed0": "done",
        "prediction/ballistic/vae_lstm/seed1": "finished",
    }
    calls = calls_of(setup["calls"])
    assert sorted(c["run"] for c in calls) == sorted(k for k, v in result.statuses.items() if v == "done")
    # Two workers share the cores: each gets half of them as torch threads.
    threads = str(max(1, sweep._usable_cpus() // 2))
    assert {(c["threads"], c["omp"]) for c in calls} == {(threads, threads)}
    assert {c["preset"] for c in calls} == {str(setup["preset"].resolve())}
    for key in ("prediction/ballistic/neural_field/seed0", "prediction/ballistic/vae_lstm/seed0"):
        assert "step 2" in (setup["runs"] / key / "train.log").read_text()

    log = read_jsonl(setup["runs"] / "sweep.jsonl")
    ends = [r for r in log if r["event"] == "end"]
    assert sorted(r["run"] for r in ends) == sorted(c["run"] for c in calls)
    assert all(r["status"] == "done" and r["returncode"] == 0 and r["wall_s"] > 0 for r in ends)
    assert sum(r["event"] == "start" for r in log) == 3
    assert log[0]["event"] == "sweep_start" and log[0]["to_run"] == 3 and log[-1]["event"] == "sweep_end"

    again = run_sweep(setup, jobs=2)
    assert again.returncode == 0 and set(again.statuses.values()) == {"finished"}
    assert len(calls_of(setup["calls"])) == 3


@pytest.mark.parametrize("amx", [True, False])
def test_sweep_says_which_arithmetic_its_runs_train_in_and_why(setup, capsys, monkeypatch, amx):
    # train.precision="auto": bfloat16 on a CPU with AMX tiles; without them float32, and the line
    # says that the runs then take several times as long.
    monkeypatch.setattr("nfwm.precision.cpu_has_amx", lambda: amx)
    monkeypatch.setattr(importlib.import_module("nfwm.sweep.reproduce"), "cpu_has_amx", lambda: amx)
    result = run_sweep(setup, jobs=2, overrides=[*setup["overrides"], 'train.precision="auto"'])
    assert result.returncode == 0
    out = capsys.readouterr().out
    start = read_jsonl(setup["runs"] / "sweep.jsonl")[0]
    assert start["event"] == "sweep_start"
    assert start["arithmetic"]["cpu_has_amx"] is amx
    if amx:
        assert start["arithmetic"]["precisions"] == ["bfloat16"]
        assert "training arithmetic: bfloat16 (train.precision=auto: bfloat16 autocast, as this CPU has AMX" in out
    else:
        assert start["arithmetic"]["precisions"] == ["float32"]
        assert "training arithmetic: float32 (train.precision=auto keeps float32: this CPU has no AMX tiles" in out
        assert "several times as long" in out
    # With nothing left to run, no line.
    capsys.readouterr()
    run_sweep(setup, jobs=2, overrides=[*setup["overrides"], 'train.precision="auto"'])
    assert "training arithmetic" not in capsys.readouterr().out


def test_failed_run_is_reported_and_the_others_still_run(setup, capsys):
    bad = "prediction/ballistic/neural_field/seed1"
    result = run_sweep(setup, overrides=[*setup["overrides"], f'extra.fake_fail="{bad}"'])
    assert result.returncode == 1
    assert result.statuses.pop(bad) == "failed"
    assert set(result.statuses.values()) == {"done"} and len(result.statuses) == 3
    err = capsys.readouterr()
    log_path = setup["runs"].resolve() / bad / "train.log"
    assert f"FAILED {bad} (exit 1): see {log_path}" in err.err
    assert "fake failure" in log_path.read_text()
    assert "not writing the report" in err.out
    end = [r for r in read_jsonl(setup["runs"] / "sweep.jsonl") if r.get("run") == bad and r["event"] == "end"]
    assert end[0]["status"] == "failed" and end[0]["returncode"] == 1 and end[0]["log"] == str(log_path)


def test_run_locked_by_another_process_is_waited_for_not_trained(setup):
    key = "prediction/ballistic/neural_field/seed0"
    run_dir = setup["runs"] / key
    taken = threading.Event()

    def other_sweep():  # holds the lock, "trains", finishes, releases
        with file_lock(run_dir / ".lock") as ok:
            assert ok
            taken.set()
            time.sleep(1.0)
            (run_dir / "metrics.json").write_text("{}")

    t = threading.Thread(target=other_sweep)
    t.start()
    taken.wait(5)
    result = run_sweep(setup, jobs=2)
    t.join()
    assert result.returncode == 0
    assert result.statuses[key] == "finished"
    assert key not in {c["run"] for c in calls_of(setup["calls"])}
    assert len(calls_of(setup["calls"])) == 3


def test_two_concurrent_sweeps_train_every_run_exactly_once(setup):
    setup["preset"].write_text(PRESET.format(seeds=3))  # 6 runs, 2 workers in each sweep
    setup["overrides"].append("extra.fake_step_s=0.1")
    cmd = cli_command(setup, "--jobs", "2")
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for _ in range(2)]
    outs = [p.communicate(timeout=120)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    runs = [c["run"] for c in calls_of(setup["calls"])]
    assert len(runs) == 6 and len(set(runs)) == 6
    assert all((setup["runs"] / key / "metrics.json").exists() for key in runs)
    log = read_jsonl(setup["runs"] / "sweep.jsonl")
    assert sum(r["event"] == "sweep_end" and r["returncode"] == 0 for r in log) == 2
    assert sum(r["event"] == "end" and r["status"] == "done" for r in log) == 6


def test_sigterm_checkpoints_the_runs_and_a_rerun_resumes_them(setup):
    setup["overrides"] += ["extra.fake_steps=100", "extra.fake_step_s=0.05"]
    proc = subprocess.Popen(
        cli_command(setup, "--jobs", "2"), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    deadline = time.time() + 30
    while len(calls_of(setup["calls"])) < 2 and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(0.3)
    proc.send_signal(signal.SIGTERM)
    out = proc.communicate(timeout=60)[0]
    assert proc.returncode == 143, out
    assert "stopped by SIGTERM: 4 run(s) did not finish" in out
    started = [c["run"] for c in calls_of(setup["calls"])]
    assert len(started) == 2
    for key in started:
        assert json.loads((setup["runs"] / key / "checkpoint.json").read_text())["step"] > 0
        assert not (setup["runs"] / key / "metrics.json").exists()
    ends = [r for r in read_jsonl(setup["runs"] / "sweep.jsonl") if r["event"] == "end"]
    assert {r["status"] for r in ends} == {"interrupted"} and {r["returncode"] for r in ends} == {143}

    setup["overrides"][-2] = "extra.fake_steps=10"  # the resumed runs are nearly done
    result = run_sweep(setup, jobs=2)
    assert result.returncode == 0 and set(result.statuses.values()) == {"done"}
    for key in started:
        assert json.loads((setup["runs"] / key / "metrics.json").read_text())["resumed_from"] > 0


def test_report_is_written_when_every_run_finished(setup, monkeypatch, capsys):
    import types

    written = []
    fake = types.ModuleType("nfwm.analysis.report")
    fake.write_report = lambda runs_dir: (
        written.append(runs_dir)
        or {
            "report": runs_dir / "report.md",
            "macros": runs_dir / "m.tex",
            "fig1.png": runs_dir / "figures" / "fig1.png",
            "fig1.pdf": runs_dir / "figures" / "fig1.pdf",
        }
    )
    monkeypatch.setitem(sys.modules, "nfwm.analysis.report", fake)
    result = sweep.reproduce(
        setup["preset"],
        setup["runs"],
        train_cmd=setup["train_cmd"],
        overrides=setup["overrides"],
        progress=False,
        poll_s=0.05,
    )
    assert result.returncode == 0 and written == [setup["runs"].resolve()]
    assert result.report["macros"].name == "m.tex"
    out = capsys.readouterr().out
    assert f"macros: {setup['runs'].resolve() / 'm.tex'}" in out
    assert f"figures: 2 files in {setup['runs'].resolve() / 'figures'}" in out

    monkeypatch.setitem(sys.modules, "nfwm.analysis.report", None)  # not importable
    result = sweep.reproduce(
        setup["preset"], setup["runs"], train_cmd=setup["train_cmd"], overrides=setup["overrides"], progress=False
    )
    assert result.returncode == 0 and result.report is None
    assert "the report module is not available" in capsys.readouterr().out


# ---------------------------------------------------------------------------
# The command line and the Slurm job, without a cluster.


def test_cli_rejects_slurm_options_with_the_local_executor(setup):
    out = subprocess.run(cli_command(setup, "--partition", "gpu"), capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert out.stderr.strip() == "nfwm: error: --partition is an option of --executor slurm"
    out = subprocess.run(
        cli_command(setup, "--executor", "slurm", "--time-min", "0"), capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 2 and "time_min must be an integer >= 1" in out.stderr


def test_slurm_executor_needs_submitit(setup, monkeypatch):
    monkeypatch.setitem(sys.modules, "submitit", None)
    with pytest.raises(NfwmError, match=r"pip install 'nfwm\[slurm\]'"):
        run_sweep(setup, executor="slurm")
    assert not setup["calls"].exists()


def test_slurm_job_checkpoints_its_training_and_requeues_itself(setup):
    pytest.importorskip("submitit")
    from submitit.helpers import DelayedSubmission

    runs = setup["runs"].resolve()
    ctx = sweep._Context(
        str(runs),
        str(setup["preset"]),
        [*setup["overrides"], "extra.fake_steps=200"],
        setup["train_cmd"],
        None,
        1,
        "slurm",
    )
    spec = sweep.RunSpec("prediction", "ballistic", "neural_field", 0)
    key = spec.key
    job = sweep.SlurmRun(ctx, spec, grace_s=20)
    fd = sweep._try_lock(spec.run_dir(runs))
    job._running = sweep._start(ctx, spec, fd, new_session=False)
    while not calls_of(setup["calls"]):
        time.sleep(0.05)
    time.sleep(0.2)
    assert sweep._is_locked(spec.run_dir(runs))
    again = pickle.loads(pickle.dumps(job))  # what submitit stores: no process inside
    assert again._running is None and again.spec == spec

    delayed = job.checkpoint()
    assert isinstance(delayed, DelayedSubmission) and isinstance(delayed.function, sweep.SlurmRun)
    assert delayed.function.spec == spec and delayed.function._running is None
    assert json.loads((spec.run_dir(runs) / "checkpoint.json").read_text())["step"] > 0
    assert not sweep._is_locked(spec.run_dir(runs))
    end = read_jsonl(runs / "sweep.jsonl")[-1]
    assert end["status"] == "requeued" and end["returncode"] == 143

    ctx.overrides[-1] = "extra.fake_steps=5"
    result = delayed.function()  # the requeued job resumes the run
    assert result["runs"][key]["status"] == "done"
    assert json.loads((spec.run_dir(runs) / "metrics.json").read_text())["resumed_from"] > 0
    assert delayed.function() == {"runs": {key: {"status": "finished"}}}
