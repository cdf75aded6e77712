"""report.md: the report's analysis as markdown text, one function per section.

render_markdown(a, runs_dir, figures)   the whole file from `report.analyse`'s dict
num, plain, g, pct, with_ci             numbers as the report prints them ('missing', 'n/a' for gaps)
"""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path

import numpy as np

from .. import __version__
from . import macros, stats
from .experiments import BOOT_SEED, CATCH_RATE_CORRELATES, DIAGNOSTICS, PREDICTION_WORLDS, finite
from .macros import MACRO_SPECS, MOTOR_CHANNELS
from .runs import LABELS

# --------------------------------------------------------------------------- numbers as text


def num(value, fmt: str) -> str:
    """A number in a macro format as plain text (for markdown), or 'missing'."""
    text = macros.format_value(fmt, value)
    return "missing" if text is None else plain(text)


def plain(tex: str) -> str:
    """A macro value as markdown text: 81.5\\% -> 81.5%, 9.33 \\times 10^{-4} -> 9.33e-4."""
    text = tex.replace(r"\%", "%").replace(macros.MISSING, "**missing**")
    return re.sub(r"\s*\\times\s*10\^\{(-?\d+)\}", r"e\1", text)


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
    """A fraction as a percentage with 1 decimal, or n/a."""
    return f"{100 * x:.1f}%" if finite(x) else "n/a"


def label(model: str) -> str:
    """The model's name in tables (its key where it has none)."""
    return LABELS.get(model, model)


def comparison_row(name: str, c: dict, f: Callable[[float], str]) -> str:
    """One table row of a `experiments.compare` result keyed "<a>_vs_<b>", differences printed with f."""
    a, b = name.split("_vs_")
    return (
        f"| {label(a)} vs {label(b)} (n = {c['n'][0]}, {c['n'][1]}) | "
        f"{with_ci(c['probability_of_improvement'], c['poi_ci'], g)} | "
        f"{with_ci(c['median_difference'], c['median_difference_ci'], f)} | {g(c['U'])} | {g(c['p'])} |"
    )


def comparison_table(comparisons: dict, f: Callable[[float], str], better: str) -> list[str]:
    """The comparisons' table, its heading saying which way is better."""
    return [
        "",
        f"| comparison ({better}) | P(improvement) [95% CI] | median difference [95% CI] | U | p |",
        "|---|---|---|---|---|",
    ] + [comparison_row(name, c, f) for name, c in comparisons.items()]


# --------------------------------------------------------------------------- sections


def head(a: dict, runs_dir: Path) -> list[str]:
    """The title, the runs directory, the versions, the bootstrap and the training arithmetic."""
    beyond = a["beyond_paper"]
    n_done = sum(r["finished"] for r in a["runs"])
    precision = ", ".join(f"{p} {n}" for p, n in beyond["training_precision"].items()) or "not recorded in the runs"
    return [
        "# Reproduction report",
        "",
        f"Runs directory: `{runs_dir}`. Finished runs: {n_done} of {len(a['runs'])} run directories. "
        f"SciPy {stats.scipy_version()}, numpy {np.__version__}, nfwm {__version__}.",
        f"Bootstraps: {beyond['bootstrap']['n_boot']} resamples, seed {BOOT_SEED}, percentile 95% intervals.",
        "Training arithmetic (train.precision, stages trained): " + precision + ".",
        "",
    ]


def findings(found: list[dict]) -> list[str]:
    """One row per finding of the paper with its verdict."""
    L = [
        "## Findings of the paper",
        "",
        "Each finding is judged on the direction of the paper's claim with our runs; significance is shown beside it.",
        "",
        "| finding | paper | ours | verdict |",
        "|---|---|---|---|",
    ]
    for f in found:
        note = f" ({f['note']})" if f["note"] else ""
        L.append(f"| {f['claim']} | {f['paper']} | {f['ours']}{note} | **{f['status']}** |")
    return L + [""]


def spatial(found: list[dict]) -> list[str]:
    """The paper's closing prediction, tested with the ConvLSTM: one row per benefit of the field."""
    if not found or all(f["status"] == "not measured" for f in found):
        return []
    L = [
        "## Do spatially structured models share the field's benefits? (the ConvLSTM)",
        "",
        "The paper predicts that models with the field's spatial structure share its benefits over the VAE-LSTM. "
        "Each benefit is judged by the ConvLSTM against the VAE-LSTM, as the field's is; never in the paper's "
        "macros.",
        "",
        "| benefit | neural field / ConvLSTM / VAE-LSTM | the field has it | the ConvLSTM |",
        "|---|---|---|---|",
    ]
    for f in found:
        L.append(f"| {f['benefit']} | {f['ours']} | {'yes' if f['field_has_it'] else 'no'} | **{f['status']}** |")
    return L + [""]


