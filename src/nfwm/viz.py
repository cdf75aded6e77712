"""Turning frames into pictures and animations (imageio and Pillow are imported lazily)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .io import NfwmError, atomic_write

# One colour per kind of object, the same in every world's mask image; objects of another kind
# take MASK_COLOURS by their index.
OBJECT_COLOURS = {"arm": ("orange", (230, 90, 40)), "ball": ("green", (60, 200, 90)), "puck": ("blue", (80, 140, 240))}
MASK_COLOURS = np.array([[200, 80, 200], [230, 210, 60], [70, 200, 210]], dtype=np.float32)
LABEL_HEIGHT = 12
"""Pixels of the strip that `label` puts above an image."""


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


def mask_colour(name: str | None, k: int = 0) -> np.ndarray:
    """The RGB colour of an object's mask: its kind's (OBJECT_COLOURS), else by its index k."""
    if name in OBJECT_COLOURS:
        return np.array(OBJECT_COLOURS[name][1], np.float32)
    return MASK_COLOURS[k % len(MASK_COLOURS)]


def colour_name(name: str) -> str:
    """What a mask of this kind of object looks like, for a caption ("green")."""
    return OBJECT_COLOURS[name][0] if name in OBJECT_COLOURS else "by index"


def mask_image(masks: np.ndarray, names: tuple[str, ...] | list[str] = ()) -> np.ndarray:
    """(K, H, W) bool -> (H, W, 3) uint8: each object in its kind's colour (names[k], a world's
    object_names), so a ball is the same colour in every world; unnamed objects by their index."""
    img = np.zeros(masks.shape[1:] + (3,), np.float32)
    for k, m in enumerate(masks):
        img[m] = mask_colour(names[k] if k < len(names) else None, k)
    return img.astype(np.uint8)


def label(img: np.ndarray, text: str, value: int = 30) -> np.ndarray:
    """The (H, W, 3) uint8 image with a strip of LABEL_HEIGHT pixels above it holding `text` in
    Pillow's default font (clipped to the image's width)."""
    try:
        from PIL import Image, ImageDraw
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise NfwmError("labelled pictures need Pillow: pip install 'nfwm[viz]'") from exc
    strip = Image.new("RGB", (img.shape[1], LABEL_HEIGHT), (value, value, value))
    ImageDraw.Draw(strip).text((2, 0), text, fill=(235, 235, 235))
    return np.concatenate([np.asarray(strip, np.uint8), img], axis=0)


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


def check_animation_path(path: str | Path) -> Path:
    """The path, if an animation can be written there: a .gif, or a .mp4 with imageio's ffmpeg
    backend installed; else a one-line NfwmError saying what to install or write instead."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise NfwmError(f"cannot write {path}: the animation file must end in .gif or .mp4")
    try:
        import imageio.v3  # noqa: F401
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise NfwmError("animations need imageio: pip install 'nfwm[viz]'") from exc
    if suffix == ".mp4":
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            raise NfwmError(
                f"cannot write {path}: MP4 needs imageio's ffmpeg backend: pip install imageio-ffmpeg, or write a .gif"
            ) from None
    return path


def write_animation(path: str | Path, frames: list[np.ndarray], fps: int = 10) -> Path:
    """Write (H, W, 3) uint8 frames as a GIF or MP4 (by suffix), atomically."""
    path = check_animation_path(path)
    suffix = path.suffix.lower()
    import imageio.v3 as iio

    if suffix == ".gif":
        data = iio.imwrite("<bytes>", np.stack(frames), extension=".gif", duration=1000 / fps, loop=0)
    else:
        video = np.stack(frames)
        # The codec wants sides in multiples of 16: pad (black) rather than let ffmpeg resize and warn.
        h, w = video.shape[1:3]
        video = np.pad(video, ((0, 0), (0, -h % 16), (0, -w % 16), (0, 0)))
        try:
            data = iio.imwrite("<bytes>", video, extension=".mp4", plugin="FFMPEG", fps=fps)
        except Exception as exc:
            detail = str(exc) or type(exc).__name__
            raise NfwmError(
                f"cannot write {path} ({detail}): install imageio-ffmpeg (pip install 'nfwm[viz]') or write a .gif"
            ) from exc
    atomic_write(path, data)
    return path
