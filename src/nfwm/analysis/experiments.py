"""The report's analysis of each experiment, from the finished runs' metrics (nothing is written).

    prediction      Experiment 1: blind prediction losses, trivial references, model comparisons
    failure         Experiment 1: centroid displacement per blind step (the teleport failure mode)
    catching        Experiment 2: real catch rates, the arm world models' held-out MSE, diagnostics
    transfer        Experiment 2: transfer efficiency of each world model's policy against physics
    body_schema     Experiment 3: body-schema selectivity over seeds (analysis.body_schema)
    n_seeds, missing_runs   the sample sizes and the runs that the paper's numbers lack

Each returns its part of the paper's results (`res`, the keys MACRO_SPECS reads) and of the
statistics beyond the paper (`beyond`); `report.analyse` puts them together. The per-seed values
go into `values` ({"experiment/world/model": {seed: value}}), notes on the runs into `notes`.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..runs import run_key
from . import body_schema as schema
from . import metrics, stats
from .macros import MOTOR_CHANNELS
from .runs import ROLLOUTS_FILE, Run, lookup, per_seed

# The run groups whose numbers the paper's macros need: (experiment, world) -> models.
EXPECTED = {
    ("prediction", "ballistic"): ("neural_field", "vae_lstm"),
    ("prediction", "puck"): ("neural_field", "vae_lstm"),
    ("catching", "arm"): ("neural_field", "vae_lstm", "physics"),
}
BOOT_SEED = 0
"""Seed of every bootstrap in the report: the same runs always give the same intervals."""
N_BOOT = 10_000
"""Bootstrap resamples of every interval unless `nfwm report --n-boot` says otherwise."""
PREDICTION_WORLDS = ("ballistic", "puck")
"""The worlds of Experiment 1, in the report's order."""
REFERENCES = ("empty_frame", "last_observed")
"""The trivial references of a blind prediction (metrics.json "references")."""


# --------------------------------------------------------------------------- statistics


# The standing diagnostics of every catching run (metrics.json "diagnostics", docs/catching.md):
# a column name and the dotted key it reads.
DIAGNOSTICS = (
    ("catch rate", "catch_rate"),
    ("predictor AUC", "catch_predictor.test.final_auc"),
    ("P(catch) with ball", "diagnostics.ball_probe.final_prob_with_ball"),
    ("P(catch) ball removed", "diagnostics.ball_probe.final_prob_without_ball"),
    ("imagined - real", "diagnostics.imagined_vs_real.final_gap"),
    ("WM MSE policy / babbling", "diagnostics.world_model_error.ratio"),
    ("action std policy", "diagnostics.action_diversity.policy"),
    ("action std babbling", "diagnostics.action_diversity.babbling"),
)


def catching_diagnostics(metrics_by: dict) -> dict:
    """{model: {column: {seed: value}}} of the catching runs' standing diagnostics."""
    out = {}
    for (experiment, _, model), by_seed in sorted(metrics_by.items()):
        if experiment == "catching":
            out[model] = {name: per_seed(by_seed, key) for name, key in DIAGNOSTICS}
    return out


# The diagnostics whose rank correlation with the real catch rate the report gives, per model: does a
# seed catch more when its catch predictor fits better (predictor AUC), when the predictor needs the ball
# (P(catch) ball removed), when the policy keeps the world model near its data (WM MSE ratio), when the
# commands vary? The imagined columns are left out: "imagined - real" holds the real rate itself.
CATCH_RATE_CORRELATES = ("predictor AUC", "P(catch) ball removed", "WM MSE policy / babbling", "action std policy")
MIN_SEEDS_FOR_P = 5
"""The fewest seeds for which the report gives a correlation's p."""


