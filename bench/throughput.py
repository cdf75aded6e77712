"""Distance to the machine's limit: the neural field's training step against the matmul rate.

    python bench/throughput.py                                  # ballistic + quick arm, 1 and 2 threads
    python bench/throughput.py --compile --paper                # also torch.compile, and the paper-size arm
    python bench/throughput.py --threads 1 2 4 --repeat 5       # more threads, more repeats
    python bench/throughput.py --device cuda --amp --compile --paper

One process. First the single-precision matmul rate of the machine: `a @ b` of two
n x n matrices (`--matmul-n`, default 2048 on the CPU, 8192 on CUDA), the best of
`--repeat` runs, GFLOP/s = 2 n^3 / t. Then the neural field's training step, the
forward and backward of `stage_loss("field", ...)` over the full blind horizon
(no curriculum, no optimiser step), on real frames of its world:

    ballistic    16 channels, 32 x 32, batch 16 x 50 frames  (quick preset, Exp. 1)
    arm_quick    32 channels, 23 x 60, batch 4 x 24 frames   (quick preset, Exp. 2-3 world model)
    arm_paper    32 channels, 45 x 120, batch 8 x 50 frames  (paper size, with --paper)

FLOPs are counted analytically (multiply-adds count 2; element-wise work is left out).
With B the batch, T the frames, S = T - 1 the updates, C the channels, k = 7 the lateral
kernel, k_in = 7 the input kernel, n_in = min(n_observed, S) the observed frames and H x W
the frame:

    lateral  L = 2 B S C^2 k^2 H W       the C x C, 7 x 7 convolution K, once per update
    input    I = 2 B n_in C k_in^2 H W   W_in on the observed frames
    readout  R = 2 B S C H W             the 1 x 1 readout W_out
    forward  = L + I + R
    step     = 3 L + 2 I + 3 R           backward: grad of input and weight for K and W_out
                                         (2x forward), grad of the weight only for W_in
                                         (the frames need none)

The lateral convolution is over 99% of it (`lateral_share`). GFLOP/s = step FLOPs / seconds per step, and
`ratio_to_matmul` divides that by the matmul rate at the same thread count (on CUDA by
the TF32 rate when cuDNN may use TF32 for convolutions, its default; with --amp by the
bf16 rate). That matmul rate is the best of its measurement at the start and of one more
matmul timed in every round of the repeats, beside the steps (`matmul_reference_gflops`
per config and thread count): the machine may be shared and its speed drifts, and a
reference taken only once, at a fast or a slow moment, would bias every ratio.
`lateral_conv_forward` times the convolution K alone, S times over a (B, C, H, W) map in
the state's layout, to separate the kernel's own speed from the rest of the step.

Levers, each timed side by side with the plain (`eager`) step at every thread count,
the repeats interleaved so that the shared machine's noise falls on all alike:

    contiguous      the field state in the contiguous (NCHW) layout, where NeuralField now keeps
                    it in channels_last on the CPU (`state_memory_format`): the speed-up of
                    that kept layout is contiguous's time over eager's
    channels_last_weights  the model's weights in channels_last too, beside the state
    compile         (--compile) torch.compile of NeuralField.update, the one update the
                    rollout loops over, compiled again for each thread count (compiled
                    CPU kernels fix theirs); its compile time (the first step, minus a
                    plain step) is reported apart, and is shorter when inductor's on-disk
                    cache already holds the kernels from an earlier run; a failure is
                    reported and skipped
    threads         torch.set_num_threads for each of --threads (CPU; default 1 2)

With --tried, six more, to measure levers against the plain step:

    euler_full      the field's update as the full Euler step h + (dt/tau)(drive - h) even
                    at dt/tau = 1, where NeuralField.update now takes h = drive: the speed-up
                    of that kept shortcut is euler_full's time over eager's
    fused_backward  the whole lateral recurrence as one torch.autograd.Function whose
                    backward runs the recurrence in reverse, computing only the input
                    gradient per step and the kernel's gradient once, as one convolution
                    weight-gradient over all B x S maps (instead of one per step)
    readout_after   the readout W_out once over all states after the loop (stacked into one
                    (B, S, C, H, W) tensor), as NeuralField.rollout did before it read out
                    each state inside the loop: the speed-up of that kept change is
                    readout_after's time over eager's
    former          both at once: the contiguous state and the readout after the loop, the
                    rollout as it was before these two changes
    fft             the lateral convolution through the FFT (rfft2 of the zero-padded map,
                    a C x C complex product per frequency, irfft2, crop): about 6x fewer
                    FLOPs than the direct 7 x 7 convolution at these sizes
    readout_linear  the 1 x 1 readout W_out as F.linear over the channels of the state's
                    NHWC view (it is channels_last on the CPU) instead of a convolution

--amp runs the step under torch.autocast with bfloat16. Timings synchronise CUDA before
and after every step. Prints one JSON object.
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

from _common import cpu_model, sync
from nfwm.config import resolve
from nfwm.data import generate
from nfwm.models import build_model, count_parameters
from nfwm.models.neural_field import state_memory_format
from nfwm.worlds import make_world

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
    return {"lateral": lateral, "input": inp, "readout": readout,
            "forward": lateral + inp + readout, "step": 3 * lateral + 2 * inp + 3 * readout}


def matmul_rate(n: int, repeat: int, device: torch.device, dtype: torch.dtype = torch.float32,
                tf32: bool = False) -> float:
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


class _LateralRecurrence(torch.autograd.Function):
    """hs[:, t] = g_t * ((1 - a) h_t + a (K * relu(h_t) + d_t)), h_0 = 0: the field's rollout states.

    drive_in (B, n_in, C, H, W), gates (B, S, C) or None, weight K (C, C, k, k) -> hs (B, S, C, H, W).
    The backward computes the kernel's gradient once over all B x S maps.
    """

    @staticmethod
    def forward(ctx, drive_in, gates, weight, a: float, steps: int):
        B, n_in, C, H, W = drive_in.shape
        pad = weight.shape[-1] // 2
        hs = drive_in.new_empty(B, steps, C, H, W)
        pre = drive_in.new_empty(B, steps, C, H, W) if gates is not None else None
        for t in range(steps):
            if t == 0:  # h_0 = 0
                new = a * drive_in[:, 0] if n_in else drive_in.new_zeros(B, C, H, W)
            else:
                drive = F.conv2d(F.relu(hs[:, t - 1]), weight, padding=pad)  # (B, C, H, W)
                if t < n_in:
                    drive += drive_in[:, t]
                new = drive if a == 1.0 else torch.lerp(hs[:, t - 1], drive, a)
            if gates is not None:
                pre[:, t] = new
                new = new * gates[:, t, :, None, None]
            hs[:, t] = new
        ctx.save_for_backward(hs, pre, gates, weight)
        ctx.a, ctx.n_in = a, n_in
        return hs

    @staticmethod
    def backward(ctx, grad_hs):
        hs, pre, gates, weight = ctx.saved_tensors
        a, n_in = ctx.a, ctx.n_in
        B, S = hs.shape[:2]
        pad = weight.shape[-1] // 2
        u = torch.empty_like(hs)  # gradient of each step's value before gating
        grad_gates = hs.new_empty(B, S, hs.shape[2]) if gates is not None else None
        delta = grad_hs[:, S - 1]
        for t in range(S - 1, -1, -1):
            if gates is not None:
                grad_gates[:, t] = (delta * pre[:, t]).sum((-1, -2))
                delta = delta * gates[:, t, :, None, None]
            u[:, t] = delta
            if t == 0:
                break
            h = hs[:, t - 1]
            back = torch.ops.aten.convolution_backward(delta, h, weight, None, [1, 1], [pad, pad], [1, 1], False,
                                                       [0, 0], 1, [True, False, False])[0] * (h > 0)
            delta = grad_hs[:, t - 1] + (back if a == 1.0 else (1 - a) * delta + a * back)
        au = u if a == 1.0 else u * a
        grad_w = None
        if S > 1:
            grad_w = torch.nn.grad.conv2d_weight(F.relu(hs[:, :S - 1]).flatten(0, 1), weight.shape,
                                                 au[:, 1:].flatten(0, 1), padding=pad)
        return au[:, :n_in], grad_gates, grad_w, None, None


def _fused_rollout(model, frames, motors=None, n_observed=3, return_states=False):
    """NeuralField.rollout with the recurrence as one _LateralRecurrence."""
    B, T = frames.shape[:2]
    n_in = min(n_observed, T - 1)
    drive_in = model.input(frames[:, :n_in].flatten(0, 1)).unflatten(0, (B, n_in))  # (B, n_in, C, H, W)
    gates = None
    if model.motor_dim:
        ones = motors.new_ones(B, T - 1, model.channels - model.motor_dim)
        gates = torch.cat([motors[:, :T - 1], ones], dim=2)  # (B, T-1, C)
    hs = _LateralRecurrence.apply(drive_in, gates, model.lateral.weight, model.dt_over_tau, T - 1)
    preds = model.readout(hs.flatten(0, 1)).unflatten(0, (B, T - 1))  # (B, T-1, 1, H, W)
    return (preds, hs) if return_states else preds


class _FFTLateral(torch.nn.Module):
    """The zero-padded 7 x 7 lateral convolution K computed through the FFT (same result to ~1e-6)."""

    def __init__(self, conv: torch.nn.Conv2d, height: int, width: int):
        super().__init__()
        self.conv, self.height, self.width = conv, height, width

    def forward(self, x):
        k = self.conv.kernel_size[0]
        p, Hp, Wp = k // 2, self.height + k - 1, self.width + k - 1
        # conv2d is a cross-correlation: a convolution with the flipped kernel.
        kernel = torch.fft.rfft2(self.conv.weight.flip(-1, -2), s=(Hp, Wp))  # (C_out, C_in, Hp, Wp//2+1)
        X = torch.fft.rfft2(x, s=(Hp, Wp))  # (B, C_in, Hp, Wp//2+1)
        Y = torch.einsum("bihw,oihw->bohw", X, kernel)  # (B, C_out, Hp, Wp//2+1)
        return torch.fft.irfft2(Y, s=(Hp, Wp))[..., p:p + self.height, p:p + self.width]


class _LinearReadout(torch.nn.Module):
    """The 1 x 1 readout W_out as F.linear over the channels of the (channels_last) state's NHWC view."""

    def __init__(self, conv: torch.nn.Conv2d):
        super().__init__()
        self.conv = conv

    def forward(self, h):
        w = self.conv.weight.flatten(1)  # (1, C)
        return F.linear(h.permute(0, 2, 3, 1), w, self.conv.bias).permute(0, 3, 1, 2)  # (B, 1, H, W)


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


