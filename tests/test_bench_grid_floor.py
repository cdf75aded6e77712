"""bench/grid_floor.py: the floor is the field's counted FLOPs over the matmul rate of the workers,
its stages follow the horizon ramp, and --policy-runs reads the steps every restart trained."""

from __future__ import annotations

import json

import pytest

from bench_run import bench_error, run_bench


def test_the_floor_is_the_fields_flops_at_the_matmul_rate():
    out = run_bench("grid_floor.py", "--matmul-gflops", "50", "--workers", "2", "--seeds", "3", "10")
    assert out["matmul_gflops_one_thread"] == 50.0 and out["matmul_measured_here"] is False
    for stage in out["field_stages"].values():
        full = stage["steps"] * stage["gflop_per_full_step"] / 1e3
        # The ramp shortens the early steps: less than every step at the full horizon, more than half.
        assert full / 2 < stage["tflop_per_run"] < full
    for n in ("3", "10"):
        f = out["floors"][n]
        assert f["tflop_total"] == pytest.approx(sum(f["tflop"].values()), abs=0.3)
        assert f["floor_minutes"] == pytest.approx(f["tflop_total"] * 1e3 / (2 * 50) / 60, rel=1e-3)
        policy = out["policy_steps_per_seed"] * int(n) * out["policy_gflop_per_step"] / 1e3
        assert f["tflop"]["catching/arm policy"] == pytest.approx(policy, abs=0.1)
    assert out["floors"]["10"]["tflop_total"] == pytest.approx(out["floors"]["3"]["tflop_total"] * 10 / 3, rel=1e-3)


def test_policy_runs_give_the_steps_of_all_their_restarts(tmp_path):
    runs = []
    for seed, restarts in ((0, (200, 500)), (1, (300,))):
        run = tmp_path / f"seed{seed}"
        for r, steps in enumerate(restarts):
            d = run / ("policy" if r == 0 else f"policy_restart{r}")
            d.mkdir(parents=True)
            rows = [{"stage": "policy", "step": s, "loss": -0.1} for s in range(10, steps + 1, 10)]
            (d / "metrics.jsonl").write_text("".join(json.dumps(row) + "\n" for row in rows))
        runs.append(str(run))
    out = run_bench("grid_floor.py", "--matmul-gflops", "50", "--seeds", "3", "--policy-runs", *runs)
    assert out["policy_steps_from"] == {"runs": 2, "steps": [700, 300]}
    assert out["policy_steps_per_seed"] == 500.0
    err = bench_error("grid_floor.py", "--matmul-gflops", "50", "--policy-runs", str(tmp_path))
    assert "no policy*/metrics.jsonl" in err and len(err.strip().splitlines()) == 1
