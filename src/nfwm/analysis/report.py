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
        crowding_macros.tex the crowding experiment's macros (analysis.crowding.macro_values), beyond
                            the paper's and in their own file; results.json "crowding", a section of
                            report.md (only where crowding runs are finished)

The runs are found and read by analysis.runs, each experiment is analysed by
analysis.experiments (Experiment 3 by analysis.body_schema), report.md is laid out by
analysis.tables; this module puts them together, judges the paper's findings and writes.

A run counts when its metrics.json exists (written last by every experiment). Nothing is
ever filled in: a number whose runs are missing stays missing everywhere, and the
"Missing" section of report.md says which runs would supply it.

Command line: `nfwm report RUNS_DIR [--out DIR]` (add_arguments / main).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .. import __version__
from ..io import NfwmError, atomic_write_json, atomic_write_text
from . import crowding, experiments, macros, stats

# The names marked F401 lived here before the analysis was split up: still importable from here.
from .experiments import BOOT_SEED, EXPECTED, N_BOOT, compare, describe, finite, ratio, training_precisions  # noqa: F401
from .macros import MACRO_SPECS, MOTOR_CHANNELS
from .runs import LABELS, Run, find_runs, finished_runs, load_finished, lookup, per_seed, read_json  # noqa: F401
from .tables import num, plain, render_markdown

HIGH_TRANSFER = 0.8
"""A transfer efficiency at or above this is "high" (the paper: 91.6% for the neural field, 51.7% for the VAE-LSTM)."""
SIGNIFICANCE = 0.05


# --------------------------------------------------------------------------- the analysis


def analyse(runs_dir: str | Path, n_boot: int = N_BOOT, seeds: list[int] | None = None) -> dict:
    """Everything the report shows, from the finished runs of runs_dir (nothing is written).

    seeds: the seeds every expected group should have (default: every seed found in any run
    directory, finished or not). Returns {"results", "beyond_paper", "per_seed", "findings", "spatial",
    "runs", "missing", "body_schema_seeds", "figure6"}.
    """
    runs_dir = Path(runs_dir)
    if not runs_dir.is_dir():
        raise NfwmError(f"runs directory {runs_dir} does not exist")
    runs = find_runs(runs_dir)
    metrics_by, dirs_by, notes = load_finished(runs)
    values: dict[str, dict[int, float]] = {}  # "prediction/ballistic/neural_field" -> {seed: value}
    beyond: dict = {
        "bootstrap": {"n_boot": n_boot, "seed": BOOT_SEED, "level": 0.95},
        "training_precision": training_precisions(metrics_by),
    }
    res, by_world = experiments.prediction(metrics_by, n_boot, values)
    beyond.update(by_world)
    res["failure"], beyond["failure"] = experiments.failure(metrics_by, dirs_by, notes)
    res["catching"], beyond["catching"] = experiments.catching(metrics_by, n_boot, values, notes)
    res["body_schema"], beyond["body_schema"], bs = experiments.body_schema(runs_dir, metrics_by, n_boot, values, notes)
    res["n_seeds"] = experiments.n_seeds(metrics_by, notes)
    missing_runs = experiments.missing_runs(runs, metrics_by, seeds)

    results = paper_results(res)
    findings = judge(results, bs)
    return {
        "results": results,
        "beyond_paper": beyond,
        "findings": findings,
        "spatial": judge_spatial(beyond),
        "per_seed": {k: {str(s): v for s, v in by.items()} for k, by in values.items()},
        "body_schema_seeds": {str(s): {k: v for k, v in d.items()} for s, d in bs["seeds"].items()},
        "runs": [
            {
                "experiment": r.experiment,
                "world": r.world,
                "model": r.model,
                "seed": r.seed,
                "path": str(r.path.relative_to(runs_dir)),
                "finished": r.finished,
            }
            for r in runs
        ],
        "missing": {
            "runs": missing_runs,
            "notes": notes,
            "macros": [n for n, v in macros.values_from_results(results).items() if macros.is_missing(v)],
        },
        "figure6": bs["figure"],
    }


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

    def add(claim, paper, ours, ok: bool | None, note=""):
        out.append(
            {
                "claim": claim,
                "paper": paper,
                "ours": ours,
                "note": note,
                "status": "not measured" if ok is None else ("reproduced" if ok else "not reproduced"),
            }
        )

    nf, vae = get("ballistic.neural_field.pred_loss.median"), get("ballistic.vae_lstm.pred_loss.median")
    p = get("ballistic.nf_vs_vae.p")
    add(
        "Ballistic: the neural field's prediction loss is lower than the VAE-LSTM's (medians over seeds)",
        "{} vs {}, {}".format(
            *pp("ballisticNFPredLossMedianSci", "ballisticVAEPredLossMedianSci", "ballisticTestPFormatted")
        ),
        f"{num(nf, 'sci')} vs {num(vae, 'sci')}, {num(p, 'p')}",
        None if not (finite(nf) and finite(vae)) else nf < vae,
    )

    nf_t, vae_t = get("failure.neural_field.teleport_rate_sequence"), get("failure.vae_lstm.teleport_rate_sequence")
    add(
        "Ballistic: the neural field never teleports (jumps > 3 px) and the VAE-LSTM does (sequence rates)",
        "{} vs {}".format(*pp("failureNFSeqTeleportRate", "failureVAESeqTeleportRate")),
        f"{num(nf_t, 'percent')} vs {num(vae_t, 'percent')}",
        None if not (finite(nf_t) and finite(vae_t)) else (nf_t == 0 and vae_t > 0),
        f"max displacement {num(get('failure.neural_field.max'), 'displacement')} vs "
        f"{num(get('failure.vae_lstm.max'), 'displacement')} px",
    )

    nf_c, vae_c = get("catching.neural_field.catch_rate.median"), get("catching.vae_lstm.catch_rate.median")
    add(
        "Catching: the neural field's policy catches more balls than the VAE-LSTM's (median real catch rate)",
        "{} vs {}, {}".format(*pp("dpmcNFCatchMedian", "dpmcVAECatchMedian", "dpmcNFvsVAETestPFormatted")),
        f"{num(nf_c, 'percent')} vs {num(vae_c, 'percent')}, {num(get('catching.nf_vs_vae.p'), 'p')}",
        None if not (finite(nf_c) and finite(vae_c)) else nf_c > vae_c,
    )

    te = get("catching.neural_field.transfer_efficiency")
    add(
        f"Catching: the neural field's transfer efficiency is high (>= {HIGH_TRANSFER:.0%} of the physics baseline)",
        pp("dpmcNFTransferEfficiency")[0],
        num(te, "percent"),
        None if not finite(te) else te >= HIGH_TRANSFER,
        f"physics baseline median {num(get('catching.physics.catch_rate.median'), 'percent')}",
    )

    add(*body_schema_finding(get, pp, bs.get("n_seeds", 0)))
    return out


