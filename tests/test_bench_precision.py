"""bench/precision.py runs every kind of job it times, tiny: the bfloat16 paths of a world model,
the catch predictor and a policy through the physics simulator, side by side with float32."""

from __future__ import annotations

import pytest

from bench_run import BENCH, run_bench

JOBS = ["catching/vae_lstm", "catch_predictor", "policy/physics", "policy/vae_lstm"]  # the cheap ones


def test_precision_benchmark_times_each_job_in_both_precisions():
    out = run_bench("precision.py", "--jobs", *JOBS, "--repeat", "1")
    rows = out["results"]
    assert [(r["job"], r["stage"]) for r in rows] == [
        ("catching/vae_lstm", "vae"),
        ("catching/vae_lstm", "lstm"),
        ("catch_predictor", "catch"),
        ("policy/physics", "policy"),
        ("policy/vae_lstm", "policy"),
    ]
    for r in rows:
        assert r["float32_s"] > 0 and r["bfloat16_s"] > 0 and r["speedup"] > 0
        # Same weights, same batch: the two first losses agree to bfloat16's rounding.
        assert r["first_loss_rel_diff"] < 5e-2, r
    assert isinstance(out["cpu_has_amx"], bool)


def test_precision_benchmark_times_float32_alone_when_asked():
    """--precisions float32: the steps of a CPU without AMX, with no emulated bfloat16 beside them."""
    out = run_bench("precision.py", "--jobs", "catch_predictor", "--repeat", "1", "--precisions", "float32")
    assert out["precisions"] == ["float32"]
    (row,) = out["results"]
    assert row["float32_s"] > 0 and row["first_loss"] > 0
    assert "bfloat16_s" not in row and "speedup" not in row


def test_precision_benchmark_compares_the_filter_layouts_when_asked():
    """--filter-layouts: each stage with the code's channels-last filters beside NCHW ones."""
    out = run_bench(
        "precision.py",
        "--jobs",
        "catching/vae_lstm",
        "catch_predictor",
        "--repeat",
        "1",
        "--precisions",
        "float32",
        "--filter-layouts",
    )
    assert out["filter_layouts"] is True
    assert [(r["job"], r["stage"]) for r in out["results"]] == [
        ("catching/vae_lstm", "vae"),
        ("catching/vae_lstm", "lstm"),
        ("catch_predictor", "catch"),
    ]
    for r in out["results"]:
        assert r["precision"] == "float32"
        assert r["filters_channels_last_s"] > 0 and r["filters_contiguous_s"] > 0
        # The ratio is of the unrounded times; the seconds are printed to 4 decimals (as in
        # test_bench_physics_compile, the ratio of the printed seconds agrees to 1%).
        ratio = r["filters_contiguous_s"] / r["filters_channels_last_s"]
        assert r["speedup_of_channels_last"] == pytest.approx(ratio, rel=0.01)


def test_contiguous_filters_copy_is_nchw_and_leaves_the_model_as_built(monkeypatch):
    import importlib

    import torch

    from nfwm.models.catch_predictor import FrameEncoder

    monkeypatch.syspath_prepend(str(BENCH))
    with_contiguous_filters = importlib.import_module("precision").with_contiguous_filters

    encoder = FrameEncoder((1, 23, 60), channels=[8, 16], feature_dim=32)
    copy = with_contiguous_filters(encoder)
    convs = [m for m in encoder.modules() if isinstance(m, torch.nn.Conv2d)]
    copied = [m for m in copy.modules() if isinstance(m, torch.nn.Conv2d)]
    # The first layer's filters (1 input channel) are both layouts at once; the second is channels-last.
    assert not convs[1].weight.is_contiguous() and convs[1].weight.is_contiguous(memory_format=torch.channels_last)
    assert all(m.weight.is_contiguous() for m in copied)
    x = torch.rand(4, 1, 23, 60)
    torch.testing.assert_close(copy(x), encoder(x), rtol=1e-5, atol=1e-6)


def test_replay_benchmark_times_each_world_model_in_both_precisions():
    rows = run_bench("replay_precision.py", "--episodes", "4", "--repeat", "1")["results"]
    assert [r["model"] for r in rows] == ["neural_field", "vae_lstm", "conv_lstm"]
    for r in rows:
        assert r["episodes_replayed"] == 10  # 4 exploratory, 4 re-drawn balls, 2 ball removed
        assert r["float32_s"] > 0 and r["bfloat16_s"] > 0
        assert r["rel_mse_diff"] < 1e-2, r  # the same replay to bfloat16's rounding


@pytest.mark.parametrize("simulator", ["physics", "vae_lstm"])
def test_policy_jobs_time_the_policy_the_quick_preset_trains(monkeypatch, simulator):
    """The policy jobs build their trainer with the policy stage's own `policy_trainer`, from the
    settings of that simulator's runs: the leaky frame-skip policy, the smoothness term (the world
    models' 10, the physics baseline's 0), the stage's gradient clip."""
    import importlib

    import torch

    from nfwm.config import resolve
    from nfwm.experiments import catching

    monkeypatch.syspath_prepend(str(BENCH))
    build_job = importlib.import_module("precision").build_job
    trainer, (frames, states, n_observed), clip = build_job(f"policy/{simulator}", torch.device("cpu"))
    ps = catching.settings(resolve("quick", "catching", "arm", simulator)).policy
    assert trainer.policy.hparams["frame_skip"] is True and ps.frame_skip
    assert trainer.smoothness_reg == ps.smoothness_reg == (0.0 if simulator == "physics" else 10.0)
    assert clip == ps.grad_clip and frames.shape[0] == states.shape[0] == ps.batch_size
    assert (trainer.scorer == "catch_predictor") == (simulator != "physics")
