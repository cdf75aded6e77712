"""Train K seeds of a neural field in one process, as one batched model.

    results = fit_seeds(cfgs, models, train_datas)   # cfgs[k].seed: seed k; models[k] trained in place

A sweep trains the same field with the same recipe on K seeds. Run one at a time,
each step of each seed pays its own Python loop over the 47 blind steps and its own
small convolutions. `fit_seeds` runs the K seeds in lockstep instead: their
parameters are stacked along a leading seed axis, K, and every training step is one
batched computation over all K seeds, on each seed's own minibatch.

What each seed gets is what `nfwm.training.fit` gives it alone:

    data        its own train_data, cut to data.seq_len
    minibatches its own BatchSampler(N, batch_size, derive_seed(cfg.seed, "batches", "field"))
    schedule    the same lr_at (warmup + cosine) and horizon_at (blind-horizon curriculum)
    loss        blind MSE of its rollout; the backward objective is the sum of the K
                losses, and seed k's parameters appear only in loss k, so each seed's
                gradient is exactly its own
    clipping    per seed: seed k's gradients are scaled by min(1, grad_clip / (norm_k + 1e-6)),
                norm_k the total 2-norm over seed k's parameters only, as clip_grad_norm_ does
    optimiser   one torch.optim.Adam(lr=train.lr) over the stacked tensors. Adam is
                elementwise and every seed takes the same number of steps, so the bias
                corrections 1 - beta^step, eps (added to sqrt(v_hat)) and the update are
                per-seed Adam's, element by element
    divergence  a NaN/inf loss or gradient norm of any seed raises NfwmError naming the
                seed(s), before the optimiser step, as fit does

At the end the K trained parameter sets are copied back into `models`, so callers
evaluate them as usual.

Equivalence guarantee: with the same inputs (configs, initial models, data), every
parameter of every seed equals the one `fit` trains for that seed alone to
rtol 1e-4 / atol 1e-6, and so do the per-step losses and gradient norms (float32 on
the CPU; `tests/test_batched.py` checks it over 8 steps with warmup, the curriculum
and clipping active, and measures ~2e-8 absolute on the parameters, ~2e-7 relative
on the losses). It is not bit-identical: the batched convolutions (grouped ones; vmap's
conv2d batching rule folds the seed axis into the groups too) and the batched loss
mean sum in another order than the per-seed ones, so results differ at float32
rounding. Over a long run these differences can grow, as between any two float32 runs
on different kernels; use `fit` where bit-identical weights matter (fit's own resume
guarantee), and compare long batched runs with fit statistically, not weight by weight.

Two implementations of the batched step (`impl`):

    "grouped"  the field's equations written once for K seeds: the K seeds' C channels
               side by side as K*C channels of one (B, K*C, H, W) state and every
               convolution a grouped one (groups=K). NeuralField only.
    "vmap"     torch.func.vmap over torch.func.functional_call of the model's own
               rollout and blind MSE: no second copy of the equations. It accepts any
               one-stage WorldModel that keeps the base stage hooks (its stage_loss is
               the blind MSE of rollout), has no buffers and draws no random numbers;
               only NeuralField is tested.

Both compute the same thing, and on the CPU they ran within 20% of each other, neither
ahead in every measurement (`bench/seed_batching.py` measures both, docs/performance.md),
so "vmap" is the default: it follows any change to the field's own rollout. vmap runs
the field with no batching-rule fallback (the tests turn UserWarnings into errors).

On disk (`run_dirs` and `batch_dir` given, as `nfwm train --seeds` and `nfwm reproduce`
with sweep.batch_seeds pass them): every seed's run directory is what `fit` writes,
config.toml, metrics.jsonl (with the probe evaluations) and, once the batch is done, a
finished checkpoint.pt in fit's format, so `fit`, `load_model`, the report and the
figures cannot tell a batched seed from one trained alone. During training the state of
all K seeds is one file, `batch_dir/batch_checkpoint.pt` (stacked parameters, the stacked
Adam state, each seed's minibatch sampler, the RNG and the partial log lines), written
atomically every checkpoint_every steps: a kill at any moment leaves the K seeds at one
step, and a rerun resumes there and ends, on the CPU, bit for bit where an uninterrupted
batched run ends (`tests/test_batched.py`). Signals are fit's: SIGTERM, SIGUSR2 and
SIGINT finish the step, checkpoint and raise TrainingInterrupted (exit 143 / 130). A
batched checkpoint only resumes the same seeds, config and impl. Without run_dirs the
run is in memory only and returns each seed's curve (`history`).

Wall time: the metrics lines and summaries give each seed `wall_s` = the batch's elapsed
time / K (its share, so that per-seed times add up to the time spent) and the elapsed
time itself as `batch_wall_s`. The K seeds share the global RNG: the field draws nothing
from it while training, so that changes nothing for it.
"""

