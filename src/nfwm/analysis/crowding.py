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

from .metrics import as_numpy, quiet_all_nan, squeeze_channel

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
    m = np.arange(M)[:, None]
    # The two highest maxima, highest first, ties to the lower flat index: two argmax passes (the
    # first occurrence wins), where a full stable sort of every pixel took most of the time.
    first = score.argmax(axis=1)[:, None]  # (M, 1) flat indices
    peak1 = np.take_along_axis(score, first, axis=1)  # (M, 1)
    score[m, first] = -np.inf  # (a row without a second maximum only needs peaks -inf there)
    top = np.concatenate([first, score.argmax(axis=1)[:, None]], axis=1)  # (M, 2)
    peaks = np.concatenate([peak1, np.take_along_axis(score, top[:, 1:], axis=1)], axis=1)  # (M, 2)
    rows, cols = np.divmod(top, W)  # (M, 2)
    padded = np.pad(b, ((0, 0), (1, 1), (1, 1)))  # (M, H + 2, W + 2), padded by 1

    def logb(r, c):
        """log of the blurred frames at padded rows r and columns c (M, 2): only the pixels the vertex reads."""
        return np.log(padded[m, r, c].clip(min=1e-12))

    centre = logb(rows + 1, cols + 1)  # (M, 2)

    def vertex(minus, plus):
        """The sub-pixel offset of a parabola's vertex through (-1, minus), (0, centre), (1, plus)."""
        curve = minus - 2 * centre + plus  # < 0 at a strict maximum
        return np.where(curve < 0, 0.5 * (minus - plus) / np.where(curve < 0, curve, -1.0), 0.0).clip(-0.5, 0.5)

    x = cols + vertex(logb(rows + 1, cols), logb(rows + 1, cols + 2))  # (M, 2)
    y = rows + vertex(logb(rows, cols + 1), logb(rows + 2, cols + 1))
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


# --------------------------------------------------------------------------- the report

CROWDING_MODELS = ("neural_field", "vae_lstm", "conv_lstm")
"""The models of the crowding runs, in the report's order (others found are added after them)."""
ONE_BALL_MODELS = ("neural_field", "vae_lstm", "conv_lstm")
"""Experiment 1's ballistic models scored on the two-ball test set as references, where their runs exist."""
SUMMARY_MEASURES = ("rel_mse", "swap", "merge_rate")
"""What the report shows per model: the relative blind MSE, the swap rate, the merge rate."""


def _seed_summary(per_seed: dict[int, dict]) -> dict:
    """Median and IQR over seeds of each summarise() number: by bin, close, far, the interference."""
    from . import stats

    seeds = sorted(per_seed)
    out: dict = {"seeds": seeds, "by_bin": {}, "close": {}, "far": {}, "per_seed": {}}
    for key in MEASURES:
        arr = np.array([per_seed[s]["by_bin"][key] for s in seeds], dtype=np.float64)  # (S, bins)
        with np.errstate(all="ignore"), quiet_all_nan():
            out["by_bin"][key] = {
                "median": np.nanmedian(arr, axis=0).tolist(),
                "iqr_low": np.nanpercentile(arr, 25, axis=0).tolist(),
                "iqr_high": np.nanpercentile(arr, 75, axis=0).tolist(),
            }
        for side in ("close", "far"):
            out["close" if side == "close" else "far"][key] = stats.summary([per_seed[s][side][key] for s in seeds])
    for key in ("interference", "swap_excess"):
        vals = [per_seed[s][key] for s in seeds]
        out[key] = stats.summary(vals)
        out["per_seed"][key] = dict(zip(seeds, vals))
    out["per_seed"]["close_swap"] = {s: per_seed[s]["close"]["swap"] for s in seeds}
    out["per_seed"]["far_swap"] = {s: per_seed[s]["far"]["swap"] for s in seeds}
    out["close_px"] = per_seed[seeds[0]]["close_px"]
    out["n_close"] = per_seed[seeds[0]]["close"]["n"]
    out["n_far"] = per_seed[seeds[0]]["far"]["n"]
    return out


