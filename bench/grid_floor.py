"""A floor under the quick grid's wall time: the neural field's arithmetic alone, at the matmul rate.

    python bench/grid_floor.py                                   # 3 and 10 seeds, the matmul timed here
    python bench/grid_floor.py --matmul-gflops 82.1 --workers 2  # a rate measured by bench/throughput.py
    python bench/grid_floor.py --policy-runs RUNS/catching/arm/neural_field/seed*   # their policy steps

Counts the FLOPs of the optimiser steps of the grid's neural-field stages, as the quick preset
trains them, and divides them by the float32 matmul rate times the processes that run at once:

    prediction / crowding   each run's field stage: train.steps steps of a batch of
                            train.batch_size sequences, each step n_observed + horizon_at(step)
                            frames long (the blind-horizon ramp); the ballistic, puck and crowding
                            fields, 3 runs per seed
    catching world model    the arm field's stage the same way, 1 run per seed
    catching policy         the policy's steps through the frozen arm field and catch predictor,
                            their FLOPs counted by `torch.utils.flop_counter` in one step (forward
                            and the backward's input gradients through the frozen modules)

The field's FLOPs per step are bench/throughput.py's analytic count (the lateral, input and
readout convolutions; it agrees with torch's flop counter to 2%). The policy's steps per seed vary:
the presets' restarts end at a plateau or at a good held-out value, so they are a measurement,
`--policy-steps-per-seed` (the mean over the 10 float32 seeds of docs/results.md by default) or the
steps trained by the restarts of the finished catching runs `--policy-runs` (from each restart's
policy*/metrics.jsonl).

Everything else the grid runs (the VAE-LSTMs, the ConvLSTMs, the catch predictors, the physics
baselines, data, evaluation, the report) counts as zero here, and the field's steps as if they ran
at the full matmul rate (they run at 0.6-1.0 of it, docs/performance.md), so the real grid takes
longer than this floor. The matmul rate: the best of --repeat 2048 x 2048 float32 matmuls on one
thread, or --matmul-gflops; `floor_minutes` divides by --workers of them (the two processes of
`make reproduce`).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
from pathlib import Path

import torch

from _common import cpu_model
from nfwm.config import resolve
from nfwm.io import NfwmError, read_jsonl
from nfwm.training import horizon_at
from nfwm.worlds import make_world
from throughput import JobCase, counted_flops, field_flops, matmul_rate

# The field policy steps per seed of the 10 float32 seeds under the presets (docs/results.md, "Up to
# three restarts": 7,500 steps over the 10 seeds).
POLICY_STEPS_PER_SEED = 750.0
# Experiment / world pairs of the grid that train a neural field, and their runs per seed.
FIELD_STAGES = (("prediction", "ballistic"), ("prediction", "puck"), ("crowding", "balls"), ("catching", "arm"))


def field_stage_flops(experiment: str, world_name: str) -> dict:
    """FLOPs of one run's field stage under the quick preset, step by step along its horizon ramp."""
    cfg = resolve("quick", experiment, world_name, "neural_field")
    world = make_world(world_name, **cfg.data.world)
    _, H, W = world.frame_shape
    kw, t = cfg.model.kwargs, cfg.train
    C, k, k_in = kw.get("channels", 16), kw.get("kernel_size", 7), kw.get("input_kernel_size", 7)
    n_obs = cfg.data.n_observed
    total = sum(
        field_flops(t.batch_size, n_obs + horizon_at(step, cfg), C, H, W, k, k_in, n_obs)["step"]
        for step in range(t.steps)
    )
    full = field_flops(t.batch_size, cfg.data.seq_len, C, H, W, k, k_in, n_obs)["step"]
    return {
        "steps": t.steps,
        "batch": t.batch_size,
        "frame": [H, W],
        "channels": C,
        "gflop_per_full_step": round(full / 1e9, 3),
        "tflop_per_run": round(total / 1e12, 3),
    }


def policy_steps_of(run_dirs: list[Path]) -> list[int]:
    """Policy steps each finished catching run trained, over all its restarts."""
    steps = []
    for run in run_dirs:
        logs = sorted(Path(run).glob("policy*/metrics.jsonl"))
        if not logs:
            raise NfwmError(f"{run}: no policy*/metrics.jsonl: pass finished catching runs of the neural field")
        steps.append(sum(max(r["step"] for r in read_jsonl(log) if "step" in r) for log in logs))
    return steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[3, 10], help="grid sizes to give the floor of")
    ap.add_argument("--workers", type=int, default=2, help="processes at once, one thread each")
    ap.add_argument("--matmul-gflops", type=float, default=None, help="one thread's float32 matmul rate")
    ap.add_argument("--repeat", type=int, default=5, help="matmuls timed when --matmul-gflops is not given")
    ap.add_argument("--policy-steps-per-seed", type=float, default=None)
    ap.add_argument("--policy-runs", type=Path, nargs="*", default=[], help="finished catching field runs")
    args = ap.parse_args()
    if args.policy_runs and args.policy_steps_per_seed is not None:
        raise SystemExit("give --policy-runs or --policy-steps-per-seed, not both")
    torch.set_num_threads(1)
    rate = args.matmul_gflops or matmul_rate(2048, args.repeat, torch.device("cpu"))
    if args.policy_runs:
        try:
            measured = policy_steps_of(args.policy_runs)
        except (NfwmError, OSError, ValueError) as exc:
            raise SystemExit(f"grid_floor.py: {exc}") from None
        per_seed, source = statistics.mean(measured), {"runs": len(measured), "steps": measured}
    else:
        per_seed = args.policy_steps_per_seed or POLICY_STEPS_PER_SEED
        source = "--policy-steps-per-seed" if args.policy_steps_per_seed else "10 float32 seeds (docs/results.md)"
    stages = {f"{e}/{w}": field_stage_flops(e, w) for e, w in FIELD_STAGES}
    policy_gflop = counted_flops(JobCase("policy/neural_field", torch.device("cpu"), False).step) / 1e9
    per_seed_tflop = sum(s["tflop_per_run"] for s in stages.values()) + per_seed * policy_gflop / 1e3
    peak = args.workers * rate
    floors = {}
    for n in args.seeds:
        parts = {k: s["tflop_per_run"] * n for k, s in stages.items()}
        parts["catching/arm policy"] = per_seed * n * policy_gflop / 1e3
        total = sum(parts.values())
        floors[str(n)] = {
            "tflop": {k: round(v, 1) for k, v in parts.items()},
            "tflop_total": round(total, 1),
            "floor_minutes": round(total * 1e3 / peak / 60, 1),
            "policy_alone_minutes": round(parts["catching/arm policy"] * 1e3 / peak / 60, 1),
        }
    out = {
        "benchmark": "grid_floor",
        "torch": torch.__version__,
        "cpu": cpu_model(),
        "cpu_count": os.cpu_count(),
        "matmul_gflops_one_thread": round(rate, 1),
        "matmul_measured_here": args.matmul_gflops is None,
        "workers": args.workers,
        "field_stages": stages,
        "policy_gflop_per_step": round(policy_gflop, 3),
        "policy_steps_per_seed": round(per_seed, 1),
        "policy_steps_from": source,
        "tflop_per_seed": round(per_seed_tflop, 1),
        "floors": floors,
    }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
