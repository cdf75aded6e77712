"""results_macros.tex: the paper's macro names, its number formats (`nfwm.analysis.formats`), a writer for our own
values.

The paper's LaTeX reads every number from `results_macros.tex` through
\\newcommand macros. `render_macros` writes that file with exactly the paper's
macro names, in its section order and comment layout, so the paper's sources
compile unchanged against a reproduction. The paper's own file ships beside this
module (paper_macros.tex) and `paper_macros` reads it.

    MACRO_SPECS[name] = MacroSpec(name, fmt, key, description, section)
        fmt   which formatter writes the value (FORMATTERS[fmt])
        key   where the number lives in a results dict, dotted: "ballistic.neural_field.pred_loss.median"
    render_macros({name: number or None})   the file text; a missing value is a visible \\textbf{??}
    render_results(results)                 the same from a nested results dict, through the keys
    paper_values()                          the paper's own numbers by key (most precise macro of each)

Several macros print one number in two ways (a median as 0.000933 and as
9.33 \\times 10^{-4}; a p-value as 0.0028 and as p = 0.003): they share a key.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources

from .formats import (  # noqa: F401 (re-exported: the formatters keep their macros.* names)
    FORMATTERS,
    fixed,
    format_2dp,
    format_count,
    format_loss,
    format_p,
    format_p_value,
    format_percent,
    format_rate,
    format_ratio,
    format_sci,
    format_u,
    format_value,
    format_w,
    is_missing,
)
from .runs import lookup

MISSING = r"\textbf{??}"
"""What a macro holds when its value was not measured: visible in the PDF, never a number."""

MOTOR_CHANNELS = ("shoulder_C", "shoulder_R", "elbow_C", "elbow_R")
"""The arm's motor commands in the order of the first four field channels; keys of the body-schema results."""


# --------------------------------------------------------------------------- the paper's macros


@dataclass(frozen=True)
class MacroSpec:
    name: str
    """The macro's name without the backslash, exactly as in the paper."""
    fmt: str
    """Key into FORMATTERS."""
    key: str
    """Dotted path of the number in a results dict."""
    description: str
    """What the number is."""
    section: str
    """The comment heading the macro sits under in results_macros.tex."""


STAT_SUFFIXES = (("Median", "median"), ("Mean", "mean"), ("Std", "std"), ("IQRLow", "iqr_low"), ("IQRHigh", "iqr_high"))
STAT_WORDS = {
    "median": "median",
    "mean": "mean",
    "std": "std (ddof=0)",
    "iqr_low": "25th percentile",
    "iqr_high": "75th percentile",
}
MODELS = {
    "NF": ("neural_field", "neural field"),
    "VAE": ("vae_lstm", "VAE-LSTM"),
    "Physics": ("physics", "physics baseline"),
}


Row = tuple[str, str, str, str]
"""One macro of the paper's file: (name, fmt, key, description)."""


def stat_rows(name: str, base: str, what: str, stats) -> list[Row]:
    """(name + suffix, fmt, base.stat, "what, words") for each (suffix, fmt, stat, words) of `stats`."""
    return [(f"{name}{suffix}", fmt, f"{base}.{stat}", f"{what}, {words}") for suffix, fmt, stat, words in stats]


def summary_stats(fmt: str, suffixes=STAT_SUFFIXES) -> list[tuple[str, str, str, str]]:
    """stat_rows' stats of a summary over seeds: median, mean, std, IQR bounds, each in one format."""
    return [(suffix, fmt, stat, STAT_WORDS[stat]) for suffix, stat in suffixes]


def p_rows(name: str, key: str, scope: str, words: str = "its two-sided p") -> list[Row]:
    """The raw p-value (name + "P") and the p as written in the text (name + "PFormatted"), both at key."""
    return [
        (f"{name}P", "p_value", key, f"{scope}: {words}"),
        (f"{name}PFormatted", "p", key, f"{scope}: its p as written in the text"),
    ]


CATCH_STATS = (
    ("Median", "percent", "median", "median"),
    ("MedianRaw", "rate", "median", "median (raw fraction)"),
    ("IQRLow", "percent", "iqr_low", "25th percentile"),
    ("IQRHigh", "percent", "iqr_high", "75th percentile"),
    ("Mean", "percent", "mean", "mean"),
    ("Std", "percent", "std", "std (ddof=0)"),
)
"""stat_rows' stats of a catch rate: its summary in percent, the median also as a raw fraction."""
DISPLACEMENT_STATS = (
    ("MeanDisp", "displacement", "mean", "mean"),
    ("MedianDisp", "displacement", "median", "median"),
    ("MaxDisp", "displacement", "max", "max"),
    ("PNinetyFiveDisp", "displacement", "p95", "95th percentile"),
)
"""stat_rows' stats of the centroid displacement per blind step."""


