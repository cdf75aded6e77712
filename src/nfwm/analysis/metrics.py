"""The paper's measures on predicted frames: loss, trivial references, centroid continuity, selectivity.

Everything here is plain numpy on batched arrays; torch tensors are accepted and
converted (detached, moved to the CPU) first. Nothing here fits or samples, so
the same rollouts always give the same numbers.

    blind_mse, mse_per_step     prediction loss over the blind steps (Exp. 1)
    trivial_references          the MSE of an empty frame and of holding the last observed one
    centroids, displacements    intensity-weighted centre of each frame and its step-to-step jump
    failure_modes               displacement statistics and teleport rates (jumps over 3 px)
    selectivity                 body selectivity of the motor-gated channels (Exp. 3)

Conventions: frames are (B, T, H, W) or (B, T, 1, H, W); positions are (x, y) in
pixels with x the column and y the row and pixel centres at integer coordinates,
the convention of the worlds' `positions`.
"""

from __future__ import annotations

import warnings
from contextlib import contextmanager

import numpy as np

TELEPORT_THRESHOLD_PX = 3.0
"""A step longer than this is a teleport: the reach of the field's 7 x 7 kernel (3 px each side)."""


def as_numpy(x) -> np.ndarray:
    """A numpy array of `x`: torch tensors are detached and copied to the CPU, anything else goes through np.asarray."""
    if hasattr(x, "detach"):  # torch.Tensor, without importing torch here
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def squeeze_channel(frames: np.ndarray) -> np.ndarray:
    """(B, T, 1, H, W) -> (B, T, H, W); (B, T, H, W) is returned as is."""
    if frames.ndim == 5:
        if frames.shape[2] != 1:
            raise ValueError(f"frames must have one channel, got shape {frames.shape}")
        return frames[:, :, 0]
    if frames.ndim != 4:
        raise ValueError(f"frames must be (B, T, H, W) or (B, T, 1, H, W), got shape {frames.shape}")
    return frames


# --------------------------------------------------------------------------- loss


def blind_mse(pred, target) -> float:
    """Mean squared error over every element of `pred` and `target` (same shape).

    Pass the blind steps only, e.g. pred[:, n_observed:] and frames[:, n_observed:]:
    this is the paper's prediction loss.
    """
    pred, target = as_numpy(pred), as_numpy(target)
    if pred.shape != target.shape:
        raise ValueError(f"pred {pred.shape} and target {target.shape} differ in shape")
    return float(np.mean(_squared_error(pred, target)))