def diagnostic_correlations(diagnostics: dict) -> dict:
    """{model: {column: {"rho", "p", "n"}}}: the Spearman correlation over seeds of each model's real
    catch rate with each of CATCH_RATE_CORRELATES, over the seeds where both are finite. rho is NaN
    below 3 seeds or for a constant column; p is NaN below MIN_SEEDS_FOR_P, where the t approximation
    of stats.spearman is far from the exact p (3 seeds in perfect order: t gives 0, exactly it is 1/3)."""
    out = {}
    for model, cols in diagnostics.items():
        rate = cols.get("catch rate", {})
        row = {}
        for name in CATCH_RATE_CORRELATES:
            col = cols.get(name, {})
            seeds = [s for s in sorted(rate) if finite(rate[s]) and finite(col.get(s))]
            if not seeds:
                continue
            r = stats.spearman([rate[s] for s in seeds], [col[s] for s in seeds])
            if len(seeds) < 3:
                r["rho"] = float("nan")
            if len(seeds) < MIN_SEEDS_FOR_P:
                r["p"] = float("nan")
            row[name] = {**r, "n": len(seeds)}
        if row:
            out[model] = row
    return out


def finite(x) -> bool:
    """Whether x is a finite int or float (None, NaN, inf and non-numbers are not)."""
    return x is not None and isinstance(x, (int, float)) and math.isfinite(x)


def ratio(a, b) -> float:
    """a / b, NaN unless both are finite and b is not 0."""
    return a / b if finite(a) and finite(b) and b != 0 else float("nan")


def describe(x, n_boot: int) -> dict:
    """summary plus the interquartile mean and the bootstrap 95% CI of the median (fixed seed)."""
    s = stats.summary(x)
    ci = stats.bootstrap_ci(list(x), np.median, n_boot=n_boot, seed=BOOT_SEED)
    return {**s, "iqm": stats.iqm(x), "median_ci": [ci["low"], ci["high"]]}


def compare(better, worse, n_boot: int, lower_is_better: bool) -> dict:
    """How `better` beats `worse`: probability of improvement and median difference, each with a
    stratified bootstrap 95% CI (each group resampled within itself), and the two-sided Mann-Whitney test."""
    a, b = (np.negative(better), np.negative(worse)) if lower_is_better else (np.asarray(better), np.asarray(worse))
    if len(a) == 0 or len(b) == 0:
        nan = float("nan")
        return {
            "probability_of_improvement": nan,
            "poi_ci": [nan, nan],
            "median_difference": nan,
            "median_difference_ci": [nan, nan],
            "U": nan,
            "p": nan,
            "n": [len(a), len(b)],
        }
    poi = stats.bootstrap_ci([a, b], stats.probability_of_improvement, n_boot=n_boot, seed=BOOT_SEED)
    # The difference in the measure's own units: better - worse (negative for a lower loss).
    diff = stats.bootstrap_ci(
        [np.asarray(better, float), np.asarray(worse, float)],
        lambda x, y: float(np.median(x) - np.median(y)),
        n_boot=n_boot,
        seed=BOOT_SEED,
    )
    mw = stats.mann_whitney(better, worse)
    return {
        "probability_of_improvement": poi["estimate"],
        "poi_ci": [poi["low"], poi["high"]],
        "median_difference": diff["estimate"],
        "median_difference_ci": [diff["low"], diff["high"]],
        "U": mw["U"],
        "p": mw["p"],
        "n": [len(a), len(b)],
    }


def pooled_displacements(run_dirs: dict[int, Path]) -> tuple[np.ndarray, list[str]]:
    """The blind-step displacements (sum of sequences, L) of every run's rollouts.npz, NaN-padded
    to one length, and one note per run that has none."""
    parts, notes = [], []
    for _seed, d in sorted(run_dirs.items()):
        path = d / ROLLOUTS_FILE
        try:
            with np.load(path) as z:
                parts.append(z["displacements"].astype(np.float64))  # (N, L)
        except (OSError, KeyError, ValueError) as exc:
            notes.append(f"{path}: no displacements ({type(exc).__name__})")
    if not parts:
        return np.full((0, 1), np.nan), notes
    L = max(p.shape[1] for p in parts)
    pad = [np.pad(p, ((0, 0), (0, L - p.shape[1])), constant_values=np.nan) for p in parts]
    return np.concatenate(pad), notes


def sequence_max(d: np.ndarray) -> np.ndarray:
    """Largest finite displacement of each sequence (N, L) -> (n,), sequences with no finite step left out."""
    keep = np.isfinite(d).any(axis=1)
    return np.nanmax(d[keep], axis=1) if keep.any() else np.zeros(0)


