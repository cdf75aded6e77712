"""How the quick preset's Experiment 2 settings were chosen: every number on validation episodes.

The evaluation episodes (nfwm.data.EVAL_EPISODES_SEED) report the catch rate and are never
used to choose a setting. These measurements deploy on `--val-seed` (default 777_777)
start states instead, and train on their own seeds. Each prints one JSON line per
measurement (and the settings).

    # the catch predictor on a world model's reconstructions vs on real frames
    python bench/catching_validation.py catch-predictor --world-model RUN/world_model/checkpoint.pt \
        --episodes 1024 --steps 2000
    # the physics baseline's policy, by the soft catch score's length scale and the batch
    python bench/catching_validation.py physics --sigma 0.3 --batch 16 --steps 600 --every 150
    # a policy inside a trained world model, scored by a catch predictor trained here
    python bench/catching_validation.py policy --run RUN --target soft_catch --batch 16 --steps 300
    # every policy restart of a finished catching run (`--set extra.policy.restarts=N`) on the
    # validation episodes, beside the imagined P(catch) the run chose its restart by
    python bench/catching_validation.py restarts --run RUN --val-episodes 400
    # which restart `policy.select_at_step` would keep on finished runs, from their logs alone,
    # beside the one they kept
    python bench/catching_validation.py early-selection --run RUN [RUN ...] --at 100 200 300
    # what `policy.restart_until_value` would keep and save on finished runs, from their logs alone
    python bench/catching_validation.py restart-until --run RUN [RUN ...] --value 0.85
    # runs trained with `policy.plateau_every`: where each restart stopped, the steps it saved and,
    # given the same seeds trained to the end (--full, in the same order), that nothing else changed
    python bench/catching_validation.py plateau --run RUN [RUN ...] --full FULL [FULL ...]
    # where that rule would stop finished full runs if their held-out value moved as the imagined
    # P(catch) their evaluations log on the evaluation starts (a proxy: those are other starts)
    python bench/catching_validation.py plateau-proxy --run FULL [FULL ...] --every 100 --min-gain 0.01
    # where a world model's policy loses the catches it imagines: its imagined plan replayed in the
    # real world, the policy deployed there, and the scorer on the real episodes (validation starts)
    python bench/catching_validation.py gap --run RUN [RUN ...] --val-episodes 400

RUN is a catching run directory of `nfwm train --experiment catching --preset quick`
(`restarts` reads its metrics.json and policy stages, `gap` its three stages, the others its
world_model/ stage only;
a world model alone is trained with `--set extra.catch_predictor.steps=1 --set
extra.policy.steps=1`). The world is the quick preset's arm (23 x 60, dt 0.02 s, 2 substeps,
24-step episodes; `restarts` takes the run's own); the optimiser is Adam with 10 warmup steps
and a cosine decay, gradient clip 1.0, one thread.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time
from pathlib import Path

import torch

from nfwm import checkpoint
from nfwm.api import from_pretrained, load_run
from nfwm.experiments import catching as C
from nfwm.io import read_jsonl
from nfwm.models import build_model
from nfwm.models.catch_predictor import CatchPredictor
from nfwm.models.policy import PhysicsSimulator, Policy, PolicyController, PolicyTrainer, WorldModelSimulator
from nfwm.worlds import make_world

QUICK_ARM = dict(height=23, width=60, dt_s=0.02, substeps=2, episode_steps=24)
N_OBS = 3


def load_world_model(path: str, world):
    payload = checkpoint.read(path)
    model = build_model(
        payload["model_name"],
        frame_shape=world.frame_shape,
        motor_dim=world.action_dim,
        **{k: v for k, v in payload["model_hparams"].items() if k not in ("frame_shape", "motor_dim")},
    )
    model.load_state_dict(payload["model_state"])
    return model.eval().requires_grad_(False)


def train_catch_predictor(world, views, targets, steps: int, lr: float, seed: int = 0, report=None):
    torch.manual_seed(seed)
    cp = CatchPredictor(world.frame_shape)
    opt = torch.optim.Adam(cp.parameters(), lr=lr)
    g = torch.Generator().manual_seed(seed)
    for s in range(steps):
        idx = torch.randint(0, len(views), (32,), generator=g)  # (32,)
        loss = torch.nn.functional.binary_cross_entropy_with_logits(cp(views[idx]), targets[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
        if report is not None and (s + 1) % 500 == 0:
            report(s + 1, cp)
    return cp.eval().requires_grad_(False)


def train_policy(
    world, trainer: PolicyTrainer, policy: Policy, steps: int, batch: int, lr: float, every: int, val_starts, emit
):
    hold = C.hold_command(world.params)
    starts = C.episode_starts(world, 256, 5, N_OBS)
    opt = torch.optim.Adam(policy.parameters(), lr=lr)
    g = torch.Generator().manual_seed(0)
    t0 = time.perf_counter()
    for s in range(steps):
        for group in opt.param_groups:
            group["lr"] = lr * min(1.0, (s + 1) / 10) * 0.5 * (1 + math.cos(math.pi * s / steps))
        idx = torch.randint(0, 256, (batch,), generator=g)  # (B,)
        loss, logs = trainer.stage_loss("policy", starts.frames[idx], starts.states[idx], N_OBS)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        opt.step()
        if (s + 1) % every == 0:
            rate = C.catch_rate(C.deploy(world, PolicyController(policy, hold, N_OBS), val_starts))
            emit(
                {
                    "step": s + 1,
                    "seconds": round(time.perf_counter() - t0, 1),
                    "val_catch_rate": rate,
                    "imagined_value": round(logs["catch_value"], 4),
                }
            )


def restarts(run_dir: str, n_episodes: int, val_seed: int, emit) -> None:
    """One line per policy restart of a finished catching run: its real catch rate on `n_episodes`
    validation episodes (seed `val_seed`) and on the run's evaluation episodes (its stage's last
    evaluation), beside the imagined P(catch) on held-out training starts that chose among them;
    then one line comparing the first restart (what `restarts = 1` keeps) with the chosen one."""
    run = load_run(run_dir)
    if run.metrics is None or not run.metrics.get("policy"):
        raise SystemExit(f"{run_dir} is not a finished catching run (no policy in metrics.json): finish it first")
    world = make_world("arm", **run.config.data.world)
    n_obs, hold = run.config.data.n_observed, C.hold_command(world.params)
    starts = C.evaluation_starts(world, n_episodes, seed=val_seed)
    po, rows = run.metrics["policy"], []
    ident = {
        "run": run_dir,
        "model": run.config.model.name,
        "seed": run.config.seed,
        "val_seed": val_seed,
        "val_episodes": n_episodes,
    }
    for r, summary in enumerate(po["restarts"]):
        stage = f"{run_dir}/{summary['dir']}"
        policy = from_pretrained(stage)
        deployed = C.deploy(world, PolicyController(policy, hold, n_obs), starts)
        evals = [row["eval"] for row in read_jsonl(f"{stage}/metrics.jsonl") if "eval" in row]
        rows.append(
            {
                **ident,
                "restart": r,
                "chosen": r == po["chosen_restart"],
                "selection_value": None if summary["selection_value"] is None else round(summary["selection_value"], 4),
                "stopped_at": summary.get("stopped_at"),
                "val_catch_rate": round(C.catch_rate(deployed), 4),
                "eval_catch_rate": round(evals[-1]["real_catch_rate"], 4),
                "action_diversity": round(C.action_diversity(deployed.motors, n_obs), 4),
            }
        )
        emit(rows[-1])
    chosen, best = rows[po["chosen_restart"]], max(row["val_catch_rate"] for row in rows)
    emit(
        {
            **ident,
            "restarts": len(rows),
            "val_first": rows[0]["val_catch_rate"],
            "val_chosen": chosen["val_catch_rate"],
            "val_best": best,
            "chose_best_on_val": chosen["val_catch_rate"] == best,
        }
    )


def early_selection(run_dirs: list[str], at_steps: list[int], window: int, emit) -> None:
    """Which restart `policy.select_at_step = k` (`select_window` = window) would keep, for each k,
    on finished catching runs whose restarts all trained to the end: from the restarts' logs alone
    (`catching.early_choice`), beside the restart the held-out imagined P(catch) kept. Where the two
    agree, the run with the early choice keeps the same policy, to every digit. One line per run
    and k, then one per k."""
    agree = {k: [] for k in at_steps}
    for run_dir in run_dirs:
        run = load_run(run_dir)
        po = (run.metrics or {}).get("policy")
        if not po or len(po["restarts"]) < 2 or any(r.get("stopped_at") for r in po["restarts"]):
            raise SystemExit(f"{run_dir}: not a finished catching run whose restarts all trained to the end")
        for k in at_steps:
            values, early = C.early_choice([Path(run_dir) / r["dir"] for r in po["restarts"]], k, window)
            agree[k].append(early == po["chosen_restart"])
            emit(
                {
                    "run": run_dir,
                    "model": run.config.model.name,
                    "seed": run.config.seed,
                    "select_at_step": k,
                    "select_window": window,
                    "early_values": [round(v, 4) for v in values],
                    "early_choice": early,
                    "selection_values": [round(r["selection_value"], 4) for r in po["restarts"]],
                    "held_out_choice": po["chosen_restart"],
                    "agree": agree[k][-1],
                }
            )
    for k in at_steps:
        emit({"select_at_step": k, "select_window": window, "runs": len(agree[k]), "agree": sum(agree[k])})


def _policy_of(run_dir: str) -> tuple:
    """A finished catching run, its metrics.json's policy entry and each trained restart's metrics lines."""
    run = load_run(run_dir)
    po = (run.metrics or {}).get("policy")
    if not po:
        raise SystemExit(f"{run_dir}: not a finished catching run (no policy in its metrics.json)")
    return run, po, [read_jsonl(f"{run_dir}/{r['dir']}/metrics.jsonl") for r in po["restarts"]]


def restart_until(run_dirs: list[str], value: float, emit) -> None:
    """What `policy.restart_until_value = value` would have done on finished catching runs whose
    restarts all trained: the restarts it trains (up to and with the first whose held-out imagined
    P(catch) reaches value), the one it keeps (the highest of those), that restart's real catch rate
    on the evaluation episodes (its stage's last `eval` line: for the run's kept restart the run's
    reported rate) and the training seconds of the restarts it skips (their stages' last wall_s).
    One line per run. The real rates are read, never used: the rule sees the held-out values only."""
    for run_dir in run_dirs:
        run, po, lines = _policy_of(run_dir)
        if any(r.get("stopped_at") for r in po["restarts"]) or any(
            r["selection_value"] is None for r in po["restarts"]
        ):
            raise SystemExit(f"{run_dir}: not a finished catching run whose restarts all trained to the end")
        values = [r["selection_value"] for r in po["restarts"]]
        trained, kept = C.restart_choice(values, value)
        rates = [[row["eval"] for row in rows if "eval" in row][-1]["real_catch_rate"] for rows in lines]
        walls = [rows[-1]["wall_s"] for rows in lines]
        emit(
            {
                "run": run_dir,
                "model": run.config.model.name,
                "seed": run.config.seed,
                "restart_until_value": value,
                "selection_values": [round(v, 4) for v in values],
                "real_catch_rates": [round(r, 4) for r in rates],
                "held_out_choice": po["chosen_restart"],
                "run_catch_rate": round(run.metrics["catch_rate"], 4),
                "restarts_trained": trained,
                "kept": kept,
                "kept_catch_rate": round(rates[kept], 4),
                "policy_s": round(sum(walls), 1),
                "skipped_s": round(sum(walls[trained:]), 1),
            }
        )


def plateau(run_dirs: list[str], full_dirs: list[str] | None, emit) -> None:
    """Runs trained with `policy.plateau_every`: per restart its measurements of the held-out
    imagined P(catch), the step it ended at and the steps it trained; the restart kept and the
    catch rate. With `full_dirs` (the same seeds, every restart trained to the end, in the same
    order): whether every evaluation line up to each stop is the full restart's (the same weights
    there), the full run's rate and its steps. One line per run, then the totals."""
    if full_dirs is not None and len(full_dirs) != len(run_dirs):
        raise SystemExit("plateau: give one --full run per --run, in the same order")
    totals = {"runs": 0, "steps": 0, "full_steps": 0, "policy_s": 0.0, "full_policy_s": 0.0, "same_evals": True}
    for i, run_dir in enumerate(run_dirs):
        run, po, lines = _policy_of(run_dir)
        checks = [[row["plateau"] for row in rows if "plateau" in row] for rows in lines]
        if not any(checks):
            raise SystemExit(f"{run_dir}: its policy restarts logged no plateau measurement (policy.plateau_every = 0)")
        steps = [rows[-1]["step"] for rows in lines]
        row = {
            "run": run_dir,
            "model": run.config.model.name,
            "seed": run.config.seed,
            "plateau_values": [[round(c["value"], 4) for c in cs] for cs in checks],
            "stopped_at": [next((c["step"] for c in cs if c["stop"]), None) for cs in checks],
            "steps": steps,
            "selection_values": [round(r["selection_value"], 4) for r in po["restarts"]],
            "kept": po["chosen_restart"],
            "catch_rate": round(run.metrics["catch_rate"], 4),
            "policy_s": round(sum(rows[-1]["wall_s"] for rows in lines), 1),
        }
        totals["runs"] += 1
        totals["steps"] += sum(steps)
        totals["policy_s"] += row["policy_s"]
        if full_dirs is not None:
            full_run, full_po, full_lines = _policy_of(full_dirs[i])
            if full_run.config.seed != run.config.seed or full_run.config.model.name != run.config.model.name:
                raise SystemExit(f"plateau: {full_dirs[i]} is not the same model and seed as {run_dir}")
            same = all(
                [r["eval"] for r in rows if "eval" in r] == [r["eval"] for r in full if "eval" in r and r["step"] <= n]
                for rows, full, n in zip(lines, full_lines, steps)
            )
            full_steps = sum(rows[-1]["step"] for rows in full_lines)
            row.update(
                same_evals_as_full=same,
                full_catch_rate=round(full_run.metrics["catch_rate"], 4),
                full_kept=full_po["chosen_restart"],
                full_steps=full_steps,
                full_policy_s=round(sum(rows[-1]["wall_s"] for rows in full_lines), 1),
            )
            totals["full_steps"] += full_steps
            totals["full_policy_s"] += row["full_policy_s"]
            totals["same_evals"] = totals["same_evals"] and same
        emit(row)
    if full_dirs is not None:
        totals["steps_ratio"] = round(totals["steps"] / totals["full_steps"], 4)
        totals["policy_s_ratio"] = round(totals["policy_s"] / totals["full_policy_s"], 4)
    else:
        for k in ("full_steps", "full_policy_s", "same_evals"):
            totals.pop(k)
    emit({k: round(v, 1) if k.endswith("_s") else v for k, v in totals.items()})


