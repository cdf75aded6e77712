"""Tiny end-to-end runs of every `nfwm` command, and its handling of bad input."""

import json
import os
import subprocess
import sys

import pytest

from cli_argv import train_args
from nfwm.cli import main

TINY_PREDICTION = [
    "--set",
    "train.steps=6",
    "--set",
    "data.n_train=8",
    "--set",
    "data.n_test=4",
    "--set",
    "data.seq_len=10",
    "--set",
    "train.batch_size=4",
    "--set",
    "train.checkpoint_every=3",
    "--set",
    "train.horizon_ramp_steps=0",
    "--set",
    "train.warmup_steps=0",
    "--no-progress",
]


def nfwm(*args, env=None, timeout=600):
    """Run the real command line in a subprocess: exit code, stdout, stderr."""
    env = {**os.environ, "NFWM_CACHE": env or os.environ.get("NFWM_CACHE", ""), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [sys.executable, "-m", "nfwm", *args], capture_output=True, text=True, env=env, timeout=timeout
    )
    return proc.returncode, proc.stdout, proc.stderr


@pytest.fixture(autouse=True)
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("NFWM_CACHE", str(tmp_path / "cache"))


@pytest.mark.parametrize("world", ["ballistic", "puck", "arm"])
def test_preview_writes_gif(tmp_path, world):
    out = tmp_path / f"{world}.gif"
    assert main(["preview", world, "--out", str(out), "--episodes", "2", "--steps", "5"]) == 0
    import imageio.v3 as iio

    frames = iio.imread(out)
    assert frames.shape[0] == 5 and frames.ndim == 4


def test_preview_bad_suffix_is_one_line_error(tmp_path, capsys):
    assert main(["preview", "ballistic", "--out", str(tmp_path / "x.png"), "--steps", "3"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("nfwm: error:") and ".gif or .mp4" in err and "\n" not in err
    assert not (tmp_path / "x.png").exists()


def test_models_prints_every_model(capsys):
    assert main(["models"]) == 0
    out = capsys.readouterr().out
    for name in ("neural_field", "vae_lstm", "conv_lstm"):
        assert name in out


def test_train_prediction_tiny(tmp_path):
    runs = tmp_path / "runs"
    code, out, err = nfwm(
        *train_args(runs, world="ballistic", progress=True), *TINY_PREDICTION, env=str(tmp_path / "cache")
    )
    assert code == 0, err
    run = runs / "prediction" / "ballistic" / "neural_field" / "seed0"
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["n_test"] == 4 and len(metrics["mse_per_blind_step"]) == 7
    assert {"empty_frame", "last_observed"} <= set(metrics["references"])
    assert (run / "rollouts.npz").exists() and (run / "config.toml").exists()
    assert "[train]" in out, "the resolved config is printed at the start"
    # A second call finds the run finished and does not train again.
    mtime = (run / "metrics.json").stat().st_mtime_ns
    code, out, err = nfwm(
        *train_args(runs, world="ballistic", progress=True), *TINY_PREDICTION, env=str(tmp_path / "cache")
    )
    assert code == 0 and (run / "metrics.json").stat().st_mtime_ns == mtime


@pytest.mark.parametrize("model", ["vae_lstm", "vae_lstm_pixel", "conv_lstm"])
def test_train_prediction_tiny_baselines(tmp_path, model):
    """The paper's VAE-LSTM (latent LSTM stage), its pixel-loss variant and the ConvLSTM, tiny, through the CLI."""
    runs = tmp_path / "runs"
    code, out, err = nfwm(*train_args(runs, world="ballistic", model=model, progress=True), *TINY_PREDICTION)
    assert code == 0, err
    run = runs / "prediction" / "ballistic" / model / "seed0"
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["model"] == model and len(metrics["mse_per_blind_step"]) == 7
    assert f'name = "{model}"' in (run / "config.toml").read_text()
    if model.startswith("vae_lstm"):
        assert set(metrics["train"]["stages"]) == {"vae", "lstm"}
        logged = {
            k
            for line in (run / "world_model" / "metrics.jsonl").read_text().splitlines()
            for k in json.loads(line)
            if json.loads(line)["stage"] == "lstm"
        }
        assert ("latent_mse" in logged) == (model == "vae_lstm") and ("blind_mse" in logged) == (model != "vae_lstm")
        rec = metrics["vae_reconstruction"]
        assert rec["ratio"] == pytest.approx(rec["mse"] / rec["empty_frame_mse"]) and rec["empty_frame_mse"] > 0
    else:
        assert "vae_reconstruction" not in metrics


@pytest.mark.parametrize("model", ["conv_lstm", "vae_lstm"])
def test_train_catching_tiny_baselines(tmp_path, model):
    """A whole catching run (world model, catch predictor, policy, deployment) of each baseline, tiny."""
    import tomli_w

    from catching_tiny import tiny_preset

    preset = tiny_preset()
    preset["catching"]["conv_lstm"] = {"model": {"kwargs": {"hidden_channels": 4}}}
    preset["catching"]["vae_lstm"] = {"model": {"kwargs": {"hidden_dim": 16}}}
    path = tmp_path / "tiny.toml"
    path.write_text(tomli_w.dumps(preset))
    runs = tmp_path / "runs"
    code, out, err = nfwm(*train_args(runs, preset=path, experiment="catching", model=model))
    assert code == 0, err
    metrics = json.loads((runs / "catching" / "arm" / model / "seed0" / "metrics.json").read_text())
    assert metrics["model"] == model and 0.0 <= metrics["catch_rate"] <= 1.0 and metrics["n_episodes"] == 6
    assert (
        metrics["world_model"]["test_blind_mse"] > 0
        and metrics["catch_predictor"]["reads"] == "world-model reconstructions"
    )


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--set", "train.lrr=1"], "train.lrr"),
        (["--set", "train.lr=fast"], "train.lr"),
        (["--set", "train.steps=-5"], "train.steps"),
        (["--set", "data.n_observed=80"], "n_observed"),
        (["--preset", "nonexistent"], "nonexistent"),
    ],
)
def test_train_bad_config_is_one_line_exit_2_nothing_written(tmp_path, args, needle):
    runs = tmp_path / "runs"
    code, out, err = nfwm("train", "--runs", str(runs), *args)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("nfwm: error:") and needle in lines[0]
    assert "Traceback" not in err
    assert not runs.exists()


def test_unknown_command_exits_2():
    code, _, err = nfwm("frobnicate")
    assert code == 2 and "invalid choice" in err


@pytest.mark.parametrize("name, n_frames", [("ballistic", 49), ("arm", 23)])
def test_animate_pretrained(tmp_path, name, n_frames):
    out = tmp_path / "field.gif"
    assert main(["animate", "--pretrained", name, "--out", str(out)]) == 0
    import imageio.v3 as iio

    frames = iio.imread(out)
    assert frames.ndim == 4 and frames.shape[0] >= n_frames  # one picture per predicted frame


def test_report_on_empty_runs_dir_names_the_gaps(tmp_path, capsys):
    runs = tmp_path / "runs"
    runs.mkdir()
    code = main(["report", str(runs)])
    err = capsys.readouterr().err
    if code == 0:
        macros = (runs / "report" / "results_macros.tex").read_text()
        assert "MISSING" in macros and "\\textbf{??}" in macros
    else:
        assert code == 2 and err.strip().startswith("nfwm: error:")
