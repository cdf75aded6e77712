"""The settings of a catching run (`cfg.extra`): their dataclasses, defaults and checks."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from ... import data as datasets
from ...config import RunConfig, parse_dataclass
from ...io import NfwmError

PHYSICS = "physics"
# The paper's own physics baseline: the true simulator, scored by a catch predictor on real frames.
PHYSICS_PREDICTOR = "physics_predictor"
PHYSICS_MODELS = (PHYSICS, PHYSICS_PREDICTOR)
WORLD_MODELS = ("neural_field", "vae_lstm", "vae_lstm_pixel", "conv_lstm")
# The catch predictor's held-out episodes: a fixed seed beside nfwm.data's held-out ones, which
# no training set reaches (those use derive_seed of the run's small seed).
CATCH_TEST_SEED = datasets.TEST_SEED + 17
# The validation episodes every setting of the presets was chosen on (extra.eval_episodes_seed).
VALIDATION_EPISODES_SEED = 777_777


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
    select_at_step: int = 0
    """With restarts > 1, choose early: every restart trains this many of its `steps`, and only the
    one whose mean training catch value over its last `select_window` of them is highest trains
    on (its weights then the same as if every restart had trained all its steps). 0: every restart
    trains all its steps and the imagined catch probability on `selection_starts` chooses."""
    select_window: int = 50
    """Steps, ending at `select_at_step`, whose mean training catch value the early choice compares
    (a multiple of train.log_every: whole lines of the restarts' metrics.jsonl)."""
    restart_until_value: float = 0.0
    """With restarts > 1, train a further restart only while every restart so far ended with a
    held-out imagined catch probability (on `selection_starts`) under this; the kept one is the
    highest of those trained. 0: train every restart."""
    plateau_every: int = 0
    """Every this many steps, a restart's imagined catch probability on the `selection_starts`
    held-out starts (what the restarts are compared on) is measured, and the restart ends where it
    rose by less than `plateau_min_gain` since the previous measurement (`train.plateau_every`; its
    lr schedule stays that of `steps`, so it keeps the weights a full restart has at that step).
    0: every restart trains all its steps."""
    plateau_min_gain: float = 0.01
    """The least rise of that held-out value between two measurements that keeps a restart training."""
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
    compile_physics: Literal["off", "on", "auto"] = "off"
    """torch.compile the true simulator's step and renderer in the policy's training steps (the
    physics baselines; a world model's policy never runs them): "on", "off", or "auto" (on where
    torch can compile: a C++ compiler for the CPU, Triton for CUDA). A compiled step rounds
    differently from an eager one (gradients agree to about 1e-5 of their size)."""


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
        ("extra.eval_episodes", s.eval_episodes, 1),
        ("extra.figure_episodes", s.figure_episodes, 0),
        ("extra.analysis_sequences", s.analysis_sequences, 0),
        ("extra.catch_predictor.n_episodes", cp.n_episodes, 1),
        ("extra.catch_predictor.n_test_episodes", cp.n_test_episodes, 1),
        ("extra.catch_predictor.steps", cp.steps, 1),
        ("extra.catch_predictor.batch_size", cp.batch_size, 1),
        ("extra.catch_predictor.feature_dim", cp.feature_dim, 1),
        ("extra.catch_predictor.hidden_dim", cp.hidden_dim, 1),
        ("extra.policy.n_starts", po.n_starts, 1),
        ("extra.policy.steps", po.steps, 1),
        ("extra.policy.batch_size", po.batch_size, 1),
        ("extra.policy.eval_every", po.eval_every, 0),
        ("extra.policy.segment_steps", po.segment_steps, 0),
        ("extra.policy.feature_dim", po.feature_dim, 1),
        ("extra.policy.hidden_dim", po.hidden_dim, 1),
        ("extra.policy.restarts", po.restarts, 1),
        ("extra.policy.selection_starts", po.selection_starts, 1),
        ("extra.policy.select_at_step", po.select_at_step, 0),
        ("extra.policy.select_window", po.select_window, 1),
        ("extra.policy.plateau_every", po.plateau_every, 0),
    ]
    for key, value, minimum in checks:
        if value < minimum:
            raise NfwmError(f"{key}={value} is out of range: must be an integer >= {minimum}")
    every = cfg.train.log_every
    if po.select_at_step != 0 and not (
        0 < po.select_window <= po.select_at_step < po.steps
        and po.select_at_step % every == 0
        and po.select_window % every == 0
    ):
        raise NfwmError(
            f"extra.policy.select_at_step={po.select_at_step} with select_window={po.select_window} is invalid: "
            f"need 0 < select_window <= select_at_step < policy.steps={po.steps}, both multiples of "
            f"train.log_every={every} (or select_at_step = 0 to train every restart to the end)"
        )
    if not 0.0 <= po.restart_until_value <= 1.0:
        raise NfwmError(
            f"extra.policy.restart_until_value={po.restart_until_value} is out of range: must be a "
            f"probability in [0, 1] (0 trains every restart)"
        )
    if po.restart_until_value > 0 and po.select_at_step != 0:
        raise NfwmError(
            "extra.policy.restart_until_value and extra.policy.select_at_step are alternatives: set one of them to 0"
        )
    if po.plateau_every > 0 and po.select_at_step != 0:
        raise NfwmError(
            "extra.policy.plateau_every and extra.policy.select_at_step are alternatives: set one of them to 0"
        )
    if not -1.0 <= po.plateau_min_gain <= 1.0:
        raise NfwmError(
            f"extra.policy.plateau_min_gain={po.plateau_min_gain} is out of range: must be a change of a "
            "probability, in [-1, 1]"
        )
    for key, value in (("lr", cp.lr), ("lr", po.lr)):
        if value <= 0:
            raise NfwmError(f"extra.*.{key}={value} is out of range: must be > 0")
    mix = (cp.mix_babble, cp.mix_scripted, cp.mix_offset, cp.mix_hold)
    if min(mix) < 0 or sum(mix) <= 0:
        raise NfwmError(f"extra.catch_predictor.mix_* = {mix} are invalid: must be >= 0 with a positive sum")
    if cp.counterfactual_balls < 0:
        raise NfwmError(
            f"extra.catch_predictor.counterfactual_balls={cp.counterfactual_balls} is out of range: must be >= 0"
        )
    if not 0 <= cp.ball_removed_fraction <= 4:
        raise NfwmError(
            f"extra.catch_predictor.ball_removed_fraction={cp.ball_removed_fraction} is out of range: must be in [0, 4]"
        )
    if cp.retries < 0 or not 0 <= cp.min_auc <= 1 or cp.max_probe_ratio < 0:
        raise NfwmError(
            f"extra.catch_predictor.retries={cp.retries} must be >= 0, min_auc={cp.min_auc} in [0, 1] "
            f"and max_probe_ratio={cp.max_probe_ratio} >= 0"
        )
    if not 0 <= cp.target_catch_weight <= 1:
        raise NfwmError(
            f"extra.catch_predictor.target_catch_weight={cp.target_catch_weight} is out of range: must be in [0, 1]"
        )
    if cp.target_sigma_m < 0:
        raise NfwmError(
            f"extra.catch_predictor.target_sigma_m={cp.target_sigma_m} is out of range: must be >= 0 "
            "(0 = the world's soft_catch_sigma_m)"
        )
    for key, value in (("catch_predictor.grad_clip", cp.grad_clip), ("policy.grad_clip", po.grad_clip)):
        if value < 0:
            raise NfwmError(f"extra.{key}={value} is out of range: must be >= 0 (0 = off)")
    if not 0 <= po.negative_slope < 1:
        raise NfwmError(f"extra.policy.negative_slope={po.negative_slope} is out of range: must be in [0, 1)")
    if po.action_reg < 0 or po.smoothness_reg < 0:
        raise NfwmError(f"extra.policy.action_reg={po.action_reg} and smoothness_reg={po.smoothness_reg} must be >= 0")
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
    """The checked settings of a catching run, after its world and model are checked to be ones it runs."""
    if cfg.world != "arm":
        raise NfwmError(f"the catching experiment runs on the arm world, got world={cfg.world!r}")
    if cfg.model.name not in WORLD_MODELS + PHYSICS_MODELS:
        choices = ", ".join(WORLD_MODELS + PHYSICS_MODELS)
        raise NfwmError(f"catching model {cfg.model.name!r} is unknown: choose one of {choices}")
    return settings(cfg)


def scorer_of(cfg: RunConfig, s: CatchingSettings) -> str:
    """What scores the policy's episodes: a catch predictor, or for the physics baseline `physics_scorer`."""
    return "catch_predictor" if cfg.model.name != PHYSICS else s.physics_scorer
