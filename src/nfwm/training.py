"""The one training loop: every world model, every stage, checkpoints and exact resume.

`fit` trains any model with the small staged interface of `nfwm.models`:

    model.stages()                   -> ["field"] or ["vae", "lstm"]
    model.stage_parameters(stage)    -> the parameters that stage trains
    model.stage_loss(stage, frames (B, T, 1, H, W), motors (B, T, M) or None, n_observed)
                                     -> (scalar loss, {name: float})
    model.hparams                    -> the constructor kwargs

Each stage runs `train.steps` Adam steps over its own parameters (the others are
frozen), on minibatches drawn by a generator seeded from the run's seed and the
stage name, with linear warmup then a constant or cosine learning rate, gradient
clipping, and a blind-horizon curriculum that truncates each batch to
n_observed + horizon frames.

A run directory holds `checkpoint.pt` (see `nfwm.checkpoint`; what `fit` writes into it
and restores from it: `nfwm.resume`), `metrics.jsonl`
(one line every log_every steps, each with the stage's `step` and the run's `global_step`),
`config.toml` and, with train.tensorboard, `tensorboard/` (the same numbers as TensorBoard
scalars at the global step). Calling `fit` again on the same directory resumes from the
checkpoint and, on the CPU, ends with weights bit-identical to an uninterrupted run and the
same metrics lines; a finished run returns at once.

Signals: SIGTERM and SIGUSR2 (a scheduler's preemption notice) and SIGINT (Ctrl-C)
let the current step finish, write a checkpoint and raise `TrainingInterrupted`
carrying the exit status: 143 for SIGTERM/SIGUSR2 (rerun to resume: requeue-able),
130 for SIGINT. A second Ctrl-C stops at once.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import math
import random
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from . import checkpoint
from . import stage_cache as stage_cache_mod
from .config import RunConfig, TrainConfig, config_hash, from_dict, save_config, to_dict
from .io import NfwmError, append_jsonl, file_lock
from .precision import autocast, cpu_has_amx, resolve_device, resolve_precision  # noqa: F401 (the training API)
from .resume import CheckpointWriter, plain_hparams, run_precision, set_rng_state, truncate_metrics

METRICS = "metrics.jsonl"
CONFIG = "config.toml"
TENSORBOARD = "tensorboard"
LOCK = ".train.lock"
EXIT_REQUEUE = 143  # 128 + SIGTERM: the run stopped cleanly and can be requeued
EXIT_INTERRUPTED = 130  # 128 + SIGINT
SIGNAL_EXIT = {signal.SIGINT: EXIT_INTERRUPTED, signal.SIGTERM: EXIT_REQUEUE, signal.SIGUSR2: EXIT_REQUEUE}

EvalFn = Callable[[torch.nn.Module], dict]


class TrainingInterrupted(Exception):
    """A signal stopped training after a checkpoint; `exit_code` is the status to exit with."""

    def __init__(self, signum: int, checkpoint_path: Path, stage: str, step: int):
        self.signum = signum
        self.exit_code = SIGNAL_EXIT[signum]
        self.checkpoint_path = checkpoint_path
        self.stage = stage
        self.step = step
        name = signal.Signals(signum).name
        super().__init__(
            f"{name}: training stopped at stage {stage!r} step {step}, checkpoint {checkpoint_path}; "
            f"rerun the same command to resume"
        )


# ---------------------------------------------------------------------------
# Small pure pieces: seeds, schedules, the minibatch order.


def derive_seed(seed: int, *tags: str) -> int:
    """A 63-bit seed for one purpose (`tags`) of a run, independent across purposes."""
    text = ":".join([str(seed), *tags]).encode("utf-8")
    return int.from_bytes(hashlib.sha256(text).digest()[:8], "little") >> 1


def lr_at(step: int, t: TrainConfig) -> float:
    """Learning rate of the 0-based `step` of a stage: linear warmup, then constant or half cosine.
    A step past train.steps belongs to a goal extension, which runs the schedule again over
    train.goal_extend_steps (a warm restart: the cosine has reached 0 at train.steps)."""
    if step >= t.steps and t.goal_extend_steps > 0:
        step = (step - t.steps) % t.goal_extend_steps
        t = dataclasses.replace(t, steps=t.goal_extend_steps, warmup_steps=min(t.warmup_steps, t.goal_extend_steps))
    if step < t.warmup_steps:
        return t.lr * (step + 1) / t.warmup_steps
    if t.lr_schedule == "constant":
        return t.lr
    progress = (step - t.warmup_steps) / max(1, t.steps - t.warmup_steps)  # in [0, 1)
    return t.lr * 0.5 * (1.0 + math.cos(math.pi * progress))


def global_step(summary: dict, stages: list[str], stage_index: int, step: int) -> int:
    """Steps taken over all stages of a fit at `step` of stage `stage_index`: the steps every earlier
    stage took (train.steps each, more where a goal extended it), from the run's summary."""
    return sum(summary["stages"][s]["steps"] for s in stages[:stage_index]) + step


