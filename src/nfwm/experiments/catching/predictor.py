"""Stage 2: the catch predictor, trained on the frozen world model's reconstructions of real
exploratory episodes (the real frames for the physics baseline), and its held-out quality."""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

import torch
from torch import Tensor

from ...config import RunConfig, config_hash
from ...io import atomic_write_json
from ...models import count_parameters
from ...models.catch_predictor import CatchPredictor
from ...precision import resolve_precision
from ...training import derive_seed
from . import diagnostics
from .data import LabelledViews, catch_rate, catch_targets, exploratory_episodes, predictor_episodes, views_of
from .diagnostics import auc, predictor_logits
from .settings import CATCH_TEST_SEED, CatchPredictorSettings
from .stages import final_loss, read_json, run_stage, stage_config, timed


def catch_predictor_config(
    cfg: RunConfig, cs: CatchPredictorSettings, upstream: RunConfig, episode_steps: int
) -> RunConfig:
    """Stage 2's config: the predictor's own model, data, steps, batch, lr and clip, built on `upstream` (stage 1)."""
    kwargs = dict(channels=list(cs.channels), feature_dim=cs.feature_dim, hidden_dim=cs.hidden_dim)
    return stage_config(
        cfg,
        "catch_predictor",
        kwargs,
        steps=cs.steps,
        batch_size=cs.batch_size,
        lr=cs.lr,
        grad_clip=cs.grad_clip,
        n_train=cs.n_episodes,
        seq_len=episode_steps,
        eval_every=0,
        extra={"catch_predictor": dataclasses.asdict(cs)},
        upstream=config_hash(upstream),
    )


@torch.no_grad()
def catch_accuracy(predictor: CatchPredictor, views: Tensor, caught: Tensor, targets: Tensor, device) -> dict:
    """Held-out quality of the catch predictor against the real caught-by-t labels `caught` (N, T):
    accuracy at every step and at the last one (caught by the end), the balanced last-step
    accuracy, the last step's AUC (threshold-free, the measure that also fits a predictor of
    soft targets), and the BCE against the `targets` it was trained on."""
    predictor.eval()
    logits = predictor_logits(predictor, views, device)  # (N, T)
    predictor.train()
    right = (logits > 0) == (caught > 0.5)  # (N, T)
    final_true, final_pred = caught[:, -1] > 0.5, logits[:, -1] > 0

    def recall(cls: bool) -> float:
        of_cls = final_true == cls
        return float((final_pred[of_cls] == cls).float().mean()) if of_cls.any() else float("nan")

    return {
        "accuracy": float(right.float().mean()),
        "final_accuracy": float(right[:, -1].float().mean()),
        "final_balanced_accuracy": 0.5 * (recall(True) + recall(False)),
        "final_auc": auc(logits[:, -1], final_true),
        "bce": float(torch.nn.functional.binary_cross_entropy_with_logits(logits, targets.float())),
    }


def _data_summary(world, rollout, cs) -> dict:
    """data.json of the catch predictor's stage: its training episodes (exploratory, counterfactual
    and ball-removed), how often they catch, and the target it is trained on."""
    return {
        "n_episodes": len(rollout.frames),
        "n_exploratory": cs.n_episodes,
        "counterfactual_balls": cs.counterfactual_balls,
        "ball_removed_fraction": cs.ball_removed_fraction,
        "catch_fraction": catch_rate(rollout),
        "caught_fraction_of_steps": float(rollout.caught.float().mean()),
        "target": cs.target,
        "target_sigma_m": cs.target_sigma_m or world.params.soft_catch_sigma_m,
        "target_catch_weight": cs.target_catch_weight,
    }


def catch_predictor_stage(cfg, cp_cfg, cs, world, world_model, cp_dir: Path, device, progress):
    """Stage 2: train (or load) the catch predictor; returns it frozen, its metrics and two wall times.

    A predictor unfit on its held-out exploratory episodes (an AUC under `min_auc`: it plateaued
    at the base rate; or a ball probe over `max_probe_ratio`: it scores the motion, not the catch)
    is trained again from another initialisation, up to `retries` times, in
    catch_predictor_retry1/, ...; the first fit one is kept, else the one with the best AUC among
    those that pass the probe (else among all). Only the held-out exploratory episodes decide: data
    recorded before any policy learns."""
    n_obs, physics = cfg.data.n_observed, world_model is None
    # The world model replays in the precision the stage trains in: its views are training data.
    precision = resolve_precision(cp_cfg.train.precision, torch.device(device))
    (test, test_views), t_test = timed(
        lambda: _labelled(world, cs.n_test_episodes, CATCH_TEST_SEED, n_obs, cs, world_model, device, precision)
    )
    test_caught = test.caught.float()
    test_targets = catch_targets(world, test, cs.target, cs.target_sigma_m, cs.target_catch_weight)
    built: dict = {}

    def train_data() -> LabelledViews:
        if "data" not in built:  # built once, for every attempt that trains
            rollout = predictor_episodes(world, cs.n_episodes, derive_seed(cfg.seed, "catch_episodes"), n_obs, cs)
            views = views_of(world_model, rollout, n_obs, device, precision)
            # Kept beside the checkpoint: a resumed run reports it without rebuilding the data.
            atomic_write_json(cp_dir / "data.json", _data_summary(world, rollout, cs))
            built["data"] = LabelledViews(
                frames=views, labels=catch_targets(world, rollout, cs.target, cs.target_sigma_m, cs.target_catch_weight)
            )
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
        probe = diagnostics.ball_probe(predictor, world, world_model, test, n_obs, device, precision)
        # An AUC is undefined when the held-out episodes hold one class only: nothing to judge by.
        judged = math.isfinite(test_metrics["final_auc"])
        auc_value = test_metrics["final_auc"] if judged else -math.inf
        looks = probe["final_prob_ratio"] <= cs.max_probe_ratio
        attempts.append(
            {
                "dir": adir.name,
                "final_auc": test_metrics["final_auc"],
                "bce": test_metrics["bce"],
                "probe_ratio": probe["final_prob_ratio"],
            }
        )
        if best is None or (looks, auc_value) > best[0]:
            best = ((looks, auc_value), attempt, predictor, log, test_metrics, probe)
        if looks and (not judged or auc_value >= cs.min_auc):
            break
    _, chosen, predictor, log, test_metrics, probe = best
    out = {
        "n_params": count_parameters(predictor),
        "final_loss": final_loss(log),
        "test": test_metrics,
        "target": cs.target,
        "attempts": attempts,
        "chosen_attempt": chosen,
        "test_ball_probe": probe,
        "test_catch_fraction": catch_rate(test),
        "train_data": read_json(cp_dir / "data.json"),
        "reads": "real frames" if physics else "world-model reconstructions",
        "train": log,
    }
    return predictor, out, t_test, time.perf_counter() - t0


def _labelled(world, n, seed, n_obs, cs, world_model, device, precision):
    rollout = exploratory_episodes(world, n, seed, n_obs, cs)
    return rollout, views_of(world_model, rollout, n_obs, device, precision)