def _squared_error(pred: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(pred - target)^2 in float64, computed without float64 copies of the inputs (the same
    values as converting both first)."""
    err = np.subtract(pred, target, dtype=np.float64)
    return np.square(err, out=err)


def mse_per_step(pred, target) -> np.ndarray:
    """MSE at each time step, (B, T, ...) -> (T,): averaged over the batch and every pixel."""
    pred, target = as_numpy(pred), as_numpy(target)
    if pred.shape != target.shape or pred.ndim < 2:
        raise ValueError(f"pred {pred.shape} and target {target.shape} must be the same (B, T, ...) shape")
    err = _squared_error(pred, target)  # (B, T, ...)
    return err.reshape(err.shape[0], err.shape[1], -1).mean(axis=(0, 2))  # (T,)


def trivial_references(frames, n_observed: int) -> dict:
    """The MSE over the blind steps frames[:, n_observed:] of two predictors that know no physics.

    "empty_frame": predict all zeros. "last_observed": hold frames[:, n_observed - 1].
    A model that does not beat both has learned nothing about motion.
    """
    frames = as_numpy(frames).astype(np.float64)  # (B, T, 1, H, W) or (B, T, H, W)
    T = frames.shape[1]
    if not 1 <= n_observed < T:
        raise ValueError(f"n_observed must be in [1, {T - 1}] for {T} frames, got {n_observed}")
    blind = frames[:, n_observed:]  # (B, T - n_obs, ...)
    last = frames[:, n_observed - 1 : n_observed]  # (B, 1, ...), broadcast over the blind steps
    return {"empty_frame": float(np.mean(blind**2)), "last_observed": float(np.mean((blind - last) ** 2))}


# --------------------------------------------------------------------------- centroids


def centroids(frames) -> np.ndarray:
    """Intensity-weighted mean position of each frame, (..., H, W) -> (..., 2) as (x, y).

    Negative intensities are clipped to 0 first (a linear read-out can undershoot,
    and negative mass would pull the centre outside the frame). A frame with no
    positive intensity has no centre: its centroid is NaN, which `displacements`
    and `failure_modes` carry through and then exclude.
    """
    w = np.maximum(as_numpy(frames), 0.0, dtype=np.float64)  # (..., H, W), one float64 array
    H, W = w.shape[-2:]
    mass = w.sum(axis=(-2, -1))  # (...)
    rows, cols = np.arange(H, dtype=np.float64), np.arange(W, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        x = (w.sum(axis=-2) * cols).sum(axis=-1) / mass  # (...) column-weighted
        y = (w.sum(axis=-1) * rows).sum(axis=-1) / mass  # (...) row-weighted
    c = np.stack([x, y], axis=-1)  # (..., 2)
    c[mass <= 0] = np.nan
    return c


def displacements(pred) -> np.ndarray:
    """Centroid distance between consecutive frames, (B, T, H, W) or (B, T, 1, H, W) -> (B, T - 1), pixels.

    Pass the blind steps only (pred[:, n_observed:]): the paper measures the jumps
    of the free-running prediction. A step touching an empty frame is NaN.
    """
    c = centroids(squeeze_channel(as_numpy(pred)))  # (B, T, 2)
    return np.linalg.norm(np.diff(c, axis=1), axis=-1)  # (B, T - 1)


def failure_modes(displacements, threshold_px: float = TELEPORT_THRESHOLD_PX) -> dict:
    """Summary of step displacements (B, T - 1) (1-D: one sequence): continuity statistics and teleport rates.

    Returns mean, median, p95 (numpy's default linear percentile) and max
    displacement; teleport_rate_frame, the fraction of steps longer than
    `threshold_px`; teleport_rate_sequence, the fraction of sequences with at
    least one such step; n_steps and n_sequences, the counts those rates divide
    by; n_excluded_steps; threshold_px.

    NaN steps (a frame with nothing drawn) are excluded everywhere: they enter no
    statistic and count neither as teleports nor as smooth steps, and a sequence
    with no finite step is not counted at all. An empty prediction has no position,
    so calling it a jump or a non-jump would both be invented. With no finite step
    the statistics and rates are NaN and the counts 0.
    """
    d = as_numpy(displacements).astype(np.float64)
    if d.ndim == 1:
        d = d[None]  # one sequence
    if d.ndim != 2:
        raise ValueError(f"displacements must be (B, T - 1), got shape {d.shape}")
    finite = np.isfinite(d)  # (B, T - 1)
    jump = finite & (np.where(finite, d, 0.0) > threshold_px)  # (B, T - 1)
    counted_seq = finite.any(axis=1)  # (B,)
    vals = d[finite]
    n_steps, n_seq = int(finite.sum()), int(counted_seq.sum())
    nan = float("nan")
    return {
        "mean": float(vals.mean()) if n_steps else nan,
        "median": float(np.median(vals)) if n_steps else nan,
        "p95": float(np.percentile(vals, 95)) if n_steps else nan,
        "max": float(vals.max()) if n_steps else nan,
        "teleport_rate_frame": float(jump.sum() / n_steps) if n_steps else nan,
        "teleport_rate_sequence": float(jump.any(axis=1)[counted_seq].mean()) if n_seq else nan,
        "n_steps": n_steps,
        "n_sequences": n_seq,
        "n_excluded_steps": int(d.size - n_steps),
        "threshold_px": float(threshold_px),
    }


# --------------------------------------------------------------------------- selectivity


def masked_means(values: np.ndarray, arm: np.ndarray, ball: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pooled mean of |values| (N, ..., H, W) over arm-only and ball-only pixels (N, H, W) -> two (...) arrays."""
    a = np.abs(values)  # (N, ..., H, W)
    extra = a.ndim - 3  # channel axes between N and (H, W)
    arm = arm.reshape(arm.shape[:1] + (1,) * extra + arm.shape[1:])  # (N, 1.., H, W)
    ball = ball.reshape(ball.shape[:1] + (1,) * extra + ball.shape[1:])
    axes = (0, -2, -1)
    with np.errstate(invalid="ignore", divide="ignore"):
        arm_mean = (a * arm).sum(axis=axes) / arm.sum(axis=axes)
        ball_mean = (a * ball).sum(axis=axes) / ball.sum(axis=axes)
    return arm_mean, ball_mean


def selectivity(motor_maps, recon, arm_mask, ball_mask) -> np.ndarray:
    """Body selectivity of each motor-gated channel, (N, M, H, W) -> (M,).

        selectivity_i = (mean |motor_i| over arm / over ball) / (mean |recon| over arm / over ball)

    motor_maps (N, M, H, W): the M motor-gated field channels; recon (N, H, W): the
    reconstruction I_hat of the same N frames; arm_mask, ball_mask (N, H, W) bool:
    the simulator's object masks. Each mean is pooled over every selected pixel of
    all N frames, so a frame whose mask is empty adds nothing to that mask's means.
    Pixels inside both masks (the hand over the ball) belong to neither object and
    are left out of both. Values above 1 mean the channel is more active over the
    arm than the reconstruction alone requires. A zero denominator gives inf or
    NaN, as IEEE division does; nothing is clipped.
    """
    motor = as_numpy(motor_maps).astype(np.float64)  # (N, M, H, W)
    recon = as_numpy(recon).astype(np.float64)  # (N, H, W)
    arm_mask, ball_mask = as_numpy(arm_mask).astype(bool), as_numpy(ball_mask).astype(bool)
    if motor.ndim != 4 or recon.shape != motor.shape[:1] + motor.shape[2:]:
        raise ValueError(f"motor_maps must be (N, M, H, W) and recon (N, H, W), got {motor.shape} and {recon.shape}")
    if arm_mask.shape != recon.shape or ball_mask.shape != recon.shape:
        raise ValueError(f"masks must be (N, H, W) = {recon.shape}, got {arm_mask.shape} and {ball_mask.shape}")
    arm = arm_mask & ~ball_mask  # (N, H, W)
    ball = ball_mask & ~arm_mask
    motor_arm, motor_ball = masked_means(motor, arm, ball)  # (M,), (M,)
    recon_arm, recon_ball = masked_means(recon, arm, ball)  # (), ()
    with np.errstate(invalid="ignore", divide="ignore"):
        return (motor_arm / motor_ball) / (recon_arm / recon_ball)  # (M,)


def overall_selectivity(per_channel) -> float:
    """The paper's overall selectivity of one seed: the mean over its M motor channels (NaN if any is NaN)."""
    return float(np.mean(as_numpy(per_channel).astype(np.float64)))


@contextmanager
def quiet_all_nan():
    """Silence numpy's all-NaN slice warnings inside the block: a median or percentile over no
    finite value (an empty bin, a step no seed logged) stays NaN, as it should."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        yield
