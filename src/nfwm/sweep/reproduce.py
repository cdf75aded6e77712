"""`reproduce`: every unfinished run of a preset's grid, then the report; and the `nfwm reproduce` command."""

from __future__ import annotations

import argparse
import os
import shlex
import signal
import socket
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from ..config import load_preset, parse_override, resolve
from ..experiments import check_buildable, is_finished
from ..io import NfwmError
from ..models import MODELS
from ..precision import cpu_has_amx, resolve_device, resolve_precision
from .grid import _NAME, _describe, grid
from .jobs import INTERRUPTED, _Context, _usable_cpus
from .local import _run_local
from .slurm import SlurmOptions, _check_slurm_options, _run_slurm, _Stopped, _submitit


@dataclass
class SweepResult:
    """What a sweep did."""

    statuses: dict
    """Run key -> finished (before this sweep), done (trained now), failed, interrupted or not_started."""
    report: dict | None
    """The paths `write_report` wrote, or None if no report was written."""
    returncode: int
    """0: every run finished; 1: some did not; 130 (SIGINT), 143 (SIGTERM, SIGUSR2), 129 (SIGHUP): stopped."""


def _run_order(spec) -> tuple[bool, bool]:
    """Sort key of a run in the sweep's queue (see `reproduce`)."""
    takes_first_stage = getattr(MODELS.get(spec.model), "first_stage_of", None) is not None
    return spec.experiment != "catching", takes_first_stage


def _preset_arg(preset: str | Path) -> str:
    """The preset as a child process takes it: a shipped name as is, a file as an absolute path."""
    text = str(preset)
    return text if _NAME.fullmatch(text) else str(Path(text).resolve())


def _threads_override(overrides) -> int | None:
    """The train.threads an override sets (a positive integer), or None."""
    for text in overrides:
        layer = parse_override(text)
        value = layer.get("train", {}).get("threads") if isinstance(layer.get("train"), dict) else None
        if value is not None:
            return value if isinstance(value, int) and not isinstance(value, bool) and value > 0 else None
    return None


def _write_report(runs_dir: Path) -> dict | None:
    """Write the report of runs_dir and say where it is; None if the report module is not available."""
    try:
        from ..analysis.report import write_report
    except ImportError as exc:
        print(f"note: no report written: the report module is not available ({exc}); the runs are in {runs_dir}")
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


def reproduce(
    preset: str | Path,
    runs_dir: str | Path = "runs",
    seeds: int | None = None,
    executor: str = "local",
    jobs: int | None = None,
    overrides=(),
    slurm: SlurmOptions | None = None,
    report: bool = True,
    experiments=None,
    device: str | None = None,
    train_cmd=None,
    progress: bool = True,
    poll_s: float | None = None,
) -> SweepResult:
    """Run every unfinished run of the preset's grid, then write the report.

    executor "local" trains `jobs` runs at a time (default 1) in subprocesses here; "slurm"
    submits them as a job array sized by `slurm` (`jobs`: at most that many at once).
    `overrides` are `--set key=value` texts for every run; `train_cmd` replaces
    `python -m nfwm train` (a wrapper, a container). See the module docstring for the
    locking and resume guarantees.
    """
    slurm = slurm or SlurmOptions()
    _check_arguments(executor, jobs, device, slurm)
    overrides = list(overrides)
    table = load_preset(preset)
    specs = grid(table, seeds, experiments, name=f"preset {preset}")

    threads = _run_threads(overrides, executor, jobs, slurm)
    # Every run's config resolved here first: a typo in an override or the preset fails
    # now, in one line, instead of once per run in its train.log.
    configs = [resolve(preset, s.experiment, s.world, s.model, s.seed, overrides) for s in specs]
    for cfg in configs:
        check_buildable(cfg)

    runs = Path(runs_dir).resolve()
    runs.mkdir(parents=True, exist_ok=True)
    cmd = list(train_cmd) if train_cmd else [sys.executable, "-m", "nfwm", "train"]
    ctx = _Context(str(runs), _preset_arg(preset), overrides, cmd, device, threads, executor)
    finished = [s for s in specs if is_finished(s.run_dir(runs))]
    # The long catching runs first, so the short prediction runs fill the last workers' tail; last
    # the runs of a model that can take its first stage from another model's runs (the pixel
    # VAE-LSTM's VAE, from the stage cache), when those have trained it.
    todo = sorted((s for s in specs if not is_finished(s.run_dir(runs))), key=_run_order)
    print(
        f"sweep of preset {preset}: {len(specs)} runs in {runs}, {len(finished)} finished, {len(todo)} to run"
        + (f" ({jobs or 1} at a time, {threads} thread(s) each)" if executor == "local" and todo else "")
    )
    config_of = {s.key: cfg for s, cfg in zip(specs, configs)}
    arithmetic = _arithmetic([config_of[s.key] for s in todo], device) if executor == "local" and todo else None
    if arithmetic:
        print(arithmetic["line"])
    ctx.log({**_sweep_start_event(preset, executor, jobs, specs, finished, todo, overrides), "arithmetic": arithmetic})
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
        print(
            "stopped: the submitted Slurm jobs keep running (squeue shows them, scancel stops them); "
            "run the same command again to wait for them",
            file=sys.stderr,
        )
        ctx.log(
            {
                "event": "sweep_end",
                "returncode": 128 + stop.signum,
                "wall_s": round(time.monotonic() - t0, 3),
                "pid": os.getpid(),
            }
        )
        return SweepResult(statuses, None, 128 + stop.signum)
    statuses.update(done)
    return _finish(ctx, len(specs), statuses, stopped, t0, report)