def stage_target(summary: dict, stage: str, t: TrainConfig) -> int:
    """The steps `stage` runs to: train.steps, or more once its goal extended it."""
    return summary["stages"].get(stage, {}).get("target_steps", t.steps)


def horizon_at(step: int, cfg: RunConfig) -> int:
    """Blind steps trained on at the 0-based `step` of a stage (integer linear ramp)."""
    full, t = cfg.blind_steps, cfg.train
    if t.horizon_ramp_steps == 0:
        return full
    start = min(t.horizon_start, full)
    return start + (full - start) * min(step, t.horizon_ramp_steps) // t.horizon_ramp_steps


class BatchSampler:
    """Epochs of shuffled sequence indices, cut into full minibatches (the remainder is dropped)."""

    def __init__(self, n: int, batch_size: int, seed: int):
        self.n, self.batch_size = n, batch_size
        self.generator = torch.Generator().manual_seed(seed)
        self.perm = torch.randperm(n, generator=self.generator)  # (N,)
        self.pos = 0

    def next(self) -> torch.Tensor:
        if self.pos + self.batch_size > self.n:
            self.perm = torch.randperm(self.n, generator=self.generator)
            self.pos = 0
        idx = self.perm[self.pos : self.pos + self.batch_size]  # (B,)
        self.pos += self.batch_size
        return idx

    def state_dict(self) -> dict:
        return {"generator": self.generator.get_state(), "perm": self.perm.clone(), "pos": self.pos}

    def load_state_dict(self, state: dict) -> None:
        self.generator.set_state(state["generator"])
        self.perm, self.pos = state["perm"].clone(), int(state["pos"])


# ---------------------------------------------------------------------------
# A fresh run seeds the global RNGs (dropout, VAE sampling); a resumed one restores their states
# from the checkpoint (nfwm.resume).


def _seed_everything(seed: int) -> None:
    s = derive_seed(seed, "train")
    torch.manual_seed(s)
    np.random.seed(s % 2**32)
    random.seed(s)


# ---------------------------------------------------------------------------
# Signals.


