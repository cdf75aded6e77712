"""Experiment 2 end to end: whole tiny catching runs, their outputs, resume, restarts and retrained predictors.

The tiny arm, models and preset are those of tests/catching_tiny.py (see tests/test_catching.py).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from bench_run import bench_error, run_bench_lines
from catching_tiny import WORLD, tiny_config
from nfwm import checkpoint
from nfwm.data import EVAL_EPISODES_SEED
from nfwm.experiments import catching
from nfwm.experiments.catching import diagnostics, stages
from nfwm.experiments.catching import predictor as predictor_stage
from nfwm.io import NfwmError, read_jsonl
from nfwm.models.catch_predictor import CatchPredictor
from nfwm.models.policy import PolicyTrainer
from nfwm.worlds import make_world

# ---- end to end, and resume -------------------------------------------------------------------


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("NFWM_CACHE", str(tmp_path / "cache"))


@pytest.fixture(scope="module")
def finished_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    mp = pytest.MonkeyPatch()
    mp.setenv("NFWM_CACHE", str(root / "cache"))
    try:
        out = {
            m: (root / m, catching.run(tiny_config(m), root / m, progress=False)) for m in ("neural_field", "physics")
        }
        # The paper's physics baseline: a catch predictor trained on real frames scores the episodes.
        cfg = tiny_config("physics", ['extra.physics_scorer="catch_predictor"'])
        out["physics_cp"] = (root / "physics_cp", catching.run(cfg, root / "physics_cp", progress=False))
    finally:
        mp.undo()
    return out


@pytest.mark.parametrize("key", ["neural_field", "physics", "physics_cp"])
def test_run_writes_metrics_and_rollouts(finished_runs, key):
    run_dir, result = finished_runs[key]
    model = key.split("_cp")[0]
    soft = key == "physics"  # the physics baseline's default scorer: the soft catch score, no catch predictor
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["catch_rate"] == result["catch_rate"]
    assert 0.0 <= metrics["catch_rate"] <= 1.0 and metrics["n_episodes"] == 6
    assert metrics["n_caught"] == round(metrics["catch_rate"] * 6)
    assert metrics["config"]["model"]["name"] == model
    curve = metrics["policy"]["curve"]
    assert curve["eval_step"] == [0, 1, 2] and len(curve["real_catch_rate"]) == 3
    assert len(curve["catch_value"]) == 2  # one metrics.jsonl line per step (log_every = 1)
    assert set(metrics["wall_time_s"]) >= {"policy", "deploy"}
    stages = ["policy"] + ([] if soft else ["catch_predictor"]) + (["world_model"] if model != "physics" else [])
    assert soft == (metrics["catch_predictor"] is None)
    assert metrics["policy"]["scorer"] == ("soft_catch" if soft else "catch_predictor")
    if key == "physics_cp":
        assert metrics["catch_predictor"]["reads"] == "real frames"
        assert 0.0 <= metrics["catch_predictor"]["test"]["accuracy"] <= 1.0
    for stage in stages:
        assert checkpoint.read(run_dir / stage / "checkpoint.pt")["complete"]
        assert read_jsonl(run_dir / stage / "metrics.jsonl")
    assert (model == "physics") == (metrics["world_model"] is None)
    with np.load(run_dir / "rollouts.npz") as z:
        H, W = WORLD["height"], WORLD["width"]
        assert z["deploy_positions"].shape == (2, WORLD["episode_steps"], 2, 2)
        assert z["deploy_caught_all"].shape == (6,)
        assert z["masks"].shape == (2, 6, 2, H, W) and z["motors"].shape == (2, 6, 4)
        if model == "neural_field":
            assert z["preds"].shape == (2, 5, H, W)
            assert z["motor_channels"].shape == (2, 5, 4, H, W)
            assert np.isfinite(metrics["world_model"]["test_blind_mse"])
        else:
            assert "preds" not in z
    # metrics.json is written last: its presence means the run is complete.
    newest = max(p.stat().st_mtime_ns for p in run_dir.rglob("*") if p.is_file() and p.name != "metrics.json")
    assert (run_dir / "metrics.json").stat().st_mtime_ns >= newest


def test_every_policy_faces_the_same_evaluation_episodes(finished_runs):
    (a, _), (b, _) = finished_runs["neural_field"], finished_runs["physics"]
    with np.load(a / "rollouts.npz") as za, np.load(b / "rollouts.npz") as zb:
        starts = za["eval_start_states"]
        assert np.array_equal(starts, zb["eval_start_states"])
    assert np.array_equal(starts, catching.evaluation_starts(make_world("arm", **WORLD), 6).numpy())


def test_killed_after_stage_one_resumes_at_stage_two(tmp_path, cache, monkeypatch):
    cfg, run_dir = tiny_config("neural_field"), tmp_path / "run"

    class Killed(Exception):
        pass

    def killed(*args, **kwargs):
        raise Killed("killed during stage 2")

    monkeypatch.setattr(CatchPredictor, "stage_loss", killed)
    with pytest.raises(Killed):
        catching.run(cfg, run_dir, progress=False)
    monkeypatch.undo()
    wm = run_dir / "world_model"
    assert checkpoint.read(wm / "checkpoint.pt")["complete"]
    assert not (run_dir / "metrics.json").exists()
    wm_bytes, wm_lines = (wm / "checkpoint.pt").read_bytes(), (wm / "metrics.jsonl").read_text()

    fitted = []
    real_fit = stages.fit
    monkeypatch.setattr(
        stages,
        "fit",
        lambda model, scfg, stage_dir, *a, **k: (
            fitted.append(Path(stage_dir).name) or real_fit(model, scfg, stage_dir, *a, **k)
        ),
    )
    catching.run(cfg, run_dir, progress=False)
    assert fitted == ["catch_predictor", "policy"]  # stage 1 was not trained again
    assert (wm / "checkpoint.pt").read_bytes() == wm_bytes and (wm / "metrics.jsonl").read_text() == wm_lines
    assert (run_dir / "metrics.json").exists()

    # A finished run reruns no stage at all.
    fitted.clear()
    catching.run(cfg, run_dir, progress=False)
    assert fitted == []


def test_each_stage_trains_with_its_own_gradient_clip(finished_runs):
    import tomllib

    run_dir, _ = finished_runs["neural_field"]
    clip = {
        stage: tomllib.loads((run_dir / stage / "config.toml").read_text())["train"]["grad_clip"]
        for stage in ("world_model", "catch_predictor", "policy")
    }
    assert clip == {"world_model": 0.02, "catch_predictor": 1.0, "policy": 1.0}
    cfg = tiny_config("neural_field", ["extra.catch_predictor.grad_clip=0.5", "extra.policy.grad_clip=0"])
    s = catching.settings(cfg)
    assert (s.catch_predictor.grad_clip, s.policy.grad_clip) == (0.5, 0.0)
    with pytest.raises(NfwmError, match="extra.policy.grad_clip"):
        catching.settings(tiny_config("neural_field", ["extra.policy.grad_clip=-1"]))


@pytest.mark.parametrize("key", ["neural_field", "physics", "physics_cp"])
def test_every_run_records_the_standing_diagnostics(finished_runs, key):
    run_dir, _ = finished_runs[key]
    d = json.loads((run_dir / "metrics.json").read_text())["diagnostics"]
    assert d["action_diversity"]["policy"] >= 0 and d["action_diversity"]["babbling"] > 0
    gap = d["imagined_vs_real"]
    assert gap["step"] == [0, 1, 2] and len(gap["imagined_catch_prob"]) == 3
    assert all(0.0 <= v <= 1.0 for v in gap["imagined_catch_prob"] + gap["real_catch_rate"])
    assert gap["final_gap"] == pytest.approx(gap["imagined_catch_prob"][-1] - gap["real_catch_rate"][-1])
    if key == "physics":
        assert d["ball_probe"] is None
    else:
        probe = d["ball_probe"]
        assert set(probe) >= {
            "final_prob_with_ball",
            "final_prob_without_ball",
            "value_with_ball",
            "value_without_ball",
        }
    if key == "neural_field":
        wm = d["world_model_error"]
        assert wm["policy_episodes_blind_mse"] > 0 and wm["babbling_blind_mse"] > 0
    else:
        assert d["world_model_error"] is None


def test_settings_can_be_chosen_on_validation_episodes(tmp_path, cache):
    cfg = tiny_config(
        "physics", [f"extra.eval_episodes_seed={catching.VALIDATION_EPISODES_SEED}", "extra.policy.steps=1"]
    )
    out = catching.run(cfg, tmp_path / "val", progress=False)
    assert out["eval_episodes_seed"] == catching.VALIDATION_EPISODES_SEED != EVAL_EPISODES_SEED
    with np.load(tmp_path / "val" / "rollouts.npz") as z:
        world = make_world("arm", **WORLD)
        assert np.array_equal(
            z["eval_start_states"], catching.evaluation_starts(world, 6, catching.VALIDATION_EPISODES_SEED).numpy()
        )


def test_restarts_keep_the_policy_with_the_best_imagined_value(tmp_path, cache):
    cfg = tiny_config("physics", ["extra.policy.restarts=3", "extra.policy.selection_starts=4"])
    out = catching.run(cfg, tmp_path / "run", progress=False)
    restarts = out["policy"]["restarts"]
    assert [r["dir"] for r in restarts] == ["policy", "policy_restart1", "policy_restart2"]
    values = [r["selection_value"] for r in restarts]
    assert out["policy"]["chosen_restart"] == int(np.argmax(values))
    for r in restarts:
        assert checkpoint.read(tmp_path / "run" / r["dir"] / "checkpoint.pt")["complete"]
    # Different initialisations, and the first restart is the policy a single-restart run trains.
    states = [checkpoint.read(tmp_path / "run" / r["dir"] / "checkpoint.pt")["model_state"] for r in restarts]
    assert not torch.equal(states[0]["policy.head.weight"], states[1]["policy.head.weight"])
    single = catching.run(tiny_config("physics"), tmp_path / "single", progress=False)
    one = checkpoint.read(tmp_path / "single" / "policy" / "checkpoint.pt")["model_state"]
    assert torch.equal(one["policy.head.weight"], states[0]["policy.head.weight"])
    assert single["policy"]["chosen_restart"] == 0


def test_bench_restarts_deploys_every_restart_on_validation_episodes(tmp_path, cache):
    cfg = tiny_config("physics", ["extra.policy.restarts=2", "extra.policy.selection_starts=4"])
    out = catching.run(cfg, tmp_path / "run", progress=False)

    def bench(*args: str) -> list[dict]:
        return run_bench_lines("catching_validation.py", "restarts", "--run", str(tmp_path / "run"), *args, timeout=300)

    # On the run's own evaluation episodes each restart's rate is its stage's last evaluation,
    # and the chosen one's the run's catch rate.
    *rows, summary = bench("--val-seed", str(EVAL_EPISODES_SEED), "--val-episodes", "6")
    assert [r["restart"] for r in rows] == [0, 1]
    assert [r["chosen"] for r in rows] == [r == out["policy"]["chosen_restart"] for r in (0, 1)]
    assert all(r["val_catch_rate"] == r["eval_catch_rate"] for r in rows)
    assert summary["val_chosen"] == round(out["catch_rate"], 4) and summary["val_first"] == rows[0]["val_catch_rate"]
    # The validation episodes are other starts: their rates (4 decimals) are multiples of 1/40.
    *rows, summary = bench("--val-episodes", "40")
    assert all(round(r["val_catch_rate"] * 40, 6).is_integer() for r in rows)
    assert summary["val_best"] == max(r["val_catch_rate"] for r in rows)


def test_bench_gap_reads_a_finished_world_model_run(finished_runs):
    """The transfer-gap reader deploys the run's kept policy: on the run's own evaluation episodes its
    real catch rate is the run's; a run without a world model is refused."""
    run_dir, out = finished_runs["neural_field"]
    row, summary = run_bench_lines(
        "catching_validation.py",
        "gap",
        "--run",
        str(run_dir),
        "--val-seed",
        str(EVAL_EPISODES_SEED),
        "--val-episodes",
        "6",
    )
    assert (row["model"], row["episodes"]) == ("neural_field", 6)
    assert row["real_catch_rate"] == round(out["catch_rate"], 4)
    assert 0 <= row["imagined_final_prob"] <= 1 and 0 <= row["plan_catch_rate"] <= 1
    assert summary["runs"] == 1 and summary["median_real_catch_rate"] == pytest.approx(row["real_catch_rate"])
    assert row["restart"] == out["policy"]["chosen_restart"]
    error = bench_error("catching_validation.py", "gap", "--run", str(finished_runs["physics"][0]), timeout=300)
    assert "not a finished world-model catching run" in error
    error = bench_error("catching_validation.py", "gap", "--run", str(run_dir), "--restart", "7", timeout=300)
    assert "no restart 7" in error


