"""Properties of every world (dm_control style), the ballistic and puck physics, the renderer,
the Gymnasium wrappers against the batched simulators, and the dataset cache."""

import math
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import nfwm.envs  # noqa: F401  (registers the envs)
from nfwm import data
from nfwm.worlds import WORLD_NAMES, ParamError, make_world, render
from nfwm.worlds.ballistic import BallisticParams, closed_form
from nfwm.worlds.puck import PuckParams


def episode(world, batch, steps, seed):
    """A rollout of `world` from `seed` (the arm babbles)."""
    actions = "babbling" if world.action_dim else None
    return data.generate(world, batch, steps, seed, actions)


# ---------------------------------------------------------------- every world
@pytest.mark.parametrize("name", WORLD_NAMES)
def test_shapes_dtypes_finite_range(name):
    world = make_world(name)
    r = episode(world, 8, 20, 0)
    c, h, w = world.frame_shape
    assert r.frames.shape == (8, 20, c, h, w) and r.frames.dtype == torch.float32
    assert torch.isfinite(r.frames).all() and torch.isfinite(r.states).all()
    assert r.frames.min() >= 0 and r.frames.max() <= 1
    k = len(world.object_names)
    assert r.positions.shape == (8, 20, k, 2)
    assert r.masks.shape == (8, 20, k, h, w) and r.masks.dtype == torch.bool
    assert r.masks.flatten(2, 4).any(-1).all(), "every object is visible in every frame"
    if world.action_dim:
        assert r.motors.shape == (8, 20, world.action_dim)


@pytest.mark.parametrize("name", WORLD_NAMES)
def test_same_seed_same_data_other_seed_other_data(name):
    world = make_world(name)
    a, b, c = episode(world, 4, 15, 7), episode(world, 4, 15, 7), episode(world, 4, 15, 8)
    assert torch.equal(a.frames, b.frames) and torch.equal(a.states, b.states)
    assert not torch.equal(a.frames, c.frames)


@pytest.mark.parametrize("name", WORLD_NAMES)
def test_randomised_starts(name):
    world = make_world(name)
    start = world.initial_state(64, torch.Generator().manual_seed(0))
    pos = world.positions(start)  # (B, K, 2)
    # Every object's start position varies across episodes (the arm's too).
    assert (pos.std(dim=0) > 0.5).all()


@pytest.mark.parametrize("name", WORLD_NAMES)
def test_step_is_pure(name):
    world = make_world(name)
    g = torch.Generator().manual_seed(3)
    s = world.initial_state(5, g)
    a = torch.rand(5, world.action_dim, generator=g) if world.action_dim else None
    s_copy = s.clone()
    assert torch.equal(world.step(s, a), world.step(s, a))
    assert torch.equal(s, s_copy), "step must not modify its input"


@pytest.mark.parametrize("name", WORLD_NAMES)
def test_objects_stay_in_view(name):
    world = make_world(name)
    r = episode(world, 256, 50, 11)
    h, w = world.params.height, world.params.width
    p = r.positions
    assert (p[..., 0] >= 0).all() and (p[..., 0] <= w - 1).all()
    assert (p[..., 1] >= 0).all() and (p[..., 1] <= h - 1).all()


@pytest.mark.parametrize("name", WORLD_NAMES)
def test_bad_parameter_raises(name):
    with pytest.raises(ParamError):
        make_world(name, height=-3)
    with pytest.raises(ParamError, match="unknown"):
        make_world(name, not_a_parameter=1)


# ---------------------------------------------------------------- ballistic
def test_ballistic_matches_closed_form_parabola():
    world = make_world("ballistic")
    r = episode(world, 64, 50, 5)
    t = torch.arange(50, dtype=torch.float32)
    expected = closed_form(r.states[:, 0], t, world.params)  # (B, T, 2)
    torch.testing.assert_close(r.positions[:, :, 0], expected, rtol=0, atol=1e-4)


def test_ballistic_stays_in_view_over_10000_starts():
    p = BallisticParams()
    start = make_world("ballistic").initial_state(10_000, torch.Generator().manual_seed(0))
    pos = closed_form(start, torch.arange(p.episode_steps, dtype=torch.float32), p)
    assert (pos >= p.margin_px - 1e-4).all()
    assert (pos[..., 0] <= p.width - 1 - p.margin_px + 1e-4).all()
    assert (pos[..., 1] <= p.height - 1 - p.margin_px + 1e-4).all()