class Case:
    """One neural field, its batch and one way of running its training step."""

    def __init__(self, name: str, variant: str, spec: dict, device: torch.device, amp: bool):
        self.name, self.variant, self.device, self.amp = name, variant, device, amp
        torch.manual_seed(0)
        model = build_model("neural_field", frame_shape=spec["frame_shape"], motor_dim=spec["motor_dim"],
                            **spec["kwargs"]).to(device)
        self.frames = spec["frames"].to(device)  # (B, T, 1, H, W)
        self.motors = None if spec["motors"] is None else spec["motors"].to(device)  # (B, T, M)
        self.n_observed = spec["n_observed"]
        if variant in ("readout_after", "former"):
            model.rollout = types.MethodType(_readout_after_rollout, model)
        if variant == "channels_last_weights":
            model = model.to(memory_format=torch.channels_last)
        state_layout = {"contiguous": torch.contiguous_format, "former": torch.contiguous_format,
                        "channels_last_weights": torch.channels_last}.get(variant)
        if state_layout is not None:  # the state's layout, whatever the device's default
            init_state = model.init_state
            model.init_state = lambda batch, device=None: init_state(batch, device).contiguous(
                memory_format=state_layout)
        elif variant == "compile":
            torch._dynamo.reset()  # compiled CPU kernels fix their thread count when generated
            model.update = torch.compile(model.update)
        elif variant == "euler_full":
            model.update = types.MethodType(_euler_full_update, model)
        elif variant == "fused_backward":
            model.rollout = types.MethodType(_fused_rollout, model)
        elif variant == "readout_linear":
            model.readout = _LinearReadout(model.readout)
        elif variant == "fft":
            _, H, W = model.frame_shape
            model.lateral = _FFTLateral(model.lateral, H, W)
        self.model = model

    def step(self) -> None:
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.amp):
            loss, _ = self.model.stage_loss("field", self.frames, self.motors, self.n_observed)
        self.model.zero_grad(set_to_none=True)
        loss.backward()
        self.loss = float(loss.detach())

    def timed_step(self) -> float:
        sync(self.device)
        t0 = time.perf_counter()
        self.step()
        sync(self.device)
        return time.perf_counter() - t0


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
    return {"frame_shape": world.frame_shape, "motor_dim": world.action_dim, "kwargs": dict(cfg.model.kwargs),
            "frames": r.frames, "motors": r.motors, "n_observed": cfg.data.n_observed, "batch": B, "seq_len": T}