class _SignalGuard:
    """Record SIGINT / SIGTERM / SIGUSR2 for the loop to act on after the current step."""

    signals = (signal.SIGINT, signal.SIGTERM, signal.SIGUSR2)

    def __enter__(self) -> _SignalGuard:
        self.pending: int | None = None
        self.previous = {}
        # Handlers can only be installed from the main thread; elsewhere signals keep their defaults.
        if threading.current_thread() is threading.main_thread():
            for s in self.signals:
                self.previous[s] = signal.signal(s, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        if self.pending == signal.SIGINT and signum == signal.SIGINT:
            raise KeyboardInterrupt  # a second Ctrl-C: the user does not want to wait for the step
        if self.pending is None:
            self.pending = signum

    def __exit__(self, *exc) -> None:
        for s, handler in self.previous.items():
            signal.signal(s, handler if handler is not None else signal.SIG_DFL)


# ---------------------------------------------------------------------------
# The loop.


def _training_arrays(train_data, cfg: RunConfig):
    frames = getattr(train_data, "frames", None)
    motors = getattr(train_data, "motors", None)
    if not isinstance(frames, torch.Tensor) or frames.ndim != 5 or not frames.is_floating_point():
        raise NfwmError(
            f"train_data.frames must be a float tensor (N, T, C, H, W), got "
            f"{getattr(frames, 'shape', type(frames).__name__)}"
        )
    N, T = frames.shape[:2]
    if T < cfg.data.seq_len:
        raise NfwmError(
            f"train_data has {T} frames per sequence but data.seq_len={cfg.data.seq_len}: regenerate the data"
        )
    if N < cfg.train.batch_size:
        raise NfwmError(f"train_data has {N} sequences, fewer than train.batch_size={cfg.train.batch_size}")
    if motors is not None and (not isinstance(motors, torch.Tensor) or motors.ndim != 3 or motors.shape[:2] != (N, T)):
        raise NfwmError(
            f"train_data.motors must be None or a tensor ({N}, {T}, M), got {getattr(motors, 'shape', motors)}"
        )
    frames = frames[:, : cfg.data.seq_len]  # (N, T, C, H, W)
    motors = None if motors is None else motors[:, : cfg.data.seq_len]  # (N, T, M)
    return frames, motors


class _Accum:
    """Running sums for the averages of the next metrics line."""

    def __init__(self, state: dict | None = None):
        self.sums: dict = dict(state["sums"]) if state else {}
        self.count: int = state["count"] if state else 0

    def add(self, values: dict) -> None:
        for k, v in values.items():
            self.sums[k] = self.sums.get(k, 0.0) + v
        self.count += 1

    def means(self) -> dict:
        return {k: v / max(1, self.count) for k, v in self.sums.items()}

    def state(self) -> dict:
        return {"sums": dict(self.sums), "count": self.count}


def _as_float_logs(logs: dict, where: str) -> dict:
    try:
        return {str(k): float(v) for k, v in (logs or {}).items()}
    except (TypeError, ValueError):
        raise NfwmError(f"{where}: the logs of stage_loss must map names to numbers, got {logs!r}") from None


def _aside(fn, model: torch.nn.Module, device: torch.device):
    """fn(model) without gradients, the training's random streams (torch, NumPy, random) left
    where they were and the model back in train mode: what a run does between its steps."""
    devices = [device.index or 0] if device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices), torch.no_grad():
        state = (np.random.get_state(), random.getstate())
        try:
            return fn(model)
        finally:
            np.random.set_state(state[0])
            random.setstate(state[1])
            model.train()


def _evaluate(eval_fn: EvalFn, model: torch.nn.Module, device: torch.device) -> dict:
    """Run eval_fn without touching the training RNG streams or the model's train mode."""
    out = _aside(eval_fn, model, device)
    if not isinstance(out, dict):
        raise NfwmError(f"eval_fn must return a dict of numbers, got {type(out).__name__}")
    return {
        str(k): (float(v) if isinstance(v, (int, float, torch.Tensor, np.floating, np.integer)) else v)
        for k, v in out.items()
    }


def _plateau_check(plateau_fn, model, device, step: int, checks: list, t: TrainConfig) -> dict:
    """The plateau measure at `step` (`train.plateau_every`; taken as an evaluation is) and whether
    it ends the stage: a rise under train.plateau_min_gain since the previous one (the stage's
    first measurement never does)."""
    value = float(_aside(plateau_fn, model, device))
    if not math.isfinite(value):
        raise NfwmError(f"the plateau measure (train.plateau_every) returned {value}: it must be a finite number")
    gain = None if not checks else value - checks[-1]["value"]
    return {"step": step, "value": value, "gain": gain, "stop": gain is not None and gain < t.plateau_min_gain}


