"""Distance to the machine's limit: the neural field's training step against the matmul rate.

    python bench/throughput.py                                  # ballistic + quick arm, 1 and 2 threads
    python bench/throughput.py --compile --paper                # also torch.compile, and the paper-size arm
    python bench/throughput.py --threads 1 2 4 --repeat 5       # more threads, more repeats
    python bench/throughput.py --device cuda --amp --compile --paper

The matmul rate: `a @ b` of two n x n matrices (--matmul-n: 2048 on the CPU, 8192 on CUDA),
GFLOP/s = 2 n^3 / t, at each thread count; on CUDA the TF32 rate when cuDNN may use TF32, with
--amp the bf16 rate. It is timed again once in every round of the repeats, beside the steps, and
the best of all is the reference (`matmul_reference_gflops`): the shared machine's speed drifts.
The step: forward and backward of `stage_loss("field", ...)` over the full blind horizon (no
optimiser step) on real frames of ballistic and arm_quick (quick preset) and arm_paper (45 x 120,
--paper). `lateral_conv_forward` times the convolution K alone, S times, in the state's layout.

FLOPs are counted analytically (multiply-adds count 2; element-wise work is left out), with B the
batch, T the frames, S = T - 1 the updates, C the channels, k = 7 the lateral kernel, k_in = 7 the
input kernel, n_in = min(n_observed, S) the observed frames and H x W the frame:

    lateral  L = 2 B S C^2 k^2 H W       the C x C, 7 x 7 convolution K, once per update
    input    I = 2 B n_in C k_in^2 H W   W_in on the observed frames
    readout  R = 2 B S C H W             the 1 x 1 readout W_out
    forward  = L + I + R
    step     = 3 L + 2 I + 3 R           backward: input and weight grads for K and W_out, weight only for W_in

GFLOP/s = step FLOPs / seconds per step; `ratio_to_matmul` divides it by the reference.

Variants, timed side by side with the plain step (`eager`), their repeats interleaved; for a
choice the model keeps, its speed-up is the variant's time over eager's:

    contiguous             the state in NCHW (NeuralField keeps it channels_last on the CPU, NCHW on AVX2)
    channels_last          the state in channels_last
    channels_last_weights  the weights in channels_last too, beside the state
    compile                (--compile) torch.compile of NeuralField.update; compile time reported apart
    euler_full             (--tried) h + (dt/tau)(drive - h), where NeuralField.update takes h = drive at dt/tau = 1
    readout_after          (--tried) the readout once over all states stacked after the loop, not inside it
    former                 (--tried) contiguous and readout_after together: the rollout before both changes

--threads sets torch's thread count (CPU; default 1 2); --amp runs the step under bfloat16
autocast; CUDA is synchronised around every step. Prints one JSON object.

`gflop_per_step_counted` beside the analytic count is what `torch.utils.flop_counter` counts
in one eager step (convolutions and matmuls, forward and backward): a check of the formulas.

--jobs times the other training steps of `make reproduce` the same way (bench/precision.py's
jobs at the quick preset's sizes: the catch predictor, the policy through the physics simulator
or a frozen world model and catch predictor): forward and backward of the stage's loss, the
frozen modules frozen as `fit` freezes them, FLOPs counted by `torch.utils.flop_counter` (no
analytic count: the policy's backward runs through the frozen modules for input gradients
only), with the same matmul reference, in `other_steps`.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time
import types

import torch
from torch.nn import functional as F
from torch.utils.flop_counter import FlopCounterMode

from _common import cpu_model, sync
from nfwm.config import resolve
from nfwm.data import generate
from nfwm.models import build_model, count_parameters
from nfwm.models.neural_field import state_memory_format
from nfwm.worlds import make_world
from precision import JOBS, build_job

# name -> (preset, experiment, world, batch, frames); batch or frames None: the preset's.
CONFIGS = {
    "ballistic": ("quick", "prediction", "ballistic", None, None),
    "arm_quick": ("quick", "catching", "arm", None, None),
    "arm_paper": ("paper", "catching", "arm", 8, None),
}


def field_flops(B: int, T: int, C: int, H: int, W: int, k: int, k_in: int, n_observed: int) -> dict:
    """Analytic FLOPs of one forward and one training step (forward + backward), see the docstring."""
    S = T - 1
    n_in = min(n_observed, S)
    lateral = 2 * B * S * C * C * k * k * H * W
    inp = 2 * B * n_in * C * k_in * k_in * H * W
    readout = 2 * B * S * C * H * W
    return {
        "lateral": lateral,
        "input": inp,
        "readout": readout,
        "forward": lateral + inp + readout,
        "step": 3 * lateral + 2 * inp + 3 * readout,
    }


def matmul_rate(
    n: int, repeat: int, device: torch.device, dtype: torch.dtype = torch.float32, tf32: bool = False
) -> float:
    """Best GFLOP/s of an n x n matmul."""
    if device.type == "cuda":
        previous = torch.backends.cuda.matmul.allow_tf32
        torch.backends.cuda.matmul.allow_tf32 = tf32
    try:
        g = torch.Generator(device=device).manual_seed(0)
        a = torch.randn(n, n, device=device, dtype=dtype, generator=g)
        b = torch.randn(n, n, device=device, dtype=dtype, generator=g)
        out = torch.empty(n, n, device=device, dtype=dtype)
        torch.mm(a, b, out=out)  # warm up
        sync(device)
        best = math.inf
        for _ in range(max(1, repeat)):
            t0 = time.perf_counter()
            torch.mm(a, b, out=out)
            sync(device)
            best = min(best, time.perf_counter() - t0)
        return 2 * n**3 / best / 1e9
    finally:
        if device.type == "cuda":
            torch.backends.cuda.matmul.allow_tf32 = previous


def _readout_after_rollout(model, frames, motors=None, n_observed=3, return_states=False):
    """NeuralField.rollout with the readout once over all stacked states, after the loop (the former rollout)."""
    B, T = model.check_inputs(frames, motors, n_observed)
    n_in = min(n_observed, T - 1)
    drive_in = model.input(frames[:, :n_in].flatten(0, 1)).unflatten(0, (B, n_in))  # (B, n_in, C, H, W)
    h = model.init_state(B, frames.device)
    hs = []
    for t in range(T - 1):
        h = model.update(h, drive_in[:, t] if t < n_in else None, motors[:, t] if model.motor_dim else None)
        hs.append(h)
    hs = torch.stack(hs, dim=1)  # (B, T-1, C, H, W)
    preds = model.readout(hs.flatten(0, 1)).unflatten(0, (B, T - 1))  # (B, T-1, 1, H, W)
    return (preds, hs) if return_states else preds


def _euler_full_update(model, h, drive_in, motor):
    """NeuralField.update with the full Euler step at every dt/tau (the update before the shortcut)."""
    drive = model.lateral(F.relu(h))
    if drive_in is not None:
        drive = drive + drive_in
    h = h + model.dt_over_tau * (drive - h)
    if model.motor_dim:
        ones = motor.new_ones(motor.shape[0], model.channels - model.motor_dim)
        h = h * torch.cat([motor, ones], dim=1)[:, :, None, None]
    return h


class TimedStep:
    """A training step to time: step() runs it on self.device."""

    def timed_step(self) -> float:
        sync(self.device)
        t0 = time.perf_counter()
        self.step()
        sync(self.device)
        return time.perf_counter() - t0


class Case(TimedStep):
    """One neural field, its batch and one way of running its training step."""

    def __init__(self, name: str, variant: str, spec: dict, device: torch.device, amp: bool):
        self.name, self.variant, self.device, self.amp = name, variant, device, amp
        torch.manual_seed(0)
        model = build_model(
            "neural_field", frame_shape=spec["frame_shape"], motor_dim=spec["motor_dim"], **spec["kwargs"]
        ).to(device)
        self.frames = spec["frames"].to(device)  # (B, T, 1, H, W)
        self.motors = None if spec["motors"] is None else spec["motors"].to(device)  # (B, T, M)
        self.n_observed = spec["n_observed"]
        if variant in ("readout_after", "former"):
            model.rollout = types.MethodType(_readout_after_rollout, model)
        if variant == "channels_last_weights":
            model = model.to(memory_format=torch.channels_last)
        state_layout = {
            "contiguous": torch.contiguous_format,
            "channels_last": torch.channels_last,
            "former": torch.contiguous_format,
            "channels_last_weights": torch.channels_last,
        }.get(variant)
        if state_layout is not None:  # the state's layout, whatever the device's default
            init_state = model.init_state
            model.init_state = lambda batch, device=None: init_state(batch, device).contiguous(
                memory_format=state_layout
            )
        elif variant == "compile":
            torch._dynamo.reset()  # compiled CPU kernels fix their thread count when generated
            model.update = torch.compile(model.update)
        elif variant == "euler_full":
            model.update = types.MethodType(_euler_full_update, model)
        self.model = model

    def step(self) -> None:
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.amp):
            loss, _ = self.model.stage_loss("field", self.frames, self.motors, self.n_observed)
        self.model.zero_grad(set_to_none=True)
        loss.backward()
        self.loss = float(loss.detach())


def counted_flops(step) -> int:
    """FLOPs torch.utils.flop_counter counts in one call of step() (forward and backward)."""
    with FlopCounterMode(display=False) as counter:
        step()
    return int(counter.get_total_flops())


class JobCase(TimedStep):
    """Another training step of make reproduce (a bench/precision.py job): forward and backward of
    its one stage's loss, what the stage does not train frozen, as fit freezes it."""

    def __init__(self, job: str, device: torch.device, amp: bool):
        self.device, self.amp = device, amp
        self.model, self.batch, _ = build_job(job, device)
        (self.stage,) = self.model.stages()
        trained = {id(p) for p in self.model.stage_parameters(self.stage)}
        for p in self.model.parameters():
            p.requires_grad_(id(p) in trained)

    def step(self) -> None:
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.amp):
            loss, _ = self.model.stage_loss(self.stage, *self.batch)
        self.model.zero_grad(set_to_none=True)
        loss.backward()


