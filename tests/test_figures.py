"""Every figure writes a non-empty PDF and PNG from synthetic runs; missing runs skip a figure
with a note instead of drawing anything."""

from __future__ import annotations

import numpy as np
import pytest

from nfwm.analysis import figures
from test_report import build_runs

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    return build_runs(tmp_path_factory.mktemp("runs"), conv_lstm=True)


def assert_written(paths, name):
    assert [p.name for p in paths] == [f"{name}.pdf", f"{name}.png"]
    pdf, png = (p.read_bytes() for p in paths)
    assert pdf.startswith(b"%PDF") and len(pdf) > 1000
    assert png.startswith(PNG) and len(png) > 1000


@pytest.mark.parametrize("name", list(figures.FIGURES))
def test_each_figure_writes_a_pdf_and_a_png(runs, tmp_path, name):
    notes = []
    assert_written(figures.FIGURES[name](runs, tmp_path, notes=notes), name)
    assert notes == []  # every model it wants has runs


def test_a_figure_with_some_models_missing_is_drawn_with_a_note(tmp_path):
    root = build_runs(tmp_path / "runs", skip=("prediction/ballistic/vae_lstm",))
    notes = []
    assert_written(figures.fig_trajectories(root, tmp_path / "out", notes=notes), "fig2_trajectories")
    assert notes == ["fig2_trajectories: drawn without VAE-LSTM (no finished runs with the files it needs)"]


def test_write_figures_skips_what_has_no_runs(tmp_path, capsys):
    (tmp_path / "runs").mkdir()
    notes = []
    assert figures.write_figures(tmp_path / "runs", tmp_path / "out", notes=notes) == []
    assert len(notes) >= len(figures.FIGURES)
    for name in figures.FIGURES:
        assert any(n.startswith(f"{name} skipped:") for n in notes), name
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())
    assert "skipped" in capsys.readouterr().err


def test_write_figures_writes_all_from_a_complete_runs_dir(runs, tmp_path):
    paths = figures.write_figures(runs, tmp_path)
    assert sorted(p.name for p in paths) == sorted(f"{n}.{e}" for n in figures.FIGURES for e in ("pdf", "png"))


def test_performance_profile_draws_the_fraction_of_runs_above_each_tau(tmp_path, monkeypatch):
    root = build_runs(tmp_path / "runs", skip=("catching/arm/vae_lstm",))
    drawn = {}

    def keep(fig, out_dir, name):
        drawn[name] = fig
        return []

    monkeypatch.setattr(figures, "save", keep)
    notes = []
    figures.fig_performance_profile(root, tmp_path / "out", notes=notes, n_boot=200)
    assert notes == ["performance_profile: drawn without VAE-LSTM (no finished runs with the files it needs)"]
    ax = drawn["performance_profile"].axes[0]
    lines = {line.get_label(): line.get_data() for line in ax.get_lines()}
    assert set(lines) == {"neural field (n=3)", "physics baseline (n=3)"}
    tau, frac = (np.asarray(v) for v in lines["neural field (n=3)"])  # catch rates 0.80, 0.85, 0.90
    at = {t: frac[np.isclose(tau, t)].item() for t in (0.5, 0.82, 0.87, 0.95)}
    assert at == {0.5: 1.0, 0.82: pytest.approx(2 / 3), 0.87: pytest.approx(1 / 3), 0.95: 0.0}
    assert len(ax.collections) == 2  # a bootstrap band per model