def missing(gaps: dict, figures: dict) -> list[str]:
    """The runs not finished, the notes on the runs found, the macros left as gaps, the figure notes."""
    L = ["## Missing", ""]
    if not (gaps["runs"] or gaps["notes"] or gaps["macros"] or figures["notes"]):
        L += ["Nothing: every run the paper's numbers need is finished.", ""]
    if gaps["runs"]:
        L += ["Runs that are not finished (their numbers are left missing, never filled in):", ""]
        L += [f"- `{m}`" for m in gaps["runs"]] + [""]
    if gaps["notes"]:
        L += ["Notes on the runs found (unreadable files, inconsistent groups):", ""]
        L += [f"- {m}" for m in gaps["notes"]] + [""]
    if gaps["macros"]:
        count, names = f"{len(gaps['macros'])} of {len(MACRO_SPECS)}", ", ".join(f"`{m}`" for m in gaps["macros"])
        L += [f"Macros written as `\\textbf{{??}}` in results_macros.tex ({count}): " + names, ""]
    if figures["notes"]:
        L += ["Figure notes (figures skipped, models absent from a figure):", ""] + [f"- {s}" for s in figures["notes"]]
        L += [""]
    return L


def paper_numbers(results: dict) -> list[str]:
    """Every macro of the paper, the paper's value beside ours, by section."""
    paper = macros.paper_macros()
    L = [
        "## The paper's numbers beside ours",
        "",
        "Every macro of the paper's results_macros.tex; ours as written to results_macros.tex.",
        "",
    ]
    values = macros.values_from_results(results)
    for title, names in macros.SECTIONS:
        L += [f"### {title}", "", "| macro | what | paper | ours |", "|---|---|---|---|"]
        for name in names:
            spec = MACRO_SPECS[name]
            ours = macros.format_value(spec.fmt, values[name])
            L.append(
                f"| `{name}` | {spec.description} | {plain(paper[name])} | "
                f"{'**missing**' if ours is None else plain(ours)} |"
            )
        L.append("")
    return L