def run_jobs(jobs: list[str], threads: int, repeat: int, device, amp: bool, reference_gflops: float, reference):
    """The other jobs' steps at one thread count, interleaved, against the best matmul reference."""
    torch.set_num_threads(threads)
    cases = {j: JobCase(j, device, amp) for j in jobs}
    flops = {j: counted_flops(c.step) for j, c in cases.items()}  # also the warm-up
    times = {j: math.inf for j in jobs}
    for _ in range(max(1, repeat)):
        for j, c in cases.items():
            times[j] = min(times[j], c.timed_step())
        reference_gflops = max(reference_gflops, reference())
    return [
        {
            "job": j,
            "stage": cases[j].stage,
            "threads": threads,
            "seconds_per_step": round(times[j], 4),
            "gflop_per_step_counted": round(flops[j] / 1e9, 3),
            "gflops": round(flops[j] / times[j] / 1e9, 2),
            "ratio_to_matmul": round(flops[j] / times[j] / 1e9 / reference_gflops, 3),
            "matmul_reference_gflops": round(reference_gflops, 1),
        }
        for j in jobs
    ]


def lateral_conv_rate(spec: dict, repeat: int, device: torch.device, amp: bool) -> dict:
    """Forward of the lateral convolution alone, S times on a (B, C, H, W) map, under no_grad."""
    B, T = spec["frames"].shape[:2]
    C, (_, H, W) = spec["kwargs"].get("channels", 16), spec["frame_shape"]
    k = spec["kwargs"].get("kernel_size", 7)
    conv = torch.nn.Conv2d(C, C, k, padding=k // 2, bias=False).to(device)
    # the state's layout
    x = torch.rand(B, C, H, W, device=device).contiguous(memory_format=state_memory_format(device))
    flops = 2 * B * (T - 1) * C * C * k * k * H * W
    best = math.inf
    with torch.no_grad(), torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
        conv(x)
        for _ in range(max(1, repeat)):
            sync(device)
            t0 = time.perf_counter()
            for _ in range(T - 1):
                conv(x)
            sync(device)
            best = min(best, time.perf_counter() - t0)
    return {"seconds": round(best, 4), "gflops": round(flops / best / 1e9, 2)}


def make_spec(name: str, paper_batch: int) -> dict:
    preset, experiment, world_name, batch, seq_len = CONFIGS[name]
    cfg = resolve(preset, experiment, world_name, "neural_field")
    if name == "arm_paper":
        batch = paper_batch
    B, T = batch or cfg.train.batch_size, seq_len or cfg.data.seq_len
    world = make_world(world_name, **cfg.data.world)
    r = generate(world, B, T, seed=0, actions="babbling" if world.action_dim else None)
    return {
        "frame_shape": world.frame_shape,
        "motor_dim": world.action_dim,
        "kwargs": dict(cfg.model.kwargs),
        "frames": r.frames,
        "motors": r.motors,
        "n_observed": cfg.data.n_observed,
        "batch": B,
        "seq_len": T,
    }


def run_config(
    name: str,
    spec: dict,
    variants: list[str],
    threads: int,
    repeat: int,
    device: torch.device,
    amp: bool,
    reference_gflops: float,
    reference,
) -> tuple[list[dict], dict, float]:
    """Every variant's step at one thread count, and the lateral convolution alone.

    `reference()` times one matmul at the reference precision; it runs once in every round
    of the repeats, beside the steps, and the best rate of all (with `reference_gflops`, the
    rate measured at the start) is the one the ratios divide by: on a shared machine whose
    speed drifts, a reference measured once, at another moment, can make a ratio exceed 1.
    Returns (rows, lateral conv row, the reference used).
    """
    torch.set_num_threads(threads)
    flops = spec["flops"]
    cases, first, failed = {}, {}, {}
    for v in variants:
        try:
            case = Case(name, v, spec, device, amp)
            first[v] = case.timed_step()  # warm-up; for `compile` this is where compilation happens
            cases[v] = case
        except Exception as exc:  # a lever that does not work here is reported, not fatal
            lines = str(exc).strip().splitlines()
            failed[v] = f"{type(exc).__name__}: {lines[0][:300] if lines else ''}"
    times = {v: math.inf for v in cases}
    for _ in range(max(1, repeat)):
        for v, case in cases.items():
            times[v] = min(times[v], case.timed_step())
        reference_gflops = max(reference_gflops, reference())
    conv = {"threads": threads, **lateral_conv_rate(spec, repeat, device, amp)}
    reference_gflops = max(reference_gflops, reference())
    runs = []
    for v in variants:
        row = {"threads": threads, "variant": v}
        if v in failed:
            row["error"] = failed[v]
        else:
            t = times[v]
            row.update(
                seconds_per_step=round(t, 4),
                gflops=round(flops["step"] / t / 1e9, 2),
                ratio_to_matmul=round(flops["step"] / t / 1e9 / reference_gflops, 3),
                first_step_s=round(first[v], 3),
            )
            if v != "eager" and "eager" in cases:  # the same loss, or the lever is not the same computation
                row["loss_rel_diff_vs_eager"] = float(f"{abs(cases[v].loss / cases['eager'].loss - 1):.2e}")
            if v == "compile":
                row["compile_s"] = round(max(0.0, first[v] - times.get("eager", t)), 2)
        runs.append(row)
    cases.clear()
    if device.type == "cuda":
        torch.cuda.empty_cache()
    conv["ratio_to_matmul"] = round(conv["gflops"] / reference_gflops, 3)
    return runs, conv, reference_gflops


def describe(name: str, spec: dict) -> dict:
    _, H, W = spec["frame_shape"]
    kw = spec["kwargs"]
    C = kw.get("channels", 16)
    spec["flops"] = flops = field_flops(
        spec["batch"],
        spec["seq_len"],
        C,
        H,
        W,
        kw.get("kernel_size", 7),
        kw.get("input_kernel_size", 7),
        spec["n_observed"],
    )
    torch.manual_seed(0)
    n_params = count_parameters(
        build_model("neural_field", frame_shape=spec["frame_shape"], motor_dim=spec["motor_dim"], **kw)
    )
    counted = counted_flops(Case(name, "eager", spec, torch.device("cpu"), False).step)
    return {
        "config": name,
        "frame": [H, W],
        "channels": C,
        "motor_dim": spec["motor_dim"],
        "n_params": n_params,
        "batch": spec["batch"],
        "seq_len": spec["seq_len"],
        "n_observed": spec["n_observed"],
        "gflop_forward": round(flops["forward"] / 1e9, 3),
        "gflop_per_step": round(flops["step"] / 1e9, 3),
        "gflop_per_step_counted": round(counted / 1e9, 3),
        "lateral_share": round(3 * flops["lateral"] / flops["step"], 4),
    }


def summarise(result: dict) -> dict:
    """Speed-ups of each lever: variant vs eager at the same threads, and most vs fewest threads."""
    ok = {(r["variant"], r["threads"]): r["seconds_per_step"] for r in result["runs"] if "seconds_per_step" in r}
    s = {}
    threads = sorted({t for (_, t) in ok})
    for (v, t), sec in ok.items():
        if v != "eager" and ("eager", t) in ok:
            s[f"{v}_vs_eager_threads{t}"] = round(ok[("eager", t)] / sec, 3)
    if len(threads) > 1:
        lo, hi = threads[0], threads[-1]
        for v in dict.fromkeys(v for (v, _) in ok):
            if (v, lo) in ok and (v, hi) in ok:
                s[f"threads{hi}_vs_threads{lo}_{v}"] = round(ok[(v, lo)] / ok[(v, hi)], 3)
    return s


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--threads",
        type=int,
        nargs="+",
        default=None,
        help="torch thread counts to compare (default: 1 2 on the CPU, torch's default on CUDA)",
    )
    parser.add_argument("--repeat", type=int, default=3, help="timed steps per case; the best is reported")
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    parser.add_argument("--amp", action="store_true", help="bfloat16 autocast for the field's step")
    parser.add_argument("--compile", action="store_true", help="also time torch.compile of the field's update")
    parser.add_argument(
        "--no-layouts",
        action="store_true",
        help="skip the layout variants (contiguous, channels_last, channels_last_weights)",
    )
    parser.add_argument(
        "--tried",
        action="store_true",
        help="also the alternatives of the kept changes: euler_full, readout_after, former",
    )
    parser.add_argument(
        "--variants",
        nargs="+",
        default=None,
        metavar="VARIANT",
        choices=(
            "eager",
            "contiguous",
            "channels_last",
            "channels_last_weights",
            "compile",
            "euler_full",
            "readout_after",
            "former",
        ),
        help="exactly these variants beside eager (instead of the flags' selection)",
    )
    parser.add_argument("--paper", action="store_true", help="also the paper-size arm field (45 x 120)")
    parser.add_argument("--paper-batch", type=int, default=8)
    parser.add_argument(
        "--configs",
        nargs="+",
        choices=sorted(CONFIGS),
        default=None,
        help="which fields (default: ballistic arm_quick, plus arm_paper with --paper)",
    )
    parser.add_argument("--matmul-n", type=int, default=0, help="matmul side (0: 2048 on the CPU, 8192 on CUDA)")
    parser.add_argument(
        "--jobs",
        nargs="*",
        default=[],
        choices=[j for j in JOBS if j == "catch_predictor" or j.startswith("policy/")],
        help="also these other training steps (bench/precision.py's jobs), in other_steps",
    )
    args = parser.parse_args()
    if args.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda but torch sees no CUDA device")
    device = torch.device(args.device)
    threads = args.threads or ([1, 2] if device.type == "cpu" else [torch.get_num_threads()])
    configs = args.configs or (["ballistic", "arm_quick"] + (["arm_paper"] if args.paper else []))
    variants = (
        ["eager"]
        + ([] if args.no_layouts else ["contiguous", "channels_last", "channels_last_weights"])
        + (["compile"] if args.compile else [])
        + (["euler_full", "readout_after", "former"] if args.tried else [])
    )
    if args.variants:
        variants = ["eager"] + [v for v in args.variants if v != "eager"]
    n = args.matmul_n or (2048 if device.type == "cpu" else 8192)

    matmul = []
    for t in threads:
        torch.set_num_threads(t)
        row = {"threads": t, "n": n, "fp32_gflops": round(matmul_rate(n, args.repeat, device), 1)}
        if device.type == "cuda":
            row["tf32_gflops"] = round(matmul_rate(n, args.repeat, device, tf32=True), 1)
        if args.amp:
            row["bf16_gflops"] = round(matmul_rate(n, args.repeat, device, dtype=torch.bfloat16), 1)
        matmul.append(row)
    if args.amp:
        ref_key = "bf16_gflops"
    elif device.type == "cuda" and torch.backends.cudnn.allow_tf32:
        ref_key = "tf32_gflops"
    else:
        ref_key = "fp32_gflops"

    def reference(row: dict):
        """One matmul at the reference precision on row's thread count, timed beside the steps."""
        dtype = torch.bfloat16 if ref_key == "bf16_gflops" else torch.float32

        def rate() -> float:
            torch.set_num_threads(row["threads"])
            return matmul_rate(n, 1, device, dtype=dtype, tf32=ref_key == "tf32_gflops")

        return rate

    results = []
    for name in configs:
        spec = make_spec(name, args.paper_batch)
        result = {**describe(name, spec), "runs": [], "lateral_conv_forward": [], "matmul_reference_gflops": {}}
        for row in matmul:
            runs, conv, used = run_config(
                name, spec, variants, row["threads"], args.repeat, device, args.amp, row[ref_key], reference(row)
            )
            result["runs"] += runs
            result["lateral_conv_forward"].append(conv)
            result["matmul_reference_gflops"][str(row["threads"])] = round(used, 1)
        result["speedups"] = summarise(result)
        results.append(result)
    other = []
    for row in matmul if args.jobs else []:
        other += run_jobs(args.jobs, row["threads"], args.repeat, device, args.amp, row[ref_key], reference(row))
    out = {
        "benchmark": "throughput",
        "torch": torch.__version__,
        "threads": threads,
        "cpu": cpu_model(),
        "cpu_count": os.cpu_count(),
        "machine": platform.machine(),
        "device": str(device),
        "amp": "bfloat16" if args.amp else None,
        "repeat": args.repeat,
        "matmul_reference": ref_key,
        "matmul": matmul,
        "results": results,
        "other_steps": other,
    }
    if device.type == "cuda":
        out["gpu"] = torch.cuda.get_device_name(device)
        out["cudnn_allow_tf32"] = torch.backends.cudnn.allow_tf32
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
