"""The `nfwm` command.

    nfwm preview WORLD --out FILE.gif     animate a few episodes of a world, frames and masks
    nfwm models                           parameter counts of every world model
    nfwm train ...                        one run: experiment x world x model x seed
    nfwm report RUNS_DIR                  results.json, results_macros.tex, report.md, figures
    nfwm reproduce --preset quick         the whole grid of runs, then the report
    nfwm animate RUN_DIR --out FILE.gif   the field's channels, prediction and truth over a rollout
    nfwm serve [RUN_DIR]                  a live page: launch a ball or drive the arm, watch the field predict

Errors a user can fix print one line and exit with status 2. Building the parser imports
neither torch nor SciPy (the arguments of the commands defined elsewhere are in nfwm.cli_args):
each command imports what it runs when it runs.
"""

from __future__ import annotations

import argparse
import sys

from . import __version__
from .cli_args import (
    WORLD_NAMES,
    add_animate_arguments,
    add_report_arguments,
    add_reproduce_arguments,
    add_serve_arguments,
)
from .io import NfwmError


def _check_preview_args(args) -> None:
    for flag, value, minimum in (("episodes", args.episodes, 1), ("scale", args.scale, 1), ("fps", args.fps, 1)):
        if value < minimum:
            raise NfwmError(f"--{flag} {value} is out of range: give an integer >= {minimum}")
    if args.steps < 0:
        raise NfwmError(f"--steps {args.steps} is out of range: give an integer >= 1 (or 0 for the world's default)")


def cmd_preview(args) -> int:
    from . import viz

    _check_preview_args(args)
    viz.check_animation_path(args.out)

    from .data import generate
    from .worlds import make_world

    world = make_world(args.world)
    steps = args.steps or (world.params.episode_steps if hasattr(world.params, "episode_steps") else 50)
    rollout = generate(world, args.episodes, steps, args.seed, "babbling" if world.action_dim else None)
    frames = rollout.frames[:, :, 0].numpy()  # (E, T, H, W)
    masks = rollout.masks.numpy()  # (E, T, K, H, W)
    images = []
    for t in range(steps):
        rows = []
        for e in range(args.episodes):
            frame = viz.upscale(viz.gray(frames[e, t]), args.scale)
            mask = viz.upscale(viz.mask_image(masks[e, t], world.object_names), args.scale)
            rows.append(viz.label(viz.hstack([frame, mask]), f"{world.name}  episode {e}  step {t}"))
        images.append(viz.vstack(rows))
    path = viz.write_animation(args.out, images, fps=args.fps)
    colours = ", ".join(f"{name} {viz.colour_name(name)}" for name in world.object_names)
    print(
        f"wrote {path} ({args.episodes} episodes x {steps} steps of {world.name}; left: frame, right: masks {colours})"
    )
    return 0


def cmd_models(args) -> int:
    from .models import MODELS, build_model, count_parameters

    shapes = {"ballistic": ((1, 32, 32), 0), "puck": ((1, 32, 32), 0), "arm": ((1, 45, 120), 4)}
    print(f"{'model':<14} {'world':<10} {'frame':<12} {'parameters':>10}")
    for name in MODELS:
        for world, (shape, motors) in shapes.items():
            kwargs = {"channels": 32} if (name == "neural_field" and world == "arm") else {}
            n = count_parameters(build_model(name, frame_shape=shape, motor_dim=motors, **kwargs))
            print(f"{name:<14} {world:<10} {'x'.join(map(str, shape[1:])):<12} {n:>10,}")
    return 0


