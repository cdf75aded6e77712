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

The modules, by concern:

    grid        RunSpec, the [sweep] table (`sweep_settings`) and the grid of runs
    jobs        one run's job: its lock, its `nfwm train` process, its lines in sweep.jsonl
    local       the local executor
    slurm       the Slurm executor (submitit, imported only when it is used)
    reproduce   `reproduce` and the `nfwm reproduce` command (`add_arguments`, `main`)
"""

from .grid import CATCHING_WORLD, SWEEP_DEFAULTS, RunSpec, _check_names, grid, sweep_settings
from .jobs import INTERRUPTED, _Context, _is_locked, _start, _try_lock, _usable_cpus
from .reproduce import SweepResult, _cli, add_arguments, main, reproduce
from .slurm import SlurmOptions, SlurmRun

__all__ = [
    "CATCHING_WORLD",
    "INTERRUPTED",
    "SWEEP_DEFAULTS",
    "RunSpec",
    "SlurmOptions",
    "SlurmRun",
    "SweepResult",
    "add_arguments",
    "grid",
    "main",
    "reproduce",
    "sweep_settings",
]
# The private names above are re-exported for the tests and tools that reach into one run's job.
__all__ += ["_Context", "_check_names", "_cli", "_is_locked", "_start", "_try_lock", "_usable_cpus"]
