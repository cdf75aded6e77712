"""The grid of runs of the paper, on local processes or a Slurm cluster, then the report.

    nfwm reproduce --preset quick                             every run here, then the report
    nfwm reproduce --preset quick --jobs 2                    two trainings at a time
    nfwm reproduce --preset paper --executor slurm --gpus 1   the same grid as a Slurm job array

The grid is every experiment x world x model x seed that the preset's `[sweep]` table
names (`SWEEP_DEFAULTS` lists its keys). Each run is one `nfwm train` subprocess that
writes `<runs>/<experiment>/<world>/<model>/seed<k>/`, its stdout and stderr going to
`train.log` there. What a sweep guarantees:

- A finished run (its `metrics.json` exists) is skipped. An unfinished one is given to
  `nfwm train` again, which resumes it from its checkpoint.
- Each run trains under an exclusive lock on `<run>/.lock`. The process that starts
  `nfwm train` takes it and the training inherits it, so it is held exactly while the
  training lives, even if the launcher is killed. A run locked by another sweep is
  skipped and waited for at the end; two sweeps on one runs directory never train the
  same run twice.
- `<runs>/sweep.jsonl` gets a line when a sweep starts and ends and when a run starts
  and ends (status, exit code, wall time, log file).
- A failed run is reported with its log file, the other runs still run, and the sweep
  exits 1. The report is written once every run of the grid is finished.

On Slurm (`pip install nfwm[slurm]`) the runs are a job array submitted with submitit.
Each job trains one run under the same lock. On a time limit or a preemption Slurm
signals the job; the job has `nfwm train` checkpoint and exit, and submitit requeues the
job, which resumes the run. The driver waits for the array, then writes the report.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import getpass
import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

from .config import EXPERIMENTS, load_preset, parse_override, resolve
from .experiments import is_finished, run_dir_for
from .io import NfwmError, append_jsonl, file_lock

CATCHING_WORLD = "arm"
"""The world of the catching experiment (the only one it has)."""

SWEEP_DEFAULTS: dict = {
    "experiments": ["prediction", "catching"],
    "seeds": 3,
    "prediction_worlds": ["ballistic", "puck"],
    "prediction_models": ["neural_field", "vae_lstm"],
    "catching_models": ["neural_field", "vae_lstm", "physics"],
}
"""The keys of a preset's [sweep] table and their defaults. `seeds` runs seeds 0..seeds-1."""

LOG_FILE = "sweep.jsonl"
TRAIN_LOG = "train.log"
LOCK_FILE = ".lock"
INTERRUPTED = 143  # `nfwm train` after SIGTERM or SIGUSR2: checkpointed, can be resumed
_NAME = re.compile(r"[A-Za-z0-9_\-]+")
# Signals that stop a local sweep: its trainings checkpoint and exit. SIGUSR2 is a
# scheduler's notice (a sweep run inside a Slurm allocation).
_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGUSR2)


@dataclass(frozen=True, order=True)
class RunSpec:
    """One run of the grid."""

    experiment: str
    """prediction or catching."""
    world: str
    """The world its sequences come from."""
    model: str
    """The world model (or the catching experiment's physics baseline)."""
    seed: int
    """The seed of the run."""

    @property
    def key(self) -> str:
        """The run's path under the runs directory, e.g. prediction/ballistic/neural_field/seed0."""
        return f"{self.experiment}/{self.world}/{self.model}/seed{self.seed}"

    def run_dir(self, runs_dir: str | Path) -> Path:
        return run_dir_for(runs_dir, self.experiment, self.world, self.model, self.seed)


@dataclass
class SlurmOptions:
    """How each run's Slurm job is sized. Every job trains one run."""

    partition: str | None = None
    """sbatch --partition (None: the cluster's default partition)."""
    time_min: int = 240
    """Time limit of a job in minutes. A run that needs longer is checkpointed and requeued."""
    gpus: int = 0
    """GPUs per job (sbatch --gpus-per-node)."""
    cpus: int = 1
    """CPUs per job (sbatch --cpus-per-task); the training uses as many torch threads."""
    mem_gb: float | None = None
    """Memory per job in GB (sbatch --mem; None: the cluster's default)."""
    sbatch: dict = field(default_factory=dict)
    """Further sbatch options without the dashes, e.g. {"account": "lab", "qos": "high"}."""
    setup: list = field(default_factory=list)
    """Shell lines each job runs before training, e.g. "module load cuda"."""
    max_timeouts: int = 10
    """How many times a job that reaches its time limit is requeued (preemptions do not count)."""
    folder: str | None = None
    """Where submitit keeps job scripts, pickles and Slurm logs (None: <runs>/.submitit)."""


