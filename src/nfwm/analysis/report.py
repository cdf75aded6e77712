"""The report over a whole runs directory: results.json, results_macros.tex, report.md and the figures.

    write_report(runs_dir, out_dir=None) -> {name: path}
        results.json        the paper's numbers under exactly the keys MACRO_SPECS reads
                            ("results"), what the paper lacks ("beyond_paper"), per-seed
                            values, findings, the runs found, what is missing, versions
        results_macros.tex  macros.render_results(results): the paper's macro names, a
                            missing number written as the visible gap \\textbf{??}
        report.md           every macro, the paper's value beside ours; IQM, stratified
                            bootstrap 95% CIs and probabilities of improvement; the ConvLSTM
                            where it ran; one line per finding of the paper saying whether our
                            runs reproduce its direction; the missing runs
        figures/            analysis.figures.write_figures (PDF and PNG of each figure)

A run counts when its metrics.json exists (written last by every experiment). Nothing is
ever filled in: a number whose runs are missing stays missing everywhere, and the
"Missing" section of report.md says which runs would supply it.

Command line: `nfwm report RUNS_DIR [--out DIR]` (add_arguments / main).
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from .. import __version__
from ..io import NfwmError, atomic_write_json, atomic_write_text
from ..runs import run_key
from . import body_schema, macros, metrics, stats
from .macros import MACRO_SPECS, MOTOR_CHANNELS
from .runs import LABELS, Run, find_runs, finished_runs, load_finished, lookup, per_seed, read_json  # noqa: F401 (re-exported)

# The run groups whose numbers the paper's macros need: (experiment, world) -> models.
EXPECTED = {
    ("prediction", "ballistic"): ("neural_field", "vae_lstm"),
    ("prediction", "puck"): ("neural_field", "vae_lstm"),
    ("catching", "arm"): ("neural_field", "vae_lstm", "physics"),
}
BOOT_SEED = 0
"""Seed of every bootstrap in the report: the same runs always give the same intervals."""
N_BOOT = 10_000
HIGH_TRANSFER = 0.8
"""A transfer efficiency at or above this is "high" (the paper: 91.6% for the neural field, 51.7% for the VAE-LSTM)."""
SIGNIFICANCE = 0.05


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


def finite(x) -> bool:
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
        return {"probability_of_improvement": nan, "poi_ci": [nan, nan], "median_difference": nan,
                "median_difference_ci": [nan, nan], "U": nan, "p": nan, "n": [len(a), len(b)]}
    poi = stats.bootstrap_ci([a, b], stats.probability_of_improvement, n_boot=n_boot, seed=BOOT_SEED)
    # The difference in the measure's own units: better - worse (negative for a lower loss).
    diff = stats.bootstrap_ci([np.asarray(better, float), np.asarray(worse, float)],
                              lambda x, y: float(np.median(x) - np.median(y)), n_boot=n_boot, seed=BOOT_SEED)
    mw = stats.mann_whitney(better, worse)
    return {"probability_of_improvement": poi["estimate"], "poi_ci": [poi["low"], poi["high"]],
            "median_difference": diff["estimate"], "median_difference_ci": [diff["low"], diff["high"]],
            "U": mw["U"], "p": mw["p"], "n": [len(a), len(b)]}


def pooled_displacements(run_dirs: dict[int, Path]) -> tuple[np.ndarray, list[str]]:
    """The blind-step displacements (sum of sequences, L) of every run's rollouts.npz, NaN-padded
    to one length, and one note per run that has none."""
    parts, notes = [], []
    for seed, d in sorted(run_dirs.items()):
        path = d / "rollouts.npz"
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


# --------------------------------------------------------------------------- the analysis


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


def analyse(runs_dir: str | Path, n_boot: int = N_BOOT, seeds: Optional[list[int]] = None) -> dict:
    """Everything the report shows, from the finished runs of runs_dir (nothing is written).

    seeds: the seeds every expected group should have (default: every seed found in any run
    directory, finished or not). Returns {"results", "beyond_paper", "per_seed", "findings",
    "runs", "missing", "body_schema_seeds", "figure6"}.
    """
    runs_dir = Path(runs_dir)
    if not runs_dir.is_dir():
        raise NfwmError(f"runs directory {runs_dir} does not exist")
    runs = find_runs(runs_dir)
    metrics_by, dirs_by, notes = load_finished(runs)
    values: dict[str, dict[int, float]] = {}  # "prediction/ballistic/neural_field" -> {seed: value}
    res: dict = {}
    beyond: dict = {"bootstrap": {"n_boot": n_boot, "seed": BOOT_SEED, "level": 0.95},
                    "training_precision": training_precisions(metrics_by)}

    def models_of(exp, world):
        found = sorted(m for (e, w, m) in metrics_by if (e, w) == (exp, world))
        return list(EXPECTED[(exp, world)]) + [m for m in found if m not in EXPECTED[(exp, world)]]

    # ---- Experiment 1: prediction losses, trivial references --------------------------------
    for world in ("ballistic", "puck"):
        res[world], beyond[world] = {}, {"models": {}, "comparisons": {}}
        for model in models_of("prediction", world):
            ms = metrics_by.get(("prediction", world, model), {})
            v = per_seed(ms, "blind_mse")
            values[f"prediction/{world}/{model}"] = v
            res[world][model] = {"pred_loss": stats.summary(list(v.values()))}
            refs = {k: stats.summary(list(per_seed(ms, f"references.{k}").values()))["median"]
                    for k in ("empty_frame", "last_observed")}
            beats = [bool(m.get("beats_references")) for m in ms.values() if "beats_references" in m]
            beyond[world]["models"][model] = {**describe(list(v.values()), n_boot), "references": refs,
                                              "beats_references": [sum(beats), len(beats)]}
        nf, vae = (list(values[f"prediction/{world}/{m}"].values()) for m in ("neural_field", "vae_lstm"))
        res[world]["nf_vs_vae"] = stats.mann_whitney(nf, vae)
        for other in models_of("prediction", world):
            if other != "neural_field":
                beyond[world]["comparisons"][f"neural_field_vs_{other}"] = compare(
                    nf, list(values[f"prediction/{world}/{other}"].values()), n_boot, lower_is_better=True)

    # ---- Experiment 1: failure modes, pooled over seeds and sequences (ballistic) -----------
    fail: dict = {}
    beyond["failure"] = {}
    seq_max = {}
    for world in ("ballistic", "puck"):
        for model in models_of("prediction", world):
            d, n = pooled_displacements(dirs_by.get(("prediction", world, model), {}))
            notes.extend(n)
            fm = metrics.failure_modes(d, threshold_px=metrics.TELEPORT_THRESHOLD_PX)
            beyond["failure"].setdefault(world, {})[model] = fm
            if world == "ballistic":
                fail[model] = {k: fm[k] for k in ("mean", "median", "max", "p95", "teleport_rate_frame",
                                                  "teleport_rate_sequence")}
                seq_max[model] = sequence_max(d)
    fail["max_ratio"] = ratio(fail["vae_lstm"]["max"], fail["neural_field"]["max"])
    fail["threshold_px"] = metrics.TELEPORT_THRESHOLD_PX
    # The paper does not name its samples; MACRO_SPECS takes per-sequence maxima, VAE-LSTM first.
    fail["test"] = stats.mann_whitney(seq_max["vae_lstm"], seq_max["neural_field"])
    res["failure"] = fail

    # ---- Experiment 2: catch rates ------------------------------------------------------------
    catch: dict = {}
    beyond["catching"] = {"models": {}, "comparisons": {}, "world_models": {}}
    rates = {}
    for model in models_of("catching", "arm"):
        v = per_seed(metrics_by.get(("catching", "arm", model), {}), "catch_rate")
        values[f"catching/arm/{model}"] = v
        rates[model] = list(v.values())
        catch[model] = {"catch_rate": stats.summary(rates[model])}
        beyond["catching"]["models"][model] = describe(rates[model], n_boot)
        if not model.startswith("physics"):  # the arm world model's held-out blind MSE beside its trivial references
            ms = metrics_by.get(("catching", "arm", model), {})
            beyond["catching"]["world_models"][model] = {
                **describe(list(per_seed(ms, "world_model.test_blind_mse").values()), n_boot),
                "references": {k: stats.summary(list(per_seed(ms, f"world_model.references.{k}").values()))["median"]
                               for k in ("empty_frame", "last_observed")}}
    for model in rates:
        if not model.startswith("physics"):
            catch[model]["transfer_efficiency"] = stats.transfer_efficiency(rates[model], rates["physics"])
            ci = (stats.bootstrap_ci([rates[model], rates["physics"]], stats.transfer_efficiency, n_boot=n_boot,
                                     seed=BOOT_SEED) if rates[model] and rates["physics"] else {"low": float("nan"), "high": float("nan")})
            beyond["catching"]["models"][model]["transfer_efficiency"] = catch[model]["transfer_efficiency"]
            beyond["catching"]["models"][model]["transfer_efficiency_ci"] = [ci["low"], ci["high"]]
    beyond["catching"]["diagnostics"] = catching_diagnostics(metrics_by)
    catch["nf_vs_vae"] = stats.mann_whitney(rates["neural_field"], rates["vae_lstm"])
    catch["nf_vs_physics"] = stats.mann_whitney(rates["neural_field"], rates["physics"])
    for other in rates:
        if other != "neural_field":
            beyond["catching"]["comparisons"][f"neural_field_vs_{other}"] = compare(
                rates["neural_field"], rates[other], n_boot, lower_is_better=False)
    episodes = sorted({int(m["n_episodes"]) for m in
                       (mm for (e, _, _), by in metrics_by.items() if e == "catching" for mm in by.values())
                       if isinstance(m.get("n_episodes"), (int, float))})
    catch["n_episodes"] = episodes[0] if len(episodes) == 1 else None
    if len(episodes) > 1:
        notes.append(f"catching runs evaluated different numbers of episodes ({episodes}): numEpisodesPerSeed left missing")
    res["catching"] = catch

    # ---- Experiment 3: body schema -----------------------------------------------------------
    bs = body_schema.analyse(runs_dir)
    res["body_schema"] = {k: bs[k] for k in ("selectivity", "vs_one", "loss_correlation") + MOTOR_CHANNELS}
    if not bs["n_seeds"]:  # no seed analysed: the count is a gap like every number it would count
        res["body_schema"]["selectivity"] = {**bs["selectivity"], "n": None}
    notes.extend(f"body schema: {m}" for m in bs["missing"] if finished_runs_exist(metrics_by, "catching", "arm", "neural_field"))
    overall = [s["overall"] for s in bs["seeds"].values()]
    beyond["body_schema"] = {"overall": {**describe(overall, n_boot), "vs_one": bs["vs_one"]}, "steps": bs["steps"]}
    for ch in MOTOR_CHANNELS:
        beyond["body_schema"][ch] = {**describe([s[ch] for s in bs["seeds"].values()], n_boot), "vs_one": bs[ch]["vs_one"]}
    values["body_schema/overall"] = {s: v["overall"] for s, v in bs["seeds"].items()}

    # ---- sample sizes and missing runs -----------------------------------------------------------
    counts = {f"{e}/{w}/{m}": len(metrics_by.get((e, w, m), {})) for (e, w), models in EXPECTED.items() for m in models}
    present = sorted({c for c in counts.values() if c > 0})
    res["n_seeds"] = present[0] if len(present) == 1 else None
    if len(present) > 1:
        notes.append(f"groups have different numbers of finished seeds ({counts}): numSeeds left missing")
    all_seeds = sorted(seeds if seeds is not None else {r.seed for r in runs})
    missing_runs = []
    for (e, w), models in EXPECTED.items():
        for m in models:
            done = set(metrics_by.get((e, w, m), {}))
            started = {r.seed for r in runs if r.group == (e, w, m) and not r.finished}
            unreadable = {r.seed for r in runs if r.group == (e, w, m) and r.finished} - done
            if not done and not all_seeds:
                missing_runs.append(f"{e}/{w}/{m}: no run")
            for s in (s for s in all_seeds if s not in done):
                why = "metrics.json unreadable" if s in unreadable else "started, not finished" if s in started else "no run"
                missing_runs.append(f"{run_key(e, w, m, s)}: {why}")
    for r in runs:  # runs of groups beyond the paper that did not finish
        if not r.finished and r.model not in EXPECTED.get((r.experiment, r.world), ()):
            missing_runs.append(f"{run_key(*r.group, r.seed)}: started, not finished")

    results = paper_results(res)
    findings = judge(results, bs)
    return {
        "results": results, "beyond_paper": beyond, "findings": findings,
        "per_seed": {k: {str(s): v for s, v in by.items()} for k, by in values.items()},
        "body_schema_seeds": {str(s): {k: v for k, v in d.items()} for s, d in bs["seeds"].items()},
        "runs": [{"experiment": r.experiment, "world": r.world, "model": r.model, "seed": r.seed,
                  "path": str(r.path.relative_to(runs_dir)), "finished": r.finished} for r in runs],
        "missing": {"runs": missing_runs, "notes": notes,
                    "macros": [n for n, v in macros.values_from_results(results).items() if macros.is_missing(v)]},
        "figure6": bs["figure"],
    }


def finished_runs_exist(metrics_by: dict, experiment: str, world: str, model: str) -> bool:
    """Whether any finished run of that group was found (its problems are then worth a note)."""
    return bool(metrics_by.get((experiment, world, model)))


def paper_results(full: dict) -> dict:
    """The nested dict of exactly the keys MACRO_SPECS reads, taken from `full`; NaN and inf become None."""
    out: dict = {}
    for spec in MACRO_SPECS.values():
        v = lookup(full, spec.key)
        v = float(v) if finite(v) else None
        node = out
        *parents, leaf = spec.key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = v
    return out


# --------------------------------------------------------------------------- findings


def judge(results: dict, bs: dict) -> list[dict]:
    """One line per finding of the paper: does the direction reproduce with our runs?

    Each finding is judged on the direction of the paper's claim (medians, rates,
    thresholds), never on significance alone; the significance is reported beside it.
    status: "reproduced", "not reproduced" or "not measured" (its runs are missing).
    """
    get = lambda key: lookup(results, key)  # noqa: E731
    printed = macros.paper_macros()
    pp = lambda *names: [plain(printed[n]) for n in names]  # noqa: E731 (the paper's own strings)
    out = []

    def add(claim, paper, ours, ok: Optional[bool], note=""):
        out.append({"claim": claim, "paper": paper, "ours": ours, "note": note,
                    "status": "not measured" if ok is None else ("reproduced" if ok else "not reproduced")})

    nf, vae = get("ballistic.neural_field.pred_loss.median"), get("ballistic.vae_lstm.pred_loss.median")
    p = get("ballistic.nf_vs_vae.p")
    add("Ballistic: the neural field's prediction loss is lower than the VAE-LSTM's (medians over seeds)",
        "{} vs {}, {}".format(*pp("ballisticNFPredLossMedianSci", "ballisticVAEPredLossMedianSci", "ballisticTestPFormatted")), f"{num(nf, 'sci')} vs {num(vae, 'sci')}, {num(p, 'p')}",
        None if not (finite(nf) and finite(vae)) else nf < vae)

    nf_t, vae_t = get("failure.neural_field.teleport_rate_sequence"), get("failure.vae_lstm.teleport_rate_sequence")
    add("Ballistic: the neural field never teleports (jumps > 3 px) and the VAE-LSTM does (sequence rates)",
        "{} vs {}".format(*pp("failureNFSeqTeleportRate", "failureVAESeqTeleportRate")), f"{num(nf_t, 'percent')} vs {num(vae_t, 'percent')}",
        None if not (finite(nf_t) and finite(vae_t)) else (nf_t == 0 and vae_t > 0),
        f"max displacement {num(get('failure.neural_field.max'), 'displacement')} vs "
        f"{num(get('failure.vae_lstm.max'), 'displacement')} px")

    nf_c, vae_c = get("catching.neural_field.catch_rate.median"), get("catching.vae_lstm.catch_rate.median")
    add("Catching: the neural field's policy catches more balls than the VAE-LSTM's (median real catch rate)",
        "{} vs {}, {}".format(*pp("dpmcNFCatchMedian", "dpmcVAECatchMedian", "dpmcNFvsVAETestPFormatted")), f"{num(nf_c, 'percent')} vs {num(vae_c, 'percent')}, {num(get('catching.nf_vs_vae.p'), 'p')}",
        None if not (finite(nf_c) and finite(vae_c)) else nf_c > vae_c)

    te = get("catching.neural_field.transfer_efficiency")
    add(f"Catching: the neural field's transfer efficiency is high (>= {HIGH_TRANSFER:.0%} of the physics baseline)",
        pp("dpmcNFTransferEfficiency")[0], num(te, "percent"), None if not finite(te) else te >= HIGH_TRANSFER,
        f"physics baseline median {num(get('catching.physics.catch_rate.median'), 'percent')}")

    med = {ch: get(f"body_schema.{ch}.selectivity.median") for ch in MOTOR_CHANNELS}
    pv = {ch: get(f"body_schema.{ch}.vs_one.p") for ch in MOTOR_CHANNELS}
    r_ch, c_ch = ("shoulder_R", "elbow_R"), ("shoulder_C", "elbow_C")
    measured = all(finite(med[c]) for c in MOTOR_CHANNELS)
    ok = measured and all(med[r] > 1 for r in r_ch) and min(med[r] for r in r_ch) > max(med[c] for c in c_ch)
    sig = measured and all(finite(pv[c]) for c in MOTOR_CHANNELS) and \
        all(pv[r] < SIGNIFICANCE for r in r_ch) and all(pv[c] >= SIGNIFICANCE for c in c_ch)
    n = bs.get("n_seeds", 0)
    floor = (f"; with {n} seed{'s' if n != 1 else ''} the exact one-sided Wilcoxon p cannot go below {0.5 ** n:.3g}"
             if 0 < n < 6 else "")
    add("Body schema: the reciprocal (R) channels are arm-selective (median > 1, above both C channels), the C channels not",
        "R {}, {} ({}, {}); C {}, {} ({}, {})".format(*pp("bodySchemaShoulderRSelectivityMedian", "bodySchemaElbowRSelectivityMedian", "bodySchemaShoulderRTestPFormatted", "bodySchemaElbowRTestPFormatted", "bodySchemaShoulderCSelectivityMedian", "bodySchemaElbowCSelectivityMedian", "bodySchemaShoulderCTestPFormatted", "bodySchemaElbowCTestPFormatted")),
        "R " + ", ".join(num(med[c], "selectivity") for c in r_ch) + " (" + ", ".join(num(pv[c], "p") for c in r_ch) + "); C "
        + ", ".join(num(med[c], "selectivity") for c in c_ch) + " (" + ", ".join(num(pv[c], "p") for c in c_ch) + ")",
        ok if measured else None,
        f"the paper's significance pattern (R p < {SIGNIFICANCE}, C p >= {SIGNIFICANCE}) "
        f"{'holds' if sig else 'does not hold'}{floor}" if measured else "")
    return out


# --------------------------------------------------------------------------- writing


def num(value, fmt: str) -> str:
    """A number in a macro format as plain text (for markdown), or 'missing'."""
    text = macros.format_value(fmt, value)
    return "missing" if text is None else plain(text)


def plain(tex: str) -> str:
    """A macro value as markdown text: 81.5\\% -> 81.5%, 9.33 \\times 10^{-4} -> 9.33e-4."""
    text = tex.replace(r"\%", "%").replace(macros.MISSING, "**missing**")
    return re.sub(r"\s*\\times\s*10\^\{(-?\d+)\}", r"e\1", text)


def jsonable(x):
    """x with NaN and inf as None, numpy scalars as Python numbers, tuples as lists (strict JSON)."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    return x


