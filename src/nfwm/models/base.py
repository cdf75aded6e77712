"""The one interface every world model exposes, and the observation protocol they share.

A world model is a recurrent predictor of the next frame:

    init_state(batch, device)          -> state          (any pytree of tensors)
    step(state, frame, motor)          -> state, pred    pred (B, 1, H, W) predicts the NEXT frame
    rollout(frames, motors, n_observed) -> preds         (B, T-1, 1, H, W)

`frame=None` in `step` means the model runs blind (no visual input this step);
motors (B, M) are given at every step when the world has actions.

Observation protocol (the paper's Experiments 1-3): `preds[:, t]` predicts
`frames[:, t+1]`; the model sees `frames[:, t]` only for t < n_observed and the
motor command `motors[:, t]` at every t. The blind-step loss is

    MSE(preds[:, n_observed-1:], frames[:, n_observed:])

i.e. every frame the model has not seen. With T = 50 and n_observed = 3 that is 47
blind predictions.

Training is done by one shared loop (`nfwm.training`); the model only says what
to train: `stages()`, `stage_parameters(stage)` and `stage_loss(stage, ...)`, and
optionally `stage_goal(stage, validation frames)`, a level the stage must reach before
the next may start (the loop then trains it on until it does, up to a cap).
Single-stage models train the blind-step loss; the VAE-LSTM has two stages, and its
VAE's goal is sharp reconstructions.
`hparams` holds the constructor arguments so a checkpoint can rebuild the model.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn
from torch.nn import functional as F


def blind_mse(preds: Tensor, frames: Tensor, n_observed: int) -> Tensor:
    """MSE over the frames the model has not seen: preds[:, n-1:] vs frames[:, n:]."""
    return F.mse_loss(preds[:, n_observed - 1 :], frames[:, n_observed:])


class WorldModel(nn.Module):
    """Base class: input validation, the step-by-step rollout and the one-stage training hooks.

    Subclasses set `self.frame_shape`, `self.motor_dim`, `self.hparams` and implement
    `init_state`, `step` and `analysis_state` (the tensor `rollout(..., return_states=True)`
    stacks over time).
    """

    frame_shape: tuple[int, int, int]
    motor_dim: int
    hparams: dict[str, Any]

    def __init__(self, frame_shape: tuple[int, int, int], motor_dim: int):
        super().__init__()
        frame_shape = tuple(int(s) for s in frame_shape)
        if len(frame_shape) != 3 or frame_shape[0] != 1 or min(frame_shape) < 1:
            raise ValueError(f"frame_shape must be (1, H, W) with H, W >= 1, got {frame_shape}")
        if not isinstance(motor_dim, int) or motor_dim < 0:
            raise ValueError(f"motor_dim must be an integer >= 0, got {motor_dim!r}")
        self.frame_shape = frame_shape
        self.motor_dim = motor_dim

    # ---- the interface -------------------------------------------------------------
    def init_state(self, batch: int, device=None):
        raise NotImplementedError

    def step(self, state, frame: Tensor | None, motor: Tensor | None):
        """One update. frame (B, 1, H, W) or None (blind), motor (B, M) or None -> (state, pred (B, 1, H, W))."""
        raise NotImplementedError

    def analysis_state(self, state) -> Tensor:
        """The part of the state that analysis reads, one (B, ...) tensor (e.g. the field (B, C, H, W))."""
        raise NotImplementedError

    def rollout(self, frames: Tensor, motors: Tensor | None = None, n_observed: int = 3, return_states: bool = False):
        """Predict frames[:, 1:] seeing frames[:, t] only for t < n_observed.

        Returns preds (B, T-1, 1, H, W), or (preds, states) with states (B, T-1, ...)
        the `analysis_state` after each step when `return_states` is true.
        """
        B, T = self.check_inputs(frames, motors, n_observed)
        state = self.init_state(B, frames.device)
        preds, states = [], []
        for t in range(T - 1):
            frame = frames[:, t] if t < n_observed else None  # (B, 1, H, W) or blind
            motor = motors[:, t] if motors is not None else None  # (B, M)
            state, pred = self.step(state, frame, motor)
            preds.append(pred)
            if return_states:
                states.append(self.analysis_state(state))
        preds = torch.stack(preds, dim=1)  # (B, T-1, 1, H, W)
        if return_states:
            return preds, torch.stack(states, dim=1)
        return preds

    # ---- training hooks (single-stage models) ----------------------------------------
    def stages(self) -> list[str]:
        return ["field"]

    def stage_parameters(self, stage: str) -> list[nn.Parameter]:
        self._check_stage(stage)
        return list(self.parameters())

    def stage_loss(self, stage: str, frames: Tensor, motors: Tensor | None, n_observed: int):
        """The blind-step MSE of a rollout. Returns (loss, {"blind_mse": float})."""
        self._check_stage(stage)
        loss = blind_mse(self.rollout(frames, motors, n_observed), frames, n_observed)
        return loss, {"blind_mse": loss.item()}

    def stage_goal(self, stage: str, frames: Tensor) -> dict | None:
        """What `stage` must reach on held-out validation frames (N, T, 1, H, W) before the next
        stage may start: {"measure": name, "value": float, "target": float, "met": bool}, or None
        when the stage has none and simply runs train.steps (every stage of this base class)."""
        self._check_stage(stage)
        return None

    def shared_stage(self, stage: str) -> dict | None:
        """What decides `stage`'s training in this model, for a stage that other models train bit
        for bit the same way (equal descriptions: the same stage; see `nfwm.stage_cache`), or None
        when no other model shares it (every stage of this base class)."""
        self._check_stage(stage)
        return None

    # ---- helpers -----------------------------------------------------------------------
    def _check_stage(self, stage: str) -> None:
        if stage not in self.stages():
            raise ValueError(f"unknown stage {stage!r} for {type(self).__name__}: expected one of {self.stages()}")

    def _dtype(self) -> torch.dtype:
        return next(self.parameters()).dtype

    def check_frame(self, frame: Tensor | None, batch: int | None = None) -> None:
        """A single frame (B, 1, H, W) of the model's float dtype, or None."""
        if frame is None:
            return
        expected = f"(B, {', '.join(map(str, self.frame_shape))})"
        if not isinstance(frame, Tensor) or frame.dim() != 4 or tuple(frame.shape[1:]) != self.frame_shape:
            raise ValueError(f"frame must have shape {expected}, got {_shape(frame)}")
        if batch is not None and frame.shape[0] != batch:
            raise ValueError(f"frame must have shape {expected} with B={batch}, got {_shape(frame)}")
        if frame.dtype != self._dtype():
            raise ValueError(f"frame must be {self._dtype()}, got {frame.dtype}")

    def check_motor(self, motor: Tensor | None, batch: int) -> None:
        """A motor command (B, M) of the model's float dtype; None exactly when M = 0."""
        M = self.motor_dim
        if M == 0:
            if motor is not None and motor.numel() != 0:
                raise ValueError(f"this model has motor_dim=0: motor must be None, got shape {_shape(motor)}")
            return
        if not isinstance(motor, Tensor) or tuple(motor.shape) != (batch, M):
            raise ValueError(f"motor must have shape (B={batch}, {M}), got {_shape(motor)}")
        if motor.dtype != self._dtype():
            raise ValueError(f"motor must be {self._dtype()}, got {motor.dtype}")

    def check_inputs(self, frames: Tensor, motors: Tensor | None, n_observed: int) -> tuple[int, int]:
        """Validate a rollout's inputs; returns (B, T)."""
        expected = f"(B, T, {', '.join(map(str, self.frame_shape))}) with T >= 2"
        if (
            not isinstance(frames, Tensor)
            or frames.dim() != 5
            or tuple(frames.shape[2:]) != self.frame_shape
            or frames.shape[1] < 2
        ):
            raise ValueError(f"frames must have shape {expected}, got {_shape(frames)}")
        if frames.dtype != self._dtype():
            raise ValueError(f"frames must be {self._dtype()} of shape {expected}, got {frames.dtype}")
        B, T = frames.shape[:2]
        M = self.motor_dim
        if M == 0:
            if motors is not None and motors.numel() != 0:
                raise ValueError(f"this model has motor_dim=0: motors must be None, got shape {_shape(motors)}")
        else:
            if not isinstance(motors, Tensor) or tuple(motors.shape) != (B, T, M):
                raise ValueError(f"motors must have shape (B={B}, T={T}, {M}), got {_shape(motors)}")
            if motors.dtype != self._dtype():
                raise ValueError(f"motors must be {self._dtype()} of shape (B, T, {M}), got {motors.dtype}")
        if not isinstance(n_observed, int) or not 1 <= n_observed <= T:
            raise ValueError(f"n_observed must be an integer in [1, T={T}], got {n_observed!r}")
        return B, T


def _shape(x) -> str:
    return str(tuple(x.shape)) if isinstance(x, Tensor) else type(x).__name__