def killed_at_policy_step(n: int, monkeypatch, run) -> None:
    """run(), killed (KeyboardInterrupt) in its n-th policy training step."""
    calls, real_loss = [], PolicyTrainer.stage_loss

    def killed(self, *args, **kwargs):
        calls.append(1)
        if len(calls) == n:
            raise KeyboardInterrupt("killed")
        return real_loss(self, *args, **kwargs)

    monkeypatch.setattr(PolicyTrainer, "stage_loss", killed)
    with pytest.raises(KeyboardInterrupt):
        run()
    monkeypatch.undo()


def test_early_restart_choice_trains_on_only_the_restart_its_logs_pick_to_a_full_runs_weights(
    tmp_path, cache, monkeypatch
):
    base = ["extra.policy.restarts=2", "extra.policy.selection_starts=4", "extra.policy.steps=4"]
    full = catching.run(tiny_config("physics", base), tmp_path / "full", progress=False)
    values = [catching.early_value(tmp_path / "full" / r["dir"], 2, 2) for r in full["policy"]["restarts"]]
    pick = int(np.argmax(values))
    early_cfg = tiny_config("physics", [*base, "extra.policy.select_at_step=2", "extra.policy.select_window=2"])
    early = catching.run(early_cfg, tmp_path / "early", progress=False)
    po = early["policy"]
    assert po["chosen_restart"] == pick and [r["early_value"] for r in po["restarts"]] == values
    assert [r["stopped_at"] for r in po["restarts"]] == [None if r == pick else 2 for r in (0, 1)]
    assert [r["selection_value"] is not None for r in po["restarts"]] == [r == pick for r in (0, 1)]
    dirs = [r["dir"] for r in full["policy"]["restarts"]]
    for r, name in enumerate(dirs):
        got = checkpoint.read(tmp_path / "early" / name / "checkpoint.pt")
        assert (got["step"], got["complete"]) == ((4, True) if r == pick else (2, False))
    # The kept restart's weights, curve and catch rate are those it has in the full run.
    want = checkpoint.read(tmp_path / "full" / dirs[pick] / "checkpoint.pt")["model_state"]
    got = checkpoint.read(tmp_path / "early" / dirs[pick] / "checkpoint.pt")["model_state"]
    assert want.keys() == got.keys() and all(torch.equal(want[k], got[k]) for k in want)
    full_evals = [row["eval"] for row in read_jsonl(tmp_path / "full" / dirs[pick] / "metrics.jsonl") if "eval" in row]
    assert early["catch_rate"] == full_evals[-1]["real_catch_rate"]
    # Run again: the stopped restart returns at once and the same restart is kept.
    again = catching.run(early_cfg, tmp_path / "early", progress=False)
    assert again["policy"]["chosen_restart"] == pick and again["catch_rate"] == early["catch_rate"]
    # Killed in the kept restart's last step (the 6th policy step: 2 + 2 to choose, then 2 more),
    # the run resumes to the same policy.
    killed_at_policy_step(6, monkeypatch, lambda: catching.run(early_cfg, tmp_path / "killed", progress=False))
    assert checkpoint.read(tmp_path / "killed" / dirs[pick] / "checkpoint.pt")["step"] == 3
    resumed = catching.run(early_cfg, tmp_path / "killed", progress=False)
    assert resumed["policy"]["chosen_restart"] == pick and resumed["catch_rate"] == early["catch_rate"]
    got = checkpoint.read(tmp_path / "killed" / dirs[pick] / "checkpoint.pt")["model_state"]
    assert all(torch.equal(want[k], got[k]) for k in want)
    # The bench's offline choice from the full run's logs is the one the early run made.
    *rows, summary = run_bench_lines(
        "catching_validation.py", "early-selection", "--run", str(tmp_path / "full"), "--at", "2", "--window", "2"
    )
    assert [r["early_choice"] for r in rows] == [pick] and rows[0]["early_values"] == [round(v, 4) for v in values]
    assert rows[0]["agree"] == (pick == full["policy"]["chosen_restart"])
    assert summary == {"select_at_step": 2, "select_window": 2, "runs": 1, "agree": int(rows[0]["agree"])}