def training_precisions(metrics_by: dict) -> dict[str, int]:
    """How many trained stages of the finished runs ran in each arithmetic (train.precision as
    resolved; a run written before the setting existed trained in float32)."""
    counts: dict[str, int] = {}

    def walk(d) -> None:
        if not isinstance(d, dict):
            return
        for key, value in d.items():
            if key == "train" and isinstance(value, dict) and "stages" in value:
                p = value.get("precision", "float32")
                counts[p] = counts.get(p, 0) + len(value["stages"])
            elif key != "config":
                walk(value)

    for by_seed in metrics_by.values():
        for m in by_seed.values():
            walk(m)
    return dict(sorted(counts.items()))


# --------------------------------------------------------------------------- Experiment 1


def models_of(metrics_by: dict, exp: str, world: str) -> list[str]:
    """The paper's models of (exp, world), then every other model with finished runs there."""
    found = sorted(m for (e, w, m) in metrics_by if (e, w) == (exp, world))
    return list(EXPECTED[(exp, world)]) + [m for m in found if m not in EXPECTED[(exp, world)]]


def reference_medians(ms: dict[int, dict], prefix: str) -> dict[str, float]:
    """Median over seeds of each trivial reference's MSE at the dotted key prefix + name."""
    return {k: stats.summary(list(per_seed(ms, f"{prefix}{k}").values()))["median"] for k in REFERENCES}


def seed_median(by_seed: dict, key: str) -> float:
    """The median over seeds of the dotted key of each run's metrics."""
    return stats.summary(list(per_seed(by_seed, key).values()))["median"]


def prediction(metrics_by: dict, n_boot: int, values: dict) -> tuple[dict, dict]:
    """Experiment 1's losses: ({world: paper results}, {world: models and comparisons beyond the paper})."""
    res, beyond = {}, {}
    for world in PREDICTION_WORLDS:
        res[world], beyond[world] = {}, {"models": {}, "comparisons": {}}
        for model in models_of(metrics_by, "prediction", world):
            ms = metrics_by.get(("prediction", world, model), {})
            v = per_seed(ms, "blind_mse")
            values[f"prediction/{world}/{model}"] = v
            res[world][model] = {"pred_loss": stats.summary(list(v.values()))}
            beats = [bool(m.get("beats_references")) for m in ms.values() if "beats_references" in m]
            beyond[world]["models"][model] = {
                **describe(list(v.values()), n_boot),
                "references": reference_medians(ms, "references."),
                "beats_references": [sum(beats), len(beats)],
            }
            ratio_by_seed = per_seed(ms, "vae_reconstruction.ratio")
            if ratio_by_seed:  # a VAE: how sharp its reconstructions of the held-out frames are
                beyond[world].setdefault("vae_reconstruction", {})[model] = {
                    **stats.summary(list(ratio_by_seed.values())),
                    "mse": seed_median(ms, "vae_reconstruction.mse"),
                    "empty_frame_mse": seed_median(ms, "vae_reconstruction.empty_frame_mse"),
                    # how long each seed's VAE trained (its goal extends it) and whether it met its goal
                    "vae_steps": per_seed(ms, "train.stages.vae.steps"),
                    "sharp_on_validation": {
                        seed: bool(m["train"]["stages"]["vae"]["goal"][-1]["met"])
                        for seed, m in sorted(ms.items())
                        if lookup(m, "train.stages.vae.goal")
                    },
                }
        nf, vae = (list(values[f"prediction/{world}/{m}"].values()) for m in ("neural_field", "vae_lstm"))
        res[world]["nf_vs_vae"] = stats.mann_whitney(nf, vae)
        for other in models_of(metrics_by, "prediction", world):
            if other != "neural_field":
                beyond[world]["comparisons"][f"neural_field_vs_{other}"] = compare(
                    nf, list(values[f"prediction/{world}/{other}"].values()), n_boot, lower_is_better=True
                )
    return res, beyond


