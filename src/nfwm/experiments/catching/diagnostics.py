"""The standing diagnostics of a catching run (docs/catching.md) and its rollouts.npz arrays."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from ...models.catch_predictor import CatchPredictor
from ...models.policy import PolicyController, PolicyTrainer, WorldModelSimulator
from ...worlds import Rollout, World
from .data import EVAL_BATCH, deploy, hold_command, starts_of, views_of, without_ball
from .settings import CatchingSettings


def auc(scores: Tensor, positive: Tensor) -> float:
    """Area under the ROC curve of scores (N,) for the 0/1 classes `positive` (N,): the probability
    that a random positive scores above a random negative (ties count 1/2); NaN with one class."""
    pos, neg = scores[positive], scores[~positive]
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    above = (pos[:, None] > neg[None, :]).float() + 0.5 * (pos[:, None] == neg[None, :]).float()  # (P, N)
    return float(above.mean())


@torch.no_grad()
def predictor_logits(predictor: CatchPredictor, views: Tensor, device="cpu") -> Tensor:
    """(N, T) the catch predictor's logits of views (N, T, 1, H, W), EVAL_BATCH episodes at a time, on the CPU."""
    return torch.cat([predictor(views[i : i + EVAL_BATCH].to(device)).cpu() for i in range(0, len(views), EVAL_BATCH)])


def blind_mse(world_model, rollout: Rollout, n_observed: int, device) -> float:
    """The frozen world model's MSE over the blind steps while it replays the rollout."""
    blind = views_of(world_model, rollout, n_observed, device)[:, n_observed:]  # (N, T - n_obs, 1, H, W)
    return float(((blind - rollout.frames[:, n_observed:]) ** 2).mean())


@torch.no_grad()
def ball_probe(
    predictor: CatchPredictor,
    world: World,
    world_model,
    episodes: Rollout,
    n_observed: int,
    device,
    precision: str = "float32",
) -> dict:
    """What the frozen predictor says of the same arm motion with and without the ball.

    The episodes' commands are replayed with the ball removed; the world model (or nothing,
    for a predictor of real frames) turns both versions into the views the predictor reads.
    A predictor fit to train a policy scores the ball-removed motion near 0 (no catch is
    possible); one that scores it like the real motion has learned the style of motion, not
    the catch, and a policy trained on it need not go near the ball. The world model replays in
    `precision`, as it made the views the predictor was trained on (`views_of`)."""
    removed = without_ball(world, episodes.to("cpu"))
    out = {}
    for key, rollout in (("with_ball", episodes), ("without_ball", removed)):
        views = views_of(world_model, rollout, n_observed, device, precision)
        prob = torch.sigmoid(predictor_logits(predictor, views, device))  # (N, T)
        out[f"final_prob_{key}"] = float(prob[:, -1].mean())
        out[f"value_{key}"] = float(prob.mean())
    out["final_prob_ratio"] = out["final_prob_without_ball"] / max(out["final_prob_with_ball"], 1e-12)
    return out


def action_diversity(motors: Tensor, n_observed: int) -> float:
    """Std across episodes of the commands (N, T, 4), over the steps a controller drives, averaged over steps
    and commands: near 0 when one stereotyped motion serves every ball."""
    return float(motors[:, n_observed - 1 : -1].std(dim=0).mean())


