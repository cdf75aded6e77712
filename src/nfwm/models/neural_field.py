"""The motor-gated neural field world model (the paper's Methods, "Neural Field Architecture").

State h in R^{C x H x W}, h_0 = 0, one retinotopic activity map per channel:

    h~_{t+1} = h_t + (dt/tau) (-h_t + K * ReLU(h_t) + W_in * I_t)
    h_{t+1}^(i) = m_i,t * h~_{t+1}^(i)     for the first M channels (motor gating)
    I^_{t+1} = W_out * h_{t+1}              (a 1x1 conv with bias: the prediction)

K is a learned C x C, 7 x 7 lateral convolution with zero padding (nothing wraps
around the border), W_in a convolution from the one input channel (7 x 7 by
default: it learned far better than a 1 x 1 W_in in early trials), I_t the frame, given
only while the field observes (t < n_observed) and zero once it runs blind.
Because every step is one 7 x 7 convolution, activity moves at most
kernel_size // 2 = 3 pixels per step: the locality constraint of the paper.

Stable start: K is drawn at random and rescaled so that an upper bound of its
operator norm (the largest singular value of its Fourier transform, see
`conv_gain_bound`) equals `init_gain` < 1. ReLU is 1-Lipschitz, so a blind step
then satisfies ||h_{t+1}|| <= (1 - dt/tau + dt/tau * init_gain) ||h_t|| and a
freshly built field's activity can only decay.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from .base import WorldModel


def conv_gain_bound(weight: Tensor, height: int, width: int) -> Tensor:
    """An upper bound of the l2 operator norm of a zero-padded `same` conv on H x W maps.

    A zero-padded convolution on H x W is a restriction of the circular convolution
    on an (H + k - 1) x (W + k - 1) grid, whose operator norm is exactly the largest
    singular value of the kernel's (C_out x C_in) transfer matrix over that grid's
    frequencies. weight (C_out, C_in, k, k) -> scalar tensor.
    """
    k_h, k_w = weight.shape[-2:]
    # The kernel is real, so frequencies w and -w have conjugate transfer matrices with the
    # same singular values: the half spectrum of rfft2 holds the maximum.
    spectrum = torch.fft.rfft2(weight, s=(height + k_h - 1, width + k_w - 1))  # (C_out, C_in, H', W'//2+1)
    per_freq = spectrum.permute(2, 3, 0, 1)  # (H', W'//2+1, C_out, C_in)
    return torch.linalg.matrix_norm(per_freq, ord=2).max()


def state_memory_format(device: torch.device) -> torch.memory_format:
    """The layout of the field's state: channels_last on the CPU, where oneDNN's convolutions ran
    faster in it on an AVX-512 Xeon, but NCHW on a CPU whose best vector unit is AVX2, where they
    ran faster that way (docs/performance.md, sections 1 and 7); every update keeps it, as
    outputs follow their input's layout. On CUDA it is left contiguous (unmeasured there)."""
    if torch.device(device).type != "cpu" or torch.backends.cpu.get_cpu_capability() == "AVX2":
        return torch.contiguous_format
    return torch.channels_last


