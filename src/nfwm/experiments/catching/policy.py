"""Stage 3: the policy, trained inside the frozen simulator and scored by the frozen scorer, from
`policy.restarts` initialisations; then its deployment in the real simulator."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch

from ...config import RunConfig, config_hash
from ...io import NfwmError, read_jsonl
from ...models import count_parameters
from ...models.policy import Policy, PolicyController, PolicyTrainer
from ...precision import autocast, resolve_precision
from ...training import derive_seed
from ...worlds import arm
from .data import EVAL_BATCH, EpisodeStarts, catch_rate, deploy, episode_starts, hold_command, starts_of
from .settings import PolicySettings
from .stages import final_loss, run_stage, stage_config


def policy_kwargs(ps: PolicySettings) -> dict:
    """The `Policy` constructor arguments of the settings (the optional ones only where they are set)."""
    kwargs = dict(channels=list(ps.channels), feature_dim=ps.feature_dim, hidden_dim=ps.hidden_dim)
    if ps.frame_skip:
        kwargs["frame_skip"] = True
    if ps.negative_slope > 0:
        kwargs["negative_slope"] = ps.negative_slope
    return kwargs


def policy_trainer(ps: PolicySettings, world, simulator, predictor, scorer: str, device) -> PolicyTrainer:
    """A fresh policy of the settings and its trainer through `simulator`, scored by `scorer`, as the
    policy stage trains it (bench/precision.py times the same). The policy's weights come from
    torch's global RNG: the caller seeds it."""
    policy = Policy(world.frame_shape, **policy_kwargs(ps)).to(device)
    return PolicyTrainer(
        policy,
        simulator,
        hold_command(world.params),
        world.params.episode_steps,
        catch_predictor=predictor,
        scorer=scorer,
        soft_catch_fn=world.soft_catch_score,
        segment_steps=ps.segment_steps,
        action_reg=ps.action_reg,
        objective=ps.objective,
        smoothness_reg=ps.smoothness_reg,
        soft_catch_log_fn=world.soft_catch_log_score,
    ).to(device)


# Settings that choose among the restarts but never change how one restart trains: they stay out
# of the stages' config, so that a finished run given more restarts (or another rule to choose)
# keeps its trained restarts and trains only what the new settings add.
SELECTION_SETTINGS = ("restarts", "selection_starts", "select_at_step", "select_window", "restart_until_value")
# The plateau stop is in the stage's train config instead (hashed only where it is on), so a run
# without it keeps its trained stages.
PLATEAU_SETTINGS = ("plateau_every", "plateau_min_gain")


def policy_config(
    cfg: RunConfig, ps: PolicySettings, scorer: str, episode_steps: int, upstream: RunConfig
) -> RunConfig:
    """Stage 3's config: the policy's own model, starts, steps, batch, lr and clip, built on `upstream`
    (the catch predictor's stage, or the world model's where nothing else scores). The settings
    that only choose among restarts (`SELECTION_SETTINGS`) are not in it."""
    training = {k: v for k, v in dataclasses.asdict(ps).items() if k not in SELECTION_SETTINGS + PLATEAU_SETTINGS}
    return stage_config(
        cfg,
        "policy",
        policy_kwargs(ps),
        steps=ps.steps,
        batch_size=ps.batch_size,
        lr=ps.lr,
        grad_clip=ps.grad_clip,
        n_train=ps.n_starts,
        seq_len=cfg.data.n_observed + 1,
        eval_every=ps.eval_every,
        extra={"policy": training, "scorer": scorer, "episode_steps": episode_steps},
        upstream=config_hash(upstream),
        plateau_every=ps.plateau_every,
        plateau_min_gain=ps.plateau_min_gain if ps.plateau_every else 0.0,
    )