def plateau_proxy(run_dirs: list[str], every: int, min_gain: float, emit) -> None:
    """Where `policy.plateau_every = every`, `plateau_min_gain = min_gain` would end the restarts of
    finished full runs if the held-out value moved as the imagined P(catch) their evaluations log
    from the evaluation episodes' starts (every `policy.eval_every` steps; every must be a
    multiple of it; the first measurement only sets the level): the stop step of each restart and the
    share of policy steps saved. A proxy to choose a rule with, not its outcome: the run's rule reads
    other starts, and which restarts train can change with it. One line per run, then the total."""
    saved, total = 0, 0
    for run_dir in run_dirs:
        run, po, lines = _policy_of(run_dir)
        stops = []
        for rows in lines:
            curve = {row["step"]: row["eval"]["imagined_catch_prob"] for row in rows if "eval" in row}
            n = rows[-1]["step"]
            stop, previous = n, None
            for k in range(every, n, every):
                if k not in curve:
                    raise SystemExit(f"{run_dir}: no evaluation at step {k}: --every must be a multiple of eval_every")
                if previous is not None and curve[k] - previous < min_gain:
                    stop = k
                    break
                previous = curve[k]
            stops.append(stop)
            saved, total = saved + n - stop, total + n
        emit({"run": run_dir, "model": run.config.model.name, "seed": run.config.seed, "proxy_stops": stops})
    emit({"every": every, "min_gain": min_gain, "runs": len(run_dirs), "steps_saved_share": round(saved / total, 4)})


