"""K seeds trained as one batched model (nfwm.batched) end where K `fit` runs end.

The tiny run (16 x 16 ballistic, 4 channels, 10 frames, 8 steps, batch 4) keeps every
part of fit's recipe active: warmup, the cosine lr, the blind-horizon curriculum (2 -> 7
blind steps) and gradient clipping (the field's grad_clip = 0.02: at most steps a seed's
gradient norm is above it and is clipped by its own norm, at some below it and is not,
so a clip shared across seeds, or none, would show).

Tolerance: rtol 1e-4 / atol 1e-6 on parameters, losses and gradient norms. The
batched path is not bit-identical to fit: its convolutions run as grouped convolutions
(vmap's batching rule lowers to the same) and its loss mean reduces in another order,
so the two differ at float32 rounding (measured: at most ~2e-8 absolute on parameters
of magnitude ~1, ~2e-7 relative on losses, ~1e-6 relative on gradient norms after 8
steps). The tolerance sits well above that and well below any real difference: a wrong
seed's data, a skipped clip or a shared clip moves parameters by ~lr = 3e-3.
"""

from __future__ import annotations

import os
import signal
from types import SimpleNamespace

import pytest
import torch

from nfwm import checkpoint
from nfwm.batched import BATCH_CHECKPOINT, IMPLS, _BlindLoss, _grouped_losses, _vmap_losses, fit_seeds
from nfwm.config import resolve
from nfwm.data import generate
from nfwm.io import NfwmError, read_jsonl
from nfwm.models import build_model
from nfwm.training import TrainingInterrupted, fit
from nfwm.worlds import make_world

SEEDS = (0, 1, 2)
RTOL, ATOL = 1e-4, 1e-6
OVERRIDES = [
    "data.n_train=12", "data.seq_len=10", "data.world={height=16, width=16, episode_steps=10}",
    "train.steps=8", "train.batch_size=4", "train.warmup_steps=2",
    "train.horizon_start=2", "train.horizon_ramp_steps=5",
    "train.log_every=1", "train.checkpoint_every=0", "train.eval_every=0", "train.device=cpu",
    "model.kwargs.channels=4",
    # Equal to float tolerance is a float32 statement: in bfloat16 the grouped and the per-seed
    # convolutions round differently (the quick preset's "auto" takes bfloat16 on AMX CPUs).
    "train.precision=float32",
]


def tiny_runs(seeds=SEEDS, overrides=()):
    """Configs, training sets and fresh models of a tiny quick-preset field, one per seed."""
    cfgs = [resolve("quick", "prediction", "ballistic", "neural_field", s, OVERRIDES + list(overrides)) for s in seeds]
    world = make_world("ballistic", **cfgs[0].data.world)
    datas = [generate(world, cfgs[0].data.n_train, cfgs[0].data.seq_len, s) for s in seeds]
    return cfgs, datas, [fresh_model(c, world) for c in cfgs]


def fresh_model(cfg, world):
    torch.manual_seed(cfg.seed)  # as experiments.prediction.run initialises a run
    return build_model("neural_field", world.frame_shape, world.action_dim, **cfg.model.kwargs)


@pytest.fixture(scope="module")
def alone(tmp_path_factory):
    """Each seed trained by itself with fit: (trained models, metrics.jsonl lines per seed)."""
    cfgs, datas, models = tiny_runs()
    curves = []
    for cfg, data, model in zip(cfgs, datas, models):
        run_dir = tmp_path_factory.mktemp(f"seed{cfg.seed}")
        fit(model, cfg, run_dir, data, progress=False)
        curves.append(read_jsonl(run_dir / "metrics.jsonl"))
    return models, curves


