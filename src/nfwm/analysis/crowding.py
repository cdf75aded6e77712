"""Experiment 4 (crowding): how a blind prediction of two balls degrades as they pass close.

Plain numpy and scipy.ndimage on batched arrays; nothing here fits or samples.

    blobs(frames)                 the two-blob decomposition of each frame
    track(...)                    the prediction's two blobs followed from the last observed frame on
    follows(tracks, truth, ...)   which true ball each track is on at each step
    swaps(...)                    an identity swap per sequence: the tracks exchange balls across the approach
    sequence_measures(...)        every per-sequence measure of one model on one test set
    binned(...)                   a measure's mean per bin of the minimum centre distance
    summarise(...)                what a run's metrics.json holds: per bin, close and far, the interference

The decomposition. Each frame (negative values clipped to 0) is blurred by a Gaussian of
`BLUR_SIGMA_PX`; its local maxima (3 x 3 neighbourhood) of at least `MIN_PEAK` are blob candidates
and the two highest are kept. Each is refined to sub-pixel by a Gaussian three-point fit: along
each axis, the vertex of the parabola through the log intensities of the blurred maximum and its
two neighbours (exact for an isolated Gaussian blob, and local, so a neighbouring blob pulls it
far less than a centroid window would). The frame shows one blob (a merge) when there is no
second maximum, when the second's blurred peak is below `MERGE_PEAK_FRACTION` of the first's, or
when the two positions are closer than `MERGE_DISTANCE_PX`; it shows none when no maximum reaches
`MIN_PEAK`. A ball whose prediction fades away therefore also reads as a merge: the proximity
dependence (close bins against far bins) is what tells crowding from fading.

The assignment. Two tracks start on the true balls at the last observed frame, with their true
velocities. At each blind step the two blobs are given to the tracks by the cheaper of the two
assignments (a 2 x 2 min-cost matching) between the blobs and the tracks' constant-velocity
forecasts; on a one-blob step both tracks sit on that blob and keep their velocities, on an empty
step both coast. A track's velocity is updated only between two consecutive steps whose blobs are
`close_px` or more apart: nearer, the maxima of two overlapping blobs sit inside their centres.

Swaps and merges. At a blind step where the tracks are `MERGE_DISTANCE_PX` or more apart and the
true balls `close_px` or more apart, each track follows the true ball that the cheaper 2 x 2
matching gives it. A sequence swaps when the majority matching over such steps before its closest
approach differs from the majority after it (a blob that follows ball A before and ball B after);
a sequence with no such step on one side has no swap value (NaN, left out of the rates). The merge
rate of a sequence is the fraction of its blind steps with the true balls `close_px` or more apart
at which the prediction shows one blob.

Bins of the minimum centre distance over the blind steps, pixels: `DISTANCE_BINS_PX`, left-closed
([0, 1), [1, 2), [2, 3), [3, 6), [6, 12), [12, inf)); sequences under `close_px` (3 px, the
world's) are "close", the others "far".
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from .metrics import as_numpy, squeeze_channel

BLUR_SIGMA_PX = 0.5
"""The small blur before the local maxima are found, pixels."""
MIN_PEAK = 0.05
"""A blurred local maximum below this intensity is not a blob."""
MERGE_PEAK_FRACTION = 0.3
"""One blob, not two, when the second blurred peak is below this fraction of the first."""
MERGE_DISTANCE_PX = 1.0
"""One blob, not two, when the two centroids are closer than this, pixels."""
DISTANCE_BINS_PX = (0.0, 1.0, 2.0, 3.0, 6.0, 12.0, math.inf)
"""Edges of the bins of the minimum centre distance over the blind steps, pixels (left-closed)."""
MEASURES = ("rel_mse", "blind_mse", "swap", "merge_rate", "position_error")
"""The per-sequence measures that are binned and summarised."""


def blobs(frames) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The two-blob decomposition of frames (..., H, W).

    Returns positions (..., 2, 2) as (x, y) pixels (both rows the one blob's where the frame shows
    one; NaN where it shows none), peaks (..., 2) the blurred peak heights of the two highest
    maxima (0 where absent) and count (...) the blobs the frame shows: 0, 1 or 2.
    """
    f = np.clip(as_numpy(frames).astype(np.float64), 0.0, None)
    lead, (H, W) = f.shape[:-2], f.shape[-2:]
    f = f.reshape(-1, H, W)  # (M, H, W)
    M = len(f)
    b = ndimage.gaussian_filter(f, sigma=(0, BLUR_SIGMA_PX, BLUR_SIGMA_PX), mode="constant")  # (M, H, W)
    is_max = (b == ndimage.maximum_filter(b, size=(1, 3, 3), mode="constant")) & (b >= MIN_PEAK)
    score = np.where(is_max, b, -np.inf).reshape(M, H * W)
    top = np.argsort(-score, axis=1, kind="stable")[:, :2]  # (M, 2) flat indices, highest first
    peaks = np.take_along_axis(score, top, axis=1)  # (M, 2)
    rows, cols = np.divmod(top, W)  # (M, 2)
    logb = np.log(np.pad(b, ((0, 0), (1, 1), (1, 1))).clip(min=1e-12))  # (M, H + 2, W + 2), padded by 1
    m = np.arange(M)[:, None]
    centre = logb[m, rows + 1, cols + 1]  # (M, 2)

    def vertex(minus, plus):
        """The sub-pixel offset of a parabola's vertex through (-1, minus), (0, centre), (1, plus)."""
        curve = minus - 2 * centre + plus  # < 0 at a strict maximum
        return np.where(curve < 0, 0.5 * (minus - plus) / np.where(curve < 0, curve, -1.0), 0.0).clip(-0.5, 0.5)

    x = cols + vertex(logb[m, rows + 1, cols], logb[m, rows + 1, cols + 2])  # (M, 2)
    y = rows + vertex(logb[m, rows, cols + 1], logb[m, rows + 2, cols + 1])
    pos = np.stack([x, y], axis=-1)  # (M, 2, 2)
    found = np.isfinite(peaks)  # (M, 2)
    peaks = np.where(found, peaks, 0.0)
    apart = np.linalg.norm(pos[:, 1] - pos[:, 0], axis=-1) >= MERGE_DISTANCE_PX  # NaN compares False
    two = found[:, 1] & (peaks[:, 1] >= MERGE_PEAK_FRACTION * peaks[:, 0]) & apart
    count = np.where(two, 2, np.where(found[:, 0], 1, 0))  # (M,)
    pos[count == 1, 1] = pos[count == 1, 0]
    pos[count == 0] = np.nan
    return pos.reshape(*lead, 2, 2), peaks.reshape(*lead, 2), count.reshape(lead)


