"""Records of the reliability tests: each fault injected or bad input tried, how often, what happened.

The tests of tests/test_reliability.py and tests/test_bad_input.py take the `reliability`
fixture and wrap each experiment in a record:

    def test_something(reliability):
        with reliability.record("fault", "SIGKILL during nfwm train") as r:
            for ...:
                ...              # inject the fault, check the outcome
                r.trials += 1
            r.outcome = "final weights bit-identical to an uninterrupted run"

A record that ends in an exception is kept with `ok: false` and the exception's first
line as its outcome (then the exception propagates, so the test fails or, for a known
bug marked `xfail`, is reported as xfailed). `bug=` names the known bug a record exercises.

When the environment variable NFWM_RELIABILITY_LOG names a file, every record is
appended to it as one JSON line:

    {"test", "category", "fault", "trials", "outcome", "ok", "bug", "seconds", "details"}

bench/reliability_table.py runs both test files with the variable set and turns the
lines into the table of docs/reliability.md. Without the variable nothing is written.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import pytest

LOG_ENV = "NFWM_RELIABILITY_LOG"
CATEGORIES = ("fault", "bad input")
# pytest's per-test temporary directories, shortened to <tmp> in the log (they differ on every run).
TMP_PATH = re.compile(r"/\S*?/pytest-of-[^/\s]+/pytest-\d+/[^/\s]+")


def sanitize(text: str) -> str:
    return TMP_PATH.sub("<tmp>", text)


@dataclass
class Record:
    """One fault or bad input and what the test saw."""

    test: str
    category: str
    fault: str
    trials: int = 0
    outcome: str = ""
    ok: bool = False
    bug: str | None = None
    seconds: float = 0.0
    details: dict = field(default_factory=dict)

    def as_json(self) -> dict:
        return {
            "test": self.test,
            "category": self.category,
            "fault": self.fault,
            "trials": self.trials,
            "outcome": sanitize(self.outcome),
            "ok": self.ok,
            "bug": self.bug,
            "seconds": round(self.seconds, 2),
            "details": json.loads(sanitize(json.dumps(self.details, default=str))),
        }


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    line = text[0] if text else ""
    return f"{type(exc).__name__}: {line}"[:300]


def write(record: dict, path: str | None = None) -> None:
    """Append one record to the log named by NFWM_RELIABILITY_LOG (nothing when it is unset)."""
    path = path or os.environ.get(LOG_ENV)
    if not path:
        return
    line = json.dumps(record, sort_keys=True, default=str) + "\n"
    with open(path, "a", encoding="utf-8") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        f.write(line)
        f.flush()


class Recorder:
    """The records of one test."""

    def __init__(self, test: str):
        self.test = test
        self.records: list[Record] = []

    @contextlib.contextmanager
    def record(self, category: str, fault: str, bug: str | None = None) -> Iterator[Record]:
        if category not in CATEGORIES:
            raise ValueError(f"category must be one of {CATEGORIES}, got {category!r}")
        rec = Record(self.test, category, fault, bug=bug)
        t0 = time.monotonic()
        try:
            yield rec
        except BaseException as exc:
            rec.ok = False
            line = _first_line(exc)
            # What the test had established before the failure, unless the failure already says it.
            seen = f" (after: {rec.outcome})" if rec.outcome and rec.outcome not in line else ""
            rec.outcome = f"FAILED: {line}{seen}"
            raise
        else:
            rec.ok = True
            if not rec.outcome:
                raise AssertionError(f"record {fault!r} ended without an outcome")
        finally:
            rec.seconds = time.monotonic() - t0
            self.records.append(rec)
            write(rec.as_json())


@pytest.fixture
def reliability(request) -> Recorder:
    """A Recorder for this test (see the module docstring)."""
    return Recorder(request.node.nodeid)
