"""The paper's figures from a runs directory (matplotlib, Agg canvas), each as PDF and PNG.

    fig2_trajectories     predicted centroid paths of the neural field and the VAE-LSTM over a
                          blind ballistic rollout against the true arcs, a few columns
    fig3_arm_prediction   the arm: true frames and each model's predictions at a few times,
                          the observed / blind boundary dashed
    fig4_policy_learning  catch-predictor value during policy training (lines, right axis)
                          and the real catch rate (points, left axis), physics dotted
    fig5_loss_curves      world-model training loss (pixel MSE) with IQR bands over seeds,
                          ballistic and arm, neural field vs VAE-LSTM
    fig6_body_schema      the four motor-gated channel maps, orange positive / green
                          negative, the ball's contour dotted
    horizon_error         MSE per blind step, median and IQR over seeds, per model, with the
                          trivial references (empty frame, last observed frame held)
    performance_profile   Exp. 2: rliable's performance profile of the real catch rates, the
                          fraction of runs whose catch rate exceeds tau, per model, with a
                          percentile bootstrap 95% band over seeds
    crowding              Exp. 4 (beyond the paper): relative blind MSE, swap rate and merge rate
                          against the minimum distance of the two balls, per model, median and
                          IQR over seeds, the references dashed (analysis.crowding); drawn only
                          where crowding runs exist

`write_figures(runs_dir, out_dir)` writes every figure whose runs exist. A figure with no
runs at all is skipped with a note; a figure with some of its models missing is drawn with
the models it has, and the absent ones are noted. Nothing is drawn that was not measured.
"""

from __future__ import annotations

import io
import sys
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import LinearSegmentedColormap
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from ..io import NfwmError, atomic_write, read_jsonl
from . import body_schema, stats
from .experiments import BOOT_SEED, N_BOOT
from .macros import MOTOR_CHANNELS
from .metrics import quiet_all_nan
from .runs import LABELS, ROLLOUTS_FILE, lookup, npz_has, per_seed, read_metrics, runs_of

COLOURS = {
    "neural_field": "#2ca02c",
    "vae_lstm": "#ff7f0e",
    "vae_lstm_pixel": "#d62728",
    "conv_lstm": "#1f77b4",
    "physics": "0.35",
    "physics_predictor": "0.6",
}
TRUTH = "0.55"
PAPER_MODELS = ("neural_field", "vae_lstm")
BEYOND_MODELS = ("vae_lstm_pixel", "conv_lstm")
"""World models beyond the paper's two, drawn beside them where their runs exist."""
SIGNED = LinearSegmentedColormap.from_list(
    "nfwm_signed", [(0.0, 160 / 255, 80 / 255), (1, 1, 1), (1.0, 140 / 255, 0.0)]
)
"""Green for negative, white for zero, orange for positive (the paper's Fig. 6 and viz.signed)."""


class MissingRuns(NfwmError):
    """A figure cannot be drawn: none of the runs it needs are finished."""


# --------------------------------------------------------------------------- helpers


def new_figure(width: float, height: float, layout: str | None = None) -> Figure:
    """A figure on an Agg canvas, outside pyplot (no global state, nothing to close)."""
    fig = Figure(figsize=(width, height), layout=layout)
    FigureCanvasAgg(fig)
    return fig


def save(fig: Figure, out_dir: str | Path, name: str) -> list[Path]:
    """Write name.pdf and name.png atomically; returns both paths."""
    paths = []
    for fmt, meta in (("pdf", {"CreationDate": None}), ("png", {"Software": None})):
        buf = io.BytesIO()
        fig.savefig(buf, format=fmt, dpi=150, metadata=meta)
        path = Path(out_dir) / f"{name}.{fmt}"
        atomic_write(path, buf.getvalue())
        paths.append(path)
    return paths


def note_absent(notes, figure: str, wanted, have) -> None:
    absent = [LABELS.get(m, m) for m in wanted if m not in have]
    if absent and notes is not None:
        notes.append(f"{figure}: drawn without {', '.join(absent)} (no finished runs with the files it needs)")


def common_seed(by_model: dict[str, dict[int, Path]]) -> int:
    """The lowest seed every model has, else the lowest seed of the first model."""
    common = set.intersection(*(set(d) for d in by_model.values()))
    return min(common) if common else min(next(iter(by_model.values())))


