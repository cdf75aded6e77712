"""Peak memory of a world model's training step: Exp. 1 models and the catching world models.

    python bench/memory.py                                        # quick preset: every model, both experiments
    python bench/memory.py --experiments prediction --models neural_field --steps 2
    python bench/memory.py --preset paper --experiments catching --batch 8   # the 45 x 120 arm

Each measurement runs in a fresh subprocess (torch's allocator never gives memory back, so
one process per measurement is the only clean peak): it imports torch and nfwm, loads one
batch of real frames of its world (simulated and saved once by the parent, so that the
rendering's scratch memory is not in the child's peak), builds the model with the
preset's kwargs, then runs
`--steps` optimiser steps of one stage at the full horizon (`stage_loss`, backward,
gradient clipping, Adam, the other stages' parameters frozen, as `nfwm.training.fit`
does). A two-stage model (vae_lstm) gets one subprocess per stage. The peak resident set
size is the child's own `resource.getrusage(RUSAGE_SELF).ru_maxrss` (tracemalloc does
not see torch's allocations), read after the imports, after the model and batch are
built, and after training:

    imports_mib         the interpreter with torch and nfwm loaded, the floor of any run
    built_mib           plus the model, its optimiser, one batch and the library code that
                        building them first touches (shared-library pages count in RSS)
    peak_mib            plus training: peak_mib - built_mib is what the step adds
                        (the autograd graph of a whole blind rollout)

Sizes (the preset's unless --batch / --seq-len say otherwise):

    prediction  ballistic, 32 x 32, batch 16 x 50 frames (quick), neural_field, vae_lstm, conv_lstm
    catching    arm world models, 23 x 60, batch 4 x 24 frames (quick), the same three

A real run also holds its training set, which this leaves out: `train_frames_mib` gives
the size of the preset's training frames (n_train x seq_len x H x W float32) to add.
Policy training through a frozen world model (Exp. 2) is measured by
bench/catching_memory.py. The step runs in the precision `fit` takes for the preset
(`train.precision` resolved on this CPU; `--precision` overrides it). Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile

from _common import cpu_model, run_child

CHILD = r"""
import json, resource, sys, time
args = json.loads(sys.argv[1])
import torch
torch.set_num_threads(args["threads"])
from nfwm.config import resolve
from nfwm.models import build_model, count_parameters
from nfwm.training import autocast, resolve_precision

def rss_kib():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # kibibytes on Linux

imports_kib = rss_kib()
cfg = resolve(args["preset"], args["experiment"], args["world"], args["model"],
              overrides=[f"train.precision={args['precision']}"] if args["precision"] else [])
precision = resolve_precision(cfg.train.precision, torch.device("cpu"))  # as fit takes it
batch = torch.load(args["batch_file"], weights_only=True)
frames, motors = batch["frames"], batch["motors"]  # (B, T, 1, H, W), (B, T, M) or None
B, T, _, H, W = frames.shape
torch.manual_seed(0)
model = build_model(args["model"], frame_shape=(1, H, W), motor_dim=0 if motors is None else motors.shape[-1],
                    **cfg.model.kwargs)
model.train()
stage = args["stage"]
params = list(model.stage_parameters(stage))
ids = {id(p) for p in params}
for p in model.parameters():
    p.requires_grad_(id(p) in ids)
opt = torch.optim.Adam(params, lr=cfg.train.lr)
clip = cfg.train.grad_clip if cfg.train.grad_clip > 0 else float("inf")
built_kib = rss_kib()
times = []
for _ in range(args["steps"]):
    t0 = time.perf_counter()
    with autocast(torch.device("cpu"), precision):
        loss, _ = model.stage_loss(stage, frames, motors, cfg.data.n_observed)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(params, clip)
    opt.step()
    times.append(time.perf_counter() - t0)
print(json.dumps({"imports_kib": imports_kib, "built_kib": built_kib, "peak_kib": rss_kib(),
                  "seconds_per_step": min(times), "n_params": count_parameters(model), "precision": precision}))
