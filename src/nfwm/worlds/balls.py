"""Balls: two independent balls under gravity in a 32 x 32 field (Experiment 4, crowding).

Dynamics
    Each ball moves as the ballistic world's ball (`ballistic.step`: exact constant-acceleration
    kinematics, gravity g > 0 down the rows). No collisions: the balls pass through each other.
    Both fall alike, so their relative position is linear in time:
        p2(t) - p1(t) = p2(0) - p1(0) + (v2 - v1) t

State space
    (x1, y1, vx1, vy1, x2, y2, vx2, vy2) in pixels and pixels per step, float32, shape (B, 8).

Action space
    None: the balls are not controlled.

Observation
    One frame (1, H, W) in [0, 1]: the soft union of two unit-height Gaussian blobs of
    `ball_sigma_px` (overlapping balls saturate at 1 instead of adding up).

Start state
    Every ball's whole arc stays `margin_px` inside the field (`ballistic.in_view`), and the two
    centres are at least `close_px` apart over the observed steps (t < `first_blind_step`), so a
    model sees two separate balls. A share `close_share` of each call's sequences (rounded, placed
    at random) is close: its centres come within `close_px` at a step t* drawn uniformly from
    [first_blind_step + approach_margin_steps, episode_steps - 1 - approach_margin_steps]. A close
    start is built, not searched for: ball 1 and ball 2's velocity are drawn as ballistic starts,
    and ball 2 starts where the linear relative motion puts it at t* at an offset from ball 1 that
    is perpendicular to the relative velocity, of signed length uniform in (-close_px, close_px):
    t* is then the closest approach and the offset's length the minimum distance (uniform in
    [0, close_px)). Starts whose ball 2 leaves the field or that are close over the observed steps
    are drawn again. The other sequences draw both balls as ballistic starts and
    keep those whose centres are never within `close_px` at any step.

Episode end
    Never terminates; sequences are cut at `episode_steps` states.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from . import ballistic, render
from .base import PointWorld, PureFunctions, check, check_nonnegative, check_positive, check_positive_int


@dataclass(frozen=True)
class BallsParams(ballistic.BallisticParams):
    close_share: float = 0.5
    """Fraction of the sequences whose balls come within close_px of each other during the blind steps."""
    close_px: float = 3.0
    """A close approach: centres nearer than this, pixels (the reach of the field's 7 x 7 kernel)."""
    first_blind_step: int = 3
    """The first step a model predicts blind (the data's n_observed): the balls are apart before it."""
    approach_margin_steps: int = 5
    """A close approach happens at least this many steps after first_blind_step and before the end."""

    def __post_init__(self):
        super().__post_init__()
        check_positive(self, "close_px")
        check_positive_int(self, "first_blind_step")
        check_nonnegative(self, "approach_margin_steps")
        check(0 <= self.close_share <= 1, "close_share", self.close_share, "in [0, 1]")
        last = self.episode_steps - 1 - self.approach_margin_steps
        check(
            self.first_blind_step + self.approach_margin_steps <= last,
            "approach_margin_steps",
            self.approach_margin_steps,
            f"small enough that a close approach fits between step {self.first_blind_step} and the episode's end",
        )


def split(state: Tensor) -> Tensor:
    """(B, 8) -> (B, 2, 4): each ball's (x, y, vx, vy)."""
    return state.reshape(-1, 2, 4)


def step(state: Tensor, action: Tensor | None, params: BallsParams) -> Tensor:
    """One exact kinematic step of both balls. state (B, 8) -> (B, 8); `action` is ignored."""
    return ballistic.step(state.reshape(-1, 4), None, params).reshape(-1, 8)


def positions(state: Tensor) -> Tensor:
    """(B, 8) -> (B, 2, 2): the two centres, pixels (x, y)."""
    return split(state)[..., 0:2]


def distances(state0: Tensor, params: BallsParams) -> Tensor:
    """(B, T): the distance between the centres at every step 0..episode_steps-1 from starts (B, 8)."""
    b = split(state0)  # (B, 2, 4)
    t = torch.arange(params.episode_steps, dtype=state0.dtype)
    rel = (b[:, 1, None, 0:2] - b[:, 0, None, 0:2]) + (b[:, 1, None, 2:4] - b[:, 0, None, 2:4]) * t[None, :, None]
    return rel.norm(dim=-1)  # (B, T): gravity cancels in the relative motion


def closest_approach(positions: Tensor, first_step: int) -> tuple[Tensor, Tensor]:
    """The minimum centre distance over steps t >= first_step and its step, positions (B, T, 2, 2) -> (B,), (B,)."""
    d = (positions[:, first_step:, 1] - positions[:, first_step:, 0]).norm(dim=-1)  # (B, T - first_step)
    dmin, arg = d.min(dim=1)
    return dmin, arg + first_step


def _close_starts(params: BallsParams, n: int, generator: torch.Generator) -> Tensor:
    """n starts whose balls come within close_px at a step t* in the approach window. (n, 8)."""
    lo = params.first_blind_step + params.approach_margin_steps
    hi = params.episode_steps - 1 - params.approach_margin_steps
    accepted, count = [], 0
    for _ in range(1000):
        m = max(64, 3 * n)
        b1, b2 = ballistic.initial_state(params, 2 * m, generator).chunk(2)  # (m, 4) each
        v2 = b2[:, 2:4]  # (m, 2)
        u = torch.rand(m, 2, generator=generator)
        t_star = (lo + u[:, 0] * (hi - lo + 1)).floor().clamp(max=hi)  # (m,) integer steps
        dv = v2 - b1[:, 2:4]  # (m, 2) relative velocity
        normal = torch.stack([-dv[:, 1], dv[:, 0]], dim=-1) / dv.norm(dim=-1, keepdim=True).clamp(min=1e-6)
        offset = ((2 * u[:, 1] - 1) * params.close_px)[:, None] * normal  # (m, 2), perpendicular to dv
        p2 = b1[:, 0:2] + offset - dv * t_star[:, None]  # (m, 2)
        cand = torch.cat([b1, p2, v2], dim=-1)  # (m, 8)
        d = distances(cand, params)  # (m, T)
        ok = ballistic.in_view(cand[:, 4:8], params) & (d[:, : params.first_blind_step] >= params.close_px).all(1)
        accepted.append(cand[ok])
        count += int(ok.sum())
        if count >= n:
            return torch.cat(accepted)[:n]
    raise RuntimeError("balls: could not sample close approaches; raise close_px or lower approach_margin_steps")


def _far_starts(params: BallsParams, n: int, generator: torch.Generator) -> Tensor:
    """n starts whose balls are never within close_px of each other. (n, 8)."""
    accepted, count = [], 0
    for _ in range(1000):
        m = max(64, n + n // 2)
        cand = torch.cat(ballistic.initial_state(params, 2 * m, generator).chunk(2), dim=-1)  # (m, 8)
        ok = (distances(cand, params) >= params.close_px).all(dim=1)
        accepted.append(cand[ok])
        count += int(ok.sum())
        if count >= n:
            return torch.cat(accepted)[:n]
    raise RuntimeError("balls: could not sample balls that stay apart; lower close_px")


def initial_state(params: BallsParams, batch: int, generator: torch.Generator) -> Tensor:
    """`batch` starts, round(close_share * batch) of them close, at random places. (B, 8) float32."""
    n_close = round(params.close_share * batch)
    close = _close_starts(params, n_close, generator) if n_close else torch.zeros(0, 8)
    far = _far_starts(params, batch - n_close, generator) if batch > n_close else torch.zeros(0, 8)
    order = torch.randperm(batch, generator=generator)
    return torch.cat([close, far])[order].contiguous()


def is_close(state0: Tensor, params: BallsParams) -> Tensor:
    """(B,) bool: the balls come within close_px during the blind steps, from starts (B, 8)."""
    return (distances(state0, params)[:, params.first_blind_step :] < params.close_px).any(dim=1)


def layers(state: Tensor, params: BallsParams) -> Tensor:
    """(B, 2, H, W): one layer per ball."""
    return render.points(positions(state), params.ball_sigma_px, params.height, params.width)


class BallsWorld(PointWorld):
    name = "balls"
    object_names = ("ball", "ball")
    state_dim = 8
    Params = BallsParams
    functions = PureFunctions(initial_state, step, layers)

    def positions(self, state):
        return positions(state)
