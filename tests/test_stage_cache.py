"""The stage cache: a run that takes its first stage from another model's run ends bit-identical
to one that trains it, and an entry is only taken by a run it was made for."""

from __future__ import annotations

import logging
from types import SimpleNamespace

import torch

from nfwm import stage_cache
from nfwm.config import from_dict
from nfwm.io import read_jsonl
from nfwm.models import build_model
from nfwm.training import fit

KWARGS = dict(latent_dim=4, hidden_dim=8, vae_frames_per_sequence=2, sharp_ratio=0.0)


def cfg(name: str):
    return from_dict(
        {
            "world": "ballistic",
            "seed": 3,
            "model": {"name": name, "kwargs": dict(KWARGS)},
            "data": {"n_train": 12, "n_test": 4, "seq_len": 8, "n_observed": 3},
            "train": {"steps": 6, "batch_size": 4, "checkpoint_every": 4, "log_every": 2, "threads": 1},
        }
    )


def data(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    return SimpleNamespace(frames=torch.rand(12, 8, 1, 16, 16, generator=g) * 0.2, motors=None)


def train(name: str, run_dir, cache, train_data=None, **kwargs):
    torch.manual_seed(3)
    model = build_model(name, frame_shape=(1, 16, 16), **{**KWARGS, **kwargs})
    out = fit(model, cfg(name), run_dir, train_data or data(), progress=False, stage_cache=cache)
    return model, out


def lines(run_dir) -> list[tuple]:
    return [(r["stage"], r["step"], r["global_step"], r["loss"]) for r in read_jsonl(run_dir / "metrics.jsonl")]


def same_weights(a, b) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def test_the_pixel_variant_takes_the_vae_stage_and_ends_as_if_it_had_trained_it(tmp_path):
    cache = tmp_path / "stages"
    train("vae_lstm", tmp_path / "latent", cache)
    assert [p.name.split("-")[0] for p in cache.iterdir()] == ["vae"]  # one entry, the first stage's
    shared, out = train("vae_lstm_pixel", tmp_path / "shared", cache)
    alone, alone_out = train("vae_lstm_pixel", tmp_path / "alone", None)
    assert out["stages"]["vae"]["shared"] == next(cache.iterdir()).name
    assert "shared" not in alone_out["stages"]["vae"]
    assert same_weights(shared, alone)
    assert lines(tmp_path / "shared") == lines(tmp_path / "alone")
    assert out["stages"]["lstm"]["final_loss"] == alone_out["stages"]["lstm"]["final_loss"]
    assert len(list(cache.iterdir())) == 1  # the run that took the entry wrote none
    # A finished run resumes from its own checkpoint, not from the entry.
    again, again_out = train("vae_lstm_pixel", tmp_path / "shared", cache)
    assert again_out["resumed"] and same_weights(again, alone)


def test_an_entry_is_taken_only_by_the_same_stage_data_and_code(tmp_path):
    cache = tmp_path / "stages"
    train("vae_lstm", tmp_path / "latent", cache)
    _, other_data = train("vae_lstm_pixel", tmp_path / "other_data", cache, train_data=data(seed=1))
    _, other_model = train("vae_lstm_pixel", tmp_path / "other_model", cache, hidden_dim=6)
    assert "shared" not in other_data["stages"]["vae"] and "shared" not in other_model["stages"]["vae"]
    assert len(list(cache.iterdir())) == 3  # each trained its own VAE and kept it
    model = build_model("vae_lstm", frame_shape=(1, 16, 16), **KWARGS)
    base = stage_cache.key(model, {"seed": 3}, "vae", data().frames, None, None, "cpu")
    assert stage_cache.key(model, {"seed": 3}, "lstm", data().frames, None, None, "cpu") is None
    assert stage_cache.key(build_model("neural_field"), {}, "field", data().frames, None, None, "cpu") is None
    assert base["source"] == stage_cache.source_fingerprint() and len(base["source"]) == 20
    pixel = build_model("vae_lstm_pixel", frame_shape=(1, 16, 16), **KWARGS)
    assert stage_cache.key(pixel, {"seed": 3}, "vae", data().frames, None, None, "cpu") == base
    assert stage_cache.key(model, {"seed": 4}, "vae", data().frames, None, None, "cpu") != base


def test_a_damaged_entry_is_ignored_and_the_stage_trained(tmp_path, caplog):
    cache = tmp_path / "stages"
    train("vae_lstm", tmp_path / "latent", cache)
    entry = next(cache.iterdir())
    entry.write_bytes(entry.read_bytes()[:-100])
    alone, _ = train("vae_lstm_pixel", tmp_path / "alone", None)
    with caplog.at_level(logging.WARNING, logger="nfwm.stage_cache"):
        model, out = train("vae_lstm_pixel", tmp_path / "shared", cache)
    assert "unusable" in caplog.text
    assert "shared" not in out["stages"]["vae"] and same_weights(model, alone)
    # The run that trained the stage wrote a good entry over the damaged one.
    again, out = train("vae_lstm_pixel", tmp_path / "again", cache)
    assert out["stages"]["vae"]["shared"] == entry.name and same_weights(again, alone)