def cmd_train(args) -> int:
    import signal

    def exit_requeueable(signum, frame):
        # Outside the training loop (data generation, evaluation) there is nothing to
        # checkpoint: every file is written atomically, so stop with the requeue status.
        raise SystemExit(143)

    previous = {sig: signal.signal(sig, exit_requeueable) for sig in (signal.SIGTERM, signal.SIGUSR2)}
    try:
        return _train(args)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _train(args) -> int:
    from .config import resolve
    from .experiments import run_experiment
    from .precision import resolve_device
    from .training import TrainingInterrupted

    world = args.world or {"catching": "arm", "crowding": "balls"}.get(args.experiment, "ballistic")
    overrides = list(args.set)
    if args.device:
        overrides.append(f"train.device={args.device}")
    if args.tensorboard:
        overrides.append("train.tensorboard=true")
    notes: list[str] = []
    cfg = resolve(args.preset, args.experiment, world, args.model, args.seed, overrides, notes=notes)
    for note in notes:
        print(f"nfwm: note: {note}", file=sys.stderr)
    resolve_device(cfg.train.device)  # a device this machine lacks is refused before anything is written
    try:
        run_dir = run_experiment(cfg, args.runs, progress=not args.no_progress)
    except TrainingInterrupted as exc:
        print(f"nfwm: {exc}", file=sys.stderr)
        return exc.exit_code
    print(f"finished {run_dir} (metrics in {run_dir / 'metrics.json'})")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="nfwm", description="Neural fields as world models.")
    parser.add_argument("--version", action="version", version=f"nfwm {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("preview", help="animate a few episodes of a world (frames and masks)")
    p.add_argument("world", choices=WORLD_NAMES)
    p.add_argument("--out", required=True, help="output file, .gif or .mp4")
    p.add_argument("--episodes", type=int, default=4, help="episodes, one row each (>= 1)")
    p.add_argument("--steps", type=int, default=0, help="steps per episode (0: the world's default)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scale", type=int, default=4, help="pixel upscaling factor (>= 1)")
    p.add_argument("--fps", type=int, default=12, help="frames per second (>= 1)")
    p.set_defaults(func=cmd_preview)

    p = sub.add_parser("models", help="parameter counts of every world model")
    p.set_defaults(func=cmd_models)

    p = sub.add_parser("train", help="run or resume one run (experiment x world x model x seed)")
    p.add_argument("--experiment", choices=("prediction", "catching", "crowding"), default="prediction")
    p.add_argument(
        "--world",
        choices=WORLD_NAMES,
        default=None,
        help="prediction: ballistic or puck (default ballistic); catching: arm; crowding: balls",
    )
    p.add_argument("--model", default="neural_field", help="neural_field, vae_lstm, conv_lstm (catching also: physics)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--preset", default="quick", help="quick, paper, or the path of a TOML preset")
    p.add_argument("--runs", default="runs", help="root directory of the run directories")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config value, e.g. --set train.lr=1e-3 (repeatable)",
    )
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default=None)
    p.add_argument("--tensorboard", action="store_true", help="also log to TensorBoard (train.tensorboard=true)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (logs still go to metrics.jsonl)")
    p.set_defaults(func=cmd_train)

    # The remaining commands live beside what they run, imported when they run.
    for name, module, add_arguments, help_text in (
        (
            "report",
            "nfwm.analysis.report",
            add_report_arguments,
            "results.json, results_macros.tex, report.md and figures from a runs directory",
        ),
        (
            "reproduce",
            "nfwm.sweep",
            add_reproduce_arguments,
            "run every experiment x model x seed of a preset, then the report",
        ),
        (
            "animate",
            "nfwm.animate",
            add_animate_arguments,
            "the field's channels, prediction and truth over a rollout, as GIF or MP4",
        ),
        (
            "serve",
            "nfwm.serve",
            add_serve_arguments,
            "a live page on 127.0.0.1: launch a ball or drive the arm and watch the field predict",
        ),
    ):
        p = sub.add_parser(name, help=help_text)
        p.set_defaults(func=_lazy_main(module))
        add_arguments(p)
    return parser


def _lazy_main(module: str):
    def run(args):
        import importlib

        return importlib.import_module(module).main(args)

    return run


def _user_errors() -> tuple[type[Exception], ...]:
    """The exceptions printed as one line: NfwmError, and a world's ParamError once the worlds are imported
    (a ParamError can only come from them, and importing them here would import torch)."""
    base = sys.modules.get("nfwm.worlds.base")
    return (NfwmError, base.ParamError) if base is not None else (NfwmError,)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except _user_errors() as exc:
        print(f"nfwm: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("nfwm: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