def _take_locks(stack: contextlib.ExitStack, run_dirs) -> None:
    """Hold each directory's training lock for the stack's life; refuse one another process holds."""
    for d in run_dirs:
        d.mkdir(parents=True, exist_ok=True)
        if not stack.enter_context(file_lock(d / LOCK)):
            raise NfwmError(f"another process is training in {d}: wait for it, or use another run directory")


def fit(
    model: torch.nn.Module,
    cfg: RunConfig,
    run_dir: str | Path,
    train_data,
    eval_fn: EvalFn | None = None,
    progress: bool = True,
    validation=None,
    stage_cache: str | Path | None = None,
    stop_at_step: int | None = None,
    plateau_fn: Callable[[torch.nn.Module], float] | None = None,
) -> dict:
    """Train every stage of `model` (resuming from run_dir/checkpoint.pt); returns the final logs.

    validation: held-out frames (N, T, 1, H, W), or a Rollout, on which a stage's goal
    (`model.stage_goal`) is checked at the end of its steps; a stage short of its goal trains
    train.goal_extend_steps more, up to train.goal_max_extensions times. None: no goal is checked.
    stage_cache: a folder of trained first stages (`nfwm.stage_cache`): a model that shares its
    first stage with other models (`model.shared_stage`) keeps it there at the end of that stage,
    and a fresh run starts from a matching one instead of training it (its summary then names
    the entry under "shared"). None: neither.
    stop_at_step: stop once the fit's global step reaches this, with a checkpoint there, as a run
    killed at that step stops: the summary is not complete, and a later fit without it goes on to
    the same weights as one that never stopped. A checkpoint at or past it returns at once.
    plateau_fn: the stage's measure on held-out validation data (model -> a number, higher
    better) that `train.plateau_every` stops a stage on; required when that is set.

    Returns {"stages": {stage: {"final_loss", "steps", "target_steps", "wall_s", "eval", "goal"}},
    "wall_s", "resumed", "complete": True, "eval": the last evaluation or None}; "goal" lists every
    check of the stage's goal ({"step", "measure", "value", "target", "met"}), empty without one;
    with train.plateau_every, "plateau" lists every measurement ({"step", "value", "gain", "stop"})
    and "stopped_at" is the step a plateau ended the stage at (None: it ran its steps).
    """
    cfg = from_dict(to_dict(cfg), source="the config passed to fit")  # types and ranges, for hand-built configs
    if stop_at_step is not None and (
        isinstance(stop_at_step, bool) or not isinstance(stop_at_step, int) or stop_at_step < 1
    ):
        raise NfwmError(f"fit: stop_at_step must be an integer >= 1 or None, got {stop_at_step!r}")
    t = cfg.train
    if t.plateau_every > 0 and plateau_fn is None:
        raise NfwmError(
            f"train.plateau_every={t.plateau_every} needs a validation measure to stop on, and this run's "
            "stages have none (a catching run's policy stage has one: extra.policy.plateau_every); set it to 0"
        )
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    if t.threads > 0:
        torch.set_num_threads(t.threads)
    device = resolve_device(t.device)
    writer_class = summary_writer_class() if t.tensorboard else None  # a missing package fails here
    frames, motors = _training_arrays(train_data, cfg)
    if validation is not None:
        validation = getattr(validation, "frames", validation).to(device)  # (N, T, 1, H, W)
    stages = list(model.stages())
    if not stages or len(set(stages)) != len(stages) or not all(isinstance(s, str) for s in stages):
        raise NfwmError(f"model.stages() must be distinct stage names, got {stages!r}")
    ckpt_path, metrics_path = run_dir / checkpoint.FILENAME, run_dir / METRICS
    identity = dict(model_name=cfg.model.name, hparams=plain_hparams(getattr(model, "hparams", {})), stages=stages)
    cfg_dict, cfg_hash = to_dict(cfg), config_hash(cfg)

    with contextlib.ExitStack() as stack:
        _take_locks(stack, [run_dir])
        state = None
        if ckpt_path.exists():
            state = checkpoint.read(ckpt_path)
            checkpoint.check_compatible(state, ckpt_path, config=cfg_dict, config_hash=cfg_hash, **identity)
        share, shared_lines = None, None
        # The key hashes the training data: only a run that has not left its first stage needs it.
        if stage_cache is not None and len(stages) > 1 and (state is None or state["stage_index"] == 0):
            key = stage_cache_mod.key(model, cfg_dict, stages[0], frames, motors, validation, device)
            if key is not None:
                share = functools.partial(stage_cache_mod.store, stage_cache, key, ckpt_path, metrics_path)
                found = stage_cache_mod.load(stage_cache, key) if state is None else None
                if found is not None:
                    state, shared_lines, entry = found
                    state["summary"]["stages"][stages[0]]["shared"] = entry.name
        model.to(device)
        if state is not None:
            model.load_state_dict(state["model_state"])
            if state["complete"]:
                return {**state["summary"], "resumed": True}
            at = global_step(state["summary"], stages, state["stage_index"], state["step"])
            if stop_at_step is not None and at >= stop_at_step:
                return {**state["summary"], "resumed": True}
            set_rng_state(state["rng"])
            truncate_metrics(metrics_path, state["stage_index"], state["step"])
        else:
            _seed_everything(cfg.seed)
            metrics_path.unlink(missing_ok=True)  # lines of a run killed before its first checkpoint
        save_config(cfg, run_dir / CONFIG)
        board = _tensorboard(stack, writer_class, run_dir, state, stages) if t.tensorboard else None
        log = MetricsLog(metrics_path, board)
        if shared_lines is not None:  # the shared first stage's lines, as if this run had trained it
            metrics_path.unlink(missing_ok=True)
            for record in shared_lines:
                log.write(record)
        frames = frames.to(device)  # (N, T, C, H, W)
        motors = None if motors is None else motors.to(device)  # (N, T, M)
        motor_dim = 0 if motors is None else motors.shape[-1]
        writer = CheckpointWriter(ckpt_path, identity, frames.shape[2:], motor_dim, cfg_dict, cfg_hash)
        with _SignalGuard() as guard:
            summary = _train(
                model,
                cfg,
                stages,
                frames,
                motors,
                device,
                state,
                guard,
                eval_fn,
                validation,
                progress,
                log,
                writer,
                share,
                stop_at_step,
                plateau_fn,
            )
            if guard.pending is not None:  # arrived after the last step: the checkpoint is complete
                raise TrainingInterrupted(guard.pending, ckpt_path, stages[-1], summary["stages"][stages[-1]]["steps"])
    return {**summary, "resumed": state is not None}