def references(cfg, one_ball_runs: dict[str, dict[int, object]], notes: list[str], device: str = "cpu") -> dict:
    """The references on the crowding test set of `cfg` (a crowding run's config): the true frames as the
    prediction (the measures' own floor), the shipped pretrained ballistic field, and every Experiment 1
    ballistic run of `one_ball_runs` ({model: {seed: run dir}}), each {"label", "per_seed": {seed: summarise()}}."""
    import torch

    from .. import data as datasets
    from ..api import from_pretrained
    from ..experiments import crowding as experiment

    world, test = datasets.dataset(cfg.world, cfg.data.n_test, cfg.data.seq_len, datasets.TEST_SEED, cfg.data.world)
    n_obs, close_px = cfg.data.n_observed, world.params.close_px
    truth = sequence_measures(test.frames[:, 1:].numpy(), test.frames.numpy(), test.positions.numpy(), n_obs, close_px)
    out = {"truth": {"label": "true frames (the measures' floor)", "per_seed": {0: summarise(truth, close_px)}}}
    torch.manual_seed(0)
    models = {"pretrained_ballistic": ("pretrained ballistic field (one ball)", {0: "ballistic"})}
    for m, dirs in one_ball_runs.items():
        models[f"one_ball_{m}"] = (f"Exp. 1 {LABELS.get(m, m)} (one ball)", dirs)
    for key, (label, sources) in models.items():
        per_seed = {}
        for seed, source in sorted(sources.items()):
            try:
                model = from_pretrained(source, device)
            except Exception as exc:  # an unreadable checkpoint is a note, not the end of the report
                notes.append(f"crowding reference {source}: not scored ({type(exc).__name__}: {exc})")
                continue
            _, m = experiment.measure(model, test, n_obs, close_px, device)
            per_seed[seed] = summarise(m, close_px)
        if per_seed:
            out[key] = {"label": label, "per_seed": per_seed}
    return out


def analyse(runs_dir, notes: list[str] | None = None, with_references: bool = True) -> dict | None:
    """The report's crowding section from the finished crowding runs of runs_dir, None without any.

    {"bins_px", "close_px", "test", "models": {model: _seed_summary}, "references": {key: _seed_summary
    plus "label"}, "findings": [...]}."""
    from ..config import load_config
    from .runs import finished_runs, read_metrics

    notes = [] if notes is None else notes
    found = finished_runs(runs_dir)
    groups = {m: d for (e, w, m), d in found.items() if e == "crowding"}
    if not groups:
        return None
    order = [m for m in CROWDING_MODELS if m in groups] + sorted(m for m in groups if m not in CROWDING_MODELS)
    models = {}
    for m in order:
        per_seed = {}
        for seed, d in sorted(groups[m].items()):
            c = read_metrics(d).get("crowding")
            if c is None:
                notes.append(f"{d}: metrics.json has no crowding measures")
            else:
                per_seed[seed] = c
        if per_seed:
            models[m] = _seed_summary(per_seed)
    first = next(iter(next(iter(groups.values())).values()))
    cfg = load_config(first / "config.toml")
    close_px = next(iter(models.values()))["close_px"] if models else float("nan")
    refs = {}
    if with_references:
        one_ball = {m: found[g] for m in ONE_BALL_MODELS if (g := ("prediction", "ballistic", m)) in found}
        for key, r in references(cfg, one_ball, notes).items():
            refs[key] = {"label": r["label"], **_seed_summary(r["per_seed"])}
    a = {
        "bins_px": list(DISTANCE_BINS_PX),
        "close_px": close_px,
        "test": {"n_test": cfg.data.n_test, "seq_len": cfg.data.seq_len, "n_observed": cfg.data.n_observed},
        "models": models,
        "references": refs,
    }
    a["findings"], a["line"] = findings(a), findings_line(a)
    return a


LABELS = {"neural_field": "neural field", "vae_lstm": "VAE-LSTM", "conv_lstm": "ConvLSTM"}


def _fmt_seeds(by_seed: dict, f) -> str:
    return ", ".join(f(v) for _, v in sorted(by_seed.items()))


def _ratio(x) -> str:
    return f"{x:.2f}" if np.isfinite(x) else "n/a"


