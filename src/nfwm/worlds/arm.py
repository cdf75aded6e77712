"""Arm catching: a two-link arm driven by Equilibrium-Point commands catches a falling ball
(Experiments 2-3).

World
    A vertical plane in metres: X to the right, Y up, the shoulder at the origin. The
    field, `width` x `height` pixels (120 wide x 45 high by default), shows a window
    `field_height_m` tall, `px_per_m = height / field_height_m` in both directions
    (so a smaller render, e.g. 60 x 23, shows the same world at a coarser scale and
    every length drawn scales with it). The shoulder sits at the centre of the bottom
    pixel row, which is also the floor (Y = 0).

Dynamics
    Arm: a rigid two-link arm (upper arm, forearm) with gravity, the Acrobot
    equations of motion with both joints actuated. theta1 is the shoulder angle from
    the upward vertical, positive towards +X; theta2 is the elbow angle relative to
    the upper arm. Each joint is a pair of antagonist muscles reduced to the
    Equilibrium-Point (lambda) model:
        torque_j = -k_j(C_j) (theta_j - theta_eq_j(R_j)) - b_j(C_j) dtheta_j
        k_j(C) = k_min_j + (k_max_j - k_min_j) C,   b_j(C) likewise,
        theta_eq_j(R) = centre_j + R half_range_j.
    The commands are held over a frame step of `dt_s` seconds, integrated with
    `substeps` steps of RK4 (or semi-implicit Euler). After each substep the angles
    are clamped into the joint limits |theta_j| <= limit_j and the velocity that
    points further out of a limit is removed. `__post_init__` checks the bound
        Y_hand >= l1 cos(limit1) + l2 cos(limit1 + limit2) >= 0
    (exact for limit1 <= pi/2, limit1 + limit2 <= pi) and reach l1 + l2 inside the
    field, so the hand can never leave the field.
    Ball: exact constant-gravity kinematics per frame step; it is massless (the arm
    does not feel it). A catch happens at the end of a step when the hand is within
    `catch_radius_m` of the ball while the ball is in catching range,
    0 < Y_ball <= `catch_line_height_m`. From then on the ball stays at the hand
    (position and velocity), so frames show the catch. A ball that reaches the floor
    uncaught stops there (missed) and can no longer be caught.

State space
    (B, 9) float32: theta1, theta2 (rad), dtheta1, dtheta2 (rad/s), ball X, Y (m),
    ball dX, dY (m/s), caught (0.0 or 1.0). `step` is a pure function of
    (state, action, params) and differentiable in both state and action.

Action space
    (B, 4): (shoulder C, shoulder R, elbow C, elbow R), C in [0, 1] (co-contraction:
    stiffness and damping), R in [-1, 1] (reciprocal: shifts the equilibrium angle).
    `step` clamps the inputs into range, so a policy's raw output is safe.

Observation
    One frame (1, H, W) in [0, 1]: the arm's two links (`render.segments`) and the
    ball (`render.points`) at the same intensity 1, joined by the soft union, so
    nothing but motion tells body from world. `layers` keeps them apart, (B, 2, H, W):
    channel 0 arm, channel 1 ball, for the analysis masks.

Start state
    Arm angles uniform within `rest_spread_rad` of `rest_angles_rad` (a bent arm with
    the hand above the catch line), zero velocity. Ball at a height uniform within
    `ball_start_height_spread_m` of `ball_start_height_m`, X uniform in
    [-ball_x_range_m, ball_x_range_m] (the band the arm can reach below the catch
    line), a small random sideways and downward speed.

Episode end
    The outcome is decided at a catch or when the ball lands (`terminated`); the
    simulator runs on regardless, and sequences are cut at `episode_steps` states,
    long enough for every uncaught ball to reach the floor.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from . import render
from .base import World, check, check_nonnegative, check_positive, check_positive_int

# Indices into the (B, 9) state vector.
THETA1, THETA2, OMEGA1, OMEGA2, BALL_X, BALL_Y, BALL_VX, BALL_VY, CAUGHT = range(9)
STATE_DIM = 9
INTEGRATORS = ("rk4", "euler")

# Per-joint fields hold (shoulder, elbow).
_JOINT_FIELDS = (
    "joint_limit_rad",
    "equilibrium_centre_rad",
    "equilibrium_half_range_rad",
    "stiffness_min_nm_per_rad",
    "stiffness_max_nm_per_rad",
    "damping_min_nms_per_rad",
    "damping_max_nms_per_rad",
    "rest_angles_rad",
)


@dataclass(frozen=True)
class ArmParams:
    height: int = 45
    """Field height, pixels."""
    width: int = 120
    """Field width, pixels."""
    field_height_m: float = 1.0
    """World height the field's rows span, metres; px_per_m = height / field_height_m."""

    upper_arm_length_m: float = 0.5
    """Shoulder to elbow, metres."""
    forearm_length_m: float = 0.4
    """Elbow to hand, metres."""
    upper_arm_mass_kg: float = 2.0
    """Mass of the upper arm, kg."""
    forearm_mass_kg: float = 1.5
    """Mass of the forearm and hand, kg."""
    upper_arm_com_m: float = 0.25
    """Shoulder to the upper arm's centre of mass, metres."""
    forearm_com_m: float = 0.2
    """Elbow to the forearm's centre of mass, metres."""
    upper_arm_inertia_kg_m2: float = 2.0 * 0.5**2 / 12
    """Upper arm's moment of inertia about its centre of mass (a uniform rod), kg m^2."""
    forearm_inertia_kg_m2: float = 1.5 * 0.4**2 / 12
    """Forearm's moment of inertia about its centre of mass (a uniform rod), kg m^2."""
    gravity_m_per_s2: float = 9.81
    """Downward acceleration of the arm and the ball, m/s^2."""

    joint_limit_rad: tuple[float, float] = (0.70, 1.75)
    """(shoulder, elbow): each angle is clamped into [-limit, limit], rad."""
    equilibrium_centre_rad: tuple[float, float] = (0.0, 0.0)
    """(shoulder, elbow): theta_eq at R = 0, rad."""
    equilibrium_half_range_rad: tuple[float, float] = (0.70, 1.75)
    """(shoulder, elbow): theta_eq(R) = centre + R * half_range, rad."""
    stiffness_min_nm_per_rad: tuple[float, float] = (30.0, 6.0)
    """(shoulder, elbow): muscle stiffness k at C = 0, N m / rad."""
    stiffness_max_nm_per_rad: tuple[float, float] = (90.0, 20.0)
    """(shoulder, elbow): muscle stiffness k at C = 1, N m / rad."""
    damping_min_nms_per_rad: tuple[float, float] = (5.0, 0.8)
    """(shoulder, elbow): muscle damping b at C = 0, N m s / rad."""
    damping_max_nms_per_rad: tuple[float, float] = (10.0, 1.6)
    """(shoulder, elbow): muscle damping b at C = 1, N m s / rad."""

    dt_s: float = 0.01
    """Duration of one frame step, seconds."""
    substeps: int = 4
    """Integrator steps per frame step."""
    integrator: str = "rk4"
    """'rk4' (classic Runge-Kutta) or 'euler' (semi-implicit Euler)."""

    rest_angles_rad: tuple[float, float] = (-0.35, 0.9)
    """(shoulder, elbow): centre of the random start posture, rad."""
    rest_spread_rad: float = 0.2
    """Start angles are uniform within +-spread of the rest posture, rad."""
    ball_start_height_m: float = 0.92
    """Mean height the ball starts falling from, metres above the floor."""
    ball_start_height_spread_m: float = 0.03
    """Start height is uniform within +-spread of its mean, metres."""
    ball_x_range_m: float = 0.55
    """Start X is uniform in [-range, range] about the shoulder, metres."""
    ball_max_speed_x_m_per_s: float = 0.1
    """Start sideways speed is uniform in [-max, max], m/s."""
    ball_max_speed_down_m_per_s: float = 0.3
    """Start downward speed is uniform in [0, max], m/s."""

    catch_line_height_m: float = 0.7
    """The ball is in catching range below this height (and above the floor), metres."""
    catch_radius_m: float = 0.07
    """The hand catches a ball in range within this distance, metres."""
    soft_catch_sigma_m: float = 0.1
    """Length scale of the differentiable catch surrogate `soft_catch_score`, metres."""

    arm_sigma_m: float = 0.022
    """Gaussian half-thickness of the drawn links, metres (1 px at 45 px/m)."""
    ball_sigma_m: float = 0.033
    """Gaussian radius of the drawn ball, metres (1.5 px at 45 px/m)."""
    mask_threshold: float = 0.1
    """A pixel belongs to an object's mask where its layer exceeds this."""

    episode_steps: int = 60
    """States per episode."""
    babble_time_constant_steps: float = 10.0
    """Correlation time of the motor-babbling commands, frame steps."""
    babble_std: float = 0.6
    """Stationary std of the babbling process before it is clipped into the command ranges."""

    def __post_init__(self):
        check_positive_int(self, "height", "width", "episode_steps", "substeps")
        check(self.integrator in INTEGRATORS, "integrator", self.integrator, f"one of {INTEGRATORS}")
        for name in _JOINT_FIELDS:
            v = getattr(self, name)
            ok = isinstance(v, (tuple, list)) and len(v) == 2
            ok = ok and all(isinstance(x, (int, float)) and math.isfinite(x) for x in v)
            check(ok, name, v, "a pair (shoulder, elbow) of finite numbers")
            object.__setattr__(self, name, tuple(float(x) for x in v))  # TOML gives lists
        check_positive(
            self,
            "field_height_m",
            "upper_arm_length_m",
            "forearm_length_m",
            "upper_arm_mass_kg",
            "forearm_mass_kg",
            "dt_s",
            "catch_radius_m",
            "soft_catch_sigma_m",
            "arm_sigma_m",
            "ball_sigma_m",
            "mask_threshold",
            "babble_time_constant_steps",
            "catch_line_height_m",
            "ball_start_height_m",
        )
        check_nonnegative(
            self,
            "upper_arm_com_m",
            "forearm_com_m",
            "upper_arm_inertia_kg_m2",
            "forearm_inertia_kg_m2",
            "gravity_m_per_s2",
            "rest_spread_rad",
            "ball_x_range_m",
            "ball_max_speed_x_m_per_s",
            "ball_max_speed_down_m_per_s",
            "babble_std",
            "ball_start_height_spread_m",
        )
        check(self.mask_threshold < 1, "mask_threshold", self.mask_threshold, "in (0, 1)")
        check(
            self.upper_arm_com_m <= self.upper_arm_length_m,
            "upper_arm_com_m",
            self.upper_arm_com_m,
            f"<= upper_arm_length_m ({self.upper_arm_length_m})",
        )
        check(
            self.forearm_com_m <= self.forearm_length_m,
            "forearm_com_m",
            self.forearm_com_m,
            f"<= forearm_length_m ({self.forearm_length_m})",
        )
        for name in (
            "stiffness_min_nm_per_rad",
            "stiffness_max_nm_per_rad",
            "damping_min_nms_per_rad",
            "damping_max_nms_per_rad",
            "equilibrium_half_range_rad",
        ):
            check(min(getattr(self, name)) >= 0, name, getattr(self, name), "a pair of numbers >= 0")
        for lo, hi in (
            ("stiffness_min_nm_per_rad", "stiffness_max_nm_per_rad"),
            ("damping_min_nms_per_rad", "damping_max_nms_per_rad"),
        ):
            check(
                all(a <= b for a, b in zip(getattr(self, lo), getattr(self, hi))),
                lo,
                getattr(self, lo),
                f"<= {hi} {getattr(self, hi)} joint by joint",
            )
        self._check_geometry()

    def _check_geometry(self) -> None:
        """The checks that tie lengths together: the arm within the field at every joint angle, the
        ball's starts under the top and above the catch line, its drift inside the field's width."""
        # The hand-in-field guarantee (module docstring): both bounds are exact at a corner
        # of the joint-limit box when limit1 <= pi/2 and limit1 + limit2 <= pi.
        a1, a2 = self.joint_limit_rad
        check(0 < a1 <= math.pi / 2, "joint_limit_rad", self.joint_limit_rad, "a shoulder limit in (0, pi/2]")
        check(
            0 < a2 and a1 + a2 <= math.pi,
            "joint_limit_rad",
            self.joint_limit_rad,
            "an elbow limit > 0 with shoulder + elbow <= pi",
        )
        l1, l2 = self.upper_arm_length_m, self.forearm_length_m
        lowest = l1 * math.cos(a1) + l2 * math.cos(a1 + a2)
        check(
            lowest >= 0,
            "joint_limit_rad",
            self.joint_limit_rad,
            f"limits that keep the hand above the floor (lowest hand height {lowest:.3f} m)",
        )
        check(
            l1 + l2 <= self.top_m,
            "forearm_length_m",
            self.forearm_length_m,
            f"short enough that the reach l1 + l2 fits under the field's top ({self.top_m:.3f} m)",
        )
        check(
            l1 + l2 <= self.half_width_m,
            "forearm_length_m",
            self.forearm_length_m,
            f"short enough that the reach l1 + l2 fits in half the field's width ({self.half_width_m:.3f} m)",
        )
        highest = self.ball_start_height_m + self.ball_start_height_spread_m
        check(
            highest <= self.top_m,
            "ball_start_height_m",
            self.ball_start_height_m,
            f"low enough that start height + spread ({highest:.3f} m) is under the field's top ({self.top_m:.3f} m)",
        )
        lowest_start = self.ball_start_height_m - self.ball_start_height_spread_m
        check(
            self.catch_line_height_m < lowest_start,
            "catch_line_height_m",
            self.catch_line_height_m,
            f"under the lowest start height ({lowest_start:.3f} m)",
        )
        check(
            self.ball_x_range_m + self.ball_max_speed_x_m_per_s * self.dt_s * self.episode_steps <= self.half_width_m,
            "ball_x_range_m",
            self.ball_x_range_m,
            "small enough that the ball stays inside the field's width",
        )

    @property
    def px_per_m(self) -> float:
        """Pixels per metre, the same along x and y."""
        return self.height / self.field_height_m

    @property
    def top_m(self) -> float:
        """Height of the top pixel row's centre above the floor, metres."""
        return (self.height - 1) / self.px_per_m

    @property
    def half_width_m(self) -> float:
        """Distance from the shoulder to the centre of the outermost pixel column, metres."""
        return (self.width - 1) / 2 / self.px_per_m


