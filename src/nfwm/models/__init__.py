"""World models: the neural field, the VAE-LSTM and ConvLSTM baselines, one interface.

    model = build_model("neural_field", frame_shape=(1, 32, 32), motor_dim=0)
    preds = model.rollout(frames, motors, n_observed=3)  # (B, T-1, 1, H, W)
    again = build_model(name, **model.hparams)            # rebuild from a checkpoint's hparams

See `base.WorldModel` for the interface and the observation protocol.
"""

from __future__ import annotations

from torch import nn

from .base import WorldModel, blind_mse
from .conv_lstm import ConvLSTM
from .neural_field import NeuralField
from .vae_lstm import VAELSTM, VAELSTMPixel

MODELS: dict[str, type[WorldModel]] = {
    "neural_field": NeuralField,
    "vae_lstm": VAELSTM,
    "vae_lstm_pixel": VAELSTMPixel,
    "conv_lstm": ConvLSTM,
}


def build_model(name: str, frame_shape: tuple[int, int, int] = (1, 32, 32), motor_dim: int = 0, **kwargs) -> WorldModel:
    """A world model from its registry name and constructor arguments (e.g. a checkpoint's `hparams`)."""
    if name not in MODELS:
        raise ValueError(f"unknown model {name!r}: expected one of {sorted(MODELS)}")
    return MODELS[name](frame_shape=tuple(frame_shape), motor_dim=motor_dim, **kwargs)


def count_parameters(model: nn.Module) -> int:
    """Number of scalar parameters (trainable or not)."""
    return sum(p.numel() for p in model.parameters())


__all__ = [
    "MODELS",
    "WorldModel",
    "NeuralField",
    "VAELSTM",
    "VAELSTMPixel",
    "ConvLSTM",
    "build_model",
    "count_parameters",
    "blind_mse",
]