@pytest.mark.parametrize("impl", IMPLS)
def test_fit_seeds_in_bfloat16_trains_every_seed_and_records_its_precision(alone, impl):
    _, solo_curves = alone
    cfgs, datas, models = tiny_runs(overrides=["train.precision=bfloat16"])
    results = fit_seeds(cfgs, models, datas, impl=impl, progress=False)
    for k, seed in enumerate(SEEDS):
        assert results[k]["precision"] == "bfloat16" and results[k]["complete"]
        losses = torch.tensor([r["loss"] for r in results[k]["history"]])
        solo = torch.tensor([r["loss"] for r in solo_curves[k]])  # float32, the same seed alone
        assert torch.isfinite(losses).all() and not torch.equal(losses, solo)
        torch.testing.assert_close(losses[0], solo[0], rtol=2e-2, atol=0)  # the same weights and batch
        assert all(p.dtype == torch.float32 for p in models[k].parameters())


@pytest.mark.parametrize("impl", IMPLS)
def test_fit_seeds_matches_fit_per_seed(alone, impl):
    solo_models, solo_curves = alone
    cfgs, datas, models = tiny_runs()
    results = fit_seeds(cfgs, models, datas, impl=impl, progress=False)

    for k, seed in enumerate(SEEDS):
        assert results[k]["seed"] == seed and results[k]["complete"]
        # The curriculum and the clipping were active, and the curves line up step by step.
        curve, solo = results[k]["history"], solo_curves[k]
        assert [r["horizon"] for r in curve] == [r["horizon"] for r in solo] == [2, 3, 4, 5, 6, 7, 7, 7]
        assert [r["step"] for r in curve] == [r["step"] for r in solo]
        assert [r["lr"] for r in curve] == [r["lr"] for r in solo]
        for key in ("loss", "grad_norm", "blind_mse"):
            torch.testing.assert_close(torch.tensor([r[key] for r in curve]), torch.tensor([r[key] for r in solo]),
                                       rtol=RTOL, atol=ATOL, msg=lambda m: f"seed {seed} {key}: {m}")
        # Every parameter of every seed, written back into its model.
        solo_params = dict(solo_models[k].named_parameters())
        for name, p in models[k].named_parameters():
            torch.testing.assert_close(p.detach(), solo_params[name].detach(), rtol=RTOL, atol=ATOL,
                                       msg=lambda m: f"seed {seed} {name}: {m}")
    clip = cfgs[0].train.grad_clip
    norms = [r["grad_norm"] for curve in solo_curves for r in curve]
    assert sum(n > clip for n in norms) > len(norms) // 2 and any(n < clip for n in norms)
    # Seeds really differ (their own data, order and init): a mix-up could not pass the above.
    assert not torch.allclose(models[0].lateral.weight, models[1].lateral.weight, rtol=RTOL, atol=ATOL)


def test_batched_losses_equal_each_models_own_loss_with_motors():
    """Both batched losses against stage_loss, on a motor-gated field (the arm's gating path)."""
    K, B, T, M, n_obs = 3, 2, 6, 2, 3
    models = []
    for seed in range(K):
        torch.manual_seed(seed)
        models.append(build_model("neural_field", (1, 12, 12), M, channels=4))
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(K, B, T, 1, 12, 12, generator=gen)  # (K, B, T, 1, H, W)
    m = torch.rand(K, B, T, M, generator=gen)  # (K, B, T, M)
    params, _ = torch.func.stack_module_state(models)
    expected = torch.stack([model.stage_loss("field", x[k], m[k], n_obs)[0] for k, model in enumerate(models)])
    base = _BlindLoss(build_model("neural_field", (1, 12, 12), M, channels=4).to("meta"), n_obs)
    torch.testing.assert_close(_vmap_losses(base, params, x, m), expected, rtol=RTOL, atol=ATOL)
    torch.testing.assert_close(_grouped_losses(models[0], params, x, m, n_obs), expected, rtol=RTOL, atol=ATOL)


