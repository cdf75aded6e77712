"""The `nfwm` command.

    nfwm preview WORLD --out FILE.gif     animate a few episodes of a world, frames and masks
    nfwm models                           parameter counts of every world model
    nfwm train ...                        one run: experiment x world x model x seed
    nfwm report RUNS_DIR                  results.json, results_macros.tex, report.md, figures
    nfwm reproduce --preset quick         the whole grid of runs, then the report
    nfwm animate RUN_DIR --out FILE.gif   the field's channels, prediction and truth over a rollout

Errors a user can fix print one line and exit with status 2.
"""

from __future__ import annotations

import argparse
import sys

from .io import NfwmError
from .worlds import WORLD_NAMES, ParamError


def cmd_preview(args) -> int:
    import numpy as np
    import torch

    from . import viz
    from .data import generate
    from .worlds import make_world

    world = make_world(args.world)
    steps = args.steps or (world.params.episode_steps if hasattr(world.params, "episode_steps") else 50)
    rollout = generate(world, args.episodes, steps, args.seed, "babbling" if world.action_dim else None)
    frames = rollout.frames[:, :, 0].numpy()  # (E, T, H, W)
    masks = rollout.masks.numpy()  # (E, T, K, H, W)
    images = []
    for t in range(steps):
        rows = [viz.hstack([viz.upscale(viz.gray(frames[e, t]), args.scale),
                            viz.upscale(viz.mask_image(masks[e, t]), args.scale)]) for e in range(args.episodes)]
        images.append(viz.vstack(rows))
    path = viz.write_animation(args.out, images, fps=args.fps)
    print(f"wrote {path} ({args.episodes} episodes x {steps} steps of {world.name}; left: frame, right: masks "
          f"{', '.join(world.object_names)})")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="nfwm", description="Neural fields as world models.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("preview", help="animate a few episodes of a world (frames and masks)")
    p.add_argument("world", choices=WORLD_NAMES)
    p.add_argument("--out", required=True, help="output file, .gif or .mp4")
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--steps", type=int, default=0, help="steps per episode (0: the world's default)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scale", type=int, default=4, help="pixel upscaling factor")
    p.add_argument("--fps", type=int, default=12)
    p.set_defaults(func=cmd_preview)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (NfwmError, ParamError) as exc:
        print(f"nfwm: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("nfwm: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
