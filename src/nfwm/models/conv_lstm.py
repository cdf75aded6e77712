"""The ConvLSTM baseline (beyond the paper; its discussion names it as the next spatial baseline).

A spatial recurrent model with the neural field's protocol: one LSTM cell per
pixel, whose gates are a k x k convolution of [input frame, motor maps, hidden],
and a 1x1 conv readout that predicts the next frame:

    [i, f, o, g] = conv_k([x_t, m_t broadcast over the map, h_t])
    c_{t+1} = sigmoid(f) c_t + sigmoid(i) tanh(g),  h_{t+1} = sigmoid(o) tanh(c_{t+1})
    I^_{t+1} = W_out * h_{t+1}

x_t is the true frame while the model observes; once blind it is the model's own
previous prediction (as a VAE-LSTM feeds back its latent), or zeros with
`feedback=False` (as the neural field gets no input). Like the neural field,
information moves at most kernel_size // 2 pixels per step.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .base import WorldModel


class ConvLSTM(WorldModel):
    """One ConvLSTM layer over the frame, motors as extra input channels, a 1x1 conv readout."""

    name = "conv_lstm"

    def __init__(
        self,
        frame_shape: tuple[int, int, int] = (1, 32, 32),
        motor_dim: int = 0,
        hidden_channels: int = 16,
        kernel_size: int = 5,
        feedback: bool = True,
    ):
        """
        frame_shape: (1, H, W) of the frames.
        motor_dim: M, motor commands, each broadcast as one constant input map.
        hidden_channels: number of hidden (and cell) maps.
        kernel_size: side of the gate convolution (odd).
        feedback: blind steps read the model's own previous prediction (True) or zeros (False).
        """
        super().__init__(frame_shape, motor_dim)
        if not isinstance(kernel_size, int) or kernel_size < 1 or kernel_size % 2 == 0:
            raise ValueError(f"kernel_size must be an odd integer >= 1, got {kernel_size!r}")
        if not isinstance(hidden_channels, int) or hidden_channels < 1:
            raise ValueError(f"hidden_channels must be an integer >= 1, got {hidden_channels!r}")
        self.hparams = dict(
            frame_shape=self.frame_shape,
            motor_dim=motor_dim,
            hidden_channels=hidden_channels,
            kernel_size=kernel_size,
            feedback=bool(feedback),
        )
        self.hidden_channels, self.feedback = hidden_channels, bool(feedback)
        C = hidden_channels
        self.gates = nn.Conv2d(1 + motor_dim + C, 4 * C, kernel_size, padding=kernel_size // 2)
        self.readout = nn.Conv2d(C, 1, 1)
        with torch.no_grad():
            # Forget-gate bias 1: the cell keeps its memory at the start of training.
            self.gates.bias[C : 2 * C].fill_(1.0)
            # Zero readout bias: start near the empty frame, already a low MSE for a small ball.
            self.readout.bias.zero_()

    def init_state(self, batch: int, device=None):
        _, H, W = self.frame_shape
        zeros = torch.zeros(batch, self.hidden_channels, H, W, device=device, dtype=self._dtype())
        # (hidden h, cell c, the last prediction (B, 1, H, W) fed back when blind)
        return zeros, zeros.clone(), torch.zeros(batch, 1, H, W, device=device, dtype=self._dtype())

    def analysis_state(self, state) -> Tensor:
        return state[0]  # (B, C, H, W): the hidden maps

    def step(self, state, frame: Tensor | None, motor: Tensor | None):
        h, c, last = state
        B, _, H, W = h.shape
        self.check_frame(frame, B)
        self.check_motor(motor, B)
        if frame is None:
            frame = last if self.feedback else torch.zeros_like(last)
        parts = [frame, h]
        if self.motor_dim:
            parts.insert(1, motor[:, :, None, None].expand(B, self.motor_dim, H, W))
        i, f, o, g = self.gates(torch.cat(parts, dim=1)).chunk(4, dim=1)  # 4 x (B, C, H, W)
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        h = torch.sigmoid(o) * torch.tanh(c)
        pred = self.readout(h)  # (B, 1, H, W)
        return (h, c, pred), pred