@pytest.mark.parametrize(
    "values, until, want",
    [
        ([0.6, 0.9, 0.95], 0.85, (2, 1)),  # stops at the first that reaches it, not the highest
        ([0.9, 0.95], 0.9, (1, 0)),  # reaching means at least the value
        ([0.7, 0.8, 0.75], 0.85, (3, 1)),  # none reaches it: all train, the highest is kept
        ([0.7, 0.8, 0.8], 0.85, (3, 1)),  # equal values: the first
        ([0.9, 0.7, 0.95], 0.0, (3, 2)),  # no rule: the held-out choice over all
    ],
)
def test_restart_choice_trains_up_to_the_first_that_reaches_the_value_and_keeps_the_highest(values, until, want):
    assert catching.restart_choice(values, until) == want


def test_restart_until_value_trains_no_restart_after_one_that_reaches_it(tmp_path, cache):
    # Scored by a catch predictor, whose held-out values are above 0 even this tiny.
    base = ['extra.physics_scorer="catch_predictor"', "extra.policy.restarts=2", "extra.policy.selection_starts=4"]
    base.append("extra.policy.steps=4")
    full = catching.run(tiny_config("physics", base), tmp_path / "full", progress=False)
    values = [r["selection_value"] for r in full["policy"]["restarts"]]
    assert min(values) > 0
    full_evals = [row["eval"] for row in read_jsonl(tmp_path / "full" / "policy" / "metrics.jsonl") if "eval" in row]
    # At the first restart's own held-out value the rule stops after it: the second never trains.
    cfg = tiny_config("physics", [*base, f"extra.policy.restart_until_value={values[0]!r}"])
    until = catching.run(cfg, tmp_path / "until", progress=False)
    po = until["policy"]
    assert po["chosen_restart"] == 0 and [r["selection_value"] for r in po["restarts"]] == values[:1]
    assert not (tmp_path / "until" / "policy_restart1").exists()
    want = checkpoint.read(tmp_path / "full" / "policy" / "checkpoint.pt")["model_state"]
    got = checkpoint.read(tmp_path / "until" / "policy" / "checkpoint.pt")["model_state"]
    assert want.keys() == got.keys() and all(torch.equal(want[k], got[k]) for k in want)
    assert until["catch_rate"] == full_evals[-1]["real_catch_rate"]
    # Run again: the finished restart returns at once and the rule stops at it again.
    again = catching.run(cfg, tmp_path / "until", progress=False)
    assert len(again["policy"]["restarts"]) == 1 and again["catch_rate"] == until["catch_rate"]
    # Above every restart's value the rule trains them all and keeps the held-out choice.
    above = min(1.0, max(values) + 1e-6)
    cfg = tiny_config("physics", [*base, f"extra.policy.restart_until_value={above!r}"])
    everyone = catching.run(cfg, tmp_path / "above", progress=False)
    assert [r["selection_value"] for r in everyone["policy"]["restarts"]] == values
    assert everyone["policy"]["chosen_restart"] == full["policy"]["chosen_restart"]
    assert everyone["catch_rate"] == full["catch_rate"]
    # The bench reads the same outcome from the full run's logs alone.
    (row,) = run_bench_lines(
        "catching_validation.py", "restart-until", "--run", str(tmp_path / "full"), "--value", repr(values[0])
    )
    assert (row["restarts_trained"], row["kept"]) == (1, 0)
    assert row["kept_catch_rate"] == round(until["catch_rate"], 4)
    assert row["run_catch_rate"] == round(full["catch_rate"], 4) and row["skipped_s"] > 0


