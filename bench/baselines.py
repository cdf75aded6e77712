"""The neural field against the baselines on ballistic: seconds per training step and time to a target MSE.

    python bench/baselines.py                                   # every model, the quick preset's whole recipe
    python bench/baselines.py --models neural_field conv_lstm   # some models
    python bench/baselines.py --steps 20 --n-train 64 --repeat 1 --eval-every 10   # a short check

Two measurements per model (neural_field, vae_lstm, conv_lstm), in one process, with
the quick preset's Exp. 1 settings (`nfwm train --experiment prediction --world
ballistic --model M --preset quick`, resolved the same way with `nfwm.config.resolve`):

1. Seconds per training step of each stage (neural_field: field; vae_lstm: vae, lstm;
   conv_lstm: field) at the full horizon, all 47 blind steps of batch 16 x 50 frames:
   `stage_loss`, backward, gradient clipping and the Adam step, on the stage's parameters
   only (the others frozen, as `nfwm.training.fit` does); the best of `--repeat` steps
   after one warm-up step. `total_seconds_per_step` sums a model's stages.

2. Time to target: the model is trained with the preset's recipe through
   `nfwm.training.fit` (horizon curriculum, warmup, cosine schedule, clipping; every
   stage), evaluated every `--eval-every` steps (and once before training) by the blind
   MSE on the first `--n-test` held-out sequences of
   `nfwm.data.dataset("ballistic", n_test, 50, nfwm.data.TEST_SEED)`, the same probe the
   experiment logs. `seconds_to_target` is the training time (evaluation excluded) at
   the first evaluation whose MSE is below `--target`; by default 0.95 x the MSE of
   predicting the empty frame on those sequences
   (`nfwm.analysis.metrics.trivial_references`). Otherwise "not reached", with the best
   MSE. Checkpoints are written only at the end of each stage (train.checkpoint_every=0,
   a setting that changes no weight). Run directories go to a temporary directory,
   removed at the end (or to --runs).

`--steps S` sets every stage's steps to S and scales the warmup and the horizon ramp
by the same factor, so a short run keeps the recipe's shape. `ratios` divide each
model's numbers by the neural field's. Threads: `--threads` (default 1, as the quick
preset's budget was measured). Both measurements run in the precision `fit` takes for the
preset (`train.precision`, "auto": bfloat16 on a CPU with AMX, float32 elsewhere; reported
per model as `precision`; `--precision float32` or `bfloat16` overrides it). Prints one
JSON object.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import torch

from _common import cpu_model, sync
from nfwm.analysis.metrics import trivial_references
from nfwm.config import resolve
from nfwm.data import TEST_SEED, dataset
from nfwm.experiments.prediction import predict
from nfwm.models import MODELS, build_model, count_parameters
from nfwm.training import autocast, fit, resolve_device, resolve_precision

WORLD = "ballistic"


def run_config(model_name: str, args):
    """The RunConfig of `nfwm train --experiment prediction --world ballistic --model M --preset P`, plus
    our overrides."""
    overrides = [
        f"train.threads={args.threads}",
        f"train.device={args.device}",
        f"train.eval_every={args.eval_every}",
        "train.checkpoint_every=0",
    ] + ([f"train.precision={args.precision}"] if args.precision else [])
    if args.n_train:
        overrides.append(f"data.n_train={args.n_train}")
    if args.steps:
        base = resolve(args.preset, "prediction", WORLD, model_name, args.seed).train
        scale = args.steps / base.steps
        overrides += [
            f"train.steps={args.steps}",
            f"train.warmup_steps={min(args.steps, round(base.warmup_steps * scale))}",
            f"train.horizon_ramp_steps={round(base.horizon_ramp_steps * scale)}",
        ]
    return resolve(args.preset, "prediction", WORLD, model_name, args.seed, overrides)


def seconds_per_step(
    model_name: str, cfg, frames: torch.Tensor, repeat: int, device: torch.device, precision: str
) -> dict:
    """Best time of one full-horizon optimiser step of each stage, batch cfg.train.batch_size, in
    `precision` (what `fit` takes for cfg: train.precision resolved on this device)."""
    torch.manual_seed(cfg.seed)
    model = build_model(model_name, frame_shape=tuple(frames.shape[2:]), motor_dim=0, **cfg.model.kwargs).to(device)
    model.train()
    x = frames[: cfg.train.batch_size, : cfg.data.seq_len].to(device)  # (B, T, 1, H, W)
    out = {}
    for stage in model.stages():
        params = list(model.stage_parameters(stage))
        ids = {id(p) for p in params}
        for p in model.parameters():
            p.requires_grad_(id(p) in ids)
        opt = torch.optim.Adam(params, lr=cfg.train.lr)
        best = math.inf
        for i in range(1 + max(1, repeat)):
            sync(device)
            t0 = time.perf_counter()
            with autocast(device, precision):
                loss, _ = model.stage_loss(stage, x, None, cfg.data.n_observed)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, cfg.train.grad_clip if cfg.train.grad_clip > 0 else math.inf)
            opt.step()
            sync(device)
            if i > 0:  # the first step warms up
                best = min(best, time.perf_counter() - t0)
        out[stage] = round(best, 4)
    for p in model.parameters():
        p.requires_grad_(True)
    return out


def time_to_target(model_name: str, cfg, train, probe, target: float, run_dir: Path, device: torch.device) -> dict:
    """Train through `fit`; the training time (evaluation excluded) and MSE at every evaluation."""
    n_obs = cfg.data.n_observed
    torch.manual_seed(cfg.seed)  # the model's initialisation, as the experiment does
    model = build_model(model_name, frame_shape=tuple(train.frames.shape[2:]), motor_dim=0, **cfg.model.kwargs).to(
        device
    )
    stages = model.stages()
    clock = {"start": None, "eval_s": 0.0}
    counts = {s: 0 for s in stages}
    trace = []

    def blind_mse(m) -> float:
        p = predict(m, probe.frames, probe.motors, n_obs, device)
        return float(((p[:, n_obs - 1 :] - probe.frames[:, n_obs:]) ** 2).mean())

    def eval_fn(m) -> dict:
        t0 = time.perf_counter()
        train_s = t0 - clock["start"] - clock["eval_s"]
        # fit trains only the current stage's parameters: the ones that still require grad.
        stage = next((s for s in stages if all(p.requires_grad for p in m.stage_parameters(s))), stages[-1])
        counts[stage] += 1
        step = min(counts[stage] * cfg.train.eval_every, cfg.train.steps) if cfg.train.eval_every else cfg.train.steps
        mse = blind_mse(m)
        trace.append({"stage": stage, "step": step, "train_s": round(train_s, 2), "blind_mse": mse})
        clock["eval_s"] += time.perf_counter() - t0
        return {"test_blind_mse": mse}

    with torch.no_grad():
        trace.append({"stage": None, "step": 0, "train_s": 0.0, "blind_mse": blind_mse(model)})
    clock["start"] = time.perf_counter()
    fit(model, cfg, run_dir, train, eval_fn=eval_fn, progress=False)
    total = time.perf_counter() - clock["start"] - clock["eval_s"]
    hit = next((r for r in trace if r["blind_mse"] < target), None)
    best = min(trace, key=lambda r: r["blind_mse"])
    out = {
        "steps_per_stage": cfg.train.steps,
        "stages": stages,
        "n_params": count_parameters(model),
        "train_s": round(total, 2),
        "eval_s": round(clock["eval_s"], 2),
        "final_blind_mse": trace[-1]["blind_mse"],
        "best_blind_mse": best["blind_mse"],
        "best_at": {k: best[k] for k in ("stage", "step", "train_s")},
    }
    if hit is None:
        out.update(reached=False, seconds_to_target="not reached")
    else:
        out.update(
            reached=True,
            seconds_to_target=hit["train_s"],
            reached_at={k: hit[k] for k in ("stage", "step", "blind_mse")},
        )
    out["trace"] = [{**r, "blind_mse": round(r["blind_mse"], 6)} for r in trace]
    return out


def ratios(results: dict, reference: str = "neural_field") -> dict:
    """Each model's seconds per step and time to target over the neural field's."""
    ref = results.get(reference)
    if ref is None:
        return {}
    out = {}
    for name, r in results.items():
        row = {"seconds_per_step": round(r["total_seconds_per_step"] / ref["total_seconds_per_step"], 3)}
        for stage, sec in r["seconds_per_step"].items():
            row[f"seconds_per_step_{stage}"] = round(sec / ref["total_seconds_per_step"], 3)
        a, b = r.get("time_to_target", {}), ref.get("time_to_target", {})
        if a.get("reached") and b.get("reached") and b["seconds_to_target"] > 0:
            row["seconds_to_target"] = round(a["seconds_to_target"] / b["seconds_to_target"], 3)
        elif a and b:
            row["seconds_to_target"] = None  # one of them did not reach the target (or the field at 0 s)
        if a and b:
            row["train_s"] = round(a["train_s"] / b["train_s"], 3)
        out[name] = row
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--models", nargs="+", choices=sorted(MODELS), default=["neural_field", "vae_lstm", "conv_lstm"]
    )
    parser.add_argument("--preset", default="quick")
    parser.add_argument("--steps", type=int, default=0, help="steps per stage (0: the preset's)")
    parser.add_argument("--n-train", type=int, default=0, help="training sequences (0: the preset's)")
    parser.add_argument("--n-test", type=int, default=64, help="held-out sequences of the evaluation")
    parser.add_argument("--eval-every", type=int, default=25)
    parser.add_argument(
        "--target",
        type=float,
        default=0.0,
        help="blind MSE to reach (0: 0.95 x the empty-frame MSE of the held-out sequences)",
    )
    parser.add_argument("--repeat", type=int, default=3, help="timed steps per stage for seconds per step")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--precision",
        choices=("auto", "float32", "bfloat16"),
        default=None,
        help="train.precision for every model (default: the preset's)",
    )
    parser.add_argument("--no-train", action="store_true", help="only seconds per step, no time-to-target run")
    parser.add_argument("--runs", default=None, help="keep the run directories here (default: a temporary directory)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = resolve_device(args.device)

    base = run_config(args.models[0], args)
    n_obs = base.data.n_observed
    _, test = dataset(WORLD, base.data.n_test, base.data.seq_len, TEST_SEED, base.data.world)
    probe = test[: min(args.n_test, len(test.frames))]
    refs = trivial_references(probe.frames, n_obs)
    target = args.target or 0.95 * refs["empty_frame"]

    results = {}
    with tempfile.TemporaryDirectory(prefix="nfwm-baselines-") as tmp:
        root = Path(args.runs) if args.runs else Path(tmp)
        for name in args.models:
            cfg = run_config(name, args)
            _, train = dataset(WORLD, cfg.data.n_train, cfg.data.seq_len, cfg.seed, cfg.data.world)
            precision = resolve_precision(cfg.train.precision, device)
            sps = seconds_per_step(name, cfg, train.frames, args.repeat, device, precision)
            row = {
                "seconds_per_step": sps,
                "total_seconds_per_step": round(sum(sps.values()), 4),
                "precision": precision,
                "batch": cfg.train.batch_size,
                "seq_len": cfg.data.seq_len,
                "blind_steps": cfg.blind_steps,
            }
            if not args.no_train:
                row["time_to_target"] = time_to_target(
                    name, cfg, train, probe, target, root / f"{name}-seed{cfg.seed}", device
                )
            results[name] = row
            print(
                f"# {name}: {json.dumps({k: v for k, v in row.items() if k != 'time_to_target'})}",
                file=sys.stderr,
                flush=True,
            )

    print(
        json.dumps(
            {
                "benchmark": "baselines",
                "torch": torch.__version__,
                "threads": torch.get_num_threads(),
                "cpu": cpu_model(),
                "cpu_count": os.cpu_count(),
                "machine": platform.machine(),
                "device": str(device),
                "gpu": torch.cuda.get_device_name(device) if device.type == "cuda" else None,
                "world": WORLD,
                "preset": args.preset,
                "n_train": base.data.n_train,
                "n_test": len(probe.frames),
                "n_observed": n_obs,
                "eval_every": args.eval_every,
                "references": refs,
                "target": target,
                "target_rule": "--target" if args.target else "0.95 x empty_frame",
                "results": results,
                "ratios": ratios(results),
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