def prediction_rows(task: str) -> list[Row]:
    """Experiment 1 on one task: each model's loss over seeds, the Mann-Whitney test."""
    rows = []
    for tag in ("NF", "VAE"):
        model, label = MODELS[tag]
        rows += stat_rows(
            f"{task}{tag}PredLoss",
            f"{task}.{model}.pred_loss",
            f"{task}: {label} blind prediction MSE over seeds",
            summary_stats("loss"),
        )
        rows.append(
            (
                f"{task}{tag}PredLossMedianSci",
                "sci",
                f"{task}.{model}.pred_loss.median",
                f"{task}: {label} blind prediction MSE over seeds, median (scientific)",
            )
        )
    rows.append(
        (f"{task}TestU", "U", f"{task}.nf_vs_vae.U", f"{task}: Mann-Whitney U of neural field vs VAE-LSTM losses")
    )
    return rows + p_rows(f"{task}Test", f"{task}.nf_vs_vae.p", task)


def catching_rows() -> list[Row]:
    """Experiment 2: each model's real catch rate over seeds, the neural field's two Mann-Whitney tests."""
    rows = []
    for tag in ("NF", "VAE", "Physics"):
        model, label = MODELS[tag]
        rows += stat_rows(
            f"dpmc{tag}Catch",
            f"catching.{model}.catch_rate",
            f"catching: {label} real-physics catch rate over seeds",
            CATCH_STATS,
        )
    for other, key, label in (("VAE", "nf_vs_vae", "VAE-LSTM"), ("Physics", "nf_vs_physics", "physics baseline")):
        rows.append(
            (
                f"dpmcNFvs{other}TestU",
                "U",
                f"catching.{key}.U",
                f"catching: Mann-Whitney U of neural field vs {label} catch rates",
            )
        )
        rows += p_rows(f"dpmcNFvs{other}Test", f"catching.{key}.p", "catching")
    return rows


def camel(channel: str) -> str:
    """A motor channel's name in a macro: shoulder_C -> ShoulderC."""
    return "".join(part.capitalize() if part.islower() else part for part in channel.split("_"))


def body_schema_rows() -> list[Row]:
    """Experiment 3: overall and per-channel selectivity over seeds, the Wilcoxon tests, the loss correlation."""
    rows = stat_rows(
        "bodySchemaSelectivity",
        "body_schema.selectivity",
        "body schema: overall selectivity per seed (mean of the 4 motor channels)",
        summary_stats("selectivity"),
    )
    rows += [
        ("bodySchemaNumSeeds", "count", "body_schema.selectivity.n", "body schema: number of seeds"),
        ("bodySchemaTestW", "W", "body_schema.vs_one.W", "body schema: Wilcoxon W+ of overall selectivity - 1"),
    ]
    rows += p_rows("bodySchemaTest", "body_schema.vs_one.p", "body schema", "its one-sided (greater) exact p")
    for channel in MOTOR_CHANNELS:
        rows += stat_rows(
            f"bodySchema{camel(channel)}Selectivity",
            f"body_schema.{channel}.selectivity",
            f"body schema: {channel} channel selectivity over seeds",
            summary_stats("selectivity", STAT_SUFFIXES[:3]),
        )
    for channel in MOTOR_CHANNELS:
        rows += p_rows(
            f"bodySchema{camel(channel)}Test",
            f"body_schema.{channel}.vs_one.p",
            "body schema",
            f"one-sided exact Wilcoxon p of {channel} selectivity > 1",
        )
    rows.append(
        (
            "bodySchemaLossCorrelationRho",
            "rho",
            "body_schema.loss_correlation.rho",
            "body schema: Spearman rho of world-model loss vs overall selectivity over seeds",
        )
    )
    return rows + p_rows("bodySchemaLossCorrelation", "body_schema.loss_correlation.p", "body schema")