from __future__ import annotations

import contextlib
import copy
import math
import time
from pathlib import Path
from typing import Optional, Sequence

import torch
from torch import Tensor
from torch.nn import functional as F
from tqdm import tqdm

from . import checkpoint
from .config import RunConfig, config_hash, from_dict, save_config, to_dict
from .io import NfwmError, append_jsonl
from .models.base import WorldModel, blind_mse
from .models.neural_field import NeuralField, state_memory_format
from .training import (
    CONFIG,
    METRICS,
    BatchSampler,
    EvalFn,
    TrainingInterrupted,
    _Accum,
    _checkpoint_payload,
    _evaluate,
    _plain_hparams,
    _rng_state,
    _run_precision,
    _seed_everything,
    _set_rng_state,
    _SignalGuard,
    _take_locks,
    _training_arrays,
    _truncate_metrics,
    autocast,
    derive_seed,
    horizon_at,
    lr_at,
    resolve_device,
)

IMPLS = ("grouped", "vmap")
STAGE = "field"
BATCH_CHECKPOINT = "batch_checkpoint.pt"


# ---------------------------------------------------------------------------
# Checks: K runs that differ only in their seed, K copies of one architecture.

def _check_runs(cfgs: Sequence[RunConfig], models: Sequence[torch.nn.Module], train_datas: Sequence,
                impl: str) -> list[RunConfig]:
    if impl not in IMPLS:
        raise NfwmError(f"impl={impl!r} is invalid: must be one of {', '.join(map(repr, IMPLS))}")
    if not cfgs or not (len(cfgs) == len(models) == len(train_datas)):
        raise NfwmError(f"fit_seeds needs one config, model and train_data per seed, got {len(cfgs)} configs, "
                        f"{len(models)} models and {len(train_datas)} train_datas")
    cfgs = [from_dict(to_dict(c), source=f"the config of seed {c.seed} passed to fit_seeds") for c in cfgs]
    ref = {k: v for k, v in to_dict(cfgs[0]).items() if k != "seed"}
    for c in cfgs[1:]:
        other = {k: v for k, v in to_dict(c).items() if k != "seed"}
        if other != ref:
            keys = sorted(k for k in ref if ref[k] != other.get(k))
            raise NfwmError(f"fit_seeds trains runs that differ only in their seed: seed {c.seed} differs from seed "
                            f"{cfgs[0].seed} in {', '.join(keys)}")
    first = models[0]
    for k, m in enumerate(models):
        if not isinstance(m, WorldModel) or type(m).stages is not WorldModel.stages \
                or type(m).stage_parameters is not WorldModel.stage_parameters \
                or type(m).stage_loss is not WorldModel.stage_loss:
            raise NfwmError(f"fit_seeds trains one-stage world models with the base stage hooks (the blind MSE of "
                            f"rollout, e.g. NeuralField); model {k} is a {type(m).__name__}: train it with fit")
        if impl == "grouped" and type(m) is not NeuralField:
            raise NfwmError(f"impl='grouped' is written for NeuralField, model {k} is a {type(m).__name__}: "
                            f"use impl='vmap'")
        if type(m) is not type(first) or _plain_hparams(m.hparams) != _plain_hparams(first.hparams):
            raise NfwmError(f"fit_seeds needs K copies of one architecture: model {k} ({type(m).__name__} "
                            f"{m.hparams}) differs from model 0 ({type(first).__name__} {first.hparams})")
        if list(m.buffers()):
            raise NfwmError(f"model {k} has buffers: fit_seeds stacks parameters only, train it with fit")
    return cfgs


