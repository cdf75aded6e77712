"""The catching policy of Experiment 2, and its training through a frozen differentiable simulator.

Policy
    frame (1, H, W) -> FrameEncoder (the catch predictor's conv stack) -> GRU cell -> dense -> 4 commands
    (with frame_skip the dense layer also reads the frame's features)
    in the arm's order (shoulder C, shoulder R, elbow C, elbow R): sigmoid for C in [0, 1],
    tanh for R in [-1, 1]. The GRU is its memory (a single frame shows no velocities).

Simulators (what the policy is trained inside)
    WorldModelSimulator   a frozen learned world model: it observes the first n_observed real
                          frames of an episode, then runs blind on the policy's commands; the
                          policy sees its reconstructions.
    PhysicsSimulator      the true arm simulator and renderer (differentiable in state and
                          action): the physics baseline; the policy sees the rendered frame.

The episode protocol, shared by training and deployment (`imagine`, `PolicyController`):
the policy reads the view v_t at every step t (v_0 the real first frame, then the
simulator's frame of step t) and its command drives the simulator from step
t = n_observed - 1 on; before that the command is the fixed `hold` command, the one that
made the real frames the world model observes. So the observed frames never depend on
the policy, in imagination as in the real world.

PolicyTrainer gives the policy the staged training interface of `nfwm.training.fit`:
its only parameters are the policy's; the simulator's model and the scorer are held
outside the module tree (not in `parameters()`, `state_dict()` or any optimiser), with
requires_grad False and in eval mode, so gradients pass through them to the policy
while they stay bit-identical.

Loss (stage "policy"), the paper's objective "maximise predicted catch probability":

    p_{b,t} = sigmoid(catch_predictor(v_{b,0..t}))      predicted P(caught by step t)
    loss    = -mean_{b,t} p_{b,t} + action_reg * mean_{b, t >= n_obs - 1, i} u_{b,t,i}^2
              [+ smoothness_reg * mean_{b, t >= n_obs, i} (a_{b,t,i} - a_{b,t-1,i})^2]

with u the policy's pre-activations (the inputs of the sigmoid and tanh) on the steps it
drives. The first term is the timestep-averaged predicted catch probability (logged as
`catch_value`, the training curve of the paper's Figure 4; it stays well under 1 because
no ball is caught before it reaches catching range). The second keeps the squashing
functions out of saturation, where their gradient vanishes: without it the policy
settled on one posture for every ball in our runs (docs/catching.md). `objective` selects
variants of the first term (mean log-probability, final-step probability or its log);
with the "soft_catch" scorer (physics only) it is -mean_b soft_catch_score(states_b), or under a
log objective -mean_b log soft_catch_score(states_b) (`arm.soft_catch_log_score`).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn
from torch.nn import functional as F
from torch.utils.checkpoint import checkpoint

from .catch_predictor import CatchPredictor, FrameReader

SCORERS = ("catch_predictor", "soft_catch")
OBJECTIVES = ("mean_prob", "mean_log_prob", "final_prob", "final_log_prob")


class Policy(FrameReader):
    """Frame -> commands, with a GRU memory. `step(state, frame) -> (state, action (B, 4))`."""

    name = "policy"

    def __init__(
        self,
        frame_shape: tuple[int, int, int],
        channels: Sequence[int] = (8, 16, 16),
        feature_dim: int = 64,
        hidden_dim: int = 64,
        frame_skip: bool = False,
        negative_slope: float = 0.0,
    ):
        """
        frame_shape: (1, H, W) of the frames it reads.
        channels: output maps of the encoder's stride-2 convolutions.
        feature_dim: size of the per-frame feature vector.
        hidden_dim: GRU hidden size.
        frame_skip: the head also reads the current frame's features, beside the GRU state: a path
            from the frame to the commands that a saturated GRU (its state the same for every
            episode, so the policy blind) cannot block.
        negative_slope: leaky ReLUs in the frame encoder (`FrameEncoder`) when > 0.
        """
        super().__init__(frame_shape, channels, feature_dim, hidden_dim, negative_slope)
        self.hparams["frame_skip"] = bool(frame_skip)
        if negative_slope > 0:
            self.hparams["negative_slope"] = float(negative_slope)
        self.frame_skip = bool(frame_skip)
        self.gru = nn.GRUCell(feature_dim, hidden_dim)
        self.head = nn.Linear(hidden_dim + (feature_dim if frame_skip else 0), 4)
        nn.init.zeros_(self.head.bias)  # start at the middle of the command box: C = 0.5, R = 0

    def init_state(self, batch: int, device=None) -> Tensor:
        return torch.zeros(batch, self.hidden_dim, device=device, dtype=self.head.weight.dtype)  # (B, hidden)

    def step_raw(self, state: Tensor, frame: Tensor) -> tuple[Tensor, Tensor]:
        """state (B, hidden), frame (B, 1, H, W) -> (state, pre-activations (B, 4))."""
        features = self.encoder(frame)  # (B, feature_dim)
        state = self.gru(features, state)  # (B, hidden)
        read = torch.cat([state, features], dim=-1) if self.frame_skip else state  # (B, hidden [+ feature_dim])
        return state, self.head(read)  # (B, hidden), (B, 4)

    @staticmethod
    def squash(raw: Tensor) -> Tensor:
        """Pre-activations (B, 4) -> commands (B, 4): sigmoid for the C's, tanh for the R's."""
        c, r = torch.sigmoid(raw[:, 0::2]), torch.tanh(raw[:, 1::2])  # (B, 2) each
        return torch.stack([c[:, 0], r[:, 0], c[:, 1], r[:, 1]], dim=-1)

    def step(self, state: Tensor, frame: Tensor) -> tuple[Tensor, Tensor]:
        """state (B, hidden), frame (B, 1, H, W) -> (state, action (B, 4) = C, R, C, R)."""
        state, raw = self.step_raw(state, frame)
        return state, self.squash(raw)


# ---- simulators -------------------------------------------------------------------------


class WorldModelSimulator:
    """A frozen world model as the simulator: observes real frames for t < n_observed, then blind."""

    def __init__(self, world_model: nn.Module):
        self.model = world_model

    def start(self, frames: Tensor, states: Tensor):
        """Simulator state at t = 0: the real start frames (B, >= n_obs, 1, H, W) and the model's
        initial state; the true states are not used."""
        return frames, self.model.init_state(frames.shape[0], frames.device)

    def step(self, sim_state, t: int, action: Tensor, n_observed: int):
        """Advance from step t under action (B, 4); returns (sim_state, view_{t+1} (B, 1, H, W), None)."""
        frames, state = sim_state
        frame = frames[:, t] if t < n_observed else None  # (B, 1, H, W) while observing, else blind
        state, pred = self.model.step(state, frame, action)
        return (frames, state), pred, None


class PhysicsSimulator:
    """The true arm simulator and renderer: the physics baseline's differentiable simulator.

    compile: the steps taken with gradients (the policy's training steps) run one torch.compile'd
    function of the world's step and renderer. Eager, each frame step is some hundreds of tiny
    ops on (B,) tensors, dominated by their dispatch; compiled it is one fused kernel forward and
    one backward (docs/performance.md). Steps without gradients (evaluations) stay eager."""

    def __init__(self, world, compile: bool = False):
        self.world = world
        self.compiled = torch.compile(self._advance, dynamic=False, fullgraph=True) if compile else None

    def _advance(self, sim_state: Tensor, action: Tensor) -> tuple[Tensor, Tensor]:
        sim_state = self.world.step(sim_state, action)  # (B, S)
        return sim_state, self.world.render(sim_state)  # (B, S), (B, 1, H, W)

    def start(self, frames: Tensor, states: Tensor) -> Tensor:
        return states[:, 0]  # (B, S) the real start state

    def step(self, sim_state: Tensor, t: int, action: Tensor, n_observed: int):
        # The true physics stays float32 under a bfloat16 training step (train.precision).
        with torch.autocast(sim_state.device.type, enabled=False):
            if self.compiled is None or not torch.is_grad_enabled():
                sim_state, frame = self._advance(sim_state, action)
            else:
                if not sim_state.requires_grad:
                    # One compiled graph for every step: the start state (a strided view that needs
                    # no gradient) enters as the later states do, contiguous and requiring one.
                    sim_state = sim_state.detach().clone().requires_grad_()
                sim_state, frame = self.compiled(sim_state, action)
            return sim_state, frame, sim_state


def imagine(
    policy: Policy,
    simulator,
    frames: Tensor,
    states: Tensor,
    hold: Tensor,
    n_observed: int,
    steps: int,
    segment_steps: int = 0,
) -> dict:
    """A whole episode of `steps` states in a simulator, driven by the policy from t = n_observed - 1.

    frames (B, >= n_observed, 1, H, W): the real start frames; states (B, >= 1, S) the real
    states (the physics simulator starts from states[:, 0]); hold (4,) the command of the
    steps before the policy drives. segment_steps > 0 recomputes the activations of each
    run of that many steps in the backward pass (torch.utils.checkpoint) instead of
    storing them: memory then grows with steps / segment_steps, not with steps.

    Returns {"views" (B, T, 1, H, W), "actions" (B, T-1, 4), "raw" (B, T-1, 4) the policy's
    pre-activations (zero on the hold steps), "states" (B, T, S) or None}.
    """
    if steps < n_observed + 1:
        raise ValueError(f"steps={steps} must be > n_observed={n_observed}")
    B = frames.shape[0]
    hold = hold.to(frames).expand(B, -1)  # (B, 4)
    view = frames[:, 0]  # (B, 1, H, W): v_0 is the real first frame in every simulator
    carry = (policy.init_state(B, frames.device), simulator.start(frames, states), view)

    def run(t0: int, t1: int, carry):
        p, s, v = carry
        views, actions, raws, sim_states = [], [], [], []
        for t in range(t0, t1):
            p, raw = policy.step_raw(p, v)
            # The simulators take commands in the frames' dtype, whatever precision the policy's
            # layers ran in (a bfloat16 autocast step makes them bfloat16: train.precision).
            a = policy.squash(raw).to(frames.dtype)
            if t < n_observed - 1:
                # The observed frames were made by the hold command, not by the policy.
                a, raw = hold, torch.zeros_like(raw)
            s, v, true_state = simulator.step(s, t, a, n_observed)
            views.append(v)
            actions.append(a)
            raws.append(raw)
            sim_states.append(true_state)
        return (p, s, v), views, actions, raws, sim_states

    views, actions, raws, sim_states = [view], [], [], [states[:, 0]]
    seg = segment_steps if segment_steps > 0 else steps
    for t0 in range(0, steps - 1, seg):
        t1 = min(t0 + seg, steps - 1)
        if segment_steps > 0 and torch.is_grad_enabled():
            carry, v, a, r, s = checkpoint(run, t0, t1, carry, use_reentrant=False)
        else:
            carry, v, a, r, s = run(t0, t1, carry)
        views += v
        actions += a
        raws += r
        sim_states += s
    return {
        "views": torch.stack(views, dim=1),  # (B, T, 1, H, W)
        "actions": torch.stack(actions, dim=1),  # (B, T-1, 4)
        "raw": torch.stack(raws, dim=1),  # (B, T-1, 4)
        "states": None if sim_states[-1] is None else torch.stack(sim_states, dim=1),  # (B, T, S)
    }


class PolicyController:
    """A policy as a `World.simulate` controller: the deployment side of `imagine`'s protocol.

    Called as controller(t, frame, state) with t = 0, 1, ... from the start of an episode;
    it sees only the frame (never the true state) and returns `hold` while t < n_observed - 1.
    """

    def __init__(self, policy: Policy, hold: Tensor, n_observed: int):
        self.policy, self.hold, self.n_observed = policy, hold, n_observed
        self.memory: Tensor | None = None

    @torch.no_grad()
    def __call__(self, t: int, frame: Tensor, state: Tensor) -> Tensor:
        if t == 0:
            self.memory = self.policy.init_state(frame.shape[0], frame.device)
        self.memory, action = self.policy.step(self.memory, frame.to(self.policy.head.weight.dtype))
        if t < self.n_observed - 1:
            return self.hold.to(action).expand_as(action)
        return action


# ---- training -----------------------------------------------------------------------------


def freeze(module: nn.Module) -> nn.Module:
    """requires_grad False on every parameter and eval mode: gradients pass through, nothing updates."""
    module.requires_grad_(False)
    return module.eval()


class PolicyTrainer(nn.Module):
    """The policy with a frozen simulator and scorer, behind `fit`'s stage interface (stage "policy").

    Batches (from `fit`): frames (B, >= n_observed, 1, H, W) the real episode starts and, in
    the motors slot, their real simulator states (B, >= 1, S) (see `EpisodeStarts` in
    `nfwm.experiments.catching`).
    """

    def __init__(
        self,
        policy: Policy,
        simulator,
        hold: Tensor,
        episode_steps: int,
        catch_predictor: CatchPredictor | None = None,
        scorer: str = "catch_predictor",
        soft_catch_fn=None,
        segment_steps: int = 0,
        action_reg: float = 0.01,
        objective: str = "mean_prob",
        smoothness_reg: float = 0.0,
        soft_catch_log_fn=None,
    ):
        """
        policy: the network trained.
        simulator: a WorldModelSimulator or PhysicsSimulator; its model is frozen here.
        hold: (4,) the command before the policy drives.
        episode_steps: T, the states of each imagined episode (the whole episode).
        catch_predictor: the frozen scorer ("catch_predictor" scorer).
        scorer: "catch_predictor" or "soft_catch" (physics simulator only).
        soft_catch_fn: states (B, T, S) -> (B,) in [0, 1], for the "soft_catch" scorer.
        segment_steps: time steps per checkpointed segment of the rollout (0 = store everything).
        action_reg: weight of the mean squared pre-activation of the policy's commands in the loss.
        objective: "mean_prob" (the paper's: mean over steps of the predicted probability) or
            "mean_log_prob" (mean of its log, whose gradient does not vanish where p is near 0).
        soft_catch_log_fn: states (B, T, S) -> (B,) log of soft_catch_fn, for the "soft_catch" scorer
            under a log objective ("mean_log_prob" or "final_log_prob": there the episode's log score).
        smoothness_reg: weight of the mean squared change of the commands between consecutive
            steps the policy drives (keeps its motion as smooth as the babbling the world model
            learned from).
        """
        super().__init__()
        if objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {OBJECTIVES}, got {objective!r}")
        if not action_reg >= 0:
            raise ValueError(f"action_reg must be >= 0, got {action_reg!r}")
        if not smoothness_reg >= 0:
            raise ValueError(f"smoothness_reg must be >= 0, got {smoothness_reg!r}")
        if scorer not in SCORERS:
            raise ValueError(f"scorer must be one of {SCORERS}, got {scorer!r}")
        if scorer == "catch_predictor" and catch_predictor is None:
            raise ValueError("scorer 'catch_predictor' needs a catch_predictor")
        if scorer == "soft_catch" and (soft_catch_fn is None or not isinstance(simulator, PhysicsSimulator)):
            raise ValueError("scorer 'soft_catch' needs the physics simulator and a soft_catch_fn")
        self.policy = policy
        self.hparams = dict(policy.hparams)
        self.scorer, self.episode_steps, self.segment_steps = scorer, int(episode_steps), int(segment_steps)
        self.soft_catch_fn, self.action_reg, self.objective = soft_catch_fn, float(action_reg), objective
        self.smoothness_reg = float(smoothness_reg)
        self.soft_catch_log_fn = soft_catch_log_fn
        if scorer == "soft_catch" and objective.endswith("log_prob") and soft_catch_log_fn is None:
            raise ValueError(f"objective {objective!r} with the 'soft_catch' scorer needs a soft_catch_log_fn")
        self.register_buffer("hold", hold.detach().clone(), persistent=False)
        # Held in a plain dict, which nn.Module does not register: the frozen parts stay outside
        # parameters(), state_dict() and .to(); their device is set by whoever builds them.
        self.frozen = {
            name: freeze(m)
            for name, m in (("world_model", getattr(simulator, "model", None)), ("catch_predictor", catch_predictor))
            if m is not None
        }
        self.simulator = simulator

    @property
    def catch_predictor(self) -> CatchPredictor | None:
        return self.frozen.get("catch_predictor")

    def train(self, mode: bool = True):
        super().train(mode)
        for m in self.frozen.values():
            m.eval()  # frozen modules stay in eval mode whatever fit asks of the policy
        return self

    def stages(self) -> list[str]:
        return ["policy"]

    def stage_parameters(self, stage: str) -> list[nn.Parameter]:
        self._check_stage(stage)
        return list(self.policy.parameters())

    def rollout(self, frames: Tensor, states: Tensor, n_observed: int) -> dict:
        return imagine(
            self.policy, self.simulator, frames, states, self.hold, n_observed, self.episode_steps, self.segment_steps
        )

    def score(self, out: dict) -> tuple[Tensor, Tensor, dict]:
        """(objective (B,), catch value (B,), logs) of imagined episodes: the catch value is the
        timestep-averaged predicted catch probability (the soft catch score for "soft_catch")."""
        if self.scorer == "soft_catch":
            score = self.soft_catch_fn(out["states"])  # (B,)
            if self.objective.endswith("log_prob"):
                return self.soft_catch_log_fn(out["states"]), score, {}
            return score, score, {}
        logits = self.catch_predictor(out["views"])  # (B, T)
        prob = torch.sigmoid(logits)
        value = prob.mean(dim=1)
        if self.objective == "mean_prob":
            objective = value
        elif self.objective == "mean_log_prob":
            objective = F.logsigmoid(logits).mean(dim=1)
        elif self.objective == "final_prob":
            objective = prob[:, -1]
        else:  # final_log_prob
            objective = F.logsigmoid(logits[:, -1])
        return objective, value, {"catch_prob_final": prob[:, -1].mean().item()}

    def stage_loss(self, stage: str, frames: Tensor, states: Tensor, n_observed: int):
        """-objective + action_reg * mean(pre-activation^2) over imagined episodes from real starts."""
        self._check_stage(stage)
        out = self.rollout(frames, states, n_observed)
        objective, value, logs = self.score(out)
        drive = out["raw"][:, n_observed - 1 :]  # (B, T - n_observed, 4): the steps the policy drives
        reg = drive.pow(2).mean()
        loss = -objective.mean() + self.action_reg * reg
        logs = {"catch_value": value.mean().item(), "action_reg": reg.item(), **logs}
        if self.smoothness_reg > 0:
            jerk = out["actions"][:, n_observed - 1 :].diff(dim=1).pow(2).mean()  # consecutive commands
            loss = loss + self.smoothness_reg * jerk
            logs["smoothness"] = jerk.item()
        return loss, logs

    def _check_stage(self, stage: str) -> None:
        if stage not in self.stages():
            raise ValueError(f"unknown stage {stage!r} for PolicyTrainer: expected one of {self.stages()}")