# ----------------------------------------------------------------------------- commands


def command_gains(action: Tensor, params: ArmParams) -> tuple[Tensor, Tensor, Tensor]:
    """Stiffness k (B, 2), damping b (B, 2) and equilibrium angles theta_eq (B, 2) of a
    raw (B, 4) action, after clamping C into [0, 1] and R into [-1, 1]."""
    c = action[:, 0::2].clamp(0.0, 1.0)  # (B, 2) shoulder C, elbow C
    r = action[:, 1::2].clamp(-1.0, 1.0)  # (B, 2) shoulder R, elbow R

    def t(pair):
        return torch.tensor(pair, dtype=action.dtype, device=action.device)

    k_min, k_max = t(params.stiffness_min_nm_per_rad), t(params.stiffness_max_nm_per_rad)
    b_min, b_max = t(params.damping_min_nms_per_rad), t(params.damping_max_nms_per_rad)
    k = k_min + (k_max - k_min) * c
    b = b_min + (b_max - b_min) * c
    theta_eq = t(params.equilibrium_centre_rad) + r * t(params.equilibrium_half_range_rad)
    return k, b, theta_eq


def equilibrium_to_command(theta_eq: Tensor, params: ArmParams) -> Tensor:
    """theta_eq^{-1}: the R commands (B, 2), clamped into [-1, 1], whose equilibrium is theta_eq (B, 2)."""
    centre = torch.tensor(params.equilibrium_centre_rad, dtype=theta_eq.dtype, device=theta_eq.device)
    half = torch.tensor(params.equilibrium_half_range_rad, dtype=theta_eq.dtype, device=theta_eq.device)
    return ((theta_eq - centre) / half.clamp_min(1e-12)).clamp(-1.0, 1.0)


