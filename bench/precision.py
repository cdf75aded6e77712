"""bfloat16 autocast against float32: seconds per training step of every job `make reproduce` trains.

    python bench/precision.py                         # every job, one thread, 3 repeats
    python bench/precision.py --jobs prediction/neural_field policy/neural_field --repeat 5
    python bench/precision.py --precisions float32    # the float32 steps alone (a CPU without AMX)
    python bench/precision.py --precisions float32 --filter-layouts   # channels-last against NCHW filters
    ONEDNN_MAX_CPU_ISA=AVX512_CORE_BF16 python bench/precision.py   # as on a CPU without AMX
    ONEDNN_MAX_CPU_ISA=AVX2 python bench/precision.py                # as on an AVX2 laptop

One process. For each job, two copies of its model with the same initialisation take
optimiser steps side by side, one in float32 and one under `torch.autocast(dtype=bfloat16)`
(`train.precision = "bfloat16"`): `stage_loss` in the precision, backward, gradient
clipping and the Adam step, exactly what `nfwm.training.fit` does per step, on the
stage's parameters only. After one warm-up step each, `--repeat` rounds alternate the
two, so the shared machine's drift falls on both alike; the best time of each is kept.
`speedup` is float32's time over bfloat16's; `first_loss_rel_diff` compares the two
losses of the first step, computed from the same weights on the same batch.
`--precisions float32` times float32 alone (a CPU without AMX, where oneDNN emulates bfloat16
and its steps take many times float32's): then no speedup or difference is reported.
`--filter-layouts` times, in the first precision asked for, each job's model as the code builds it
(the convolution filters of the VAE, the catch predictor and the policies' frame encoder
channels-last) beside a copy whose filters are NCHW (contiguous): `filters_channels_last_s`,
`filters_contiguous_s` and `speedup_of_channels_last`, the second's time over the first's.

The jobs, at the quick preset's sizes (nfwm.config.resolve("quick", ...)):

    prediction/neural_field   the ballistic field, batch 16 x 50 frames, all 47 blind steps
    prediction/vae_lstm       its two stages: vae (16 frames of each sequence), lstm
    prediction/conv_lstm      the spatial recurrent baseline (not in the quick grid)
    catching/neural_field     the arm field (32 channels, 23 x 60), batch 8 x 24 frames
    catching/vae_lstm         the arm VAE-LSTM, both stages
    catch_predictor           on real exploratory episodes, batch 32 x 24 frames
    policy/physics            through the differentiable simulator, scored by soft_catch
    policy/neural_field       through a frozen arm field and a frozen catch predictor, batch 16
    policy/vae_lstm           through a frozen arm VAE-LSTM and a frozen catch predictor

The frozen modules of a policy job are freshly initialised (their weights do not change
the cost of a step). `cpu_has_amx` reports `nfwm.training.cpu_has_amx()`, which
`train.precision = "auto"` reads. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import platform
import time

import torch

from _common import cpu_model, sync
from nfwm import data as datasets
from nfwm.config import resolve
from nfwm.experiments import catching
from nfwm.models import build_model
from nfwm.models.catch_predictor import CatchPredictor
from nfwm.models.policy import PhysicsSimulator, WorldModelSimulator
from nfwm.training import autocast, cpu_has_amx, resolve_device
from nfwm.worlds import make_world

JOBS = [
    "prediction/neural_field",
    "prediction/vae_lstm",
    "prediction/conv_lstm",
    "catching/neural_field",
    "catching/vae_lstm",
    "catch_predictor",
    "policy/physics",
    "policy/neural_field",
    "policy/vae_lstm",
]


def _world_model_job(experiment: str, world_name: str, model_name: str, device):
    """A world model of the quick preset and one full-horizon batch of its training data."""
    cfg = resolve("quick", experiment, world_name, model_name)
    world = make_world(world_name, **cfg.data.world)
    torch.manual_seed(0)
    model = build_model(model_name, frame_shape=world.frame_shape, motor_dim=world.action_dim, **cfg.model.kwargs).to(
        device
    )
    B, T = cfg.train.batch_size, cfg.data.seq_len
    _, data = datasets.dataset(world_name, B, T, 0, cfg.data.world)
    frames = data.frames.to(device)  # (B, T, 1, H, W)
    motors = None if data.motors is None else data.motors.to(device)  # (B, T, M)
    return model, (frames, motors, cfg.data.n_observed), cfg.train.grad_clip


def _catching_parts(model: str):
    """The quick preset's config of `model`'s catching runs, its catching settings and the arm world."""
    cfg = resolve("quick", "catching", "arm", model)
    return cfg, catching.settings(cfg), make_world("arm", **cfg.data.world)


def _catch_predictor_job(device):
    cfg, s, world = _catching_parts("physics")
    cs = s.catch_predictor
    torch.manual_seed(0)
    model = CatchPredictor(
        world.frame_shape, channels=list(cs.channels), feature_dim=cs.feature_dim, hidden_dim=cs.hidden_dim
    ).to(device)
    rollout = catching.exploratory_episodes(world, cs.batch_size, 0, cfg.data.n_observed, cs)
    labels = catching.catch_targets(world, rollout, cs.target)[..., None]  # (B, T, 1)
    return model, (rollout.frames.to(device), labels.to(device), cfg.data.n_observed), cs.grad_clip


def _policy_job(simulator_name: str, device):
    """The policy stage's trainer as the quick preset builds it for this simulator's runs (the
    physics baseline's own policy settings, the world models' theirs) and one batch of starts."""
    cfg, s, world = _catching_parts(simulator_name)
    ps, cs = s.policy, s.catch_predictor
    torch.manual_seed(0)
    predictor, scorer = None, s.physics_scorer
    if simulator_name == "physics":
        simulator = PhysicsSimulator(world)
    else:
        wm = build_model(simulator_name, frame_shape=world.frame_shape, motor_dim=world.action_dim, **cfg.model.kwargs)
        simulator, scorer = WorldModelSimulator(wm.to(device)), "catch_predictor"
    if scorer == "catch_predictor":
        predictor = CatchPredictor(
            world.frame_shape, channels=list(cs.channels), feature_dim=cs.feature_dim, hidden_dim=cs.hidden_dim
        ).to(device)
    trainer = catching.policy_trainer(ps, world, simulator, predictor, scorer, device)
    starts = catching.episode_starts(world, ps.batch_size, 0, cfg.data.n_observed)
    return trainer, (starts.frames.to(device), starts.states.to(device), cfg.data.n_observed), ps.grad_clip


def build_job(job: str, device):
    """(model, (frames, side array, n_observed), grad_clip) of one job."""
    if job.startswith("prediction/"):
        return _world_model_job("prediction", "ballistic", job.split("/")[1], device)
    if job.startswith("catching/"):
        return _world_model_job("catching", "arm", job.split("/")[1], device)
    if job == "catch_predictor":
        return _catch_predictor_job(device)
    return _policy_job(job.split("/")[1], device)


class Stepper:
    """One copy of a job's model, taking fit's optimiser steps of one stage in one precision."""

    def __init__(self, model, stage: str, batch, grad_clip: float, precision: str, device):
        self.model, self.stage, self.batch, self.precision, self.device = model, stage, batch, precision, device
        self.params = list(model.stage_parameters(stage))
        ids = {id(p) for p in self.params}
        self.frozen = [p for p in model.parameters() if id(p) not in ids]
        self.clip = grad_clip if grad_clip > 0 else math.inf
        self.opt = torch.optim.Adam(self.params, lr=1e-4)

    def step(self) -> tuple[float, float]:
        for p in self.frozen:  # as fit freezes what the stage does not train
            p.requires_grad_(False)
        try:
            sync(self.device)
            t0 = time.perf_counter()
            with autocast(self.device, self.precision):
                loss, _ = self.model.stage_loss(self.stage, *self.batch)
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(self.params, self.clip)
            self.opt.step()
            sync(self.device)
            return time.perf_counter() - t0, float(loss.detach())
        finally:
            for p in self.frozen:
                p.requires_grad_(True)


def interleaved(steppers: dict, repeat: int) -> tuple[dict, dict, dict]:
    """Each stepper's first step (the warm-up: its loss and seconds), then `repeat` rounds that
    alternate them, so the shared machine's drift falls on all alike; the best time of each."""
    first_loss, first_s = {}, {}
    for name, s in steppers.items():
        t0 = time.perf_counter()
        first_loss[name] = s.step()[1]
        first_s[name] = time.perf_counter() - t0
    times = {name: [] for name in steppers}
    for _ in range(max(1, repeat)):
        for name, s in steppers.items():
            times[name].append(s.step()[0])
    return first_loss, first_s, {name: min(v) for name, v in times.items()}


