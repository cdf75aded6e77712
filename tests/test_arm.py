"""The arm-catching world: mechanics, muscles, the catch, rendering and calibration."""

import dataclasses
import importlib.util
import math
from pathlib import Path

import pytest
import torch

from nfwm.worlds import arm
from nfwm.worlds.base import ParamError

P = arm.ArmParams()
MUSCLES_OFF = dict(
    stiffness_min_nm_per_rad=(0.0, 0.0),
    stiffness_max_nm_per_rad=(0.0, 0.0),
    damping_min_nms_per_rad=(0.0, 0.0),
    damping_max_nms_per_rad=(0.0, 0.0),
)


def gen(seed=0):
    return torch.Generator().manual_seed(seed)


def arm_state(theta, omega=(0.0, 0.0), ball=(0.0, 0.9, 0.0, 0.0), caught=0.0, dtype=torch.float32):
    """A (1, 9) state from its parts."""
    return torch.tensor([[*theta, *omega, *ball, caught]], dtype=dtype)


def hold(state, action, params, steps):
    for _ in range(steps):
        state = arm.step(state, action, params)
    return state


# ----------------------------------------------------------------------------- mechanics


@pytest.mark.parametrize("integrator", ["rk4", "euler"])
def test_energy_is_conserved_with_the_muscles_off(integrator):
    # With k = b = 0 the arm is a free inverted double pendulum: it falls, so a short
    # frame step (200 steps = 0.4 s) keeps these starts clear of the joint limits,
    # which would otherwise take energy out.
    params = arm.ArmParams(**MUSCLES_OFF, dt_s=0.002, integrator=integrator)
    state = torch.tensor(
        [
            [0.05, -0.1, 0.0, 0.3, 0.0, 0.9, 0.0, 0.0, 0.0],
            [-0.05, 0.1, 0.0, -0.3, 0.0, 0.9, 0.0, 0.0, 0.0],
            [0.0, 0.05, 0.2, -0.3, 0.0, 0.9, 0.0, 0.0, 0.0],
        ]
    )
    e0 = arm.energy(state, params)
    lim = torch.tensor(params.joint_limit_rad)
    peak_speed = torch.zeros(len(state))
    for _ in range(200):
        state = arm.step(state, torch.zeros(len(state), 4), params)
        assert (state[:, 0:2].abs() < lim).all(), "a joint limit was hit; the test start is wrong"
        peak_speed = torch.maximum(peak_speed, state[:, 2:4].abs().amax(1))
    assert (peak_speed > 1.0).all()  # the arm really moved (fell), energy was exchanged
    rel = ((arm.energy(state, params) - e0) / e0.abs()).abs()
    assert (rel < 0.01).all(), rel


@pytest.mark.parametrize("integrator", ["rk4", "euler"])
def test_held_command_drives_each_joint_to_its_equilibrium_without_gravity(integrator):
    params = arm.ArmParams(gravity_m_per_s2=0.0, integrator=integrator)
    r = torch.tensor([0.5, -0.6])
    action = torch.tensor([[0.5, r[0], 0.5, r[1]]])
    state = hold(arm_state(P.rest_angles_rad), action, params, 300)
    theta_eq = torch.tensor(params.equilibrium_centre_rad) + r * torch.tensor(params.equilibrium_half_range_rad)
    assert torch.allclose(state[0, 0:2], theta_eq, atol=1e-3)
    assert state[0, 2:4].abs().max() < 1e-3


def test_under_gravity_the_equilibrium_sags_and_cocontraction_stiffens_it():
    r = torch.tensor([0.2, 0.3])
    theta_eq = r * torch.tensor(P.equilibrium_half_range_rad)
    sag = []
    for c in (0.0, 0.5, 1.0):
        state = hold(arm_state(theta_eq.tolist()), torch.tensor([[c, r[0], c, r[1]]]), P, 300)
        assert state[0, 2:4].abs().max() < 1e-2  # settled
        sag.append((state[0, 0:2] - theta_eq).abs())
        # The static sag is what gravity explains: the muscle torque balances dV/dtheta.
        k, _, _ = arm.command_gains(torch.tensor([[c, r[0], c, r[1]]]), P)
        torque = -k[0] * (state[0, 0:2] - theta_eq)
        assert torch.allclose(torque, arm.gravity_torque(state[0, 0:2], P), atol=1e-2)
    for joint in range(2):
        assert sag[0][joint] > sag[1][joint] > sag[2][joint] > 0


