"""The Slurm executor: a submitit job array, one run per job, requeued on a time limit or a preemption.

submitit (`pip install nfwm[slurm]`) is imported only when a sweep uses this executor.
"""

from __future__ import annotations

import contextlib
import getpass
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from ..experiments import is_finished
from ..io import NfwmError
from ..runs import SUBMITIT_DIR
from .grid import RunSpec, _describe
from .jobs import INTERRUPTED, _Context, _end, _is_locked, _Running, _start, _try_lock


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


def _check_slurm_options(o: SlurmOptions) -> None:
    """A one-line NfwmError for an option of a Slurm job out of its range."""
    for name, value, minimum in (
        ("time_min", o.time_min, 1),
        ("gpus", o.gpus, 0),
        ("cpus", o.cpus, 1),
        ("max_timeouts", o.max_timeouts, 0),
    ):
        if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
            raise NfwmError(f"slurm option {name} must be an integer >= {minimum}, got {_describe(value)}")
    if o.mem_gb is not None and not (isinstance(o.mem_gb, (int, float)) and o.mem_gb > 0):
        raise NfwmError(f"slurm option mem_gb must be a number > 0, got {_describe(o.mem_gb)}")


class _Stopped(Exception):
    """The Slurm driver was stopped by a signal; its jobs keep running."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


def _submitit():
    """The submitit module, or an NfwmError saying how to install it."""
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
        """This Slurm job's id (array_task for an array) and restart count, for the log."""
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
        """Stop the training at a checkpoint, log the run as requeued and return this job to resubmit."""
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
            self.ctx.log(
                {
                    "event": "end",
                    "run": r.spec.key,
                    "status": "requeued",
                    "returncode": rc,
                    "wall_s": round(time.monotonic() - r.started, 3),
                    "log": str(r.log_path),
                    "host": socket.gethostname(),
                    **self._job_ids(),
                }
            )
            os.close(r.lock_fd)
            self._running = None
        return DelayedSubmission(SlurmRun(self.ctx, self.spec, self.grace_s), *args, **kwargs)


def _slurm_executor(ctx: _Context, opts: SlurmOptions, jobs: int | None):
    """A submitit SlurmExecutor whose jobs are sized by opts, at most `jobs` of them running at once."""
    submitit = _submitit()
    folder = Path(opts.folder) if opts.folder else Path(ctx.runs_dir) / SUBMITIT_DIR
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
    return executor


def _has_accounting() -> bool:
    """Whether sacct works on this cluster. Without accounting it only fails, noisily, so the driver
    then asks submitit nothing that calls it (`_ended`) and tells from squeue which jobs left."""
    try:
        out = subprocess.run(
            ["sacct", "-n", "-X", "-j", "1", "-o", "JobID"], capture_output=True, text=True, timeout=60
        )
        works = out.returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        works = False
    if not works:
        print("note: sacct does not work on this cluster (no accounting): following the jobs with squeue")
    return works


def _ended(job, accounting: bool) -> bool:
    """Whether a submitted job has ended. With accounting, submitit's `job.done()`; without, its
    result file only (`job.done()` would also ask sacct): a job that died without one is found
    from squeue (`_settle_vanished`)."""
    if accounting:
        return job.done()
    folder = job.paths.folder
    with contextlib.suppress(OSError):
        folder.chmod(folder.stat().st_mode)  # refreshes a network file system's view of it, as job.done() does
    return job.paths.result_pickle.exists()