@pytest.mark.parametrize("impl", IMPLS)
def test_nan_in_one_seed_raises_naming_it(impl):
    cfgs, datas, models = tiny_runs(overrides=["train.steps=2"])
    before = [p.detach().clone() for p in models[1].parameters()]
    bad = SimpleNamespace(frames=datas[1].frames.clone(), motors=None)
    bad.frames[:, 0] = float("nan")  # every sequence: the first batch of seed 1 sees it
    datas[1] = bad
    message = r"diverged at stage 'field' step 1: seed 1 \(cfgs\[1\]\): the loss is nan;"
    with pytest.raises(NfwmError, match=message) as exc:
        fit_seeds(cfgs, models, datas, impl=impl, progress=False)
    assert "seed 0" not in str(exc.value) and "seed 2" not in str(exc.value)
    assert all(torch.equal(a, b) for a, b in zip(before, models[1].parameters()))  # nothing written back


def test_configs_must_differ_only_in_seed():
    cfgs, datas, models = tiny_runs(seeds=(0, 1))
    other = resolve("quick", "prediction", "ballistic", "neural_field", 1, OVERRIDES + ["train.lr=1e-4"])
    with pytest.raises(NfwmError, match=r"differ only in their seed: seed 1 differs from seed 0 in train"):
        fit_seeds([cfgs[0], other], models, datas, progress=False)
    with pytest.raises(NfwmError, match="one config, model and train_data per seed"):
        fit_seeds(cfgs, models[:1], datas, progress=False)


# ---------------------------------------------------------------------------
# On disk: run directories as fit writes them, a batched checkpoint, exact resume.

def _signal_at(step: int, signum: int):
    """An eval_fn that sends `signum` to this process at the given step's evaluation."""
    calls = {"n": 0}

    def eval_fn(model):
        calls["n"] += 1
        if calls["n"] == step:
            os.kill(os.getpid(), signum)
        return {"probe": float(model.readout.bias.detach())}

    return eval_fn


def _lines(run_dir):
    drop = ("wall_s", "batch_wall_s", "time")
    return [{k: v for k, v in r.items() if k not in drop} for r in read_jsonl(run_dir / "metrics.jsonl")]


@pytest.fixture(scope="module")
def batched_on_disk(tmp_path_factory):
    """An uninterrupted batched run with run directories: (root, trained models, results)."""
    root = tmp_path_factory.mktemp("batched")
    cfgs, datas, models = tiny_runs(overrides=["train.eval_every=1", "train.checkpoint_every=3"])
    results = fit_seeds(cfgs, models, datas, run_dirs=[root / f"seed{s}" for s in SEEDS], batch_dir=root / "batch",
                        eval_fns=[lambda m: {"probe": float(m.readout.bias.detach())}] * len(SEEDS), progress=False)
    return root, models, results


def test_fit_seeds_writes_each_seed_as_a_finished_fit_run(batched_on_disk, alone):
    root, models, results = batched_on_disk
    solo_models, _ = alone
    for k, seed in enumerate(SEEDS):
        run_dir = root / f"seed{seed}"
        lines = read_jsonl(run_dir / "metrics.jsonl")
        assert [r["step"] for r in lines] == list(range(1, 9)) and all("probe" in r["eval"] for r in lines)
        assert lines == results[k]["history"] and lines[-1]["seeds_in_batch"] == len(SEEDS)
        assert lines[-1]["wall_s"] == pytest.approx(lines[-1]["batch_wall_s"] / len(SEEDS), abs=1e-3)
        saved = checkpoint.read(run_dir / "checkpoint.pt")
        assert saved["complete"] and saved["step"] == 8 and saved["config"]["seed"] == seed
        # fit sees a finished run of the same config, and load_model gives the trained field.
        cfgs, datas, _ = tiny_runs(overrides=["train.eval_every=1", "train.checkpoint_every=3"])
        again = fresh_model(cfgs[k], make_world("ballistic", **cfgs[k].data.world))
        out = fit(again, cfgs[k], run_dir, datas[k], progress=False)
        assert out["resumed"] and out["complete"]
        loaded = checkpoint.load_model(run_dir)
        for name, p in loaded.named_parameters():
            assert torch.equal(p, dict(models[k].named_parameters())[name].detach())
            torch.testing.assert_close(p, dict(solo_models[k].named_parameters())[name].detach(), rtol=RTOL, atol=ATOL)
    assert checkpoint.read(root / "batch" / BATCH_CHECKPOINT)["complete"]


