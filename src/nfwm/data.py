"""Datasets: N sequences of T steps of a world, deterministic per seed, cached on disk.

`generate` simulates; `load_or_generate` caches the simulated states and motor
commands (small files; frames and masks are rendered again on load, a pure
function of the states) under a key of everything that
determines the data (world name and parameters, N, T, seed, the action source and
the data format version). A cache file carries a format version and a sha256 of
its payload: a corrupt, truncated or foreign file is detected, discarded and
regenerated (caches are derived data; checkpoints are never treated this way).
Files are written atomically, so a killed write leaves no half file behind.

Sequences are simulated in chunks of `CHUNK` from one generator, so the first
sequences of a seed do not depend on N.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import logging
import os
from collections.abc import Callable
from pathlib import Path

import torch

from .io import atomic_write
from .worlds import Rollout, World, make_world

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
CHUNK = 256

# Seeds: training sets use the run's seed; the evaluation sets use seeds no training run
# uses (training seeds are small integers, a sweep never reaches these).
TEST_SEED = 1_000_003
EVAL_EPISODES_SEED = 2_000_003
# Validation sets, on which training decides (a stage's goal): VALIDATION_SEED + the run's seed,
# VALIDATION_SEQUENCES sequences, disjoint from both the training and the test sequences.
VALIDATION_SEED = 3_000_003
VALIDATION_SEQUENCES = 64


def default_cache_dir() -> Path:
    return Path(os.environ.get("NFWM_CACHE", Path.home() / ".cache" / "nfwm"))


def generate(world: World, n: int, steps: int, seed: int, actions: str | Callable | None = None) -> Rollout:
    """Simulate n sequences of `steps` states from `seed`.

    actions: None for worlds without control; "babbling" for the arm's motor babbling;
    or a callable `actions(world, batch, steps, generator) -> (B, T, M)` tensor.
    """
    if n <= 0 or steps <= 0:
        raise ValueError(f"need n > 0 and steps > 0, got n={n}, steps={steps}")
    generator = torch.Generator().manual_seed(int(seed))
    parts = []
    for start in range(0, n, CHUNK):
        batch = min(CHUNK, n - start)
        state = world.initial_state(batch, generator)
        if world.action_dim == 0:
            acts = None
        elif actions == "babbling":
            from .worlds.arm import babble

            acts = babble(world.params, batch, steps, generator)  # (B, T, 4)
        elif callable(actions):
            acts = actions(world, batch, steps, generator)
        else:
            raise ValueError(f"world {world.name!r} needs actions: 'babbling' or a callable")
        r = world.simulate(batch, steps, generator, actions=acts, state=state)
        parts.append(r)
    return cat_rollouts(parts)


def cat_rollouts(parts: list[Rollout]) -> Rollout:
    """Rollouts concatenated along the batch."""
    fields = {}
    for f in dataclasses.fields(Rollout):
        values = [getattr(p, f.name) for p in parts]
        fields[f.name] = None if values[0] is None else torch.cat(values)
    return Rollout(**fields)


def cache_key(world: World, n: int, steps: int, seed: int, actions_name: str | None) -> dict:
    return {
        "format_version": FORMAT_VERSION,
        "world": world.name,
        "params": dataclasses.asdict(world.params),
        "n": int(n),
        "steps": int(steps),
        "seed": int(seed),
        "actions": actions_name,
    }


def _key_hash(key: dict) -> str:
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:20]


def _serialize(key: dict, rollout: Rollout) -> bytes:
    payload = io.BytesIO()
    torch.save({"states": rollout.states, "motors": rollout.motors}, payload)
    payload = payload.getvalue()
    outer = io.BytesIO()
    torch.save(
        {
            "format_version": FORMAT_VERSION,
            "key": key,
            "sha256": hashlib.sha256(payload).hexdigest(),
            "payload": payload,
        },
        outer,
    )
    return outer.getvalue()


def _deserialize(path: Path, key: dict, world: World) -> Rollout | None:
    """The cached rollout, or None (with the reason logged) if the file cannot be trusted."""
    try:
        outer = torch.load(path, map_location="cpu", weights_only=True)
        if not isinstance(outer, dict) or outer.get("format_version") != FORMAT_VERSION:
            raise ValueError("another format version")
        if outer.get("key") != key:
            raise ValueError("made for other data")
        payload = outer["payload"]
        if hashlib.sha256(payload).hexdigest() != outer["sha256"]:
            raise ValueError("content hash mismatch")
        tensors = torch.load(io.BytesIO(payload), map_location="cpu", weights_only=True)
        return world.record(tensors["states"], tensors["motors"])
    except Exception as exc:  # any unreadable file is regenerated
        log.warning("dataset cache %s is unusable (%s); regenerating it", path, exc)
        return None


def load_or_generate(
    world: World, n: int, steps: int, seed: int, actions: str | None = None, cache_dir: str | os.PathLike | None = None
) -> Rollout:
    """`generate`, through an on-disk cache (cache_dir=None uses $NFWM_CACHE or ~/.cache/nfwm).

    Only named action sources ("babbling" or None) are cacheable; a callable is simulated
    every time.
    """
    if callable(actions):
        return generate(world, n, steps, seed, actions)
    key = cache_key(world, n, steps, seed, actions)
    path = Path(cache_dir or default_cache_dir()) / f"{world.name}-{_key_hash(key)}.pt"
    if path.exists():
        cached = _deserialize(path, key, world)
        if cached is not None:
            return cached
    rollout = generate(world, n, steps, seed, actions)
    atomic_write(path, _serialize(key, rollout))
    return rollout


def dataset(
    world_name: str, n: int, steps: int, seed: int, world_params: dict | None = None, cache_dir=None
) -> tuple[World, Rollout]:
    """The world and its dataset by name; the arm babbles."""
    world = make_world(world_name, **(world_params or {}))
    actions = "babbling" if world.action_dim else None
    return world, load_or_generate(world, n, steps, seed, actions, cache_dir)


def validation_set(world_name: str, steps: int, seed: int, world_params: dict | None = None, cache_dir=None) -> Rollout:
    """The run of seed `seed`'s validation sequences (VALIDATION_SEQUENCES of them): what its
    training may decide on, never the test set."""
    return dataset(world_name, VALIDATION_SEQUENCES, steps, VALIDATION_SEED + int(seed), world_params, cache_dir)[1]
