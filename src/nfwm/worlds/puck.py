"""Puck: a puck sliding with friction in a 32 x 32 box, bouncing off the walls (Experiment 1).

Dynamics
    Top-down view, no gravity. Per step of `dt_steps`:
        v <- v * exp(-friction_per_step * dt)       (viscous friction: the speed decays
                                                      geometrically between bounces)
        p <- p + v dt
    then elastic reflection off the four walls: a coordinate past a wall (the wall sits
    `wall_px` inside the field edge, so the drawn puck stays in view) is mirrored back inside
    and that velocity component flips sign. A bounce keeps the speed.

State space
    (x, y, vx, vy) in pixels and pixels per step, float32, shape (B, 4).

Action space
    None: the puck is not controlled.

Observation
    One frame (1, H, W) in [0, 1]: a unit-height Gaussian blob of `puck_sigma_px`.

Start state
    Position uniform inside the walls; velocity of uniform direction and a speed uniform in
    [min_speed, max_speed].

Episode end
    Never terminates; sequences are cut at the requested length.

Variants
    The default puck keeps sliding (its speed halves in about 35 steps). `RESTING_PUCK`, a
    friction of 0.3 per step, slides to rest within about 15 steps: the reading of the paper's
    puck losses (17x and 43x under its ballistic ones) that docs/worlds.md weighs against the
    default. Select it with `--set data.world.friction_per_step=0.3`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from . import render
from .base import PointWorld, PureFunctions, check, check_nonnegative, check_positive, check_positive_int


@dataclass(frozen=True)
class PuckParams:
    height: int = 32
    """Field height, pixels."""
    width: int = 32
    """Field width, pixels."""
    friction_per_step: float = 0.02
    """Viscous friction rate: the speed is multiplied by exp(-friction dt) each step, 1 / step."""
    dt_steps: float = 1.0
    """Integration step, in frame steps."""
    puck_sigma_px: float = 1.0
    """Gaussian radius of the drawn puck, pixels."""
    min_speed_px_per_step: float = 0.5
    """Lower bound of the initial speed, pixels / step."""
    max_speed_px_per_step: float = 1.2
    """Upper bound of the initial speed, pixels / step."""
    wall_px: float = 2.0
    """Distance of each wall from the field edge, pixels (the puck's centre stays inside)."""
    mask_threshold: float = 0.1
    """A pixel belongs to the puck's mask where the puck's layer exceeds this."""

    def __post_init__(self):
        check_positive_int(self, "height", "width")
        check_positive(self, "dt_steps", "puck_sigma_px", "mask_threshold")
        check_nonnegative(self, "friction_per_step", "min_speed_px_per_step", "max_speed_px_per_step", "wall_px")
        check(
            self.min_speed_px_per_step <= self.max_speed_px_per_step,
            "min_speed_px_per_step",
            self.min_speed_px_per_step,
            f"<= max_speed_px_per_step ({self.max_speed_px_per_step})",
        )
        span = min(self.height, self.width) - 1 - 2 * self.wall_px
        check(span > 0, "wall_px", self.wall_px, "less than half the field size")
        # One step may cross at most one wall per axis for the reflection to be exact.
        check(
            self.max_speed_px_per_step * self.dt_steps < span,
            "max_speed_px_per_step",
            self.max_speed_px_per_step,
            f"< the box size per step ({span} px)",
        )
        check(self.mask_threshold < 1, "mask_threshold", self.mask_threshold, "in (0, 1)")


RESTING_PUCK = {"friction_per_step": 0.3}
"""The puck that slides to rest: its speed falls under 1% of the start's within 16 steps."""


def _reflect(p: Tensor, v: Tensor, lo: float, hi: float) -> tuple[Tensor, Tensor]:
    """Mirror coordinates past [lo, hi] back inside and flip their velocity."""
    below, above = p < lo, p > hi
    p = torch.where(below, 2 * lo - p, torch.where(above, 2 * hi - p, p))
    v = torch.where(below | above, -v, v)
    return p, v


def step(state: Tensor, action: Tensor | None, params: PuckParams) -> Tensor:
    """One friction-and-bounce step. state (B, 4) -> (B, 4); `action` is ignored."""
    x, y, vx, vy = state.unbind(-1)
    dt = params.dt_steps
    decay = math.exp(-params.friction_per_step * dt)
    vx, vy = vx * decay, vy * decay
    x, y = x + vx * dt, y + vy * dt
    w = params.wall_px
    x, vx = _reflect(x, vx, w, params.width - 1 - w)
    y, vy = _reflect(y, vy, w, params.height - 1 - w)
    return torch.stack([x, y, vx, vy], dim=-1)


def initial_state(params: PuckParams, batch: int, generator: torch.Generator) -> Tensor:
    """(B, 4) float32 starts: position uniform inside the walls, uniform direction and speed."""
    u = torch.rand(batch, 4, generator=generator)
    w = params.wall_px
    angle = 2 * math.pi * u[:, 2]
    speed = params.min_speed_px_per_step + u[:, 3] * (params.max_speed_px_per_step - params.min_speed_px_per_step)
    return torch.stack(
        [
            w + u[:, 0] * (params.width - 1 - 2 * w),
            w + u[:, 1] * (params.height - 1 - 2 * w),
            speed * torch.cos(angle),
            speed * torch.sin(angle),
        ],
        dim=-1,
    )


def layers(state: Tensor, params: PuckParams) -> Tensor:
    """(B, 1, H, W): the puck's layer."""
    return render.points(state[:, None, 0:2], params.puck_sigma_px, params.height, params.width)


class PuckWorld(PointWorld):
    name = "puck"
    object_names = ("puck",)
    Params = PuckParams
    functions = PureFunctions(initial_state, step, layers)