def test_joint_limits_keep_the_hand_in_the_field_while_babbling():
    batch, steps = 256, 200
    state = arm.initial_state(P, batch, gen(0))
    actions = arm.babble(P, batch, steps, gen(1))
    lim = torch.tensor(P.joint_limit_rad)
    hand = []
    for t in range(steps):
        state = arm.step(state, actions[:, t], P)
        assert torch.isfinite(state).all()
        assert (state[:, 0:2].abs() <= lim + 1e-6).all()
        hand.append(arm.positions(state, P)[:, 0])  # (B, 2) pixels
    hand = torch.stack(hand, 1)  # (B, T, 2)
    assert hand[..., 0].min() >= 0 and hand[..., 0].max() <= P.width - 1
    assert hand[..., 1].min() >= 0 and hand[..., 1].max() <= P.height - 1
    # Babbling visits the workspace: both sides of the shoulder, near the floor and near the top.
    cx = (P.width - 1) / 2
    assert hand[..., 0].min() < cx - 25 and hand[..., 0].max() > cx + 25
    assert hand[..., 1].max() > P.height - 8 and hand[..., 1].min() < 8


def test_actions_are_clamped_into_range_with_gradients_only_inside():
    state = arm_state(P.rest_angles_rad)
    raw = torch.tensor([[3.0, -7.0, -2.0, 0.4]], requires_grad=True)
    clamped = torch.tensor([[1.0, -1.0, 0.0, 0.4]])
    assert torch.equal(arm.step(state, raw, P), arm.step(state, clamped, P))
    arm.step(state, raw, P)[:, 0:4].sum().backward()
    assert (raw.grad[0, 0:3] == 0).all() and raw.grad[0, 3] != 0