def test_a_plateau_ends_a_restart_at_its_held_out_value_with_a_full_runs_weights_there(tmp_path, cache, monkeypatch):
    base = ['extra.physics_scorer="catch_predictor"', "extra.policy.selection_starts=4", "extra.policy.steps=6"]
    base += ["extra.policy.restarts=2"]
    full = catching.run(tiny_config("physics", base), tmp_path / "full", progress=False)
    # No rise of 1 ever: every restart ends at its second measurement, step 4 of 6.
    cfg = tiny_config("physics", [*base, "extra.policy.plateau_every=2", "extra.policy.plateau_min_gain=1.0"])
    stopped = catching.run(cfg, tmp_path / "stopped", progress=False)
    for r in stopped["policy"]["restarts"]:
        saved = checkpoint.read(tmp_path / "stopped" / r["dir"] / "checkpoint.pt")
        assert (saved["step"], saved["complete"]) == (4, True)
        plateau = saved["summary"]["stages"]["policy"]["plateau"]
        assert [(c["step"], c["stop"]) for c in plateau] == [(2, False), (4, True)]
        # The held-out value the restarts are compared on is the last measurement: the same weights.
        assert r["selection_value"] == plateau[-1]["value"]
        assert saved["summary"]["stages"]["policy"]["stopped_at"] == 4
        full_evals = [row for row in read_jsonl(tmp_path / "full" / r["dir"] / "metrics.jsonl") if "eval" in row]
        stopped_evals = [row for row in read_jsonl(tmp_path / "stopped" / r["dir"] / "metrics.jsonl") if "eval" in row]
        assert [row["eval"] for row in stopped_evals] == [row["eval"] for row in full_evals if row["step"] <= 4]
    chosen = stopped["policy"]["restarts"][stopped["policy"]["chosen_restart"]]["dir"]
    full_at_4 = [row["eval"] for row in read_jsonl(tmp_path / "full" / chosen / "metrics.jsonl") if row["step"] == 4]
    assert stopped["catch_rate"] == full_at_4[0]["real_catch_rate"]
    # The bench reads the stops from the run's logs, and checks them against the full run's.
    *rows, totals = run_bench_lines(
        "catching_validation.py", "plateau", "--run", str(tmp_path / "stopped"), "--full", str(tmp_path / "full")
    )
    assert rows[0]["stopped_at"] == [4, 4] and rows[0]["steps"] == [4, 4] and rows[0]["same_evals_as_full"]
    assert rows[0]["catch_rate"] == round(stopped["catch_rate"], 4) and rows[0]["full_steps"] == 12
    assert totals["steps_ratio"] == round(8 / 12, 4) and totals["same_evals"]
    # Its proxy on the full run's logs makes the same stops where the same curve is read.
    *_, proxy = run_bench_lines(
        "catching_validation.py", "plateau-proxy", "--run", str(tmp_path / "full"), "--every", "2", "--min-gain", "1.0"
    )
    assert proxy["steps_saved_share"] == round(4 / 12, 4)
    # Killed in the second restart's second step (the 6th policy step), the run resumes to the same result.
    killed_at_policy_step(6, monkeypatch, lambda: catching.run(cfg, tmp_path / "killed", progress=False))
    resumed = catching.run(cfg, tmp_path / "killed", progress=False)
    assert resumed["catch_rate"] == stopped["catch_rate"]
    assert [r["selection_value"] for r in resumed["policy"]["restarts"]] == [
        r["selection_value"] for r in stopped["policy"]["restarts"]
    ]
    # A rule that never stops trains the full run's policies.
    cfg = tiny_config("physics", [*base, "extra.policy.plateau_every=2", "extra.policy.plateau_min_gain=-1.0"])
    never = catching.run(cfg, tmp_path / "never", progress=False)
    assert never["catch_rate"] == full["catch_rate"]
    assert [r["selection_value"] for r in never["policy"]["restarts"]] == [
        r["selection_value"] for r in full["policy"]["restarts"]
    ]


