"""Calibrate the arm-catching world: how often motor babbling and the scripted controller catch.

The world's constants are tuned so that a random policy (motor babbling) catches
rarely, under 20% of balls, and a controller that knows the true ball position
catches at least 90%: the two ends between which the learned policies of
Experiment 2 sit. Both policies face the same balls and arm starts.

    python bench/calibrate_catching.py                      # 1,000 episodes, seed 0
    python bench/calibrate_catching.py --height 23 --width 60

prints one JSON object. The physics is in metres, so the rates do not depend on
the render size; frames are never drawn here, which keeps 1,000 episodes at a
second or two of CPU.
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from nfwm.worlds import arm


def run_episodes(params: arm.ArmParams, start: torch.Tensor, policy) -> torch.Tensor:
    """States (B, T, 9) of `episode_steps` states from `start` (B, 9); `policy` is a
    (B, T, 4) action tensor or a controller(t, frame, state) (called with frame=None)."""
    states = [start]
    state = start
    for t in range(params.episode_steps - 1):
        action = policy(t, None, state) if callable(policy) else policy[:, t]  # (B, 4)
        state = arm.step(state, action, params)
        states.append(state)
    return torch.stack(states, dim=1)


def summarise(states: torch.Tensor, params: arm.ArmParams) -> dict:
    caught = arm.caught(states)  # (B, T)
    first = caught.float().argmax(dim=1)[caught[:, -1]]  # first caught state of each caught episode
    B, T, S = states.shape
    px = arm.positions(states.reshape(B * T, S), params).reshape(B, T, 2, 2)  # hand, ball
    moves = (px[:, 1:] - px[:, :-1]).norm(dim=-1)  # (B, T-1, 2) pixels per step
    hand, ball = moves[..., 0], moves[..., 1][~caught[:, 1:]]  # the ball while it falls free
    return {
        "catch_rate": int(caught[:, -1].sum()) / len(caught),
        # The time-averaged catch flag: capped well under 1 because no ball is in range early.
        "caught_fraction_of_steps": round(caught.float().mean().item(), 4),
        "median_catch_step": first.float().median().item() if len(first) else None,
        "hand_px_per_step": {"p95": round(hand.quantile(0.95).item(), 2), "max": round(hand.max().item(), 2)},
        "free_ball_px_per_step_max": round(ball.max().item(), 2),
    }


def calibrate(n_episodes: int = 1000, seed: int = 0, params: arm.ArmParams | None = None) -> dict:
    """Catch rates of motor babbling and of the scripted controller over the same episodes.

    Starts (arm posture, ball) come from torch.Generator seed `seed`, the babbling
    commands from seed `seed + 1`.
    """
    params = params or arm.ArmParams()
    t0 = time.perf_counter()
    start = arm.initial_state(params, n_episodes, torch.Generator().manual_seed(seed))
    babbling = arm.babble(params, n_episodes, params.episode_steps, torch.Generator().manual_seed(seed + 1))
    babble = summarise(run_episodes(params, start, babbling), params)
    scripted = summarise(run_episodes(params, start, arm.scripted_catch_controller(params)), params)
    return {
        "n_episodes": n_episodes,
        "episode_steps": params.episode_steps,
        "seeds": {"starts": seed, "babble": seed + 1},
        "frame": [params.height, params.width],
        "babble_catch_rate": babble["catch_rate"],
        "scripted_catch_rate": scripted["catch_rate"],
        "babble": babble,
        "scripted": scripted,
        "seconds": round(time.perf_counter() - t0, 2),
        "torch": torch.__version__,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--height", type=int, default=45)
    parser.add_argument("--width", type=int, default=120)
    args = parser.parse_args()
    torch.set_num_threads(1)
    result = calibrate(args.episodes, args.seed, arm.ArmParams(height=args.height, width=args.width))
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
