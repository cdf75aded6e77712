"""The catch predictor of Experiment 2: a small CNN + LSTM, a differentiable surrogate of the catch event.

    frame v_t (1, H, W) -> FrameEncoder (three 3x3 stride-2 convs, dense) -> LSTM -> logit_t

logit_t is the log-odds that the ball has been caught by step t, given the frames
v_0 .. v_t. It is trained with per-timestep binary cross-entropy against the real
simulator's caught-by-t labels (`Rollout.caught`), on the frames a frozen world model
reconstructs while it replays real-physics rollouts (see `nfwm.experiments.catching`),
and then, frozen, scores the imagined trajectories the policy is trained on.

The frame encoder is shared with the policy (`nfwm.models.policy`): a flatten and a
dense layer after the convolutions keep *where* things are, which is all a catch is.

Training hooks follow the world models' (`stages`, `stage_parameters`, `stage_loss`,
`hparams`) so `nfwm.training.fit` trains it; its batches carry the frames and the
labels (`stage_loss(stage, frames, labels)`).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn
from torch.nn import functional as F


class FrameEncoder(nn.Module):
    """Frames (N, 1, H, W) -> features (N, feature_dim): stride-2 3x3 convs with ReLU, flatten, dense, ReLU.

    negative_slope > 0 makes every ReLU a leaky one: a unit pushed below zero for every input by
    one large update still passes a gradient, so a whole layer cannot die and leave the reader
    blind to its frames."""

    def __init__(
        self,
        frame_shape: tuple[int, int, int],
        channels: Sequence[int] = (8, 16, 16),
        feature_dim: int = 64,
        negative_slope: float = 0.0,
    ):
        super().__init__()
        frame_shape = tuple(int(s) for s in frame_shape)
        if len(frame_shape) != 3 or frame_shape[0] != 1 or min(frame_shape) < 1:
            raise ValueError(f"frame_shape must be (1, H, W) with H, W >= 1, got {frame_shape}")
        if not channels or any(not isinstance(c, int) or c < 1 for c in channels):
            raise ValueError(f"channels must be a non-empty list of integers >= 1, got {channels!r}")
        if not isinstance(feature_dim, int) or feature_dim < 1:
            raise ValueError(f"feature_dim must be an integer >= 1, got {feature_dim!r}")
        if not 0.0 <= negative_slope < 1.0:
            raise ValueError(f"negative_slope must be in [0, 1), got {negative_slope!r}")
        self.negative_slope = float(negative_slope)
        layers, c_in = [], 1
        h, w = frame_shape[1:]
        for c in channels:
            layers += [nn.Conv2d(c_in, c, 3, stride=2, padding=1), self._activation()]
            c_in, h, w = c, (h - 1) // 2 + 1, (w - 1) // 2 + 1
        self.frame_shape = frame_shape
        # Filters in channels-last layout: oneDNN then takes its NHWC kernels, which run this
        # stack's training step faster on the CPU (docs/performance.md); the function is the same.
        self.convs = nn.Sequential(*layers).to(memory_format=torch.channels_last)
        self.dense = nn.Linear(c_in * h * w, feature_dim)

    def _activation(self) -> nn.Module:
        return nn.LeakyReLU(self.negative_slope) if self.negative_slope > 0 else nn.ReLU()

    def forward(self, frames: Tensor) -> Tensor:
        return F.leaky_relu(self.dense(self.convs(frames).flatten(1)), self.negative_slope)  # (N, feature_dim)


class FrameReader(nn.Module):
    """A FrameEncoder and the hparams of a recurrent reader of frames (CatchPredictor, Policy)."""

    def __init__(
        self,
        frame_shape: tuple[int, int, int],
        channels: Sequence[int],
        feature_dim: int,
        hidden_dim: int,
        negative_slope: float = 0.0,
    ):
        super().__init__()
        if not isinstance(hidden_dim, int) or hidden_dim < 1:
            raise ValueError(f"hidden_dim must be an integer >= 1, got {hidden_dim!r}")
        self.encoder = FrameEncoder(frame_shape, channels, feature_dim, negative_slope)
        self.frame_shape = self.encoder.frame_shape
        self.hidden_dim = hidden_dim
        self.hparams = dict(
            frame_shape=self.frame_shape, channels=list(channels), feature_dim=feature_dim, hidden_dim=hidden_dim
        )


class CatchPredictor(FrameReader):
    """Per-timestep caught-by-t logits of a frame sequence: FrameEncoder, then an LSTM, then a dense readout."""

    name = "catch_predictor"

    def __init__(
        self,
        frame_shape: tuple[int, int, int],
        channels: Sequence[int] = (8, 16, 16),
        feature_dim: int = 64,
        hidden_dim: int = 32,
    ):
        """
        frame_shape: (1, H, W) of the frames it reads.
        channels: output maps of the encoder's stride-2 convolutions.
        feature_dim: size of the per-frame feature vector.
        hidden_dim: LSTM hidden size (the memory of what happened so far).
        """
        super().__init__(frame_shape, channels, feature_dim, hidden_dim)
        self.lstm = nn.LSTM(feature_dim, hidden_dim, batch_first=True)
        self.head = nn.Linear(hidden_dim, 1)

    def forward(self, frames: Tensor) -> Tensor:
        """Logits (B, T) of frames (B, T, 1, H, W); logits[:, t] reads frames[:, :t + 1] only."""
        if frames.dim() != 5 or tuple(frames.shape[2:]) != self.frame_shape:
            raise ValueError(
                f"frames must have shape (B, T, {', '.join(map(str, self.frame_shape))}), got {tuple(frames.shape)}"
            )
        B, T = frames.shape[:2]
        feats = self.encoder(frames.flatten(0, 1)).unflatten(0, (B, T))  # (B, T, F)
        hidden, _ = self.lstm(feats)  # (B, T, hidden)
        return self.head(hidden).squeeze(-1)  # (B, T)

    # ---- training hooks for nfwm.training.fit ---------------------------------------
    def stages(self) -> list[str]:
        return ["catch"]

    def stage_parameters(self, stage: str) -> list[nn.Parameter]:
        self._check_stage(stage)
        return list(self.parameters())

    def stage_loss(self, stage: str, frames: Tensor, labels: Tensor, *unused):
        """Per-timestep BCE of frames (B, T, 1, H, W) against caught-by-t labels (B, T) or (B, T, 1).

        Returns (loss, {"bce", "accuracy", "final_accuracy"}): accuracy over every step
        at threshold 0.5, and over the last step only (caught by the end of the episode).
        """
        self._check_stage(stage)
        if labels.dim() == 3 and labels.shape[-1] == 1:
            labels = labels[..., 0]  # fit hands per-step arrays as (B, T, K)
        labels = labels.to(frames.dtype)
        logits = self(frames)  # (B, T)
        if labels.shape != logits.shape:
            raise ValueError(f"labels must have shape {tuple(logits.shape)} (B, T), got {tuple(labels.shape)}")
        loss = F.binary_cross_entropy_with_logits(logits, labels)
        with torch.no_grad():
            right = (logits > 0) == (labels > 0.5)  # (B, T)
        return loss, {
            "bce": loss.item(),
            "accuracy": right.float().mean().item(),
            "final_accuracy": right[:, -1].float().mean().item(),
        }

    def _check_stage(self, stage: str) -> None:
        if stage not in self.stages():
            raise ValueError(f"unknown stage {stage!r} for CatchPredictor: expected one of {self.stages()}")