PRECISIONS = ("float32", "bfloat16")


def measure(job: str, repeat: int, device, precisions=PRECISIONS) -> list[dict]:
    model, batch, clip = build_job(job, device)
    rows = []
    for stage in model.stages():
        steppers = {p: Stepper(copy.deepcopy(model), stage, batch, clip, p, device) for p in precisions}
        first, _, best = interleaved(steppers, repeat)  # the first steps from the same weights
        row = {"job": job, "stage": stage}
        row.update({f"{p}_s": round(best[p], 4) for p in precisions})
        row["first_loss"] = first[precisions[0]]
        if len(precisions) == 2:
            row["speedup"] = round(best["float32"] / best["bfloat16"], 3)
            row["first_loss_rel_diff"] = abs(first["bfloat16"] - first["float32"]) / max(abs(first["float32"]), 1e-30)
        rows.append(row)
    return rows


def with_contiguous_filters(model):
    """A copy of model whose channels-last convolution filters are NCHW (contiguous)."""
    model = copy.deepcopy(model)
    for m in model.modules():
        if isinstance(m, torch.nn.Conv2d) and not m.weight.is_contiguous():
            m.to(memory_format=torch.contiguous_format)
    return model


def measure_filter_layouts(job: str, repeat: int, device, precision: str) -> list[dict]:
    """Each stage's step with the model's channels-last filters and with NCHW ones, interleaved."""
    model, batch, clip = build_job(job, device)
    rows = []
    for stage in model.stages():
        steppers = {
            "channels_last": Stepper(copy.deepcopy(model), stage, batch, clip, precision, device),
            "contiguous": Stepper(with_contiguous_filters(model), stage, batch, clip, precision, device),
        }
        _, _, best = interleaved(steppers, repeat)
        rows.append(
            {
                "job": job,
                "stage": stage,
                "precision": precision,
                "filters_channels_last_s": round(best["channels_last"], 4),
                "filters_contiguous_s": round(best["contiguous"], 4),
                "speedup_of_channels_last": round(best["contiguous"] / best["channels_last"], 3),
            }
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", nargs="+", choices=JOBS, default=JOBS)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    parser.add_argument(
        "--precisions", nargs="+", choices=PRECISIONS, default=list(PRECISIONS), help="which to time (default both)"
    )
    parser.add_argument(
        "--filter-layouts",
        action="store_true",
        help="channels-last filters (the code's) against NCHW ones, in the first precision asked for",
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    precisions = tuple(p for p in PRECISIONS if p in args.precisions)
    if args.filter_layouts:
        rows = [row for job in args.jobs for row in measure_filter_layouts(job, args.repeat, device, precisions[0])]
    else:
        rows = [row for job in args.jobs for row in measure(job, args.repeat, device, precisions)]
    out = {
        "benchmark": "precision",
        "torch": torch.__version__,
        "threads": args.threads,
        "cpu": cpu_model(),
        "cpu_count": os.cpu_count(),
        "machine": platform.machine(),
        "device": str(device),
        "cpu_has_amx": cpu_has_amx(),
        "onednn_max_cpu_isa": os.environ.get("ONEDNN_MAX_CPU_ISA"),
        "repeat": args.repeat,
        "precisions": list(precisions),
        "filter_layouts": args.filter_layouts,
        "results": rows,
    }
    if device.type == "cuda":
        out["gpu"] = torch.cuda.get_device_name(device)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