class NeuralField(WorldModel):
    """A C-channel neural field over the frame; the first `motor_dim` channels are motor-gated."""

    name = "neural_field"

    def __init__(
        self,
        frame_shape: tuple[int, int, int] = (1, 32, 32),
        motor_dim: int = 0,
        channels: int = 16,
        kernel_size: int = 7,
        input_kernel_size: int = 7,
        dt_over_tau: float = 1.0,
        init_gain: float = 0.99,
        kernel_init: str = "identity",
        init_noise: float = 0.1,
    ):
        """
        frame_shape: (1, H, W) of the frames.
        motor_dim: M, the number of motor commands; the first M channels are gated by them.
        channels: C, the number of activity maps (16 for ballistic and puck, 32 for the arm).
        kernel_size: side of the lateral kernel K (odd; 7 in the paper).
        input_kernel_size: side of the input convolution W_in (odd).
        dt_over_tau: the Euler step dt / tau in (0, 1].
        init_gain: K is rescaled at init so its operator-norm bound is this (< 1: activity decays).
        kernel_init: "random" (a random K) or "identity" (each channel's centre tap is 1, plus
            random taps of relative gain `init_noise`), before the rescaling to `init_gain`.
        init_noise: gain of the random part relative to the identity, kernel_init="identity" only.
        """
        super().__init__(frame_shape, motor_dim)
        for name, k in (("kernel_size", kernel_size), ("input_kernel_size", input_kernel_size)):
            if not isinstance(k, int) or k < 1 or k % 2 == 0:
                raise ValueError(f"{name} must be an odd integer >= 1, got {k!r}")
        if not isinstance(channels, int) or channels < max(1, motor_dim):
            raise ValueError(f"channels must be an integer >= max(1, motor_dim={motor_dim}), got {channels!r}")
        if not 0 < dt_over_tau <= 1:
            raise ValueError(f"dt_over_tau must be in (0, 1], got {dt_over_tau!r}")
        if not 0 <= init_gain:
            raise ValueError(f"init_gain must be >= 0, got {init_gain!r}")
        if kernel_init not in ("random", "identity"):
            raise ValueError(f"kernel_init must be 'random' or 'identity', got {kernel_init!r}")
        if not 0 <= init_noise:
            raise ValueError(f"init_noise must be >= 0, got {init_noise!r}")
        self.hparams = dict(
            frame_shape=self.frame_shape,
            motor_dim=motor_dim,
            channels=channels,
            kernel_size=kernel_size,
            input_kernel_size=input_kernel_size,
            dt_over_tau=dt_over_tau,
            init_gain=init_gain,
            kernel_init=kernel_init,
            init_noise=init_noise,
        )
        self.channels = channels
        self.dt_over_tau = float(dt_over_tau)
        # The equation has no bias in K or W_in: with no input and h = 0 the field stays at 0.
        self.lateral = nn.Conv2d(channels, channels, kernel_size, padding=kernel_size // 2, bias=False)  # K
        self.input = nn.Conv2d(1, channels, input_kernel_size, padding=input_kernel_size // 2, bias=False)  # W_in
        self.readout = nn.Conv2d(channels, 1, 1)  # W_out, 1x1 with bias
        with torch.no_grad():
            # A zero readout bias makes the fresh field predict the empty frame once its
            # activity decays, already a low MSE for a small ball, instead of an offset.
            self.readout.bias.zero_()
            _, H, W = self.frame_shape
            K = self.lateral.weight  # (C, C, k, k)
            if kernel_init == "identity":
                # Each map starts by holding its activity in place (an IRNN-style start), so
                # gradients reach back over long blind rollouts; the random part breaks symmetry.
                noise = K * (init_noise / conv_gain_bound(K, H, W).clamp_min(1e-12))
                K.zero_()
                K[:, :, kernel_size // 2, kernel_size // 2] = torch.eye(channels)
                K.add_(noise)
            K.mul_(init_gain / conv_gain_bound(K, H, W).clamp_min(1e-12))

    def init_state(self, batch: int, device=None) -> Tensor:
        _, H, W = self.frame_shape
        h = torch.zeros(batch, self.channels, H, W, device=device, dtype=self._dtype())  # (B, C, H, W)
        return h.contiguous(memory_format=state_memory_format(h.device))  # see state_memory_format

    def analysis_state(self, state: Tensor) -> Tensor:
        return state  # (B, C, H, W)

    def update(self, h: Tensor, drive_in: Tensor | None, motor: Tensor | None) -> Tensor:
        """One field update from h (B, C, H, W) given the input drive W_in * I_t (B, C, H, W) or None."""
        drive = self.lateral(F.relu(h))  # (B, C, H, W)
        if drive_in is not None:
            drive = drive + drive_in
        # At dt/tau = 1 (both presets) the Euler step is h = drive: three elementwise passes
        # fewer (docs/performance.md).
        h = drive if self.dt_over_tau == 1.0 else h + self.dt_over_tau * (drive - h)
        if self.motor_dim:
            # Gain modulation of the first M maps: one broadcast multiply by [m, 1, ..., 1].
            ones = motor.new_ones(motor.shape[0], self.channels - self.motor_dim)
            h = h * torch.cat([motor, ones], dim=1)[:, :, None, None]  # (B, C, H, W)
        return h

    def step(self, state: Tensor, frame: Tensor | None, motor: Tensor | None):
        self.check_frame(frame, state.shape[0])
        self.check_motor(motor, state.shape[0])
        h = self.update(state, None if frame is None else self.input(frame), motor)
        return h, self.readout(h)  # (B, C, H, W), (B, 1, H, W)

    def rollout(self, frames: Tensor, motors: Tensor | None = None, n_observed: int = 3, return_states: bool = False):
        # Same protocol as WorldModel.rollout, with the input convolution batched over the
        # observed frames. The readout runs inside the loop on each new state: once after the
        # loop it reads a stacked (B, T-1, C, H, W) tensor through strided slices in the backward,
        # which is slower (docs/performance.md).
        B, T = self.check_inputs(frames, motors, n_observed)
        n_in = min(n_observed, T - 1)
        drive_in = self.input(frames[:, :n_in].flatten(0, 1)).unflatten(0, (B, n_in))  # (B, n_in, C, H, W)
        h = self.init_state(B, frames.device)
        preds, hs = [], []
        for t in range(T - 1):
            h = self.update(h, drive_in[:, t] if t < n_in else None, motors[:, t] if self.motor_dim else None)
            preds.append(self.readout(h))  # (B, 1, H, W)
            if return_states:
                hs.append(h)
        preds = torch.stack(preds, dim=1)  # (B, T-1, 1, H, W)
        return (preds, torch.stack(hs, dim=1)) if return_states else preds  # states (B, T-1, C, H, W)
