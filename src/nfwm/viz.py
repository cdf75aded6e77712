"""Turning frames into pictures and animations (imageio and Pillow are imported lazily)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .io import NfwmError, atomic_write

# Colours of the per-object masks in previews: arm / ball / any further object.
MASK_COLOURS = np.array([[230, 90, 40], [60, 200, 90], [80, 140, 240]], dtype=np.float32)


def gray(frame: np.ndarray) -> np.ndarray:
    """(H, W) in [0, 1] -> (H, W, 3) uint8."""
    g = (np.clip(frame, 0, 1) * 255).round().astype(np.uint8)
    return np.repeat(g[:, :, None], 3, axis=2)


def signed(frame: np.ndarray, scale: float | None = None) -> np.ndarray:
    """(H, W) real -> (H, W, 3) uint8: orange for positive, green for negative (the paper's Fig. 6)."""
    scale = scale or float(np.abs(frame).max()) or 1.0
    v = np.clip(frame / scale, -1, 1)[:, :, None]
    pos = np.array([255, 140, 0], np.float32)
    neg = np.array([0, 160, 80], np.float32)
    img = np.where(v > 0, v * pos, -v * neg)
    return img.round().astype(np.uint8)


def mask_image(masks: np.ndarray) -> np.ndarray:
    """(K, H, W) bool -> (H, W, 3) uint8, one colour per object."""
    img = np.zeros(masks.shape[1:] + (3,), np.float32)
    for k, m in enumerate(masks):
        img[m] = MASK_COLOURS[k % len(MASK_COLOURS)]
    return img.astype(np.uint8)


def upscale(img: np.ndarray, factor: int) -> np.ndarray:
    return np.kron(img, np.ones((factor, factor, 1), dtype=img.dtype)) if factor > 1 else img


def hstack(panels: list[np.ndarray], gap: int = 2, value: int = 60) -> np.ndarray:
    h = max(p.shape[0] for p in panels)
    out = []
    for i, p in enumerate(panels):
        if p.shape[0] < h:
            p = np.pad(p, ((0, h - p.shape[0]), (0, 0), (0, 0)), constant_values=value)
        out.append(p)
        if i + 1 < len(panels):
            out.append(np.full((h, gap, 3), value, np.uint8))
    return np.concatenate(out, axis=1)


def vstack(panels: list[np.ndarray], gap: int = 2, value: int = 60) -> np.ndarray:
    w = max(p.shape[1] for p in panels)
    out = []
    for i, p in enumerate(panels):
        if p.shape[1] < w:
            p = np.pad(p, ((0, 0), (0, w - p.shape[1]), (0, 0)), constant_values=value)
        out.append(p)
        if i + 1 < len(panels):
            out.append(np.full((gap, w, 3), value, np.uint8))
    return np.concatenate(out, axis=0)


def write_animation(path: str | Path, frames: list[np.ndarray], fps: int = 10) -> Path:
    """Write (H, W, 3) uint8 frames as a GIF or MP4 (by suffix), atomically."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise NfwmError(f"cannot write {path}: the animation file must end in .gif or .mp4")
    try:
        import imageio.v3 as iio
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise NfwmError("animations need imageio: pip install 'nfwm[viz]'") from exc
    if suffix == ".gif":
        data = iio.imwrite("<bytes>", np.stack(frames), extension=".gif", duration=1000 / fps, loop=0)
    else:
        try:
            data = iio.imwrite("<bytes>", np.stack(frames), extension=".mp4", fps=fps)
        except Exception as exc:
            detail = str(exc) or type(exc).__name__
            raise NfwmError(
                f"cannot write {path} ({detail}): install imageio-ffmpeg (pip install 'nfwm[viz]') or write a .gif"
            ) from exc
    atomic_write(path, data)
    return path
