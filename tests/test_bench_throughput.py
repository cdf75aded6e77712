"""bench/throughput.py, tiny: the field's analytic FLOP count agrees with torch's flop counter,
and the other training steps (--jobs) are timed against the same matmul reference."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_throughput_counts_the_fields_flops_and_times_the_other_steps():
    cmd = [sys.executable, str(ROOT / "bench" / "throughput.py"), "--configs", "ballistic", "--threads", "1"]
    cmd += ["--repeat", "1", "--no-layouts", "--amp", "--jobs", "catch_predictor", "policy/physics"]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT / "bench", timeout=600)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    (field,) = out["results"]
    # The formulas of the docstring against what torch counts in one eager step.
    assert abs(field["gflop_per_step_counted"] / field["gflop_per_step"] - 1) < 0.02, field
    assert field["runs"][0]["ratio_to_matmul"] > 0
    rows = out["other_steps"]
    assert [(r["job"], r["stage"]) for r in rows] == [("catch_predictor", "catch"), ("policy/physics", "policy")]
    for r in rows:
        assert r["seconds_per_step"] > 0 and r["gflop_per_step_counted"] > 0
        assert abs(r["ratio_to_matmul"] - r["gflops"] / r["matmul_reference_gflops"]) < 2e-3