def test_ballistic_speeds_stay_under_teleport_threshold():
    r = episode(make_world("ballistic"), 1000, 50, 2)
    step = (r.positions[:, 1:] - r.positions[:, :-1]).norm(dim=-1)
    assert step.max() < 3.0
    assert 0.3 < step.median() < 1.2


def test_empty_frame_mse_is_the_paper_scale():
    r = episode(make_world("ballistic"), 256, 50, 4)
    mse_empty = (r.frames**2).mean().item()
    assert abs(mse_empty - math.pi / 1024) < 3e-4  # pi sigma^2 / (H W) for sigma = 1 px


# ---------------------------------------------------------------- puck
def test_puck_speed_decays_by_friction_law_between_bounces():
    p = PuckParams(friction_per_step=0.05)
    world = make_world("puck", friction_per_step=0.05)
    s = torch.tensor([[15.0, 15.0, 0.3, 0.1]])
    for _ in range(10):  # far from any wall over these steps
        nxt = world.step(s)
        ratio = nxt[0, 2:].norm() / s[0, 2:].norm()
        assert abs(ratio.item() - math.exp(-p.friction_per_step)) < 1e-6
        s = nxt


def test_resting_puck_slides_to_rest():
    from nfwm.worlds.puck import RESTING_PUCK

    world = make_world("puck", **RESTING_PUCK)
    state = world.initial_state(64, torch.Generator().manual_seed(0))
    start = state[:, 2:].norm(dim=1)
    for _ in range(16):
        state = world.step(state, None)
    assert (state[:, 2:].norm(dim=1) < 0.01 * start).all()
    default = make_world("puck")
    state = default.initial_state(64, torch.Generator().manual_seed(0))
    for _ in range(16):
        state = default.step(state, None)
    assert (state[:, 2:].norm(dim=1) > 0.5 * start).all()  # the default keeps sliding


def test_puck_wall_bounce_keeps_speed_and_mirrors_velocity():
    world = make_world("puck", friction_per_step=0.0)
    right = world.params.width - 1 - world.params.wall_px
    s = torch.tensor([[right - 0.2, 10.0, 0.5, 0.25]])
    nxt = world.step(s)
    assert torch.allclose(nxt[0, 2:], torch.tensor([-0.5, 0.25]))
    assert abs(nxt[0, 0].item() - (right - 0.3)) < 1e-5  # mirrored back inside
    assert abs(nxt[0, 2:].norm().item() - s[0, 2:].norm().item()) < 1e-6


def test_puck_never_leaves_the_field():
    world = make_world("puck", friction_per_step=0.0, max_speed_px_per_step=2.5)
    r = world.simulate(512, 300, torch.Generator().manual_seed(0))
    w = world.params.wall_px
    assert (r.positions >= w - 1e-4).all()
    assert (r.positions <= world.params.width - 1 - w + 1e-4).all()