# ----------------------------------------------------------------------------- mechanics


def _gravity_moments(params: ArmParams) -> tuple[float, float]:
    """Weights of cos(theta1) and cos(theta1 + theta2) in the gravitational energy, N m:
    V = u1 cos(theta1) + u2 cos(theta1 + theta2)."""
    p = params
    u1 = p.gravity_m_per_s2 * (p.upper_arm_mass_kg * p.upper_arm_com_m + p.forearm_mass_kg * p.upper_arm_length_m)
    u2 = p.gravity_m_per_s2 * p.forearm_mass_kg * p.forearm_com_m
    return u1, u2


def gravity_torque(theta: Tensor, params: ArmParams) -> Tensor:
    """dV/dtheta (..., 2) of the arm's gravitational energy; the joint torque that holds
    the arm still at `theta` (..., 2). Negative for a link leaning towards +X."""
    u1, u2 = _gravity_moments(params)
    s1, s12 = torch.sin(theta[..., 0]), torch.sin(theta[..., 0] + theta[..., 1])
    return torch.stack([-u1 * s1 - u2 * s12, -u2 * s12], dim=-1)


def _mass_matrix(theta2: Tensor, params: ArmParams) -> tuple[Tensor, Tensor, Tensor]:
    """Entries m11, m12, m22 of the arm's mass matrix; it depends on the elbow angle only."""
    p = params
    m2, l1, c2 = p.forearm_mass_kg, p.upper_arm_length_m, p.forearm_com_m
    cos2 = torch.cos(theta2)
    m22 = p.forearm_inertia_kg_m2 + m2 * c2**2
    m12 = m22 + m2 * l1 * c2 * cos2
    m11 = (
        p.upper_arm_inertia_kg_m2
        + p.upper_arm_mass_kg * p.upper_arm_com_m**2
        + m22
        + m2 * l1**2
        + 2 * m2 * l1 * c2 * cos2
    )
    return m11, m12, m22


