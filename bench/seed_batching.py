"""Speed of training K seeds of the neural field as one batched model vs one after another.

    python bench/seed_batching.py [--ks 1,3,10] [--steps 20] [--threads 0] [--world ballistic]
    python bench/seed_batching.py --steps 5 --ks 1,3 --threads 1      # a quick check
    python bench/seed_batching.py --device cuda                       # where CUDA is available

For each K, the same `--steps` training steps of K seeds are timed three ways, side by
side in one process: K sequential `nfwm.training.fit` runs (each in its own temporary
run directory, as a sweep runs them), and `nfwm.batched.fit_seeds` with impl="grouped"
and impl="vmap". The settings are the quick preset's for prediction/<world>/neural_field
(batch 16, seq_len 50, 16 channels, its lr and clipping) except that every step trains
the full blind horizon (no curriculum, no warmup: the cost of the late, most expensive
steps, which most of a run is), at a constant lr of 1e-5 (the preset's 3e-3 on the full
horizon from the first step diverges by step 2; the lr does not change the cost of a
step), and the training sets are `--n-train` sequences (the sequence count changes what
is sampled, not the cost of a step). Reported: seed-steps
per second (K * steps / seconds) of each, and each batched one's ratio to sequential.
A warm-up run of each path comes first, so one-time costs are left out. The machine
may be shared: numbers are one measurement each, noise only ever adds time.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time

import torch
from _common import cpu_model

from nfwm.batched import IMPLS, fit_seeds
from nfwm.config import resolve
from nfwm.data import generate
from nfwm.models import build_model
from nfwm.training import fit
from nfwm.worlds import make_world




def setup(world_name: str, k: int, steps: int, n_train: int, device: str, threads: int):
    """K configs (seeds 0..K-1), freshly initialised models and training sets, as a sweep makes them."""
    overrides = [f"train.steps={steps}", "train.warmup_steps=0", "train.horizon_ramp_steps=0",
                 "train.lr=1e-5", "train.lr_schedule=constant",
                 f"data.n_train={n_train}", f"train.device={device}", f"train.threads={threads}",
                 "train.checkpoint_every=0", "train.eval_every=0", f"train.log_every={steps}"]
    cfgs = [resolve("quick", "prediction", world_name, "neural_field", seed, overrides) for seed in range(k)]
    world = make_world(world_name, **cfgs[0].data.world)
    datas = [generate(world, n_train, cfgs[0].data.seq_len, c.seed) for c in cfgs]
    models = []
    for c in cfgs:
        torch.manual_seed(c.seed)
        models.append(build_model("neural_field", world.frame_shape, world.action_dim, **c.model.kwargs))
    return cfgs, models, datas


def time_sequential(cfgs, models, datas) -> float:
    t0 = time.perf_counter()
    for cfg, model, data in zip(cfgs, models, datas):
        with tempfile.TemporaryDirectory() as run_dir:
            fit(model, cfg, run_dir, data, progress=False)
    return time.perf_counter() - t0


def time_batched(cfgs, models, datas, impl: str) -> float:
    t0 = time.perf_counter()
    fit_seeds(cfgs, models, datas, impl=impl, progress=False)
    return time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ks", default="1,3,10", help="comma-separated numbers of seeds K")
    parser.add_argument("--steps", type=int, default=20, help="training steps per seed")
    parser.add_argument("--world", default="ballistic", choices=["ballistic", "puck"])
    parser.add_argument("--n-train", type=int, default=64, help="training sequences per seed")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    args = parser.parse_args()
    ks = [int(k) for k in args.ks.split(",")]
    if args.threads:
        torch.set_num_threads(args.threads)
    threads = torch.get_num_threads()

    # Warm-up: one step of every path (allocator, oneDNN/cuDNN kernel choice, vmap tracing).
    cfgs, models, datas = setup(args.world, 1, 1, args.n_train, args.device, threads)
    time_sequential(cfgs, models, datas)
    for impl in IMPLS:
        cfgs, models, datas = setup(args.world, 1, 1, args.n_train, args.device, threads)
        time_batched(cfgs, models, datas, impl)

    results = []
    for k in ks:
        cfgs, models, datas = setup(args.world, k, args.steps, args.n_train, args.device, threads)
        seconds = {"sequential": time_sequential(cfgs, models, datas)}
        for impl in IMPLS:
            cfgs, models, datas = setup(args.world, k, args.steps, args.n_train, args.device, threads)
            seconds[impl] = time_batched(cfgs, models, datas, impl)
        rate = {name: k * args.steps / s for name, s in seconds.items()}
        results.append({
            "k": k,
            "seconds": {name: round(s, 3) for name, s in seconds.items()},
            "seed_steps_per_s": {name: round(r, 3) for name, r in rate.items()},
            "ratio_to_sequential": {impl: round(rate[impl] / rate["sequential"], 3) for impl in IMPLS},
        })
    c = cfgs[0]
    print(json.dumps({
        "benchmark": "seed_batching", "world": args.world, "steps": args.steps,
        "settings": {"batch_size": c.train.batch_size, "seq_len": c.data.seq_len, "n_observed": c.data.n_observed,
                     "horizon": "full (no curriculum)",
                     "lr": c.train.lr, "channels": models[0].channels,
                     "frame": list(models[0].frame_shape), "n_train": args.n_train},
        "device": args.device, "threads": threads, "torch": torch.__version__, "cpu": cpu_model(),
        "gpu": torch.cuda.get_device_name() if args.device == "cuda" else None,
        "results": results,
    }, indent=2))


if __name__ == "__main__":
    main()