def _optimizer_step(model, opt, params, stage, x, m, n_obs, device, precision, t) -> tuple[float, float, dict]:
    """One Adam step of `stage` on the batch x (B, T, C, H, W): its loss, gradient norm (before
    clipping) and logs. A non-finite loss or norm is returned before the weights change."""
    with autocast(device, precision):
        loss, logs = model.stage_loss(stage, x, m, n_obs)
    if not isinstance(loss, torch.Tensor) or loss.ndim != 0:
        raise NfwmError(f"model.stage_loss({stage!r}) must return a scalar tensor loss")
    opt.zero_grad(set_to_none=True)
    loss.backward()
    grad_norm = torch.nn.utils.clip_grad_norm_(params, t.grad_clip if t.grad_clip > 0 else math.inf)
    loss_v, norm_v = torch.stack([loss.detach().float(), grad_norm.detach().float().to(loss.device)]).tolist()
    if math.isfinite(loss_v) and math.isfinite(norm_v):
        opt.step()
    return loss_v, norm_v, logs


def _diverged(
    loss_v: float, norm_v: float, stage: str, step: int, t: TrainConfig, ckpt_path: Path, saved_at
) -> NfwmError:
    """The one-line error of a diverged step: what was not finite, what is kept, what to change."""
    what = f"loss is {loss_v}" if not math.isfinite(loss_v) else f"gradient norm is {norm_v}"
    kept = (
        f"the last good checkpoint {ckpt_path} (stage {saved_at[0]!r} step {saved_at[1]}) is kept"
        if saved_at is not None
        else "no checkpoint had been written yet"
    )
    return NfwmError(
        f"training diverged: the {what} at stage {stage!r} step {step}; {kept}; "
        f"lower train.lr (now {t.lr:g}){' or set train.grad_clip' if t.grad_clip == 0 else ''} and rerun"
    )


