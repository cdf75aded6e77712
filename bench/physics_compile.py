"""The physics baseline's policy step with the true simulator eager and compiled
(`extra.policy.compile_physics`): seconds per training step, printed as JSON.

    python bench/physics_compile.py                      # one thread, 5 repeats, bfloat16 as the presets
    python bench/physics_compile.py --precision float32 --repeat 10

One process. Two copies of `bench/precision.py`'s `policy/physics` job (the quick preset's arm,
batch 16, 24-step episodes, scored by the soft catch score) with the same initialisation take
fit's optimiser steps side by side: one through the eager simulator, one through
`PhysicsSimulator(world, compile=True)`. `compile_s` is the compiled copy's first step (tracing and
building its kernels; torch's inductor cache, by default under /tmp, makes it shorter in a later
process), then `--repeat` rounds alternate the two so the shared machine's drift falls on both
alike, and the best time of each is kept. `first_loss_rel_diff` compares the two first losses,
from the same weights on the same batch: the compiled kernels round differently.
"""

from __future__ import annotations

import argparse
import json
import os
import platform

import torch

from _common import cpu_model
from nfwm.models.policy import PhysicsSimulator
from nfwm.precision import can_compile
from precision import Stepper, build_job, interleaved


def measure(repeat: int, precision: str, device) -> dict:
    steppers = {}
    for name in ("eager", "compiled"):
        model, batch, clip = build_job("policy/physics", device)  # the same seed: the same weights and batch
        if name == "compiled":
            model.simulator = PhysicsSimulator(model.simulator.world, compile=True)
        steppers[name] = Stepper(model, "policy", batch, clip, precision, device)
    first, t0, best = interleaved(steppers, repeat)
    return {
        "eager_s": round(best["eager"], 4),
        "compiled_s": round(best["compiled"], 4),
        "speedup": round(best["eager"] / best["compiled"], 3),
        "compile_s": round(t0["compiled"], 1),
        "first_loss": first["eager"],
        "first_loss_rel_diff": abs(first["compiled"] - first["eager"]) / max(abs(first["eager"]), 1e-30),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--precision", choices=("bfloat16", "float32"), default="bfloat16")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device("cpu")
    if not can_compile(device):
        raise SystemExit("error: torch.compile needs a C++ compiler (g++, c++ or clang++ on the PATH, or CXX)")
    out = {
        "benchmark": "physics_compile",
        "torch": torch.__version__,
        "threads": args.threads,
        "cpu": cpu_model(),
        "cpu_count": os.cpu_count(),
        "machine": platform.machine(),
        "precision": args.precision,
        "repeat": args.repeat,
        "result": measure(args.repeat, args.precision, device),
    }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
