"""A stage's goal: a stage short of it on the validation data trains on (train.goal_extend_steps at
a time, at most train.goal_max_extensions times), records every check, and resumes exactly."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from nfwm.config import config_hash
from nfwm.io import read_jsonl
from nfwm.models import build_model
from nfwm.training import TrainingInterrupted, fit, lr_at
from test_logging import SignalledTwoStage, lines, two_stage_cfg
from test_training import assert_same_weights, make_data

EXTEND = dict(goal_extend_steps=10, goal_max_extensions=3)


class GoalTwoStage(SignalledTwoStage):
    """TwoStage whose first stage must bring its own loss to `tol` (a function of the weights only,
    so a resumed run checks the same values). Over 20 + 10 k steps the loss is 0.16, 0.013, 0.038,
    0.0003: a tol of 0.02 is met by the first extension, a tol of 0 never."""

    def __init__(self, tol: float, **kwargs):
        super().__init__(**kwargs)
        self.tol, self.validation_shapes = tol, []

    def stage_goal(self, stage, frames):
        self.validation_shapes.append(tuple(frames.shape))
        if stage != "first":
            return None
        v = float((self.a * self.b - 0.5).pow(2).mean().detach())
        return {"measure": "first_loss", "value": v, "target": self.tol, "met": v <= self.tol}


def run(tmp_path, model, **train):
    return fit(
        model, two_stage_cfg(**{**EXTEND, **train}), tmp_path, make_data(), progress=False, validation=make_data(n=4)
    )


def test_a_stage_short_of_its_goal_trains_on_until_it_meets_it(tmp_path):
    model = GoalTwoStage(tol=0.02)
    out = run(tmp_path, model)
    first = out["stages"]["first"]
    assert [(g["step"], g["met"]) for g in first["goal"]] == [(20, False), (30, True)]
    assert first["steps"] == first["target_steps"] == 30
    assert out["stages"]["second"]["steps"] == 20 and out["stages"]["second"]["goal"] == []
    assert model.validation_shapes[0] == (4, 10, 1, 12, 12)  # the validation frames, not the training set
    # The global step counts the extension; each check is in the line of its step.
    rows = read_jsonl(tmp_path / "metrics.jsonl")
    assert [r["global_step"] for r in rows][-1] == 50
    assert [r["goal"]["step"] for r in rows if "goal" in r] == [20, 30]


def test_a_goal_never_met_stops_after_the_last_extension_and_says_so(tmp_path, capsys):
    out = run(tmp_path, GoalTwoStage(tol=0.0))
    first = out["stages"]["first"]
    assert [g["step"] for g in first["goal"]] == [20, 30, 40, 50]
    assert not first["goal"][-1]["met"] and first["steps"] == 50
    assert "ended short of its goal after 50 steps" in capsys.readouterr().err


def test_no_extension_and_no_validation_data_leave_every_stage_at_train_steps(tmp_path):
    out = run(tmp_path / "off", GoalTwoStage(tol=0.0), goal_extend_steps=0)
    assert out["stages"]["first"]["steps"] == 20 and len(out["stages"]["first"]["goal"]) == 1
    out = fit(GoalTwoStage(tol=0.0), two_stage_cfg(**EXTEND), tmp_path / "none", make_data(), progress=False)
    assert out["stages"]["first"]["steps"] == 20 and out["stages"]["first"]["goal"] == []


def test_an_extension_restarts_the_warmup_and_schedule():
    t = two_stage_cfg(**EXTEND).train
    short = dataclasses.replace(t, steps=10)
    assert [lr_at(20 + k, t) for k in range(10)] == [lr_at(k, short) for k in range(10)]
    assert [lr_at(30 + k, t) for k in range(10)] == [lr_at(k, short) for k in range(10)]


@pytest.mark.parametrize("signal_at", [25, 35], ids=["inside-the-extension", "in-the-next-stage"])
def test_a_run_killed_during_or_after_an_extension_resumes_exactly(tmp_path_factory, signal_at):
    ref_dir = tmp_path_factory.mktemp("reference")
    ref = GoalTwoStage(tol=0.02)
    run(ref_dir, ref)
    out_dir = tmp_path_factory.mktemp("resumed")
    with pytest.raises(TrainingInterrupted):
        run(out_dir, GoalTwoStage(tol=0.02, signal_at=signal_at))
    model = GoalTwoStage(tol=0.02)
    out = run(out_dir, model)
    assert out["resumed"] and out["stages"]["first"]["steps"] == 30
    assert lines(out_dir) == lines(ref_dir)
    assert_same_weights(model.state_dict(), ref.state_dict())


def test_the_goal_settings_enter_the_config_hash_only_when_on():
    assert config_hash(two_stage_cfg(goal_extend_steps=0, goal_max_extensions=5)) == config_hash(two_stage_cfg())
    assert config_hash(two_stage_cfg(**EXTEND)) != config_hash(two_stage_cfg())


def test_the_vae_goal_is_sharp_held_out_reconstructions():
    torch.manual_seed(0)
    frames = make_data(n=4, size=16).frames  # (4, 10, 1, 16, 16)
    vae = build_model("vae_lstm", frame_shape=(1, 16, 16))
    goal = vae.stage_goal("vae", frames)
    recon = vae.reconstruction(frames)
    assert goal["measure"] == "reconstruction_ratio" and goal["target"] == 0.1
    assert goal["value"] == pytest.approx(recon["mse"] / recon["empty_frame_mse"])
    assert goal["met"] == (goal["value"] <= 0.1)
    assert vae.stage_goal("lstm", frames) is None
    assert build_model("vae_lstm", frame_shape=(1, 16, 16), sharp_ratio=0.0).stage_goal("vae", frames) is None
    assert vae.training  # the check leaves the training mode as it found it