def _derivative(q: Tensor, k: Tensor, b: Tensor, theta_eq: Tensor, params: ArmParams) -> Tensor:
    """d/dt of the arm state q = (theta1, theta2, dtheta1, dtheta2), (B, 4)."""
    theta, omega = q[:, 0:2], q[:, 2:4]  # (B, 2) each
    tau = -k * (theta - theta_eq) - b * omega  # (B, 2) muscle torques
    m11, m12, m22 = _mass_matrix(theta[:, 1], params)
    # Coriolis and centrifugal terms of the two-link arm (Spong's manipulator form).
    h = params.forearm_mass_kg * params.upper_arm_length_m * params.forearm_com_m * torch.sin(theta[:, 1])
    w1, w2 = omega[:, 0], omega[:, 1]
    cor1 = -h * (2 * w1 * w2 + w2**2)
    cor2 = h * w1**2
    grav = gravity_torque(theta, params)  # (B, 2)
    rhs1 = tau[:, 0] - cor1 - grav[:, 0]
    rhs2 = tau[:, 1] - cor2 - grav[:, 1]
    det = m11 * m22 - m12**2  # > 0: the mass matrix is positive definite
    a1 = (m22 * rhs1 - m12 * rhs2) / det
    a2 = (m11 * rhs2 - m12 * rhs1) / det
    return torch.stack([w1, w2, a1, a2], dim=-1)