@pytest.mark.parametrize("signum, code", [(signal.SIGUSR2, 143), (signal.SIGINT, 130)])
def test_fit_seeds_signal_checkpoints_and_resumes_bit_identically(batched_on_disk, tmp_path, signum, code):
    root, ref_models, _ = batched_on_disk
    overrides = ["train.eval_every=1", "train.checkpoint_every=3"]
    dirs, batch = [tmp_path / f"seed{s}" for s in SEEDS], tmp_path / "batch"
    cfgs, datas, models = tiny_runs(overrides=overrides)
    evals = [_signal_at(5, signum)] + [lambda m: {"probe": float(m.readout.bias.detach())}] * (len(SEEDS) - 1)
    before = signal.getsignal(signum)
    with pytest.raises(TrainingInterrupted) as err:
        fit_seeds(cfgs, models, datas, run_dirs=dirs, batch_dir=batch, eval_fns=evals, progress=False)
    assert err.value.exit_code == code and err.value.step == 5 and signal.getsignal(signum) == before
    assert checkpoint.read(batch / BATCH_CHECKPOINT)["step"] == 5
    assert not (dirs[0] / "checkpoint.pt").exists()  # a seed's fit checkpoint appears when the batch is done
    # What a kill after step 6 leaves behind: lines past the checkpoint, one of them torn.
    with open(dirs[1] / "metrics.jsonl", "a") as f:
        f.write('{"stage": "field", "stage_index": 0, "step": 6, "loss": -1.0}\n{"stage": "fi')
    cfgs, datas, models = tiny_runs(overrides=overrides)
    results = fit_seeds(cfgs, models, datas, run_dirs=dirs, batch_dir=batch,
                        eval_fns=[lambda m: {"probe": float(m.readout.bias.detach())}] * len(SEEDS), progress=False)
    assert all(r["resumed"] for r in results)
    for k, seed in enumerate(SEEDS):
        for (name, p), q in zip(models[k].named_parameters(), ref_models[k].parameters()):
            assert torch.equal(p, q), f"seed {seed} {name} differs after the resume"
        assert _lines(dirs[k]) == _lines(root / f"seed{seed}")


def test_fit_seeds_refuses_a_batch_checkpoint_of_other_seeds_or_config(batched_on_disk, tmp_path):
    root, _, _ = batched_on_disk
    overrides = ["train.eval_every=1", "train.checkpoint_every=3"]
    batch = tmp_path / "batch"
    batch.mkdir()
    (batch / BATCH_CHECKPOINT).write_bytes((root / "batch" / BATCH_CHECKPOINT).read_bytes())
    cfgs, datas, models = tiny_runs(seeds=(0, 1), overrides=overrides)
    with pytest.raises(NfwmError, match=r"trains seeds \[0, 1, 2\], not \[0, 1\]"):
        fit_seeds(cfgs, models, datas, run_dirs=[tmp_path / "a", tmp_path / "b"], batch_dir=batch, progress=False)
    cfgs, datas, models = tiny_runs(overrides=overrides + ["train.lr=1e-4"])
    with pytest.raises(NfwmError, match=r"another config \(differs in: train.lr\)"):
        fit_seeds(cfgs, models, datas, run_dirs=[tmp_path / str(s) for s in SEEDS], batch_dir=batch, progress=False)
    cfgs, datas, models = tiny_runs(overrides=overrides)
    with pytest.raises(NfwmError, match="impl='vmap', not 'grouped'"):
        fit_seeds(cfgs, models, datas, run_dirs=[tmp_path / str(s) for s in SEEDS], batch_dir=batch,
                  impl="grouped", progress=False)
    with pytest.raises(NfwmError, match="run_dirs and batch_dir together"):
        fit_seeds(cfgs, models, datas, run_dirs=[tmp_path / str(s) for s in SEEDS], progress=False)
