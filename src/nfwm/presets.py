"""Preset files and override strings, read into plain dicts.

This module owns where presets come from: the names of the presets shipped as package data
(`nfwm/configs/<name>.toml`), reading a preset by name or path as TOML, and parsing one
`a.b=value` override into a nested dict. It checks only that a preset is readable TOML and that an
override is a dotted key and a value; `nfwm.config` checks their keys and types, layers them into
a `RunConfig` (`resolve`) and re-exports these names.
"""

from __future__ import annotations

import re
from importlib import resources
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

from .io import NfwmError


def shipped_presets() -> list[str]:
    """Names of the presets shipped with the package."""
    folder = resources.files("nfwm") / "configs"
    if not folder.is_dir():
        return []
    return sorted(p.name[: -len(".toml")] for p in folder.iterdir() if p.name.endswith(".toml"))


def load_preset(name_or_path: str | Path) -> dict:
    """A preset as a dict: a bare name (`quick`) is a shipped preset, anything else a file path."""
    text = str(name_or_path)
    is_name = re.fullmatch(r"[A-Za-z0-9_\-]+", text) is not None
    try:
        if is_name:
            data = (resources.files("nfwm") / "configs" / f"{text}.toml").read_bytes()
        else:
            data = Path(text).read_bytes()
    except (FileNotFoundError, IsADirectoryError, NotADirectoryError):
        what = "no shipped preset" if is_name else "no preset file"
        raise NfwmError(
            f"{what} {text!r}: use one of {', '.join(shipped_presets())} or the path of a .toml file"
        ) from None
    try:
        return tomllib.loads(data.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise NfwmError(f"preset {text!r} is not valid TOML: {exc}") from None


def parse_override(text: str) -> dict:
    """`a.b.c=value` as a nested dict {a: {b: {c: value}}}; the value is a TOML literal or a bare word."""
    key, sep, raw = text.partition("=")
    key, raw = key.strip(), raw.strip()
    if not sep or not key or not raw:
        raise NfwmError(f"override {text!r} must look like key=value (e.g. train.lr=1e-3)")
    parts = key.split(".")
    if not all(re.fullmatch(r"[A-Za-z0-9_\-]+", p) for p in parts):
        raise NfwmError(f"override {text!r}: the key must be dotted names of letters, digits, _ or - (e.g. train.lr)")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        if re.search(r"[\s\"'\[\]{}=,]", raw):
            raise NfwmError(f'override {text!r}: {raw!r} is not a TOML value; quote strings (key="text")') from None
        value = raw  # a bare word, e.g. train.device=cuda
    for part in reversed(parts):
        value = {part: value}
    return value
