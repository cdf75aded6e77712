"""Ballistic: one ball under constant gravity in a 32 x 32 field (Experiment 1).

Dynamics
    Exact constant-acceleration kinematics per step of `dt_steps` (1 by default):
        x_{t+1}  = x_t + vx_t dt
        y_{t+1}  = y_t + vy_t dt + g dt^2 / 2
        vy_{t+1} = vy_t + g dt
    so positions follow the closed-form parabola x0 + vx t, y0 + vy t + g t^2 / 2
    exactly. y points down (image rows), so gravity g > 0. No collisions.

State space
    (x, y, vx, vy) in pixels and pixels per step, float32, shape (B, 4).

Action space
    None: the ball is not controlled.

Observation
    One frame (1, H, W) in [0, 1]: a unit-height Gaussian blob of `ball_sigma_px`.
    With sigma = 1 px on 32 x 32 the empty frame scores MSE pi sigma^2 / (H W),
    about 0.003, the scale at which the paper's losses sit.

Start state
    Position and velocity uniform in their ranges, resampled (rejection) until the
    whole parabola over `episode_steps` steps stays `margin_px` inside the field.
    The speeds keep a step well under the 3 px teleport threshold.

Episode end
    Never terminates; sequences are cut at `episode_steps` states.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from . import render
from .base import PointWorld, PureFunctions, check, check_nonnegative, check_positive, check_positive_int


@dataclass(frozen=True)
class BallisticParams:
    height: int = 32
    """Field height, pixels."""
    width: int = 32
    """Field width, pixels."""
    gravity_px_per_step2: float = 0.05
    """Downward acceleration, pixels / step^2."""
    dt_steps: float = 1.0
    """Integration step, in frame steps (1 = one frame per step)."""
    ball_sigma_px: float = 1.0
    """Gaussian radius of the drawn ball, pixels."""
    max_speed_x_px_per_step: float = 0.6
    """Initial horizontal speed is uniform in [-max, max], pixels / step."""
    min_speed_y_px_per_step: float = -1.4
    """Initial vertical speed lower bound (negative = upwards), pixels / step."""
    max_speed_y_px_per_step: float = 0.0
    """Initial vertical speed upper bound, pixels / step."""
    margin_px: float = 2.0
    """The ball's centre stays this far inside the field for the whole episode, pixels."""
    episode_steps: int = 50
    """Number of states the sampled start must keep in view."""
    mask_threshold: float = 0.1
    """A pixel belongs to the ball's mask where the ball's layer exceeds this."""

    def __post_init__(self):
        check_positive_int(self, "height", "width", "episode_steps")
        check_positive(self, "dt_steps", "ball_sigma_px", "mask_threshold")
        check_nonnegative(self, "gravity_px_per_step2", "max_speed_x_px_per_step", "margin_px")
        check(
            self.min_speed_y_px_per_step <= self.max_speed_y_px_per_step,
            "min_speed_y_px_per_step",
            self.min_speed_y_px_per_step,
            f"<= max_speed_y_px_per_step ({self.max_speed_y_px_per_step})",
        )
        check(
            2 * self.margin_px < min(self.height, self.width) - 1,
            "margin_px",
            self.margin_px,
            "less than half the field size",
        )
        check(self.mask_threshold < 1, "mask_threshold", self.mask_threshold, "in (0, 1)")


def step(state: Tensor, action: Tensor | None, params: BallisticParams) -> Tensor:
    """One exact kinematic step. state (B, 4) -> (B, 4); `action` is ignored."""
    x, y, vx, vy = state.unbind(-1)
    g, dt = params.gravity_px_per_step2, params.dt_steps
    return torch.stack([x + vx * dt, y + vy * dt + 0.5 * g * dt * dt, vx, vy + g * dt], dim=-1)


def closed_form(state0: Tensor, t: Tensor, params: BallisticParams) -> Tensor:
    """Positions (B, T, 2) at times t (T,) in steps, from start states (B, 4)."""
    x0, y0, vx, vy = (s[:, None] for s in state0.unbind(-1))
    tt = t[None, :] * params.dt_steps
    return torch.stack([x0 + vx * tt, y0 + vy * tt + 0.5 * params.gravity_px_per_step2 * tt**2], dim=-1)


def in_view(state0: Tensor, params: BallisticParams) -> Tensor:
    """(B,) bool: the parabola stays `margin_px` inside the field for the episode."""
    t = torch.arange(params.episode_steps, dtype=state0.dtype)
    p = closed_form(state0, t, params)  # (B, T, 2)
    lo = params.margin_px
    ok_x = (p[..., 0] >= lo) & (p[..., 0] <= params.width - 1 - lo)
    ok_y = (p[..., 1] >= lo) & (p[..., 1] <= params.height - 1 - lo)
    return (ok_x & ok_y).all(dim=1)


def initial_state(params: BallisticParams, batch: int, generator: torch.Generator) -> Tensor:
    """Rejection-sample `batch` starts that stay in view. (B, 4) float32."""
    lo = params.margin_px
    chunk = max(256, 4 * batch)
    accepted, count = [], 0
    for _ in range(10_000):
        u = torch.rand(chunk, 4, generator=generator)
        cand = torch.stack(
            [
                lo + u[:, 0] * (params.width - 1 - 2 * lo),
                lo + u[:, 1] * (params.height - 1 - 2 * lo),
                (2 * u[:, 2] - 1) * params.max_speed_x_px_per_step,
                params.min_speed_y_px_per_step
                + u[:, 3] * (params.max_speed_y_px_per_step - params.min_speed_y_px_per_step),
            ],
            dim=-1,
        )
        keep = cand[in_view(cand, params)]
        accepted.append(keep)
        count += len(keep)
        if count >= batch:
            return torch.cat(accepted)[:batch].contiguous()
    raise RuntimeError("ballistic: could not sample starts that stay in view; lower the speeds or episode_steps")


def layers(state: Tensor, params: BallisticParams) -> Tensor:
    """(B, 1, H, W): the ball's layer."""
    return render.points(state[:, None, 0:2], params.ball_sigma_px, params.height, params.width)


class BallisticWorld(PointWorld):
    name = "ballistic"
    object_names = ("ball",)
    Params = BallisticParams
    functions = PureFunctions(initial_state, step, layers)