def _limit(q: Tensor, params: ArmParams) -> Tensor:
    """Clamp the angles into the joint limits and drop the velocity pointing further out."""
    lim = torch.tensor(params.joint_limit_rad, dtype=q.dtype, device=q.device)
    theta, omega = q[:, 0:2], q[:, 2:4]
    clamped = torch.maximum(torch.minimum(theta, lim), -lim)  # (B, 2)
    outward = ((theta >= lim) & (omega > 0)) | ((theta <= -lim) & (omega < 0))
    return torch.cat([clamped, torch.where(outward, torch.zeros_like(omega), omega)], dim=-1)


def _arm_step(q: Tensor, action: Tensor, params: ArmParams) -> Tensor:
    """Advance the arm state q (B, 4) by one frame step under a held action (B, 4)."""
    k, b, theta_eq = command_gains(action, params)
    h = params.dt_s / params.substeps

    def f(x):
        return _derivative(x, k, b, theta_eq, params)

    for _ in range(params.substeps):
        if params.integrator == "rk4":
            d1 = f(q)
            d2 = f(q + 0.5 * h * d1)
            d3 = f(q + 0.5 * h * d2)
            d4 = f(q + h * d3)
            q = q + (h / 6.0) * (d1 + 2 * d2 + 2 * d3 + d4)
        else:  # semi-implicit Euler: velocities first, then angles with the new velocities
            omega = q[:, 2:4] + h * f(q)[:, 2:4]
            q = torch.cat([q[:, 0:2] + h * omega, omega], dim=-1)
        q = _limit(q, params)
    return q


def joints(state: Tensor, params: ArmParams) -> Tensor:
    """World positions of shoulder, elbow and hand, (B, 3, 2) metres (X, Y)."""
    theta1, phi = state[:, THETA1], state[:, THETA1] + state[:, THETA2]
    elbow = params.upper_arm_length_m * torch.stack([torch.sin(theta1), torch.cos(theta1)], dim=-1)  # (B, 2)
    hand = elbow + params.forearm_length_m * torch.stack([torch.sin(phi), torch.cos(phi)], dim=-1)
    return torch.stack([torch.zeros_like(elbow), elbow, hand], dim=1)


def hand_velocity(state: Tensor, params: ArmParams) -> Tensor:
    """(B, 2) hand velocity, m/s: the Jacobian of the hand times the joint velocities."""
    theta1, phi = state[:, THETA1], state[:, THETA1] + state[:, THETA2]
    w1, wphi = state[:, OMEGA1], state[:, OMEGA1] + state[:, OMEGA2]
    l1, l2 = params.upper_arm_length_m, params.forearm_length_m
    vx = l1 * torch.cos(theta1) * w1 + l2 * torch.cos(phi) * wphi
    vy = -l1 * torch.sin(theta1) * w1 - l2 * torch.sin(phi) * wphi
    return torch.stack([vx, vy], dim=-1)


def to_pixels(xy: Tensor, params: ArmParams) -> Tensor:
    """World (X, Y) metres (..., 2) to pixel (x, y) (..., 2): the shoulder at the bottom centre, y down."""
    s = params.px_per_m
    return torch.stack([(params.width - 1) / 2 + s * xy[..., 0], (params.height - 1) - s * xy[..., 1]], dim=-1)


def energy(state: Tensor, params: ArmParams) -> Tensor:
    """The arm's mechanical energy (B,), joules: kinetic + gravitational (zero at the shoulder's height)."""
    m11, m12, m22 = _mass_matrix(state[:, THETA2], params)
    w1, w2 = state[:, OMEGA1], state[:, OMEGA2]
    kinetic = 0.5 * (m11 * w1**2 + 2 * m12 * w1 * w2 + m22 * w2**2)
    u1, u2 = _gravity_moments(params)
    potential = u1 * torch.cos(state[:, THETA1]) + u2 * torch.cos(state[:, THETA1] + state[:, THETA2])
    return kinetic + potential


# ----------------------------------------------------------------------------- the world


def _in_range_y(ball_y: Tensor, params: ArmParams) -> Tensor:
    return (ball_y > 0) & (ball_y <= params.catch_line_height_m)


def in_range(state: Tensor, params: ArmParams) -> Tensor:
    """(...,) bool: the ball is in catching range, above the floor and at or below the catch line."""
    return _in_range_y(state[..., BALL_Y], params)