def common_seed_rollouts(
    by_model: dict[str, dict[int, Path]], keys, notes, figure: str, none: str
) -> tuple[int, dict[str, dict[str, np.ndarray]]]:
    """(seed, {model: {key: array}}) of the rollouts.npz of the common seed, for the models that have it.

    No runs at all raise MissingRuns(f"{figure}: {none}"); paper models without runs are noted.
    """
    if not by_model:
        raise MissingRuns(f"{figure}: {none}")
    note_absent(notes, figure, PAPER_MODELS, by_model)
    seed = common_seed(by_model)
    data = {}
    for m, dirs in by_model.items():
        if seed in dirs:
            with np.load(dirs[seed] / ROLLOUTS_FILE) as z:
                data[m] = {k: z[k] for k in keys}
    return seed, data


def curves_on_common_steps(curves: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Seeds' (steps, values) curves -> (steps (S,), values (n_seeds, S)) on the steps they all logged."""
    steps = sorted(set.intersection(*(set(s.tolist()) for s, _ in curves)))
    out = np.array([[dict(zip(s.tolist(), v.tolist()))[k] for k in steps] for s, v in curves], dtype=np.float64)
    return np.asarray(steps), out


def band(ax, x, values: np.ndarray, colour, label, linestyle="-", log=False, marker=None):
    """Median line and 25-75th percentile band over the first axis of values (n, S)."""
    with np.errstate(all="ignore"), quiet_all_nan():
        med = np.nanmedian(values, axis=0)
        lo, hi = np.nanpercentile(values, [25, 75], axis=0)
    ax.plot(x, med, color=colour, linestyle=linestyle, label=label, lw=1.5, marker=marker, ms=3)
    if len(values) > 1:
        ax.fill_between(x, lo, hi, color=colour, alpha=0.2, lw=0)
    if log:
        ax.set_yscale("log")


# --------------------------------------------------------------------------- Fig. 2


def fig_trajectories(runs_dir, out_dir, notes: list | None = None, n_columns: int = 4) -> list[Path]:
    """Fig. 2: each column overlays one ballistic test sequence's true arc and each model's blind
    centroid path (the paper's two models and those beyond it that have runs; one seed: the lowest
    that every model drawn has)."""
    by = runs_of(runs_dir, "prediction", "ballistic", PAPER_MODELS + BEYOND_MODELS, need=ROLLOUTS_FILE)
    seed, data = common_seed_rollouts(
        by,
        ("pred_centroids", "positions", "frames", "n_observed"),
        notes,
        "fig2_trajectories",
        "no finished ballistic prediction run with rollouts.npz",
    )
    first = next(iter(data.values()))
    H, W = first["frames"].shape[-2:]
    n_obs = int(first["n_observed"])
    k = min(n_columns, len(first["positions"]), *(len(d["pred_centroids"]) for d in data.values()))
    fig = new_figure(2.0 * k, 2.3)
    axes = fig.subplots(1, k, squeeze=False)[0]
    for i, ax in enumerate(axes):
        pos = first["positions"][i]  # (T, 2) true centre, (x, y) pixels
        ax.plot(pos[:, 0], pos[:, 1], ":", color=TRUTH, lw=1.5, label="truth")
        ax.plot(pos[:n_obs, 0], pos[:n_obs, 1], "o", color="0.2", ms=3, mfc="none", label=f"observed ({n_obs})")
        for m, d in data.items():
            c = d["pred_centroids"][i]  # (T - n_obs, 2) blind centroids, NaN where the frame is empty
            ax.plot(c[:, 0], c[:, 1], "-", color=COLOURS[m], lw=1.2, marker=".", ms=2.5, label=LABELS[m])
        ax.set_xlim(-0.5, W - 0.5)
        ax.set_ylim(H - 0.5, -0.5)  # image rows grow downwards
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=7, frameon=False)
    T = len(first["positions"][0])
    fig.suptitle(f"Ballistic blind rollouts ({T - n_obs} blind steps, seed {seed})", fontsize=9)
    fig.subplots_adjust(left=0.02, right=0.98, top=0.86, bottom=0.14, wspace=0.08)
    return save(fig, out_dir, "fig2_trajectories")


