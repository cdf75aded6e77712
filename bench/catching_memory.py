"""Peak memory and speed of Experiment 2's policy training through a frozen world model.

    python bench/catching_memory.py                                   # quick-preset sizes, every simulator
    python bench/catching_memory.py --models neural_field --height 45 --width 120 --steps 60 --segment 10

Each configuration runs in a fresh subprocess (torch's allocator never gives memory back,
so one process per measurement is the only clean peak): it builds the world model, the
catch predictor and the policy at the given sizes, then times `--iters` optimiser steps
of the policy stage (imagined whole episodes, backward through both frozen modules).
The peak resident set size is the child's own `resource.getrusage(RUSAGE_SELF).ru_maxrss`
(tracemalloc does not see torch's allocations), read once after the models are built and
once after training: the difference is what policy training adds. Prints one JSON object; `fits_8gib` says
whether the peak stays under 8 GiB. The step runs in `--precision` as `fit` resolves it
(default "auto", the presets': bfloat16 on a CPU with AMX, float32 elsewhere).
"""

from __future__ import annotations

import argparse
import json
import platform

from _common import run_child

CHILD = r"""
import json, resource, sys, time, torch
args = json.loads(sys.argv[1])
torch.set_num_threads(args["threads"])
from nfwm.experiments import catching
from nfwm.models import build_model
from nfwm.models.catch_predictor import CatchPredictor
from nfwm.models.policy import PhysicsSimulator, Policy, PolicyTrainer, WorldModelSimulator
from nfwm.training import autocast, resolve_precision
from nfwm.worlds import make_world

world = make_world("arm", height=args["height"], width=args["width"], dt_s=args["dt_s"],
                   episode_steps=args["steps"], substeps=args["substeps"])
torch.manual_seed(0)
name = args["model"]
kwargs = {"channels": 32} if name == "neural_field" else {}
model = None if name == "physics" else build_model(name, world.frame_shape, 4, **kwargs)
sim = PhysicsSimulator(world) if model is None else WorldModelSimulator(model)
predictor = CatchPredictor(world.frame_shape)
policy = Policy(world.frame_shape)
trainer = PolicyTrainer(policy, sim, catching.hold_command(world.params), args["steps"], catch_predictor=predictor,
                        segment_steps=args["segment"])
starts = catching.episode_starts(world, args["batch"], seed=0, n_observed=3)
opt = torch.optim.Adam(trainer.stage_parameters("policy"), lr=1e-3)
precision = resolve_precision(args["precision"], torch.device("cpu"))  # as fit takes it
built_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # kibibytes on Linux
times = []
for _ in range(args["iters"]):
    t0 = time.perf_counter()
    with autocast(torch.device("cpu"), precision):
        loss, _ = trainer.stage_loss("policy", starts.frames, starts.states, 3)
    opt.zero_grad()
    loss.backward()
    opt.step()
    times.append(time.perf_counter() - t0)
print(json.dumps({"seconds_per_step": min(times), "built_kib": built_kib, "precision": precision,
                  "peak_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}))
"""


def measure(cfg: dict) -> dict:
    out, wall = run_child(CHILD, cfg)
    return {
        **cfg,
        "peak_rss_mib": round(out["peak_kib"] / 1024, 1),
        "rss_before_training_mib": round(out["built_kib"] / 1024, 1),
        "seconds_per_step": round(out["seconds_per_step"], 3),
        "wall_s": round(wall, 1),
        "precision": out["precision"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", default=["physics", "neural_field", "conv_lstm", "vae_lstm"])
    parser.add_argument("--height", type=int, default=23)
    parser.add_argument("--width", type=int, default=60)
    parser.add_argument("--dt-s", type=float, default=0.02)
    parser.add_argument("--substeps", type=int, default=2)
    parser.add_argument("--steps", type=int, default=24, help="states per imagined episode")
    parser.add_argument("--batch", type=int, default=8, help="imagined episodes per optimiser step")
    parser.add_argument("--segment", type=int, default=0, help="time steps per checkpointed segment (0 = off)")
    parser.add_argument("--iters", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument(
        "--precision",
        choices=("auto", "float32", "bfloat16"),
        default="auto",
        help="train.precision of the policy's step (default: auto, as both presets)",
    )
    args = parser.parse_args()
    results = []
    for name in args.models:
        results.append(
            measure(
                {
                    "model": name,
                    "height": args.height,
                    "width": args.width,
                    "dt_s": args.dt_s,
                    "substeps": args.substeps,
                    "steps": args.steps,
                    "batch": args.batch,
                    "segment": args.segment,
                    "iters": args.iters,
                    "threads": args.threads,
                    "precision": args.precision,
                }
            )
        )
    peak = max(r["peak_rss_mib"] for r in results)
    print(
        json.dumps(
            {
                "benchmark": "catching_memory",
                "torch": __import__("torch").__version__,
                "machine": platform.machine(),
                "results": results,
                "max_peak_rss_mib": peak,
                "fits_8gib": peak < 8 * 1024,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