def test_a_finished_run_given_more_restarts_trains_only_the_new_one_to_a_fresh_runs_result(tmp_path, cache):
    base = ['extra.physics_scorer="catch_predictor"', "extra.policy.selection_starts=4", "extra.policy.steps=4"]
    catching.run(tiny_config("physics", [*base, "extra.policy.restarts=2"]), tmp_path / "grown", progress=False)
    lines = {d: (tmp_path / "grown" / d / "metrics.jsonl").read_text() for d in ("policy", "policy_restart1")}
    cfg3 = tiny_config("physics", [*base, "extra.policy.restarts=3"])
    grown = catching.run(cfg3, tmp_path / "grown", progress=False)
    fresh = catching.run(cfg3, tmp_path / "fresh", progress=False)
    # The two trained restarts returned at once (not a line more in their logs); the third trained.
    assert {d: (tmp_path / "grown" / d / "metrics.jsonl").read_text() for d in lines} == lines
    assert [r["dir"] for r in grown["policy"]["restarts"]] == ["policy", "policy_restart1", "policy_restart2"]
    assert grown["policy"]["chosen_restart"] == fresh["policy"]["chosen_restart"]
    assert [r["selection_value"] for r in grown["policy"]["restarts"]] == [
        r["selection_value"] for r in fresh["policy"]["restarts"]
    ]
    assert grown["catch_rate"] == fresh["catch_rate"]


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["extra.policy.restart_until_value=1.5"], "restart_until_value=1.5 is out of range"),
        (["extra.policy.restart_until_value=-0.1"], "restart_until_value=-0.1 is out of range"),
        (
            ["extra.policy.restart_until_value=0.5", "extra.policy.select_at_step=2", "extra.policy.select_window=2"],
            "are alternatives",
        ),
        (
            ["extra.policy.plateau_every=2", "extra.policy.select_at_step=2", "extra.policy.select_window=2"],
            "plateau_every and extra.policy.select_at_step are alternatives",
        ),
        (["extra.policy.plateau_every=-2"], "plateau_every=-2 is out of range"),
        (["extra.policy.plateau_every=2", "extra.policy.plateau_min_gain=2.0"], "plateau_min_gain=2.0 is out of range"),
    ],
)
def test_a_bad_restart_until_value_is_a_one_line_error(overrides, message):
    cfg = tiny_config("physics", ["extra.policy.restarts=2", "extra.policy.steps=4", *overrides])
    with pytest.raises(NfwmError, match=message) as err:
        catching.settings(cfg)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize(
    "overrides",
    [
        ["extra.policy.select_at_step=4"],  # not before the last step
        ["extra.policy.select_at_step=2", "extra.policy.select_window=3"],  # a window past the start
        ["extra.policy.select_at_step=3", "extra.policy.select_window=2", "train.log_every=2"],  # not whole lines
    ],
)
def test_an_early_restart_choice_outside_the_policys_steps_is_a_one_line_error(overrides):
    cfg = tiny_config("physics", ["extra.policy.restarts=2", "extra.policy.steps=4", *overrides])
    with pytest.raises(NfwmError, match="extra.policy.select_at_step=.* is invalid") as err:
        catching.settings(cfg)
    assert "\n" not in str(err.value)


