"""Experiment 2: a catching policy learned inside a frozen world model, and the physics baseline.

One run = the arm world x one model (neural_field, vae_lstm, conv_lstm, or "physics") x one
seed, in the paper's three stages, each trained by `nfwm.training.fit` in its own
subdirectory (checkpoint.pt, metrics.jsonl, config.toml) and resumable on its own:

    1 world_model/      the arm world model from motor babbling, next-frame prediction: it
                        sees the first n_observed frames, the motor commands throughout
                        (skipped for "physics")
    2 catch_predictor/  a CNN + LSTM trained with per-timestep BCE to say whether the ball
                        has been caught by step t, reading the FROZEN world model's
                        reconstructions while it replays real exploratory episodes (it
                        observes their first n_observed real frames and gets their real
                        commands throughout); labels from the real simulator. "physics"
                        reads the real frames instead.
    3 policy/           the policy, trained inside the frozen world model and scored by the
                        frozen catch predictor, by gradients through both over whole
                        imagined episodes from real episode starts (`nfwm.models.policy`);
                        no real-environment step is taken while it learns. "physics" trains
                        the same policy through the differentiable true simulator and renderer.

Deployment: every policy runs in the real simulator, seeing real frames, on the same
`eval_episodes` start states drawn from `nfwm.data.EVAL_EPISODES_SEED` (no training set
uses that seed); catch rate = caught / eval_episodes. The real catch rate is also measured
at the start and at every `policy.eval_every` steps of policy training (the paper's Fig. 4).

Episode protocol (training, data and deployment alike): `world.params.episode_steps`
states; for t < n_observed - 1 the command is the fixed posture command `hold_command`, after
that the controller's. So the n_observed frames a world model observes never depend on
the policy being trained.

Settings (`cfg.extra`, checked and with their defaults in `settings`):

    eval_episodes, figure_episodes, analysis_sequences, physics_scorer
    [extra.catch_predictor]  n_episodes, n_test_episodes, steps, batch_size, lr, ... and the
                             exploration mix that makes catches occur in its data
    [extra.policy]           n_starts, steps, batch_size, lr, eval_every, segment_steps, ...

Outputs in the run directory: `config.toml`, the three stage directories, `rollouts.npz`
(held-out babbling rollouts of the world model with masks, positions and, for the
neural field, the motor-gated channels; the deployed policy's trajectories on a few
evaluation episodes) and, last, `metrics.json`.

Modules: `settings` (cfg.extra and its checks), `data` (episodes, replays, starts, deployment),
`stages` (the stage runner and stage 1), `predictor` (stage 2), `policy` (stage 3 and its
deployment), `diagnostics` (the standing diagnostics and rollouts.npz); `run` is here.
"""

from __future__ import annotations

from pathlib import Path

import torch

from ...config import RunConfig, to_dict, to_toml
from ...io import NfwmError, atomic_savez, atomic_write_json, atomic_write_text
from ...models.policy import PhysicsSimulator, WorldModelSimulator
from ...precision import resolve_compile
from ...training import resolve_device
from ...worlds import make_world
from .data import (
    BALL_REMOVED_X_M,
    EVAL_BATCH,
    EpisodeStarts,
    ExploratoryController,
    LabelledViews,
    catch_rate,
    catch_targets,
    deploy,
    episode_starts,
    evaluation_starts,
    exploratory_episodes,
    hold_command,
    predictor_episodes,
    replay,
    starts_of,
    views_of,
    with_hold,
    without_ball,
)
from .diagnostics import action_diversity, ball_probe, blind_mse, imagined_vs_real, policy_diagnostics, rollout_arrays
from .policy import (
    deploy_policy,
    early_choice,
    early_value,
    imagined_catch_prob,
    policy_config,
    policy_kwargs,
    policy_stage,
    policy_summary,
    policy_trainer,
    restart_choice,
)
from .predictor import auc, catch_accuracy, catch_predictor_config, catch_predictor_stage
from .settings import (
    CATCH_TEST_SEED,
    PHYSICS,
    PHYSICS_MODELS,
    PHYSICS_PREDICTOR,
    VALIDATION_EPISODES_SEED,
    WORLD_MODELS,
    CatchingSettings,
    CatchPredictorSettings,
    PolicySettings,
    check_config,
    scorer_of,
    settings,
)
from .stages import completed, run_stage, stage_config, timed, world_model_config, world_model_stage

# The names this package has always offered (tests, bench scripts and docs import them from here).
__all__ = [
    "BALL_REMOVED_X_M",
    "CATCH_TEST_SEED",
    "EVAL_BATCH",
    "PHYSICS",
    "PHYSICS_MODELS",
    "PHYSICS_PREDICTOR",
    "VALIDATION_EPISODES_SEED",
    "WORLD_MODELS",
    "CatchPredictorSettings",
    "CatchingSettings",
    "EpisodeStarts",
    "ExploratoryController",
    "LabelledViews",
    "PolicySettings",
    "action_diversity",
    "auc",
    "ball_probe",
    "blind_mse",
    "catch_accuracy",
    "catch_rate",
    "catch_targets",
    "check_config",
    "completed",
    "deploy",
    "early_choice",
    "early_value",
    "episode_starts",
    "evaluation_starts",
    "exploratory_episodes",
    "hold_command",
    "imagined_catch_prob",
    "policy_diagnostics",
    "policy_kwargs",
    "policy_trainer",
    "predictor_episodes",
    "replay",
    "restart_choice",
    "run",
    "run_stage",
    "settings",
    "stage_config",
    "starts_of",
    "views_of",
    "with_hold",
    "without_ball",
    "world_model_config",
]


