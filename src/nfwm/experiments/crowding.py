"""Experiment 4: crowding, the paper's open prediction. Does a blind prediction of two balls degrade
when they pass close, as human multiple-object tracking does?

The world is `balls` (nfwm.worlds.balls): two independent balls under gravity, no collisions, a share
`close_share` of the sequences passing within `close_px` during the blind steps. One run = one model
x one seed, trained as Experiment 1 trains it (prediction.py: the same protocol, observe
`n_observed` frames, predict the rest blind):

    train   `training.fit` on `data.n_train` two-ball sequences of the run's seed, validated on
            `data.validation_set`
    test    `data.n_test` sequences from `data.TEST_SEED`, identical for every model and seed
    measure Experiment 1's measures (blind MSE, references, centroid failure modes) and, per test
            sequence, the crowding measures of `nfwm.analysis.crowding` (the minimum centre
            distance and its step, blind and relative MSE, the two-blob tracks, swaps, merges),
            summarised per distance bin and over the close and the far sequences

Outputs: `config.toml`, `world_model/`, `rollouts.npz` (the first sequences for figures, both balls'
positions), `crowding.npz` (every per-sequence measure) and, last, `metrics.json` (its "crowding").

`measure(model, test, n_observed, close_px, device)` scores any world model on a two-ball test set;
the report scores the single-ball models of Experiment 1 with it.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from .. import data as datasets
from ..analysis import crowding, metrics
from ..config import RunConfig
from ..io import NfwmError, atomic_savez, atomic_write_json
from ..models import count_parameters
from . import prediction

WORLD = "balls"
"""The world of the crowding experiment."""
MEASURES_FILE = "crowding.npz"
"""A crowding run's per-sequence measures of its test set."""


def check(cfg: RunConfig, world) -> None:
    """No extra settings, and the world's blind phase and episode are the data's: else a one-line NfwmError."""
    if cfg.extra:
        raise NfwmError(f"the crowding experiment takes no extra settings, got extra.{sorted(cfg.extra)[0]}")
    p, d = world.params, cfg.data
    for key, have, want in (
        ("first_blind_step", p.first_blind_step, d.n_observed),
        ("episode_steps", p.episode_steps, d.seq_len),
    ):
        if have != want:
            what = "data.n_observed" if key == "first_blind_step" else "data.seq_len"
            raise NfwmError(
                f"the crowding experiment needs data.world.{key} = {what} ({have} vs {want}): "
                f"add --set data.world.{key}={want}"
            )


def measure(model, test, n_observed: int, close_px: float, device) -> tuple[torch.Tensor, dict[str, np.ndarray]]:
    """Blind rollouts of the test set (N, T-1, 1, H, W) and their per-sequence crowding measures."""
    preds = prediction.predict(model, test.frames, test.motors, n_observed, device)
    m = crowding.sequence_measures(preds.numpy(), test.frames.numpy(), test.positions.numpy(), n_observed, close_px)
    return preds, m


def run(cfg: RunConfig, run_dir: str | Path, progress: bool = True) -> dict:
    run_dir = Path(run_dir)
    world, test = datasets.dataset(cfg.world, cfg.data.n_test, cfg.data.seq_len, datasets.TEST_SEED, cfg.data.world)
    check(cfg, world)
    device = prediction._start(cfg, run_dir)
    t0 = time.perf_counter()
    _, train = datasets.dataset(cfg.world, cfg.data.n_train, cfg.data.seq_len, cfg.seed, cfg.data.world)
    t_data = time.perf_counter() - t0
    n_obs = cfg.data.n_observed
    t1 = time.perf_counter()
    model, train_logs = prediction.train_world_model(cfg, run_dir, world, train, test, device, progress)
    t_train = time.perf_counter() - t1
    t2 = time.perf_counter()
    preds, m = measure(model, test, n_obs, world.params.close_px, device)
    result = prediction.evaluate(preds, test.frames, n_obs)
    k = min(prediction.FIGURE_SEQUENCES, len(preds))
    atomic_savez(
        run_dir / "rollouts.npz",
        frames=test.frames[:k, :, 0].numpy(),  # (k, T, H, W) truth
        preds=preds[:k, :, 0].numpy(),  # (k, T-1, H, W); preds[:, t] predicts frames[:, t+1]
        positions=test.positions[:k].numpy(),  # (k, T, 2, 2) both balls' centres
        displacements=metrics.displacements(preds[:, n_obs - 1 :].numpy()),  # (N, T - n_obs - 1)
        n_observed=np.int64(n_obs),
    )
    atomic_savez(run_dir / MEASURES_FILE, **m)
    out = {
        **cfg.identity(),
        "n_params": count_parameters(model),
        "n_test": int(len(test.frames)),
        "n_observed": n_obs,
        "seq_len": cfg.data.seq_len,
        **result,
        "crowding": crowding.summarise(m, world.params.close_px),
        "train": train_logs,
        "wall_time_s": {"data": t_data, "train": t_train, "eval": time.perf_counter() - t2},
        "device": str(device),
    }
    atomic_write_json(run_dir / "metrics.json", out)
    return out