def _squeue_ids() -> set[str] | None:
    """Ids (array tasks expanded) of this user's jobs in the queue, or None if squeue fails."""
    try:
        out = subprocess.run(
            ["squeue", "-h", "-r", "-o", "%i", "-u", getpass.getuser()], capture_output=True, text=True, timeout=60
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    return set(out.stdout.split()) if out.returncode == 0 else None


def _run_slurm(
    ctx: _Context, todo: list[RunSpec], opts: SlurmOptions, jobs: int | None, progress: bool, poll_s: float
) -> tuple[dict, int]:
    """Submit the unfinished runs as a job array and wait; returns ({run key: status}, 0)."""
    from tqdm import tqdm

    executor = _slurm_executor(ctx, opts, jobs)
    accounting = _has_accounting()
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
            ctx.log(
                {
                    "event": "end",
                    "run": key,
                    "status": status,
                    "why": why,
                    "log": log,
                    "slurm_job": job.job_id,
                    "by": "driver",
                }
            )
        if status not in ("done", "finished"):
            tqdm.write(f"{status.upper()} {key} ({why}): see {log}", file=sys.stderr)
        bar.update()

    def show(submitted: dict) -> None:
        bar.set_postfix(queued=len(submitted), failed=sum(s == "failed" for s in statuses.values()), refresh=False)

    try:
        while queue:
            ready, queue = _ready(ctx, queue, settle)
            if not ready:
                if queue:
                    time.sleep(poll_s)
                continue
            submitted = _submit(ctx, executor, ready)
            array_id = next(iter(submitted.values())).job_id.split("_")[0]
            tqdm.write(
                f"submitted {len(submitted)} job(s) as Slurm job array {array_id} "
                f"(logs in {Path(executor.folder).parent}); waiting"
            )
            queue += _wait(submitted, accounting, settle, show, poll_s)
    except KeyboardInterrupt:
        raise _Stopped(stopped_by[0] if stopped_by else signal.SIGINT) from None
    finally:
        bar.close()
        for s, handler in previous.items():
            signal.signal(s, handler)
    return statuses, 0


def _ready(ctx: _Context, queue: list[RunSpec], settle) -> tuple[list[RunSpec], list[RunSpec]]:
    """The runs of queue to submit now and those another process holds; settles the finished ones."""
    ready, held = [], []
    for spec in queue:
        if _is_locked(spec.run_dir(ctx.runs_dir)):
            held.append(spec)
        elif is_finished(spec.run_dir(ctx.runs_dir)):
            settle(spec.key, "finished")
        else:
            ready.append(spec)
    return ready, held


def _submit(ctx: _Context, executor, ready: list[RunSpec]) -> dict:
    """Submit one job per run as one job array; returns {RunSpec: submitit job}."""
    try:
        with executor.batch():
            return {spec: executor.submit(SlurmRun(ctx, spec)) for spec in ready}
    except Exception as exc:  # sbatch refused: a bad partition, time or option
        raise NfwmError(f"sbatch refused the job array: {str(exc).strip().splitlines()[-1]}") from None


def _wait(submitted: dict, accounting: bool, settle, show, poll_s: float) -> list[RunSpec]:
    """Wait for every submitted job and settle its run; returns the runs another sweep took first."""
    busy = []
    missing: dict[RunSpec, int] = {}
    last_queue_check = time.monotonic()
    while submitted:
        for spec, job in list(submitted.items()):
            if not _ended(job, accounting):
                continue
            del submitted[spec]
            try:
                result = job.result()
            except Exception as exc:  # the job died outside the training: see its Slurm logs
                first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
                settle(spec.key, "failed", first, f"{job.paths.stderr} and {job.paths.stdout}", job)
                continue
            if result.get("status") == "busy":
                busy.append(spec)  # another sweep took it first: wait for it
            else:
                for key, r in result["runs"].items():
                    settle(key, r["status"], r.get("why", ""), r.get("log", ""))
        if submitted and time.monotonic() - last_queue_check > 30:
            last_queue_check = time.monotonic()
            _settle_vanished(submitted, accounting, missing, settle)
        show(submitted)
        if submitted:
            time.sleep(poll_s)
    return busy


def _settle_vanished(submitted: dict, accounting: bool, missing: dict, settle) -> None:
    """Without accounting (no sacct) submitit cannot tell that a job died without a result; a job
    that has left the queue twice in a row without one has: settle it as failed."""
    ids = _squeue_ids()
    for spec, job in list(submitted.items()):
        # job.state asks sacct: only with accounting (without it every job is UNKNOWN to submitit).
        if ids is None or (accounting and job.state.upper() != "UNKNOWN") or job.job_id in ids:
            missing.pop(spec, None)
            continue
        missing[spec] = missing.get(spec, 0) + 1
        if missing[spec] >= 2 and not job.paths.result_pickle.exists():
            del submitted[spec]
            why = f"Slurm job {job.job_id} ended without a result: cancelled or killed"
            settle(spec.key, "failed", why, f"{job.paths.stderr} and {job.paths.stdout}", job)
