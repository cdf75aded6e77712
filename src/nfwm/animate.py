"""`nfwm animate`: watch a world model predict, its field's channels beside its prediction and the truth.

Each animation frame shows one step t of a rollout, left to right:

    field channels   every channel of the state h_{t+1} in a grid (orange positive, green
                     negative, each channel on one scale for the whole rollout so that its
                     activity can be followed; for the arm the first row holds the 4
                     motor-gated channels)
    prediction       the model's frame I^_{t+1}, above
    truth            the true frame t+1, below

and above them a bar, blue while the model observes (t < n_observed) and red once it runs
blind, filled up to the current step. Sources, in order of preference:

    RUN_DIR             its world model checkpoint (world_model/checkpoint.pt or checkpoint.pt)
                        on a test sequence regenerated from the run's config.toml (the
                        held-out set of nfwm.data.TEST_SEED, made by the experiments' own
                        call, so sequence k is the run's k-th test sequence);
                        without a checkpoint, its rollouts.npz (channels only if stored)
    --pretrained NAME   a small shipped checkpoint, src/nfwm/pretrained/<NAME>.pt, trained with
                        the quick preset, on a test sequence from its own config

Models whose state is not a stack of maps (the VAE-LSTM's latent vector) are shown
without the channel grid.
"""

from __future__ import annotations

import math
from importlib import resources
from pathlib import Path

import numpy as np
import torch

from . import viz
from .io import NfwmError

PRETRAINED = ("ballistic", "arm")
OBSERVED_COLOUR = np.array([70, 130, 230], np.uint8)
BLIND_COLOUR = np.array([220, 60, 60], np.uint8)
BAR_PX = 4


def pretrained_path(name: str) -> Path:
    """The shipped checkpoint of `name`, or an NfwmError saying it is not shipped."""
    if name not in PRETRAINED:
        raise NfwmError(f"unknown pretrained model {name!r}: choose one of {', '.join(PRETRAINED)}")
    path = Path(str(resources.files("nfwm") / "pretrained" / f"{name}.pt"))
    if not path.is_file():
        raise NfwmError(
            f"no pretrained checkpoint {name!r} is shipped with this install ({path} is absent): "
            f"train one (nfwm train --preset quick ...) and pass its run directory instead"
        )
    return path


def find_checkpoint(run_dir: Path) -> Path | None:
    """The world model checkpoint of a run directory (`nfwm.checkpoint.find`), if it has one."""
    from . import checkpoint

    try:
        return checkpoint.find(run_dir)
    except NfwmError:
        return None


def test_sequence(cfg, index: int = 0):
    """Sequence `index` of the held-out test set the experiments evaluate on, regenerated from
    the config: frames (1, T, 1, H, W), motors (1, T, M) or None, and n_observed."""
    from .data import TEST_SEED, dataset

    if not 0 <= index < cfg.data.n_test:
        raise NfwmError(f"--sequence {index} is out of range: the test set has data.n_test={cfg.data.n_test} sequences")
    # The experiments' own call: the arm's babbling draws depend on how many sequences are
    # simulated together, so only the whole test set gives back the same sequences.
    _, r = dataset(cfg.world, cfg.data.n_test, cfg.data.seq_len, TEST_SEED, cfg.data.world)
    motors = None if r.motors is None else r.motors[index : index + 1]
    return r.frames[index : index + 1], motors, cfg.data.n_observed


@torch.no_grad()
def model_rollout(model, frames: torch.Tensor, motors: torch.Tensor | None, n_observed: int):
    """One rollout: truth (T, H, W), preds (T-1, H, W) and the state maps (T-1, C, H, W) or None."""
    model.eval()
    dtype = next(model.parameters()).dtype
    frames = frames.to(dtype)
    motors = None if motors is None else motors.to(dtype)
    preds, states = model.rollout(frames, motors, n_observed, return_states=True)
    H, W = frames.shape[-2:]
    maps = states[0].float().numpy() if states.dim() == 5 and tuple(states.shape[-2:]) == (H, W) else None
    return frames[0, :, 0].float().numpy(), preds[0, :, 0].float().numpy(), maps


def channel_grid(maps: np.ndarray, scales: np.ndarray, cols: int) -> np.ndarray:
    """(C, H, W) maps -> one (rows*H, cols*W, 3) uint8 grid, channel c on its own scale."""
    cells = [viz.signed(m, float(s)) for m, s in zip(maps, scales)]
    H, W = maps.shape[1:]
    blank = np.full((H, W, 3), 30, np.uint8)
    cells += [blank] * (-len(cells) % cols)
    return viz.vstack([viz.hstack(cells[i : i + cols], gap=1) for i in range(0, len(cells), cols)], gap=1)


def label(img: np.ndarray, texts: list[tuple[int, str]]) -> np.ndarray:
    """Write short texts at x offsets on a dark strip above img (Pillow's default font). A text too
    wide for the picture keeps only its part before a double space (the rest is a gloss)."""
    from PIL import Image, ImageDraw

    strip = np.full((14, img.shape[1], 3), 20, np.uint8)
    canvas = Image.fromarray(np.concatenate([strip, img], axis=0))
    draw = ImageDraw.Draw(canvas)
    for x, text in texts:
        if x + 2 + draw.textlength(text) > img.shape[1]:
            text = text.split("  ")[0]
        draw.text((x + 2, 1), text, fill=(235, 235, 235))
    return np.asarray(canvas)