def failure(metrics_by: dict, dirs_by: dict, notes: list[str]) -> tuple[dict, dict]:
    """Experiment 1's failure modes, pooled over seeds and sequences: (the paper's, on ballistic;
    {world: {model: failure modes}} of every model and world)."""
    fail: dict = {}
    beyond: dict = {}
    seq_max = {}
    for world in PREDICTION_WORLDS:
        for model in models_of(metrics_by, "prediction", world):
            d, n = pooled_displacements(dirs_by.get(("prediction", world, model), {}))
            notes.extend(n)
            fm = metrics.failure_modes(d, threshold_px=metrics.TELEPORT_THRESHOLD_PX)
            beyond.setdefault(world, {})[model] = fm
            if world == "ballistic":
                fail[model] = {
                    k: fm[k] for k in ("mean", "median", "max", "p95", "teleport_rate_frame", "teleport_rate_sequence")
                }
                seq_max[model] = sequence_max(d)
    fail["max_ratio"] = ratio(fail["vae_lstm"]["max"], fail["neural_field"]["max"])
    fail["threshold_px"] = metrics.TELEPORT_THRESHOLD_PX
    # The paper does not name its samples; MACRO_SPECS takes per-sequence maxima, VAE-LSTM first.
    fail["test"] = stats.mann_whitney(seq_max["vae_lstm"], seq_max["neural_field"])
    return fail, beyond


# --------------------------------------------------------------------------- Experiment 2


def catching(metrics_by: dict, n_boot: int, values: dict, notes: list[str]) -> tuple[dict, dict]:
    """Experiment 2: (the paper's catch-rate results, the catch rates, world models, transfer,
    comparisons and diagnostics beyond the paper)."""
    catch: dict = {}
    beyond: dict = {"models": {}, "comparisons": {}, "world_models": {}}
    rates = {}
    for model in models_of(metrics_by, "catching", "arm"):
        ms = metrics_by.get(("catching", "arm", model), {})
        v = per_seed(ms, "catch_rate")
        values[f"catching/arm/{model}"] = v
        rates[model] = list(v.values())
        catch[model] = {"catch_rate": stats.summary(rates[model])}
        beyond["models"][model] = describe(rates[model], n_boot)
        if not model.startswith("physics"):  # the arm world model's held-out blind MSE beside its trivial references
            beyond["world_models"][model] = {
                **describe(list(per_seed(ms, "world_model.test_blind_mse").values()), n_boot),
                "references": reference_medians(ms, "world_model.references."),
            }
    transfer(rates, n_boot, catch, beyond["models"])
    beyond["diagnostics"] = catching_diagnostics(metrics_by)
    beyond["diagnostic_correlations"] = diagnostic_correlations(beyond["diagnostics"])
    catch["nf_vs_vae"] = stats.mann_whitney(rates["neural_field"], rates["vae_lstm"])
    catch["nf_vs_physics"] = stats.mann_whitney(rates["neural_field"], rates["physics"])
    for other in rates:
        if other != "neural_field":
            beyond["comparisons"][f"neural_field_vs_{other}"] = compare(
                rates["neural_field"], rates[other], n_boot, lower_is_better=False
            )
    catch["n_episodes"] = n_episodes(metrics_by, notes)
    return catch, beyond


def transfer(rates: dict[str, list[float]], n_boot: int, catch: dict, beyond_models: dict) -> None:
    """Each world model's transfer efficiency (its median catch rate over the physics baseline's),
    into catch[model] and, with its stratified bootstrap CI, into beyond_models[model]."""
    nan = {"low": float("nan"), "high": float("nan")}
    for model in rates:
        if not model.startswith("physics"):
            catch[model]["transfer_efficiency"] = stats.transfer_efficiency(rates[model], rates["physics"])
            ci = (
                stats.bootstrap_ci(
                    [rates[model], rates["physics"]], stats.transfer_efficiency, n_boot=n_boot, seed=BOOT_SEED
                )
                if rates[model] and rates["physics"]
                else nan
            )
            beyond_models[model]["transfer_efficiency"] = catch[model]["transfer_efficiency"]
            beyond_models[model]["transfer_efficiency_ci"] = [ci["low"], ci["high"]]


