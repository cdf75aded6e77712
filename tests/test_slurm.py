"""The Slurm executor on a real single-node Slurm cluster started on this host.

`.ci/slurm_setup.sh` installs Slurm and munge if needed (apt-get, root), writes a config
for this host and starts the daemons. Where that is not possible the test is skipped
with the script's reason. Two sweeps go through the Slurm executor: one with
the fake `nfwm train` of test_sweep.py, where one job is preempted (the signal Slurm
sends before a time limit or a preemption), checkpoints, is requeued and resumes; one
with the real `nfwm train` on a tiny config of four runs, followed by the report.
"""

import json
import os
import subprocess
import time
from pathlib import Path

import pytest

from cli_argv import NFWM, reproduce_args
from nfwm.io import read_jsonl
from nfwm.runs import run_dir_for
from test_sweep import PRESET, calls_of, cli_command, write_fake_train

pytestmark = [pytest.mark.slurm, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def slurm_env():
    """The environment that reaches the test cluster; stops the daemons after if it started them."""
    pytest.importorskip("submitit")
    try:
        out = subprocess.run(
            ["bash", str(ROOT / ".ci" / "slurm_setup.sh")], capture_output=True, text=True, timeout=900
        )
    except (OSError, subprocess.TimeoutExpired) as exc:
        pytest.skip(f"cannot start Slurm: {exc}")
    if out.returncode != 0:
        reason = (out.stderr.strip().splitlines() or [f"slurm_setup.sh exited {out.returncode}"])[-1]
        print(reason)
        pytest.skip(reason)
    conf = [line.split("=", 1)[1] for line in out.stdout.splitlines() if line.startswith("SLURM_CONF=")][-1]
    yield {**os.environ, "SLURM_CONF": conf}
    if "already running" not in out.stdout:
        subprocess.run(["bash", str(ROOT / ".ci" / "slurm_setup.sh"), "--stop"], capture_output=True, timeout=60)


def test_slurm_sweep_finishes_both_runs_and_resumes_a_preempted_one(tmp_path, slurm_env):
    slow = "prediction/ballistic/neural_field/seed1"
    preset = tmp_path / "preset.toml"
    preset.write_text(PRESET.format(seeds=2).replace('"neural_field", "vae_lstm"', '"neural_field"'))
    calls = tmp_path / "calls.jsonl"
    s = {
        "preset": preset,
        "runs": tmp_path / "runs",
        "train_cmd": write_fake_train(tmp_path),
        "overrides": [
            f'extra.fake_calls="{calls}"',
            f'extra.fake_slow="{slow}"',
            "extra.fake_steps=6",
            "extra.fake_step_s=0.25",
        ],
    }
    cmd = cli_command(s, "--executor", "slurm", "--time-min", "5", "--cpus", "1", "--mem-gb", "1")
    driver = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=slurm_env, cwd=tmp_path
    )
    log = s["runs"] / "sweep.jsonl"
    job = None
    try:
        # Wait until the slow run trains, then preempt its job the way Slurm does.
        deadline = time.time() + 90
        while time.time() < deadline and driver.poll() is None:
            starts = [r for r in read_jsonl(log) if r["event"] == "start" and r["run"] == slow]
            if starts and calls_of(calls):
                job = starts[0]["slurm_job"]
                break
            time.sleep(0.2)
        assert job, driver.communicate(timeout=10)[0] if driver.poll() is not None else "the slow run never started"
        time.sleep(1.0)
        subprocess.run(["scancel", "--signal=USR2", job], check=True, env=slurm_env)

        # Slurm holds the requeued job for AuthInfo=cred_expire (10 s in the test cluster), then it resumes.
        out = driver.communicate(timeout=120)[0]
    finally:
        if driver.poll() is None:
            driver.kill()
        if job:  # nothing of this test left in the queue
            subprocess.run(["scancel", job.split("_")[0]], capture_output=True, env=slurm_env)
    print(out)
    assert driver.returncode == 0, out
    assert "submitted 2 job(s) as Slurm job array" in out

    runs = s["runs"]
    for seed in (0, 1):
        key = f"prediction/ballistic/neural_field/seed{seed}"
        metrics = json.loads((runs / key / "metrics.json").read_text())
        assert metrics["run"] == key
        assert "step" in (runs / key / "train.log").read_text()
    assert json.loads((runs / slow / "metrics.json").read_text())["resumed_from"] > 0
    trained = [c["run"] for c in calls_of(calls)]
    assert sorted(trained) == sorted(["prediction/ballistic/neural_field/seed0", slow, slow])

    records = read_jsonl(log)
    slow_ends = [r for r in records if r["event"] == "end" and r["run"] == slow]
    assert [r["status"] for r in slow_ends] == ["requeued", "done"]
    assert [r["restart"] for r in slow_ends] == [0, 1]
    assert all(r["slurm_job"] == job for r in slow_ends)
    assert records[-1]["event"] == "sweep_end" and records[-1]["returncode"] == 0


REAL_PRESET = """
[sweep]
experiments = ["prediction"]
prediction_worlds = ["ballistic"]
prediction_models = ["neural_field", "vae_lstm"]
seeds = 2

[prediction.data]
n_train = 16
n_test = 8
seq_len = 20

[prediction.train]
steps = 4
batch_size = 4
checkpoint_every = 2

[catching]
"""


def test_slurm_sweep_with_the_real_train_command_then_the_report(tmp_path, slurm_env):
    preset = tmp_path / "tiny.toml"
    preset.write_text(REAL_PRESET)
    runs = tmp_path / "runs"
    cmd = NFWM + reproduce_args(preset, runs, "--executor", "slurm", "--time-min", "10", "--cpus", "1")
    out = subprocess.run(cmd, capture_output=True, text=True, env=slurm_env, cwd=tmp_path, timeout=150)
    assert out.returncode == 0, out.stdout + out.stderr
    for model in ("neural_field", "vae_lstm"):
        for seed in (0, 1):
            run_dir = run_dir_for(runs, "prediction", "ballistic", model, seed)
            metrics = json.loads((run_dir / "metrics.json").read_text())
            assert metrics["model"] == model and metrics["experiment"] == "prediction" and metrics["seed"] == seed
            assert (run_dir / "rollouts.npz").stat().st_size > 0
        assert "finished" in (runs / "prediction" / "ballistic" / model / "seed0" / "train.log").read_text()
    ends = [r for r in read_jsonl(runs / "sweep.jsonl") if r["event"] == "end"]
    assert len(ends) == 4 and {r["status"] for r in ends} == {"done"} and all(r["slurm_job"] for r in ends)
    assert len({r["slurm_job"] for r in ends}) == 4  # one Slurm job per run
    assert "submitted 4 job(s)" in out.stdout
    report = runs / "report" / "report.md"
    assert report.exists() and f"report: {report}" in out.stdout