@torch.no_grad()
def imagined_catch_prob(
    trainer: PolicyTrainer, starts: EpisodeStarts, n_observed: int, device, precision: str = "float32"
) -> float:
    """Mean over imagined episodes from `starts` of what the frozen scorer expects at the end: the
    predicted P(caught by the last step), or the soft catch score for the "soft_catch" scorer;
    imagined in `precision`, as the policy's training steps imagine them."""
    total, device = 0.0, torch.device(device)
    for i in range(0, len(starts.frames), EVAL_BATCH):
        with autocast(device, precision):
            out = trainer.rollout(
                starts.frames[i : i + EVAL_BATCH].to(device), starts.states[i : i + EVAL_BATCH].to(device), n_observed
            )
            if trainer.scorer == "soft_catch":
                final = trainer.soft_catch_fn(out["states"])  # (b,)
            else:
                final = torch.sigmoid(trainer.catch_predictor(out["views"])[:, -1])  # (b,)
        total += float(final.float().sum())
    return total / len(starts.frames)


def early_value(stage_dir: Path, at_step: int, window: int) -> float:
    """A restart's mean training catch value over its steps at_step - window + 1 .. at_step, from
    its metrics.jsonl (each line the mean of the steps since the one before): what
    `policy.select_at_step` compares, the same for a run that trained every restart to the end."""
    rows = sorted((r for r in read_jsonl(stage_dir / "metrics.jsonl") if r["step"] <= at_step), key=lambda r: r["step"])
    total, covered, previous = 0.0, 0, 0
    for row in rows:
        if row["step"] > at_step - window:
            total += row["catch_value"] * (row["step"] - previous)
            covered += row["step"] - previous
        previous = row["step"]
    if previous != at_step or covered != window:
        raise NfwmError(
            f"{stage_dir / 'metrics.jsonl'}: its lines do not cover steps {at_step - window + 1}..{at_step} "
            f"(the early restart choice needs them): train the stage again from its checkpoint"
        )
    return total / window


def early_choice(stage_dirs: list[Path], at_step: int, window: int) -> tuple[list[float], int]:
    """Each restart's `early_value` and the index of the highest (the first of equal ones): the
    restart `policy.select_at_step` keeps."""
    values = [early_value(d, at_step, window) for d in stage_dirs]
    return values, max(range(len(values)), key=values.__getitem__)


def restart_choice(values: list[float], until: float) -> tuple[int, int]:
    """For restarts whose held-out imagined P(catch) are `values`, in training order: how many
    `policy.restart_until_value = until` trains (up to and with the first that reaches `until`; all
    of them when none does or `until` is 0) and the index of the one it keeps, the highest of those
    (the first of equal ones)."""
    trained = next((i + 1 for i, v in enumerate(values) if until and v >= until), len(values))
    return trained, max(range(trained), key=values.__getitem__)