def test_loss_curve_of_a_latent_lstm_stage_is_its_held_out_pixel_mse(tmp_path):
    """The VAE-LSTM's LSTM stage trains on next latents: Fig. 5 draws that stage's held-out
    evaluations; a model whose last stage logs the pixel loss is drawn from it."""
    from nfwm.io import atomic_write_jsonl

    rows = [
        {"stage": "vae", "stage_index": 0, "step": 10, "loss": 1.0, "eval": {"test_blind_mse": 9.0}},
        {"stage": "lstm", "stage_index": 1, "step": 10, "loss": 0.5, "latent_mse": 0.5},
        {
            "stage": "lstm",
            "stage_index": 1,
            "step": 20,
            "loss": 0.4,
            "latent_mse": 0.4,
            "eval": {"test_blind_mse": 3e-3},
        },
    ]
    atomic_write_jsonl(tmp_path / "latent" / "world_model" / "metrics.jsonl", rows)
    steps, values, held_out = figures.training_curve(tmp_path / "latent")
    assert steps.tolist() == [20] and values.tolist() == [3e-3] and held_out
    pixel = [{"stage": "field", "stage_index": 0, "step": s, "loss": 0.1, "blind_mse": 0.1 / s} for s in (10, 20)]
    atomic_write_jsonl(tmp_path / "pixel" / "world_model" / "metrics.jsonl", pixel)
    steps, values, held_out = figures.training_curve(tmp_path / "pixel")
    assert steps.tolist() == [10, 20] and values.tolist() == [0.01, 0.005] and not held_out


def test_common_steps_and_references():
    steps, vals = figures.curves_on_common_steps(
        [(np.array([1, 2, 3]), np.array([1.0, 2.0, 3.0])), (np.array([2, 3]), np.array([20.0, 30.0]))]
    )
    assert steps.tolist() == [2, 3] and vals.tolist() == [[2.0, 3.0], [20.0, 30.0]]
    frames = np.zeros((1, 4, 2, 2))
    frames[0, 1:, 0, 0] = 1.0  # a pixel lit from step 1 on; n_observed = 2
    frames[0, 3] = 0.0
    refs = figures.per_step_references(frames, 2)
    assert refs["empty frame"].tolist() == [0.25, 0.0] and refs["last observed"].tolist() == [0.0, 0.25]


# --------------------------------------------------------------------------- animation

import argparse  # noqa: E402
import shutil  # noqa: E402

import imageio.v3 as iio  # noqa: E402
import torch  # noqa: E402

from nfwm import animate  # noqa: E402
from nfwm.config import from_dict, save_config  # noqa: E402
from nfwm.data import generate  # noqa: E402
from nfwm.io import NfwmError  # noqa: E402
from nfwm.models import build_model  # noqa: E402
from nfwm.runs import run_dir_for  # noqa: E402
from nfwm.training import fit  # noqa: E402
from nfwm.worlds import make_world  # noqa: E402

SEQ_LEN = 6


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    """A run directory holding a neural field trained for 2 steps: config.toml and world_model/checkpoint.pt."""
    run = tmp_path_factory.mktemp("run")
    cfg = from_dict(
        {
            "experiment": "prediction",
            "world": "ballistic",
            "seed": 0,
            "model": {"name": "neural_field", "kwargs": {"channels": 4}},
            "data": {"n_train": 4, "n_test": 2, "seq_len": SEQ_LEN, "n_observed": 3},
            "train": {"steps": 2, "batch_size": 2, "device": "cpu", "checkpoint_every": 0, "log_every": 1},
        }
    )
    world = make_world("ballistic")
    torch.manual_seed(0)
    model = build_model("neural_field", frame_shape=world.frame_shape, motor_dim=0, channels=4)
    fit(model, cfg, run / "world_model", generate(world, 4, SEQ_LEN, 0), progress=False)
    save_config(cfg, run / "config.toml")
    return run


def read_gif(path):
    frames = iio.imread(path, index=None)  # (n, H, W, 3 or 4)
    return frames[..., :3].astype(int)


