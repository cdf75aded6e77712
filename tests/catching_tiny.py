"""The tiny catching setup the catching tests share: a 15 x 40 arm with 8-step episodes, tiny models
and a preset that runs a whole catching run in seconds."""

from __future__ import annotations

from pathlib import Path

from nfwm.config import resolve
from nfwm.worlds.arm import ArmWorld

ROOT = Path(__file__).resolve().parents[1]

WORLD = dict(height=15, width=40, ball_start_height_m=0.9, dt_s=0.02, episode_steps=8, substeps=1)

N_OBS = 3

SMALL = dict(channels=[4, 4], feature_dim=8, hidden_dim=8)


def tiny_world(cls=ArmWorld, **overrides):
    return cls(**{**WORLD, **overrides})


def tiny_preset() -> dict:
    return {
        "catching": {
            "data": {"n_train": 8, "n_test": 4, "seq_len": 6, "n_observed": N_OBS, "world": dict(WORLD)},
            "train": {"steps": 2, "batch_size": 4, "warmup_steps": 0, "checkpoint_every": 1, "log_every": 1},
            "extra": {
                "eval_episodes": 6,
                "figure_episodes": 2,
                "analysis_sequences": 2,
                "catch_predictor": {
                    "n_episodes": 8,
                    "n_test_episodes": 4,
                    "steps": 2,
                    "batch_size": 4,
                    "channels": [4, 4],
                    "feature_dim": 8,
                    "hidden_dim": 8,
                    "counterfactual_balls": 1,
                    "ball_removed_fraction": 0.5,
                },
                "policy": {
                    "n_starts": 4,
                    "steps": 2,
                    "batch_size": 2,
                    "eval_every": 1,
                    "channels": [4, 4],
                    "feature_dim": 8,
                    "hidden_dim": 8,
                },
            },
            "neural_field": {"model": {"kwargs": {"channels": 4}}, "train": {"grad_clip": 0.02}},
        }
    }


def tiny_config(model, overrides=()):
    return resolve(tiny_preset(), "catching", "arm", model, 0, list(overrides))
