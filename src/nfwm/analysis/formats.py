"""The number formats of the paper's results_macros.tex: one formatter per kind of number.

This module owns how a measured number is printed in a macro: `FORMATTERS[fmt]` maps each
`MacroSpec.fmt` of `nfwm.analysis.macros` to its formatter (6-decimal losses, LaTeX scientific
notation, escaped percentages, the paper's p rule, integer counts, ...), `fixed` keeps a negative
that rounds to zero unsigned, and `format_value` gives None for a missing value (None, NaN or an
infinity). `nfwm.analysis.macros` re-exports these names.
"""

from __future__ import annotations

import math
from collections.abc import Callable


def fixed(x: float, digits: int) -> str:
    """x with `digits` decimals, never '-0.00' (a negative that rounds to zero prints unsigned)."""
    s = f"{x:.{digits}f}"
    return s[1:] if s.startswith("-") and float(s) == 0 else s


def format_loss(x: float) -> str:
    """A loss with 6 decimals: 0.000933."""
    return fixed(x, 6)


def format_sci(x: float) -> str:
    """Scientific with 3 significant digits, LaTeX math: 9.33 \\times 10^{-4}."""
    mantissa, exponent = f"{x:.2e}".split("e")
    return rf"{mantissa} \times 10^{{{int(exponent)}}}"


def format_percent(x: float) -> str:
    """A fraction as a percentage with 1 decimal and an escaped sign: 0.815 -> 81.5\\%."""
    return fixed(100.0 * x, 1) + r"\%"


def format_rate(x: float) -> str:
    """A raw rate with 3 decimals: 0.815, 0.460."""
    return fixed(x, 3)


def format_p_value(p: float) -> str:
    """A raw p-value with 4 decimals: 0.0002, 0.1212, 0.0000."""
    return fixed(p, 4)


def format_p(p: float) -> str:
    """The p of the text. One rule gives all of the paper's cases:

    p < 0.001          -> "p < 0.001"   (0.0002, 0.0000)
    0.001 <= p < 0.01  -> 3 decimals    (0.0028 -> p = 0.003, 0.0020 -> p = 0.002)
    p >= 0.01          -> 2 decimals    (0.1212 -> p = 0.12, 0.0634 -> p = 0.06, 0.9580 -> p = 0.96)

    The band is chosen on the unrounded p, so 0.0096 prints as p = 0.010.
    """
    if p < 0.001:
        return "p < 0.001"
    return f"p = {p:.3f}" if p < 0.01 else f"p = {p:.2f}"


def format_u(u: float) -> str:
    """A Mann-Whitney U as an integer: 0, 29, 23038 (a tied half rounds to even)."""
    return f"{u:.0f}"


def format_w(w: float) -> str:
    """A Wilcoxon W+ with 1 decimal: 42.0."""
    return fixed(w, 1)


def format_2dp(x: float) -> str:
    """2 decimals: selectivities (1.24), displacements in pixels (2.06), Spearman's rho (-0.25)."""
    return fixed(x, 2)


def format_ratio(x: float) -> str:
    """1 decimal: the max-displacement ratio (10.7) and the teleport threshold in pixels (3.0)."""
    return fixed(x, 1)


def format_count(n: float) -> str:
    """A count as an integer: 10, 100."""
    return str(int(round(n)))


FORMATTERS: dict[str, Callable[[float], str]] = {
    "loss": format_loss,
    "sci": format_sci,
    "percent": format_percent,
    "rate": format_rate,
    "p_value": format_p_value,
    "p": format_p,
    "U": format_u,
    "W": format_w,
    "selectivity": format_2dp,
    "rho": format_2dp,
    "displacement": format_2dp,
    "ratio": format_ratio,
    "count": format_count,
}


def is_missing(value) -> bool:
    """None, NaN or an infinity: nothing that can be printed as a measured number."""
    if value is None:
        return True
    try:
        return not math.isfinite(float(value))
    except (TypeError, ValueError):
        return True


def format_value(fmt: str, value) -> str | None:
    """FORMATTERS[fmt](value), or None when the value is missing."""
    return None if is_missing(value) else FORMATTERS[fmt](float(value))