def failure_rows() -> list[Row]:
    """Experiment 1's failure modes: each model's displacement per blind step, teleport rates, the test."""
    rows = []
    for tag in ("NF", "VAE"):
        model, label = MODELS[tag]
        rows += stat_rows(
            f"failure{tag}",
            f"failure.{model}",
            f"failure: {label} centroid displacement per blind step, pixels, pooled over seeds and sequences",
            DISPLACEMENT_STATS,
        )
        rows += [
            (
                f"failure{tag}TeleportRate",
                "percent",
                f"failure.{model}.teleport_rate_frame",
                f"failure: {label} fraction of blind steps over the threshold",
            ),
            (
                f"failure{tag}SeqTeleportRate",
                "percent",
                f"failure.{model}.teleport_rate_sequence",
                f"failure: {label} fraction of sequences with any step over the threshold",
            ),
        ]
    rows += [
        (
            "failureMaxDispRatio",
            "ratio",
            "failure.max_ratio",
            "failure: VAE-LSTM max displacement / neural field max displacement",
        ),
        ("failureThreshold", "ratio", "failure.threshold_px", "failure: teleport threshold, pixels"),
        (
            "failureTestU",
            "U",
            "failure.test.U",
            "failure: Mann-Whitney U of VAE-LSTM vs neural field per-sequence "
            "max displacement (the paper does not name the samples)",
        ),
    ]
    return rows + p_rows("failureTest", "failure.test.p", "failure")


def build_sections() -> list[tuple[str, list[Row]]]:
    """The paper's file as (section title, [(name, fmt, key, description)]) in its order."""
    derived = [
        (
            f"dpmc{tag}TransferEfficiency",
            "percent",
            f"catching.{MODELS[tag][0]}.transfer_efficiency",
            f"catching: median {MODELS[tag][1]} catch rate / median physics-baseline catch rate",
        )
        for tag in ("NF", "VAE")
    ]
    sizes = [
        ("numSeeds", "count", "n_seeds", "seeds per model and experiment"),
        ("numEpisodesPerSeed", "count", "catching.n_episodes", "real-physics evaluation episodes per catching policy"),
    ]
    return [
        ("Ballistic Prediction Task", prediction_rows("ballistic")),
        ("Puck Prediction Task", prediction_rows("puck")),
        ("DPMC Controller Task", catching_rows()),
        ("Derived Metrics", derived),
        ("Body Schema Selectivity (Experiment 4)", body_schema_rows()),
        ("Failure Mode Analysis (Prediction Discontinuity)", failure_rows()),
        ("Sample Sizes", sizes),
    ]


SECTIONS: list[tuple[str, list[str]]] = []
"""(section title, [macro names]) in the paper's order."""
MACRO_SPECS: dict[str, MacroSpec] = {}
"""Every macro of the paper's results_macros.tex, in its order."""
for _title, _rows in build_sections():
    SECTIONS.append((_title, [r[0] for r in _rows]))
    for _name, _fmt, _key, _description in _rows:
        MACRO_SPECS[_name] = MacroSpec(_name, _fmt, _key, _description, _title)
del _title, _rows, _name, _fmt, _key, _description

RULE = "% " + "=" * 77


# --------------------------------------------------------------------------- reading


MACRO_LINE = re.compile(r"^\\newcommand\{\\([A-Za-z]+)\}\{(.*)\}\s*$", re.MULTILINE)


def parse_macros(text: str) -> dict[str, str]:
    """{name: value string} of every `\\newcommand{\\name}{value}` line of `text`, in order."""
    return {m.group(1): m.group(2) for m in MACRO_LINE.finditer(text)}


def paper_macros_text() -> str:
    """The paper's results_macros.tex, verbatim (shipped as nfwm/analysis/paper_macros.tex)."""
    return resources.files("nfwm.analysis").joinpath("paper_macros.tex").read_text(encoding="utf-8")


def paper_macros() -> dict[str, str]:
    """The paper's macros: {name: value string as printed}."""
    return parse_macros(paper_macros_text())


def macro_number(text: str) -> float:
    """The number a macro value prints: '81.5\\%' -> 0.815, '9.33 \\times 10^{-4}' -> 0.000933, 'p = 0.12' -> 0.12.

    'p < 0.001' is a bound, not a value: it gives NaN.
    """
    s = text.strip()
    if s.startswith("p <"):
        return float("nan")
    s = s.removeprefix("p =").strip()
    if s.endswith(r"\%"):
        return float(s[:-2]) / 100.0
    m = re.fullmatch(r"(-?[\d.]+)\s*\\times\s*10\^\{(-?\d+)\}", s)
    if m:
        return float(m.group(1)) * 10.0 ** int(m.group(2))
    return float(s)