def gap(run_dirs: list[str], n_episodes: int, val_seed: int, restart: int | None, emit) -> None:
    """`diagnostics.transfer_gap` of each finished world-model catching run's kept policy (or its
    restart `restart`) on `n_episodes` validation starts (seed `val_seed`): one line per run, then
    the medians over runs."""
    rows = []
    for run_dir in run_dirs:
        run = load_run(run_dir)
        if not run.finished or not {"world_model", "catch_predictor", "policy"} <= set(run.models):
            raise SystemExit(f"{run_dir}: not a finished world-model catching run (it needs all three stages)")
        world = make_world("arm", **run.config.data.world)
        starts = C.evaluation_starts(world, n_episodes, seed=val_seed)
        n_obs, m = run.config.data.n_observed, dict(run.models)
        if restart is not None:
            trained = run.metrics["policy"]["restarts"]
            if not 0 <= restart < len(trained):
                raise SystemExit(
                    f"{run_dir}: no restart {restart} (it trained {len(trained)}): pass --restart 0-{len(trained) - 1}"
                )
            m["policy"] = from_pretrained(Path(run_dir) / trained[restart]["dir"])
        # The reference: the behaviour the catch predictor learned from, on the same number of episodes.
        reference = C.exploratory_episodes(world, n_episodes, val_seed, n_obs, C.settings(run.config).catch_predictor)
        t0 = time.perf_counter()
        out = C.diagnostics.transfer_gap(
            world, m["world_model"], m["catch_predictor"], m["policy"], starts, n_obs, reference
        )
        out.pop("per_episode"), out.pop("rollouts")
        rows.append({k: round(v, 4) if isinstance(v, float) else v for k, v in out.items()})
        emit(
            {
                "run": run_dir,
                "model": run.config.model.name,
                "seed": run.config.seed,
                "val_seed": val_seed,
                "restart": run.metrics["policy"]["chosen_restart"] if restart is None else restart,
                **rows[-1],
                "seconds": round(time.perf_counter() - t0, 1),
            }
        )
    keys = [k for k, v in rows[0].items() if isinstance(v, float)]
    emit({"runs": len(rows), **{f"median_{k}": round(statistics.median(r[k] for r in rows), 5) for k in keys}})


