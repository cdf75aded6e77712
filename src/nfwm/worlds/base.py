"""What every world shares: the rollout record, parameter validation and the simulate loop.

A world is a parameter dataclass plus four pure functions of batched tensors:

    initial_state(params, batch, generator) -> state          (B, S)
    step(state, action, params)             -> next state     (B, S)
    layers(state, params)                   -> object layers  (B, K, H, W)
    positions(state, params)                -> object centres (B, K, 2), pixels (x, y)

`World` binds a parameter set to those functions and runs them over time. The
Gymnasium envs (`nfwm.envs`) and the data generator (`nfwm.data`) are thin
layers over `World.simulate`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import NamedTuple

import torch
from torch import Tensor

from . import render


class ParamError(ValueError):
    """A world parameter has a value outside its allowed range."""


def check(condition: bool, name: str, value, allowed: str) -> None:
    if not condition:
        raise ParamError(f"world parameter {name}={value!r} is invalid: must be {allowed}")


def _check_each(params, names, ok: Callable[[object], bool], allowed: str) -> None:
    for name in names:
        value = getattr(params, name)
        check(ok(value), name, value, allowed)


def _finite(value) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value)


def check_positive_int(params, *names: str) -> None:
    _check_each(params, names, lambda v: isinstance(v, int) and v > 0, "an integer > 0")


def check_positive(params, *names: str) -> None:
    _check_each(params, names, lambda v: _finite(v) and v > 0, "a finite number > 0")


def check_nonnegative(params, *names: str) -> None:
    _check_each(params, names, lambda v: _finite(v) and v >= 0, "a finite number >= 0")


@dataclass
class Rollout:
    """A batch of simulated sequences. Time index t: frames[:, t] shows state t,
    motors[:, t] is the command applied to state t to reach state t + 1."""

    frames: Tensor  # (B, T, 1, H, W) float32 in [0, 1]
    positions: Tensor  # (B, T, K, 2) object centres, pixels (x, y); K = len(object_names)
    masks: Tensor  # (B, T, K, H, W) bool, one mask per object (analysis only)
    states: Tensor  # (B, T, S) raw simulator states
    motors: Tensor | None = None  # (B, T, M) motor commands, worlds with actions only
    caught: Tensor | None = None  # (B, T) bool, the catch event has happened by step t (arm only)

    def to(self, device) -> Rollout:
        return Rollout(
            **{f.name: (None if (v := getattr(self, f.name)) is None else v.to(device)) for f in fields(self)}
        )

    def __getitem__(self, index) -> Rollout:
        return Rollout(**{f.name: (None if (v := getattr(self, f.name)) is None else v[index]) for f in fields(self)})

    def as_numpy(self) -> dict:
        return {f.name: getattr(self, f.name).cpu().numpy() for f in fields(self) if getattr(self, f.name) is not None}


# An action source: a fixed (B, T, M) tensor, or a controller called every step as
# controller(t, frame (B, 1, H, W), state (B, S)) -> action (B, M).
Controller = Callable[[int, Tensor, Tensor], Tensor]


class World:
    """A parameter set bound to a world's pure functions. Subclasses set the class attributes."""

    name: str = ""
    object_names: tuple[str, ...] = ()
    action_dim: int = 0
    state_dim: int = 0
    Params: type = object

    def __init__(self, params=None, **overrides):
        if params is None:
            params = self.Params(**overrides)
        elif overrides:
            params = dataclasses.replace(params, **overrides)
        self.params = params

    # The pure functions, provided by each world module.
    def initial_state(self, batch: int, generator: torch.Generator) -> Tensor:
        raise NotImplementedError

    def step(self, state: Tensor, action: Tensor | None) -> Tensor:
        raise NotImplementedError

    def layers(self, state: Tensor) -> Tensor:
        raise NotImplementedError

    def positions(self, state: Tensor) -> Tensor:
        raise NotImplementedError

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        return (1, self.params.height, self.params.width)

    def render(self, state: Tensor) -> Tensor:
        """The observed frame: the soft union of the object layers, (B, 1, H, W) in [0, 1]."""
        return render.union(self.layers(state), dim=1).unsqueeze(1)

    def caught(self, state: Tensor) -> Tensor | None:
        """(B,) bool where the world has a catch event (the arm), else None."""
        return None

    def terminated(self, state: Tensor) -> Tensor:
        """(B,) bool: the episode has ended (a catch or a miss for the arm; never for the others)."""
        return torch.zeros(state.shape[0], dtype=torch.bool, device=state.device)

    def simulate(
        self,
        batch: int,
        steps: int,
        generator: torch.Generator,
        actions: Tensor | Controller | None = None,
        state: Tensor | None = None,
    ) -> Rollout:
        """Run `steps` states from a random start (or the given `state`)."""
        if state is None:
            state = self.initial_state(batch, generator)
        states, motors = [], []
        for t in range(steps):
            states.append(state)
            if self.action_dim == 0:
                action = None
            elif callable(actions):
                action = actions(t, self.render(state), state)  # (B, M)
            elif actions is not None:
                action = actions[:, t]  # (B, M)
            else:
                raise ValueError(
                    f"world {self.name!r} needs actions: a (B, T, {self.action_dim}) tensor or a controller"
                )
            if action is not None:
                motors.append(action)
            if t + 1 < steps:
                state = self.step(state, action)
        return self.record(torch.stack(states, dim=1), torch.stack(motors, dim=1) if motors else None)

    def record(self, states: Tensor, motors: Tensor | None = None) -> Rollout:
        """Frames, positions and masks of a (B, T, S) state trajectory."""
        B, T, S = states.shape
        flat = states.reshape(B * T, S)
        layers = self.layers(flat)  # (B*T, K, H, W)
        K, H, W = layers.shape[1:]
        frames = render.union(layers, dim=1).reshape(B, T, 1, H, W)
        caught = self.caught(flat)
        return Rollout(
            frames=frames,
            positions=self.positions(flat).reshape(B, T, K, 2),
            masks=render.masks(layers, self.params.mask_threshold).reshape(B, T, K, H, W),
            states=states,
            motors=motors,
            caught=None if caught is None else caught.reshape(B, T),
        )


class PureFunctions(NamedTuple):
    """A world module's pure functions, as the module docstring names them."""

    initial_state: Callable[..., Tensor]
    step: Callable[..., Tensor]
    layers: Callable[..., Tensor]


class PointWorld(World):
    """An uncontrolled world of one object whose state (B, 4) is its pixel x, y and velocity (ballistic,
    puck); a subclass binds its module's pure functions as `functions`."""

    action_dim = 0
    state_dim = 4
    functions: PureFunctions

    def initial_state(self, batch, generator):
        return self.functions.initial_state(self.params, batch, generator)

    def step(self, state, action=None):
        return self.functions.step(state, action, self.params)

    def layers(self, state):
        return self.functions.layers(state, self.params)

    def positions(self, state):
        return state[:, None, 0:2]
