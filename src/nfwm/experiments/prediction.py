"""Experiment 1: blind prediction of ballistic and puck motion, and its failure modes.

A world model observes the first `n_observed` (3) frames of each sequence and predicts
the rest blind. One run = one world x one model x one seed:

    train   `training.fit` on `data.n_train` sequences generated from the run's seed; a stage's
            goal (the VAE's sharp reconstructions) is checked on the run's validation set
            (`data.validation_set`, 64 sequences of their own seed)
    test    a fixed set of `data.n_test` sequences from `data.TEST_SEED`, a seed no
            training run uses, identical for every model and seed
    measure blind-step MSE (overall and per blind step: the error over the horizon), the
            trivial references (an empty frame; the last observed frame held still), and
            the failure-mode analysis: the centroid of each predicted frame, its
            displacement between consecutive blind steps (mean, median, 95th percentile,
            max) and the teleport rate per frame and per sequence at 3.0 px; for a VAE,
            its held-out reconstruction MSE beside the empty frame's

Outputs in the run directory: `config.toml`, `world_model/` (checkpoint.pt and the
training curve metrics.jsonl), `rollouts.npz` and, last, `metrics.json`.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from .. import data as datasets
from ..analysis import metrics
from ..analysis.metrics import TELEPORT_THRESHOLD_PX
from ..config import RunConfig, to_toml
from ..io import NfwmError, atomic_savez, atomic_write_json, atomic_write_text
from ..models import build_model, count_parameters
from ..training import fit, resolve_device

# Sequences whose full predictions are stored in rollouts.npz for the figures.
FIGURE_SEQUENCES = 16
# Sequences per forward pass when a whole test set is rolled out (also the catching runs').
EVAL_BATCH = 64


@torch.no_grad()
def predict(model, frames: torch.Tensor, motors, n_observed: int, device, batch: int = EVAL_BATCH) -> torch.Tensor:
    """Blind rollouts of a whole test set in batches: (N, T-1, 1, H, W) on the CPU."""
    model.eval()
    out = []
    for i in range(0, len(frames), batch):
        f = frames[i : i + batch].to(device)
        m = None if motors is None else motors[i : i + batch].to(device)
        out.append(model.rollout(f, m, n_observed).float().cpu())
    model.train()
    return torch.cat(out)


def evaluate(preds: torch.Tensor, frames: torch.Tensor, n_observed: int) -> dict:
    """Every Experiment 1 measure of blind predictions preds (N, T-1, 1, H, W) of frames (N, T, 1, H, W)."""
    blind_pred = preds[:, n_observed - 1 :].numpy()  # (N, T - n_observed, 1, H, W)
    blind_true = frames[:, n_observed:].numpy()
    per_step = metrics.mse_per_step(blind_pred, blind_true)
    refs = metrics.trivial_references(frames.numpy(), n_observed)
    disp = metrics.displacements(blind_pred)  # (N, T - n_observed - 1)
    true_disp = metrics.displacements(blind_true)
    return {
        "blind_mse": float(np.mean(per_step)),
        "mse_per_blind_step": [float(v) for v in per_step],
        "references": {k: float(v) for k, v in refs.items()},
        "beats_references": bool(np.mean(per_step) < min(refs.values())),
        "failure_modes": metrics.failure_modes(disp, threshold_px=TELEPORT_THRESHOLD_PX),
        "true_motion": metrics.failure_modes(true_disp, threshold_px=TELEPORT_THRESHOLD_PX),
    }


def _start(cfg: RunConfig, run_dir: Path) -> torch.device:
    """Check the run's settings, print its config and write config.toml; returns the device."""
    if cfg.extra:
        raise NfwmError(f"the prediction experiment takes no extra settings, got extra.{sorted(cfg.extra)[0]}")
    run_dir.mkdir(parents=True, exist_ok=True)
    config_text = to_toml(cfg)
    print(f"# run {run_dir}\n{config_text}", flush=True)
    atomic_write_text(run_dir / "config.toml", config_text)
    return resolve_device(cfg.train.device)


def _model(cfg: RunConfig, world, device):
    torch.manual_seed(cfg.seed)  # the model's initialisation
    return build_model(
        cfg.model.name, frame_shape=world.frame_shape, motor_dim=world.action_dim, **cfg.model.kwargs
    ).to(device)