def one_run(runs: list[str]) -> str:
    if len(runs) != 1:
        raise SystemExit("restarts: one --run")
    return runs[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "what",
        choices=(
            "catch-predictor",
            "physics",
            "policy",
            "restarts",
            "early-selection",
            "restart-until",
            "plateau",
            "plateau-proxy",
            "gap",
        ),
    )
    ap.add_argument("--world-model", help="catch-predictor: a world model checkpoint")
    ap.add_argument(
        "--run",
        nargs="+",
        help="policy, restarts: a catching run directory; early-selection, restart-until: one or more",
    )
    ap.add_argument("--at", type=int, nargs="+", default=[100, 200, 300], help="early-selection: select_at_step values")
    ap.add_argument("--window", type=int, default=50, help="early-selection: select_window")
    ap.add_argument("--value", type=float, default=0.85, help="restart-until: restart_until_value")
    ap.add_argument("--full", nargs="+", help="plateau: the same seeds' runs with every restart trained to the end")
    ap.add_argument("--min-gain", type=float, default=0.01, help="plateau-proxy: plateau_min_gain")
    ap.add_argument("--episodes", type=int, default=1024, help="exploratory episodes the catch predictor trains on")
    ap.add_argument("--cp-steps", type=int, default=2000, help="catch predictor steps (policy)")
    ap.add_argument("--target", choices=("caught", "soft_catch"), default="soft_catch")
    ap.add_argument("--sigma", type=float, default=0.3, help="soft_catch_sigma_m, metres")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--every", type=int, default=100)
    ap.add_argument("--val-seed", type=int, default=C.VALIDATION_EPISODES_SEED)
    ap.add_argument("--val-episodes", type=int, default=400, help="restarts, gap: validation episodes per policy")
    ap.add_argument("--restart", type=int, help="gap: this policy restart instead of the kept one")
    ap.add_argument("--policy-seed", type=int, default=1, help="seed of the policy's initialisation")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    world = make_world("arm", **QUICK_ARM, soft_catch_sigma_m=args.sigma)
    settings = {k: v for k, v in vars(args).items() if v is not None}

    def emit(row: dict) -> None:
        print(json.dumps({**settings, **row}), flush=True)

    cs = C.CatchPredictorSettings()
    # The readers of finished runs print their own lines, without the settings of the others.
    readers = {
        "plateau": lambda out: plateau(args.run, args.full, out),
        "plateau-proxy": lambda out: plateau_proxy(args.run, args.every, args.min_gain, out),
        "restart-until": lambda out: restart_until(args.run, args.value, out),
        "early-selection": lambda out: early_selection(args.run, args.at, args.window, out),
        "restarts": lambda out: restarts(one_run(args.run), args.val_episodes, args.val_seed, out),
        "gap": lambda out: gap(args.run, args.val_episodes, args.val_seed, args.restart, out),
    }
    if args.what in readers:
        readers[args.what](lambda row: print(json.dumps(row), flush=True))
        return
    if args.what == "catch-predictor":
        wm = load_world_model(args.world_model, world)
        train = C.exploratory_episodes(world, args.episodes, 11, N_OBS, cs)
        test = C.exploratory_episodes(world, 256, 12, N_OBS, cs)
        for reads, model in (("real frames", None), ("reconstructions", wm)):
            v_train, v_test = C.views_of(model, train, N_OBS, "cpu"), C.views_of(model, test, N_OBS, "cpu")
            y_train = C.catch_targets(world, train, args.target)
            y_test = C.catch_targets(world, test, args.target)

            def report(step, cp, reads=reads, v_test=v_test, y_test=y_test):
                emit({"reads": reads, "step": step, **C.catch_accuracy(cp, v_test, test.caught.float(), y_test, "cpu")})

            train_catch_predictor(world, v_train, y_train, args.cp_steps, 2e-3, report=report)
        return

    val_starts = C.evaluation_starts(world, 100, seed=args.val_seed)
    hold = C.hold_command(world.params)
    if args.what == "physics":
        torch.manual_seed(args.policy_seed)
        policy = Policy(world.frame_shape)
        trainer = PolicyTrainer(
            policy,
            PhysicsSimulator(world),
            hold,
            world.params.episode_steps,
            scorer="soft_catch",
            soft_catch_fn=world.soft_catch_score,
        )
    else:
        wm = load_world_model(f"{args.run[0]}/world_model/checkpoint.pt", world)
        episodes = C.exploratory_episodes(world, args.episodes, 11, N_OBS, cs)
        cp = train_catch_predictor(
            world,
            C.views_of(wm, episodes, N_OBS, "cpu"),
            C.catch_targets(world, episodes, args.target),
            args.cp_steps,
            2e-3,
        )
        torch.manual_seed(args.policy_seed)
        policy = Policy(world.frame_shape)
        trainer = PolicyTrainer(policy, WorldModelSimulator(wm), hold, world.params.episode_steps, catch_predictor=cp)
    train_policy(world, trainer, policy, args.steps, args.batch, args.lr, args.every, val_starts, emit)


if __name__ == "__main__":
    main()