def bar_colour(frame, scale):
    return frame[14 + scale * animate.BAR_PX // 2, 1]  # under the 14 px label strip, in the phase bar


def test_animate_a_model_object_shows_channels_prediction_and_truth(tmp_path):
    torch.manual_seed(0)
    model = build_model("neural_field", frame_shape=(1, 12, 12), motor_dim=0, channels=4)
    frames = generate(make_world("ballistic"), 1, SEQ_LEN, 0).frames[:, :, :, 10:22, 10:22].contiguous()
    path = animate.animate_model(model, frames, None, 3, tmp_path / "a.gif", scale=2)
    gif = read_gif(path)
    assert gif.shape[0] == SEQ_LEN - 1  # one picture per prediction
    # A 2 x 2 grid of 12 px channels (25 px with the gap) beside prediction over truth (12 + 2 + 12 px),
    # upscaled 2x, under the phase bar and the 14 px label strip.
    assert gif.shape[1:3] == (14 + 2 * animate.BAR_PX + 2 * 26, 2 * (25 + 3 + 12))
    assert np.abs(bar_colour(gif[0], 2) - animate.OBSERVED_COLOUR).max() < 40
    assert np.abs(bar_colour(gif[-1], 2) - animate.BLIND_COLOUR).max() < 40


def test_animate_command_on_a_trained_checkpoint(trained_run, tmp_path, capsys):
    parser = argparse.ArgumentParser()
    animate.add_arguments(parser)
    out = tmp_path / "run.gif"
    assert animate.main(parser.parse_args([str(trained_run), "--out", str(out)])) == 0
    gif = read_gif(out)
    assert gif.shape[0] == SEQ_LEN - 1 and gif.std() > 0
    assert "wrote" in capsys.readouterr().out


def test_pretrained_is_loaded_from_package_data_or_refused_clearly(trained_run, tmp_path, monkeypatch):
    package = tmp_path / "nfwm"
    monkeypatch.setattr(animate.resources, "files", lambda name: package)
    with pytest.raises(NfwmError, match="no pretrained checkpoint 'ballistic' is shipped"):
        animate.pretrained_path("ballistic")
    with pytest.raises(NfwmError, match="unknown pretrained model"):
        animate.pretrained_path("puck")
    (package / "pretrained").mkdir(parents=True)
    shutil.copy(trained_run / "world_model" / "checkpoint.pt", package / "pretrained" / "ballistic.pt")
    parser = argparse.ArgumentParser()
    animate.add_arguments(parser)
    out = tmp_path / "pre.gif"
    assert animate.main(parser.parse_args(["--pretrained", "ballistic", "--out", str(out)])) == 0
    assert read_gif(out).shape[0] == SEQ_LEN - 1


def test_animate_stored_rollouts_with_motor_channels(runs, tmp_path):
    run = run_dir_for(runs, "catching", "arm", "neural_field", 0)
    path = animate.animate_run(run, tmp_path / "r.gif", source="rollouts")
    gif = read_gif(path)
    assert gif.shape[0] == 7  # T - 1 predictions of the stored sequence
    with pytest.raises(NfwmError, match="neither a world model checkpoint nor rollouts.npz"):
        animate.animate_run(tmp_path, tmp_path / "x.gif")
    with pytest.raises(NfwmError, match=r"\.gif or \.mp4"):
        animate.animate_run(runs / "catching" / "arm" / "neural_field" / "seed0", tmp_path / "x.avi", source="rollouts")


def test_regenerated_test_sequence_is_the_runs_own(tmp_path, monkeypatch):
    from nfwm.data import TEST_SEED, dataset

    monkeypatch.setenv("NFWM_CACHE", str(tmp_path))
    cfg = from_dict(
        {
            "experiment": "catching",
            "world": "arm",
            "model": {"name": "neural_field"},
            "data": {"n_train": 4, "n_test": 3, "seq_len": 5, "n_observed": 3},
            "train": {"batch_size": 2},
        }
    )
    frames, motors, n_obs = animate.test_sequence(cfg, 2)
    _, test = dataset("arm", 3, 5, TEST_SEED)  # what catching.run evaluates on
    assert torch.equal(frames[0], test.frames[2]) and torch.equal(motors[0], test.motors[2]) and n_obs == 3
    with pytest.raises(NfwmError, match="out of range"):
        animate.test_sequence(cfg, 3)