# ---------------------------------------------------------------- renderer
def test_renderer_gradcheck_in_positions():
    centres = torch.tensor([[3.2, 4.7]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda c: render.points(c, 1.0, 8, 9), (centres,))
    a = torch.tensor([[1.3, 2.1]], dtype=torch.float64, requires_grad=True)
    b = torch.tensor([[6.4, 5.2]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b: render.segments(a, b, 0.8, 8, 9), (a, b))
    layers = torch.rand(2, 3, 5, 6, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda stack: render.union(stack, dim=1), (layers,))


def test_renderer_gradient_is_nonzero_and_points_the_right_way():
    c = torch.tensor([[10.0, 12.0]], requires_grad=True)
    frame = render.points(c, 1.0, 32, 32)
    frame[0, 12, 11].backward()  # a pixel one to the right of the centre
    assert c.grad[0, 0] > 0 and abs(c.grad[0, 1]) < 1e-6


def test_union_saturates_in_unit_range():
    layers = torch.ones(1, 2, 4, 4)
    assert torch.equal(render.union(layers, dim=1), torch.ones(1, 4, 4))


# ---------------------------------------------------------------- Gymnasium
@pytest.mark.parametrize("env_id", list(nfwm.envs.ENV_IDS))
def test_env_passes_checker(env_id):
    env = gym.make(env_id, render_mode="rgb_array")
    check_env(env.unwrapped, skip_render_check=False)
    obs, _ = env.reset(seed=0)
    img = env.render()
    assert img.dtype == np.uint8 and img.shape == obs.shape[1:] + (3,)


@pytest.mark.parametrize("env_id", list(nfwm.envs.ENV_IDS))
def test_env_matches_batched_simulator(env_id):
    world_name = nfwm.envs.ENV_IDS[env_id]
    env = gym.make(env_id).unwrapped
    world = env.world
    steps = 25
    g = torch.Generator().manual_seed(99)
    actions = torch.rand(1, steps, world.action_dim, generator=g) if world.action_dim else None
    if actions is not None:
        actions[..., 1::2] = actions[..., 1::2] * 2 - 1  # R in [-1, 1]
    obs, _ = env.reset(seed=42)
    frames = [obs]
    for t in range(steps - 1):
        a = actions[0, t].numpy() if actions is not None else 0
        obs, *_ = env.step(a)
        frames.append(obs)
    sim = world.simulate(1, steps, torch.Generator().manual_seed(42), actions=actions)
    assert np.array_equal(np.stack(frames), sim.frames[0].numpy()), world_name


def test_env_seeding_only_through_reset():
    env = gym.make("nfwm/Ballistic-v0")
    a, _ = env.reset(seed=3)
    b, _ = env.reset(seed=3)
    c, _ = env.reset(seed=4)
    assert np.array_equal(a, b) and not np.array_equal(a, c)


# ---------------------------------------------------------------- dataset cache
def test_cache_round_trip_and_key(tmp_path):
    world = make_world("puck")
    a = data.load_or_generate(world, 40, 12, 1, cache_dir=tmp_path)
    files = list(tmp_path.iterdir())
    assert len(files) == 1
    b = data.load_or_generate(world, 40, 12, 1, cache_dir=tmp_path)
    assert torch.equal(a.frames, b.frames) and torch.equal(a.masks, b.masks)
    data.load_or_generate(make_world("puck", friction_per_step=0.1), 40, 12, 1, cache_dir=tmp_path)
    data.load_or_generate(world, 40, 12, 2, cache_dir=tmp_path)
    assert len(list(tmp_path.iterdir())) == 3, "parameters and seed are part of the key"


def test_first_sequences_do_not_depend_on_n():
    world = make_world("ballistic")
    small, large = data.generate(world, 10, 8, 0), data.generate(world, 300, 8, 0)
    assert torch.equal(small.states, large.states[:10])


def test_corrupt_cache_is_regenerated(tmp_path):
    world = make_world("ballistic")
    a = data.load_or_generate(world, 16, 10, 0, cache_dir=tmp_path)
    (path,) = tmp_path.iterdir()
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])  # truncated
    b = data.load_or_generate(world, 16, 10, 0, cache_dir=tmp_path)
    assert torch.equal(a.frames, b.frames)
    assert path.read_bytes() == raw


def test_killed_cache_write_leaves_no_file(tmp_path):
    # A child process is killed while writing; no file that a reader would load may remain.
    code = (
        "import os, signal, nfwm.io as io\n"
        "real = os.replace\n"
        "def die(*a, **k): os.kill(os.getpid(), signal.SIGKILL)\n"
        "io.os.replace = die\n"
        "from nfwm import data\nfrom nfwm.worlds import make_world\n"
        f"data.load_or_generate(make_world('ballistic'), 16, 10, 0, cache_dir={str(tmp_path)!r})\n"
    )
    proc = subprocess.run([sys.executable, "-c", code])
    assert proc.returncode == -9
    assert not list(tmp_path.glob("*.pt")), "only a hidden temporary may remain"
    b = data.load_or_generate(make_world("ballistic"), 16, 10, 0, cache_dir=tmp_path)
    assert b.frames.shape[0] == 16 and len(list(tmp_path.glob("*.pt"))) == 1
