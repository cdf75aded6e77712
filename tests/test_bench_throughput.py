"""bench/throughput.py, tiny: the field's analytic FLOP count agrees with torch's flop counter,
and the other training steps (--jobs) are timed against the same matmul reference.

The steps run in the precision the presets train in on this CPU (`train.precision = "auto"`):
bfloat16 (--amp) with AMX tiles, float32 without, where oneDNN emulates bfloat16: on a 2-core AMD
EPYC a ballistic step took 16.3 s in bfloat16 against 1.14 s in float32 (`bench/precision.py`),
and this test ran past its 600 s with --amp."""

from __future__ import annotations

from bench_run import run_bench
from nfwm.precision import cpu_has_amx


def test_throughput_counts_the_fields_flops_and_times_the_other_steps():
    args = ["--configs", "ballistic", "--threads", "1", "--repeat", "1", "--no-layouts"]
    args += ["--jobs", "catch_predictor", "policy/physics"] + (["--amp"] if cpu_has_amx() else [])
    out = run_bench("throughput.py", *args)
    (field,) = out["results"]
    # The formulas of the docstring against what torch counts in one eager step.
    assert abs(field["gflop_per_step_counted"] / field["gflop_per_step"] - 1) < 0.02, field
    assert field["runs"][0]["ratio_to_matmul"] > 0
    rows = out["other_steps"]
    assert [(r["job"], r["stage"]) for r in rows] == [("catch_predictor", "catch"), ("policy/physics", "policy")]
    for r in rows:
        assert r["seconds_per_step"] > 0 and r["gflop_per_step_counted"] > 0
        # The three are rounded apart (to 0.001, 0.01 and 0.1): they agree to what the roundings allow.
        ratio, gflops, ref = r["ratio_to_matmul"], r["gflops"], r["matmul_reference_gflops"]
        assert abs(ratio - gflops / ref) <= 5e-4 + 1.01 * (gflops / ref) * (0.005 / gflops + 0.05 / ref), r
