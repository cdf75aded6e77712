"""Tiny end-to-end runs of every `nfwm` command, and its handling of bad input."""

import json
import os
import subprocess
import sys

import numpy as np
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
    assert "nfwm: note" not in err
    # Asked with another config, the finished run is kept as it is, with a note naming the key;
    # a setting that changes no result (the thread count) gets none.
    code, out, err = nfwm(
        *train_args(runs, world="ballistic", progress=True),
        *TINY_PREDICTION,
        "--set",
        "train.lr=1e-4",
        "--set",
        "train.threads=1",
        env=str(tmp_path / "cache"),
    )
    note = [line for line in err.splitlines() if line.startswith("nfwm: note:")]
    assert code == 0 and (run / "metrics.json").stat().st_mtime_ns == mtime
    assert len(note) == 1 and "differs in: train.lr)" in note[0] and "delete its metrics.json" in note[0]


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


# ---------------------------------------------------------------------------
# A first session: --version, a quick --help, labelled previews, small step counts, make.


def test_version_prints_the_package_version():
    from nfwm import __version__

    code, out, err = nfwm("--version")
    assert code == 0 and out.strip() == f"nfwm {__version__}"


def test_the_parser_imports_neither_torch_nor_scipy():
    code = "import sys, nfwm.cli; nfwm.cli.build_parser(); print('torch' in sys.modules, 'scipy' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "False"]
    probe = (
        "import sys, runpy; sys.argv = ['nfwm', *sys.argv[1:]]\n"
        "try:\n    runpy.run_module('nfwm', run_name='__main__')\n"
        "except SystemExit as exc:\n    print(exc.code, 'torch' in sys.modules, 'scipy' in sys.modules)"
    )
    for args in (["--help"], ["train", "--help"], ["report", "--help"], ["--version"]):
        out = subprocess.run([sys.executable, "-c", probe, *args], capture_output=True, text=True).stdout
        assert out.split()[-3:] == ["0", "False", "False"], (args, out)


def test_the_light_argument_module_agrees_with_the_heavy_ones():
    from nfwm import animate, cli_args
    from nfwm.analysis import experiments
    from nfwm.experiments import WORLDS
    from nfwm.worlds import WORLD_NAMES

    assert cli_args.WORLD_NAMES == WORLD_NAMES and set(WORLD_NAMES) == {w for ws in WORLDS.values() for w in ws}
    assert cli_args.PRETRAINED == animate.PRETRAINED and cli_args.N_BOOT == experiments.N_BOOT


def test_help_lists_every_command():
    code, out, _ = nfwm("--help")
    assert code == 0
    for command in ("preview", "models", "train", "report", "reproduce", "animate"):
        assert command in out


def test_tensorboard_and_device_are_forwarded_as_overrides(tmp_path, monkeypatch):
    import nfwm.config
    from nfwm.io import NfwmError

    seen = {}

    def resolve(preset, experiment, world, model, seed, overrides, notes=None):
        seen["overrides"] = list(overrides)
        raise NfwmError("stop")

    monkeypatch.setattr(nfwm.config, "resolve", resolve)
    assert main(["train", "--runs", str(tmp_path / "runs"), "--tensorboard", "--device", "cpu"]) == 2
    assert seen["overrides"][-2:] == ["train.device=cpu", "train.tensorboard=true"]
    main(["train", "--runs", str(tmp_path / "runs")])
    assert seen["overrides"] == []


def test_preview_frames_are_labelled():
    from nfwm import viz

    img = np.zeros((20, 120, 3), np.uint8)
    labelled = viz.label(img, "ballistic  episode 0  step 3")
    assert labelled.shape == (20 + viz.LABEL_HEIGHT, 120, 3)
    strip = labelled[: viz.LABEL_HEIGHT]
    assert (strip > 200).any(), "the text is drawn in light pixels"
    assert (labelled[viz.LABEL_HEIGHT :] == img).all()
    assert not (viz.label(img, "")[: viz.LABEL_HEIGHT] > 200).any()


def test_preview_gif_has_a_label_row_per_episode(tmp_path):
    import imageio.v3 as iio

    from nfwm import viz

    out = tmp_path / "ballistic.gif"
    assert main(["preview", "ballistic", "--out", str(out), "--episodes", "2", "--steps", "3", "--scale", "2"]) == 0
    frames = iio.imread(out)
    # Each episode's row: a label strip, then 32 x 2 pixels of frame and masks; rows 2 pixels apart.
    assert frames.shape[1] == 2 * (viz.LABEL_HEIGHT + 64) + 2
    assert (frames[0, : viz.LABEL_HEIGHT] > 200).any()


def test_one_kind_of_object_has_one_colour_in_every_world():
    from nfwm import viz
    from nfwm.worlds import make_world

    colours = {}
    for name in ("ballistic", "puck", "arm"):
        world = make_world(name)
        k = len(world.object_names)
        for i, kind in enumerate(world.object_names):
            masks = np.zeros((k, 4, 4), bool)
            masks[i, 1, 1] = True
            colours.setdefault(kind, set()).add(tuple(viz.mask_image(masks, world.object_names)[1, 1]))
    assert set(colours) == {"ball", "puck", "arm"}
    assert all(len(c) == 1 for c in colours.values()), colours  # the ball of ballistic and of arm alike
    assert len({next(iter(c)) for c in colours.values()}) == 3


def test_train_with_fewer_steps_than_the_curriculum_scales_it(tmp_path):
    runs = tmp_path / "runs"
    sets = ["train.steps=4", "data.n_train=8", "data.n_test=4", "data.seq_len=10", "train.batch_size=4"]
    code, out, err = nfwm(*train_args(runs, world="ballistic", sets=sets), env=str(tmp_path / "cache"))
    assert code == 0, err
    notes = [line for line in err.splitlines() if line.startswith("nfwm: note:")]
    assert len(notes) == 1 and "train.warmup_steps 20 -> 0" in notes[0], err
    saved = (runs / "prediction" / "ballistic" / "neural_field" / "seed0" / "config.toml").read_text()
    assert "warmup_steps = 0" in saved and "horizon_ramp_steps = 2" in saved


def test_make_passes_the_torch_index_to_pip():
    import shutil
    from pathlib import Path

    if shutil.which("make") is None:
        pytest.skip("no make")
    root = Path(__file__).resolve().parents[1]

    def torch_line(*args):
        out = subprocess.run(["make", "-n", "-B", "-C", str(root), "venv", *args], capture_output=True, text=True)
        return [ln for ln in out.stdout.splitlines() if "pip install" in ln and "torch==" in ln][-1]

    index = "https://download.pytorch.org/whl/cpu"
    assert torch_line(f"TORCH_INDEX={index}").rstrip().endswith(f"--index-url {index}")
    assert "--index-url" not in torch_line()
