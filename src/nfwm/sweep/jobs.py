"""One job of a sweep, shared by both executors: the lock on its run, its `nfwm train` process
and its lines in the sweep's log."""

from __future__ import annotations

import contextlib
import fcntl
import os
import shlex
import signal
import socket
import subprocess
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

from ..experiments import is_finished
from ..io import append_jsonl, file_lock
from ..runs import RUN_LOCK, SWEEP_LOG, SWEEP_LOG_LOCK, TRAIN_LOG
from .grid import RunSpec

INTERRUPTED = 143  # `nfwm train` after SIGTERM or SIGUSR2: checkpointed, can be resumed


def _now() -> str:
    """The time now, UTC, to the second, as sweep.jsonl writes it."""
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def _usable_cpus() -> int:
    """The CPUs this process may run on (its affinity), which local trainings share."""
    with contextlib.suppress(AttributeError):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def _try_lock(run_dir: Path) -> int | None:
    """A descriptor of run_dir/.lock holding an exclusive flock, or None if another process holds it.

    The same lock as `nfwm.io.file_lock`, but as a bare descriptor: the launcher passes it
    to `nfwm train`, so the lock lives as long as the training does.
    """
    run_dir.mkdir(parents=True, exist_ok=True)
    fd = os.open(run_dir / RUN_LOCK, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return None
    return fd


def _is_locked(run_dir: Path) -> bool:
    """Whether another process holds the run's lock now."""
    fd = _try_lock(run_dir)
    if fd is None:
        return True
    os.close(fd)
    return False


def _exit_text(rc: int) -> str:
    """A training's return code in words: "exit 1", "killed by SIGKILL"."""
    if rc < 0:
        with contextlib.suppress(ValueError):
            return f"killed by {signal.Signals(-rc).name}"
        return f"killed by signal {-rc}"
    return f"exit {rc}"


@dataclass
class _Context:
    """What every run of one sweep shares; plain data, so a Slurm job can carry it."""

    runs_dir: str
    """Absolute runs directory."""
    preset: str
    """The preset as `nfwm train --preset` takes it (a shipped name or an absolute path)."""
    overrides: list
    """--set values for every run, the thread count first."""
    train_cmd: list
    """The command that trains one run, without its arguments."""
    device: str | None
    """--device for nfwm train (None: the preset's)."""
    threads: int
    """Torch threads per training (OMP_NUM_THREADS and train.threads)."""
    executor: str
    """local or slurm, for the log."""

    def argv(self, spec: RunSpec) -> list[str]:
        """The `nfwm train` command line of one run."""
        argv = [
            *self.train_cmd,
            "--experiment",
            spec.experiment,
            "--world",
            spec.world,
            "--model",
            spec.model,
            "--seed",
            str(spec.seed),
            "--preset",
            self.preset,
            "--runs",
            self.runs_dir,
            "--no-progress",
        ]
        for text in self.overrides:
            argv += ["--set", text]
        if self.device:
            argv += ["--device", self.device]
        return argv

    def env(self) -> dict:
        """The environment of a training: this one, with its thread count."""
        # Read at launch time: a Slurm job's own environment (CUDA_VISIBLE_DEVICES...) must win.
        threads = str(self.threads)
        return {**os.environ, "OMP_NUM_THREADS": threads, "MKL_NUM_THREADS": threads, "PYTHONUNBUFFERED": "1"}

    def log(self, record: dict) -> None:
        """Append a line to sweep.jsonl; a lock keeps lines of concurrent writers whole."""
        runs = Path(self.runs_dir)
        with file_lock(runs / SWEEP_LOG_LOCK, blocking=True):
            append_jsonl(runs / SWEEP_LOG, {"time": _now(), **record})


@dataclass
class _Running:
    """A started training of a run."""

    spec: RunSpec
    proc: subprocess.Popen
    lock_fd: int
    started: float
    log_path: Path
    signalled: int = 0


def _start(ctx: _Context, spec: RunSpec, lock_fd: int, new_session: bool, extra: dict | None = None) -> _Running:
    """Start `nfwm train` for a run whose lock the caller holds; raises OSError if it cannot start."""
    log_path = spec.run_dir(ctx.runs_dir) / TRAIN_LOG
    argv = ctx.argv(spec)
    with open(log_path, "ab") as log:
        log.write(f"\n=== {_now()} on {socket.gethostname()}: {shlex.join(argv)}\n".encode())
        log.flush()
        # The lock descriptor is inherited: if this launcher dies, the training keeps its run locked.
        proc = subprocess.Popen(
            argv,
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            env=ctx.env(),
            pass_fds=(lock_fd,),
            start_new_session=new_session,
        )
    ctx.log(
        {
            "event": "start",
            "run": spec.key,
            "host": socket.gethostname(),
            "pid": proc.pid,
            "executor": ctx.executor,
            **(extra or {}),
        }
    )
    return _Running(spec, proc, lock_fd, time.monotonic(), log_path)


def _end(ctx: _Context, r: _Running, rc: int, stopping: bool, extra: dict | None = None) -> tuple[str, str]:
    """Log the end of a run's training and release its lock; returns (status, a sentence)."""
    wall = time.monotonic() - r.started
    if rc == 0 and is_finished(r.spec.run_dir(ctx.runs_dir)):
        status, why = "done", "finished"
    elif rc == 0:
        status, why = "failed", "exit 0 without writing metrics.json"
    elif rc in (INTERRUPTED, 130) or (stopping and rc < 0):
        status, why = "interrupted", f"{_exit_text(rc)}, checkpointed: rerun to resume"
    else:
        status, why = "failed", _exit_text(rc)
    ctx.log(
        {
            "event": "end",
            "run": r.spec.key,
            "status": status,
            "returncode": rc,
            "wall_s": round(wall, 3),
            "log": str(r.log_path),
            "host": socket.gethostname(),
            **(extra or {}),
        }
    )
    os.close(r.lock_fd)
    return status, why
