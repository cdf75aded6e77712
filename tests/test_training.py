"""The training loop: stages, schedules, signals, checkpoints and exact resume.

The models here are tiny stand-ins that follow the world-model interface of
nfwm.models (stages / stage_parameters / stage_loss / rollout / hparams), so the
loop is tested without any real model. The subprocess tests import this file
to build the same model and data as the parent.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch
from torch import nn

from nfwm import checkpoint, precision, training
from nfwm.config import config_hash, from_dict
from nfwm.io import NfwmError, read_jsonl
from nfwm.training import (
    BatchSampler,
    TrainingInterrupted,
    derive_seed,
    fit,
    horizon_at,
    lr_at,
    resolve_device,
    resolve_precision,
)
from nfwm.worlds.ballistic import BallisticWorld

torch.set_num_threads(1)
TESTS = Path(__file__).resolve().parent


class TinyField(nn.Module):
    """A one-stage convolutional recurrent predictor (a miniature neural field)."""

    def __init__(self, channels: int = 4, kernel: int = 3):
        super().__init__()
        self.hparams = {"channels": channels, "kernel": kernel}
        self.w_in = nn.Conv2d(1, channels, kernel, padding=kernel // 2)
        self.lateral = nn.Conv2d(channels, channels, kernel, padding=kernel // 2)
        self.w_out = nn.Conv2d(channels, 1, 1)
        with torch.no_grad():
            self.lateral.weight.mul_(0.1)
        # Test hooks, not hyperparameters: per-step sleep, a NaN or a signal at a given call.
        self.calls, self.sleep_s, self.nan_at, self.signal_at, self.seen_lengths = 0, 0.0, None, None, []
        self.snapshot_path, self.snapshot = None, None

    def stages(self):
        return ["field"]

    def stage_parameters(self, stage):
        return list(self.parameters())

    def rollout(self, frames, motors, n_observed):
        B, T, C, H, W = frames.shape
        h = frames.new_zeros(B, self.hparams["channels"], H, W)  # (B, C, H, W)
        preds = []
        for t in range(T - 1):
            drive = self.w_in(frames[:, t]) if t < n_observed else 0.0  # (B, C, H, W)
            h = h + 0.5 * (-h + self.lateral(torch.relu(h)) + drive)
            preds.append(self.w_out(h))  # (B, 1, H, W)
        return torch.stack(preds, dim=1)  # (B, T-1, 1, H, W)

    def stage_loss(self, stage, frames, motors, n_observed):
        self.calls += 1
        self.seen_lengths.append(frames.shape[1])
        if self.sleep_s:
            time.sleep(self.sleep_s)
        if self.snapshot_path is not None and self.calls == self.nan_at:
            self.snapshot = Path(self.snapshot_path).read_bytes()
        if self.calls == self.signal_at:
            os.kill(os.getpid(), self.signal_number)
        preds = self.rollout(frames, motors, n_observed)  # (B, T-1, 1, H, W)
        blind = preds[:, n_observed - 1 :]  # predictions of frames n_observed .. T-1
        loss = (blind - frames[:, n_observed:]).pow(2).mean()
        if self.calls == self.nan_at:
            loss = loss * float("nan")
        return loss, {"blind_frames": float(blind.shape[1])}


class TwoStage(nn.Module):
    """Two stages whose losses both depend on both parameter groups."""

    def __init__(self):
        super().__init__()
        self.hparams = {}
        self.a = nn.Parameter(torch.ones(3))
        self.b = nn.Parameter(torch.full((3,), 2.0))

    def stages(self):
        return ["first", "second"]

    def stage_parameters(self, stage):
        return [self.a] if stage == "first" else [self.b]

    def rollout(self, frames, motors, n_observed):
        return frames[:, :-1] * (self.a.mean() * self.b.mean())

    def stage_loss(self, stage, frames, motors, n_observed):
        target = 0.5 if stage == "first" else -0.5
        loss = (self.a * self.b - target).pow(2).mean() + 0.0 * frames.mean()
        return loss, {}


def make_data(n=32, steps=10, size=12):
    world = BallisticWorld(height=size, width=size, episode_steps=steps)
    return world.simulate(n, steps, torch.Generator().manual_seed(0))


def tiny_cfg(seed=1, **train):
    return from_dict(
        {
            "world": "ballistic",
            "seed": seed,
            "model": {"name": "tiny"},
            "data": {"n_train": 32, "n_test": 8, "seq_len": 10, "n_observed": 3},
            "train": {
                "steps": 40,
                "batch_size": 8,
                "lr": 1e-2,
                "checkpoint_every": 10,
                "log_every": 5,
                "device": "cpu",
                "threads": 1,
                "warmup_steps": 3,
                "horizon_start": 2,
                "horizon_ramp_steps": 20,
                **train,
            },
        }
    )


def make_model(**hparams):
    torch.manual_seed(0)
    return TinyField(**hparams)


def metric_lines(run: Path) -> list[tuple]:
    """(stage, step, global_step, loss) of each metrics.jsonl line: what a resume must write again."""
    return [(r["stage"], r["step"], r["global_step"], r["loss"]) for r in read_jsonl(run / "metrics.jsonl")]


def reference(tmp_path_factory, **train):
    """Weights and metrics of an uninterrupted run."""
    run = tmp_path_factory.mktemp("reference")
    model = make_model()
    fit(model, tiny_cfg(**train), run, make_data(), progress=False)
    return model.state_dict(), metric_lines(run)


@pytest.fixture(scope="module")
def ref_default(tmp_path_factory):
    return reference(tmp_path_factory)


@pytest.fixture(scope="module")
def ref_slow(tmp_path_factory):
    return reference(tmp_path_factory, **SLOW_RUN)


def assert_same_weights(a: dict, b: dict):
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


# ---------------------------------------------------------------------------
# Pure pieces.


def test_lr_schedule_warmup_then_cosine():
    t = tiny_cfg(steps=100, warmup_steps=10, lr=1.0, lr_schedule="cosine").train
    assert lr_at(0, t) == pytest.approx(0.1)
    assert lr_at(9, t) == pytest.approx(1.0)
    assert lr_at(10, t) == pytest.approx(1.0)
    assert lr_at(55, t) == pytest.approx(0.5)
    assert 0 < lr_at(99, t) < 0.01
    const = tiny_cfg(steps=100, warmup_steps=0, lr_schedule="constant").train
    assert {lr_at(s, const) for s in range(100)} == {const.lr}


def test_horizon_curriculum_ramps_linearly_to_the_full_horizon():
    cfg = tiny_cfg(horizon_start=2, horizon_ramp_steps=10)  # 7 blind steps in all
    assert [horizon_at(s, cfg) for s in (0, 5, 10, 30)] == [2, 4, 7, 7]
    assert all(horizon_at(s, cfg) <= horizon_at(s + 1, cfg) for s in range(20))
    assert horizon_at(0, tiny_cfg(horizon_ramp_steps=0)) == 7


def test_batch_sampler_covers_each_epoch_and_resumes_exactly():
    s = BatchSampler(10, 3, seed=5)
    epoch = torch.cat([s.next() for _ in range(3)])
    assert len(set(epoch.tolist())) == 9  # without replacement within an epoch
    saved = s.state_dict()
    ahead = [s.next() for _ in range(7)]
    s2 = BatchSampler(10, 3, seed=999)
    s2.load_state_dict(saved)
    assert all(torch.equal(x, y) for x, y in zip(ahead, [s2.next() for _ in range(7)]))
    assert derive_seed(1, "batches", "vae") != derive_seed(1, "batches", "lstm")


def test_resolve_device():
    assert resolve_device("cpu").type == "cpu"
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    if not torch.cuda.is_available():
        with pytest.raises(NfwmError, match="no CUDA"):
            resolve_device("cuda")


# ---------------------------------------------------------------------------
# Training.


def test_tiny_fit_decreases_the_loss_and_logs(tmp_path):
    model = make_model()
    cfg = tiny_cfg(steps=80, horizon_ramp_steps=0, checkpoint_every=0, log_every=10)
    calls, data = [], make_data()
    out = fit(model, cfg, tmp_path, data, eval_fn=lambda m: calls.append(1) or {"score": 1.5}, progress=False)
    lines = read_jsonl(tmp_path / "metrics.jsonl")
    assert [r["step"] for r in lines] == list(range(10, 81, 10))
    assert lines[-1]["loss"] < 0.5 * lines[0]["loss"]
    # Below the trivial reference of predicting an empty frame for every blind step.
    assert lines[-1]["loss"] < 0.9 * data.frames[:, 3:].pow(2).mean().item()
    assert {"stage", "step", "loss", "lr", "horizon", "grad_norm", "wall_s", "blind_frames"} <= lines[0].keys()
    assert lines[-1]["eval"] == {"score": 1.5} and "eval" not in lines[0] and calls == [1]
    assert out["stages"]["field"]["steps"] == 80 and out["complete"] and not out["resumed"]
    assert out["stages"]["field"]["final_loss"] == lines[-1]["loss"]
    assert checkpoint.read(tmp_path / "checkpoint.pt")["complete"]
    assert (tmp_path / "config.toml").exists()


def test_batches_follow_the_horizon_curriculum(tmp_path):
    model = make_model()
    fit(model, tiny_cfg(steps=30, horizon_start=2, horizon_ramp_steps=20), tmp_path, make_data(), progress=False)
    cfg = tiny_cfg(steps=30, horizon_start=2, horizon_ramp_steps=20)
    assert model.seen_lengths == [3 + horizon_at(s, cfg) for s in range(30)]
    assert model.seen_lengths[0] == 5 and model.seen_lengths[-1] == 10


def test_two_stage_model_trains_each_stage_on_its_own_parameters(tmp_path):
    model = TwoStage()
    a0, b0 = model.a.detach().clone(), model.b.detach().clone()
    snaps = []
    out = fit(
        model,
        tiny_cfg(steps=20, lr=0.05),
        tmp_path,
        make_data(),
        eval_fn=lambda m: snaps.append((m.a.detach().clone(), m.b.detach().clone())) or {},
        progress=False,
    )
    (a1, b1), (a2, b2) = snaps  # after stage 1, after stage 2
    assert not torch.equal(a1, a0) and torch.equal(b1, b0)
    assert torch.equal(a2, a1) and not torch.equal(b2, b1)
    assert model.a.requires_grad and model.b.requires_grad  # the freeze is undone
    assert list(out["stages"]) == ["first", "second"]
    assert [r["stage"] for r in read_jsonl(tmp_path / "metrics.jsonl")] == ["first"] * 4 + ["second"] * 4


def test_finished_run_returns_at_once_with_the_trained_weights(tmp_path):
    trained = make_model()
    first = fit(trained, tiny_cfg(steps=20), tmp_path, make_data(), progress=False)
    before = (tmp_path / "metrics.jsonl").read_bytes(), (tmp_path / "checkpoint.pt").read_bytes()
    fresh = make_model(channels=4)
    with torch.no_grad():
        fresh.w_out.weight.add_(1.0)
    again = fit(fresh, tiny_cfg(steps=20), tmp_path, make_data(), progress=False)
    assert fresh.calls == 0 and again["resumed"]
    assert again["stages"] == first["stages"]
    assert_same_weights(fresh.state_dict(), trained.state_dict())
    assert ((tmp_path / "metrics.jsonl").read_bytes(), (tmp_path / "checkpoint.pt").read_bytes()) == before


def test_load_model_and_config_from_a_checkpoint(tmp_path, monkeypatch):
    import nfwm.models

    trained = make_model(channels=3)
    cfg = tiny_cfg(steps=10)
    fit(trained, cfg, tmp_path, make_data(), progress=False)
    built = []
    monkeypatch.setattr(
        nfwm.models,
        "build_model",
        lambda name, frame_shape, motor_dim, **kw: built.append((name, frame_shape, motor_dim)) or TinyField(**kw),
        raising=False,
    )
    loaded = checkpoint.load_model(tmp_path)
    assert built == [("tiny", (1, 12, 12), 0)] and not loaded.training
    assert_same_weights(loaded.state_dict(), trained.state_dict())
    assert checkpoint.load_config(tmp_path / "checkpoint.pt") == cfg


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(tmp_path):
    model = make_model()
    model.nan_at, model.snapshot_path = 25, tmp_path / "checkpoint.pt"
    with pytest.raises(NfwmError) as err:
        fit(model, tiny_cfg(steps=40, checkpoint_every=10), tmp_path, make_data(), progress=False)
    msg = str(err.value)
    assert "stage 'field' step 25" in msg and "kept" in msg and "train.lr" in msg and "\n" not in msg
    assert (tmp_path / "checkpoint.pt").read_bytes() == model.snapshot
    assert checkpoint.read(tmp_path / "checkpoint.pt")["step"] == 20
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL


@pytest.mark.parametrize("signum, code", [(signal.SIGINT, 130), (signal.SIGUSR2, 143)])
def test_signal_checkpoints_the_current_step_and_resumes_exactly(tmp_path_factory, ref_default, signum, code):
    ref_weights, ref_lines = ref_default
    run = tmp_path_factory.mktemp("signalled")
    before = signal.getsignal(signum)
    model = make_model()
    model.signal_at, model.signal_number = 23, signum
    with pytest.raises(TrainingInterrupted) as err:
        fit(model, tiny_cfg(), run, make_data(), progress=False)
    assert err.value.exit_code == code and err.value.step == 23
    assert signal.getsignal(signum) == before
    saved = checkpoint.read(run / "checkpoint.pt")
    assert saved["step"] == 23 and not saved["complete"]
    resumed = make_model()
    out = fit(resumed, tiny_cfg(), run, make_data(), progress=False)
    assert out["resumed"] and resumed.calls == 40 - 23
    assert_same_weights(resumed.state_dict(), ref_weights)
    assert metric_lines(run) == ref_lines


def test_stop_at_step_checkpoints_there_and_a_later_fit_goes_on_exactly(tmp_path, ref_default):
    ref_weights, ref_lines = ref_default
    model = make_model()
    out = fit(model, tiny_cfg(), tmp_path, make_data(), progress=False, stop_at_step=23)
    assert not out["complete"] and model.calls == 23
    saved = checkpoint.read(tmp_path / "checkpoint.pt")
    assert saved["step"] == 23 and not saved["complete"]
    # A checkpoint at or past the step returns at once, its weights loaded.
    again = make_model()
    assert not fit(again, tiny_cfg(), tmp_path, make_data(), progress=False, stop_at_step=20)["complete"]
    assert again.calls == 0 and torch.equal(again.lateral.weight, model.lateral.weight)
    resumed = make_model()
    out = fit(resumed, tiny_cfg(), tmp_path, make_data(), progress=False)
    assert out["complete"] and resumed.calls == 40 - 23
    assert_same_weights(resumed.state_dict(), ref_weights)
    assert metric_lines(tmp_path) == ref_lines
    with pytest.raises(NfwmError, match="stop_at_step must be an integer >= 1"):
        fit(make_model(), tiny_cfg(), tmp_path / "other", make_data(), progress=False, stop_at_step=0)


def lateral_size(model) -> float:
    """A plateau measure that is a function of the weights alone (so a resumed run measures the same)."""
    return -float(model.lateral.weight.detach().pow(2).sum())


def test_a_plateau_stops_the_stage_at_the_weights_a_full_run_has_there(tmp_path, ref_default):
    ref_weights, ref_lines = ref_default
    # No rise of 1e9 ever: the first measurement (step 10) cannot stop, the second (step 20) does.
    cfg = tiny_cfg(plateau_every=10, plateau_min_gain=1e9)
    model = make_model()
    out = fit(model, cfg, tmp_path / "stopped", make_data(), progress=False, plateau_fn=lateral_size)
    stage = out["stages"]["field"]
    assert out["complete"] and model.calls == 20 and stage["steps"] == 20 and stage["stopped_at"] == 20
    assert [(c["step"], c["stop"]) for c in stage["plateau"]] == [(10, False), (20, True)]
    assert stage["plateau"][0]["gain"] is None
    assert stage["plateau"][1]["gain"] == stage["plateau"][1]["value"] - stage["plateau"][0]["value"]
    assert checkpoint.read(tmp_path / "stopped" / "checkpoint.pt")["complete"]
    # The lr schedule is that of all 40 steps: the weights a full run has at step 20, bit for bit.
    prefix = make_model()
    fit(prefix, tiny_cfg(), tmp_path / "prefix", make_data(), progress=False, stop_at_step=20)
    assert_same_weights(model.state_dict(), prefix.state_dict())
    assert metric_lines(tmp_path / "stopped") == [line for line in ref_lines if line[1] <= 20]
    assert stage["plateau"][1]["value"] == lateral_size(model)
    lines = read_jsonl(tmp_path / "stopped" / "metrics.jsonl")
    assert [r["plateau"]["step"] for r in lines if "plateau" in r] == [10, 20]
    # Finished: a later fit returns at once with those weights.
    again = make_model()
    assert fit(again, cfg, tmp_path / "stopped", make_data(), progress=False, plateau_fn=lateral_size)["complete"]
    assert again.calls == 0 and torch.equal(again.lateral.weight, model.lateral.weight)
    # Measuring never touches the training: a rule that never stops trains the full run's weights.
    never = make_model()
    cfg = tiny_cfg(plateau_every=10, plateau_min_gain=-1e9)
    out = fit(never, cfg, tmp_path / "never", make_data(), progress=False, plateau_fn=lateral_size)
    assert out["stages"]["field"]["stopped_at"] is None and len(out["stages"]["field"]["plateau"]) == 3
    assert_same_weights(never.state_dict(), ref_weights)
    assert metric_lines(tmp_path / "never") == ref_lines


def test_a_run_killed_between_plateau_measurements_resumes_to_the_same_stop(tmp_path):
    cfg = tiny_cfg(plateau_every=10, plateau_min_gain=1e9, checkpoint_every=5)
    whole = make_model()
    out = fit(whole, cfg, tmp_path / "whole", make_data(), progress=False, plateau_fn=lateral_size)
    killed = make_model()
    fit(killed, cfg, tmp_path / "killed", make_data(), progress=False, plateau_fn=lateral_size, stop_at_step=15)
    resumed = make_model()
    again = fit(resumed, cfg, tmp_path / "killed", make_data(), progress=False, plateau_fn=lateral_size)
    assert resumed.calls == 5 and again["stages"]["field"]["plateau"] == out["stages"]["field"]["plateau"]
    assert_same_weights(resumed.state_dict(), whole.state_dict())
    assert metric_lines(tmp_path / "killed") == metric_lines(tmp_path / "whole")


def test_a_plateau_stop_without_a_measure_or_with_a_nan_one_is_a_one_line_error(tmp_path):
    cfg = tiny_cfg(plateau_every=10)
    with pytest.raises(NfwmError, match="train.plateau_every=10 needs a validation measure") as err:
        fit(make_model(), cfg, tmp_path / "none", make_data(), progress=False)
    assert "\n" not in str(err.value) and not (tmp_path / "none").exists()
    with pytest.raises(NfwmError, match="plateau measure .* returned nan"):
        fit(make_model(), cfg, tmp_path / "nan", make_data(), progress=False, plateau_fn=lambda m: float("nan"))
    with pytest.raises(NfwmError, match="train.plateau_every=-1 is out of range"):
        tiny_cfg(plateau_every=-1)


def test_the_plateau_settings_are_hashed_only_where_the_stop_is_on():
    assert config_hash(tiny_cfg(plateau_min_gain=0.5)) == config_hash(tiny_cfg())
    assert config_hash(tiny_cfg(plateau_every=10)) != config_hash(tiny_cfg())
    assert config_hash(tiny_cfg(plateau_every=10, plateau_min_gain=0.5)) != config_hash(tiny_cfg(plateau_every=10))


def test_resume_truncates_metrics_logged_after_the_checkpoint(tmp_path, ref_default):
    _, ref_lines = ref_default
    model = make_model()
    model.signal_at, model.signal_number = 12, signal.SIGUSR2
    with pytest.raises(TrainingInterrupted):
        fit(model, tiny_cfg(), tmp_path, make_data(), progress=False)
    # What a process killed after step 17 leaves: lines past the checkpoint (step 12) and a torn one.
    with open(tmp_path / "metrics.jsonl", "a") as f:
        f.write('{"stage": "field", "stage_index": 0, "step": 15, "loss": -1.0}\n{"stage": "fi')
    fit(make_model(), tiny_cfg(), tmp_path, make_data(), progress=False)
    assert metric_lines(tmp_path) == ref_lines


def test_resume_ignores_execution_settings(tmp_path_factory, ref_default):
    ref_weights, _ = ref_default
    run = tmp_path_factory.mktemp("cadence")
    model = make_model()
    model.signal_at, model.signal_number = 12, signal.SIGUSR2
    with pytest.raises(TrainingInterrupted):
        fit(model, tiny_cfg(), run, make_data(), progress=False)
    resumed = make_model()
    fit(resumed, tiny_cfg(log_every=7, checkpoint_every=0, eval_every=3), run, make_data(), progress=False)
    assert_same_weights(resumed.state_dict(), ref_weights)


# ---------------------------------------------------------------------------
# Precision: bfloat16 autocast of the training step.


def test_auto_precision_takes_bfloat16_only_on_a_cpu_with_amx(monkeypatch):
    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    monkeypatch.setattr(precision, "cpu_has_amx", lambda: True)
    assert resolve_precision("auto", cpu) == "bfloat16" and resolve_precision("auto", cuda) == "float32"
    monkeypatch.setattr(precision, "cpu_has_amx", lambda: False)
    assert resolve_precision("auto", cpu) == "float32"
    assert [resolve_precision(p, d) for p in ("float32", "bfloat16") for d in (cpu, cuda)] == [
        "float32",
        "float32",
        "bfloat16",
        "bfloat16",
    ]
    with pytest.raises(NfwmError, match="train.precision='half' is invalid"):
        resolve_precision("half", cpu)
    # float32 hashes as a config from before the key existed, so those checkpoints still resume.
    plain = tiny_cfg()
    assert plain.train.precision == "float32"
    assert config_hash(tiny_cfg(precision="bfloat16")) != config_hash(plain) != config_hash(tiny_cfg(precision="auto"))


@pytest.mark.parametrize(
    "isa, amx", [(None, True), ("AVX512_CORE_AMX", True), ("ALL", True), ("AVX512_CORE_BF16", False), ("avx2", False)]
)
def test_onednn_capped_below_amx_counts_as_no_amx(monkeypatch, isa, amx):
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: True)  # what cpuinfo says
    if isa is None:
        monkeypatch.delenv("ONEDNN_MAX_CPU_ISA", raising=False)
    else:
        monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", isa)
    assert training.cpu_has_amx() is amx
    assert resolve_precision("auto", torch.device("cpu")) == ("bfloat16" if amx else "float32")


def test_bfloat16_training_keeps_float32_weights_and_records_its_precision(tmp_path, ref_default):
    _, ref_lines = ref_default
    model = make_model()
    out = fit(model, tiny_cfg(precision="bfloat16"), tmp_path, make_data(), progress=False)
    assert out["precision"] == "bfloat16"
    assert checkpoint.read(tmp_path / "checkpoint.pt")["summary"]["precision"] == "bfloat16"
    assert all(p.dtype == torch.float32 for p in model.parameters())
    lines = metric_lines(tmp_path)
    assert [line[:3] for line in lines] == [line[:3] for line in ref_lines]
    losses, ref = torch.tensor([line[3] for line in lines]), torch.tensor([line[3] for line in ref_lines])
    assert torch.isfinite(losses).all() and not torch.equal(losses, ref)  # it did run in bfloat16
    # The first logged losses (same weights, same batches, up to 5 steps apart) agree to bfloat16's rounding.
    torch.testing.assert_close(losses[0], ref[0], rtol=2e-2, atol=0)
    assert fit(make_model(), tiny_cfg(), tmp_path / "fp32", make_data(), progress=False)["precision"] == "float32"


def test_a_resumed_run_keeps_the_precision_it_began_with(tmp_path_factory, monkeypatch):
    monkeypatch.setattr(precision, "cpu_has_amx", lambda: True)
    ref_dir = tmp_path_factory.mktemp("bf16_reference")
    reference_model = make_model()
    fit(reference_model, tiny_cfg(precision="bfloat16"), ref_dir, make_data(), progress=False)

    run = tmp_path_factory.mktemp("bf16_resumed")
    model = make_model()
    model.signal_at, model.signal_number = 12, signal.SIGUSR2
    with pytest.raises(TrainingInterrupted):
        fit(model, tiny_cfg(precision="auto"), run, make_data(), progress=False)  # auto: bfloat16 here
    monkeypatch.setattr(precision, "cpu_has_amx", lambda: False)  # resumed where auto would mean float32
    resumed = make_model()
    with pytest.warns(UserWarning, match="began in bfloat16, which this CPU has no AMX for"):
        out = fit(resumed, tiny_cfg(precision="auto"), run, make_data(), progress=False)
    assert out["precision"] == "bfloat16"
    assert_same_weights(resumed.state_dict(), reference_model.state_dict())  # bit for bit


# ---------------------------------------------------------------------------
# Refused checkpoints: each is left exactly as it was.


@pytest.fixture()
def partial_run(tmp_path):
    model = make_model()
    model.signal_at, model.signal_number = 15, signal.SIGUSR2
    with pytest.raises(TrainingInterrupted):
        fit(model, tiny_cfg(), tmp_path, make_data(), progress=False)
    return tmp_path


def _damage_flip(data: bytes) -> bytes:
    i = len(data) - 50
    return data[:i] + bytes([data[i] ^ 0xFF]) + data[i + 1 :]


@pytest.mark.parametrize(
    "damage, match",
    [
        (lambda d: b"not a checkpoint at all", "corrupt"),
        (lambda d: d[: len(d) // 2], "corrupt"),
        (_damage_flip, "sha256"),
        (lambda d: d.replace(b"NFWM-CHECKPOINT 1\n", b"NFWM-CHECKPOINT 99\n", 1), "format version 99"),
    ],
)
def test_corrupt_or_other_version_checkpoint_is_refused(partial_run, damage, match):
    path = partial_run / "checkpoint.pt"
    path.write_bytes(damage(path.read_bytes()))
    files = {p.name: p.read_bytes() for p in partial_run.iterdir() if p.is_file()}
    model = make_model()
    with pytest.raises(NfwmError, match=match) as err:
        fit(model, tiny_cfg(), partial_run, make_data(), progress=False)
    assert str(path) in str(err.value) and "delete it" in str(err.value)
    assert model.calls == 0
    assert {p.name: p.read_bytes() for p in partial_run.iterdir() if p.is_file()} == files


@pytest.mark.parametrize(
    "model_fn, cfg_fn, match",
    [
        (lambda: make_model(channels=5), tiny_cfg, "model 'tiny'"),
        (TwoStage, tiny_cfg, "model 'tiny'"),
        (make_model, lambda: tiny_cfg(lr=3e-3), r"another config \(differs in: train.lr\)"),
        (make_model, lambda: tiny_cfg(seed=2), r"differs in: seed"),
    ],
)
def test_checkpoint_of_another_model_or_config_is_refused(partial_run, model_fn, cfg_fn, match):
    files = {p.name: p.read_bytes() for p in partial_run.iterdir() if p.is_file()}
    with pytest.raises(NfwmError, match=match):
        fit(model_fn(), cfg_fn(), partial_run, make_data(), progress=False)
    assert {p.name: p.read_bytes() for p in partial_run.iterdir() if p.is_file()} == files


# ---------------------------------------------------------------------------
# Killed processes.

CHILD = textwrap.dedent("""
    import sys
    import torch
    sys.path.insert(0, {tests!r})
    from test_training import make_model, make_data, tiny_cfg
    from nfwm.training import fit, TrainingInterrupted
    torch.set_num_threads(1)
    model = make_model()
    model.sleep_s = {sleep!r}
    try:
        fit(model, tiny_cfg(**{train!r}), {run!r}, make_data(), progress=False)
    except TrainingInterrupted as exc:
        sys.exit(exc.exit_code)
