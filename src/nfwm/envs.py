"""Gymnasium environments: thin single-episode wrappers over the batched simulators.

    nfwm/Ballistic-v0   no control (a one-action Discrete space), 50 steps
    nfwm/Puck-v0        no control (a one-action Discrete space), 50 steps
    nfwm/ArmCatch-v0    Box(4): (shoulder C, shoulder R, elbow C, elbow R); reward 1 on the
                        step of the catch; terminates on a catch or a miss

The observation is the rendered frame (1, H, W) float32 in [0, 1]. Seeding happens only
through `reset(seed=...)`: the seed seeds the torch generator that draws the start state,
so `World.simulate(1, T, torch.Generator().manual_seed(seed), actions)` reproduces an
episode of the env frame for frame.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from .worlds import make_world

ENV_IDS = {"nfwm/Ballistic-v0": "ballistic", "nfwm/Puck-v0": "puck", "nfwm/ArmCatch-v0": "arm"}
EPISODE_STEPS = {"ballistic": 50, "puck": 50, "arm": 60}


class NfwmEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 15}

    def __init__(self, world: str = "ballistic", render_mode: str | None = None, **params):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode={render_mode!r} is not supported: use 'rgb_array' or None")
        self.world = make_world(world, **params)
        self.render_mode = render_mode
        c, h, w = self.world.frame_shape
        self.observation_space = spaces.Box(0.0, 1.0, shape=(c, h, w), dtype=np.float32)
        if self.world.action_dim == 0:
            self.action_space = spaces.Discrete(1)  # the ball and the puck are not controlled
        else:
            # The arm's EPH commands: C in [0, 1], R in [-1, 1].
            self.action_space = spaces.Box(
                np.array([0, -1, 0, -1], np.float32), np.array([1, 1, 1, 1], np.float32), dtype=np.float32
            )
        self._state: torch.Tensor | None = None

    def _obs(self) -> np.ndarray:
        return self.world.render(self._state)[0].numpy().astype(np.float32)

    def _info(self) -> dict[str, Any]:
        info = {"positions": self.world.positions(self._state)[0].numpy()}
        caught = self.world.caught(self._state)
        if caught is not None:
            info["caught"] = bool(caught[0])
        return info

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        torch_seed = seed if seed is not None else int(self.np_random.integers(2**62))
        generator = torch.Generator().manual_seed(torch_seed)
        self._state = self.world.initial_state(1, generator)
        return self._obs(), self._info()

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        if self.world.action_dim == 0:
            act = None
        else:
            action = np.asarray(action, dtype=np.float32)
            if action.shape != (self.world.action_dim,) or not np.isfinite(action).all():
                raise ValueError(
                    f"action must be a finite array of shape ({self.world.action_dim},), got shape {action.shape}"
                )
            act = torch.as_tensor(action).reshape(1, self.world.action_dim)
        caught_before = self.world.caught(self._state)
        self._state = self.world.step(self._state, act)
        caught_now = self.world.caught(self._state)
        reward = 0.0
        if caught_now is not None and bool(caught_now[0]) and not bool(caught_before[0]):
            reward = 1.0
        terminated = bool(self.world.terminated(self._state)[0])
        return self._obs(), reward, terminated, False, self._info()

    def render(self):
        if self.render_mode != "rgb_array" or self._state is None:
            return None
        gray = (self._obs()[0] * 255).round().astype(np.uint8)  # (H, W)
        return np.repeat(gray[:, :, None], 3, axis=2)  # (H, W, 3)


def register_envs() -> None:
    """Register the three envs with Gymnasium (idempotent; also run on `import nfwm.envs`)."""
    for env_id, world in ENV_IDS.items():
        if env_id not in gym.registry:
            gym.register(
                id=env_id,
                entry_point="nfwm.envs:NfwmEnv",
                kwargs={"world": world},
                max_episode_steps=EPISODE_STEPS[world],
            )


register_envs()