def test_step_is_differentiable_in_state_and_action():
    params = arm.ArmParams(substeps=2)
    state = arm_state((0.2, 0.5), (0.3, -0.4), ball=(0.4, 0.85, 0.05, -0.1), dtype=torch.float64).requires_grad_()
    action = torch.tensor([[0.3, 0.2, 0.7, -0.4]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda s, a: arm.step(s, a, params), (state, action))


# ----------------------------------------------------------------------------- ball and catch


def test_ball_starts_at_random_x_at_the_top():
    state = arm.initial_state(P, 500, gen(0))
    x = state[:, arm.BALL_X]
    assert x.abs().max() <= P.ball_x_range_m
    assert x.std() > 0.5 * P.ball_x_range_m / math.sqrt(3)  # uniform over the band, not a constant
    assert (x > 0.3).any() and (x < -0.3).any()
    y = state[:, arm.BALL_Y]
    assert (y - P.ball_start_height_m).abs().max() <= P.ball_start_height_spread_m + 1e-6
    assert (y > P.catch_line_height_m).all() and y.std() > 0
    assert (state[:, arm.BALL_VY] <= 0).all() and (state[:, arm.OMEGA1 : arm.OMEGA2 + 1] == 0).all()
    assert not arm.caught(state).any() and not arm.terminated(state).any()


def still(state):
    """Stiff commands whose equilibrium is the current posture."""
    r = arm.equilibrium_to_command(state[:, 0:2], P)  # (B, 2)
    ones = torch.ones(len(state))
    return torch.stack([ones, r[:, 0], ones, r[:, 1]], dim=-1)


def test_catch_needs_the_ball_in_range_and_then_the_ball_rides_on_the_hand():
    high, low = (-0.35, 0.9), (0.3, 1.2)
    for theta, expect in ((high, False), (low, True)):
        hand = arm.joints(arm_state(theta), P)[0, 2]
        assert (hand[1] > P.catch_line_height_m) == (not expect)
        state = arm_state(theta, ball=(hand[0].item(), hand[1].item(), 0.0, 0.0))
        after = arm.step(state, still(state), P)
        assert bool(arm.caught(after)[0]) == expect
        assert bool(arm.terminated(after)[0]) == expect  # the ball is still in the air
    # Once caught the ball follows the hand wherever the arm goes.
    state = after
    for _ in range(30):
        state = arm.step(state, torch.tensor([[0.2, -0.8, 0.2, 0.9]]), P)
        assert arm.caught(state)[0]
        assert torch.allclose(state[0, arm.BALL_X : arm.BALL_Y + 1], arm.joints(state, P)[0, 2], atol=1e-6)
    assert (state[0, 0:2] - torch.tensor(low)).abs().max() > 0.3  # the arm did move


def test_an_uncaught_ball_stops_on_the_floor():
    state = arm_state(P.rest_angles_rad, ball=(0.5, 0.3, 0.1, -1.0))
    action = torch.tensor([[0.5, 0.0, 0.5, 0.0]])
    state = hold(state, action, P, 40)
    assert not arm.caught(state)[0]
    assert state[0, arm.BALL_Y] == 0 and (state[0, arm.BALL_VX : arm.BALL_VY + 1] == 0).all()
    assert not arm.in_range(state, P)[0]


@pytest.mark.parametrize("policy", ["babble", "scripted"])
def test_caught_is_monotone(policy):
    world = arm.ArmWorld()
    actions = world.babble(24, P.episode_steps, gen(5)) if policy == "babble" else arm.scripted_catch_controller(P)
    roll = world.simulate(24, P.episode_steps, gen(4), actions=actions)
    assert roll.caught.dtype == torch.bool and roll.caught.shape == (24, P.episode_steps)
    assert (roll.caught[:, 1:].int() >= roll.caught[:, :-1].int()).all()
    assert not roll.caught[:, 0].any()
    if policy == "scripted":
        assert roll.caught[:, -1].float().mean() >= 0.8
        # The ball never reaches catching range early: the paper's time-averaged
        # catch value is capped well under 1.
        assert roll.caught.float().mean() < 0.7


def test_every_episode_is_long_enough_for_the_ball_to_reach_the_floor():
    never_catch = arm.ArmParams(catch_radius_m=1e-6)
    state = arm.initial_state(never_catch, 1000, gen(2))
    state = hold(state, torch.zeros(1000, 4), never_catch, never_catch.episode_steps - 1)
    assert not arm.caught(state).any()
    assert (state[:, arm.BALL_Y] == 0).all() and arm.terminated(state).all()


def test_soft_catch_score_is_a_differentiable_catch_surrogate():
    world = arm.ArmWorld()
    start = world.initial_state(16, gen(0))
    actions = world.babble(16, P.episode_steps, gen(1)).requires_grad_()
    roll = world.simulate(16, P.episode_steps, gen(0), actions=actions, state=start)
    score = world.soft_catch_score(roll.states)
    assert score.shape == (16,) and (score >= 0).all() and (score <= 1).all()
    score.sum().backward()
    assert torch.isfinite(actions.grad).all() and actions.grad.abs().sum() > 0
    # Caught episodes score 1, and the scripted controller scores far above babbling.
    scripted = world.simulate(16, P.episode_steps, gen(0), actions=arm.scripted_catch_controller(P), state=start)
    scripted_score = world.soft_catch_score(scripted.states)
    assert torch.allclose(scripted_score[scripted.caught[:, -1]], torch.ones(()))
    assert scripted_score.mean() > score.detach().mean() + 0.2


def test_soft_catch_trace_is_a_running_max_that_ends_at_the_score():
    world = arm.ArmWorld()
    start = world.initial_state(16, gen(0))
    roll = world.simulate(16, P.episode_steps, gen(0), actions=arm.scripted_catch_controller(P), state=start)
    trace = world.soft_catch_trace(roll.states)  # (B, T)
    assert trace.shape == roll.caught.shape and (trace >= 0).all() and (trace <= 1).all()
    assert (trace[:, 1:] >= trace[:, :-1]).all()  # never decreases, like caught-by-t
    assert torch.equal(trace[:, -1], world.soft_catch_score(roll.states))
    assert torch.allclose(trace[roll.caught], torch.ones(()))  # 1 from the catch on
    # Before the ball enters catching range nothing scores.
    assert (trace[~(arm.in_range(roll.states, P) | roll.caught).cummax(dim=1).values] == 0).all()


# ----------------------------------------------------------------------------- rendering and the world


def test_rollout_shapes_dtypes_and_frames():
    world = arm.ArmWorld()
    roll = world.simulate(3, 12, gen(0), actions=world.babble(3, 12, gen(1)))
    assert world.name == "arm" and world.object_names == ("arm", "ball") and world.action_dim == 4
    assert roll.frames.shape == (3, 12, 1, 45, 120) and roll.frames.dtype == torch.float32
    assert roll.frames.min() >= 0 and roll.frames.max() <= 1
    assert roll.positions.shape == (3, 12, 2, 2) and roll.masks.shape == (3, 12, 2, 45, 120)
    assert roll.states.shape == (3, 12, arm.STATE_DIM) and roll.motors.shape == (3, 12, 4)
    for tensor in (roll.frames, roll.positions, roll.states):
        assert torch.isfinite(tensor).all()
    layers = world.layers(roll.states[:, 0])
    assert layers.shape == (3, 2, 45, 120)
    # Same intensity for body and world: both layers peak near 1.
    assert (layers.amax(dim=(2, 3)) > 0.9).all()
    assert roll.masks[:, :, 0].sum() > 0 and roll.masks[:, :, 1].sum() > 0
    # The ball's mask sits on its drawn position.
    ball_px = roll.positions[0, 0, 1].round().long()
    assert roll.masks[0, 0, 1, ball_px[1], ball_px[0]]


def test_a_smaller_render_shows_the_same_world():
    small = arm.ArmWorld(height=23, width=60)
    big = arm.ArmWorld()
    a = small.simulate(2, 20, gen(0), actions=small.babble(2, 20, gen(1)))
    b = big.simulate(2, 20, gen(0), actions=big.babble(2, 20, gen(1)))
    assert a.frames.shape == (2, 20, 1, 23, 60)
    assert torch.equal(a.states, b.states)  # physics in metres: the render size changes nothing
    # Pixel positions scale with the field (both put the shoulder at the bottom centre).
    assert torch.allclose(a.positions[..., 0] - 29.5, (b.positions[..., 0] - 59.5) * 23 / 45, atol=1e-3)
    assert (a.frames.amax(dim=(2, 3, 4)) > 0.5).all()


def test_determinism_per_seed():
    world = arm.ArmWorld()
    run = lambda seed: world.simulate(4, 15, gen(seed), actions=world.babble(4, 15, gen(seed + 100)))  # noqa: E731
    a, b, c = run(0), run(0), run(1)
    assert torch.equal(a.frames, b.frames) and torch.equal(a.states, b.states)
    assert not torch.equal(a.states[:, 0], c.states[:, 0])
    assert torch.equal(arm.babble(P, 4, 15, gen(3)), arm.babble(P, 4, 15, gen(3)))


def test_babbling_commands_are_in_range_and_smooth():
    actions = arm.babble(P, 64, 200, gen(0))
    c, r = actions[..., 0::2], actions[..., 1::2]
    assert actions.shape == (64, 200, 4)
    assert c.min() >= 0 and c.max() <= 1 and r.min() >= -1 and r.max() <= 1
    assert c.min() < 0.05 and c.max() > 0.95 and r.min() < -0.95 and r.max() > 0.95  # the full ranges
    jump = (actions[:, 1:] - actions[:, :-1]).abs().mean()
    assert jump < 0.5 * (actions - actions.mean((0, 1))).abs().mean()  # correlated in time, not white noise


# ----------------------------------------------------------------------------- parameters and calibration


@pytest.mark.parametrize(
    "override",
    [
        dict(catch_radius_m=-0.01),
        dict(joint_limit_rad=(1.2, 1.75)),  # the hand could reach below the floor
        dict(forearm_length_m=0.6),  # the reach would leave the field at the top
        dict(integrator="leapfrog"),
        dict(stiffness_min_nm_per_rad=(100.0, 6.0)),  # min above max
        dict(rest_angles_rad=(0.1,)),
        dict(height=0),
        dict(catch_line_height_m=0.95),
    ],
)
def test_invalid_parameters_raise(override):
    with pytest.raises(ParamError):
        arm.ArmParams(**override)


def test_parameters_accept_lists_from_config_files():
    params = arm.ArmParams(joint_limit_rad=[0.7, 1.75])
    assert params.joint_limit_rad == (0.7, 1.75)
    assert dataclasses.replace(params, catch_radius_m=0.05).catch_radius_m == 0.05


def test_calibration_babbling_rarely_catches_and_the_scripted_controller_mostly_does():
    path = Path(__file__).resolve().parents[1] / "bench" / "calibrate_catching.py"
    spec = importlib.util.spec_from_file_location("calibrate_catching", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    result = module.calibrate(n_episodes=300, seed=0)
    assert result["n_episodes"] == 300 and result["seeds"] == {"starts": 0, "babble": 1}
    assert result["babble_catch_rate"] < 0.2
    assert result["scripted_catch_rate"] >= 0.9