"""

WORLDS = {"prediction": "ballistic", "catching": "arm"}
STAGES = {"vae_lstm": ["vae", "lstm"]}


def make_batch(experiment: str, preset: str, batch: int, seq_len: int, folder: str) -> dict:
    """One batch of real frames of the experiment's world, saved for the children to load."""
    import torch

    from nfwm.config import resolve
    from nfwm.data import generate
    from nfwm.worlds import make_world

    cfg = resolve(preset, experiment, WORLDS[experiment], "neural_field")
    world = make_world(cfg.world, **cfg.data.world)
    B, T = batch or cfg.train.batch_size, seq_len or cfg.data.seq_len
    r = generate(world, B, T, seed=0, actions="babbling" if world.action_dim else None)
    path = os.path.join(folder, f"{experiment}.pt")
    torch.save({"frames": r.frames.contiguous(), "motors": None if r.motors is None else r.motors.contiguous()}, path)
    _, H, W = world.frame_shape
    return {
        "batch_file": path,
        "frame": [H, W],
        "batch": B,
        "seq_len": T,
        "n_observed": cfg.data.n_observed,
        "train_frames_mib": round(cfg.data.n_train * cfg.data.seq_len * H * W * 4 / 2**20, 1),
    }


def measure(cfg: dict, batch: dict) -> dict:
    cfg = {**cfg, "batch_file": batch["batch_file"]}
    out, wall = run_child(CHILD, cfg)
    mib = {k[: -len("_kib")] + "_mib": round(out[k] / 1024, 1) for k in ("imports_kib", "built_kib", "peak_kib")}
    return {
        "experiment": cfg["experiment"],
        "world": cfg["world"],
        "model": cfg["model"],
        "stage": cfg["stage"],
        "frame": batch["frame"],
        "batch": batch["batch"],
        "seq_len": batch["seq_len"],
        "n_observed": batch["n_observed"],
        "n_params": out["n_params"],
        **mib,
        "model_and_batch_mib": round(mib["built_mib"] - mib["imports_mib"], 1),
        "training_mib": round(mib["peak_mib"] - mib["built_mib"], 1),
        "train_frames_mib": batch["train_frames_mib"],
        "seconds_per_step": round(out["seconds_per_step"], 3),
        "steps": cfg["steps"],
        "wall_s": round(wall, 1),
        "precision": out["precision"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--experiments", nargs="+", choices=sorted(WORLDS), default=["prediction", "catching"])
    parser.add_argument("--models", nargs="+", default=["neural_field", "vae_lstm", "conv_lstm"])
    parser.add_argument("--preset", default="quick")
    parser.add_argument("--batch", type=int, default=0, help="sequences per step (0: the preset's)")
    parser.add_argument("--seq-len", type=int, default=0, help="frames per sequence (0: the preset's)")
    parser.add_argument("--steps", type=int, default=3, help="optimiser steps per measurement")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument(
        "--precision",
        choices=("auto", "float32", "bfloat16"),
        default=None,
        help="train.precision (default: the preset's)",
    )
    args = parser.parse_args()
    results = []
    with tempfile.TemporaryDirectory(prefix="nfwm-memory-") as folder:
        for experiment in args.experiments:
            batch = make_batch(experiment, args.preset, args.batch, args.seq_len, folder)
            for name in args.models:
                for stage in STAGES.get(name, ["field"]):
                    results.append(
                        measure(
                            {
                                "experiment": experiment,
                                "world": WORLDS[experiment],
                                "model": name,
                                "stage": stage,
                                "preset": args.preset,
                                "steps": max(1, args.steps),
                                "threads": args.threads,
                                "precision": args.precision,
                            },
                            batch,
                        )
                    )
    peak = max(r["peak_mib"] for r in results)
    print(
        json.dumps(
            {
                "benchmark": "memory",
                "torch": __import__("torch").__version__,
                "threads": args.threads,
                "cpu": cpu_model(),
                "cpu_count": os.cpu_count(),
                "machine": platform.machine(),
                "device": "cpu",
                "preset": args.preset,
                "results": results,
                "max_peak_mib": peak,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