@dataclass
class SweepResult:
    """What a sweep did."""

    statuses: dict
    """Run key -> finished (before this sweep), done (trained now), failed, interrupted or not_started."""
    report: dict | None
    """The paths `write_report` wrote, or None if no report was written."""
    returncode: int
    """0: every run finished; 1: some did not; 130 (SIGINT), 143 (SIGTERM, SIGUSR2), 129 (SIGHUP): stopped."""


# ---------------------------------------------------------------------------
# The grid.

def _describe(value) -> str:
    return f"{type(value).__name__} {value!r}"


def _check_seeds(value, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise NfwmError(f"{where} must be an integer >= 1, got {_describe(value)}")
    return value


def _check_names(value, where: str, allowed=None) -> list:
    if not isinstance(value, (list, tuple)) or not value:
        raise NfwmError(f"{where} must be a non-empty list of names, got {_describe(value)}")
    for name in value:
        if not isinstance(name, str) or not _NAME.fullmatch(name):
            raise NfwmError(f"{where}: {name!r} is not a name of letters, digits, _ or -")
        if allowed is not None and name not in allowed:
            raise NfwmError(f"{where}: unknown {name!r} (allowed: {', '.join(allowed)})")
    if len(set(value)) != len(value):
        raise NfwmError(f"{where} lists a name twice: {list(value)}")
    return list(value)


def sweep_settings(preset: dict, name: str = "preset") -> dict:
    """The preset's [sweep] table checked key by key, with `SWEEP_DEFAULTS` for missing keys."""
    table = preset.get("sweep", {})
    if not isinstance(table, dict):
        raise NfwmError(f"{name}: [sweep] must be a table, got {_describe(table)}")
    out = {k: (list(v) if isinstance(v, list) else v) for k, v in SWEEP_DEFAULTS.items()}
    for key, value in table.items():
        where = f"{name}: sweep.{key}"
        if key not in SWEEP_DEFAULTS:
            allowed = ", ".join(f"sweep.{k}" for k in SWEEP_DEFAULTS)
            raise NfwmError(f"{name}: unknown key 'sweep.{key}' (allowed: {allowed})")
        if key == "seeds":
            out[key] = _check_seeds(value, where)
        else:
            out[key] = _check_names(value, where, _allowed_names(key))
    return out


def _allowed_names(key: str) -> tuple[str, ...]:
    """The names a [sweep] list may hold: experiments, registered worlds and models."""
    from .models import MODELS
    from .worlds import WORLD_NAMES

    return {"experiments": tuple(EXPERIMENTS), "prediction_worlds": WORLD_NAMES,
            "prediction_models": tuple(MODELS), "catching_models": (*MODELS, "physics", "physics_predictor")}[key]


def grid(preset: dict, seeds: int | None = None, experiments=None, name: str = "preset") -> list[RunSpec]:
    """Every run of the preset's grid: experiment x world x model x seed, in that nesting order.

    `seeds` and `experiments` replace the [sweep] table's `seeds` and `experiments`.
    """
    s = sweep_settings(preset, name)
    n_seeds = s["seeds"] if seeds is None else _check_seeds(seeds, "seeds")
    exps = s["experiments"] if experiments is None else _check_names(experiments, "experiments", EXPERIMENTS)
    specs = []
    for exp in exps:
        worlds = s["prediction_worlds"] if exp == "prediction" else [CATCHING_WORLD]
        for world in worlds:
            for model in s[f"{exp}_models"]:
                specs.extend(RunSpec(exp, world, model, k) for k in range(n_seeds))
    return specs


# ---------------------------------------------------------------------------
# One job: its locks, its `nfwm train` process, its log lines. Shared by both executors.

def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def _usable_cpus() -> int:
    with contextlib.suppress(AttributeError):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def _try_lock(run_dir: Path) -> int | None:
    """A descriptor of run_dir/.lock holding an exclusive flock, or None if another process holds it.

    The same lock as `nfwm.io.file_lock`, but as a bare descriptor: the launcher passes it
    to `nfwm train`, so the lock lives as long as the training does.
    """
    run_dir.mkdir(parents=True, exist_ok=True)
    fd = os.open(run_dir / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return None
    return fd


def _is_locked(run_dir: Path) -> bool:
    fd = _try_lock(run_dir)
    if fd is None:
        return True
    os.close(fd)
    return False


def _exit_text(rc: int) -> str:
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
        argv = [*self.train_cmd, "--experiment", spec.experiment, "--world", spec.world, "--model", spec.model,
                "--seed", str(spec.seed), "--preset", self.preset, "--runs", self.runs_dir, "--no-progress"]
        for text in self.overrides:
            argv += ["--set", text]
        if self.device:
            argv += ["--device", self.device]
        return argv

    def env(self) -> dict:
        # Read at launch time: a Slurm job's own environment (CUDA_VISIBLE_DEVICES...) must win.
        threads = str(self.threads)
        return {**os.environ, "OMP_NUM_THREADS": threads, "MKL_NUM_THREADS": threads, "PYTHONUNBUFFERED": "1"}

    def log(self, record: dict) -> None:
        """Append a line to sweep.jsonl; a lock keeps lines of concurrent writers whole."""
        runs = Path(self.runs_dir)
        with file_lock(runs / ".sweep.lock", blocking=True):
            append_jsonl(runs / LOG_FILE, {"time": _now(), **record})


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
        proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                env=ctx.env(), pass_fds=(lock_fd,), start_new_session=new_session)
    ctx.log({"event": "start", "run": spec.key, "host": socket.gethostname(), "pid": proc.pid,
             "executor": ctx.executor, **(extra or {})})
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
    ctx.log({"event": "end", "run": r.spec.key, "status": status, "returncode": rc, "wall_s": round(wall, 3),
             "log": str(r.log_path), "host": socket.gethostname(), **(extra or {})})
    os.close(r.lock_fd)
    return status, why


# ---------------------------------------------------------------------------
# The local executor: K `nfwm train` processes at a time, scheduled from this process.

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
                    tqdm.write(f"waiting for {len(waiting)} job(s) that another sweep is training: "
                               f"{', '.join(s.key for s in waiting[:3])}{' ...' if len(waiting) > 3 else ''}")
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


# ---------------------------------------------------------------------------
# The Slurm executor: a submitit job array, one run per job.

class _Stopped(Exception):
    """The Slurm driver was stopped by a signal; its jobs keep running."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


def _submitit():
    try:
        import submitit
    except ImportError:
        raise NfwmError("the Slurm executor needs submitit: pip install 'nfwm[slurm]'") from None
    return submitit


class SlurmRun:
    """One run as a Slurm job: `nfwm train` under the run's lock, requeued on timeout or preemption.

    submitit calls the job with no arguments. On the signal Slurm sends before a time limit
    or a preemption, submitit calls `checkpoint`: it has `nfwm train` checkpoint and exit,
    and returns this job again (a DelayedSubmission of itself), which submitit requeues.
    The requeued job finds the checkpoint and `nfwm train` resumes the run.
    """

    def __init__(self, ctx: _Context, spec: RunSpec, grace_s: float = 60.0):
        self.ctx = ctx
        self.spec = spec
        self.grace_s = grace_s  # under submitit's 90 s between the signal and the kill
        self._running: _Running | None = None

    def __getstate__(self):
        # The training process belongs to this job only; a requeued job starts its own.
        return {"ctx": self.ctx, "spec": self.spec, "grace_s": self.grace_s, "_running": None}

    @staticmethod
    def _job_ids() -> dict:
        env = os.environ
        job = env.get("SLURM_JOB_ID", "")
        if env.get("SLURM_ARRAY_JOB_ID") and env.get("SLURM_ARRAY_TASK_ID"):
            job = f"{env['SLURM_ARRAY_JOB_ID']}_{env['SLURM_ARRAY_TASK_ID']}"
        return {"slurm_job": job, "restart": int(env.get("SLURM_RESTART_COUNT", "0") or 0)}

    def __call__(self) -> dict:
        """{"status": "busy"} if another process holds the run's lock, else {"runs": {key: {status, why, ...}}}."""
        key = self.spec.key
        fd = _try_lock(self.spec.run_dir(self.ctx.runs_dir))
        if fd is None:
            return {"status": "busy"}
        if is_finished(self.spec.run_dir(self.ctx.runs_dir)):
            os.close(fd)
            return {"runs": {key: {"status": "finished"}}}
        try:
            r = self._running = _start(self.ctx, self.spec, fd, new_session=False, extra=self._job_ids())
        except OSError as exc:
            os.close(fd)
            return {"runs": {key: {"status": "failed", "why": f"cannot start {self.ctx.train_cmd[0]}: {exc}"}}}
        # Poll rather than wait(): `checkpoint` runs in a signal handler on this thread and
        # must be able to reap the process itself.
        while (rc := r.proc.poll()) is None:
            time.sleep(0.5)
        if rc == INTERRUPTED:
            # Slurm signalled the training: it is cancelling, preempting or requeueing this job
            # and kills it within KillWait. Wait for that rather than leave a result, which
            # would end the job for the driver even when Slurm requeues it.
            deadline = time.monotonic() + self.grace_s
            while time.monotonic() < deadline:
                time.sleep(0.5)
        self._running = None
        status, why = _end(self.ctx, r, rc, stopping=False, extra=self._job_ids())
        return {"runs": {key: {"status": status, "why": why, "returncode": rc, "log": str(r.log_path)}}}

    def checkpoint(self, *args, **kwargs):
        from submitit.helpers import DelayedSubmission

        r = self._running
        if r is not None:
            rc = r.proc.returncode  # set if the training already stopped on Slurm's own signal
            if rc is None:
                # Slurm may have signalled the training already; `nfwm train` takes a repeated
                # SIGUSR2 as the same request to checkpoint and exit.
                with contextlib.suppress(ProcessLookupError):
                    r.proc.send_signal(signal.SIGUSR2)
                deadline = time.monotonic() + self.grace_s
                while rc is None and time.monotonic() < deadline:
                    try:
                        pid, status = os.waitpid(r.proc.pid, os.WNOHANG)
                    except ChildProcessError:  # reaped by the interrupted poll()
                        rc = r.proc.returncode if r.proc.returncode is not None else INTERRUPTED
                        break
                    if pid:
                        rc = r.proc.returncode = os.waitstatus_to_exitcode(status)
                        break
                    time.sleep(0.2)
            self.ctx.log({"event": "end", "run": r.spec.key, "status": "requeued", "returncode": rc,
                          "wall_s": round(time.monotonic() - r.started, 3), "log": str(r.log_path),
                          "host": socket.gethostname(), **self._job_ids()})
            os.close(r.lock_fd)
            self._running = None
        return DelayedSubmission(SlurmRun(self.ctx, self.spec, self.grace_s), *args, **kwargs)


def _slurm_executor(ctx: _Context, opts: SlurmOptions, jobs: int | None):
    submitit = _submitit()
    folder = Path(opts.folder) if opts.folder else Path(ctx.runs_dir) / ".submitit"
    try:
        executor = submitit.SlurmExecutor(folder=folder / "%j", max_num_timeout=opts.max_timeouts)
    except RuntimeError as exc:  # no srun on this machine
        raise NfwmError(f"cannot use the Slurm executor here: {exc}") from None
    params = {"job_name": "nfwm", "time": opts.time_min, "cpus_per_task": opts.cpus}
    if opts.partition:
        params["partition"] = opts.partition
    if opts.gpus:
        params["gpus_per_node"] = opts.gpus
    if opts.mem_gb:
        params["mem"] = f"{max(1, round(opts.mem_gb * 1024))}M"
    if jobs:
        params["array_parallelism"] = jobs
    if opts.sbatch:
        params["additional_parameters"] = dict(opts.sbatch)
    if opts.setup:
        params["setup"] = list(opts.setup)
    executor.update_parameters(**params)
    _follow_without_sacct(submitit)
    return executor


def _follow_without_sacct(submitit) -> None:
    """On a cluster without accounting, stop submitit calling sacct (which only fails, noisily).

    Jobs then stay in state UNKNOWN for submitit; `_run_slurm` tells from squeue which left.
    """
    try:
        out = subprocess.run(["sacct", "-n", "-X", "-j", "1", "-o", "JobID"], capture_output=True, text=True,
                             timeout=60)
        works = out.returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        works = False
    if not works:
        print("note: sacct does not work on this cluster (no accounting): following the jobs with squeue")
        submitit.slurm.slurm.SlurmJob.watcher._make_command = lambda: None


def _squeue_ids() -> set[str] | None:
    """Ids (array tasks expanded) of this user's jobs in the queue, or None if squeue fails."""
    try:
        out = subprocess.run(["squeue", "-h", "-r", "-o", "%i", "-u", getpass.getuser()],
                             capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return set(out.stdout.split()) if out.returncode == 0 else None


def _run_slurm(ctx: _Context, todo: list[RunSpec], opts: SlurmOptions, jobs: int | None,
               progress: bool, poll_s: float) -> tuple[dict, int]:
    """Submit the unfinished runs as a job array and wait; returns ({run key: status}, 0)."""
    from tqdm import tqdm

    executor = _slurm_executor(ctx, opts, jobs)
    statuses: dict[str, str] = {}
    queue = list(todo)
    stopped_by = []

    def on_signal(signum, frame):
        # The jobs belong to Slurm now: stopping the driver leaves them running (see reproduce).
        stopped_by.append(signum)
        raise KeyboardInterrupt

    in_main = threading.current_thread() is threading.main_thread()
    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGHUP)} if in_main else {}
    bar = tqdm(total=len(todo), desc="runs", unit="run", disable=not progress, dynamic_ncols=True)

    def settle(key: str, status: str, why: str = "", log: str = "", job=None) -> None:
        statuses[key] = status
        if job is not None:  # the job died outside the training, so it could not log its end
            ctx.log({"event": "end", "run": key, "status": status, "why": why, "log": log,
                     "slurm_job": job.job_id, "by": "driver"})
        if status not in ("done", "finished"):
            tqdm.write(f"{status.upper()} {key} ({why}): see {log}", file=sys.stderr)
        bar.update()

    try:
        while queue:
            ready, held = [], []
            for spec in queue:
                if _is_locked(spec.run_dir(ctx.runs_dir)):
                    held.append(spec)
                elif is_finished(spec.run_dir(ctx.runs_dir)):
                    settle(spec.key, "finished")
                else:
                    ready.append(spec)
            queue = held
            if not ready:
                if held:
                    time.sleep(poll_s)
                continue
            try:
                with executor.batch():
                    submitted = {spec: executor.submit(SlurmRun(ctx, spec)) for spec in ready}
            except Exception as exc:  # sbatch refused: a bad partition, time or option
                raise NfwmError(f"sbatch refused the job array: {str(exc).strip().splitlines()[-1]}") from None
            array_id = next(iter(submitted.values())).job_id.split("_")[0]
            tqdm.write(f"submitted {len(submitted)} job(s) as Slurm job array {array_id} "
                       f"(logs in {Path(executor.folder).parent}); waiting")
            missing: dict[RunSpec, int] = {}
            last_queue_check = time.monotonic()
            while submitted:
                for spec, job in list(submitted.items()):
                    if not job.done():
                        continue
                    del submitted[spec]
                    try:
                        result = job.result()
                    except Exception as exc:  # the job died outside the training: see its Slurm logs
                        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
                        settle(spec.key, "failed", first, f"{job.paths.stderr} and {job.paths.stdout}", job)
                        continue
                    if result.get("status") == "busy":
                        queue.append(spec)  # another sweep took it first: wait for it
                    else:
                        for key, r in result["runs"].items():
                            settle(key, r["status"], r.get("why", ""), r.get("log", ""))
                # Without accounting (no sacct) submitit cannot tell that a job died without a
                # result; a job that has left the queue twice in a row without one has.
                if submitted and time.monotonic() - last_queue_check > 30:
                    last_queue_check = time.monotonic()
                    ids = _squeue_ids()
                    for spec, job in list(submitted.items()):
                        if ids is None or job.state.upper() != "UNKNOWN" or job.job_id in ids:
                            missing.pop(spec, None)
                            continue
                        missing[spec] = missing.get(spec, 0) + 1
                        if missing[spec] >= 2 and not job.paths.result_pickle.exists():
                            del submitted[spec]
                            why = f"Slurm job {job.job_id} ended without a result: cancelled or killed"
                            settle(spec.key, "failed", why, f"{job.paths.stderr} and {job.paths.stdout}", job)
                bar.set_postfix(queued=len(submitted), failed=sum(s == "failed" for s in statuses.values()),
                                refresh=False)
                if submitted:
                    time.sleep(poll_s)
    except KeyboardInterrupt:
        raise _Stopped(stopped_by[0] if stopped_by else signal.SIGINT) from None
    finally:
        bar.close()
        for s, handler in previous.items():
            signal.signal(s, handler)
    return statuses, 0


