"""bench/physics_compile.py: the physics baseline's policy step eager and compiled, side by side."""

from __future__ import annotations

import pytest
import torch

from bench_run import run_bench
from nfwm.precision import can_compile


@pytest.mark.slow
@pytest.mark.skipif(not can_compile(torch.device("cpu")), reason="torch.compile needs a C++ compiler")
def test_physics_compile_benchmark_times_both_simulators_from_the_same_weights():
    r = run_bench("physics_compile.py", "--repeat", "1", "--precision", "float32", timeout=900)["result"]
    assert r["eager_s"] > 0 and r["compiled_s"] > 0 and r["compile_s"] > 0
    assert r["speedup"] == pytest.approx(r["eager_s"] / r["compiled_s"], rel=0.01)
    # The same weights and batch: the first losses agree up to the compiled kernels' rounding.
    assert r["first_loss"] < 0 and r["first_loss_rel_diff"] < 1e-5