def significant_digits(text: str) -> int:
    """How many significant digits a macro value prints: '0.003941' -> 4, '9.33 \\times 10^{-4}' -> 3, '0.0000' -> 0.

    A bound ('p < 0.001') prints none and gives -1.
    """
    s = text.strip()
    if s.startswith("p <"):
        return -1
    s = s.removeprefix("p =").strip().split("\\times")[0].removesuffix("\\%")
    return len(re.sub(r"[^0-9]", "", s).lstrip("0"))


def paper_values() -> dict[str, float]:
    """The paper's numbers by results key, each read from the macro that prints it with the most digits.

    The puck's loss median comes from its scientific macro (5.52e-5 rather than
    0.000055), the ballistic VAE-LSTM's from the plain one (0.003941 rather than
    3.94e-3), a p-value from its 4-decimal macro. Feeding these to render_results
    gives back the paper's file body exactly.
    """
    printed, best = paper_macros(), {}
    for name, spec in MACRO_SPECS.items():
        digits = significant_digits(printed[name])
        if spec.key not in best or digits > best[spec.key][0]:
            best[spec.key] = (digits, macro_number(printed[name]))
    return {key: value for key, (_, value) in best.items()}


# --------------------------------------------------------------------------- writing


def values_from_results(results: Mapping) -> dict[str, object]:
    """{macro name: number or None} from a results dict, through each MacroSpec's key."""
    return {name: lookup(results, spec.key) for name, spec in MACRO_SPECS.items()}


def render_macros(values: Mapping[str, object], header: str = "") -> str:
    """The text of results_macros.tex: the paper's macro names, sections and comment layout.

    values: {macro name: number or None}; a name it lacks, None, NaN or inf is
    missing and is written as \\textbf{??} and listed on a `% MISSING:` line
    after the header. header: comment lines to open the file with (a '% ' is
    added to lines that lack one); by default one line naming this function.
    A name that is not one of the paper's macros is an error, to catch typos.
    """
    unknown = sorted(set(values) - set(MACRO_SPECS))
    if unknown:
        raise KeyError(f"not macros of the paper's results_macros.tex: {', '.join(unknown)}")
    head = header.strip("\n").splitlines() if header.strip() else ["Generated by nfwm.analysis.macros.render_macros"]
    lines = [line if line.startswith("%") else f"% {line}" for line in head]
    body, missing = [], []
    for i, (title, names) in enumerate(SECTIONS):
        if i:
            body.append("")
        body += [RULE, f"% {title}", RULE]
        for name in names:
            text = format_value(MACRO_SPECS[name].fmt, values.get(name))
            if text is None:
                missing.append(name)
                text = MISSING
            body.append(rf"\newcommand{{\{name}}}{{{text}}}")
    if missing:
        lines.append(f"% MISSING: {', '.join(missing)}")
    return "\n".join(lines + [""] + body) + "\n"


def render_results(results: Mapping, header: str = "") -> str:
    """render_macros(values_from_results(results), header): the file straight from a results dict."""
    return render_macros(values_from_results(results), header)


def missing_macros(text: str) -> list[str]:
    """Names of the macros a rendered file writes as \\textbf{??}."""
    return [name for name, value in parse_macros(text).items() if value == MISSING]


# --------------------------------------------------------------------------- our own macros

OWN_PREFIXES = ("crowding",)
"""The prefixes of our own macros, beyond the paper's: written to their own file, never into results_macros.tex."""


def render_own_macros(values: Mapping[str, tuple[str, object]], header: str = "") -> str:
    """A macro file of our own numbers: values {name: (fmt, number or None)}, each name starting with one of
    OWN_PREFIXES and none of the paper's; a missing number is written as \\textbf{??}, as in the paper's file."""
    for name in values:
        if name in MACRO_SPECS or not name.startswith(OWN_PREFIXES) or not re.fullmatch(r"[A-Za-z]+", name):
            raise KeyError(f"{name!r} is not one of our own macro names (letters only, prefixed {OWN_PREFIXES})")
    head = header.strip("\n").splitlines() if header.strip() else ["Generated by nfwm.analysis.macros"]
    lines = [line if line.startswith("%") else f"% {line}" for line in head] + [""]
    for name, (fmt, value) in values.items():
        text = format_value(fmt, value)
        lines.append(rf"\newcommand{{\{name}}}{{{MISSING if text is None else text}}}")
    return "\n".join(lines) + "\n"