# ---------------------------------------------------------------------------
# The whole sweep.

def _preset_arg(preset: str | Path) -> str:
    """The preset as a child process takes it: a shipped name as is, a file as an absolute path."""
    text = str(preset)
    return text if _NAME.fullmatch(text) else str(Path(text).resolve())


def _threads_override(overrides) -> int | None:
    for text in overrides:
        layer = parse_override(text)
        value = layer.get("train", {}).get("threads") if isinstance(layer.get("train"), dict) else None
        if value is not None:
            return value if isinstance(value, int) and not isinstance(value, bool) and value > 0 else None
    return None


def _write_report(runs_dir: Path) -> dict | None:
    try:
        from .analysis.report import write_report
    except ImportError as exc:
        print(f"note: no report written: the report module is not available ({exc}); "
              f"the runs are in {runs_dir}")
        return None
    paths = write_report(runs_dir) or {}
    print(f"report of {runs_dir}:")
    main = [k for k in ("report", "macros", "results") if k in paths]
    for name in main:
        print(f"  {name}: {paths[name]}")
    # The other entries are the figures, one per file: say where they are, not each name.
    folders: dict[Path, int] = {}
    for name, value in paths.items():
        if name not in main:
            for path in value if isinstance(value, (list, tuple)) else [value]:
                folders[Path(path).parent] = folders.get(Path(path).parent, 0) + 1
    for folder, n in folders.items():
        print(f"  figures: {n} files in {folder}")
    return paths


