"""The stage runner of a catching run (each stage `fit` in its own directory, resumable on its own)
and stage 1, the arm world model from motor babbling."""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import torch

from ... import checkpoint
from ... import data as datasets
from ...analysis import metrics
from ...config import ModelConfig, RunConfig, config_hash, to_dict, validate
from ...models import build_model, count_parameters
from ...training import fit
from .diagnostics import blind_mse
from .settings import PHYSICS_MODELS


def stage_config(
    cfg: RunConfig,
    name: str,
    kwargs: dict,
    *,
    steps: int,
    batch_size: int,
    lr: float,
    grad_clip: float,
    n_train: int,
    seq_len: int,
    eval_every: int,
    extra: dict,
    upstream: str,
    plateau_every: int = 0,
    plateau_min_gain: float = 0.0,
) -> RunConfig:
    """The RunConfig `fit` trains one stage with: the run's schedule and cadence, the stage's own
    model, data sizes, steps, batch, lr and gradient clip (a world model's tight clip is its own
    recipe, never inherited), no horizon curriculum, its own plateau stop (none unless given), and
    the hash of the stage it builds on (so a checkpoint trained on another upstream model is
    refused)."""
    t = cfg.train
    train = dataclasses.replace(
        t,
        steps=steps,
        batch_size=batch_size,
        lr=lr,
        grad_clip=grad_clip,
        warmup_steps=min(t.warmup_steps, steps),
        horizon_ramp_steps=0,
        horizon_start=1,
        eval_every=eval_every,
        checkpoint_every=min(t.checkpoint_every, steps),
        plateau_every=plateau_every,
        plateau_min_gain=plateau_min_gain,
    )
    data = dataclasses.replace(cfg.data, n_train=n_train, seq_len=seq_len)
    out = dataclasses.replace(
        cfg,
        model=ModelConfig(name=name, kwargs=kwargs),
        train=train,
        data=data,
        extra={**extra, "upstream_config_hash": upstream},
    )
    return validate(out)


def world_model_config(cfg: RunConfig) -> RunConfig:
    """Stage 1's config: the run's, without the settings of the later stages."""
    return dataclasses.replace(cfg, extra={})


def completed(model: torch.nn.Module, scfg: RunConfig, stage_dir: Path, device) -> dict | None:
    """The summary of a stage whose checkpoint says it is complete (its weights loaded into model), else None."""
    path = stage_dir / checkpoint.FILENAME
    if not path.exists():
        return None
    payload = checkpoint.read(path)
    if not payload["complete"]:
        return None
    checkpoint.check_compatible(
        payload,
        path,
        model_name=scfg.model.name,
        hparams=dict(model.hparams),
        stages=list(model.stages()),
        config=to_dict(scfg),
        config_hash=config_hash(scfg),
    )
    model.load_state_dict(payload["model_state"])
    model.to(device)
    return {**payload["summary"], "resumed": True, "skipped": True}


def run_stage(
    model,
    scfg: RunConfig,
    stage_dir: Path,
    make_data,
    device,
    eval_fn=None,
    progress=True,
    make_validation=None,
    stop_at_step: int | None = None,
    plateau_fn=None,
) -> dict:
    """fit one stage, unless its checkpoint says it is complete (then its data is never built);
    make_validation builds the held-out set its goals are checked on; stop_at_step stops it there
    (`fit`), to be trained on by a later call without it; plateau_fn is the held-out measure its
    `train.plateau_every` stops it on."""
    done = completed(model, scfg, stage_dir, device)
    if done is not None:
        return done
    validation = None if make_validation is None else make_validation()
    return fit(
        model,
        scfg,
        stage_dir,
        make_data(),
        eval_fn=eval_fn,
        progress=progress,
        validation=validation,
        stop_at_step=stop_at_step,
        plateau_fn=plateau_fn,
    )


def world_model_stage(cfg: RunConfig, world, run_dir: Path, device, wall: dict, progress: bool):
    """Stage 1: the arm world model from motor babbling, none for the physics models. Returns its
    config, the held-out babbling set, the frozen world model (or None) and its metrics (or None);
    the wall times go to `wall`."""
    n_obs = cfg.data.n_observed
    wm_cfg = world_model_config(cfg)
    (_, test), wall["data_world_model"] = timed(
        lambda: datasets.dataset("arm", cfg.data.n_test, cfg.data.seq_len, datasets.TEST_SEED, cfg.data.world)
    )
    if cfg.model.name in PHYSICS_MODELS:
        return wm_cfg, test, None, None
    torch.manual_seed(cfg.seed)  # the world model's initialisation
    world_model = build_model(
        cfg.model.name, frame_shape=world.frame_shape, motor_dim=world.action_dim, **cfg.model.kwargs
    ).to(device)
    probe = test[: min(64, cfg.data.n_test)]

    def wm_eval(m) -> dict:
        return {"test_blind_mse": blind_mse(m, probe, n_obs, device)}

    wm_log, wall["world_model"] = timed(
        lambda: run_stage(
            world_model,
            wm_cfg,
            run_dir / "world_model",
            lambda: datasets.dataset("arm", cfg.data.n_train, cfg.data.seq_len, cfg.seed, cfg.data.world)[1],
            device,
            wm_eval,
            progress,
            lambda: datasets.validation_set("arm", cfg.data.seq_len, cfg.seed, cfg.data.world),
        )
    )
    world_model.eval().requires_grad_(False)
    wm_out = {
        "n_params": count_parameters(world_model),
        "final_loss": final_loss(wm_log),
        "test_blind_mse": blind_mse(world_model, test, n_obs, device),
        "references": metrics.trivial_references(test.frames, n_obs),
        "n_test": len(test.frames),
        "seq_len": cfg.data.seq_len,
        "train": wm_log,
    }
    wm_out["beats_references"] = bool(wm_out["test_blind_mse"] < min(wm_out["references"].values()))
    return wm_cfg, test, world_model, wm_out


def timed(fn):
    """fn()'s result and the seconds it took."""
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def read_json(path: Path) -> dict | None:
    """The JSON file's content, or None where there is no file."""
    return json.loads(path.read_text()) if path.exists() else None


def final_loss(log: dict) -> float | None:
    """The last stage's final loss of a `fit` summary (None without one)."""
    stages = (log or {}).get("stages", {})
    return stages[list(stages)[-1]]["final_loss"] if stages else None