def test_physics_predictor_is_the_papers_physics_baseline_scored_by_a_predictor_on_real_frames(tmp_path, cache):
    out = catching.run(tiny_config("physics_predictor"), tmp_path / "run", progress=False)
    assert out["policy"]["scorer"] == "catch_predictor" and out["world_model"] is None
    assert out["catch_predictor"]["reads"] == "real frames"
    assert out["diagnostics"]["ball_probe"] is not None and out["diagnostics"]["world_model_error"] is None


def test_a_catch_predictor_under_min_auc_is_trained_again_and_the_best_kept(tmp_path, cache, monkeypatch):
    # The held-out AUC of each trained predictor, in training order (the tiny episodes hold too
    # few catches for a real one): 0.5 and 0.6 are under min_auc, 0.9 is not.
    scripted = iter([0.5, 0.5, 0.6, 0.6, 0.9, 0.9])
    real = predictor_stage.catch_accuracy

    def fake(*args, **kwargs):
        out = real(*args, **kwargs)
        return {**out, "final_auc": next(scripted, 0.9)}

    monkeypatch.setattr(predictor_stage, "catch_accuracy", fake)
    cfg = tiny_config(
        "physics_predictor",
        [
            "extra.catch_predictor.retries=3",
            "extra.catch_predictor.min_auc=0.75",
            "extra.catch_predictor.max_probe_ratio=1e9",
            "extra.catch_predictor.steps=1",
        ],
    )
    out = catching.run(cfg, tmp_path / "run", progress=False)
    cp = out["catch_predictor"]
    assert [a["dir"] for a in cp["attempts"]] == ["catch_predictor", "catch_predictor_retry1", "catch_predictor_retry2"]
    assert cp["chosen_attempt"] == 2 and cp["test"]["final_auc"] == 0.9
    assert not (tmp_path / "run" / "catch_predictor_retry3").exists()
    weights = [
        checkpoint.read(tmp_path / "run" / a["dir"] / "checkpoint.pt")["model_state"]["head.weight"]
        for a in cp["attempts"]
    ]
    assert not torch.equal(weights[0], weights[1])  # another initialisation each time


def test_a_catch_predictor_that_scores_the_motion_not_the_ball_is_trained_again(tmp_path, cache, monkeypatch):
    # The held-out ball probe of each trained predictor, in order: the first scores the motion
    # with the ball removed as highly as with it (ratio 1), the second does not.
    ratios = iter([1.0, 0.01])
    real = diagnostics.ball_probe

    def fake(*args, **kwargs):
        return {**real(*args, **kwargs), "final_prob_ratio": next(ratios, 0.01)}

    monkeypatch.setattr(diagnostics, "ball_probe", fake)
    cfg = tiny_config(
        "physics_predictor",
        [
            "extra.catch_predictor.retries=2",
            "extra.catch_predictor.min_auc=0",
            "extra.catch_predictor.max_probe_ratio=0.1",
            "extra.catch_predictor.steps=1",
        ],
    )
    cp = catching.run(cfg, tmp_path / "run", progress=False)["catch_predictor"]
    assert [a["probe_ratio"] for a in cp["attempts"]] == [1.0, 0.01] and cp["chosen_attempt"] == 1