def compose(
    truth: np.ndarray, preds: np.ndarray, maps: np.ndarray | None, n_observed: int, scale: int = 0
) -> list[np.ndarray]:
    """The animation frames (H', W', 3) uint8 of one rollout; preds[t] and maps[t] predict truth[t + 1].

    scale: pixel upscaling (0 picks one that makes the picture at least about 360 px tall).
    """
    T1, H, W = preds.shape
    cols = max(1, math.ceil(math.sqrt(maps.shape[1] * H / W))) if maps is not None else 0
    scales = np.abs(maps).max(axis=(0, 2, 3)) if maps is not None else None  # (C,) one scale per channel
    grid_h = (math.ceil(maps.shape[1] / cols) * (H + 1) - 1) if maps is not None else 2 * H
    f = max(1, (grid_h - 2) // (2 * H))  # prediction and truth, stacked, about as tall as the grid
    body_h = max(grid_h, 2 * f * H + 2)
    s = scale if scale > 0 else max(1, 360 // body_h)
    out = []
    for t in range(T1):
        column = viz.vstack([viz.upscale(viz.gray(preds[t]), f), viz.upscale(viz.gray(truth[t + 1]), f)])
        grid = [channel_grid(maps[t], scales, cols)] if maps is not None else []
        body = viz.upscale(viz.hstack(grid + [column], gap=3), s)
        blind = t >= n_observed
        bar = np.full((BAR_PX * s, body.shape[1], 3), 45, np.uint8)
        bar[:, : max(1, round(body.shape[1] * (t + 1) / T1))] = BLIND_COLOUR if blind else OBSERVED_COLOUR
        img = np.concatenate([bar, body], axis=0)
        x_col = (grid[0].shape[1] + 3) * s if grid else 0
        texts = ([(0, "field channels")] if maps is not None else []) + [
            (x_col, f"{'blind' if blind else 'observed'} {t + 1}/{T1}  pred / truth")
        ]
        out.append(label(img, texts))
    return out


def animate_model(
    model,
    frames: torch.Tensor,
    motors: torch.Tensor | None,
    n_observed: int,
    out: str | Path,
    fps: int = 10,
    scale: int = 0,
) -> Path:
    """Roll `model` out on one sequence frames (1, T, 1, H, W) and write the animation to `out`."""
    truth, preds, maps = model_rollout(model, frames, motors, n_observed)
    return viz.write_animation(out, compose(truth, preds, maps, n_observed, scale), fps=fps)


def animate_checkpoint(path: Path, out: str | Path, cfg=None, sequence: int = 0, fps: int = 10, scale: int = 0) -> Path:
    """A checkpoint's model on test sequence `sequence` of its config (or of `cfg`)."""
    from . import checkpoint

    model = checkpoint.load_model(path)
    cfg = cfg if cfg is not None else checkpoint.load_config(path)
    frames, motors, n_obs = test_sequence(cfg, sequence)
    return animate_model(model, frames, motors, n_obs, out, fps, scale)


def animate_rollouts(path: Path, out: str | Path, sequence: int = 0, fps: int = 10, scale: int = 0) -> Path:
    """A stored rollouts.npz: its truth, predictions and, where stored, motor-gated channels."""
    with np.load(path) as z:
        if "preds" not in z.files or "frames" not in z.files:
            raise NfwmError(f"{path} holds no predictions (keys: {', '.join(z.files)}): nothing to animate")
        k = len(z["preds"])
        if not 0 <= sequence < k:
            raise NfwmError(f"--sequence {sequence} is out of range: {path} stores {k} sequences")
        maps = z["motor_channels"][sequence] if "motor_channels" in z.files else None
        frames = [z["frames"][sequence], z["preds"][sequence], maps, int(z["n_observed"])]
    return viz.write_animation(out, compose(*frames, scale=scale), fps=fps)


def animate_run(
    run_dir: str | Path, out: str | Path, sequence: int = 0, fps: int = 10, scale: int = 0, source: str = "auto"
) -> Path:
    """A run directory: its checkpoint on a regenerated test sequence, else its rollouts.npz."""
    from .config import load_config

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise NfwmError(f"run directory {run_dir} does not exist")
    ckpt = find_checkpoint(run_dir)
    if source in ("auto", "checkpoint") and ckpt is not None:
        # The run's config.toml names the world and its test set (the checkpoint's own config otherwise).
        cfg = load_config(run_dir / "config.toml") if (run_dir / "config.toml").exists() else None
        return animate_checkpoint(ckpt, out, cfg, sequence, fps, scale)
    if source == "checkpoint":
        raise NfwmError(f"{run_dir} has no world model checkpoint (world_model/checkpoint.pt or checkpoint.pt)")
    if (run_dir / "rollouts.npz").exists():
        return animate_rollouts(run_dir / "rollouts.npz", out, sequence, fps, scale)
    raise NfwmError(f"{run_dir} has neither a world model checkpoint nor rollouts.npz: nothing to animate")


# --------------------------------------------------------------------------- command line


def add_arguments(parser) -> None:
    """The arguments of `nfwm animate` (defined in nfwm.cli_args, which imports no torch)."""
    from .cli_args import add_animate_arguments

    add_animate_arguments(parser)


def main(args) -> int:
    """`nfwm animate`: write the animation and say what it shows."""
    if (args.run_dir is None) == (args.pretrained is None):
        raise NfwmError("give either RUN_DIR or --pretrained NAME")
    if args.sequence < 0 or args.fps < 1 or args.scale < 0:
        raise NfwmError("--sequence and --scale must be >= 0 and --fps >= 1")
    if args.pretrained is not None:
        path = animate_checkpoint(pretrained_path(args.pretrained), args.out, None, args.sequence, args.fps, args.scale)
    else:
        path = animate_run(args.run_dir, args.out, args.sequence, args.fps, args.scale, args.source)
    print(
        f"wrote {path} (bar: blue while the model sees frames, red once it runs blind; "
        f"prediction above truth, the field's channels beside them when its state is a stack of maps)"
    )
    return 0