def run_config(name: str, spec: dict, variants: list[str], threads: int, repeat: int, device: torch.device,
               amp: bool, reference_gflops: float, reference) -> tuple[list[dict], dict, float]:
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
            row.update(seconds_per_step=round(t, 4), gflops=round(flops["step"] / t / 1e9, 2),
                       ratio_to_matmul=round(flops["step"] / t / 1e9 / reference_gflops, 3),
                       first_step_s=round(first[v], 3))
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
    spec["flops"] = flops = field_flops(spec["batch"], spec["seq_len"], C, H, W, kw.get("kernel_size", 7),
                                        kw.get("input_kernel_size", 7), spec["n_observed"])
    torch.manual_seed(0)
    n_params = count_parameters(build_model("neural_field", frame_shape=spec["frame_shape"],
                                            motor_dim=spec["motor_dim"], **kw))
    return {"config": name, "frame": [H, W], "channels": C, "motor_dim": spec["motor_dim"], "n_params": n_params,
            "batch": spec["batch"], "seq_len": spec["seq_len"], "n_observed": spec["n_observed"],
            "gflop_forward": round(flops["forward"] / 1e9, 3), "gflop_per_step": round(flops["step"] / 1e9, 3),
            "lateral_share": round(3 * flops["lateral"] / flops["step"], 4)}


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
    parser.add_argument("--threads", type=int, nargs="+", default=None,
                        help="torch thread counts to compare (default: 1 2 on the CPU, torch's default on CUDA)")
    parser.add_argument("--repeat", type=int, default=3, help="timed steps per case; the best is reported")
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    parser.add_argument("--amp", action="store_true", help="bfloat16 autocast for the field's step")
    parser.add_argument("--compile", action="store_true", help="also time torch.compile of the field's update")
    parser.add_argument("--no-layouts", action="store_true",
                        help="skip the layout variants (contiguous, channels_last_weights)")
    parser.add_argument("--tried", action="store_true",
                        help="also the levers measured against the plain step: euler_full, readout_after, "
                             "former, fused_backward, fft, readout_linear")
    parser.add_argument("--variants", nargs="+", default=None,
                        help="exactly these variants beside eager (instead of the flags' selection)")
    parser.add_argument("--paper", action="store_true", help="also the paper-size arm field (45 x 120)")
    parser.add_argument("--paper-batch", type=int, default=8)
    parser.add_argument("--configs", nargs="+", choices=sorted(CONFIGS), default=None,
                        help="which fields (default: ballistic arm_quick, plus arm_paper with --paper)")
    parser.add_argument("--matmul-n", type=int, default=0, help="matmul side (0: 2048 on the CPU, 8192 on CUDA)")
    args = parser.parse_args()
    if args.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda but torch sees no CUDA device")
    device = torch.device(args.device)
    threads = args.threads or ([1, 2] if device.type == "cpu" else [torch.get_num_threads()])
    configs = args.configs or (["ballistic", "arm_quick"] + (["arm_paper"] if args.paper else []))
    variants = ["eager"] + ([] if args.no_layouts else ["contiguous", "channels_last_weights"]) \
        + (["compile"] if args.compile else []) \
        + (["euler_full", "readout_after", "former", "fused_backward", "fft", "readout_linear"] if args.tried else [])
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

    results = []
    for name in configs:
        spec = make_spec(name, args.paper_batch)
        result = {**describe(name, spec), "runs": [], "lateral_conv_forward": [], "matmul_reference_gflops": {}}
        for row in matmul:
            dtype = torch.bfloat16 if ref_key == "bf16_gflops" else torch.float32

            def reference():
                torch.set_num_threads(row["threads"])
                return matmul_rate(n, 1, device, dtype=dtype, tf32=ref_key == "tf32_gflops")

            runs, conv, used = run_config(name, spec, variants, row["threads"], args.repeat, device, args.amp,
                                          row[ref_key], reference)
            result["runs"] += runs
            result["lateral_conv_forward"].append(conv)
            result["matmul_reference_gflops"][str(row["threads"])] = round(used, 1)
        result["speedups"] = summarise(result)
        results.append(result)
    out = {"benchmark": "throughput", "torch": torch.__version__, "threads": threads,
           "cpu": cpu_model(), "cpu_count": os.cpu_count(), "machine": platform.machine(),
           "device": str(device), "amp": "bfloat16" if args.amp else None, "repeat": args.repeat,
           "matmul_reference": ref_key, "matmul": matmul, "results": results}
    if device.type == "cuda":
        out["gpu"] = torch.cuda.get_device_name(device)
        out["cudnn_allow_tf32"] = torch.backends.cudnn.allow_tf32
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
