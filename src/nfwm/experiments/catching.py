"""Experiment 2: a catching policy learned inside a frozen world model, and the physics baseline.

One run = the arm world x one model (neural_field, vae_lstm, conv_lstm, or "physics") x one
seed, in the paper's three stages, each trained by `nfwm.training.fit` in its own
subdirectory (checkpoint.pt, metrics.jsonl, config.toml) and resumable on its own:

    1 world_model/      the arm world model from motor babbling, next-frame prediction: it
                        sees the first n_observed frames, the motor commands throughout
                        (skipped for "physics")
    2 catch_predictor/  a CNN + LSTM trained with per-timestep BCE to say whether the ball
                        has been caught by step t, reading the FROZEN world model's
                        reconstructions while it replays real exploratory episodes (it
                        observes their first n_observed real frames and gets their real
                        commands throughout); labels from the real simulator. "physics"
                        reads the real frames instead.
    3 policy/           the policy, trained inside the frozen world model and scored by the
                        frozen catch predictor, by gradients through both over whole
                        imagined episodes from real episode starts (`nfwm.models.policy`);
                        no real-environment step is taken while it learns. "physics" trains
                        the same policy through the differentiable true simulator and renderer.

Deployment: every policy runs in the real simulator, seeing real frames, on the same
`eval_episodes` start states drawn from `nfwm.data.EVAL_EPISODES_SEED` (no training set
uses that seed); catch rate = caught / eval_episodes. The real catch rate is also measured
at the start and at every `policy.eval_every` steps of policy training (the paper's Fig. 4).

Episode protocol (training, data and deployment alike): `world.params.episode_steps`
states; for t < n_observed - 1 the command is the fixed `HOLD` posture command, after
that the controller's. So the n_observed frames a world model observes never depend on
the policy being trained.

Settings (`cfg.extra`, checked here; defaults in the dataclasses below):

    eval_episodes, figure_episodes, analysis_sequences, physics_scorer
    [extra.catch_predictor]  n_episodes, n_test_episodes, steps, batch_size, lr, ... and the
                             exploration mix that makes catches occur in its data
    [extra.policy]           n_starts, steps, batch_size, lr, eval_every, segment_steps, ...

Outputs in the run directory: `config.toml`, the three stage directories, `rollouts.npz`
(held-out babbling rollouts of the world model with masks, positions and, for the
neural field, the motor-gated channels; the deployed policy's trajectories on a few
evaluation episodes) and, last, `metrics.json`.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional

import numpy as np
import torch
from torch import Tensor

from .. import checkpoint
from .. import data as datasets
from ..analysis import metrics
from ..config import ModelConfig, RunConfig, config_hash, parse_dataclass, to_dict, to_toml, validate
from ..io import NfwmError, atomic_savez, atomic_write_json, atomic_write_text
from ..models import build_model, count_parameters
from ..models.catch_predictor import CatchPredictor
from ..models.policy import PhysicsSimulator, Policy, PolicyController, PolicyTrainer, WorldModelSimulator
from ..training import derive_seed, fit, resolve_device
from ..worlds import Rollout, World, make_world
from ..worlds import arm

PHYSICS = "physics"
# The paper's own physics baseline: the true simulator, scored by a catch predictor on real frames.
PHYSICS_PREDICTOR = "physics_predictor"
PHYSICS_MODELS = (PHYSICS, PHYSICS_PREDICTOR)
WORLD_MODELS = ("neural_field", "vae_lstm", "conv_lstm")
EVAL_BATCH = 64
# The catch predictor's held-out episodes: a fixed seed beside nfwm.data's held-out ones, which
# no training set reaches (those use derive_seed of the run's small seed).
CATCH_TEST_SEED = datasets.TEST_SEED + 17
# The validation episodes every setting of the presets was chosen on (extra.eval_episodes_seed).
VALIDATION_EPISODES_SEED = 777_777


# ---------------------------------------------------------------------------------- settings

@dataclass
class CatchPredictorSettings:
    """Stage 2: the catch predictor, its data and its training."""

    n_episodes: int = 512
    """Real exploratory episodes it is trained on."""
    n_test_episodes: int = 128
    """Held-out exploratory episodes its accuracy is measured on."""
    steps: int = 300
    """Adam steps."""
    batch_size: int = 32
    """Episodes per minibatch."""
    lr: float = 1e-3
    """Peak learning rate (the run's train.lr_schedule and warmup apply)."""
    grad_clip: float = 1.0
    """Its own gradient-norm clip (0 = off); never the world model's."""
    target: Literal["caught", "soft_catch"] = "caught"
    """What it learns to predict at each step t, from the real simulator: "caught" (the
    paper's: 0/1, caught by t) or "soft_catch" (`arm.soft_catch_trace`: the closest approach
    of hand and ball in catching range so far, exp(-d^2 / 2 sigma^2), 1 once caught), a
    graded label whose gradient reaches the policy before its hand is near the ball."""
    target_sigma_m: float = 0.0
    """The soft target's length scale sigma, metres (0 = the world's `soft_catch_sigma_m`).
    Near the catch radius a near miss scores well under a catch."""
    target_catch_weight: float = 0.0
    """The soft target blended with the catch itself: (1 - w) soft trace + w caught-by-t, so a near
    miss scores at most 1 - w while a catch scores 1 (the soft part keeps the gradient's reach)."""
    counterfactual_balls: int = 0
    """Ball-counterfactual replays per exploratory episode: its arm start and its command
    sequence re-simulated with a re-drawn ball, labelled by the simulator. The commands then
    no longer depend on the ball, so the style of motion stops predicting the label."""
    ball_removed_fraction: float = 0.0
    """Ball-removed replays, as a fraction of n_episodes: an episode's arm start and commands
    re-simulated with the ball out of the scene (label 0 at every step)."""
    retries: int = 0
    """Trainings from another initialisation while the predictor is unfit on its held-out episodes."""
    min_auc: float = 0.75
    """Unfit: a held-out last-step AUC under this."""
    max_probe_ratio: float = 1.0
    """Unfit: a held-out ball probe (P(caught) with the ball removed / with it) over this, i.e. it
    scores the motion rather than the catch."""
    channels: tuple = (8, 16, 16)
    """Output maps of its stride-2 convolutions."""
    feature_dim: int = 64
    """Per-frame feature size."""
    hidden_dim: int = 32
    """LSTM hidden size."""
    mix_babble: float = 0.15
    """Fraction of episodes under motor babbling."""
    mix_scripted: float = 0.35
    """Fraction under the scripted catch controller with noise and a random late start."""
    mix_offset: float = 0.35
    """Fraction under the scripted controller aimed beside the ball (near misses and close catches)."""
    mix_hold: float = 0.15
    """Fraction under one random held command (a random posture)."""
    offset_max_m: float = 0.25
    """An offset episode aims at the ball shifted sideways by a distance uniform in [-this, this], metres."""
    scripted_noise_max: float = 0.2
    """A scripted episode's command noise std is uniform in [0, this] (OU noise, clipped)."""
    scripted_delay_max_s: float = 0.1
    """A scripted episode holds a random command for a time uniform in [0, this] seconds first."""


@dataclass
class PolicySettings:
    """Stage 3: the policy and its training inside the frozen simulator."""

    n_starts: int = 256
    """Real episode starts (first frames and states) the imagined episodes begin from."""
    steps: int = 200
    """Adam steps."""
    batch_size: int = 16
    """Imagined episodes per minibatch."""
    lr: float = 1e-3
    """Peak learning rate."""
    grad_clip: float = 1.0
    """Its own gradient-norm clip (0 = off); never the world model's."""
    eval_every: int = 50
    """Real catch rate on the evaluation episodes every this many steps (and at the end); recorded, never used."""
    restarts: int = 1
    """Policies trained from different initialisations; the one kept has the highest imagined catch
    probability on `selection_starts` held-out starts, by the frozen simulator and scorer alone."""
    selection_starts: int = 64
    """Held-out training-distribution episode starts (their own seed) the restarts are compared on."""
    segment_steps: int = 0
    """Recompute each run of this many time steps in the backward pass (0 = store all)."""
    objective: Literal["mean_prob", "mean_log_prob", "final_prob", "final_log_prob"] = "mean_prob"
    """What is maximised: the timestep-averaged predicted catch probability (the paper's), the mean
    of its log, the predicted probability of a catch by the end, or its log. Under a log objective
    the soft catch scorer maximises the log soft catch score."""
    action_reg: float = 0.01
    """Weight of the mean squared pre-activation of the commands (keeps sigmoid and tanh out of saturation)."""
    smoothness_reg: float = 0.0
    """Weight of the mean squared change of the commands from one driven step to the next."""
    channels: tuple = (8, 16, 16)
    """Output maps of its stride-2 convolutions."""
    feature_dim: int = 64
    """Per-frame feature size."""
    hidden_dim: int = 64
    """GRU hidden size."""
    frame_skip: bool = False
    """The head also reads the current frame's features (`Policy`): a saturated GRU cannot blind it."""
    negative_slope: float = 0.0
    """Leaky ReLUs of this slope in its frame encoder (0 = ReLU): no layer of it can die."""


@dataclass
class CatchingSettings:
    """Everything of Experiment 2 beyond the world model's RunConfig (cfg.extra)."""

    eval_episodes: int = 100
    """Real-simulator evaluation episodes (the paper: 100)."""
    eval_episodes_seed: int = datasets.EVAL_EPISODES_SEED
    """Seed of the evaluation episodes' start states. Settings are chosen with another seed
    (the validation episodes, `VALIDATION_EPISODES_SEED`), never on the reported ones."""
    figure_episodes: int = 4
    """Evaluation episodes whose deployed trajectories go to rollouts.npz."""
    analysis_sequences: int = 16
    """Held-out babbling sequences whose world-model rollouts go to rollouts.npz."""
    physics_scorer: Literal["catch_predictor", "soft_catch"] = "soft_catch"
    """What scores the physics baseline's episodes: a catch predictor on real frames (the
    paper's setup) or the arm's differentiable soft_catch_score."""
    catch_predictor: CatchPredictorSettings = field(default_factory=CatchPredictorSettings)
    """Stage 2."""
    policy: PolicySettings = field(default_factory=PolicySettings)
    """Stage 3."""


def settings(cfg: RunConfig) -> CatchingSettings:
    """The checked settings of a catching run (cfg.extra)."""
    s = parse_dataclass(CatchingSettings, cfg.extra, "extra")
    cp, po = s.catch_predictor, s.policy
    checks = [
        ("extra.eval_episodes", s.eval_episodes, 1), ("extra.figure_episodes", s.figure_episodes, 0),
        ("extra.analysis_sequences", s.analysis_sequences, 0),
        ("extra.catch_predictor.n_episodes", cp.n_episodes, 1),
        ("extra.catch_predictor.n_test_episodes", cp.n_test_episodes, 1),
        ("extra.catch_predictor.steps", cp.steps, 1), ("extra.catch_predictor.batch_size", cp.batch_size, 1),
        ("extra.catch_predictor.feature_dim", cp.feature_dim, 1),
        ("extra.catch_predictor.hidden_dim", cp.hidden_dim, 1),
        ("extra.policy.n_starts", po.n_starts, 1), ("extra.policy.steps", po.steps, 1),
        ("extra.policy.batch_size", po.batch_size, 1), ("extra.policy.eval_every", po.eval_every, 0),
        ("extra.policy.segment_steps", po.segment_steps, 0), ("extra.policy.feature_dim", po.feature_dim, 1),
        ("extra.policy.hidden_dim", po.hidden_dim, 1), ("extra.policy.restarts", po.restarts, 1),
        ("extra.policy.selection_starts", po.selection_starts, 1),
    ]
    for key, value, minimum in checks:
        if value < minimum:
            raise NfwmError(f"{key}={value} is out of range: must be an integer >= {minimum}")
    for key, value in (("lr", cp.lr), ("lr", po.lr)):
        if value <= 0:
            raise NfwmError(f"extra.*.{key}={value} is out of range: must be > 0")
    mix = (cp.mix_babble, cp.mix_scripted, cp.mix_offset, cp.mix_hold)
    if min(mix) < 0 or sum(mix) <= 0:
        raise NfwmError(f"extra.catch_predictor.mix_* = {mix} are invalid: must be >= 0 with a positive sum")
    if cp.counterfactual_balls < 0:
        raise NfwmError(f"extra.catch_predictor.counterfactual_balls={cp.counterfactual_balls} is out of range: must be >= 0")
    if not 0 <= cp.ball_removed_fraction <= 4:
        raise NfwmError(f"extra.catch_predictor.ball_removed_fraction={cp.ball_removed_fraction} is out of range: "
                        "must be in [0, 4]")
    if cp.retries < 0 or not 0 <= cp.min_auc <= 1 or cp.max_probe_ratio < 0:
        raise NfwmError(f"extra.catch_predictor.retries={cp.retries} must be >= 0, min_auc={cp.min_auc} in [0, 1] "
                       f"and max_probe_ratio={cp.max_probe_ratio} >= 0")
    if not 0 <= cp.target_catch_weight <= 1:
        raise NfwmError(f"extra.catch_predictor.target_catch_weight={cp.target_catch_weight} is out of range: "
                        "must be in [0, 1]")
    if cp.target_sigma_m < 0:
        raise NfwmError(f"extra.catch_predictor.target_sigma_m={cp.target_sigma_m} is out of range: must be >= 0 "
                        "(0 = the world's soft_catch_sigma_m)")
    for key, value in (("catch_predictor.grad_clip", cp.grad_clip), ("policy.grad_clip", po.grad_clip)):
        if value < 0:
            raise NfwmError(f"extra.{key}={value} is out of range: must be >= 0 (0 = off)")
    if not 0 <= po.negative_slope < 1:
        raise NfwmError(f"extra.policy.negative_slope={po.negative_slope} is out of range: must be in [0, 1)")
    if po.action_reg < 0 or po.smoothness_reg < 0:
        raise NfwmError(f"extra.policy.action_reg={po.action_reg} and smoothness_reg={po.smoothness_reg} "
                        "must be >= 0")
    if min(cp.scripted_noise_max, cp.scripted_delay_max_s, cp.offset_max_m) < 0:
        raise NfwmError("extra.catch_predictor.scripted_noise_max, scripted_delay_max_s and offset_max_m must be >= 0")
    if cp.batch_size > cp.n_episodes:
        raise NfwmError(f"extra.catch_predictor.batch_size={cp.batch_size} must be <= n_episodes ({cp.n_episodes})")
    if po.batch_size > po.n_starts:
        raise NfwmError(f"extra.policy.batch_size={po.batch_size} must be <= n_starts ({po.n_starts})")
    if s.figure_episodes > s.eval_episodes:
        raise NfwmError(f"extra.figure_episodes={s.figure_episodes} must be <= eval_episodes ({s.eval_episodes})")
    return s


def check_config(cfg: RunConfig) -> CatchingSettings:
    if cfg.world != "arm":
        raise NfwmError(f"the catching experiment runs on the arm world, got world={cfg.world!r}")
    if cfg.model.name not in WORLD_MODELS + PHYSICS_MODELS:
        choices = ", ".join(WORLD_MODELS + PHYSICS_MODELS)
        raise NfwmError(f"catching model {cfg.model.name!r} is unknown: choose one of {choices}")
    return settings(cfg)


# -------------------------------------------------------------------------- episode sources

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

    def __init__(self, params: arm.ArmParams, batch: int, steps: int, generator: torch.Generator,
                 s: CatchPredictorSettings):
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
    state[:, arm.BALL_X:arm.BALL_VY + 1] = ball
    state[:, arm.CAUGHT] = 0.0
    return world.simulate(len(state), rollout.states.shape[1], torch.Generator(), actions=rollout.motors, state=state)


def without_ball(world: World, rollout: Rollout) -> Rollout:
    """The same arm motion with the ball out of the scene (label 0 at every step)."""
    ball = rollout.states[:, 0, arm.BALL_X:arm.BALL_VY + 1].clone()  # (N, 4)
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
        ball = world.initial_state(n, gen)[:, arm.BALL_X:arm.BALL_VY + 1]  # (n, 4) re-drawn balls
        parts.append(replay(world, episodes, ball))
    n_removed = round(s.ball_removed_fraction * n)
    if n_removed:
        parts.append(without_ball(world, episodes[torch.arange(n_removed) % n]))
    return datasets.cat_rollouts(parts)


def episode_starts(world: World, n: int, seed: int, n_observed: int) -> "EpisodeStarts":
    """The first n_observed + 1 real frames and states of n episodes under the hold command."""
    return starts_of(world, world.initial_state(n, torch.Generator().manual_seed(int(seed))), n_observed)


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
        s = starts[i:i + EVAL_BATCH]
        parts.append(world.simulate(len(s), world.params.episode_steps, torch.Generator(), actions=controller, state=s))
    return datasets.cat_rollouts(parts)


def catch_rate(rollout: Rollout) -> float:
    """Fraction of episodes whose ball was caught by the last state."""
    return float(rollout.caught[:, -1].float().mean())


# ------------------------------------------------------------------------- stage data types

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
def views_of(world_model, rollout: Rollout, n_observed: int, device) -> Tensor:
    """(N, T, 1, H, W): v_0 = the real first frame, v_t = the frozen world model's reconstruction
    of frame t while it replays the rollout (observing its first n_observed frames, its real
    commands throughout); the real frames themselves when world_model is None."""
    if world_model is None:
        return rollout.frames
    out = []
    for i in range(0, len(rollout.frames), EVAL_BATCH):
        f = rollout.frames[i:i + EVAL_BATCH].to(device)  # (b, T, 1, H, W)
        preds = world_model.rollout(f, rollout.motors[i:i + EVAL_BATCH].to(device), n_observed)  # (b, T-1, 1, H, W)
        out.append(torch.cat([f[:, :1], preds], dim=1).cpu())
    return torch.cat(out)


# ------------------------------------------------------------------------------ stage runner

def stage_config(cfg: RunConfig, name: str, kwargs: dict, *, steps: int, batch_size: int, lr: float,
                 grad_clip: float, n_train: int, seq_len: int, eval_every: int, extra: dict,
                 upstream: str) -> RunConfig:
    """The RunConfig `fit` trains one stage with: the run's schedule and cadence, the stage's own
    model, data sizes, steps, batch, lr and gradient clip (a world model's tight clip is its own
    recipe, never inherited), no horizon curriculum, and the hash of the stage it builds on (so a
    checkpoint trained on another upstream model is refused)."""
    t = cfg.train
    train = dataclasses.replace(t, steps=steps, batch_size=batch_size, lr=lr, grad_clip=grad_clip,
                                warmup_steps=min(t.warmup_steps, steps),
                                horizon_ramp_steps=0, horizon_start=1, eval_every=eval_every,
                                checkpoint_every=min(t.checkpoint_every, steps))
    data = dataclasses.replace(cfg.data, n_train=n_train, seq_len=seq_len)
    out = dataclasses.replace(cfg, model=ModelConfig(name=name, kwargs=kwargs), train=train, data=data,
                              extra={**extra, "upstream_config_hash": upstream})
    return validate(out)


def world_model_config(cfg: RunConfig) -> RunConfig:
    """Stage 1's config: the run's, without the settings of the later stages."""
    return dataclasses.replace(cfg, extra={})


def completed(model: torch.nn.Module, scfg: RunConfig, stage_dir: Path, device) -> Optional[dict]:
    """The summary of a stage whose checkpoint says it is complete (its weights loaded into model), else None."""
    path = stage_dir / checkpoint.FILENAME
    if not path.exists():
        return None
    payload = checkpoint.read(path)
    if not payload["complete"]:
        return None
    checkpoint.check_compatible(payload, path, model_name=scfg.model.name, hparams=dict(model.hparams),
                                stages=list(model.stages()), config=to_dict(scfg), config_hash=config_hash(scfg))
    model.load_state_dict(payload["model_state"])
    model.to(device)
    return {**payload["summary"], "resumed": True, "skipped": True}


def run_stage(model, scfg: RunConfig, stage_dir: Path, make_data, device, eval_fn=None, progress=True) -> dict:
    """fit one stage, unless its checkpoint says it is complete (then its data is never built)."""
    done = completed(model, scfg, stage_dir, device)
    if done is not None:
        return done
    return fit(model, scfg, stage_dir, make_data(), eval_fn=eval_fn, progress=progress)


# ------------------------------------------------------------------------------------ helpers

def catch_targets(world: World, rollout: Rollout, target: str, sigma_m: float = 0.0,
                  catch_weight: float = 0.0) -> Tensor:
    """(N, T) the catch predictor's per-step targets of real episodes: caught-by-t, or the soft
    trace with length scale sigma_m (0 = the world's soft_catch_sigma_m) blended with
    caught-by-t at weight catch_weight."""
    caught = rollout.caught.float()
    if target == "soft_catch":
        params = dataclasses.replace(world.params, soft_catch_sigma_m=sigma_m) if sigma_m > 0 else world.params
        return (1 - catch_weight) * arm.soft_catch_trace(rollout.states, params) + catch_weight * caught
    return caught


def auc(scores: Tensor, positive: Tensor) -> float:
    """Area under the ROC curve of scores (N,) for the 0/1 classes `positive` (N,): the probability
    that a random positive scores above a random negative (ties count 1/2); NaN with one class."""
    pos, neg = scores[positive], scores[~positive]
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    above = (pos[:, None] > neg[None, :]).float() + 0.5 * (pos[:, None] == neg[None, :]).float()  # (P, N)
    return float(above.mean())


@torch.no_grad()
def catch_accuracy(predictor: CatchPredictor, views: Tensor, caught: Tensor, targets: Tensor, device) -> dict:
    """Held-out quality of the catch predictor against the real caught-by-t labels `caught` (N, T):
    accuracy at every step and at the last one (caught by the end), the balanced last-step
    accuracy, the last step's AUC (threshold-free, the measure that also fits a predictor of
    soft targets), and the BCE against the `targets` it was trained on."""
    predictor.eval()
    logits = torch.cat([predictor(views[i:i + EVAL_BATCH].to(device)).cpu() for i in range(0, len(views), EVAL_BATCH)])
    predictor.train()
    right = (logits > 0) == (caught > 0.5)  # (N, T)
    final_true, final_pred = caught[:, -1] > 0.5, logits[:, -1] > 0

    def recall(cls: bool) -> float:
        of_cls = final_true == cls
        return float((final_pred[of_cls] == cls).float().mean()) if of_cls.any() else float("nan")

    return {"accuracy": float(right.float().mean()), "final_accuracy": float(right[:, -1].float().mean()),
            "final_balanced_accuracy": 0.5 * (recall(True) + recall(False)),
            "final_auc": auc(logits[:, -1], final_true),
            "bce": float(torch.nn.functional.binary_cross_entropy_with_logits(logits, targets.float()))}


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


# ----------------------------------------------------------------------------------------- run

def run(cfg: RunConfig, run_dir: str | Path, progress: bool = True) -> dict:
    """Run (or resume) one catching run; returns what it writes to metrics.json."""
    # Everything a user can get wrong is checked before anything is written.
    s = check_config(cfg)
    world = make_world("arm", **cfg.data.world)
    n_obs, T = cfg.data.n_observed, world.params.episode_steps
    if T <= n_obs:
        raise NfwmError(f"the arm's episode_steps={T} must be > data.n_observed={n_obs}")
    device = resolve_device(cfg.train.device)
    physics = cfg.model.name in PHYSICS_MODELS
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    config_text = to_toml(cfg)
    print(f"# run {run_dir}\n{config_text}", flush=True)
    atomic_write_text(run_dir / "config.toml", config_text)
    if cfg.train.threads > 0:
        torch.set_num_threads(cfg.train.threads)
    wall = {}

    # ---- stage 1: the arm world model from motor babbling ----------------------------------
    wm_cfg = world_model_config(cfg)
    (_, test), wall["data_world_model"] = _timed(
        lambda: datasets.dataset("arm", cfg.data.n_test, cfg.data.seq_len, datasets.TEST_SEED, cfg.data.world))
    world_model, wm_out = None, None
    if not physics:
        torch.manual_seed(cfg.seed)  # the world model's initialisation
        world_model = build_model(cfg.model.name, frame_shape=world.frame_shape, motor_dim=world.action_dim,
                                  **cfg.model.kwargs).to(device)
        probe = test[: min(64, cfg.data.n_test)]

        def wm_eval(m) -> dict:
            return {"test_blind_mse": blind_mse(m, probe, n_obs, device)}

        wm_log, wall["world_model"] = _timed(lambda: run_stage(
            world_model, wm_cfg, run_dir / "world_model",
            lambda: datasets.dataset("arm", cfg.data.n_train, cfg.data.seq_len, cfg.seed, cfg.data.world)[1],
            device, wm_eval, progress))
        world_model.eval().requires_grad_(False)
        wm_out = {
            "n_params": count_parameters(world_model),
            "final_loss": _final_loss(wm_log),
            "test_blind_mse": blind_mse(world_model, test, n_obs, device),
            "references": metrics.trivial_references(test.frames, n_obs),
            "n_test": len(test.frames), "seq_len": cfg.data.seq_len, "train": wm_log,
        }
        wm_out["beats_references"] = bool(wm_out["test_blind_mse"] < min(wm_out["references"].values()))

    # ---- stage 2: the catch predictor on the frozen world model's reconstructions ---------
    # (the physics baseline scored by the soft catch score needs none)
    scorer = "catch_predictor" if cfg.model.name != PHYSICS else s.physics_scorer
    cs = s.catch_predictor
    cp_kwargs = dict(channels=list(cs.channels), feature_dim=cs.feature_dim, hidden_dim=cs.hidden_dim)
    cp_cfg = stage_config(cfg, "catch_predictor", cp_kwargs, steps=cs.steps, batch_size=cs.batch_size, lr=cs.lr,
                          grad_clip=cs.grad_clip, n_train=cs.n_episodes, seq_len=T, eval_every=0,
                          extra={"catch_predictor": dataclasses.asdict(cs)}, upstream=config_hash(wm_cfg))
    predictor, cp_out = None, None
    if scorer == "catch_predictor":
        predictor, cp_out, wall["data_catch_test"], wall["catch_predictor"] = _catch_predictor_stage(
            cfg, cp_cfg, cs, world, world_model, run_dir / "catch_predictor", device, progress)

    # ---- stage 3: the policy inside the frozen simulator ------------------------------------
    ps = s.policy
    hold = hold_command(world.params)
    po_cfg = stage_config(cfg, "policy", policy_kwargs(ps), steps=ps.steps, batch_size=ps.batch_size, lr=ps.lr,
                          grad_clip=ps.grad_clip, n_train=ps.n_starts, seq_len=n_obs + 1, eval_every=ps.eval_every,
                          extra={"policy": dataclasses.asdict(ps), "scorer": scorer, "episode_steps": T},
                          upstream=config_hash(cp_cfg if predictor is not None else wm_cfg))
    simulator = PhysicsSimulator(world) if physics else WorldModelSimulator(world_model)
    starts = evaluation_starts(world, s.eval_episodes, s.eval_episodes_seed).to(device)
    (trainer, policy_dir, restarts), wall["policy"] = _timed(lambda: _policy_stage(
        cfg, po_cfg, ps, world, simulator, predictor, scorer, starts, run_dir, device, progress))
    policy, po_log, initial = trainer.policy, restarts[trainer.restart]["train"], restarts[trainer.restart]["initial"]

    # ---- deployment in the real simulator, without fine-tuning ------------------------------
    t0 = time.perf_counter()
    trainer.eval()
    deployed = deploy(world, PolicyController(policy, hold.to(device), n_obs), starts).to("cpu")
    scripted = deploy(world, arm.scripted_catch_controller(world.params), starts).to("cpu")
    wall["deploy"] = time.perf_counter() - t0
    curve = _policy_curve(policy_dir, initial)
    po_out = {"n_params": count_parameters(policy), "scorer": scorer, "final_loss": _final_loss(po_log),
              "final_catch_value": curve["catch_value"][-1] if curve["catch_value"] else None,
              "curve": curve, "train": po_log, "chosen_restart": trainer.restart,
              "restarts": [{k: v for k, v in r.items() if k != "train"} for r in restarts]}
    diagnostics = policy_diagnostics(world, world_model, predictor, deployed, test, n_obs, device,
                                     None if wm_out is None else wm_out["test_blind_mse"])
    diagnostics["imagined_vs_real"] = {
        "step": curve["eval_step"], "imagined_catch_prob": curve["imagined_catch_prob"],
        "real_catch_rate": curve["real_catch_rate"],
        "final_gap": (curve["imagined_catch_prob"][-1] - curve["real_catch_rate"][-1]
                      if curve["imagined_catch_prob"][-1] is not None else None)}

    # ---- rollouts.npz, then metrics.json (last) ---------------------------------------------
    arrays = _rollout_arrays(test, world_model, n_obs, s, deployed, device)
    atomic_savez(run_dir / "rollouts.npz", **arrays)
    out = {
        "experiment": cfg.experiment, "world": cfg.world, "model": cfg.model.name, "seed": cfg.seed,
        "preset": cfg.preset, "n_observed": n_obs, "episode_steps": T, "frame": list(world.frame_shape[1:]),
        "catch_rate": catch_rate(deployed), "n_episodes": int(len(starts)),
        "n_caught": int(deployed.caught[:, -1].sum()),
        "eval_episodes_seed": s.eval_episodes_seed,
        "references": {"scripted_catch_rate": catch_rate(scripted),
                       "untrained_policy_catch_rate": initial["real_catch_rate"]},
        "world_model": wm_out, "catch_predictor": cp_out, "policy": po_out, "diagnostics": diagnostics,
        "wall_time_s": wall, "device": str(device), "config": to_dict(cfg),
    }
    atomic_write_json(run_dir / "metrics.json", out)
    return out


# ---------------------------------------------------------------------------------- diagnostics

def starts_of(world: World, starts: Tensor, n_observed: int) -> "EpisodeStarts":
    """The first n_observed + 1 real frames and states from start states (N, S) under the hold command."""
    hold = hold_command(world.params).to(starts).expand(len(starts), n_observed + 1, -1).contiguous()
    r = world.simulate(len(starts), n_observed + 1, torch.Generator(), actions=hold, state=starts)
    return EpisodeStarts(frames=r.frames, states=r.states)


def blind_mse(world_model, rollout: Rollout, n_observed: int, device) -> float:
    """The frozen world model's MSE over the blind steps while it replays the rollout."""
    blind = views_of(world_model, rollout, n_observed, device)[:, n_observed:]  # (N, T - n_obs, 1, H, W)
    return float(((blind - rollout.frames[:, n_observed:]) ** 2).mean())


@torch.no_grad()
def imagined_catch_prob(trainer: PolicyTrainer, starts: "EpisodeStarts", n_observed: int, device) -> float:
    """Mean over imagined episodes from `starts` of what the frozen scorer expects at the end: the
    predicted P(caught by the last step), or the soft catch score for the "soft_catch" scorer."""
    total = 0.0
    for i in range(0, len(starts.frames), EVAL_BATCH):
        out = trainer.rollout(starts.frames[i:i + EVAL_BATCH].to(device), starts.states[i:i + EVAL_BATCH].to(device),
                              n_observed)
        if trainer.scorer == "soft_catch":
            final = trainer.soft_catch_fn(out["states"])  # (b,)
        else:
            final = torch.sigmoid(trainer.catch_predictor(out["views"])[:, -1])  # (b,)
        total += float(final.float().sum())
    return total / len(starts.frames)


@torch.no_grad()
def ball_probe(predictor: CatchPredictor, world: World, world_model, episodes: Rollout, n_observed: int,
               device) -> dict:
    """What the frozen predictor says of the same arm motion with and without the ball.

    The episodes' commands are replayed with the ball removed; the world model (or nothing,
    for a predictor of real frames) turns both versions into the views the predictor reads.
    A predictor fit to train a policy scores the ball-removed motion near 0 (no catch is
    possible); one that scores it like the real motion has learned the style of motion, not
    the catch, and a policy trained on it need not go near the ball."""
    removed = without_ball(world, episodes.to("cpu"))
    out = {}
    for key, rollout in (("with_ball", episodes), ("without_ball", removed)):
        views = views_of(world_model, rollout, n_observed, device)
        prob = torch.cat([torch.sigmoid(predictor(views[i:i + EVAL_BATCH].to(device))).cpu()
                          for i in range(0, len(views), EVAL_BATCH)])  # (N, T)
        out[f"final_prob_{key}"] = float(prob[:, -1].mean())
        out[f"value_{key}"] = float(prob.mean())
    out["final_prob_ratio"] = out["final_prob_without_ball"] / max(out["final_prob_with_ball"], 1e-12)
    return out


def action_diversity(motors: Tensor, n_observed: int) -> float:
    """Std across episodes of the commands (N, T, 4), over the steps a controller drives, averaged over steps
    and commands: near 0 when one stereotyped motion serves every ball."""
    return float(motors[:, n_observed - 1:-1].std(dim=0).mean())


def policy_diagnostics(world: World, world_model, predictor, deployed: Rollout, babbling: Rollout, n_observed: int,
                       device, babbling_blind_mse: Optional[float] = None) -> dict:
    """The standing diagnostics of a catching run, on its deployed episodes (docs/catching.md);
    `babbling_blind_mse` is the world model's blind MSE on `babbling` where it is already known."""
    out = {"action_diversity": {"policy": action_diversity(deployed.motors, n_observed),
                                "babbling": action_diversity(babbling.motors, n_observed)},
           "ball_probe": None, "world_model_error": None}
    if predictor is not None:
        out["ball_probe"] = ball_probe(predictor, world, world_model, deployed, n_observed, device)
    if world_model is not None:
        if babbling_blind_mse is None:
            babbling_blind_mse = blind_mse(world_model, babbling, n_observed, device)
        out["world_model_error"] = {"policy_episodes_blind_mse": blind_mse(world_model, deployed, n_observed, device),
                                    "babbling_blind_mse": babbling_blind_mse}
        out["world_model_error"]["ratio"] = (out["world_model_error"]["policy_episodes_blind_mse"]
                                             / out["world_model_error"]["babbling_blind_mse"])
    return out


def policy_kwargs(ps: PolicySettings) -> dict:
    kwargs = dict(channels=list(ps.channels), feature_dim=ps.feature_dim, hidden_dim=ps.hidden_dim)
    if ps.frame_skip:
        kwargs["frame_skip"] = True
    if ps.negative_slope > 0:
        kwargs["negative_slope"] = ps.negative_slope
    return kwargs


def _policy_stage(cfg, po_cfg, ps: PolicySettings, world, simulator, predictor, scorer, starts, run_dir: Path,
                  device, progress):
    """Stage 3: `policy.restarts` policies from different initialisations, each in its own stage
    directory (policy/, policy_restart1/, ...), and the one whose imagined catch probability on
    held-out training-distribution starts is highest, judged by the frozen simulator and scorer
    alone (never by a real outcome). Returns (its trainer, its directory, a summary per restart)."""
    n_obs, T, hold = cfg.data.n_observed, world.params.episode_steps, hold_command(world.params)
    start_views = starts_of(world, starts, n_obs)
    select = episode_starts(world, ps.selection_starts, derive_seed(cfg.seed, "policy_select"), n_obs)

    def real_rate(m: PolicyTrainer) -> dict:
        # The real rate and, from the same starts, what the frozen simulator and scorer expect:
        # their gap over training is the policy exploiting its simulator (never used to stop).
        m.eval()
        controller = PolicyController(m.policy, hold.to(device), n_obs)
        return {"real_catch_rate": catch_rate(deploy(world, controller, starts)),
                "imagined_catch_prob": imagined_catch_prob(m, start_views, n_obs, device)}

    best, summaries = None, []
    for r in range(ps.restarts):
        tags = ("policy", "init") if r == 0 else ("policy", "init", f"restart{r}")
        torch.manual_seed(derive_seed(cfg.seed, *tags))
        policy = Policy(world.frame_shape, **policy_kwargs(ps)).to(device)
        trainer = PolicyTrainer(policy, simulator, hold, T, catch_predictor=predictor, scorer=scorer,
                                soft_catch_fn=world.soft_catch_score, segment_steps=ps.segment_steps,
                                action_reg=ps.action_reg, objective=ps.objective,
                                smoothness_reg=ps.smoothness_reg,
                                soft_catch_log_fn=world.soft_catch_log_score).to(device)
        rcfg = po_cfg if r == 0 else dataclasses.replace(po_cfg, extra={**po_cfg.extra, "restart": r})
        stage_dir = run_dir / ("policy" if r == 0 else f"policy_restart{r}")
        initial = real_rate(trainer)  # the untrained policy (fit's curve starts after step 1)
        log = run_stage(trainer, rcfg, stage_dir,
                        lambda: episode_starts(world, ps.n_starts, derive_seed(cfg.seed, "policy_starts"), n_obs),
                        device, real_rate, progress)
        trainer.eval()
        value = imagined_catch_prob(trainer, select, n_obs, device)
        summaries.append({"dir": stage_dir.name, "selection_value": value, "initial": initial, "train": log})
        if best is None or value > summaries[best[0]]["selection_value"]:
            best = (r, trainer, stage_dir)
    r, trainer, stage_dir = best
    trainer.restart = r
    return trainer, stage_dir, summaries


def _catch_predictor_stage(cfg, cp_cfg, cs, world, world_model, cp_dir: Path, device, progress):
    """Stage 2: train (or load) the catch predictor; returns it frozen, its metrics and two wall times.

    A predictor unfit on its held-out exploratory episodes (an AUC under `min_auc`: it plateaued
    at the base rate; or a ball probe over `max_probe_ratio`: it scores the motion, not the catch)
    is trained again from another initialisation, up to `retries` times, in
    catch_predictor_retry1/, ...; the first fit one is kept, else the one with the best AUC among
    those that pass the probe (else among all). Only the held-out exploratory episodes decide: data
    recorded before any policy learns."""
    n_obs, physics = cfg.data.n_observed, world_model is None
    (test, test_views), t_test = _timed(lambda: _labelled(world, cs.n_test_episodes, CATCH_TEST_SEED, n_obs, cs,
                                                          world_model, device))
    test_caught = test.caught.float()
    test_targets = catch_targets(world, test, cs.target, cs.target_sigma_m, cs.target_catch_weight)
    built: dict = {}

    def train_data() -> LabelledViews:
        if "data" not in built:  # built once, for every attempt that trains
            rollout = predictor_episodes(world, cs.n_episodes, derive_seed(cfg.seed, "catch_episodes"), n_obs, cs)
            views = views_of(world_model, rollout, n_obs, device)
            # Kept beside the checkpoint: a resumed run reports it without rebuilding the data.
            atomic_write_json(cp_dir / "data.json", {
                "n_episodes": len(rollout.frames), "n_exploratory": cs.n_episodes,
                "counterfactual_balls": cs.counterfactual_balls, "ball_removed_fraction": cs.ball_removed_fraction,
                "catch_fraction": catch_rate(rollout), "caught_fraction_of_steps": float(rollout.caught.float().mean()),
                "target": cs.target, "target_sigma_m": cs.target_sigma_m or world.params.soft_catch_sigma_m,
                "target_catch_weight": cs.target_catch_weight})
            built["data"] = LabelledViews(frames=views, labels=catch_targets(
                world, rollout, cs.target, cs.target_sigma_m, cs.target_catch_weight))
        return built["data"]

    def held_out(m) -> dict:
        return catch_accuracy(m, test_views, test_caught, test_targets, device)

    t0, attempts, best = time.perf_counter(), [], None
    for attempt in range(cs.retries + 1):
        tags = ("catch_predictor", "init") if attempt == 0 else ("catch_predictor", "init", f"retry{attempt}")
        torch.manual_seed(derive_seed(cfg.seed, *tags))
        predictor = CatchPredictor(world.frame_shape, **cp_cfg.model.kwargs).to(device)
        acfg = cp_cfg if attempt == 0 else dataclasses.replace(cp_cfg, extra={**cp_cfg.extra, "retry": attempt})
        adir = cp_dir if attempt == 0 else cp_dir.parent / f"catch_predictor_retry{attempt}"
        log = run_stage(predictor, acfg, adir, train_data, device, held_out, progress)
        predictor.eval().requires_grad_(False)
        test_metrics = held_out(predictor)
        probe = ball_probe(predictor, world, world_model, test, n_obs, device)
        # An AUC is undefined when the held-out episodes hold one class only: nothing to judge by.
        judged = math.isfinite(test_metrics["final_auc"])
        auc_value = test_metrics["final_auc"] if judged else -math.inf
        looks = probe["final_prob_ratio"] <= cs.max_probe_ratio
        attempts.append({"dir": adir.name, "final_auc": test_metrics["final_auc"], "bce": test_metrics["bce"],
                         "probe_ratio": probe["final_prob_ratio"]})
        if best is None or (looks, auc_value) > best[0]:
            best = ((looks, auc_value), attempt, predictor, log, test_metrics, probe)
        if looks and (not judged or auc_value >= cs.min_auc):
            break
    _, chosen, predictor, log, test_metrics, probe = best
    out = {"n_params": count_parameters(predictor), "final_loss": _final_loss(log), "test": test_metrics,
           "target": cs.target, "attempts": attempts, "chosen_attempt": chosen, "test_ball_probe": probe,
           "test_catch_fraction": catch_rate(test), "train_data": _read_json(cp_dir / "data.json"),
           "reads": "real frames" if physics else "world-model reconstructions", "train": log}
    return predictor, out, t_test, time.perf_counter() - t0


def _labelled(world, n, seed, n_obs, cs, world_model, device):
    rollout = exploratory_episodes(world, n, seed, n_obs, cs)
    return rollout, views_of(world_model, rollout, n_obs, device)


@torch.no_grad()
def _predict_with_states(world_model, test: Rollout, n_obs: int, device):
    """Blind predictions (N, T-1, 1, H, W) of the held-out babbling set, and for the neural field
    its first 4 (motor-gated) channels (N, T-1, 4, H, W), else None."""
    preds, states = [], []
    field = getattr(world_model, "name", "") == "neural_field"
    for i in range(0, len(test.frames), EVAL_BATCH):
        out = world_model.rollout(test.frames[i:i + EVAL_BATCH].to(device), test.motors[i:i + EVAL_BATCH].to(device),
                                  n_obs, return_states=field)
        p, st = out if field else (out, None)
        preds.append(p.cpu())
        if field:
            states.append(st[:, :, :world_model.motor_dim].cpu())
    return torch.cat(preds), (torch.cat(states) if field else None)


def _read_json(path: Path) -> Optional[dict]:
    import json

    return json.loads(path.read_text()) if path.exists() else None


def _final_loss(log: dict) -> Optional[float]:
    stages = (log or {}).get("stages", {})
    return stages[list(stages)[-1]]["final_loss"] if stages else None


def _policy_curve(policy_dir: Path, initial: dict) -> dict:
    """The Figure 4 curve from policy/metrics.jsonl: catch_value per logged step; per evaluation the
    real catch rate and the imagined probability of a catch from the same starts."""
    from ..io import read_jsonl

    rows = read_jsonl(policy_dir / "metrics.jsonl")
    evals = [(0, initial)] + [(r["step"], r["eval"]) for r in rows if "eval" in r]
    return {"step": [r["step"] for r in rows], "catch_value": [r.get("catch_value") for r in rows],
            "eval_step": [e[0] for e in evals], "real_catch_rate": [e[1]["real_catch_rate"] for e in evals],
            "imagined_catch_prob": [e[1].get("imagined_catch_prob") for e in evals]}


def _rollout_arrays(test: Rollout, world_model, n_obs: int, s: CatchingSettings, deployed: Rollout, device) -> dict:
    k, e = min(s.analysis_sequences, len(test.frames)), s.figure_episodes
    out = {
        "n_observed": np.int64(n_obs),
        # Held-out babbling sequences: preds[:, t] and motor_channels[:, t] predict frames[:, t + 1].
        "frames": test.frames[:k, :, 0].numpy(),  # (k, T, H, W)
        "motors": test.motors[:k].numpy(),  # (k, T, 4) shoulder C, shoulder R, elbow C, elbow R
        "masks": test.masks[:k].numpy(),  # (k, T, 2, H, W) bool: arm, ball
        "positions": test.positions[:k].numpy(),  # (k, T, 2, 2) pixel (x, y) of hand, ball
        # The deployed policy on the first evaluation episodes, and every episode's outcome.
        "deploy_frames": deployed.frames[:e, :, 0].numpy(),  # (e, T, H, W)
        "deploy_positions": deployed.positions[:e].numpy(),  # (e, T, 2, 2) pixel (x, y) of hand, ball
        "deploy_actions": deployed.motors[:e].numpy(),  # (e, T, 4)
        "deploy_caught": deployed.caught[:e].numpy(),  # (e, T) bool, caught by t
        "deploy_caught_all": deployed.caught[:, -1].numpy(),  # (eval_episodes,) bool
        "eval_start_states": deployed.states[:, 0].numpy(),  # (eval_episodes, S)
    }
    if world_model is not None and k > 0:
        preds, channels = _predict_with_states(world_model, test[:k], n_obs, device)
        out["preds"] = preds[:, :, 0].numpy()  # (k, T-1, H, W) blind after n_observed
        if channels is not None:
            out["motor_channels"] = channels.numpy()  # (k, T-1, 4, H, W) the motor-gated field maps
    return out