def _pct(x) -> str:
    return f"{100 * x:.1f}%" if np.isfinite(x) else "n/a"


def _interference(m: dict) -> str:
    """'median (seed values)' of a model's interference."""
    return f"{_ratio(m['interference']['median'])} ({_fmt_seeds(m['per_seed']['interference'], _ratio)})"


def proximity(m: dict) -> str:
    """How a model's interference (close over far relative blind MSE) reads over its seeds: "above 1 on
    every seed", "below 1 on every seed" or "not on every seed on one side of 1"."""
    v = np.array(list(m["per_seed"]["interference"].values()), dtype=np.float64)
    if len(v) and np.isfinite(v).all() and (v > 1).all():
        return "above 1 on every seed"
    if len(v) and np.isfinite(v).all() and (v < 1).all():
        return "below 1 on every seed"
    return "not on one side of 1 on every seed"


def findings(a: dict) -> list[dict]:
    """The crowding findings, each phrased by rule from the numbers: {"claim", "ours", "status"}.

    1. The field's interference depends on proximity: its close / far relative blind MSE is above 1 on
       every seed ("supported"), below 1 on every seed or mixed ("not supported").
    2. More or less than the VAE-LSTM's: the median interference over seeds, the larger is "more".
    3. Swaps: the close and far swap rates (medians over seeds), the field's excess against the VAE-LSTM's.
    """
    models, px = a["models"], a["close_px"]
    out = []
    nf, vae = models.get("neural_field"), models.get("vae_lstm")
    ours = "; ".join(f"{LABELS.get(k, k)} {_interference(m)}" for k, m in models.items())
    status = (
        "not measured" if nf is None else ("supported" if proximity(nf) == "above 1 on every seed" else "not supported")
    )
    out.append(
        {
            "claim": f"The neural field's blind error depends on proximity: its relative blind MSE in the sequences "
            f"passing within {px:g} px over that in the others (median over seeds; per seed) is above 1 on every seed",
            "ours": ours,
            "status": status,
        }
    )
    if nf is not None and vae is not None:
        a_, b_ = nf["interference"]["median"], vae["interference"]["median"]
        more = "more" if a_ > b_ else "less" if a_ < b_ else "as much"
        out.append(
            {
                "claim": "The neural field's proximity-dependent interference against the VAE-LSTM's (median ratios)",
                "ours": f"{_ratio(a_)} vs {_ratio(b_)}: {more} than the VAE-LSTM's",
                "status": more if np.isfinite(a_) and np.isfinite(b_) else "not measured",
            }
        )
    swap = "; ".join(
        f"{LABELS.get(k, k)} {_pct(m['close']['swap']['median'])} vs {_pct(m['far']['swap']['median'])}"
        for k, m in models.items()
    )
    out.append(
        {
            "claim": f"Identity swaps across the closest approach, sequences within {px:g} px vs the others (medians)",
            "ours": swap,
            "status": "measured",
        }
    )
    return out


def findings_line(a: dict) -> str:
    """One sentence of the findings, phrased by rule."""
    nf, vae = a["models"].get("neural_field"), a["models"].get("vae_lstm")
    if nf is None:
        return "Crowding: no finished neural-field crowding run, so its proximity dependence is not measured."
    px, i_nf = a["close_px"], nf["interference"]["median"]
    where = proximity(nf)
    depends = "depends" if where == "above 1 on every seed" else "does not clearly depend"
    line = (
        f"Crowding: the neural field's blind error relative to the empty frame is {_ratio(i_nf)}x as high in sequences "
        f"whose balls pass within {px:g} px as in the others ({where}): its interference {depends} on proximity"
    )
    if vae is not None:
        i_vae = vae["interference"]["median"]
        more = "more" if i_nf > i_vae else "less" if i_nf < i_vae else "as much"
        line += f", {more} than the VAE-LSTM's ({_ratio(i_vae)}x, {proximity(vae)})"
    c, f = nf["close"]["swap"]["median"], nf["far"]["swap"]["median"]
    return line + f"; the field swaps identities in {_pct(c)} of the close sequences and {_pct(f)} of the others."