def run(cfg: RunConfig, run_dir: str | Path, progress: bool = True) -> dict:
    """Run (or resume) one catching run; returns what it writes to metrics.json."""
    s, world, device, run_dir = _begin(cfg, run_dir)
    n_obs, T, wall = cfg.data.n_observed, world.params.episode_steps, {}

    # ---- stage 1: the arm world model from motor babbling (none for the physics models) -----
    wm_cfg, test, world_model, wm_out = world_model_stage(cfg, world, run_dir, device, wall, progress)

    # ---- stage 2: the catch predictor on the frozen world model's reconstructions ---------
    # (the physics baseline scored by the soft catch score needs none)
    scorer = scorer_of(cfg, s)
    cp_cfg = catch_predictor_config(cfg, s.catch_predictor, wm_cfg, T)
    predictor, cp_out = None, None
    if scorer == "catch_predictor":
        predictor, cp_out, wall["data_catch_test"], wall["catch_predictor"] = catch_predictor_stage(
            cfg, cp_cfg, s.catch_predictor, world, world_model, run_dir / "catch_predictor", device, progress
        )

    # ---- stage 3: the policy inside the frozen simulator ------------------------------------
    po_cfg = policy_config(cfg, s.policy, scorer, T, upstream=cp_cfg if predictor is not None else wm_cfg)
    compile_physics = resolve_compile(s.policy.compile_physics, torch.device(device), "extra.policy.compile_physics")
    simulator = PhysicsSimulator(world, compile_physics) if world_model is None else WorldModelSimulator(world_model)
    starts = evaluation_starts(world, s.eval_episodes, s.eval_episodes_seed).to(device)
    (trainer, policy_dir, restarts), wall["policy"] = timed(
        lambda: policy_stage(
            cfg, po_cfg, s.policy, world, simulator, predictor, scorer, starts, run_dir, device, progress
        )
    )

    # ---- deployment in the real simulator, without fine-tuning ------------------------------
    (deployed, scripted), wall["deploy"] = timed(lambda: deploy_policy(world, trainer, starts, n_obs, device))
    po_out = policy_summary(trainer, policy_dir, restarts, scorer)
    if world_model is None:
        po_out["compiled_physics"] = compile_physics  # the resolved extra.policy.compile_physics
    diagnostics = policy_diagnostics(
        world,
        world_model,
        predictor,
        deployed,
        test,
        n_obs,
        device,
        None if wm_out is None else wm_out["test_blind_mse"],
    )
    diagnostics["imagined_vs_real"] = imagined_vs_real(po_out["curve"])

    # ---- rollouts.npz, then metrics.json (last) ---------------------------------------------
    atomic_savez(run_dir / "rollouts.npz", **rollout_arrays(test, world_model, n_obs, s, deployed, device))
    out = {
        **cfg.identity(),
        "n_observed": n_obs,
        "episode_steps": T,
        "frame": list(world.frame_shape[1:]),
        "catch_rate": catch_rate(deployed),
        "n_episodes": int(len(starts)),
        "n_caught": int(deployed.caught[:, -1].sum()),
        "eval_episodes_seed": s.eval_episodes_seed,
        "references": {
            "scripted_catch_rate": catch_rate(scripted),
            "untrained_policy_catch_rate": restarts[trainer.restart]["initial"]["real_catch_rate"],
        },
        "world_model": wm_out,
        "catch_predictor": cp_out,
        "policy": po_out,
        "diagnostics": diagnostics,
        "wall_time_s": wall,
        "device": str(device),
        "config": to_dict(cfg),
    }
    atomic_write_json(run_dir / "metrics.json", out)
    return out


def _begin(cfg: RunConfig, run_dir: str | Path):
    """Check everything a user can get wrong before anything is written, then write config.toml.
    Returns the settings, the world, the device and the run directory."""
    s = check_config(cfg)
    world = make_world("arm", **cfg.data.world)
    n_obs, T = cfg.data.n_observed, world.params.episode_steps
    if T <= n_obs:
        raise NfwmError(f"the arm's episode_steps={T} must be > data.n_observed={n_obs}")
    device = resolve_device(cfg.train.device)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    config_text = to_toml(cfg)
    print(f"# run {run_dir}\n{config_text}", flush=True)
    atomic_write_text(run_dir / "config.toml", config_text)
    if cfg.train.threads > 0:
        torch.set_num_threads(cfg.train.threads)
    return s, world, device, run_dir