def _run_threads(overrides: list, executor: str, jobs: int | None, slurm: SlurmOptions) -> int:
    """The threads of each run: a `train.threads=` override, else the usable CPUs shared by the
    `jobs` local runs (Slurm: the CPUs of a task), which is then put first in `overrides`."""
    user_threads = _threads_override(overrides)
    if executor == "local":
        threads = user_threads or max(1, _usable_cpus() // (jobs or 1))
    else:
        threads = user_threads or slurm.cpus
    if user_threads is None:
        overrides.insert(0, f"train.threads={threads}")
    return threads


def _arithmetic(configs, device: str | None) -> dict:
    """The arithmetic the local runs train in ({"precisions", "cpu_has_amx", "line"}), and why: with
    train.precision "auto", bfloat16 on a CPU with AMX tiles and float32 elsewhere, where the runs
    take several times as long (docs/performance.md, section 7)."""
    devices = [resolve_device(device or c.train.device) for c in configs]
    precisions = sorted({resolve_precision(c.train.precision, d) for c, d in zip(configs, devices)})
    on_cpu = any(d.type == "cpu" for d in devices)
    auto_on_cpu = on_cpu and any(c.train.precision == "auto" for c in configs)
    amx = cpu_has_amx() if on_cpu else None
    line = f"training arithmetic: {' and '.join(precisions)}"
    if auto_on_cpu and amx:
        line += " (train.precision=auto: bfloat16 autocast, as this CPU has AMX tiles)"
    elif auto_on_cpu:
        line += (
            " (train.precision=auto keeps float32: this CPU has no AMX tiles, so bfloat16 would be emulated;"
            " the runs take several times as long as on a CPU with them, docs/performance.md section 7)"
        )
    return {"precisions": precisions, "cpu_has_amx": amx, "line": line}


def _sweep_start_event(preset, executor: str, jobs: int | None, specs, finished, todo, overrides) -> dict:
    """The sweep.jsonl line that opens a sweep: the preset, executor, run counts, overrides, host and pid."""
    return {
        "event": "sweep_start",
        "preset": str(preset),
        "executor": executor,
        "jobs": jobs,
        "runs": len(specs),
        "finished": len(finished),
        "to_run": len(todo),
        "overrides": overrides,
        "host": socket.gethostname(),
        "pid": os.getpid(),
    }


def _check_arguments(executor: str, jobs: int | None, device: str | None, slurm: SlurmOptions) -> None:
    """One-line errors for reproduce's arguments, before anything is written."""
    if executor not in ("local", "slurm"):
        raise NfwmError(f"unknown executor {executor!r}: choose local or slurm")
    if jobs is not None and (isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1):
        raise NfwmError(f"jobs must be an integer >= 1, got {_describe(jobs)}")
    if device is not None and device not in ("auto", "cpu", "cuda"):
        raise NfwmError(f"device must be auto, cpu or cuda, got {device!r}")
    if executor == "slurm":
        _check_slurm_options(slurm)
        _submitit()  # a missing submitit fails before anything is written


def _finish(ctx: _Context, n_runs: int, statuses: dict, stopped: int, t0: float, report: bool) -> SweepResult:
    """The end of a sweep that was not stopped mid-submission: its summary, its log line, the report."""
    runs = Path(ctx.runs_dir)
    unfinished = {k: v for k, v in statuses.items() if v not in ("finished", "done")}
    # Stopped by a signal: the shell's 128 + N, and 143 (requeue-able) for a scheduler's SIGUSR2.
    returncode = (INTERRUPTED if stopped == signal.SIGUSR2 else 128 + stopped) if stopped else int(bool(unfinished))
    counts = {v: sum(1 for s in statuses.values() if s == v) for v in sorted(set(statuses.values()))}
    print(
        f"sweep: {n_runs} runs: "
        + ", ".join(f"{n} {status}" for status, n in counts.items())
        + f" ({time.monotonic() - t0:.1f} s)"
    )
    ctx.log(
        {
            "event": "sweep_end",
            "returncode": returncode,
            "counts": counts,
            "wall_s": round(time.monotonic() - t0, 3),
            "pid": os.getpid(),
        }
    )
    paths = None
    if stopped:
        print(
            f"stopped by {signal.Signals(stopped).name}: {len(unfinished)} run(s) did not finish; "
            f"run the same command again to resume them"
        )
    elif unfinished:
        print(
            f"not writing the report: {len(unfinished)} run(s) did not finish; fix them and run the same "
            f"command again (finished runs are skipped), or `nfwm report {runs}` for a partial report"
        )
    elif report:
        paths = _write_report(runs)
    return SweepResult(statuses, paths, returncode)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of `nfwm reproduce` (defined in nfwm.cli_args, with the other commands' arguments)."""
    from ..cli_args import add_reproduce_arguments

    add_reproduce_arguments(parser)


_SLURM_FLAGS = {
    "partition": "--partition",
    "time_min": "--time-min",
    "gpus": "--gpus",
    "cpus": "--cpus",
    "mem_gb": "--mem-gb",
    "sbatch": "--sbatch",
    "setup": "--setup",
    "max_timeouts": "--max-timeouts",
}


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
    result = reproduce(
        args.preset,
        args.runs,
        seeds=args.seeds,
        executor=args.executor,
        jobs=args.jobs,
        overrides=args.overrides,
        slurm=opts,
        report=not args.no_report,
        experiments=args.experiments,
        device=args.device,
        train_cmd=train_cmd,
        progress=not args.no_progress,
    )
    return result.returncode


def _cli(argv: list[str] | None = None) -> int:
    """`python -m nfwm.sweep ...`, the same as `nfwm reproduce ...`."""
    parser = argparse.ArgumentParser(
        prog="nfwm reproduce", description="Every run of a preset's grid, then the report."
    )
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return main(args)
    except NfwmError as exc:
        print(f"nfwm: error: {exc}", file=sys.stderr)
        return 2