# ---------------------------------------------------------------------------
# The batched loss: K per-seed blind MSEs from stacked parameters.

class _BlindLoss(torch.nn.Module):
    """The model's training loss as a forward, for functional_call: (frames, motors) -> blind MSE."""

    def __init__(self, model: WorldModel, n_observed: int):
        super().__init__()
        self.model, self.n_observed = model, n_observed

    def forward(self, frames: Tensor, motors: Optional[Tensor]) -> Tensor:
        preds = self.model.rollout(frames, motors, self.n_observed)  # (B, T-1, 1, H, W)
        return blind_mse(preds, frames, self.n_observed)


def _vmap_losses(base: _BlindLoss, params: dict, x: Tensor, m: Optional[Tensor]) -> Tensor:
    """K losses (K,) of x (K, B, T, 1, H, W): vmap over the seed axis of params, x and m."""
    named = {f"model.{name}": p for name, p in params.items()}

    def one(p, xk, mk):
        return torch.func.functional_call(base, p, (xk, mk))

    return torch.func.vmap(one, in_dims=(0, 0, None if m is None else 0))(named, x, m)  # (K,)


def _grouped_losses(field: NeuralField, params: dict, x: Tensor, m: Optional[Tensor], n_observed: int) -> Tensor:
    """K losses (K,) of x (K, B, T, 1, H, W): NeuralField.rollout for K seeds as grouped convolutions.

    The K seeds' C maps sit side by side as the K*C channels of one state (B, K*C, H, W),
    seed k in channels [k*C, (k+1)*C), so every convolution is one conv2d with groups=K and
    the time loop holds one convolution per step for all seeds, as the field's own does.
    """
    K, B, T, _, H, W = x.shape
    C, M, n_obs = field.channels, field.motor_dim, n_observed
    k_lat, k_in = field.lateral.kernel_size[0], field.input.kernel_size[0]
    w_lat = params["lateral.weight"].flatten(0, 1)  # (K*C, C, k, k)
    w_in = params["input.weight"].flatten(0, 1)  # (K*C, 1, k_in, k_in)
    w_out = params["readout.weight"].flatten(0, 1)  # (K, C, 1, 1)
    b_out = params["readout.bias"].flatten()  # (K,)

    n_in = min(n_obs, T - 1)
    seen = x[:, :, :n_in, 0].permute(1, 2, 0, 3, 4).flatten(0, 1)  # (B*n_in, K, H, W): seed k is input group k
    drive_in = F.conv2d(seen, w_in, padding=k_in // 2, groups=K).unflatten(0, (B, n_in))  # (B, n_in, K*C, H, W)
    if M:
        # The gain of every map at every step: [m_k, 1, ..., 1] for each seed k.
        ones = m.new_ones(K, B, T, C - M)
        gain = torch.cat([m, ones], dim=-1).permute(1, 2, 0, 3).flatten(2)  # (B, T, K*C)
    h = torch.zeros(B, K * C, H, W, device=x.device, dtype=x.dtype)  # (B, K*C, H, W)
    h = h.contiguous(memory_format=state_memory_format(x.device))  # as NeuralField.init_state
    preds = []
    for t in range(T - 1):
        drive = F.conv2d(F.relu(h), w_lat, padding=k_lat // 2, groups=K)  # (B, K*C, H, W)
        if t < n_in:
            drive = drive + drive_in[:, t]
        h = drive if field.dt_over_tau == 1.0 else h + field.dt_over_tau * (drive - h)  # as NeuralField.update
        if M:
            h = h * gain[:, t, :, None, None]  # (B, K*C, H, W)
        preds.append(F.conv2d(h, w_out, b_out, groups=K))  # (B, K, H, W): read out in the loop, as the field does
    preds = torch.stack(preds, dim=2)  # (B, K, T-1, H, W)
    preds = preds.transpose(0, 1)  # (K, B, T-1, H, W)
    err = preds[:, :, n_obs - 1:] - x[:, :, n_obs:, 0]  # (K, B, T - n_obs, H, W)
    return err.square().flatten(1).mean(dim=1)  # (K,)


# ---------------------------------------------------------------------------
# Per-seed gradient clipping.

@torch.no_grad()
def clip_grad_norm_per_seed_(params: Sequence[Tensor], max_norm: float) -> Tensor:
    """clip_grad_norm_ for each seed of stacked parameters (K, ...): returns the K norms (K,).

    Seed k's norm is the 2-norm over seed k's slices of every parameter (the norm of the
    per-parameter norms, as clip_grad_norm_ computes it), and its gradients are scaled by
    min(1, max_norm / (norm_k + 1e-6)): seeds never see each other's gradients.
    """
    grads = [p.grad for p in params if p.grad is not None]
    per_param = torch.stack([torch.linalg.vector_norm(g, dim=tuple(range(1, g.ndim))) for g in grads])  # (P, K)
    norms = torch.linalg.vector_norm(per_param, dim=0)  # (K,)
    scale = torch.clamp(max_norm / (norms + 1e-6), max=1.0)  # (K,)
    for g in grads:
        g.mul_(scale.view(-1, *[1] * (g.ndim - 1)))
    return norms


# ---------------------------------------------------------------------------
# On disk: one batched checkpoint for the K seeds, and each seed's run directory as fit writes it.

def _seed_adam_state(opt_state: dict, k: int) -> dict:
    """Seed k's slice of the stacked Adam state: the state_dict its own Adam would hold."""
    state = {i: {name: (v[k].clone() if torch.is_tensor(v) and v.ndim > 0 else v) for name, v in s.items()}
             for i, s in opt_state["state"].items()}
    return {"state": state, "param_groups": copy.deepcopy(opt_state["param_groups"])}


def _check_batch_state(state: dict, path: Path, seeds: list[int], identity: dict, hashes: list[str],
                       cfgs: Sequence[RunConfig], impl: str) -> None:
    """Refuse a batched checkpoint of other seeds, another model, config or implementation."""
    what = f"delete {path.parent} to train these seeds from scratch, or rerun with the seeds and config it was trained with"
    if state.get("kind") != "batched_seeds":
        raise NfwmError(f"checkpoint {path} is not a batched-seeds checkpoint: {what}")
    if list(state["seeds"]) != seeds:
        raise NfwmError(f"checkpoint {path} trains seeds {state['seeds']}, not {seeds}: {what}")
    for k, cfg in enumerate(cfgs):  # each seed as fit checks its own checkpoint
        checkpoint.check_compatible({**state, "config": state["configs"][k], "config_hash": state["config_hashes"][k]},
                                    path, config=to_dict(cfg), config_hash=hashes[k], **identity)
    if state["impl"] != impl:
        raise NfwmError(f"checkpoint {path} was trained with impl={state['impl']!r}, not {impl!r} (the two differ "
                        f"at float32 rounding, so a resume must keep it): rerun with impl={state['impl']!r}")


# ---------------------------------------------------------------------------
# The loop.

def fit_seeds(cfgs: Sequence[RunConfig], models: Sequence[WorldModel], train_datas: Sequence,
              run_dirs: Optional[Sequence[str | Path]] = None, batch_dir: Optional[str | Path] = None,
              eval_fns: Optional[Sequence[Optional[EvalFn]]] = None, impl: str = "vmap",
              progress: bool = True) -> list[dict]:
    """Train models[k] on train_datas[k] with cfgs[k], all K in lockstep; returns one summary per seed.

    cfgs must be equal except for their seed; models K freshly built copies of one
    architecture (each initialised as the caller initialises a run for fit, e.g.
    torch.manual_seed(cfg.seed) then build_model); train_datas[k].frames (N, T, 1, H, W).
    The models are trained in place.

    run_dirs (K stage directories, what fit's run_dir is) and batch_dir go together.
    With them, each run_dirs[k] gets what fit writes there: config.toml, metrics.jsonl
    (every log_every steps, with eval_fns[k]'s results every eval_every steps) and, at the
    end, checkpoint.pt in fit's format (so `fit`, `load_model` and resume treat it as a
    finished fit run); batch_dir gets the batched checkpoint of all K seeds every
    checkpoint_every steps (one file, written atomically, so a kill at any moment leaves
    the K seeds at one step). Calling again resumes from it and, on the CPU, ends with
    the weights of an uninterrupted batched run, bit for bit. Signals as in fit:
    SIGTERM / SIGUSR2 / SIGINT finish the step, checkpoint and raise TrainingInterrupted.
    Without run_dirs nothing is written and nothing can be resumed.

    Each summary has fit's keys ("stages", "wall_s", "complete", "eval", "resumed") plus
    "seed", "history" (the metrics lines) and "batch_wall_s". Wall times: the batch's
    elapsed training time is `batch_wall_s`; a seed's `wall_s` is its share, elapsed / K,
    so that per-seed times add up to the time spent.
    """
    cfgs = _check_runs(cfgs, models, train_datas, impl)
    cfg, t, K = cfgs[0], cfgs[0].train, len(cfgs)
    seeds = [c.seed for c in cfgs]
    if len(set(seeds)) != K:
        raise NfwmError(f"fit_seeds trains distinct seeds, got {seeds}")
    if (run_dirs is None) != (batch_dir is None):
        raise NfwmError("fit_seeds takes run_dirs and batch_dir together (both, or neither for an in-memory run)")
    if run_dirs is not None and len(run_dirs) != K:
        raise NfwmError(f"fit_seeds needs one run directory per seed, got {len(run_dirs)} for {K} seeds")
    if eval_fns is not None and len(eval_fns) != K:
        raise NfwmError(f"fit_seeds needs one eval_fn (or None) per seed, got {len(eval_fns)} for {K} seeds")
    eval_fns = list(eval_fns) if eval_fns is not None else [None] * K
    if t.threads > 0:
        torch.set_num_threads(t.threads)
    device = resolve_device(t.device)
    arrays = [_training_arrays(d, c) for d, c in zip(train_datas, cfgs)]
    if len({tuple(f.shape) for f, _ in arrays}) != 1 or len({m is None for _, m in arrays}) != 1:
        raise NfwmError(f"fit_seeds needs train_datas of one shape, all with motors or all without, got frames "
                        f"{[tuple(f.shape) for f, _ in arrays]} and motors {[mo is not None for _, mo in arrays]}")
    identity = dict(model_name=cfg.model.name, hparams=_plain_hparams(models[0].hparams), stages=[STAGE])
    hashes = [config_hash(c) for c in cfgs]
    dirs = None if run_dirs is None else [Path(d) for d in run_dirs]
    ckpt_path = None if batch_dir is None else Path(batch_dir) / BATCH_CHECKPOINT

    with contextlib.ExitStack() as stack:
        state = None
        if dirs is not None:
            _take_locks(stack, [*dirs, Path(batch_dir)])
            if ckpt_path.exists():
                state = checkpoint.read(ckpt_path)
                _check_batch_state(state, ckpt_path, seeds, identity, hashes, cfgs, impl)
            for c, d in zip(cfgs, dirs):
                save_config(c, d / CONFIG)
                if state is None:
                    (d / METRICS).unlink(missing_ok=True)  # lines of a batch killed before its first checkpoint
                else:
                    _truncate_metrics(d / METRICS, 0, state["step"])
            guard = stack.enter_context(_SignalGuard())
        else:
            guard = None
        if state is None:
            _seed_everything(seeds[0])  # the field draws nothing; this only fixes the RNG a resume restores
        else:
            _set_rng_state(state["rng"])
        return _train_seeds(cfgs, models, arrays, device, impl, progress, state, guard, dirs, ckpt_path,
                            eval_fns, identity, hashes)


def _train_seeds(cfgs, models, arrays, device, impl, progress, state, guard, dirs, ckpt_path, eval_fns,
                 identity, hashes) -> list[dict]:
    cfg, t, n_obs, K = cfgs[0], cfgs[0].train, cfgs[0].data.n_observed, len(cfgs)
    seeds = [c.seed for c in cfgs]
    frames = [f.to(device) for f, _ in arrays]  # K x (N, T, 1, H, W)
    motors = None if arrays[0][1] is None else [mo.to(device) for _, mo in arrays]  # K x (N, T, M)

    for model in models:
        model.to(device).train()
    # New leaf tensors {name: (K, ...)}, seed k at index k; they require grad as the models' do.
    params, _ = torch.func.stack_module_state(list(models))
    stacked = list(params.values())
    # Only the structure of model 0 is used: the stacked parameters replace its own.
    base = _BlindLoss(copy.deepcopy(models[0]).to("meta"), n_obs) if impl == "vmap" else None

    def batched_loss(x: Tensor, m: Optional[Tensor]) -> Tensor:
        if impl == "vmap":
            return _vmap_losses(base, params, x, m)  # (K,)
        return _grouped_losses(models[0], params, x, m, n_obs)  # (K,)

    def write_back() -> None:
        with torch.no_grad():
            for k, model in enumerate(models):
                for name, p in model.named_parameters():
                    p.copy_(params[name][k])

    opt = torch.optim.Adam(stacked, lr=t.lr)
    samplers = [BatchSampler(len(f), t.batch_size, derive_seed(s, "batches", STAGE)) for f, s in zip(frames, seeds)]
    accums = [_Accum() for _ in range(K)]
    histories: list[list[dict]] = [[] for _ in range(K)]
    last_evals: list[Optional[dict]] = [None] * K
    step, wall, saved_at = 0, 0.0, None
    precision = _run_precision(t.precision, device, state, ckpt_path)  # kept in the batch's checkpoint
    if state is not None:
        with torch.no_grad():
            for name, p in params.items():
                p.copy_(state["params"][name].to(device))
        opt.load_state_dict(state["optimizer_state"])
        for s, st in zip(samplers, state["sampler_states"]):
            s.load_state_dict(st)
        accums = [_Accum(a) for a in state["log_accums"]]
        histories, last_evals = [list(h) for h in state["histories"]], list(state["evals"])
        step, wall, saved_at = state["step"], state["wall_s"], state["step"]

    def summaries(complete: bool) -> list[dict]:
        out = []
        for k in range(K):
            final = histories[k][-1]["loss"] if histories[k] else None
            out.append({"seed": seeds[k], "stages": {STAGE: {"final_loss": final, "steps": step, "wall_s": wall / K,
                                                            "eval": last_evals[k]}},
                        "wall_s": wall / K, "batch_wall_s": wall, "batched_seeds": seeds, "complete": complete,
                        "eval": last_evals[k], "resumed": state is not None, "history": histories[k],
                        "precision": precision})
        return out

    def save(complete: bool) -> None:
        checkpoint.save(ckpt_path, {
            "kind": "batched_seeds", "seeds": seeds, "impl": impl,
            "model_name": identity["model_name"], "model_hparams": identity["hparams"], "stages": [STAGE],
            "configs": [to_dict(c) for c in cfgs], "config_hashes": hashes,
            "step": step, "complete": complete,
            "params": {name: p.detach().cpu() for name, p in params.items()},
            "optimizer_state": opt.state_dict(), "sampler_states": [s.state_dict() for s in samplers],
            "rng": _rng_state(), "log_accums": [a.state() for a in accums],
            "histories": histories, "evals": last_evals, "wall_s": wall, "precision": precision,
        })

    def finish() -> None:
        """Each seed's checkpoint.pt in fit's format: its run directory is a finished fit run."""
        opt_state = opt.state_dict()
        sums = summaries(True)
        for k, d in enumerate(dirs):
            summary = {key: sums[k][key] for key in ("stages", "wall_s", "complete", "eval", "batch_wall_s",
                                                      "batched_seeds", "precision")}
            checkpoint.save(d / checkpoint.FILENAME, _checkpoint_payload(
                identity, frames[k].shape[2:], 0 if motors is None else motors[k].shape[-1], to_dict(cfgs[k]),
                hashes[k], stage_index=0, stage=STAGE, step=step, complete=True,
                model_state={n: params[n][k].detach().cpu().clone() for n in params},
                optimizer_state=_seed_adam_state(opt_state, k), sampler_state=samplers[k].state_dict(),
                log_accum=accums[k].state(), wall_s=wall / K, stage_wall_s=wall / K, summary=summary))

    if state is not None and state["complete"]:
        write_back()
        if dirs is not None:
            finish()  # again: a kill may have come between the batched checkpoint and these
        return summaries(True)

    bar = tqdm(total=t.steps, initial=step, desc=f"{cfg.model.name}/{STAGE} x{K} seeds", disable=not progress,
               dynamic_ncols=True, mininterval=0.5, leave=True)
    tic = time.perf_counter()
    try:
        while step < t.steps:
            lr = lr_at(step, t)
            for group in opt.param_groups:
                group["lr"] = lr
            horizon = horizon_at(step, cfg)
            idx = [s.next().to(device) for s in samplers]  # K x (B,)
            L = n_obs + horizon
            x = torch.stack([f[i, :L] for f, i in zip(frames, idx)])  # (K, B, L, 1, H, W)
            m = None if motors is None else torch.stack([mo[i, :L] for mo, i in zip(motors, idx)])  # (K, B, L, M)
            with autocast(device, precision):
                losses = batched_loss(x, m)  # (K,)
            opt.zero_grad(set_to_none=True)
            losses.sum().backward()  # seed k's parameters appear only in losses[k]
            norms = clip_grad_norm_per_seed_(stacked, t.grad_clip if t.grad_clip > 0 else math.inf)  # (K,)
            loss_v, norm_v = torch.stack([losses.detach().float(), norms.float()]).tolist()
            bad = [k for k in range(K) if not (math.isfinite(loss_v[k]) and math.isfinite(norm_v[k]))]
            if bad:
                what = "; ".join(f"seed {seeds[k]} (cfgs[{k}]): the "
                                 + (f"loss is {loss_v[k]}" if not math.isfinite(loss_v[k])
                                    else f"gradient norm is {norm_v[k]}") for k in bad)
                kept = (f"the last good checkpoint {ckpt_path} (step {saved_at}) is kept" if saved_at is not None
                        else "no checkpoint had been written and the models keep their initial weights")
                raise NfwmError(f"training diverged at stage {STAGE!r} step {step + 1}: {what}; {kept}; lower "
                                f"train.lr (now {t.lr:g}){' or set train.grad_clip' if t.grad_clip == 0 else ''} "
                                f"and rerun")
            opt.step()
            step += 1
            for k in range(K):
                accums[k].add({"loss": loss_v[k], "grad_norm": norm_v[k], "blind_mse": loss_v[k]})

            eval_now = any(f is not None for f in eval_fns) and (
                (t.eval_every > 0 and step % t.eval_every == 0) or step == t.steps)
            if step % t.log_every == 0 or step == t.steps or eval_now:
                toc = time.perf_counter()
                wall, tic = wall + toc - tic, toc
                if eval_now:
                    write_back()
                for k in range(K):
                    record = {"stage": STAGE, "stage_index": 0, "step": step, **accums[k].means(), "lr": lr,
                              "horizon": horizon, "wall_s": round(wall / K, 3), "batch_wall_s": round(wall, 3),
                              "seeds_in_batch": K, "time": round(time.time(), 3)}
                    accums[k] = _Accum()
                    if eval_now and eval_fns[k] is not None:
                        last_evals[k] = record["eval"] = _evaluate(eval_fns[k], models[k], device)
                    histories[k].append(record)
                    if dirs is not None:
                        append_jsonl(dirs[k] / METRICS, record)
                bar.set_postfix(loss=f"{sum(h[-1]['loss'] for h in histories) / K:.3e}", h=horizon, refresh=False)
            bar.update(1)

            pending = guard is not None and guard.pending is not None
            if dirs is not None and (step == t.steps or (t.checkpoint_every > 0 and step % t.checkpoint_every == 0)
                                     or pending):
                toc = time.perf_counter()
                wall, tic = wall + toc - tic, toc
                save(complete=step == t.steps)
                saved_at = step
                if pending and step < t.steps:
                    raise TrainingInterrupted(guard.pending, ckpt_path, STAGE, step)
    finally:
        bar.close()
    write_back()
    if dirs is not None:
        finish()
        if guard.pending is not None:  # arrived after the last step: everything is written
            raise TrainingInterrupted(guard.pending, ckpt_path, STAGE, step)
    return summaries(True)