def step(state: Tensor, action: Tensor, params: ArmParams) -> Tensor:
    """One frame step. state (B, 9), action (B, 4) -> (B, 9). Differentiable in both."""
    q = _arm_step(state[:, 0:4], action, params)  # (B, 4)
    # The free ball: exact kinematics, stopping at the floor.
    dt, g = params.dt_s, params.gravity_m_per_s2
    bx, by, bvx, bvy = state[:, BALL_X], state[:, BALL_Y], state[:, BALL_VX], state[:, BALL_VY]
    nx, ny, nvy = bx + bvx * dt, by + bvy * dt - 0.5 * g * dt * dt, bvy - g * dt
    landed = ny <= 0
    zero = torch.zeros_like(ny)
    free = torch.stack(
        [nx, torch.where(landed, zero, ny), torch.where(landed, zero, bvx), torch.where(landed, zero, nvy)], dim=-1
    )  # (B, 4)
    # The catch test on the new state; a caught ball rides on the hand from then on.
    moved = torch.cat([q, state[:, 4:]], dim=-1)  # (B, 9) the new arm (for joints and hand_velocity)
    hand = joints(moved, params)[:, 2]  # (B, 2)
    d2 = ((hand - free[:, 0:2]) ** 2).sum(-1)  # squared distance: no sqrt, so no NaN gradient at 0
    catch_now = _in_range_y(free[:, 1], params) & (d2 <= params.catch_radius_m**2)
    caught = (state[:, CAUGHT] > 0.5) | catch_now  # (B,)
    on_hand = torch.cat([hand, hand_velocity(moved, params)], dim=-1)  # (B, 4)
    ball = torch.where(caught[:, None], on_hand, free)
    return torch.cat([q, ball, caught.to(state.dtype)[:, None]], dim=-1)


def initial_state(params: ArmParams, batch: int, generator: torch.Generator) -> Tensor:
    """(B, 9) float32: an arm near rest at zero velocity and a ball about to fall."""
    u = torch.rand(batch, 6, generator=generator)
    rest = torch.tensor(params.rest_angles_rad)
    lim = torch.tensor(params.joint_limit_rad)
    theta = (rest + (2 * u[:, 0:2] - 1) * params.rest_spread_rad).clamp(-lim, lim)  # (B, 2)
    ball_x = (2 * u[:, 2] - 1) * params.ball_x_range_m
    ball_y = params.ball_start_height_m + (2 * u[:, 5] - 1) * params.ball_start_height_spread_m
    ball_vx = (2 * u[:, 3] - 1) * params.ball_max_speed_x_m_per_s
    ball_vy = -u[:, 4] * params.ball_max_speed_down_m_per_s
    zeros = torch.zeros(batch)
    return torch.stack([theta[:, 0], theta[:, 1], zeros, zeros, ball_x, ball_y, ball_vx, ball_vy, zeros], dim=-1)


def layers(state: Tensor, params: ArmParams) -> Tensor:
    """(B, 2, H, W): channel 0 the arm (both links), channel 1 the ball, each at intensity 1."""
    H, W, s = params.height, params.width, params.px_per_m
    px = to_pixels(joints(state, params), params)  # (B, 3, 2) shoulder, elbow, hand
    links = render.segments(px[:, 0:2], px[:, 1:3], params.arm_sigma_m * s, H, W)  # (B, 2, H, W)
    arm = render.union(links, dim=1)  # (B, H, W)
    ball = render.points(to_pixels(state[:, BALL_X : BALL_Y + 1], params), params.ball_sigma_m * s, H, W)  # (B, H, W)
    return torch.stack([arm, ball], dim=1)


def positions(state: Tensor, params: ArmParams) -> Tensor:
    """(B, 2, 2) pixel (x, y) of the arm's hand and of the ball."""
    hand = joints(state, params)[:, 2]  # (B, 2)
    return to_pixels(torch.stack([hand, state[:, BALL_X : BALL_Y + 1]], dim=1), params)


def caught(state: Tensor) -> Tensor:
    """(...,) bool: the ball has been caught."""
    return state[..., CAUGHT] > 0.5


def terminated(state: Tensor) -> Tensor:
    """(...,) bool: the episode's outcome is decided, a catch or a miss (the ball on the floor)."""
    return caught(state) | (state[..., BALL_Y] <= 0)


def soft_catch_trace(states: Tensor, params: ArmParams) -> Tensor:
    """The soft catch score so far, (B, T) in [0, 1], of a (B, T, S) trajectory: entry t is

        max_{s <= t} exp(-|hand_s - ball_s|^2 / (2 sigma^2)) * [ball in catching range or caught at s],

    sigma = `soft_catch_sigma_m`. Like `caught`, it never decreases; a caught ball rides
    on the hand, so it is 1 from the catch on. The graded counterpart of caught-by-t.
    """
    B, T, S = states.shape
    flat = states.reshape(B * T, S)
    hand = joints(flat, params)[:, 2].reshape(B, T, 2)
    d2 = ((hand - states[..., BALL_X : BALL_Y + 1]) ** 2).sum(-1)  # (B, T)
    window = in_range(states, params) | caught(states)  # (B, T)
    proximity = torch.exp(-d2 / (2 * params.soft_catch_sigma_m**2)) * window.to(states.dtype)  # (B, T)
    return proximity.cummax(dim=1).values