# --------------------------------------------------------------------------- macros and report.md

MACRO_TAGS = {
    "neural_field": "NF",
    "vae_lstm": "VAE",
    "conv_lstm": "ConvLSTM",
    "truth": "Truth",
    "pretrained_ballistic": "PretrainedNF",
    "one_ball_neural_field": "OneBallNF",
    "one_ball_vae_lstm": "OneBallVAE",
    "one_ball_conv_lstm": "OneBallConvLSTM",
}
"""The name of each model and reference inside a crowding macro."""


def macro_values(a: dict | None) -> dict[str, tuple[str, object]]:
    """Our crowding macros, {name: (format, value)}, names prefixed "crowding" (never the paper's)."""
    if a is None:
        return {}
    out: dict[str, tuple[str, object]] = {
        "crowdingClosePx": ("ratio", a["close_px"]),
        "crowdingNumTest": ("count", a["test"]["n_test"]),
    }
    entries = {**a["models"], **a["references"]}
    for key, m in entries.items():
        tag = "crowding" + MACRO_TAGS.get(key, "".join(p.capitalize() for p in key.split("_")))
        out[f"{tag}NumSeeds"] = ("count", len(m["seeds"]))
        out[f"{tag}InterferenceMedian"] = ("selectivity", m["interference"]["median"])
        for side in ("close", "far"):
            S = side.capitalize()
            out[f"{tag}{S}RelMSEMedian"] = ("rate", m[side]["rel_mse"]["median"])
            out[f"{tag}{S}SwapRateMedian"] = ("percent", m[side]["swap"]["median"])
            out[f"{tag}{S}MergeRateMedian"] = ("percent", m[side]["merge_rate"]["median"])
    return out


def bin_labels(bins=DISTANCE_BINS_PX) -> list[str]:
    return [f"[{lo:g}, {hi:g})" if math.isfinite(hi) else f">= {lo:g}" for lo, hi in zip(bins[:-1], bins[1:])]


def markdown(a: dict | None) -> list[str]:
    """report.md's crowding section (nothing without crowding runs)."""
    if a is None:
        return []
    t = a["test"]
    L = [
        "## Crowding (Experiment 4, beyond the paper)",
        "",
        f"Two balls, {t['n_test']} test sequences of {t['seq_len']} frames ({t['n_observed']} observed); close: the "
        f"minimum centre distance over the blind steps under {a['close_px']:g} px (docs/crowding.md). Relative MSE: "
        "blind MSE over the empty frame's, per sequence. Medians over seeds; macros in crowding_macros.tex.",
        "",
        a["line"],
        "",
        "| finding | ours | verdict |",
        "|---|---|---|",
    ]
    L += [f"| {f['claim']} | {f['ours']} | **{f['status']}** |" for f in a["findings"]]
    L += [
        "",
        "| model | seeds | close / far relative MSE | interference (per seed) | swaps close / far | "
        "merges close / far |",
        "|---|---|---|---|---|---|",
    ]
    for key, m in {**a["models"], **a["references"]}.items():
        name = m.get("label", LABELS.get(key, key))
        L.append(
            f"| {name} | {len(m['seeds'])} | {_ratio(m['close']['rel_mse']['median'])} / "
            f"{_ratio(m['far']['rel_mse']['median'])} | {_interference(m)} | {_pct(m['close']['swap']['median'])} / "
            f"{_pct(m['far']['swap']['median'])} | {_pct(m['close']['merge_rate']['median'])} / "
            f"{_pct(m['far']['merge_rate']['median'])} |"
        )
    labels = bin_labels(a["bins_px"])
    for measure, name, f in (("rel_mse", "relative blind MSE", _ratio), ("swap", "swap rate", _pct)):
        L += ["", f"The {name} by minimum centre distance (px), median over seeds:", ""]
        L += ["| model | " + " | ".join(labels) + " |", "|---|" + "---|" * len(labels)]
        for key, m in {**a["models"], **a["references"]}.items():
            cells = [f(v) for v in m["by_bin"][measure]["median"]]
            L.append(f"| {m.get('label', LABELS.get(key, key))} | " + " | ".join(cells) + " |")
    return L + [""]