def prediction(beyond: dict) -> list[str]:
    """Experiment 1 beyond the paper: each world's losses and comparisons, then the failure modes."""
    L = []
    for world in PREDICTION_WORLDS:
        L += [
            f"### {world.capitalize()}: blind prediction MSE",
            "",
            "| model | n | median [95% CI] | IQM | mean | empty-frame MSE | last-observed MSE | "
            "beats both references |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for model, d in beyond[world]["models"].items():
            b, n = d["beats_references"]
            L.append(
                f"| {label(model)} | {d['n']} | {with_ci(d['median'], d['median_ci'], g)} | "
                f"{g(d['iqm'])} | {g(d['mean'])} | {g(d['references']['empty_frame'])} | "
                f"{g(d['references']['last_observed'])} | {b} of {n} runs |"
            )
        L += comparison_table(beyond[world]["comparisons"], g, "lower loss is better") + [""]
        if beyond[world].get("vae_reconstruction"):
            L += [
                "VAE reconstructions of the held-out frames (ratio = reconstruction MSE / empty-frame MSE; "
                "sharp at most 0.1):",
                "",
                "| model | n | ratio median | ratio IQR | reconstruction MSE | empty-frame MSE | VAE steps per seed "
                "| sharp on the validation frames |",
                "|---|---|---|---|---|---|---|---|",
            ]
            for model, r in beyond[world]["vae_reconstruction"].items():
                steps = ", ".join(f"{int(v):,}" for v in r.get("vae_steps", {}).values()) or "-"
                sharp = r.get("sharp_on_validation", {})
                sharp_text = f"{sum(sharp.values())} of {len(sharp)} seeds" if sharp else "not checked"
                L.append(
                    f"| {label(model)} | {r['n']} | {g(r['median'])} | {g(r['iqr_low'])}-{g(r['iqr_high'])} | "
                    f"{g(r['mse'])} | {g(r['empty_frame_mse'])} | {steps} | {sharp_text} |"
                )
            L.append("")
    L += [
        "### Failure modes: centroid displacement per blind step (pooled over seeds and sequences)",
        "",
        "| world | model | mean | median | p95 | max | teleport rate (steps) | teleport rate (sequences) | "
        "sequences | steps excluded (empty frames) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for world, by in beyond["failure"].items():
        for model, fm in by.items():
            L.append(
                f"| {world} | {label(model)} | {g(fm['mean'])} | {g(fm['median'])} | {g(fm['p95'])} | "
                f"{g(fm['max'])} | {pct(fm['teleport_rate_frame'])} | {pct(fm['teleport_rate_sequence'])} | "
                f"{fm['n_sequences']} | {fm['n_excluded_steps']} |"
            )
    return L


def catching(beyond: dict) -> list[str]:
    """Experiment 2 beyond the paper: catch rates with transfer, comparisons, world models, diagnostics."""
    c = beyond["catching"]
    L = [
        "",
        "### Catching: real catch rate",
        "",
        "| model | n | median [95% CI] | IQM | mean | transfer efficiency [95% CI] |",
        "|---|---|---|---|---|---|",
    ]
    for model, d in c["models"].items():
        te = with_ci(d["transfer_efficiency"], d["transfer_efficiency_ci"], pct) if "transfer_efficiency" in d else ""
        L.append(
            f"| {label(model)} | {d['n']} | {with_ci(d['median'], d['median_ci'], pct)} | "
            f"{pct(d['iqm'])} | {pct(d['mean'])} | {te} |"
        )
    L += comparison_table(c["comparisons"], pct, "higher rate is better")
    L += [
        "",
        "### Catching: the arm world models' held-out blind MSE",
        "",
        "| model | n | median [95% CI] | IQM | empty-frame MSE | last-observed MSE |",
        "|---|---|---|---|---|---|",
    ]
    for model, d in c["world_models"].items():
        L.append(
            f"| {label(model)} | {d['n']} | {with_ci(d['median'], d['median_ci'], g)} | {g(d['iqm'])} | "
            f"{g(d['references']['empty_frame'])} | {g(d['references']['last_observed'])} |"
        )
    L += [
        "",
        "### Catching: standing diagnostics (per seed; docs/catching.md)",
        "",
        "| model | seed | " + " | ".join(name for name, _ in DIAGNOSTICS) + " |",
        "|---|---|" + "---|" * len(DIAGNOSTICS),
    ]
    for model, cols in c.get("diagnostics", {}).items():
        seeds = sorted({seed for by in cols.values() for seed in by})
        for seed in seeds:
            cells = [g(cols[name].get(seed), 3) if seed in cols[name] else "-" for name, _ in DIAGNOSTICS]
            L.append(f"| {label(model)} | {seed} | " + " | ".join(cells) + " |")
    corr = c.get("diagnostic_correlations", {})
    if corr:
        L += [
            "",
            "### Catching: what the real catch rate tracks over seeds (Spearman rho, two-sided p, seeds)",
            "",
            "| model | " + " | ".join(CATCH_RATE_CORRELATES) + " |",
            "|---|" + "---|" * len(CATCH_RATE_CORRELATES),
        ]
        for model, row in corr.items():
            cells = [
                f"{g(row[name]['rho'], 2)}, p = {g(row[name]['p'], 2)} ({row[name]['n']})" if name in row else "-"
                for name in CATCH_RATE_CORRELATES
            ]
            L.append(f"| {label(model)} | " + " | ".join(cells) + " |")
    return L


def body_schema(beyond: dict) -> list[str]:
    """Experiment 3 beyond the paper: each channel's selectivity over seeds."""
    bsb = beyond["body_schema"]
    L = [
        "",
        f"### Body schema: selectivity per seed (steps: {bsb['steps']})",
        "",
        "| channel | n | median [95% CI] | IQM | mean | Wilcoxon W+ | one-sided p |",
        "|---|---|---|---|---|---|---|",
    ]
    for ch in ("overall",) + MOTOR_CHANNELS:
        d = bsb[ch]
        L.append(
            f"| {ch} | {d['n']} | {with_ci(d['median'], d['median_ci'], g)} | {g(d['iqm'])} | {g(d['mean'])} | "
            f"{g(d['vs_one']['W'])} | {g(d['vs_one']['p'])} |"
        )
    return L + [""]


def per_seed_values(by_group: dict) -> list[str]:
    """Every group's value of every seed (nothing without any)."""
    if not by_group:
        return []
    L = ["### Per-seed values", "", "| group | values by seed |", "|---|---|"]
    for key, by in by_group.items():
        if by:
            L.append(f"| `{key}` | " + ", ".join(f"{s}: {g(v, 4)}" for s, v in by.items()) + " |")
    return L + [""]


BEYOND_INTRO = (
    "Interquartile mean (IQM), bootstrap 95% CI of the median, and for comparisons the probability of "
    "improvement P(a better than b) = U / (n1 n2) and the difference of medians, each with a stratified "
    "bootstrap CI (each group resampled within itself)."
)


def render_markdown(a: dict, runs_dir: Path, figures: dict) -> str:
    """report.md from analyse()'s dict and the figures written / skipped."""
    beyond = a["beyond_paper"]
    L = head(a, runs_dir) + findings(a["findings"]) + spatial(a.get("spatial", [])) + missing(a["missing"], figures)
    L += paper_numbers(a["results"])
    L += ["## Beyond the paper", "", BEYOND_INTRO, ""]
    L += prediction(beyond) + catching(beyond) + body_schema(beyond) + per_seed_values(a["per_seed"])
    L += ["## Figures", ""]
    L += [f"- `{p}`" for p in figures["written"]] or ["None written."]
    L.append("")
    return "\n".join(L)
