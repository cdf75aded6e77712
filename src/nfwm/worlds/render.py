"""The one differentiable soft renderer that draws every world.

Objects are drawn as soft shapes whose intensity falls off as a Gaussian of the
distance to the shape: a point (a ball) or a line segment (an arm link). Every
function is a smooth function of the object coordinates, so a frame can be
differentiated with respect to positions (the physics baseline of Experiment 2
back-propagates through it).

Coordinates are in pixels: x is the column, y the row (pointing down), and the
centre of pixel (row i, column j) is at (x=j, y=i).
"""

from __future__ import annotations

import torch
from torch import Tensor


def pixel_grid(height: int, width: int, device=None, dtype=torch.float32) -> tuple[Tensor, Tensor]:
    """Pixel-centre coordinates: xs (1, W) and ys (H, 1)."""
    xs = torch.arange(width, device=device, dtype=dtype).view(1, width)
    ys = torch.arange(height, device=device, dtype=dtype).view(height, 1)
    return xs, ys


def points(centres: Tensor, sigma_px: float, height: int, width: int, intensity: float = 1.0) -> Tensor:
    """Soft discs: intensity * exp(-|p - c|^2 / (2 sigma^2)).

    centres: (..., 2) pixel coordinates (x, y). Returns (..., H, W).
    """
    xs, ys = pixel_grid(height, width, centres.device, centres.dtype)
    cx = centres[..., 0, None, None]  # (..., 1, 1)
    cy = centres[..., 1, None, None]
    d2 = (xs - cx) ** 2 + (ys - cy) ** 2  # (..., H, W)
    return intensity * torch.exp(-d2 / (2.0 * sigma_px**2))


def segments(start: Tensor, end: Tensor, sigma_px: float, height: int, width: int, intensity: float = 1.0) -> Tensor:
    """Soft line segments: intensity * exp(-dist(p, [start, end])^2 / (2 sigma^2)).

    start, end: (..., 2) pixel coordinates (x, y). Returns (..., H, W).
    """
    xs, ys = pixel_grid(height, width, start.device, start.dtype)
    ax, ay = start[..., 0, None, None], start[..., 1, None, None]
    dx = (end[..., 0] - start[..., 0])[..., None, None]
    dy = (end[..., 1] - start[..., 1])[..., None, None]
    # Projection of each pixel onto the segment, clamped to its ends. The small
    # epsilon keeps a zero-length segment finite (it renders as a point).
    length2 = dx**2 + dy**2 + 1e-8
    u = (((xs - ax) * dx + (ys - ay) * dy) / length2).clamp(0.0, 1.0)  # (..., H, W)
    d2 = (xs - ax - u * dx) ** 2 + (ys - ay - u * dy) ** 2
    return intensity * torch.exp(-d2 / (2.0 * sigma_px**2))


def union(layers: Tensor, dim: int = -3) -> Tensor:
    """Soft union of object layers in [0, 1]: 1 - prod(1 - layer).

    Overlapping objects saturate at 1 instead of adding up past it, and the
    result stays smooth in every layer.
    """
    return 1.0 - torch.prod(1.0 - layers.clamp(0.0, 1.0), dim=dim)


def masks(layers: Tensor, threshold: float) -> Tensor:
    """Per-object pixel masks for analysis (never shown to a model): layer > threshold."""
    return layers > threshold