def reproduce(preset: str | Path, runs_dir: str | Path = "runs", seeds: int | None = None,
              executor: str = "local", jobs: int | None = None, overrides=(), slurm: SlurmOptions | None = None,
              report: bool = True, experiments=None, device: str | None = None, train_cmd=None,
              progress: bool = True, poll_s: float | None = None) -> SweepResult:
    """Run every unfinished run of the preset's grid, then write the report.

    executor "local" trains `jobs` runs at a time (default 1) in subprocesses here; "slurm"
    submits them as a job array sized by `slurm` (`jobs`: at most that many at once).
    `overrides` are `--set key=value` texts for every run; `train_cmd` replaces
    `python -m nfwm train` (a wrapper, a container). See the module docstring for the
    locking and resume guarantees.
    """
    if executor not in ("local", "slurm"):
        raise NfwmError(f"unknown executor {executor!r}: choose local or slurm")
    if jobs is not None and (isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1):
        raise NfwmError(f"jobs must be an integer >= 1, got {_describe(jobs)}")
    if device is not None and device not in ("auto", "cpu", "cuda"):
        raise NfwmError(f"device must be auto, cpu or cuda, got {device!r}")
    slurm = slurm or SlurmOptions()
    if executor == "slurm":
        _check_slurm_options(slurm)
        _submitit()  # a missing submitit fails before anything is written
    overrides = list(overrides)
    table = load_preset(preset)
    specs = grid(table, seeds, experiments, name=f"preset {preset}")

    user_threads = _threads_override(overrides)
    if executor == "local":
        threads = user_threads or max(1, _usable_cpus() // (jobs or 1))
    else:
        threads = user_threads or slurm.cpus
    if user_threads is None:
        overrides.insert(0, f"train.threads={threads}")
    # Every run's config resolved here first: a typo in an override or the preset fails
    # now, in one line, instead of once per run in its train.log.
    from .experiments import check_buildable

    for spec in specs:
        check_buildable(resolve(preset, spec.experiment, spec.world, spec.model, spec.seed, overrides))

    runs = Path(runs_dir).resolve()
    runs.mkdir(parents=True, exist_ok=True)
    cmd = list(train_cmd) if train_cmd else [sys.executable, "-m", "nfwm", "train"]
    ctx = _Context(str(runs), _preset_arg(preset), overrides, cmd, device, threads, executor)
    finished = [s for s in specs if is_finished(s.run_dir(runs))]
    todo = [s for s in specs if not is_finished(s.run_dir(runs))]
    print(f"sweep of preset {preset}: {len(specs)} runs in {runs}, {len(finished)} finished, {len(todo)} to run"
          + (f" ({jobs or 1} at a time, {threads} thread(s) each)" if executor == "local" and todo else ""))
    ctx.log({"event": "sweep_start", "preset": str(preset), "executor": executor, "jobs": jobs,
             "runs": len(specs), "finished": len(finished), "to_run": len(todo),
             "overrides": overrides, "host": socket.gethostname(), "pid": os.getpid()})
    t0 = time.monotonic()
    statuses = {s.key: "finished" for s in finished}
    stopped = 0
    try:
        if todo and executor == "local":
            done, stopped = _run_local(ctx, todo, jobs or 1, progress, 0.2 if poll_s is None else poll_s)
        elif todo:
            done, stopped = _run_slurm(ctx, todo, slurm, jobs, progress, 2.0 if poll_s is None else poll_s)
        else:
            done = {}
    except _Stopped as stop:
        print("stopped: the submitted Slurm jobs keep running (squeue shows them, scancel stops them); "
              "run the same command again to wait for them", file=sys.stderr)
        ctx.log({"event": "sweep_end", "returncode": 128 + stop.signum, "wall_s": round(time.monotonic() - t0, 3),
                 "pid": os.getpid()})
        return SweepResult(statuses, None, 128 + stop.signum)
    statuses.update(done)

    unfinished = {k: v for k, v in statuses.items() if v not in ("finished", "done")}
    # Stopped by a signal: the shell's 128 + N, and 143 (requeue-able) for a scheduler's SIGUSR2.
    returncode = (INTERRUPTED if stopped == signal.SIGUSR2 else 128 + stopped) if stopped else int(bool(unfinished))
    counts = {v: sum(1 for s in statuses.values() if s == v) for v in sorted(set(statuses.values()))}
    print(f"sweep: {len(specs)} runs: " + ", ".join(f"{n} {status}" for status, n in counts.items())
          + f" ({time.monotonic() - t0:.1f} s)")
    ctx.log({"event": "sweep_end", "returncode": returncode, "counts": counts,
             "wall_s": round(time.monotonic() - t0, 3), "pid": os.getpid()})
    paths = None
    if stopped:
        print(f"stopped by {signal.Signals(stopped).name}: {len(unfinished)} run(s) did not finish; "
              f"run the same command again to resume them")
    elif unfinished:
        print(f"not writing the report: {len(unfinished)} run(s) did not finish; fix them and run the same "
              f"command again (finished runs are skipped), or `nfwm report {runs}` for a partial report")
    elif report:
        paths = _write_report(runs)
    return SweepResult(statuses, paths, returncode)


# ---------------------------------------------------------------------------
# The `nfwm reproduce` command.

def _check_slurm_options(o: SlurmOptions) -> None:
    for name, value, minimum in (("time_min", o.time_min, 1), ("gpus", o.gpus, 0), ("cpus", o.cpus, 1),
                                 ("max_timeouts", o.max_timeouts, 0)):
        if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
            raise NfwmError(f"slurm option {name} must be an integer >= {minimum}, got {_describe(value)}")
    if o.mem_gb is not None and not (isinstance(o.mem_gb, (int, float)) and o.mem_gb > 0):
        raise NfwmError(f"slurm option mem_gb must be a number > 0, got {_describe(o.mem_gb)}")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of `nfwm reproduce`."""
    parser.add_argument("--preset", required=True, help="quick, paper, or the path of a preset .toml")
    parser.add_argument("--runs", default="runs", help="the runs directory (default: runs)")
    parser.add_argument("--seeds", type=int, default=None, help="seeds 0..N-1 (default: the preset's sweep.seeds)")
    parser.add_argument("--experiment", action="append", dest="experiments", choices=EXPERIMENTS, default=None,
                        help="only this experiment (repeatable; default: the preset's sweep.experiments)")
    parser.add_argument("--executor", choices=("local", "slurm"), default="local",
                        help="train here (local) or as a Slurm job array (slurm); default: local")
    parser.add_argument("--jobs", type=int, default=None,
                        help="local: trainings at a time, sharing the cores (default 1); "
                             "slurm: at most this many jobs at once (default: no limit)")
    parser.add_argument("--set", action="append", dest="overrides", default=[], metavar="KEY=VALUE",
                        help="a config override for every run, e.g. train.steps=100 (repeatable)")
    parser.add_argument("--device", choices=("auto", "cpu", "cuda"), default=None,
                        help="where each run trains (default: the preset's)")
    parser.add_argument("--train-cmd", default=None, metavar="CMD",
                        help="the command that trains one run (default: this Python's `-m nfwm train`), "
                             "e.g. 'apptainer exec nfwm.sif nfwm train'")
    parser.add_argument("--no-report", action="store_true", help="do not write the report at the end")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    g = parser.add_argument_group("slurm (with --executor slurm)")
    g.add_argument("--partition", default=None, help="Slurm partition (default: the cluster's)")
    g.add_argument("--time-min", type=int, default=None, help="time limit per job in minutes (default 240); "
                   "a longer run is checkpointed and requeued")
    g.add_argument("--gpus", type=int, default=None, help="GPUs per job (default 0)")
    g.add_argument("--cpus", type=int, default=None, help="CPUs per job, also its torch threads (default 1)")
    g.add_argument("--mem-gb", type=float, default=None, help="memory per job in GB (default: the cluster's)")
    g.add_argument("--sbatch", action="append", default=[], metavar="KEY=VALUE",
                   help="a further sbatch option, e.g. account=lab or qos=high (repeatable)")
    g.add_argument("--setup", action="append", default=[], metavar="CMD",
                   help="a shell line each job runs first, e.g. 'module load cuda' (repeatable)")
    g.add_argument("--max-timeouts", type=int, default=None,
                   help="requeues of a job that reaches its time limit (default 10)")


_SLURM_FLAGS = {"partition": "--partition", "time_min": "--time-min", "gpus": "--gpus", "cpus": "--cpus",
                "mem_gb": "--mem-gb", "sbatch": "--sbatch", "setup": "--setup", "max_timeouts": "--max-timeouts"}


def main(args: argparse.Namespace) -> int:
    """Run `nfwm reproduce` from parsed arguments; returns the exit status."""
    given = {k: getattr(args, k) for k in _SLURM_FLAGS if getattr(args, k) not in (None, [])}
    if args.executor != "slurm" and given:
        raise NfwmError(f"{_SLURM_FLAGS[next(iter(given))]} is an option of --executor slurm")
    sbatch = {}
    for text in given.pop("sbatch", []):
        key, sep, value = text.partition("=")
        key = key.strip().lstrip("-")
        if not sep or not key:
            raise NfwmError(f"--sbatch {text!r} must look like KEY=VALUE, e.g. account=lab")
        sbatch[key] = value.strip()
    opts = SlurmOptions(**given, sbatch=sbatch)
    train_cmd = shlex.split(args.train_cmd) if args.train_cmd else None
    if args.train_cmd is not None and not train_cmd:
        raise NfwmError("--train-cmd is empty")
    result = reproduce(args.preset, args.runs, seeds=args.seeds, executor=args.executor, jobs=args.jobs,
                       overrides=args.overrides, slurm=opts, report=not args.no_report,
                       experiments=args.experiments, device=args.device, train_cmd=train_cmd,
                       progress=not args.no_progress)
    return result.returncode


def _cli(argv: list[str] | None = None) -> int:
    """`python -m nfwm.sweep ...`, the same as `nfwm reproduce ...`."""
    parser = argparse.ArgumentParser(prog="nfwm reproduce",
                                     description="Every run of a preset's grid, then the report.")
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return main(args)
    except NfwmError as exc:
        print(f"nfwm: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    # Through the imported module, not __main__: Slurm jobs unpickle `nfwm.sweep.SlurmRun`.
    from nfwm.sweep import _cli as _module_cli

    sys.exit(_module_cli())
