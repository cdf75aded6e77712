"""What a fit logs: the global step across stages in metrics.jsonl, and the same numbers as
TensorBoard scalars (train.tensorboard), across a resume too."""

from __future__ import annotations

import os
import signal
import sys

import pytest

from nfwm import training
from nfwm.config import config_hash
from nfwm.io import NfwmError, read_jsonl
from nfwm.training import TrainingInterrupted, fit
from test_training import TwoStage, make_data, make_model, tiny_cfg


class SignalledTwoStage(TwoStage):
    """TwoStage that sends itself `signal_number` at its `signal_at`-th loss."""

    def __init__(self, signal_at=None, signal_number=signal.SIGUSR2):
        super().__init__()
        self.calls, self.signal_at, self.signal_number = 0, signal_at, signal_number

    def stage_loss(self, stage, frames, motors, n_observed):
        self.calls += 1
        if self.calls == self.signal_at:
            os.kill(os.getpid(), self.signal_number)
        return super().stage_loss(stage, frames, motors, n_observed)


def two_stage_cfg(**train):
    return tiny_cfg(steps=20, lr=0.05, log_every=5, checkpoint_every=5, **train)


def lines(run):
    return [(r["stage"], r["step"], r["global_step"], r["loss"]) for r in read_jsonl(run / "metrics.jsonl")]


def read_scalars(run) -> dict[str, list[tuple[int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run / training.TENSORBOARD), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def test_global_step_counts_every_stage(tmp_path):
    fit(SignalledTwoStage(), two_stage_cfg(), tmp_path, make_data(), progress=False)
    rows = read_jsonl(tmp_path / "metrics.jsonl")
    assert [r["global_step"] for r in rows] == [5, 10, 15, 20, 25, 30, 35, 40]
    assert all(r["global_step"] == r["stage_index"] * 20 + r["step"] for r in rows)


def test_scalar_names_are_flat():
    record = training._metrics_line("vae", 0, 5, 5, {"loss": 0.5, "grad_norm": 2.0}, 1e-3, 4, 1.25)
    record["eval"] = {"test_blind_mse": 0.1, "by": {"step": 3}, "note": "text", "ok": True, "curve": [1, 2]}
    assert training.scalars(record) == {
        "lr": 1e-3,
        "horizon": 4.0,
        "wall_s": 1.25,
        "vae/loss": 0.5,
        "vae/grad_norm": 2.0,
        "vae/eval/test_blind_mse": 0.1,
        "vae/eval/by/step": 3.0,
    }


def test_tensorboard_scalars_are_the_jsonl_numbers_at_the_global_step(tmp_path):
    evals = iter(range(100))
    fit(
        make_model(),
        tiny_cfg(steps=20, log_every=5, eval_every=10, tensorboard=True),
        tmp_path,
        make_data(),
        eval_fn=lambda m: {"test_blind_mse": 0.1 * next(evals)},
        progress=False,
    )
    rows, board = read_jsonl(tmp_path / "metrics.jsonl"), read_scalars(tmp_path)
    assert {"lr", "horizon", "wall_s", "field/loss", "field/grad_norm", "field/eval/test_blind_mse"} <= board.keys()
    for tag, key in (("field/loss", "loss"), ("field/grad_norm", "grad_norm"), ("lr", "lr")):
        assert [s for s, _ in board[tag]] == [r["global_step"] for r in rows]
        assert [v for _, v in board[tag]] == pytest.approx([r[key] for r in rows], rel=1e-6)
    assert board["field/eval/test_blind_mse"] == [(10, 0.0), (20, pytest.approx(0.1))]


def test_a_resumed_two_stage_run_logs_what_an_uninterrupted_one_does(tmp_path_factory):
    ref = tmp_path_factory.mktemp("reference")
    fit(SignalledTwoStage(), two_stage_cfg(tensorboard=True), ref, make_data(), progress=False)
    run = tmp_path_factory.mktemp("resumed")
    with pytest.raises(TrainingInterrupted):  # at step 7 of the second stage, global step 27
        fit(SignalledTwoStage(signal_at=27), two_stage_cfg(tensorboard=True), run, make_data(), progress=False)
    # What a process killed later leaves: a scalar past the checkpoint, written again on resume.
    from torch.utils.tensorboard import SummaryWriter

    with SummaryWriter(str(run / training.TENSORBOARD)) as w:
        w.add_scalar("second/loss", -1.0, 30)
    out = fit(SignalledTwoStage(), two_stage_cfg(tensorboard=True), run, make_data(), progress=False)
    assert out["resumed"]
    assert lines(run) == lines(ref)
    assert [g for _, _, g, _ in lines(run)] == [5, 10, 15, 20, 25, 30, 35, 40]
    got, want = read_scalars(run), read_scalars(ref)
    assert got.keys() == want.keys()
    for tag in ("first/loss", "second/loss", "lr"):
        assert got[tag] == want[tag], tag


def test_tensorboard_is_not_part_of_the_config_hash():
    assert config_hash(tiny_cfg(tensorboard=True)) == config_hash(tiny_cfg())


def test_missing_tensorboard_fails_before_training_in_one_line(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)  # the import now fails
    model = make_model()
    with pytest.raises(NfwmError) as err:
        fit(model, tiny_cfg(tensorboard=True), tmp_path, make_data(), progress=False)
    msg = str(err.value)
    assert "pip install tensorboard" in msg and "nfwm[tensorboard]" in msg and "\n" not in msg
    assert model.calls == 0 and not (tmp_path / "metrics.jsonl").exists()
    assert not (tmp_path / "checkpoint.pt").exists()
