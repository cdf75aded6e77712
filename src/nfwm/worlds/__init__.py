"""The worlds of the paper, each a parameter dataclass plus pure batched functions.

ballistic   one ball under gravity, 32 x 32 (Experiment 1)
puck        a puck with friction bouncing in a box, 32 x 32 (Experiment 1)
arm         a two-link EPH arm catching a falling ball, 120 x 45 (Experiments 2-3)
balls       two independent balls under gravity, 32 x 32, half of them passing close (crowding)
"""

from __future__ import annotations

import dataclasses
import importlib

from .base import ParamError, Rollout, World

_WORLD_CLASSES = {
    "ballistic": ("nfwm.worlds.ballistic", "BallisticWorld"),
    "puck": ("nfwm.worlds.puck", "PuckWorld"),
    "arm": ("nfwm.worlds.arm", "ArmWorld"),
    "balls": ("nfwm.worlds.balls", "BallsWorld"),
}
WORLD_NAMES = tuple(_WORLD_CLASSES)


def world_class(name: str) -> type[World]:
    if name not in _WORLD_CLASSES:
        raise ParamError(f"unknown world {name!r}: choose one of {', '.join(WORLD_NAMES)}")
    module, cls = _WORLD_CLASSES[name]
    return getattr(importlib.import_module(module), cls)


def make_world(name: str, **params) -> World:
    """A world with its default parameters, except those given.

    Unknown names and values of the wrong type are a ParamError; the parameter
    dataclass itself checks the ranges.
    """
    cls = world_class(name)
    types = {f.name: f.type for f in dataclasses.fields(cls.Params)}  # annotations as strings
    for key, value in params.items():
        if key not in types:
            raise ParamError(f"unknown {name} world parameter {key!r}: allowed are {', '.join(sorted(types))}")
        is_number = isinstance(value, (int, float)) and not isinstance(value, bool)
        if types[key] == "int" and not (is_number and float(value).is_integer()):
            raise ParamError(f"{name} world parameter {key}={value!r} must be an integer")
        if types[key] == "float" and not is_number:
            raise ParamError(f"{name} world parameter {key}={value!r} must be a number")
        params[key] = int(value) if types[key] == "int" else float(value) if types[key] == "float" else value
    return cls(**params)


__all__ = ["World", "Rollout", "ParamError", "WORLD_NAMES", "world_class", "make_world"]