def policy_stage(
    cfg, po_cfg, ps: PolicySettings, world, simulator, predictor, scorer, starts, run_dir: Path, device, progress
):
    """Stage 3: `policy.restarts` policies from different initialisations, each in its own stage
    directory (policy/, policy_restart1/, ...), and the one whose imagined catch probability on
    held-out training-distribution starts is highest, judged by the frozen simulator and scorer
    alone (never by a real outcome). With `policy.select_at_step` every restart trains that many
    steps and only the one with the highest recent training catch value (`early_value`) trains
    on. With `policy.restart_until_value` a restart trains only while every one before it ended
    under that held-out value. With `policy.plateau_every` a restart ends early where that held-out
    value stopped rising (`fit`'s plateau stop). Returns (its trainer, its directory, a summary per trained restart)."""
    n_obs, hold = cfg.data.n_observed, hold_command(world.params)
    precision = resolve_precision(po_cfg.train.precision, torch.device(device))  # the training steps'
    start_views = starts_of(world, starts, n_obs)
    select = episode_starts(world, ps.selection_starts, derive_seed(cfg.seed, "policy_select"), n_obs)
    early = ps.select_at_step if ps.restarts > 1 else 0
    until = ps.restart_until_value if ps.restarts > 1 else 0.0

    def real_rate(m: PolicyTrainer) -> dict:
        # The real rate and, from the same starts, what the frozen simulator and scorer expect:
        # their gap over training is the policy exploiting its simulator (never used to stop).
        m.eval()
        controller = PolicyController(m.policy, hold.to(device), n_obs)
        return {
            "real_catch_rate": catch_rate(deploy(world, controller, starts)),
            "imagined_catch_prob": imagined_catch_prob(m, start_views, n_obs, device, precision),
        }

    def train(r: int, trainer: PolicyTrainer, stop_at_step: int | None) -> dict:
        rcfg = po_cfg if r == 0 else dataclasses.replace(po_cfg, extra={**po_cfg.extra, "restart": r})
        return run_stage(
            trainer,
            rcfg,
            stage_dir_of(r),
            lambda: episode_starts(world, ps.n_starts, derive_seed(cfg.seed, "policy_starts"), n_obs),
            device,
            real_rate,
            progress,
            stop_at_step=stop_at_step,
            plateau_fn=held_out_value if ps.plateau_every else None,
        )

    def stage_dir_of(r: int) -> Path:
        return run_dir / ("policy" if r == 0 else f"policy_restart{r}")

    def held_out_value(trainer: PolicyTrainer) -> float:
        trainer.eval()
        return imagined_catch_prob(trainer, select, n_obs, device, precision)

    trainers, summaries = [], []
    for r in range(ps.restarts):
        tags = ("policy", "init") if r == 0 else ("policy", "init", f"restart{r}")
        torch.manual_seed(derive_seed(cfg.seed, *tags))
        trainer = policy_trainer(ps, world, simulator, predictor, scorer, device)
        initial = real_rate(trainer)  # the untrained policy (fit's curve starts after step 1)
        log = train(r, trainer, early or None)
        value = None if early else held_out_value(trainer)
        trainers.append(trainer)
        summaries.append({"dir": stage_dir_of(r).name, "selection_value": value, "initial": initial, "train": log})
        if until and value >= until:  # good enough by the run's own judge: no further restart
            break
    if early:
        values, best = early_choice([stage_dir_of(r) for r in range(ps.restarts)], early, ps.select_window)
        for r, summary in enumerate(summaries):
            summary.update(early_value=values[r], stopped_at=early)
        summaries[best].update(train=train(best, trainers[best], None), stopped_at=None)
        summaries[best]["selection_value"] = held_out_value(trainers[best])
    else:
        best = restart_choice([s["selection_value"] for s in summaries], until)[1]
    trainer = trainers[best]
    trainer.restart = best
    return trainer, stage_dir_of(best), summaries


@torch.no_grad()
def deploy_policy(world, trainer: PolicyTrainer, starts, n_observed: int, device):
    """The trained policy, and the scripted catch controller for reference, in the real simulator from
    `starts`, without fine-tuning: their rollouts on the CPU."""
    trainer.eval()
    hold = hold_command(world.params)
    deployed = deploy(world, PolicyController(trainer.policy, hold.to(device), n_observed), starts).to("cpu")
    scripted = deploy(world, arm.scripted_catch_controller(world.params), starts).to("cpu")
    return deployed, scripted


def policy_summary(trainer: PolicyTrainer, policy_dir: Path, restarts: list, scorer: str) -> dict:
    """The policy's entry of metrics.json: the chosen restart's training and curve, and every restart's summary."""
    log = restarts[trainer.restart]["train"]
    curve = policy_curve(policy_dir, restarts[trainer.restart]["initial"])
    return {
        "n_params": count_parameters(trainer.policy),
        "scorer": scorer,
        "final_loss": final_loss(log),
        "final_catch_value": curve["catch_value"][-1] if curve["catch_value"] else None,
        "curve": curve,
        "train": log,
        "chosen_restart": trainer.restart,
        "restarts": [{k: v for k, v in r.items() if k != "train"} for r in restarts],
    }


def policy_curve(policy_dir: Path, initial: dict) -> dict:
    """The Figure 4 curve from policy/metrics.jsonl: catch_value per logged step; per evaluation the
    real catch rate and the imagined probability of a catch from the same starts."""
    rows = read_jsonl(policy_dir / "metrics.jsonl")
    evals = [(0, initial)] + [(r["step"], r["eval"]) for r in rows if "eval" in r]
    return {
        "step": [r["step"] for r in rows],
        "catch_value": [r.get("catch_value") for r in rows],
        "eval_step": [e[0] for e in evals],
        "real_catch_rate": [e[1]["real_catch_rate"] for e in evals],
        "imagined_catch_prob": [e[1].get("imagined_catch_prob") for e in evals],
    }
