"""Simulation speed of every world: sequences per second, printed as JSON.

    python bench/worlds.py [--n 512] [--steps 50] [--threads 0]

Each world simulates and renders `n` sequences of `steps` states (the arm under motor
babbling), the way `nfwm.data.generate` does for a training set. The best of `--repeat`
runs is reported, since this machine is shared and noise only ever adds time.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import torch

from nfwm.data import generate
from nfwm.worlds import WORLD_NAMES, make_world


def bench(world_name: str, n: int, steps: int, repeat: int) -> dict:
    world = make_world(world_name)
    actions = "babbling" if world.action_dim else None
    best = float("inf")
    for r in range(repeat):
        t0 = time.perf_counter()
        generate(world, n, steps, seed=r, actions=actions)
        best = min(best, time.perf_counter() - t0)
    return {
        "world": world_name,
        "frame": list(world.frame_shape),
        "n": n,
        "steps": steps,
        "seconds": round(best, 3),
        "sequences_per_s": round(n / best, 1),
        "frames_per_s": round(n * steps / best, 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=512)
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    results = [bench(name, args.n, args.steps, args.repeat) for name in WORLD_NAMES]
    print(
        json.dumps(
            {
                "benchmark": "worlds",
                "threads": torch.get_num_threads(),
                "torch": torch.__version__,
                "machine": platform.machine(),
                "results": results,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