def with_ci(value, ci, f: Callable[[float], str]) -> str:
    """'value [low, high]', 'value' without an interval, 'n/a' without a value."""
    if not finite(value):
        return "n/a"
    lo, hi = ci
    return f"{f(value)} [{f(lo)}, {f(hi)}]" if finite(lo) and finite(hi) else f(value)


def g(x, digits: int = 3) -> str:
    """A number with `digits` significant digits, or n/a."""
    return f"{x:.{digits}g}" if finite(x) else "n/a"


def pct(x) -> str:
    return f"{100 * x:.1f}%" if finite(x) else "n/a"


def render_markdown(a: dict, runs_dir: Path, figures: dict) -> str:
    """report.md from analyse()'s dict and the figures written / skipped."""
    res, beyond, missing = a["results"], a["beyond_paper"], a["missing"]
    paper = macros.paper_macros()
    n_done = sum(r["finished"] for r in a["runs"])
    L = ["# Reproduction report", "",
         f"Runs directory: `{runs_dir}`. Finished runs: {n_done} of {len(a['runs'])} run directories. "
         f"SciPy {stats.scipy_version()}, numpy {np.__version__}, nfwm {__version__}.",
         f"Bootstraps: {beyond['bootstrap']['n_boot']} resamples, seed {BOOT_SEED}, percentile 95% intervals.",
         "Training arithmetic (train.precision, stages trained): "
         + (", ".join(f"{p} {n}" for p, n in beyond["training_precision"].items()) or "not recorded in the runs") + ".", ""]

    L += ["## Findings of the paper", "",
          "Each finding is judged on the direction of the paper's claim with our runs; significance is shown beside it.", "",
          "| finding | paper | ours | verdict |", "|---|---|---|---|"]
    for f in a["findings"]:
        note = f" ({f['note']})" if f["note"] else ""
        L.append(f"| {f['claim']} | {f['paper']} | {f['ours']}{note} | **{f['status']}** |")
    L.append("")

    L += ["## Missing", ""]
    if not (missing["runs"] or missing["notes"] or missing["macros"] or figures["notes"]):
        L += ["Nothing: every run the paper's numbers need is finished.", ""]
    if missing["runs"]:
        L += ["Runs that are not finished (their numbers are left missing, never filled in):", ""]
        L += [f"- `{m}`" for m in missing["runs"]] + [""]
    if missing["notes"]:
        L += ["Notes on the runs found (unreadable files, inconsistent groups):", ""] + [f"- {m}" for m in missing["notes"]] + [""]
    if missing["macros"]:
        L += [f"Macros written as `\\textbf{{??}}` in results_macros.tex ({len(missing['macros'])} of {len(MACRO_SPECS)}): "
              + ", ".join(f"`{m}`" for m in missing["macros"]), ""]
    if figures["notes"]:
        L += ["Figure notes (figures skipped, models absent from a figure):", ""] + [f"- {s}" for s in figures["notes"]] + [""]

    L += ["## The paper's numbers beside ours", "",
          "Every macro of the paper's results_macros.tex; ours as written to results_macros.tex.", ""]
    values = macros.values_from_results(res)
    for title, names in macros.SECTIONS:
        L += [f"### {title}", "", "| macro | what | paper | ours |", "|---|---|---|---|"]
        for name in names:
            spec = MACRO_SPECS[name]
            ours = macros.format_value(spec.fmt, values[name])
            L.append(f"| `{name}` | {spec.description} | {plain(paper[name])} | "
                     f"{'**missing**' if ours is None else plain(ours)} |")
        L.append("")

    L += ["## Beyond the paper", "",
          "Interquartile mean (IQM), bootstrap 95% CI of the median, and for comparisons the probability of "
          "improvement P(a better than b) = U / (n1 n2) and the difference of medians, each with a stratified "
          "bootstrap CI (each group resampled within itself).", ""]
    for world in ("ballistic", "puck"):
        L += [f"### {world.capitalize()}: blind prediction MSE", "",
              "| model | n | median [95% CI] | IQM | mean | empty-frame MSE | last-observed MSE | beats both references |",
              "|---|---|---|---|---|---|---|---|"]
        for model, d in beyond[world]["models"].items():
            b, n = d["beats_references"]
            L.append(f"| {LABELS.get(model, model)} | {d['n']} | {with_ci(d['median'], d['median_ci'], g)} | "
                     f"{g(d['iqm'])} | {g(d['mean'])} | {g(d['references']['empty_frame'])} | "
                     f"{g(d['references']['last_observed'])} | {b} of {n} runs |")
        L += ["", "| comparison (lower loss is better) | P(improvement) [95% CI] | median difference [95% CI] | U | p |",
              "|---|---|---|---|---|"]
        for name, c in beyond[world]["comparisons"].items():
            L.append(comparison_row(name, c, g))
        L.append("")
    L += ["### Failure modes: centroid displacement per blind step (pooled over seeds and sequences)", "",
          "| world | model | mean | median | p95 | max | teleport rate (steps) | teleport rate (sequences) | "
          "sequences | steps excluded (empty frames) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for world, by in beyond["failure"].items():
        for model, fm in by.items():
            L.append(f"| {world} | {LABELS.get(model, model)} | {g(fm['mean'])} | {g(fm['median'])} | {g(fm['p95'])} | "
                     f"{g(fm['max'])} | {pct(fm['teleport_rate_frame'])} | {pct(fm['teleport_rate_sequence'])} | "
                     f"{fm['n_sequences']} | {fm['n_excluded_steps']} |")
    L += ["", "### Catching: real catch rate", "",
          "| model | n | median [95% CI] | IQM | mean | transfer efficiency [95% CI] |", "|---|---|---|---|---|---|"]
    for model, d in beyond["catching"]["models"].items():
        te = with_ci(d["transfer_efficiency"], d["transfer_efficiency_ci"], pct) if "transfer_efficiency" in d else ""
        L.append(f"| {LABELS.get(model, model)} | {d['n']} | {with_ci(d['median'], d['median_ci'], pct)} | "
                 f"{pct(d['iqm'])} | {pct(d['mean'])} | {te} |")
    L += ["", "| comparison (higher rate is better) | P(improvement) [95% CI] | median difference [95% CI] | U | p |",
          "|---|---|---|---|---|"]
    for name, c in beyond["catching"]["comparisons"].items():
        L.append(comparison_row(name, c, pct))
    L += ["", "### Catching: the arm world models' held-out blind MSE", "",
          "| model | n | median [95% CI] | IQM | empty-frame MSE | last-observed MSE |", "|---|---|---|---|---|---|"]
    for model, d in beyond["catching"]["world_models"].items():
        L.append(f"| {LABELS.get(model, model)} | {d['n']} | {with_ci(d['median'], d['median_ci'], g)} | {g(d['iqm'])} | "
                 f"{g(d['references']['empty_frame'])} | {g(d['references']['last_observed'])} |")
    L += ["", "### Catching: standing diagnostics (per seed; docs/catching.md)", "",
          "| model | seed | " + " | ".join(name for name, _ in DIAGNOSTICS) + " |",
          "|---|---|" + "---|" * len(DIAGNOSTICS)]
    for model, cols in beyond["catching"].get("diagnostics", {}).items():
        seeds = sorted({seed for by in cols.values() for seed in by})
        for seed in seeds:
            cells = [g(cols[name].get(seed), 3) if seed in cols[name] else "-" for name, _ in DIAGNOSTICS]
            L.append(f"| {LABELS.get(model, model)} | {seed} | " + " | ".join(cells) + " |")
    bsb = beyond["body_schema"]
    L += ["", f"### Body schema: selectivity per seed (steps: {bsb['steps']})", "",
          "| channel | n | median [95% CI] | IQM | mean | Wilcoxon W+ | one-sided p |", "|---|---|---|---|---|---|---|"]
    for ch in ("overall",) + MOTOR_CHANNELS:
        d = bsb[ch]
        L.append(f"| {ch} | {d['n']} | {with_ci(d['median'], d['median_ci'], g)} | {g(d['iqm'])} | {g(d['mean'])} | "
                 f"{g(d['vs_one']['W'])} | {g(d['vs_one']['p'])} |")
    L.append("")
    if a["per_seed"]:
        L += ["### Per-seed values", "", "| group | values by seed |", "|---|---|"]
        for key, by in a["per_seed"].items():
            if by:
                L.append(f"| `{key}` | " + ", ".join(f"{s}: {g(v, 4)}" for s, v in by.items()) + " |")
        L.append("")

    L += ["## Figures", ""]
    L += [f"- `{p}`" for p in figures["written"]] or ["None written."]
    L.append("")
    return "\n".join(L)


def comparison_row(name: str, c: dict, f: Callable[[float], str]) -> str:
    a, b = name.split("_vs_")
    label = f"{LABELS.get(a, a)} vs {LABELS.get(b, b)}"
    return (f"| {label} (n = {c['n'][0]}, {c['n'][1]}) | {with_ci(c['probability_of_improvement'], c['poi_ci'], g)} | "
            f"{with_ci(c['median_difference'], c['median_difference_ci'], f)} | {g(c['U'])} | {g(c['p'])} |")


def write_report(runs_dir: str | Path, out_dir: str | Path | None = None, *, figures: bool = True,
                 n_boot: int = N_BOOT, seeds: Optional[list[int]] = None) -> dict[str, Path]:
    """Analyse every finished run of runs_dir and write the report (default out_dir: runs_dir/report).

    Returns {"results": results.json, "macros": results_macros.tex, "report": report.md} plus
    one entry per figure file written (keyed by file name).
    """
    runs_dir = Path(runs_dir)
    out = Path(out_dir) if out_dir is not None else runs_dir / "report"
    a = analyse(runs_dir, n_boot=n_boot, seeds=seeds)
    written, fig_notes = [], []
    if figures:
        from . import figures as figs

        written = figs.write_figures(runs_dir, out / "figures", notes=fig_notes, body_schema_maps=a["figure6"])
    fig_info = {"written": [str(p.relative_to(out)) for p in written], "notes": fig_notes}
    header = (f"Generated by nfwm {__version__} (nfwm.analysis.report) from {runs_dir}\n"
              f"SciPy {stats.scipy_version()}; missing numbers are written as \\textbf{{??}}")
    paths = {"results": out / "results.json", "macros": out / "results_macros.tex", "report": out / "report.md"}
    doc = {k: a[k] for k in ("results", "beyond_paper", "findings", "per_seed", "body_schema_seeds", "runs", "missing")}
    doc.update(scipy_version=stats.scipy_version(), numpy_version=np.__version__, nfwm_version=__version__,
               runs_dir=str(runs_dir), figures=fig_info)
    atomic_write_json(paths["results"], jsonable(doc))
    atomic_write_text(paths["macros"], macros.render_results(a["results"], header))
    atomic_write_text(paths["report"], render_markdown(a, runs_dir, fig_info))
    return {**paths, **{p.name: p for p in written}}


# --------------------------------------------------------------------------- command line


def add_arguments(parser) -> None:
    """The arguments of `nfwm report`."""
    parser.add_argument("runs_dir", help="root of the run directories (runs/<experiment>/<world>/<model>/seed<k>)")
    parser.add_argument("--out", default=None, help="output directory (default: RUNS_DIR/report)")
    parser.add_argument("--seeds", type=int, default=None,
                        help="seeds 0..N-1 are expected in every group (default: every seed found)")
    parser.add_argument("--no-figures", action="store_true", help="write the numbers only")
    parser.add_argument("--n-boot", type=int, default=N_BOOT, help="bootstrap resamples for the CIs")


def main(args) -> int:
    """`nfwm report`: write the report, print where it went and what is missing."""
    if args.n_boot < 1:
        raise NfwmError(f"--n-boot must be >= 1, got {args.n_boot}")
    seeds = list(range(args.seeds)) if args.seeds is not None else None
    paths = write_report(args.runs_dir, args.out, figures=not args.no_figures, n_boot=args.n_boot, seeds=seeds)
    doc = read_json(paths["results"])
    for key in ("report", "macros", "results"):
        print(f"wrote {paths[key]}")
    print(f"figures: {len(doc['figures']['written'])} files ({len(doc['figures']['notes'])} notes in report.md)")
    for f in doc["findings"]:
        print(f"  [{f['status']}] {f['claim']}")
    n_missing = len(doc["missing"]["macros"])
    print(f"{n_missing} of {len(MACRO_SPECS)} macros missing; {len(doc['missing']['runs'])} runs not finished"
          + (f" (see {paths['report']})" if n_missing else ""))
    return 0
