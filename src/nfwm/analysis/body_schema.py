"""Experiment 3: body-selective motor channels of the arm's neural field (an analysis, no training).

Reads the catching runs' neural-field world models, `runs/catching/arm/neural_field/seed<k>/`:
their `rollouts.npz` holds held-out motor-babbling sequences with the true frames, the
field's predictions `preds`, its motor-gated channels `motor_channels` and the simulator's
arm and ball masks. Per seed and per motor channel i (shoulder C, shoulder R, elbow C,
elbow R), the paper's index with masks from the simulator (`metrics.selectivity`):

    selectivity_i = (mean |motor_i| over arm / over ball) / (mean |recon| over arm / over ball)

with recon the model's predicted frame. preds[:, t] and motor_channels[:, t] come from the
same field state h_{t+1}, which predicts frames[:, t + 1], so they are scored against the
masks of frame t + 1. Every predicted step of every stored sequence is pooled (`steps="all"`:
the paper says "evaluation rollouts" and names no phase); `steps="blind"` keeps only the
steps the field predicted without visual input. Overall selectivity of a seed = the mean
of its 4 channels.

Over seeds (`analyse`): `stats.summary` of the overall and per-channel selectivities, the
one-sided exact Wilcoxon test that they exceed 1, and the Spearman correlation of the
world model's held-out blind MSE (metrics.json `world_model.test_blind_mse`) with the
overall selectivity. The returned dict follows the results keys of `macros.MACRO_SPECS`
under `body_schema`, plus `seeds` (per seed) and `figure` (the maps of Fig. 6).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..io import NfwmError
from ..runs import METRICS_FILE
from . import metrics, stats
from .macros import MOTOR_CHANNELS
from .runs import ROLLOUTS_FILE, finished_runs, group_dir

MODEL = "neural_field"
# Keys of a catching run's rollouts.npz this analysis reads (written by nfwm.experiments.catching).
REQUIRED = ("preds", "motor_channels", "masks", "frames", "n_observed")
ARM, BALL = 0, 1  # order of the arm world's object masks (ArmWorld.object_names)


def seed_dirs(runs_dir: str | Path, model: str = MODEL) -> dict[int, Path]:
    """{seed: run directory} of the finished catching runs of `model` (metrics.json present)."""
    return dict(sorted(finished_runs(runs_dir).get(("catching", "arm", model), {}).items()))


def load_rollouts(run_dir: str | Path, steps: str = "all") -> dict:
    """The aligned arrays of one run for the selectivity, pooled over its stored sequences.

    Returns motor (N, 4, H, W), recon (N, H, W), arm and ball (N, H, W) bool, frame (N, H, W)
    the true frame each prediction targets, and seq, step (N,) the sequence and the index t
    of preds[:, t] of each row, N = sequences x steps kept. steps: "all" or "blind".
    """
    path = Path(run_dir) / ROLLOUTS_FILE
    if steps not in ("all", "blind"):
        raise NfwmError(f"steps must be 'all' or 'blind', got {steps!r}")
    if not path.exists():
        raise NfwmError(f"{path} is missing: the catching run has not written its evaluation rollouts")
    with np.load(path) as z:
        lacking = [k for k in REQUIRED if k not in z.files]
        if lacking:
            raise NfwmError(
                f"{path} lacks {', '.join(lacking)} (has {', '.join(z.files)}): "
                f"body-schema analysis needs a neural-field catching run's rollouts"
            )
        preds, motor = z["preds"].astype(np.float64), z["motor_channels"].astype(np.float64)
        masks, frames, n_obs = z["masks"].astype(bool), z["frames"].astype(np.float64), int(z["n_observed"])
    k, Tp = preds.shape[:2]  # preds (k, T-1, H, W)
    if motor.shape[:2] != (k, Tp) or motor.shape[2] != len(MOTOR_CHANNELS) or motor.shape[3:] != preds.shape[2:]:
        raise NfwmError(f"{path}: motor_channels {motor.shape} must be (k, T-1, 4, H, W) beside preds {preds.shape}")
    if masks.shape[:3] != (k, Tp + 1, 2) or frames.shape[:2] != (k, Tp + 1):
        raise NfwmError(
            f"{path}: masks {masks.shape} and frames {frames.shape} must have T = {Tp + 1} steps, "
            f"2 objects (arm, ball), one more step than preds {preds.shape}"
        )
    # preds[:, t] predicts frames[:, t + 1]: score it against that frame's masks.
    t0 = n_obs - 1 if steps == "blind" else 0
    idx = np.arange(t0, Tp)  # (S,) kept indices t of preds
    H, W = preds.shape[2:]
    return {
        "motor": motor[:, idx].reshape(-1, len(MOTOR_CHANNELS), H, W),  # (k*S, 4, H, W)
        "recon": preds[:, idx].reshape(-1, H, W),  # (k*S, H, W)
        "arm": masks[:, idx + 1, ARM].reshape(-1, H, W),  # (k*S, H, W)
        "ball": masks[:, idx + 1, BALL].reshape(-1, H, W),
        "frame": frames[:, idx + 1].reshape(-1, H, W),
        "seq": np.repeat(np.arange(k), len(idx)),  # (k*S,)
        "step": np.tile(idx, k),
        "n_observed": n_obs,
    }


def seed_selectivity(r: dict) -> dict:
    """{channel: selectivity, ..., "overall": mean of the 4} of one run's `load_rollouts` arrays."""
    sel = metrics.selectivity(r["motor"], r["recon"], r["arm"], r["ball"])  # (4,)
    out = {ch: float(v) for ch, v in zip(MOTOR_CHANNELS, sel)}
    out["overall"] = metrics.overall_selectivity(sel)
    return out