# --------------------------------------------------------------------------- Fig. 3


def fig_arm_prediction(runs_dir, out_dir, notes: list | None = None, n_blind_columns: int = 4) -> list[Path]:
    """Fig. 3: one held-out babbling sequence of the arm, true frames and each model's predictions
    at a few times; the dashed line separates the observed from the blind phase."""
    by = runs_of(runs_dir, "catching", "arm", PAPER_MODELS + BEYOND_MODELS, need=ROLLOUTS_FILE)
    by = {m: {s: d for s, d in dirs.items() if npz_has(d / ROLLOUTS_FILE, "preds")} for m, dirs in by.items()}
    by = {m: dirs for m, dirs in by.items() if dirs}
    seed, rows = common_seed_rollouts(
        by,
        ("frames", "preds", "n_observed"),
        notes,
        "fig3_arm_prediction",
        "no finished catching world-model run with predictions in rollouts.npz",
    )
    first = next(iter(rows.values()))
    frames, n_obs = first["frames"][0], int(first["n_observed"])  # (T, H, W)
    T = len(frames)
    times = list(range(1, n_obs)) + sorted({int(round(t)) for t in np.linspace(n_obs, T - 1, n_blind_columns)})
    H, W = frames.shape[1:]
    n_rows = 1 + len(rows)
    panel_w = 1.2  # inches per frame; rows are as tall as the frames' aspect makes them
    fig = new_figure(panel_w * len(times) + 0.6, n_rows * (panel_w * H / W + 0.12) + 0.5)
    axes = fig.subplots(n_rows, len(times), squeeze=False)
    images = [("truth", frames)] + [(LABELS[m], r["preds"][0]) for m, r in rows.items()]
    for row, (label, seq) in enumerate(images):
        for col, t in enumerate(times):
            ax = axes[row, col]
            img = seq[t] if row == 0 else seq[t - 1]  # preds[t - 1] predicts frames[t]
            ax.imshow(img, cmap="gray", vmin=0, vmax=1, interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if row == 0:
                ax.set_title(f"t={t}" + (" (obs)" if t < n_obs else ""), fontsize=7)
            if col == 0:
                ax.set_ylabel(label, fontsize=7)
    fig.subplots_adjust(left=0.08, right=0.99, top=0.86, bottom=0.03, wspace=0.06, hspace=0.08)
    n_obs_cols = n_obs - 1
    if 0 < n_obs_cols < len(times):
        x = 0.5 * (axes[0, n_obs_cols - 1].get_position().x1 + axes[0, n_obs_cols].get_position().x0)
        fig.add_artist(Line2D([x, x], [0.02, 0.92], transform=fig.transFigure, color="k", ls="--", lw=1))
    fig.suptitle(f"Arm: visual input for the first {n_obs} frames, motor commands throughout (seed {seed})", fontsize=8)
    return save(fig, out_dir, "fig3_arm_prediction")


# --------------------------------------------------------------------------- Fig. 4


def fig_policy_learning(runs_dir, out_dir, notes: list | None = None) -> list[Path]:
    """Fig. 4: per model, the catch-predictor value of policy training (lines, right axis) and the
    real catch rate at each evaluation (points, left axis), medians over seeds with IQR."""
    models = PAPER_MODELS + BEYOND_MODELS + ("physics",)
    by = runs_of(runs_dir, "catching", "arm", models)
    curves = {}
    for m, dirs in by.items():
        cs = [lookup(read_metrics(d), "policy.curve") for d in dirs.values()]
        cs = [c for c in cs if c and c.get("step") and c.get("eval_step")]
        if cs:
            curves[m] = cs
    if not curves:
        raise MissingRuns(
            "fig4_policy_learning: no finished catching run with a policy curve (metrics.json policy.curve)"
        )
    note_absent(notes, "fig4_policy_learning", PAPER_MODELS + ("physics",), curves)
    fig = new_figure(4.2, 3.0, layout="constrained")
    ax = fig.add_subplot(1, 1, 1)
    right = ax.twinx()
    for m, cs in curves.items():
        ls = ":" if m == "physics" else "-"
        value = [
            (np.asarray(c["step"]), np.asarray([np.nan if v is None else v for v in c["catch_value"]], float))
            for c in cs
        ]
        x, v = curves_on_common_steps(value)
        band(right, x, v, COLOURS[m], f"{LABELS[m]} (value)", linestyle=ls)
        real = [(np.asarray(c["eval_step"]), np.asarray(c["real_catch_rate"], float)) for c in cs]
        xe, r = curves_on_common_steps(real)
        with quiet_all_nan():
            med, lo, hi = np.nanmedian(r, 0), *np.nanpercentile(r, [25, 75], axis=0)
        ax.errorbar(
            xe,
            med,
            yerr=[med - lo, hi - med],
            fmt="o" if m != "physics" else "s",
            color=COLOURS[m],
            mfc="none" if m == "physics" else COLOURS[m],
            ms=4,
            capsize=2,
            lw=1,
            label=f"{LABELS[m]} (real, n={len(cs)})",
        )
    ax.set_xlabel("policy training step")
    ax.set_ylabel("real catch rate (points)")
    right.set_ylabel("catch-predictor value (lines)")
    ax.set_ylim(-0.02, 1.02)
    ax.legend(fontsize=6, loc="upper left", frameon=False)
    right.legend(fontsize=6, loc="lower right", frameon=False)
    return save(fig, out_dir, "fig4_policy_learning")


# --------------------------------------------------------------------------- Fig. 5


def training_curve(run_dir: Path) -> tuple[np.ndarray, np.ndarray, bool] | None:
    """(steps, pixel MSE, held out) of a world model's prediction stage from world_model/metrics.jsonl: the
    rows of the last stage that logs blind_mse (the pixel-loss VAE-LSTM's LSTM stage, the field's
    only one); for a model whose last stage trains on another loss (the VAE-LSTM's next-latent
    MSE), that stage's held-out evaluations (`eval.test_blind_mse`) instead (held out = True)."""
    rows = read_jsonl(run_dir / "world_model" / "metrics.jsonl")
    key = "blind_mse"
    picked = [r for r in rows if key in r]
    held_out = not picked
    if held_out:
        picked = [r for r in rows if isinstance(r.get("eval"), dict) and "test_blind_mse" in r["eval"]]
        picked = [{**r, key: r["eval"]["test_blind_mse"]} for r in picked]
    if not picked:
        return None
    last = max(r["stage_index"] for r in rows)
    picked = [r for r in picked if r["stage_index"] == last]
    if not picked:
        return None
    return np.array([r["step"] for r in picked]), np.array([r[key] for r in picked], dtype=np.float64), held_out


def fig_loss_curves(runs_dir, out_dir, notes: list | None = None) -> list[Path]:
    """Fig. 5: pixel MSE of the world models over their prediction stage's steps, median and IQR band
    over seeds, ballistic (Exp. 1) and arm (Exp. 2), neural field vs VAE-LSTM: the training loss, or
    for the VAE-LSTM, whose LSTM stage trains on next latents, its held-out evaluations."""
    panels = []
    for exp, world in (("prediction", "ballistic"), ("catching", "arm")):
        by = runs_of(runs_dir, exp, world, PAPER_MODELS, need="world_model/metrics.jsonl")
        got = {m: [c for c in (training_curve(d) for d in dirs.values()) if c is not None] for m, dirs in by.items()}
        got = {m: c for m, c in got.items() if c}
        if got:
            note_absent(notes, f"fig5_loss_curves ({world})", PAPER_MODELS, got)
            panels.append((world, got))
        elif notes is not None:
            notes.append(f"fig5_loss_curves: no {world} panel (no finished run with world_model/metrics.jsonl)")
    if not panels:
        raise MissingRuns("fig5_loss_curves: no finished world-model run with a training curve")
    fig = new_figure(3.3 * len(panels), 2.8, layout="constrained")
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    for ax, (world, got) in zip(axes, panels):
        for m, cs in got.items():
            held_out = [c for c in cs if c[2]]  # curves of held-out evaluations, not of the training loss
            x, v = curves_on_common_steps([c[:2] for c in cs])
            kind = ", held-out" if held_out else ""
            band(ax, x, v, COLOURS[m], f"{LABELS[m]} (n={len(cs)}{kind})", log=True, marker="o" if held_out else None)
        ax.set_title(world, fontsize=9)
        ax.set_xlabel("training step (prediction stage)")
        ax.set_ylabel("pixel MSE, blind steps")
        ax.legend(fontsize=7, frameon=False)
    return save(fig, out_dir, "fig5_loss_curves")


# --------------------------------------------------------------------------- Fig. 6


def fig_body_schema(runs_dir, out_dir, notes: list | None = None, maps: dict | None = None) -> list[Path]:
    """Fig. 6: the true frame and the prediction, then the four motor-gated channel maps of one frame
    (orange positive, green negative, each on its own symmetric scale) with the ball's contour dotted.

    maps: `body_schema.analyse(runs_dir)["figure"]` when the caller has it (computed otherwise).
    """
    if maps is None:
        maps = body_schema.analyse(runs_dir)["figure"]
    if maps is None:
        raise MissingRuns("fig6_body_schema: no finished neural-field catching run with motor channels in rollouts.npz")
    H, W = maps["frame"].shape
    fig = new_figure(2 * 2.2 * W / max(W, H) + 0.3, 3 * (2.2 * H / max(W, H) + 0.3) + 0.4, layout="constrained")
    axes = fig.subplots(3, 2, squeeze=False)
    ball = maps["ball"].astype(float)
    panels = [("true frame", maps["frame"], "gray"), ("prediction", maps["recon"], "gray")]
    panels += [
        (f"{ch.replace('_', ' ')}  (sel. {maps['selectivity'][ch]:.2f})", maps["maps"][i], SIGNED)
        for i, ch in enumerate(MOTOR_CHANNELS)
    ]
    for ax, (title, img, cmap) in zip(axes.flat, panels):
        if cmap == "gray":
            ax.imshow(img, cmap="gray", vmin=0, vmax=1, interpolation="nearest")
            ax.contour(maps["arm"].astype(float), levels=[0.5], colors=[COLOURS["neural_field"]], linewidths=0.6)
        else:
            lim = float(np.abs(img).max()) or 1.0
            ax.imshow(img, cmap=cmap, vmin=-lim, vmax=lim, interpolation="nearest")
        if ball.any():  # white on the gray frames, black on the signed maps' white background
            ax.contour(
                ball, levels=[0.5], colors=["w" if cmap == "gray" else "k"], linewidths=0.8, linestyles=["dotted"]
            )
        ax.set_title(title, fontsize=7)
        ax.set_xticks([])
        ax.set_yticks([])
    phase = "blind" if maps["blind"] else "observed"
    fig.suptitle(
        f"Seed {maps['seed']}, sequence {maps['sequence']}, frame {maps['step'] + 1} ({phase}); ball dotted", fontsize=7
    )
    return save(fig, out_dir, "fig6_body_schema")


# --------------------------------------------------------------------------- horizon


def per_step_references(frames: np.ndarray, n_obs: int) -> dict[str, np.ndarray]:
    """MSE per blind step of the empty frame and of the last observed frame held, frames (k, T, H, W)."""
    blind = frames[:, n_obs:].astype(np.float64)  # (k, T - n_obs, H, W)
    last = frames[:, n_obs - 1 : n_obs].astype(np.float64)
    return {"empty frame": (blind**2).mean(axis=(0, 2, 3)), "last observed": ((blind - last) ** 2).mean(axis=(0, 2, 3))}


def horizon_curves(experiment: str, world: str, dirs: dict[int, Path]) -> list[np.ndarray]:
    """Per seed, the MSE per blind step: metrics.json mse_per_blind_step (prediction, all test
    sequences) or, for the arm, from rollouts.npz (the stored held-out sequences)."""
    out = []
    for d in dirs.values():
        if experiment == "prediction":
            v = read_metrics(d).get("mse_per_blind_step")
            if v:
                out.append(np.asarray(v, dtype=np.float64))
        elif (d / ROLLOUTS_FILE).exists():
            with np.load(d / ROLLOUTS_FILE) as z:
                if "preds" in z.files:
                    n = int(z["n_observed"])
                    err = (z["preds"][:, n - 1 :].astype(np.float64) - z["frames"][:, n:]) ** 2  # (k, T - n, H, W)
                    out.append(err.mean(axis=(0, 2, 3)))
    return out


def fig_horizon_error(runs_dir, out_dir, notes: list | None = None) -> list[Path]:
    """MSE per blind step over the horizon, median and IQR over seeds per model, one panel per world,
    with the trivial references per step (computed on a run's stored sequences)."""
    models = PAPER_MODELS + BEYOND_MODELS
    panels = []
    for exp, world in (("prediction", "ballistic"), ("prediction", "puck"), ("catching", "arm")):
        by = runs_of(runs_dir, exp, world, models)
        got = {m: c for m, c in ((m, horizon_curves(exp, world, d)) for m, d in by.items()) if c}
        if not got:
            continue
        refs, n_ref = None, 0
        for d in (d for dirs in by.values() for d in dirs.values()):
            if (d / ROLLOUTS_FILE).exists():
                with np.load(d / ROLLOUTS_FILE) as z:
                    refs, n_ref = per_step_references(z["frames"], int(z["n_observed"])), len(z["frames"])
                break
        panels.append((world, got, refs, n_ref))
    if not panels:
        raise MissingRuns("horizon_error: no finished run with per-step blind errors")
    fig = new_figure(3.2 * len(panels), 2.8, layout="constrained")
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    for ax, (world, got, refs, n_ref) in zip(axes, panels):
        for m, cs in got.items():
            L = min(len(c) for c in cs)
            band(ax, np.arange(1, L + 1), np.stack([c[:L] for c in cs]), COLOURS[m], f"{LABELS[m]} (n={len(cs)})")
        for (name, r), ls in zip((refs or {}).items(), ("--", "-.")):
            ax.plot(np.arange(1, len(r) + 1), r, ls, color="0.4", lw=1, label=f"{name} ({n_ref} seq.)")
        ax.set_yscale("log")
        ax.set_title(world, fontsize=9)
        ax.set_xlabel("blind step")
        ax.set_ylabel("MSE")
        ax.legend(fontsize=6, frameon=False)
    return save(fig, out_dir, "horizon_error")


# --------------------------------------------------------------------------- performance profile


def fig_performance_profile(runs_dir, out_dir, notes: list | None = None, n_boot: int = N_BOOT) -> list[Path]:
    """Exp. 2 as rliable's performance profile: per model, the fraction of its runs (seeds) whose
    real catch rate exceeds tau, for tau in [0, 1], with the percentile bootstrap 95% band over
    seeds (stats.performance_profile, n_boot resamples, the report's seed)."""
    by = runs_of(runs_dir, "catching", "arm", tuple(COLOURS))
    rates = {
        m: list(per_seed({s: read_metrics(d) for s, d in dirs.items()}, "catch_rate").values())
        for m, dirs in by.items()
    }
    rates = {m: r for m, r in rates.items() if r}
    if not rates:
        raise MissingRuns("performance_profile: no finished catching run with a catch rate (metrics.json catch_rate)")
    note_absent(notes, "performance_profile", PAPER_MODELS + ("physics",), rates)
    fig = new_figure(4.2, 3.0, layout="constrained")
    ax = fig.add_subplot(1, 1, 1)
    for m, r in rates.items():
        p = stats.performance_profile(r, n_boot=n_boot, seed=BOOT_SEED)
        ls = ":" if m.startswith("physics") else "-"
        ax.plot(
            p["tau"],
            p["profile"],
            ls,
            color=COLOURS[m],
            drawstyle="steps-post",
            lw=1.5,
            label=f"{LABELS[m]} (n={p['n']})",
        )
        if p["n"] > 1:
            ax.fill_between(p["tau"], p["low"], p["high"], color=COLOURS[m], alpha=0.15, lw=0, step="post")
    ax.set_xlim(0, 1)
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel(r"catch rate threshold $\tau$")
    ax.set_ylabel(r"fraction of runs with catch rate > $\tau$")
    ax.legend(fontsize=6, loc="lower left", frameon=False)
    return save(fig, out_dir, "performance_profile")


# --------------------------------------------------------------------------- all


def fig_crowding(runs_dir, out_dir, notes: list | None = None, crowding: dict | None = None) -> list[Path]:
    """Exp. 4: each crowding measure against the minimum centre distance (one point per distance bin),
    median and IQR over seeds per model; the references (true frames, one-ball models) dashed."""
    from . import crowding as crowd

    a = crowding if crowding is not None else crowd.analyse(runs_dir, notes)
    if a is None:
        raise MissingRuns("crowding: no finished crowding run")
    labels = crowd.bin_labels(a["bins_px"])
    x = np.arange(len(labels))
    panels = (("rel_mse", "blind MSE / empty frame's"), ("swap", "swap rate"), ("merge_rate", "merge rate"))
    fig = new_figure(9.6, 3.0, layout="constrained")
    axes = fig.subplots(1, len(panels))
    greys = iter(("0.2", "0.45", "0.6", "0.7", "0.8"))
    lines = [(m, LABELS.get(k, k), COLOURS.get(k, "k"), "-") for k, m in a["models"].items()]
    lines += [(m, m["label"], next(greys, "0.8"), "--") for m in a["references"].values()]
    for ax, (key, title) in zip(axes, panels):
        for m, name, colour, ls in lines:
            v = m["by_bin"][key]
            med, lo, hi = (np.asarray(v[s], dtype=np.float64) for s in ("median", "iqr_low", "iqr_high"))
            ax.plot(x, med, ls, color=colour, marker="o", ms=3, lw=1.2, label=f"{name} (n={len(m['seeds'])})")
            if len(m["seeds"]) > 1:
                ax.fill_between(x, lo, hi, color=colour, alpha=0.2, lw=0)
        ax.axvline(np.searchsorted(a["bins_px"], a["close_px"]) - 0.5, color="0.5", lw=0.8, ls=":")
        ax.set_xticks(x, labels, fontsize=6, rotation=30)
        ax.set_xlabel("minimum centre distance, px")
        ax.set_title(title, fontsize=9)
    # A log axis: a one-ball model's error can be several times the empty frame's, the trained
    # models' a fraction of it (the true frames' floor, 0, is not drawn there).
    axes[0].set_yscale("log")
    axes[0].set_title("blind MSE / empty frame's (log)", fontsize=9)
    axes[0].legend(fontsize=5, frameon=False)
    return save(fig, out_dir, "crowding")


FIGURES = {
    "fig2_trajectories": fig_trajectories,
    "fig3_arm_prediction": fig_arm_prediction,
    "fig4_policy_learning": fig_policy_learning,
    "fig5_loss_curves": fig_loss_curves,
    "fig6_body_schema": fig_body_schema,
    "horizon_error": fig_horizon_error,
    "performance_profile": fig_performance_profile,
}
"""The paper's figures and ours beside them; fig_crowding is drawn by write_figures when crowding runs exist."""


def write_figures(
    runs_dir,
    out_dir,
    notes: list | None = None,
    body_schema_maps: dict | None = None,
    n_boot: int = N_BOOT,
    crowding: dict | None = None,
) -> list[Path]:
    """Every figure whose runs exist, as PDF and PNG under out_dir; returns the files written.

    A figure without runs is skipped: its note goes to `notes` (if given) and to stderr.
    body_schema_maps: the Fig. 6 maps when the caller computed them already. n_boot: the
    resamples of the performance profile's bootstrap band. crowding: analysis.crowding.analyse's
    dict of the runs (None: no crowding runs), from which the crowding figure is drawn.
    """
    notes = [] if notes is None else notes
    written = []
    for name, fn in FIGURES.items():
        start = len(notes)
        try:
            kwargs = {"maps": body_schema_maps} if name == "fig6_body_schema" and body_schema_maps is not None else {}
            kwargs = {"n_boot": n_boot} if name == "performance_profile" else kwargs
            written += fn(runs_dir, out_dir, notes=notes, **kwargs)
        except MissingRuns as exc:
            notes.append(f"{name} skipped: {exc}")
        for n in notes[start:]:
            print(f"nfwm: {n}", file=sys.stderr)
    if crowding is not None:  # beyond the paper: only where the crowding runs are
        written += fig_crowding(runs_dir, out_dir, notes=notes, crowding=crowding)
    return written