def soft_catch_score(states: Tensor, params: ArmParams) -> Tensor:
    """A differentiable surrogate of the catch, (B,) in [0, 1], from a (B, T, S) trajectory.

    max over the catching window of exp(-|hand - ball|^2 / (2 sigma^2)),
    sigma = `soft_catch_sigma_m`; the window is the steps at which the ball is in
    catching range or already caught. A caught ball rides on the hand, so a caught
    episode scores 1; a miss scores by its closest approach in range, and its
    gradient pulls the hand towards the ball at that step. A hand exactly at the
    catch radius scores exp(-r^2 / (2 sigma^2)) (0.78 with the defaults).
    It is the last entry of `soft_catch_trace`.
    """
    return soft_catch_trace(states, params)[:, -1]


def soft_catch_log_score(states: Tensor, params: ArmParams) -> Tensor:
    """log(soft_catch_score), (B,) <= 0, computed without the exponential: the max over the
    catching window of -|hand - ball|^2 / (2 sigma^2), 0 once caught. Its gradient pulls the
    hand towards the ball at the closest approach in proportion to their distance, so it does
    not vanish for a ball far from the hand; -inf for a trajectory that never reaches the window."""
    B, T, S = states.shape
    hand = joints(states.reshape(B * T, S), params)[:, 2].reshape(B, T, 2)
    d2 = ((hand - states[..., BALL_X : BALL_Y + 1]) ** 2).sum(-1)  # (B, T)
    window = in_range(states, params) | caught(states)  # (B, T)
    log_proximity = torch.where(window, -d2 / (2 * params.soft_catch_sigma_m**2), torch.full_like(d2, -math.inf))
    return log_proximity.max(dim=1).values


# ----------------------------------------------------------------------------- action sources


def ornstein_uhlenbeck(
    batch: int, steps: int, dim: int, time_constant_steps: float, generator: torch.Generator, std: float = 1.0
) -> Tensor:
    """(B, T, dim) Ornstein-Uhlenbeck noise of stationary std `std` and correlation time
    `time_constant_steps`, started from its stationary law. Deterministic given the generator."""
    a = math.exp(-1.0 / time_constant_steps)
    noise = torch.randn(batch, steps, dim, generator=generator) * std
    z = torch.empty(batch, steps, dim)
    z[:, 0] = noise[:, 0]
    for t in range(1, steps):
        z[:, t] = a * z[:, t - 1] + math.sqrt(1 - a * a) * noise[:, t]  # (B, dim)
    return z


def babble(params: ArmParams, batch: int, steps: int, generator: torch.Generator) -> Tensor:
    """Motor babbling, (B, T, 4): each command an Ornstein-Uhlenbeck process.

    z has correlation time `babble_time_constant_steps` and stationary std
    `babble_std`, started from its stationary law; R = clip(z, -1, 1) and
    C = clip((1 + z) / 2, 0, 1). The arm's own second-order dynamics smooth what
    is left of the process's roughness. Deterministic given the generator.
    """
    z = ornstein_uhlenbeck(batch, steps, 4, params.babble_time_constant_steps, generator, params.babble_std)
    actions = z.clamp(-1.0, 1.0)
    actions[..., 0::2] = ((1.0 + z[..., 0::2]) / 2).clamp(0.0, 1.0)
    return actions


def inverse_kinematics(target: Tensor, params: ArmParams) -> tuple[Tensor, Tensor]:
    """Both elbow solutions of the two-link arm for a target (..., 2) in world metres,
    clamped into the joint limits: angles (..., 2 solutions, 2 joints) and the distance
    (..., 2) from each clamped posture's hand to the target (0 where it is reachable)."""
    l1, l2 = params.upper_arm_length_m, params.forearm_length_m
    x, y = target[..., 0], target[..., 1]
    cos2 = ((x**2 + y**2 - l1**2 - l2**2) / (2 * l1 * l2)).clamp(-1.0, 1.0)
    theta2 = torch.stack([torch.acos(cos2), -torch.acos(cos2)], dim=-1)  # (..., 2) elbow one way, the other way
    theta1 = torch.atan2(x, y)[..., None] - torch.atan2(l2 * torch.sin(theta2), l1 + l2 * torch.cos(theta2))
    lim = torch.tensor(params.joint_limit_rad, dtype=target.dtype, device=target.device)
    theta = torch.maximum(torch.minimum(torch.stack([theta1, theta2], dim=-1), lim), -lim)  # (..., 2, 2)
    phi = theta[..., 0] + theta[..., 1]
    hand = torch.stack(
        [l1 * torch.sin(theta[..., 0]) + l2 * torch.sin(phi), l1 * torch.cos(theta[..., 0]) + l2 * torch.cos(phi)],
        dim=-1,
    )  # (..., 2, 2)
    return theta, (hand - target[..., None, :]).norm(dim=-1)


