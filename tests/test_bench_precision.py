"""bench/precision.py runs every kind of job it times, tiny: the bfloat16 paths of a world model,
the catch predictor and a policy through the physics simulator, side by side with float32."""

from __future__ import annotations

from bench_run import run_bench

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


def test_replay_benchmark_times_each_world_model_in_both_precisions():
    rows = run_bench("replay_precision.py", "--episodes", "4", "--repeat", "1")["results"]
    assert [r["model"] for r in rows] == ["neural_field", "vae_lstm", "conv_lstm"]
    for r in rows:
        assert r["episodes_replayed"] == 10  # 4 exploratory, 4 re-drawn balls, 2 ball removed
        assert r["float32_s"] > 0 and r["bfloat16_s"] > 0
        assert r["rel_mse_diff"] < 1e-2, r  # the same replay to bfloat16's rounding