""")
SLOW_RUN = {"steps": 100, "checkpoint_every": 25, "log_every": 5}


def start_child(run: Path, sleep: float) -> subprocess.Popen:
    code = CHILD.format(tests=str(TESTS), sleep=sleep, train=SLOW_RUN, run=str(run))
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def wait_for(predicate, proc: subprocess.Popen, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if proc.poll() is not None:
            raise AssertionError(f"child exited early ({proc.returncode}): {proc.stderr.read().decode()[-2000:]}")
        if time.monotonic() > deadline:
            proc.kill()
            raise AssertionError("child made no progress")
        time.sleep(0.005)


def last_step(run: Path) -> int:
    lines = read_jsonl(run / "metrics.jsonl")
    return lines[-1]["step"] if lines else 0


def test_resume_after_sigkill_is_bit_identical(tmp_path_factory, ref_slow):
    ref_weights, ref_lines = ref_slow
    run = tmp_path_factory.mktemp("killed")
    proc = start_child(run, sleep=0.02)
    # Past the first checkpoint (step 25) and a few logged steps beyond it.
    wait_for(lambda: (run / "checkpoint.pt").exists() and last_step(run) >= 35, proc)
    proc.send_signal(signal.SIGKILL)
    assert proc.wait(timeout=30) == -signal.SIGKILL
    saved = checkpoint.read(run / "checkpoint.pt")
    assert not saved["complete"] and 25 <= saved["step"] < 100
    resumed = make_model()
    out = fit(resumed, tiny_cfg(**SLOW_RUN), run, make_data(), progress=False)
    assert out["resumed"] and resumed.calls == 100 - saved["step"]
    assert_same_weights(resumed.state_dict(), ref_weights)
    assert metric_lines(run) == ref_lines  # no duplicated steps after the truncation, same losses


def test_sigterm_checkpoints_and_exits_with_the_requeue_status(tmp_path_factory, ref_slow):
    ref_weights, _ = ref_slow
    run = tmp_path_factory.mktemp("terminated")
    proc = start_child(run, sleep=0.02)
    wait_for(lambda: last_step(run) >= 30, proc)
    seen = last_step(run)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=30) == 143
    saved = checkpoint.read(run / "checkpoint.pt")
    assert not saved["complete"] and seen <= saved["step"] < 100
    assert read_jsonl(run / "metrics.jsonl")[-1]["step"] <= saved["step"]
    resumed = make_model()
    fit(resumed, tiny_cfg(**SLOW_RUN), run, make_data(), progress=False)
    assert_same_weights(resumed.state_dict(), ref_weights)
