"""Running a benchmark of bench/ as the tests do: its own Python process, in bench/, JSON out."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "bench"


def bench_stdout(script: str, *args: str, timeout: float = 600) -> str:
    """What bench/<script> prints with these arguments (it must exit 0)."""
    proc = subprocess.run(
        [sys.executable, str(BENCH / script), *args], capture_output=True, text=True, cwd=BENCH, timeout=timeout
    )
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


def run_bench(script: str, *args: str, timeout: float = 600) -> dict:
    """The JSON object that bench/<script> prints with these arguments (it must exit 0)."""
    return json.loads(bench_stdout(script, *args, timeout=timeout))


def run_bench_lines(script: str, *args: str, timeout: float = 600) -> list[dict]:
    """The JSON objects, one a line, that bench/<script> prints with these arguments (it must exit 0)."""
    return [json.loads(line) for line in bench_stdout(script, *args, timeout=timeout).splitlines()]


def bench_error(script: str, *args: str, timeout: float = 600) -> str:
    """What bench/<script> prints to stderr with these arguments (it must exit non-zero)."""
    proc = subprocess.run(
        [sys.executable, str(BENCH / script), *args], capture_output=True, text=True, cwd=BENCH, timeout=timeout
    )
    assert proc.returncode != 0, proc.stdout
    return proc.stderr
