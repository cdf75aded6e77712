"""The local executor: K `nfwm train` processes at a time, scheduled from this process."""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time
from collections import deque

from ..experiments import is_finished
from .grid import RunSpec
from .jobs import _Context, _end, _Running, _start, _try_lock

# Signals that stop a local sweep: its trainings checkpoint and exit. SIGUSR2 is a
# scheduler's notice (a sweep run inside a Slurm allocation).
_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGUSR2)


def _run_local(ctx: _Context, todo: list[RunSpec], jobs: int, progress: bool, poll_s: float) -> tuple[dict, int]:
    """Train every unfinished run, `jobs` processes at a time; returns ({run key: status}, the
    signal that stopped it or 0)."""
    from tqdm import tqdm

    statuses: dict[str, str] = {}
    pending = deque(todo)
    waiting: list[RunSpec] = []  # locked by another sweep: tried again once nothing else is left
    running: dict[RunSpec, _Running] = {}
    stop = {"signum": 0, "count": 0}
    announced_wait = False

    def on_signal(signum, frame):
        # Only note it: the loop below forwards it to the trainings at its next turn.
        stop["signum"] = stop["signum"] or signum
        stop["count"] += 1

    in_main = threading.current_thread() is threading.main_thread()
    previous = {s: signal.signal(s, on_signal) for s in _STOP_SIGNALS} if in_main else {}
    bar = tqdm(total=len(todo), desc="runs", unit="run", disable=not progress, dynamic_ncols=True)
    try:
        while pending or waiting or running:
            if stop["signum"]:
                for r in running.values():
                    # First signal: checkpoint and exit (143). A second one: stop at once
                    # (checkpoints are written atomically, so nothing is left half written).
                    if r.signalled < min(stop["count"], 2):
                        with contextlib.suppress(ProcessLookupError):
                            r.proc.send_signal(signal.SIGTERM if stop["count"] == 1 else signal.SIGKILL)
                        r.signalled = min(stop["count"], 2)
                if not running:
                    break
            while not stop["signum"] and pending and len(running) < jobs:
                spec = pending.popleft()
                fd = _try_lock(spec.run_dir(ctx.runs_dir))
                if fd is None:
                    waiting.append(spec)
                    continue
                if is_finished(spec.run_dir(ctx.runs_dir)):  # finished by another sweep since we looked
                    os.close(fd)
                    statuses[spec.key] = "finished"
                    bar.update()
                    continue
                try:
                    running[spec] = _start(ctx, spec, fd, new_session=True)
                except OSError as exc:
                    os.close(fd)
                    statuses[spec.key] = "failed"
                    bar.update()
                    tqdm.write(f"FAILED {spec.key}: cannot start {ctx.train_cmd[0]}: {exc}", file=sys.stderr)
            for spec, r in list(running.items()):
                rc = r.proc.poll()
                if rc is None:
                    continue
                del running[spec]
                status, why = _end(ctx, r, rc, bool(stop["signum"]))
                statuses[spec.key] = status
                if status != "done":
                    tqdm.write(f"{status.upper()} {spec.key} ({why}): see {r.log_path}", file=sys.stderr)
                bar.update()
            bar.set_postfix(running=len(running), failed=sum(s == "failed" for s in statuses.values()), refresh=False)
            if not pending and waiting and len(running) < jobs and not stop["signum"]:
                if not announced_wait:
                    tqdm.write(
                        f"waiting for {len(waiting)} job(s) that another sweep is training: "
                        f"{', '.join(s.key for s in waiting[:3])}{' ...' if len(waiting) > 3 else ''}"
                    )
                    announced_wait = True
                pending.extend(waiting)
                waiting.clear()
            time.sleep(poll_s)
    finally:
        bar.close()
        for s, handler in previous.items():
            signal.signal(s, handler)
    for spec in list(pending) + waiting:
        statuses.setdefault(spec.key, "not_started")
    return statuses, stop["signum"]