def policy_diagnostics(
    world: World,
    world_model,
    predictor,
    deployed: Rollout,
    babbling: Rollout,
    n_observed: int,
    device,
    babbling_blind_mse: float | None = None,
) -> dict:
    """The standing diagnostics of a catching run, on its deployed episodes (docs/catching.md);
    `babbling_blind_mse` is the world model's blind MSE on `babbling` where it is already known."""
    out = {
        "action_diversity": {
            "policy": action_diversity(deployed.motors, n_observed),
            "babbling": action_diversity(babbling.motors, n_observed),
        },
        "ball_probe": None,
        "world_model_error": None,
    }
    if predictor is not None:
        out["ball_probe"] = ball_probe(predictor, world, world_model, deployed, n_observed, device)
    if world_model is not None:
        if babbling_blind_mse is None:
            babbling_blind_mse = blind_mse(world_model, babbling, n_observed, device)
        out["world_model_error"] = {
            "policy_episodes_blind_mse": blind_mse(world_model, deployed, n_observed, device),
            "babbling_blind_mse": babbling_blind_mse,
        }
        out["world_model_error"]["ratio"] = (
            out["world_model_error"]["policy_episodes_blind_mse"] / out["world_model_error"]["babbling_blind_mse"]
        )
    return out


def imagined_vs_real(curve: dict) -> dict:
    """What the frozen simulator and scorer expected of the policy beside its real catch rate, per evaluation."""
    return {
        "step": curve["eval_step"],
        "imagined_catch_prob": curve["imagined_catch_prob"],
        "real_catch_rate": curve["real_catch_rate"],
        "final_gap": (
            curve["imagined_catch_prob"][-1] - curve["real_catch_rate"][-1]
            if curve["imagined_catch_prob"][-1] is not None
            else None
        ),
    }


@torch.no_grad()
def _predict_with_states(world_model, test: Rollout, n_obs: int, device):
    """Blind predictions (N, T-1, 1, H, W) of the held-out babbling set, and for the neural field
    its first 4 (motor-gated) channels (N, T-1, 4, H, W), else None."""
    preds, states = [], []
    field = getattr(world_model, "name", "") == "neural_field"
    for i in range(0, len(test.frames), EVAL_BATCH):
        out = world_model.rollout(
            test.frames[i : i + EVAL_BATCH].to(device),
            test.motors[i : i + EVAL_BATCH].to(device),
            n_obs,
            return_states=field,
        )
        p, st = out if field else (out, None)
        preds.append(p.cpu())
        if field:
            states.append(st[:, :, : world_model.motor_dim].cpu())
    return torch.cat(preds), (torch.cat(states) if field else None)


def rollout_arrays(test: Rollout, world_model, n_obs: int, s: CatchingSettings, deployed: Rollout, device) -> dict:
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