def n_episodes(metrics_by: dict, notes: list[str]) -> int | None:
    """The number of evaluation episodes every catching run shares, else None and a note."""
    episodes = sorted(
        {
            int(m["n_episodes"])
            for m in (mm for (e, _, _), by in metrics_by.items() if e == "catching" for mm in by.values())
            if isinstance(m.get("n_episodes"), (int, float))
        }
    )
    if len(episodes) > 1:
        notes.append(
            f"catching runs evaluated different numbers of episodes ({episodes}): numEpisodesPerSeed left missing"
        )
    return episodes[0] if len(episodes) == 1 else None


# --------------------------------------------------------------------------- Experiment 3


def body_schema(
    runs_dir: Path, metrics_by: dict, n_boot: int, values: dict, notes: list[str]
) -> tuple[dict, dict, dict]:
    """Experiment 3: (the paper's body-schema results, the selectivities beyond the paper,
    analysis.body_schema.analyse's whole dict)."""
    bs = schema.analyse(runs_dir)
    res = {k: bs[k] for k in ("selectivity", "vs_one", "loss_correlation") + MOTOR_CHANNELS}
    if not bs["n_seeds"]:  # no seed analysed: the count is a gap like every number it would count
        res["selectivity"] = {**bs["selectivity"], "n": None}
    if finished_runs_exist(metrics_by, "catching", "arm", "neural_field"):  # else the missing runs say it all
        notes.extend(f"body schema: {m}" for m in bs["missing"])
    overall = [s["overall"] for s in bs["seeds"].values()]
    beyond = {"overall": {**describe(overall, n_boot), "vs_one": bs["vs_one"]}, "steps": bs["steps"]}
    for ch in MOTOR_CHANNELS:
        beyond[ch] = {**describe([s[ch] for s in bs["seeds"].values()], n_boot), "vs_one": bs[ch]["vs_one"]}
    values["body_schema/overall"] = {s: v["overall"] for s, v in bs["seeds"].items()}
    return res, beyond, bs


def finished_runs_exist(metrics_by: dict, experiment: str, world: str, model: str) -> bool:
    """Whether any finished run of that group was found (its problems are then worth a note)."""
    return bool(metrics_by.get((experiment, world, model)))


# --------------------------------------------------------------------------- sample sizes and missing runs


def n_seeds(metrics_by: dict, notes: list[str]) -> int | None:
    """The number of finished seeds, if every paper group that has any agrees; else None and a note."""
    counts = {f"{e}/{w}/{m}": len(metrics_by.get((e, w, m), {})) for (e, w), models in EXPECTED.items() for m in models}
    present = sorted({c for c in counts.values() if c > 0})
    if len(present) > 1:
        notes.append(f"groups have different numbers of finished seeds ({counts}): numSeeds left missing")
    return present[0] if len(present) == 1 else None


def missing_runs(runs: list[Run], metrics_by: dict, seeds: list[int] | None) -> list[str]:
    """One line per expected run that is not finished (or unreadable), and per unfinished run beyond the paper.

    seeds: the seeds every expected group should have (default: every seed found in any run directory).
    """
    all_seeds = sorted(seeds if seeds is not None else {r.seed for r in runs})
    out = []
    for (e, w), models in EXPECTED.items():
        for m in models:
            done = set(metrics_by.get((e, w, m), {}))
            started = {r.seed for r in runs if r.group == (e, w, m) and not r.finished}
            unreadable = {r.seed for r in runs if r.group == (e, w, m) and r.finished} - done
            if not done and not all_seeds:
                out.append(f"{e}/{w}/{m}: no run")
            for s in (s for s in all_seeds if s not in done):
                why = (
                    "metrics.json unreadable"
                    if s in unreadable
                    else "started, not finished"
                    if s in started
                    else "no run"
                )
                out.append(f"{run_key(e, w, m, s)}: {why}")
    for r in runs:  # runs of groups beyond the paper that did not finish
        if not r.finished and r.model not in EXPECTED.get((r.experiment, r.world), ()):
            out.append(f"{run_key(*r.group, r.seed)}: started, not finished")
    return out