def _begin_stage(model, stage: str, si: int, n_sequences: int, cfg: RunConfig, state: dict | None):
    """A stage's parameters, optimiser, sampler, step, log sums and wall time: fresh, or where the
    checkpoint `state` left them if it stopped inside this stage."""
    t = cfg.train
    params = list(model.stage_parameters(stage))
    if not params or not {id(p) for p in params} <= {id(p) for p in model.parameters()}:
        raise NfwmError(f"model.stage_parameters({stage!r}) must be a non-empty list of the model's parameters")
    opt = torch.optim.Adam(params, lr=t.lr)
    sampler = BatchSampler(n_sequences, t.batch_size, derive_seed(cfg.seed, "batches", stage))
    if state is None or state["stage_index"] != si:
        return params, opt, sampler, 0, _Accum(), 0.0
    opt.load_state_dict(state["optimizer_state"])
    sampler.load_state_dict(state["sampler_state"])
    return params, opt, sampler, state["step"], _Accum(state["log_accum"]), state["stage_wall_s"]


def _progress_bar(
    cfg: RunConfig, stage: str, si: int, n_stages: int, step: int, target: int, precision: str, progress: bool
):
    """The tqdm bar of stage `si` (0-based) of `n_stages`, from `step` to `target`; disabled without `progress`."""
    return tqdm(
        total=target,
        initial=step,
        desc=f"{cfg.model.name}/{stage} [{si + 1}/{n_stages}]" + (" bf16" if precision == "bfloat16" else ""),
        disable=not progress,
        dynamic_ncols=True,
        mininterval=0.5,
        leave=True,
    )


def _metrics_line(
    stage: str, si: int, step: int, global_step: int, means: dict, lr: float, horizon: int, wall: float
) -> dict:
    """One metrics.jsonl line: where training stands (the stage's step and the fit's global step),
    the log averages `means` since the last line, the learning rate and blind horizon of this step,
    the wall time so far and the time of day."""
    return {
        "stage": stage,
        "stage_index": si,
        "step": step,
        "global_step": global_step,
        **means,
        "lr": lr,
        "horizon": horizon,
        "wall_s": round(wall, 3),
        "time": round(time.time(), 3),
    }


# ---------------------------------------------------------------------------
# Logging: metrics.jsonl, and the same numbers as TensorBoard scalars.

RUN_SCALARS = ("lr", "horizon", "wall_s")
"""Numbers of a metrics line drawn as one curve over the whole fit; the others go under "{stage}/"."""
NOT_SCALARS = ("stage", "stage_index", "step", "global_step", "time")


def summary_writer_class():
    """torch's TensorBoard SummaryWriter, or a one-line NfwmError naming the package to install."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        raise NfwmError(
            "train.tensorboard = true needs the tensorboard package: pip install tensorboard "
            "(or pip install nfwm[tensorboard]), or set train.tensorboard = false"
        ) from None
    return SummaryWriter


def scalars(record: dict) -> dict[str, float]:
    """The numbers of a metrics line under TensorBoard names: "lr", "horizon", "wall_s" as they are,
    the others under "{stage}/", nested dicts flattened with "/" ("field/eval/test_blind_mse")."""
    out = {}

    def add(prefix: str, d: dict) -> None:
        for k, v in d.items():
            if isinstance(v, dict):
                add(f"{prefix}{k}/", v)
            elif isinstance(v, (int, float)) and not isinstance(v, bool):
                out[f"{prefix}{k}"] = float(v)

    add("", {k: v for k, v in record.items() if k in RUN_SCALARS})
    add(f"{record['stage']}/", {k: v for k, v in record.items() if k not in RUN_SCALARS + NOT_SCALARS})
    return out


class MetricsLog:
    """Appends each metrics line to metrics.jsonl and, given a SummaryWriter `board`, writes its
    scalars at the line's global step (flushed at once, so a killed run loses none before its checkpoint)."""

    def __init__(self, path: Path, board=None):
        self.path, self.board = path, board

    def write(self, record: dict) -> None:
        append_jsonl(self.path, record)
        if self.board is not None:
            for name, value in scalars(record).items():
                self.board.add_scalar(name, value, record["global_step"])
            self.board.flush()