@torch.no_grad()
def transfer_gap(
    world: World,
    world_model,
    predictor: CatchPredictor,
    policy,
    starts: Tensor,
    n_observed: int,
    reference: Rollout | None = None,
) -> dict:
    """Where a world model's policy loses, in the real world, the catches it imagines (CPU, float32).

    From the same start states (N, S), four episodes each:
      imagined   the policy inside the frozen world model (its training protocol), scored by the
                 frozen predictor: P(caught by the end);
      plan       the imagined commands replayed open loop in the real simulator;
      real       the policy deployed in the real simulator, reading real frames (its reported rate);
      replayed   the real episode replayed by the frozen world model (its real commands), scored by
                 the frozen predictor, as in the predictor's training data.
    imagined - plan is the world model's error under the policy's own commands (its plan does not
    do in the world what it does in imagination); plan - real is the policy's response to real frames
    (its behaviour in the world differs from its imagined plan). The predictor's AUC on the replayed
    episodes against their real outcome says whether the scorer itself can tell a real catch from a
    miss of this policy. The world model's blind error on the plan's real frames is given over the
    whole frame, over the real arm's pixels and over the real ball's (all of them, and those of the
    steps before the ball is caught), and, with `reference` (real episodes of other behaviour, e.g.
    exploratory ones), the same on their replay: a policy whose plan the world model gets much more
    wrong than the behaviour it learned from exploits it. Beside the means: per episode arrays (N,),
    and the "plan" and "real" rollouts themselves."""
    n = len(starts)
    hold = hold_command(world.params)
    es = starts_of(world, starts, n_observed)
    trainer = PolicyTrainer(policy, WorldModelSimulator(world_model), hold, world.params.episode_steps, predictor)
    imagined_views, imagined_actions = [], []
    for i in range(0, n, EVAL_BATCH):
        out = trainer.rollout(es.frames[i : i + EVAL_BATCH], es.states[i : i + EVAL_BATCH], n_observed)
        imagined_views.append(out["views"])  # (b, T, 1, H, W)
        imagined_actions.append(out["actions"])  # (b, T-1, 4)
    views, actions = torch.cat(imagined_views), torch.cat(imagined_actions)
    # simulate reads a command per state; the last state's is never applied.
    plan_actions = torch.cat([actions, actions[:, -1:]], dim=1)  # (N, T, 4)
    plan = world.simulate(n, world.params.episode_steps, torch.Generator(), actions=plan_actions, state=starts)
    real = deploy(world, PolicyController(policy, hold, n_observed), starts)

    def final_prob(v: Tensor) -> Tensor:
        return torch.sigmoid(predictor_logits(predictor, v)[:, -1])  # (N,)

    p_imagined = final_prob(views)  # (N,)
    p_replayed = final_prob(views_of(world_model, real, n_observed, "cpu"))  # (N,)
    p_real_frames = final_prob(real.frames)  # (N,)
    plan_caught, real_caught = plan.caught[:, -1], real.caught[:, -1]  # (N,) bool
    driven = slice(n_observed - 1, world.params.episode_steps - 1)  # the steps the policy commands
    blind = (views[:, n_observed:] - plan.frames[:, n_observed:]) ** 2  # (N, T - n_obs, 1, H, W)
    ball = plan.masks[:, n_observed:, 1:2]  # (N, T - n_obs, 1, H, W) bool, the real ball
    # Before the catch: once caught the ball moves with the hand, which babbling (where catches are
    # rare) hardly shows, so a plan that catches more is judged on more of those frames.
    flying = ball & ~plan.caught[:, n_observed:, None, None, None]  # (N, T - n_obs, 1, H, W)
    out = {}
    if reference is not None:
        ref = (views_of(world_model, reference, n_observed, "cpu") - reference.frames)[:, n_observed:] ** 2
        ref_ball = reference.masks[:, n_observed:, 1:2]
        out["reference_blind_mse_on_ball"] = float(ref[ref_ball].mean())
        out["reference_blind_mse_on_ball_before_catch"] = float(
            ref[ref_ball & ~reference.caught[:, n_observed:, None, None, None]].mean()
        )
        out["reference_blind_mse_on_arm"] = float(ref[reference.masks[:, n_observed:, 0:1]].mean())
    return out | {
        "episodes": n,
        "imagined_final_prob": float(p_imagined.mean()),
        "plan_catch_rate": float(plan_caught.float().mean()),
        "real_catch_rate": float(real_caught.float().mean()),
        "replayed_final_prob": float(p_replayed.mean()),
        "replayed_auc": auc(p_replayed, real_caught),
        "real_frames_auc": auc(p_real_frames, real_caught),
        "plan_caught_real_missed": float((plan_caught & ~real_caught).float().mean()),
        "plan_missed_real_caught": float((~plan_caught & real_caught).float().mean()),
        "command_gap": float((plan.motors[:, driven] - real.motors[:, driven]).abs().mean()),
        "plan_blind_mse": float(blind.mean()),
        "plan_blind_mse_on_ball": float(blind[ball].mean()) if bool(ball.any()) else float("nan"),
        "plan_blind_mse_on_ball_before_catch": float(blind[flying].mean()) if bool(flying.any()) else float("nan"),
        "plan_blind_mse_on_arm": float(blind[plan.masks[:, n_observed:, 0:1]].mean()),
        "per_episode": {
            "imagined_final_prob": p_imagined,
            "replayed_final_prob": p_replayed,
            "plan_caught": plan_caught,
            "real_caught": real_caught,
        },
        "rollouts": {"plan": plan, "real": real},
    }