def _probe_eval(test, n_obs: int, device):
    """The training curve's evaluation: blind MSE on the first (up to 64) test sequences."""
    probe = test[: min(64, len(test.frames))]

    def eval_fn(m) -> dict:
        p = predict(m, probe.frames, probe.motors, n_obs, device)
        return {"test_blind_mse": float(((p[:, n_obs - 1 :] - probe.frames[:, n_obs:]) ** 2).mean())}

    return eval_fn


def run(cfg: RunConfig, run_dir: str | Path, progress: bool = True) -> dict:
    run_dir = Path(run_dir)
    device = _start(cfg, run_dir)
    t0 = time.perf_counter()
    world, train = datasets.dataset(cfg.world, cfg.data.n_train, cfg.data.seq_len, cfg.seed, cfg.data.world)
    _, test = datasets.dataset(cfg.world, cfg.data.n_test, cfg.data.seq_len, datasets.TEST_SEED, cfg.data.world)
    t_data = time.perf_counter() - t0
    t1 = time.perf_counter()
    model, train_logs = train_world_model(cfg, run_dir, world, train, test, device, progress)
    return _finish(cfg, run_dir, model, test, train_logs, t_data, time.perf_counter() - t1, device)


def train_world_model(cfg: RunConfig, run_dir: Path, world, train, test, device, progress: bool):
    """The run's world model, built from its seed and trained by `fit` in run_dir/world_model: the
    training curve evaluated on the first test sequences, a stage's goal checked on the run's
    validation set, a first stage shared with other models kept in (and taken from) the stage cache
    (`nfwm.stage_cache`). Returns (model, fit's logs); the crowding experiment trains the same way."""
    model = _model(cfg, world, device)
    train_logs = fit(
        model,
        cfg,
        run_dir / "world_model",
        train,
        eval_fn=_probe_eval(test, cfg.data.n_observed, device),
        progress=progress,
        validation=datasets.validation_set(cfg.world, cfg.data.seq_len, cfg.seed, cfg.data.world),
        # The VAE-LSTM's two variants train the same VAE: the second run takes it from here.
        stage_cache=datasets.default_cache_dir() / "stages",
    )
    return model, train_logs


def _finish(
    cfg: RunConfig, run_dir: Path, model, test, train_logs: dict, t_data: float, t_train: float, device
) -> dict:
    """Evaluate the trained model on the test set; write rollouts.npz, then metrics.json."""
    n_obs = cfg.data.n_observed
    t1 = time.perf_counter()
    preds = predict(model, test.frames, test.motors, n_obs, device)
    result = evaluate(preds, test.frames, n_obs)
    blind_pred = preds[:, n_obs - 1 :]
    k = min(FIGURE_SEQUENCES, len(preds))
    atomic_savez(
        run_dir / "rollouts.npz",
        frames=test.frames[:k, :, 0].numpy(),  # (k, T, H, W) truth
        preds=preds[:k, :, 0].numpy(),  # (k, T-1, H, W); preds[:, t] predicts frames[:, t+1]
        positions=test.positions[:k, :, 0].numpy(),  # (k, T, 2) true object centre
        pred_centroids=metrics.centroids(blind_pred[:, :, 0].numpy()),  # (N, T - n_obs, 2)
        true_centroids=metrics.centroids(test.frames[:, n_obs:, 0].numpy()),
        displacements=metrics.displacements(blind_pred.numpy()),  # (N, T - n_obs - 1)
        n_observed=np.int64(n_obs),
    )
    if hasattr(model, "encode") and hasattr(model, "decode"):  # a VAE: how sharp its frames are
        result["vae_reconstruction"] = model.reconstruction(test.frames, batch=EVAL_BATCH * 8)
    t_eval = time.perf_counter() - t1
    out = {
        **cfg.identity(),
        "n_params": count_parameters(model),
        "n_test": int(len(test.frames)),
        "n_observed": n_obs,
        "seq_len": cfg.data.seq_len,
        **result,
        "train": train_logs,
        "wall_time_s": {"data": t_data, "train": t_train, "eval": t_eval},
        "device": str(device),
    }
    atomic_write_json(run_dir / "metrics.json", out)
    return out