def figure_maps(r: dict) -> dict:
    """One frame of a run for Fig. 6: the 4 motor-channel maps, the prediction, the truth and the masks.

    The frame shown is a blind one where possible (there the field carries the arm on its
    own; while it observes, the input drives every channel over both objects): among the
    frames where both objects are visible apart, the one with the most ball-only pixels (the
    earliest on ties), so the ball's contour is as large as it gets with the arm beside it.
    """
    arm_only = (r["arm"] & ~r["ball"]).sum(axis=(1, 2))  # (N,)
    ball_only = (r["ball"] & ~r["arm"]).sum(axis=(1, 2))
    blind = r["step"] >= r["n_observed"] - 1  # preds[:, t] of an unseen frame
    score = np.where(arm_only > 0, ball_only, -1)
    if (score[blind] > 0).any():
        score = np.where(blind, score, -1)
    if score.max() <= 0:
        raise NfwmError("no stored frame shows the arm and the ball apart: nothing to draw for Fig. 6")
    i = int(np.argmax(score))
    return {
        "maps": r["motor"][i],
        "recon": r["recon"][i],
        "frame": r["frame"][i],
        "arm": r["arm"][i],
        "ball": r["ball"][i],
        "sequence": int(r["seq"][i]),
        "step": int(r["step"][i]),
        "blind": bool(r["step"][i] >= r["n_observed"] - 1),
        "channels": list(MOTOR_CHANNELS),
    }


def world_model_loss(run_dir: Path) -> float | None:
    """The arm world model's held-out blind MSE from metrics.json, or None if the run lacks it."""
    m = json.loads((run_dir / METRICS_FILE).read_text(encoding="utf-8"))
    v = (m.get("world_model") or {}).get("test_blind_mse")
    return None if v is None else float(v)


def analyse(runs_dir: str | Path, steps: str = "all", model: str = MODEL) -> dict:
    """Experiment 3 over every finished neural-field catching run of `runs_dir`.

    Returns the results of `body_schema` in the macro keys (selectivity summary with n,
    vs_one {W, p}, <channel>.selectivity summary, <channel>.vs_one {W, p},
    loss_correlation {rho, p}), beside them `seeds` {seed: {channel: value, overall, loss,
    run_dir}}, `missing` (one line per run that could not be used and why), `steps`, and
    `figure`: figure_maps of the seed whose overall selectivity is nearest the median
    (numpy arrays; None without any usable seed).
    """
    per_seed, missing, loaded = {}, [], {}
    dirs = seed_dirs(runs_dir, model)
    if not dirs:
        missing.append(f"no finished run in {group_dir(runs_dir, 'catching', 'arm', model)}")
    for seed, d in dirs.items():
        try:
            r = load_rollouts(d, steps)
        except NfwmError as exc:
            missing.append(f"seed {seed}: {exc}")
            continue
        sel = seed_selectivity(r)
        loss = world_model_loss(d)
        if loss is None:
            missing.append(f"seed {seed}: {d / 'metrics.json'} has no world_model.test_blind_mse (loss correlation)")
        per_seed[seed] = {**sel, "loss": loss, "run_dir": str(d)}
        loaded[seed] = r
    seeds = sorted(per_seed)
    overall = [per_seed[s]["overall"] for s in seeds]
    out = {"selectivity": stats.summary(overall), "vs_one": stats.wilcoxon_greater_than_one(overall)}
    for ch in MOTOR_CHANNELS:
        values = [per_seed[s][ch] for s in seeds]
        out[ch] = {"selectivity": stats.summary(values), "vs_one": stats.wilcoxon_greater_than_one(values)}
    with_loss = [s for s in seeds if per_seed[s]["loss"] is not None]
    out["loss_correlation"] = stats.spearman(
        [per_seed[s]["loss"] for s in with_loss], [per_seed[s]["overall"] for s in with_loss]
    )
    out.update(seeds=per_seed, missing=missing, steps=steps, n_seeds=len(seeds), figure=None)
    finite = [s for s in seeds if np.isfinite(per_seed[s]["overall"])]
    if finite:
        med = float(np.median([per_seed[s]["overall"] for s in finite]))
        pick = min(finite, key=lambda s: (abs(per_seed[s]["overall"] - med), s))
        try:
            out["figure"] = {**figure_maps(loaded[pick]), "seed": pick, "selectivity": per_seed[pick]}
        except NfwmError as exc:
            missing.append(f"seed {pick} (Fig. 6): {exc}")
    return out