def _tensorboard(stack: contextlib.ExitStack, writer_class, run_dir: Path, state: dict | None, stages: list[str]):
    """The run's SummaryWriter, closed with the stack. purge_step hides the scalars that a killed run
    wrote after its checkpoint (they are written again) or, for a fresh run, every older one."""
    purge = 0 if state is None else global_step(state["summary"], stages, state["stage_index"], state["step"]) + 1
    board = writer_class(log_dir=str(run_dir / TENSORBOARD), purge_step=purge)
    stack.callback(board.close)
    return board


def _goal_check(model, stage: str, step: int, validation, t: TrainConfig, target: int) -> tuple[dict | None, int]:
    """At the end of a stage's steps: its goal on the validation frames (None: no goal or no
    validation data) and the steps it now runs to (goal_extend_steps more if it fell short)."""
    goal = None if validation is None else model.stage_goal(stage, validation)
    if goal is None:
        return None, target
    goal = {"step": step, **{k: goal[k] for k in ("measure", "value", "target", "met")}}
    if not goal["met"] and target < t.steps + t.goal_extend_steps * t.goal_max_extensions:
        return goal, target + t.goal_extend_steps
    if not goal["met"]:
        print(
            f"nfwm: warning: stage {stage!r} ended short of its goal after {step} steps: {goal['measure']} "
            f"{goal['value']:.4g} > {goal['target']:.4g} (raise train.goal_max_extensions to train it on)",
            file=sys.stderr,
        )
    return goal, target