def _cheaper_swapped(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N,) bool: pairing a[:, 0]-b[:, 1] and a[:, 1]-b[:, 0] costs less than the identity, a and b (N, 2, 2),
    the cost the summed squared distances. The difference is 2 (a0 - a1).(b0 - b1): the pairs cross where the
    two separations point apart, whatever both share (the common fall under gravity)."""
    return ((a[:, 0] - a[:, 1]) * (b[:, 0] - b[:, 1])).sum(-1) < 0


def track(blob_pos, count, start_pos, start_vel, close_px: float) -> np.ndarray:
    """Follow the prediction's blobs (N, L, 2, 2) with counts (N, L) from true starts (N, 2, 2)
    moving at start_vel (N, 2, 2); returns the tracks (N, L, 2, 2) (see the module docstring)."""
    blob_pos, count = as_numpy(blob_pos).astype(np.float64), as_numpy(count)
    pos, vel = as_numpy(start_pos).astype(np.float64), as_numpy(start_vel).astype(np.float64)
    N, L = count.shape
    tracks = np.empty((N, L, 2, 2))
    prev_clear = np.ones(N, bool)  # the start: two balls at their true places
    for t in range(L):
        expect = pos + vel  # (N, 2, 2) constant-velocity forecasts
        b = np.nan_to_num(blob_pos[:, t])  # (N, 2, 2)
        two, one = count[:, t] == 2, count[:, t] == 1
        swap = two & _cheaper_swapped(expect, b)
        new = np.where(swap[:, None, None], b[:, ::-1], b)
        new = np.where(one[:, None, None], b[:, :1], new)  # both tracks on the one blob
        new = np.where((count[:, t] == 0)[:, None, None], expect, new)  # nothing to see: coast
        clear = two & (np.linalg.norm(b[:, 1] - b[:, 0], axis=-1) >= close_px)
        vel = np.where((clear & prev_clear)[:, None, None], new - pos, vel)
        pos, prev_clear = new, clear
        tracks[:, t] = pos
    return tracks


def follows(tracks, truth, close_px: float) -> np.ndarray:
    """(N, L) int: 0 where each track follows its own ball, 1 where they follow each other's, -1 where
    undefined (tracks under MERGE_DISTANCE_PX apart or true balls under close_px apart). tracks, truth (N, L, 2, 2)."""
    tracks, truth = as_numpy(tracks).astype(np.float64), as_numpy(truth).astype(np.float64)
    N, L = tracks.shape[:2]
    crossed = _cheaper_swapped(tracks.reshape(N * L, 2, 2), truth.reshape(N * L, 2, 2)).reshape(N, L)
    defined = (np.linalg.norm(tracks[:, :, 1] - tracks[:, :, 0], axis=-1) >= MERGE_DISTANCE_PX) & (
        np.linalg.norm(truth[:, :, 1] - truth[:, :, 0], axis=-1) >= close_px
    )
    return np.where(defined, crossed.astype(int), -1)


def swaps(follow, closest: np.ndarray) -> np.ndarray:
    """(N,) float: 1 where the majority matching of the defined steps before step `closest` (N,) (an index
    into the L steps of `follow` (N, L)) differs from that after it, 0 where it does not, NaN where a side
    has no defined step."""
    follow = as_numpy(follow)
    t = np.arange(follow.shape[1])[None, :]
    out = np.full(len(follow), np.nan)
    sides = []
    for side in (t < closest[:, None], t > closest[:, None]):
        ok = side & (follow >= 0)  # (N, L)
        n = ok.sum(1)
        sides.append((n, np.where(ok, follow, 0).sum(1) * 2 > n))  # majority crossed (a tie is not)
    (n0, before), (n1, after) = sides
    has = (n0 > 0) & (n1 > 0)
    out[has] = (before != after)[has]
    return out


def sequence_measures(preds, frames, positions, n_observed: int, close_px: float) -> dict[str, np.ndarray]:
    """Every per-sequence measure of blind predictions preds (N, T-1, [1,] H, W) of frames (N, T, [1,] H, W)
    whose balls are at positions (N, T, 2, 2); each value an (N,) array (see the module docstring).

    min_distance, closest_step: the minimum true centre distance over the blind steps t >= n_observed and
    its step t; blind_mse; empty_mse (of the empty frame); rel_mse = blind_mse / empty_mse; swap (NaN
    where undefined); merge_rate (NaN without a step where the balls are apart); position_error, the mean
    distance of the tracks to the balls under the cheaper pairing, pixels; n_blobs_mean.
    """
    preds, frames = squeeze_channel(as_numpy(preds)), squeeze_channel(as_numpy(frames))
    positions = as_numpy(positions).astype(np.float64)
    if n_observed < 1 or n_observed >= frames.shape[1]:
        raise ValueError(f"n_observed must be in [1, {frames.shape[1] - 1}], got {n_observed}")
    pred = preds[:, n_observed - 1 :].astype(np.float64)  # (N, L, H, W), L blind steps
    true = frames[:, n_observed:].astype(np.float64)
    truth = positions[:, n_observed:]  # (N, L, 2, 2)
    dist = np.linalg.norm(truth[:, :, 1] - truth[:, :, 0], axis=-1)  # (N, L)
    closest = dist.argmin(axis=1)  # (N,) index into the blind steps
    blind_mse = ((pred - true) ** 2).mean(axis=(1, 2, 3))
    empty_mse = (true**2).mean(axis=(1, 2, 3))
    bpos, _, count = blobs(pred)  # (N, L, 2, 2), (N, L)
    last = positions[:, n_observed - 1]  # (N, 2, 2) the last observed frame's balls
    vel = last - positions[:, n_observed - 2] if n_observed >= 2 else np.zeros_like(last)
    tr = track(bpos, count, last, vel, close_px)
    apart = dist >= close_px  # (N, L)
    with np.errstate(invalid="ignore", divide="ignore"):
        merge_rate = ((count == 1) & apart).sum(1) / apart.sum(1)
        rel_mse = blind_mse / empty_mse
    n, L = dist.shape
    flat_tr, flat_truth = tr.reshape(n * L, 2, 2), truth.reshape(n * L, 2, 2)
    crossed = _cheaper_swapped(flat_tr, flat_truth)
    paired = np.where(crossed[:, None, None], flat_truth[:, ::-1], flat_truth)
    err = np.linalg.norm(flat_tr - paired, axis=-1).mean(-1).reshape(n, L)  # (N, L)
    return {
        "min_distance": dist.min(axis=1),
        "closest_step": closest + n_observed,
        "blind_mse": blind_mse,
        "empty_mse": empty_mse,
        "rel_mse": rel_mse,
        "swap": swaps(follows(tr, truth, close_px), closest),
        "merge_rate": merge_rate,
        "position_error": err.mean(axis=1),
        "n_blobs_mean": count.mean(axis=1).astype(np.float64),
    }


def bin_index(min_distance) -> np.ndarray:
    """(N,) the DISTANCE_BINS_PX bin of each minimum distance."""
    return np.digitize(as_numpy(min_distance), DISTANCE_BINS_PX[1:-1], right=False)


def binned(values, min_distance) -> tuple[list[float], list[int]]:
    """A measure's mean over the sequences of each distance bin (NaN values left out; NaN for an empty
    bin) and the number of sequences with a value in each bin."""
    v, k = as_numpy(values).astype(np.float64), bin_index(min_distance)
    means, counts = [], []
    for i in range(len(DISTANCE_BINS_PX) - 1):
        sel = v[(k == i) & np.isfinite(v)]
        means.append(float(sel.mean()) if len(sel) else float("nan"))
        counts.append(int(len(sel)))
    return means, counts


def summarise(m: dict[str, np.ndarray], close_px: float) -> dict:
    """metrics.json's "crowding" of one model: each measure per bin, over the close (< close_px) and the
    far sequences, and the interference: close over far relative blind MSE."""
    d = m["min_distance"]
    out: dict = {"bins_px": list(DISTANCE_BINS_PX), "close_px": float(close_px), "by_bin": {}, "close": {}, "far": {}}
    for key in MEASURES:
        out["by_bin"][key], out["by_bin"][f"n_{key}"] = binned(m[key], d)
        for name, sel in (("close", d < close_px), ("far", d >= close_px)):
            v = m[key][sel]
            v = v[np.isfinite(v)]
            out[name][key] = float(v.mean()) if len(v) else float("nan")
    out["close"]["n"], out["far"]["n"] = int((d < close_px).sum()), int((d >= close_px).sum())
    c, f = out["close"]["rel_mse"], out["far"]["rel_mse"]
    out["interference"] = c / f if math.isfinite(c) and math.isfinite(f) and f > 0 else float("nan")
    out["swap_excess"] = out["close"]["swap"] - out["far"]["swap"]
    return out