def scripted_catch_controller(
    params: ArmParams,
    heights: int = 16,
    preferred_height_m: float = 0.4,
    lead_m: float = 0.05,
    travel_cost: float = 0.05,
) -> Callable[[int, Tensor, Tensor], Tensor]:
    """A controller that reads the true state and puts the hand where the ball will pass.

    Each step it predicts the ball's free fall through `heights` candidate heights,
    from just under the catch line (and `lead_m` under the ball, so a late arm
    chases the ball down) to 5 cm above the floor, solves the inverse kinematics of
    each predicted crossing point for both elbow postures, and among the postures
    that put the hand within half the catch radius of their point picks the one
    nearest `preferred_height_m` (a low point gives the arm time to get there),
    with a small cost on joint travel from the current posture. It commands C = 1
    and R = theta_eq^{-1} of that posture corrected for the sag under gravity,
    theta_eq = theta + (dV/dtheta) / k. After a catch it holds the arm still.
    Returns controller(t, frame, state) -> (B, 4); the frame is not used.
    """
    g = params.gravity_m_per_s2
    k_max = torch.tensor(params.stiffness_max_nm_per_rad).clamp_min(1e-12)

    def controller(t: int, frame: Tensor, state: Tensor) -> Tensor:
        B = state.shape[0]
        state = state.detach()
        bx, by, bvx, bvy = (state[:, i, None] for i in (BALL_X, BALL_Y, BALL_VX, BALL_VY))  # (B, 1) each
        top = (by - lead_m).clamp(max=params.catch_line_height_m - 0.02)  # (B, 1)
        frac = torch.linspace(0.0, 1.0, heights, dtype=state.dtype)  # (K,)
        y = top * (1 - frac) + 0.05 * frac  # (B, K)
        # Time for the free ball to fall to each height: solve y = by + bvy t - g t^2 / 2 for t >= 0.
        drop = (by - y).clamp_min(0.0)
        if g > 0:
            fall_t = (bvy + torch.sqrt(bvy**2 + 2 * g * drop)) / g
        else:
            fall_t = drop / (-bvy).clamp_min(1e-6)
        target = torch.stack([bx + bvx * fall_t, y], dim=-1)  # (B, K, 2)
        theta, err = inverse_kinematics(target, params)  # (B, K, 2, 2), (B, K, 2)
        travel = (theta - state[:, None, None, 0:2]).abs().sum(-1)  # (B, K, 2)
        cost = (y[..., None] - preferred_height_m).abs() + travel_cost * travel
        cost = torch.where(err <= 0.5 * params.catch_radius_m, cost, 100.0 + err)  # unreachable: nearest miss
        best = cost.reshape(B, -1).argmin(1)  # (B,)
        theta = theta.reshape(B, -1, 2)[torch.arange(B), best]  # (B, 2)
        theta = torch.where(caught(state)[:, None], state[:, 0:2], theta)
        theta_eq = theta + gravity_torque(theta, params) / k_max
        r = equilibrium_to_command(theta_eq, params)  # (B, 2)
        ones = torch.ones(B, dtype=state.dtype)
        return torch.stack([ones, r[:, 0], ones, r[:, 1]], dim=-1)

    return controller


class ArmWorld(World):
    name = "arm"
    object_names = ("arm", "ball")
    action_dim = 4
    state_dim = STATE_DIM
    Params = ArmParams

    def initial_state(self, batch, generator):
        return initial_state(self.params, batch, generator)

    def step(self, state, action):
        B = state.shape[0] if state.dim() == 2 else None
        if state.dim() != 2 or state.shape[1] != STATE_DIM:
            raise ValueError(f"state must have shape (B, {STATE_DIM}), got {tuple(state.shape)}")
        if not isinstance(action, torch.Tensor) or tuple(action.shape) != (B, 4) or action.dtype != state.dtype:
            got = tuple(action.shape) if isinstance(action, torch.Tensor) else type(action).__name__
            raise ValueError(
                f"action must be a {state.dtype} tensor of shape (B, 4) with B={B}, got {got}"
                + (f" {action.dtype}" if isinstance(action, torch.Tensor) else "")
            )
        return step(state, action, self.params)

    def layers(self, state):
        return layers(state, self.params)

    def positions(self, state):
        return positions(state, self.params)

    def caught(self, state):
        return caught(state)

    def terminated(self, state):
        return terminated(state)

    def babble(self, batch: int, steps: int, generator: torch.Generator) -> Tensor:
        return babble(self.params, batch, steps, generator)

    def soft_catch_score(self, states: Tensor) -> Tensor:
        return soft_catch_score(states, self.params)

    def soft_catch_trace(self, states: Tensor) -> Tensor:
        return soft_catch_trace(states, self.params)

    def soft_catch_log_score(self, states: Tensor) -> Tensor:
        return soft_catch_log_score(states, self.params)
