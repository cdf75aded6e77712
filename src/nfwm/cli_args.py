"""The arguments of `nfwm report`, `nfwm reproduce`, `nfwm animate` and `nfwm serve`, defined without importing
torch or SciPy, so that `nfwm --help` and `nfwm COMMAND --help` answer at once.

Each command runs in the module beside what it runs (nfwm.analysis.report, nfwm.sweep.reproduce,
nfwm.animate, nfwm.serve); its `add_arguments` calls the function here. The names below repeat those of the
heavy modules, and tests/test_cli.py checks that they agree.
"""

from __future__ import annotations

import argparse

from .config import EXPERIMENTS

WORLD_NAMES = ("ballistic", "puck", "arm", "balls")
"""nfwm.worlds.WORLD_NAMES."""
PRETRAINED = ("ballistic", "arm")
"""nfwm.animate.PRETRAINED: the shipped checkpoints."""
N_BOOT = 10_000
"""nfwm.analysis.experiments.N_BOOT: bootstrap resamples for the report's CIs."""


def add_report_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments of `nfwm report`."""
    parser.add_argument("runs_dir", help="root of the run directories (runs/<experiment>/<world>/<model>/seed<k>)")
    parser.add_argument("--out", default=None, help="output directory (default: RUNS_DIR/report)")
    parser.add_argument(
        "--seeds", type=int, default=None, help="seeds 0..N-1 are expected in every group (default: every seed found)"
    )
    parser.add_argument("--no-figures", action="store_true", help="write the numbers only")
    parser.add_argument("--n-boot", type=int, default=N_BOOT, help="bootstrap resamples for the CIs")


def add_reproduce_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of `nfwm reproduce`."""
    parser.add_argument("--preset", required=True, help="quick, paper, or the path of a preset .toml")
    parser.add_argument("--runs", default="runs", help="the runs directory (default: runs)")
    parser.add_argument("--seeds", type=int, default=None, help="seeds 0..N-1 (default: the preset's sweep.seeds)")
    parser.add_argument(
        "--experiment",
        action="append",
        dest="experiments",
        choices=EXPERIMENTS,
        default=None,
        help="only this experiment (repeatable; default: the preset's sweep.experiments)",
    )
    parser.add_argument(
        "--executor",
        choices=("local", "slurm"),
        default="local",
        help="train here (local) or as a Slurm job array (slurm); default: local",
    )
    parser.add_argument(
        "--jobs",
        type=int,
        default=None,
        help="local: trainings at a time, sharing the cores (default 1); "
        "slurm: at most this many jobs at once (default: no limit)",
    )
    parser.add_argument(
        "--set",
        action="append",
        dest="overrides",
        default=[],
        metavar="KEY=VALUE",
        help="a config override for every run, e.g. train.steps=100 (repeatable)",
    )
    parser.add_argument(
        "--device", choices=("auto", "cpu", "cuda"), default=None, help="where each run trains (default: the preset's)"
    )
    parser.add_argument(
        "--train-cmd",
        default=None,
        metavar="CMD",
        help="the command that trains one run (default: this Python's `-m nfwm train`), "
        "e.g. 'apptainer exec nfwm.sif nfwm train'",
    )
    parser.add_argument("--no-report", action="store_true", help="do not write the report at the end")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    g = parser.add_argument_group("slurm (with --executor slurm)")
    g.add_argument("--partition", default=None, help="Slurm partition (default: the cluster's)")
    g.add_argument(
        "--time-min",
        type=int,
        default=None,
        help="time limit per job in minutes (default 240); a longer run is checkpointed and requeued",
    )
    g.add_argument("--gpus", type=int, default=None, help="GPUs per job (default 0)")
    g.add_argument("--cpus", type=int, default=None, help="CPUs per job, also its torch threads (default 1)")
    g.add_argument("--mem-gb", type=float, default=None, help="memory per job in GB (default: the cluster's)")
    g.add_argument(
        "--sbatch",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a further sbatch option, e.g. account=lab or qos=high (repeatable)",
    )
    g.add_argument(
        "--setup",
        action="append",
        default=[],
        metavar="CMD",
        help="a shell line each job runs first, e.g. 'module load cuda' (repeatable)",
    )
    g.add_argument(
        "--max-timeouts", type=int, default=None, help="requeues of a job that reaches its time limit (default 10)"
    )


def add_animate_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments of `nfwm animate`."""
    parser.add_argument("run_dir", nargs="?", default=None, help="a run directory (runs/<exp>/<world>/<model>/seed<k>)")
    parser.add_argument(
        "--pretrained", choices=PRETRAINED, default=None, help="use a shipped checkpoint instead of a run"
    )
    parser.add_argument("--out", required=True, help="output file, .gif or .mp4")
    parser.add_argument("--sequence", type=int, default=0, help="which test sequence")
    parser.add_argument(
        "--source",
        choices=("auto", "checkpoint", "rollouts"),
        default="auto",
        help="a run's checkpoint (regenerating the test sequence) or its stored rollouts.npz",
    )
    parser.add_argument("--fps", type=int, default=10)
    parser.add_argument("--scale", type=int, default=0, help="pixel upscaling (0: automatic)")


def add_serve_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments of `nfwm serve`."""
    parser.add_argument(
        "run_dir",
        nargs="?",
        default=None,
        help="a run directory, or a runs root holding <experiment>/<world>/<model>/seed<k> "
        "(default: the shipped ballistic and arm fields)",
    )
    parser.add_argument("--pretrained", choices=PRETRAINED, default=None, help="one shipped field instead of a run")
    parser.add_argument(
        "--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1: this machine only)"
    )
    parser.add_argument("--port", type=int, default=8000, help="port (default 8000; 0: a free one)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of the server (default 1)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the balls that 'drop ball' draws")