SPATIAL_MODEL = "conv_lstm"
"""The spatially structured baseline the paper's closing claim is tested with."""


def judge_spatial(beyond: dict) -> list[dict]:
    """The paper's closing prediction, beyond its own runs: does a spatially structured model (the
    ConvLSTM) share each benefit the field has over the VAE-LSTM? One row per benefit: the field's,
    the ConvLSTM's and the VAE-LSTM's value; status "shared", "not shared" or "not measured"."""
    get = lambda key: lookup(beyond, key)  # noqa: E731
    out = []

    def add(benefit, key, fmt, better):
        v = {m: get(key.format(m=m)) for m in ("neural_field", SPATIAL_MODEL, "vae_lstm")}
        measured = all(finite(x) for x in v.values())
        status = (
            "not measured" if not measured else ("shared" if better(v[SPATIAL_MODEL], v["vae_lstm"]) else "not shared")
        )
        out.append(
            {
                "benefit": benefit,
                "ours": " / ".join(num(v[m], fmt) for m in v),
                "status": status,
                "field_has_it": bool(measured and better(v["neural_field"], v["vae_lstm"])),
            }
        )

    for world in experiments.PREDICTION_WORLDS:
        add(
            f"{world.capitalize()}: a lower blind prediction loss than the VAE-LSTM (median)",
            f"{world}.models.{{m}}.median",
            "sci",
            lambda a, b: a < b,
        )
    add(
        "Ballistic: never teleports (> 3 px) where the VAE-LSTM does (sequence rate)",
        "failure.ballistic.{m}.teleport_rate_sequence",
        "percent",
        lambda a, b: a == 0 and b > 0,
    )
    add(
        "Catching: a higher real catch rate than the VAE-LSTM's policy (median)",
        "catching.models.{m}.median",
        "percent",
        lambda a, b: a > b,
    )
    return out


