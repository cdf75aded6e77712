"""The catching run's episodes: the protocol's hold command, the catch predictor's exploratory
episodes and their ball-counterfactual replays, episode starts, deployment in the real simulator."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import Tensor

from ... import data as datasets
from ...precision import autocast
from ...worlds import Rollout, World, arm
from ..prediction import EVAL_BATCH
from .settings import CatchPredictorSettings


def hold_command(params: arm.ArmParams) -> Tensor:
    """(4,) the command of the first n_observed - 1 steps: half co-contraction, equilibrium at
    the rest posture corrected for the sag under gravity at that stiffness."""
    rest = torch.tensor(params.rest_angles_rad)[None]  # (1, 2)
    k, _, _ = arm.command_gains(torch.tensor([[0.5, 0.0, 0.5, 0.0]]), params)  # (1, 2)
    r = arm.equilibrium_to_command(rest + arm.gravity_torque(rest, params) / k, params)[0]  # (2,)
    return torch.tensor([0.5, float(r[0]), 0.5, float(r[1])])


def with_hold(controller, hold: Tensor, n_observed: int):
    """The controller, with the hold command for t < n_observed - 1 (the protocol's start)."""

    def wrapped(t: int, frame, state: Tensor) -> Tensor:
        if t < n_observed - 1:
            return hold.to(state).expand(state.shape[0], -1)
        return controller(t, frame, state)

    return wrapped


class ExploratoryController:
    """The mix of behaviours that makes catches (and near misses) occur in the catch predictor's data.

    Per episode, drawn from the generator: motor babbling; the scripted catch controller
    (which reads the true state) after a random delay spent on a random held command, with
    clipped Ornstein-Uhlenbeck noise of a random std added to its commands; the scripted
    controller aimed at the ball shifted sideways by a random offset (the hand then passes
    the ball at about that distance: near misses teach the predictor how close is caught);
    or one random held command for the whole episode. Deterministic given the generator.
    """

    MODES = ("babble", "scripted", "offset", "hold")

    def __init__(
        self, params: arm.ArmParams, batch: int, steps: int, generator: torch.Generator, s: CatchPredictorSettings
    ):
        u = torch.rand(batch, 4, generator=generator)
        p = torch.tensor([s.mix_babble, s.mix_scripted, s.mix_offset, s.mix_hold])
        edges = torch.cumsum(p / p.sum(), 0)  # (4,)
        self.mode = (u[:, 0:1] >= edges[None, :-1]).sum(1)  # (B,) an index into MODES
        self.offset = (2 * u[:, 3] - 1) * s.offset_max_m  # (B,) metres
        self.babble = arm.babble(params, batch, steps, generator)  # (B, T, 4)
        noise = arm.ornstein_uhlenbeck(batch, steps, 4, params.babble_time_constant_steps, generator)  # (B, T, 4)
        self.noise = noise * (u[:, 1] * s.scripted_noise_max)[:, None, None]  # per-episode std
        held = torch.rand(batch, 4, generator=generator)
        held[:, 1::2] = 2 * held[:, 1::2] - 1  # C uniform in [0, 1], R in [-1, 1]
        self.held = held  # (B, 4)
        self.delay = (u[:, 2] * s.scripted_delay_max_s / params.dt_s).long()  # (B,) steps
        self.scripted = arm.scripted_catch_controller(params)

    def __call__(self, t: int, frame, state: Tensor) -> Tensor:
        scripted = (self.scripted(t, frame, state) + self.noise[:, t]).clamp(-1.0, 1.0)
        scripted[:, 0::2] = scripted[:, 0::2].clamp(0.0, 1.0)
        scripted = torch.where((t < self.delay)[:, None], self.held, scripted)
        shifted = state.clone()
        shifted[:, arm.BALL_X] += self.offset  # the controller chases a ball that is not there
        offset = self.scripted(t, frame, shifted)
        choices = torch.stack([self.babble[:, t], scripted, offset, self.held], dim=1)  # (B, 4 modes, 4)
        return choices[torch.arange(len(state)), self.mode]  # (B, 4)


def exploratory_episodes(world: World, n: int, seed: int, n_observed: int, s: CatchPredictorSettings) -> Rollout:
    """n real episodes of `episode_steps` states under the exploratory mix (labels in .caught)."""
    gen = torch.Generator().manual_seed(int(seed))
    steps, hold, parts = world.params.episode_steps, hold_command(world.params), []
    for start in range(0, n, datasets.CHUNK):
        b = min(datasets.CHUNK, n - start)
        state = world.initial_state(b, gen)
        ctrl = with_hold(ExploratoryController(world.params, b, steps, gen, s), hold, n_observed)
        parts.append(world.simulate(b, steps, gen, actions=ctrl, state=state))
    return datasets.cat_rollouts(parts)


# A removed ball is put this far to the side: it renders as nothing and can never be caught.
BALL_REMOVED_X_M = 1.0e3


def replay(world: World, rollout: Rollout, ball: Tensor) -> Rollout:
    """The episodes' arm starts and command sequences re-simulated with other balls.

    ball (N, 4): the start x, y (m), vx, vy (m/s) of each replay's ball. The commands are
    replayed open loop, so in a replay they no longer depend on where the ball is."""
    state = rollout.states[:, 0].clone()  # (N, S)
    state[:, arm.BALL_X : arm.BALL_VY + 1] = ball
    state[:, arm.CAUGHT] = 0.0
    return world.simulate(len(state), rollout.states.shape[1], torch.Generator(), actions=rollout.motors, state=state)


def without_ball(world: World, rollout: Rollout) -> Rollout:
    """The same arm motion with the ball out of the scene (label 0 at every step)."""
    ball = rollout.states[:, 0, arm.BALL_X : arm.BALL_VY + 1].clone()  # (N, 4)
    ball[:, 0], ball[:, 2] = BALL_REMOVED_X_M, 0.0
    return replay(world, rollout, ball)


def predictor_episodes(world: World, n: int, seed: int, n_observed: int, s: CatchPredictorSettings) -> Rollout:
    """The catch predictor's real episodes: n exploratory episodes, then `counterfactual_balls`
    replays of each with a re-drawn ball, then ball-removed replays of the first
    round(ball_removed_fraction * n) (cycling through them when the fraction exceeds 1)."""
    episodes = exploratory_episodes(world, n, seed, n_observed, s)
    parts = [episodes]
    gen = torch.Generator().manual_seed(int(seed) + 1)
    for _ in range(s.counterfactual_balls):
        ball = world.initial_state(n, gen)[:, arm.BALL_X : arm.BALL_VY + 1]  # (n, 4) re-drawn balls
        parts.append(replay(world, episodes, ball))
    n_removed = round(s.ball_removed_fraction * n)
    if n_removed:
        parts.append(without_ball(world, episodes[torch.arange(n_removed) % n]))
    return datasets.cat_rollouts(parts)


def episode_starts(world: World, n: int, seed: int, n_observed: int) -> EpisodeStarts:
    """The first n_observed + 1 real frames and states of n episodes under the hold command."""
    return starts_of(world, world.initial_state(n, torch.Generator().manual_seed(int(seed))), n_observed)


def starts_of(world: World, starts: Tensor, n_observed: int) -> EpisodeStarts:
    """The first n_observed + 1 real frames and states from start states (N, S) under the hold command."""
    hold = hold_command(world.params).to(starts).expand(len(starts), n_observed + 1, -1).contiguous()
    r = world.simulate(len(starts), n_observed + 1, torch.Generator(), actions=hold, state=starts)
    return EpisodeStarts(frames=r.frames, states=r.states)


def evaluation_starts(world: World, n: int, seed: int = datasets.EVAL_EPISODES_SEED) -> Tensor:
    """(n, S) start states of the evaluation episodes: the first draw of a generator seeded `seed`,
    the same for every model, seed and policy (and as bench/calibrate_catching.py draws them)."""
    return world.initial_state(n, torch.Generator().manual_seed(int(seed)))


@torch.no_grad()
def deploy(world: World, controller, starts: Tensor) -> Rollout:
    """Real-simulator episodes of `episode_steps` states from starts (N, S) under a controller
    called as controller(t, real frame (B, 1, H, W), true state (B, S)); batched by EVAL_BATCH
    episodes (a controller with memory starts afresh at t = 0 of each batch)."""
    parts = []
    for i in range(0, len(starts), EVAL_BATCH):
        s = starts[i : i + EVAL_BATCH]
        parts.append(world.simulate(len(s), world.params.episode_steps, torch.Generator(), actions=controller, state=s))
    return datasets.cat_rollouts(parts)


def catch_rate(rollout: Rollout) -> float:
    """Fraction of episodes whose ball was caught by the last state."""
    return float(rollout.caught[:, -1].float().mean())


def catch_targets(
    world: World, rollout: Rollout, target: str, sigma_m: float = 0.0, catch_weight: float = 0.0
) -> Tensor:
    """(N, T) the catch predictor's per-step targets of real episodes: caught-by-t, or the soft
    trace with length scale sigma_m (0 = the world's soft_catch_sigma_m) blended with
    caught-by-t at weight catch_weight."""
    caught = rollout.caught.float()
    if target == "soft_catch":
        params = dataclasses.replace(world.params, soft_catch_sigma_m=sigma_m) if sigma_m > 0 else world.params
        return (1 - catch_weight) * arm.soft_catch_trace(rollout.states, params) + catch_weight * caught
    return caught


@dataclass
class LabelledViews:
    """The catch predictor's data, in the (frames, motors) shape `fit` batches."""

    frames: Tensor
    """(N, T, 1, H, W) what the catch predictor reads: v_0 the real first frame, then the
    world model's reconstruction of each frame (the real frames for the physics baseline)."""
    labels: Tensor
    """(N, T) float in [0, 1], from the real simulator: caught-by-t (0/1) or the soft catch
    trace, per `catch_predictor.target`."""

    @property
    def motors(self) -> Tensor:
        return self.labels[..., None]  # (N, T, 1): fit's per-step side array carries the labels


@dataclass
class EpisodeStarts:
    """The policy's data: real episode starts, in the (frames, motors) shape `fit` batches."""

    frames: Tensor
    """(N, n_observed + 1, 1, H, W) the first real frames under the hold command (the world
    model observes n_observed of them; fit needs one more than it observes)."""
    states: Tensor
    """(N, n_observed + 1, S) the true states of those frames (the physics simulator starts at [:, 0])."""

    @property
    def motors(self) -> Tensor:
        return self.states  # fit's per-step side array carries the true states


@torch.no_grad()
def views_of(world_model, rollout: Rollout, n_observed: int, device, precision: str = "float32") -> Tensor:
    """(N, T, 1, H, W) float32: v_0 = the real first frame, v_t = the frozen world model's
    reconstruction of frame t while it replays the rollout (observing its first n_observed frames,
    its real commands throughout); the real frames themselves when world_model is None.

    precision: "bfloat16" replays under bfloat16 autocast, as the catch predictor's and the
    policy's training steps run their world model (faster on AMX: docs/performance.md);
    the world model's reported blind MSE replays in float32 (the default)."""
    if world_model is None:
        return rollout.frames
    device, out = torch.device(device), []
    for i in range(0, len(rollout.frames), EVAL_BATCH):
        f = rollout.frames[i : i + EVAL_BATCH].to(device)  # (b, T, 1, H, W)
        with autocast(device, precision):
            preds = world_model.rollout(
                f, rollout.motors[i : i + EVAL_BATCH].to(device), n_observed
            )  # (b, T-1, 1, H, W)
        out.append(torch.cat([f[:, :1], preds.float()], dim=1).cpu())
    return torch.cat(out)