def _train(
    model,
    cfg,
    stages,
    frames,
    motors,
    device,
    state,
    guard,
    eval_fn,
    validation,
    progress,
    log,
    writer,
    share,
    stop_at,
    plateau_fn=None,
) -> dict:
    t, n_obs, ckpt_path = cfg.train, cfg.data.n_observed, writer.path
    summary = dict(state["summary"]) if state else {"stages": {}, "wall_s": 0.0, "complete": False, "eval": None}
    precision = summary["precision"] = run_precision(t.precision, device, summary if state else None, ckpt_path)
    wall = state["wall_s"] if state else 0.0
    first, saved_at = 0, None  # saved_at: (stage, step) of the checkpoint on disk
    if state is not None:
        done = state["step"] >= stage_target(summary, state["stage"], t)
        first = state["stage_index"] + (1 if done else 0)
        saved_at = (state["stage"], state["step"])
    model.train()
    for si in range(first, len(stages)):
        stage, last_eval = stages[si], None
        params, opt, sampler, step, accum, stage_wall = _begin_stage(model, stage, si, len(frames), cfg, state)
        # A stage the summary has not seen yet runs train.steps with no goal checked so far.
        target = stage_target(summary, stage, t)
        goals = list(summary["stages"].get(stage, {}).get("goal", []))
        checks = list(summary["stages"].get(stage, {}).get("plateau", []))  # (a resumed stage keeps its own)
        stopped_at = None  # a plateau ends its stage with a checkpoint, so no resumed stage has stopped
        offset = global_step(summary, stages, si, 0)
        ids = {id(p) for p in params}
        # Freeze what this stage does not train: no gradients are computed for it at all.
        flags = {p: p.requires_grad for p in model.parameters()}
        for p in model.parameters():
            p.requires_grad_(id(p) in ids)
        bar = _progress_bar(cfg, stage, si, len(stages), step, target, precision, progress)
        tic = time.perf_counter()
        try:
            while step < target:
                lr = lr_at(step, t)
                for group in opt.param_groups:
                    group["lr"] = lr
                horizon = horizon_at(step, cfg)
                idx = sampler.next()  # (B,)
                x = frames[idx.to(device), : n_obs + horizon]  # (B, n_obs + horizon, C, H, W)
                m = None if motors is None else motors[idx.to(device), : n_obs + horizon]  # (B, n_obs + horizon, M)
                loss_v, norm_v, logs = _optimizer_step(model, opt, params, stage, x, m, n_obs, device, precision, t)
                if not (math.isfinite(loss_v) and math.isfinite(norm_v)):
                    raise _diverged(loss_v, norm_v, stage, step + 1, t, ckpt_path, saved_at)
                step += 1
                accum.add({"loss": loss_v, "grad_norm": norm_v, **_as_float_logs(logs, f"stage {stage!r}")})
                check = None
                if t.plateau_every > 0 and step % t.plateau_every == 0 and step < target:
                    check = _plateau_check(plateau_fn, model, device, step, checks, t)
                    checks.append(check)
                    if check["stop"]:  # the stage ends here, its schedule that of its full steps
                        target = stopped_at = step

                end_of_block = step == target  # of train.steps, of a goal extension, or a plateau
                eval_now = eval_fn is not None and ((t.eval_every > 0 and step % t.eval_every == 0) or end_of_block)
                if step % t.log_every == 0 or end_of_block or eval_now or check is not None:
                    toc = time.perf_counter()
                    wall, stage_wall, tic = wall + toc - tic, stage_wall + toc - tic, toc
                    record = _metrics_line(stage, si, step, offset + step, accum.means(), lr, horizon, wall)
                    accum = _Accum()
                    if eval_now:
                        last_eval = record["eval"] = _evaluate(eval_fn, model, device)
                    if check is not None:
                        record["plateau"] = check
                    if end_of_block and stopped_at is None:
                        goal, target = _goal_check(model, stage, step, validation, t, target)
                        if goal is not None:
                            goals.append(goal)
                            record["goal"] = goal
                            bar.total = target
                    log.write(record)
                    bar.set_postfix(loss=f"{record['loss']:.3e}", h=horizon, refresh=False)
                    summary["stages"][stage] = {
                        "final_loss": record["loss"],
                        "steps": step,
                        "target_steps": target,
                        "wall_s": stage_wall,
                        "eval": last_eval,
                        "goal": goals,
                    }
                    if t.plateau_every > 0:
                        summary["stages"][stage].update(plateau=checks, stopped_at=stopped_at)
                bar.update(1)
                stop_now = stop_at is not None and offset + step >= stop_at

                if (
                    end_of_block
                    or (t.checkpoint_every > 0 and step % t.checkpoint_every == 0)
                    or guard.pending is not None
                    or stop_now
                ):
                    toc = time.perf_counter()
                    wall, stage_wall, tic = wall + toc - tic, stage_wall + toc - tic, toc
                    complete = si == len(stages) - 1 and step == target
                    if step == target:
                        summary["stages"][stage]["wall_s"] = stage_wall
                        summary.update(wall_s=wall, complete=complete, eval=last_eval or summary["eval"])
                    writer.save(model, opt, sampler, accum, si, stage, step, complete, wall, stage_wall, summary)
                    saved_at = (stage, step)
                    if share is not None and si == 0 and step == target:
                        share()  # the end of a first stage that other models train the same way
                    if guard.pending is not None and not complete:
                        raise TrainingInterrupted(guard.pending, ckpt_path, stage, step)
                if stop_now and not summary["complete"]:
                    return summary
        finally:
            bar.close()
            for p, flag in flags.items():
                p.requires_grad_(flag)
    return summary