def body_schema_finding(get, pp, n: int) -> tuple:
    """judge's (claim, paper, ours, ok, note) of the body schema: R channels selective, C channels not."""
    med = {ch: get(f"body_schema.{ch}.selectivity.median") for ch in MOTOR_CHANNELS}
    pv = {ch: get(f"body_schema.{ch}.vs_one.p") for ch in MOTOR_CHANNELS}
    r_ch, c_ch = ("shoulder_R", "elbow_R"), ("shoulder_C", "elbow_C")
    measured = all(finite(med[c]) for c in MOTOR_CHANNELS)
    ok = measured and all(med[r] > 1 for r in r_ch) and min(med[r] for r in r_ch) > max(med[c] for c in c_ch)
    sig = (
        measured
        and all(finite(pv[c]) for c in MOTOR_CHANNELS)
        and all(pv[r] < SIGNIFICANCE for r in r_ch)
        and all(pv[c] >= SIGNIFICANCE for c in c_ch)
    )
    floor = (
        f"; with {n} seed{'s' if n != 1 else ''} the exact one-sided Wilcoxon p cannot go below {0.5**n:.3g}"
        if 0 < n < 6
        else ""
    )
    paper = [
        pp(*(f"bodySchema{c}SelectivityMedian" for c in names), *(f"bodySchema{c}TestPFormatted" for c in names))
        for names in (("ShoulderR", "ElbowR"), ("ShoulderC", "ElbowC"))
    ]

    def ours(chs) -> str:
        return ", ".join(num(med[c], "selectivity") for c in chs) + " (" + ", ".join(num(pv[c], "p") for c in chs) + ")"

    return (
        "Body schema: the reciprocal (R) channels are arm-selective (median > 1, above both C channels), "
        "the C channels not",
        "R {}, {} ({}, {}); C {}, {} ({}, {})".format(*paper[0], *paper[1]),
        f"R {ours(r_ch)}; C {ours(c_ch)}",
        ok if measured else None,
        f"the paper's significance pattern (R p < {SIGNIFICANCE}, C p >= {SIGNIFICANCE}) "
        f"{'holds' if sig else 'does not hold'}{floor}"
        if measured
        else "",
    )


# --------------------------------------------------------------------------- writing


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


def write_report(
    runs_dir: str | Path,
    out_dir: str | Path | None = None,
    *,
    figures: bool = True,
    n_boot: int = N_BOOT,
    seeds: list[int] | None = None,
) -> dict[str, Path]:
    """Analyse every finished run of runs_dir and write the report (default out_dir: runs_dir/report).

    Returns {"results": results.json, "macros": results_macros.tex, "report": report.md} plus
    one entry per figure file written (keyed by file name).
    """
    runs_dir = Path(runs_dir)
    out = Path(out_dir) if out_dir is not None else runs_dir / "report"
    a = analyse(runs_dir, n_boot=n_boot, seeds=seeds)
    crowd = crowding.analyse(runs_dir, a["missing"]["notes"])
    written, fig_notes = [], []
    if figures:
        from . import figures as figs  # here, so that matplotlib loads only when figures are drawn

        written = figs.write_figures(
            runs_dir, out / "figures", notes=fig_notes, body_schema_maps=a["figure6"], n_boot=n_boot, crowding=crowd
        )
    fig_info = {"written": [str(p.relative_to(out)) for p in written], "notes": fig_notes}
    header = (
        f"Generated by nfwm {__version__} (nfwm.analysis.report) from {runs_dir}\n"
        f"SciPy {stats.scipy_version()}; missing numbers are written as \\textbf{{??}}"
    )
    paths = {"results": out / "results.json", "macros": out / "results_macros.tex", "report": out / "report.md"}
    doc = {
        k: a[k]
        for k in ("results", "beyond_paper", "findings", "spatial", "per_seed", "body_schema_seeds", "runs", "missing")
    }
    doc.update(
        scipy_version=stats.scipy_version(),
        numpy_version=np.__version__,
        nfwm_version=__version__,
        runs_dir=str(runs_dir),
        figures=fig_info,
    )
    if crowd is not None:
        doc["crowding"] = crowd
        paths["crowding_macros"] = out / "crowding_macros.tex"
        atomic_write_text(paths["crowding_macros"], macros.render_own_macros(crowding.macro_values(crowd), header))
    atomic_write_json(paths["results"], jsonable(doc))
    atomic_write_text(paths["macros"], macros.render_results(a["results"], header))
    atomic_write_text(paths["report"], render_markdown(a, runs_dir, fig_info) + "\n".join(crowding.markdown(crowd)))
    return {**paths, **{p.name: p for p in written}}


# --------------------------------------------------------------------------- command line


def add_arguments(parser) -> None:
    """The arguments of `nfwm report` (defined in nfwm.cli_args, which imports no SciPy)."""
    from ..cli_args import add_report_arguments

    add_report_arguments(parser)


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
    if "crowding" in doc:
        print(f"  {doc['crowding']['line']}")
    n_missing = len(doc["missing"]["macros"])
    print(
        f"{n_missing} of {len(MACRO_SPECS)} macros missing; {len(doc['missing']['runs'])} runs not finished"
        + (f" (see {paths['report']})" if n_missing else "")
    )
    return 0
