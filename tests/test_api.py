"""The public Python API: nfwm.from_pretrained, nfwm.load_run, weights-only checkpoints, and every
Python block of docs/api.md and the README's first one, run as written."""

from __future__ import annotations

import hashlib
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import nfwm
from catching_tiny import tiny_config
from nfwm import checkpoint
from nfwm.animate import PRETRAINED, pretrained_path
from nfwm.config import resolve
from nfwm.data import dataset
from nfwm.experiments import catching, run_experiment
from nfwm.io import NfwmError
from nfwm.models import build_model
from nfwm.models.catch_predictor import CatchPredictor
from nfwm.models.policy import Policy
from nfwm.training import fit
from nfwm.worlds import make_world

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "train.steps=4",
    "train.warmup_steps=0",
    "train.horizon_ramp_steps=0",
    "train.batch_size=4",
    "train.checkpoint_every=2",
    "data.n_train=8",
    "data.n_test=4",
    "data.seq_len=10",
]
# sha256 of the model_state of the shipped checkpoints as they were trained (before their
# optimiser, sampler and RNG state were stripped): the weights must stay bit for bit these.
SHIPPED_WEIGHTS = {
    "ballistic": "e113999c03bb82d9e69c6c4849fb1eb8a2c448650717a231fc6da1288384b01b",
    "arm": "2bee8d33d500adf315a7898fb6e1c8f4f0340dca4993c2298c280ba034eae154",
}


@pytest.fixture(autouse=True)
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("NFWM_CACHE", str(tmp_path / "cache"))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A finished tiny prediction run, an unfinished one, and finished tiny catching runs."""
    root = tmp_path_factory.mktemp("api_runs")
    mp = pytest.MonkeyPatch()
    mp.setenv("NFWM_CACHE", str(root / "cache"))
    try:
        out = {
            "prediction": run_experiment(
                resolve("quick", "prediction", "ballistic", "neural_field", 0, TINY), root, progress=False
            )
        }
        for model in ("neural_field", "physics"):
            out[f"catching_{model}"] = root / model
            catching.run(tiny_config(model), root / model, progress=False)
    finally:
        mp.undo()
    unfinished = root / "unfinished"
    shutil.copytree(out["prediction"], unfinished)
    (unfinished / "metrics.json").unlink()
    out["unfinished"] = unfinished
    return out


def one_line_error(fn, *args, **kwargs) -> str:
    with pytest.raises(NfwmError) as err:
        fn(*args, **kwargs)
    msg = str(err.value)
    assert "\n" not in msg, msg
    return msg


def weights_digest(state: dict) -> str:
    h = hashlib.sha256()
    for k in sorted(state):
        v = state[k]
        h.update(k.encode())
        h.update(str(v.dtype).encode())
        h.update(str(tuple(v.shape)).encode())
        h.update(v.contiguous().numpy().tobytes())
    return h.hexdigest()


def sequences(cfg, n=2, steps=12):
    """Frames and motors of n sequences of the world a config trained on."""
    _, r = dataset(cfg.world, n, steps, 0, cfg.data.world)
    return r.frames, r.motors


def same_rollouts(a, b, cfg) -> bool:
    frames, motors = sequences(cfg)
    with torch.no_grad():
        return torch.equal(a.rollout(frames, motors, 3), b.rollout(frames, motors, 3))


# ---- import nfwm stays light ----------------------------------------------------------------------


def test_import_nfwm_is_light_and_exposes_the_api():
    code = "import sys, nfwm; assert 'torch' not in sys.modules, 'torch'; print(sorted(nfwm.__all__))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "from_pretrained" in out and "load_run" in out
    assert callable(nfwm.from_pretrained) and callable(nfwm.load_run)
    assert {"from_pretrained", "load_run"} <= set(dir(nfwm))
    with pytest.raises(AttributeError):
        nfwm.no_such_name  # noqa: B018
    assert (ROOT / "src" / "nfwm" / "py.typed").is_file()


# ---- from_pretrained ------------------------------------------------------------------------------


@pytest.mark.parametrize("name", PRETRAINED)
def test_from_pretrained_a_shipped_name(name):
    model = nfwm.from_pretrained(name)
    assert not model.training
    cfg = checkpoint.load_config(pretrained_path(name))
    world = make_world(cfg.world, **cfg.data.world)
    assert model.frame_shape == world.frame_shape and model.motor_dim == world.action_dim
    frames, motors = sequences(cfg)
    with torch.no_grad():
        assert model.rollout(frames, motors, 3).shape == (2, 11, *world.frame_shape)


def test_from_pretrained_a_run_directory_and_a_checkpoint_file(runs):
    run = runs["prediction"]
    state = checkpoint.read(run / "world_model" / "checkpoint.pt")["model_state"]
    for source in (run, run / "world_model", run / "world_model" / "checkpoint.pt", str(run)):
        model = nfwm.from_pretrained(source)
        assert not model.training and weights_digest(model.state_dict()) == weights_digest(state)


def test_from_pretrained_the_stages_of_a_catching_run(runs):
    run = runs["catching_neural_field"]
    assert type(nfwm.from_pretrained(run)).__name__ == "NeuralField"
    assert isinstance(nfwm.from_pretrained(run / "catch_predictor"), CatchPredictor)
    policy = nfwm.from_pretrained(run / "policy" / "checkpoint.pt")
    assert isinstance(policy, Policy) and not policy.training
    saved = checkpoint.read(run / "policy" / "checkpoint.pt")["model_state"]
    assert weights_digest(policy.state_dict()) == weights_digest({k[len("policy.") :]: v for k, v in saved.items()})


def test_from_pretrained_bad_input_is_a_one_line_error(runs, tmp_path):
    msg = one_line_error(nfwm.from_pretrained, "balistic")
    assert "unknown pretrained model 'balistic'" in msg and "ballistic, arm" in msg
    msg = one_line_error(nfwm.from_pretrained, tmp_path / "no_such_run")
    assert "no checkpoint file or run directory" in msg and "delete" not in msg
    msg = one_line_error(nfwm.from_pretrained, runs["catching_physics"])  # no world model
    assert "world_model/checkpoint.pt" in msg and "nfwm.load_run" in msg and "delete" not in msg
    empty = tmp_path / "empty"
    empty.mkdir()
    assert "delete" not in one_line_error(nfwm.from_pretrained, empty)
    bad = tmp_path / "checkpoint.pt"
    bad.write_bytes(b"not a checkpoint")
    msg = one_line_error(nfwm.from_pretrained, bad)
    assert str(bad) in msg and "corrupt" in msg
    data = (runs["prediction"] / "world_model" / "checkpoint.pt").read_bytes()
    bad.write_bytes(data[: len(data) // 2])
    assert "corrupt" in one_line_error(nfwm.from_pretrained, bad)
    assert "device 'nope'" in one_line_error(nfwm.from_pretrained, "ballistic", device="nope")


def test_load_model_takes_a_finished_run_directory(runs):
    run = runs["prediction"]
    assert weights_digest(checkpoint.load_model(run).state_dict()) == weights_digest(
        checkpoint.read(run / "world_model" / "checkpoint.pt")["model_state"]
    )
    assert checkpoint.load_config(run) == checkpoint.load_config(run / "world_model" / "checkpoint.pt")
    assert "delete" not in one_line_error(checkpoint.load_model, run / "missing")


def test_a_mid_training_checkpoint_loads_with_a_warning(tmp_path):
    cfg = resolve("quick", "prediction", "ballistic", "neural_field", 0, TINY)
    world, train = dataset("ballistic", 8, 10, 0)
    model = build_model("neural_field", world.frame_shape, 0, **cfg.model.kwargs)
    fit(model, cfg, tmp_path / "run", train, progress=False)
    payload = checkpoint.read(tmp_path / "run" / "checkpoint.pt")
    checkpoint.save(tmp_path / "mid.pt", {**payload, "complete": False})
    with pytest.warns(UserWarning, match="mid-training"):
        nfwm.from_pretrained(tmp_path / "mid.pt")
    assert "finish the run" in one_line_error(checkpoint.export_weights, tmp_path / "mid.pt", tmp_path / "w.pt")


# ---- load_run -------------------------------------------------------------------------------------


def test_load_run_of_a_finished_prediction_run(runs):
    run = nfwm.load_run(runs["prediction"])
    assert run.finished and run.metrics["n_test"] == 4 and "blind_mse" in run.metrics
    assert (run.config.experiment, run.config.world, run.config.model.name) == (
        "prediction",
        "ballistic",
        "neural_field",
    )
    assert run.config.train.steps == 4
    assert list(run.models) == ["world_model"] and not run.models["world_model"].training
    assert "finished" in repr(run) and "world_model" in repr(run)


def test_load_run_of_catching_runs(runs):
    run = nfwm.load_run(runs["catching_neural_field"])
    assert run.finished and run.config.experiment == "catching"
    assert list(run.models) == ["world_model", "catch_predictor", "policy"]
    assert isinstance(run.models["catch_predictor"], CatchPredictor) and isinstance(run.models["policy"], Policy)
    assert all(not m.training for m in run.models.values())
    physics = nfwm.load_run(runs["catching_physics"])
    assert list(physics.models) == ["policy"]


def test_load_run_of_an_unfinished_run_says_so(runs):
    run = nfwm.load_run(runs["unfinished"])
    assert not run.finished and run.metrics is None and "unfinished" in repr(run)
    assert list(run.models) == ["world_model"]


def test_load_run_bad_input_is_a_one_line_error(runs, tmp_path):
    assert "does not exist" in one_line_error(nfwm.load_run, tmp_path / "nope")
    assert "stage directory" in one_line_error(nfwm.load_run, runs["prediction"] / "world_model")
    assert "no config.toml" in one_line_error(nfwm.load_run, tmp_path)
    broken = tmp_path / "broken"
    shutil.copytree(runs["prediction"], broken)
    (broken / "metrics.json").write_text("{not json")
    assert "metrics.json" in one_line_error(nfwm.load_run, broken)


# ---- weights-only checkpoints -----------------------------------------------------------------------


@pytest.mark.parametrize("name", PRETRAINED)
def test_shipped_checkpoints_hold_weights_and_config_only(name):
    payload = checkpoint.read(pretrained_path(name))
    assert payload["weights_only"] and payload["complete"]
    assert not {"optimizer_state", "sampler_state", "rng", "log_accum"} & set(payload)
    assert weights_digest(payload["model_state"]) == SHIPPED_WEIGHTS[name]


def test_export_weights_keeps_the_model_bit_for_bit(runs, tmp_path):
    src = runs["prediction"] / "world_model" / "checkpoint.pt"
    before = src.read_bytes()
    dst = checkpoint.export_weights(runs["prediction"], tmp_path / "weights.pt")
    assert src.read_bytes() == before and dst.stat().st_size < len(before)
    payload = checkpoint.read(dst)
    assert payload["weights_only"] and "optimizer_state" not in payload and "rng" not in payload
    a, b = checkpoint.load_model(src), nfwm.from_pretrained(dst)
    cfg = checkpoint.load_config(dst)
    assert cfg == checkpoint.load_config(src)
    assert weights_digest(a.state_dict()) == weights_digest(b.state_dict()) and same_rollouts(a, b, cfg)
    again = checkpoint.export_weights(dst, tmp_path / "again.pt")  # a weights-only one exports to itself
    assert checkpoint.read(again)["model_state"].keys() == payload["model_state"].keys()


@pytest.mark.parametrize("name", PRETRAINED)
def test_re_exporting_a_shipped_checkpoint_gives_bit_identical_rollouts(name, tmp_path):
    dst = checkpoint.export_weights(pretrained_path(name), tmp_path / f"{name}.pt")
    cfg = checkpoint.load_config(dst)
    assert same_rollouts(nfwm.from_pretrained(name), nfwm.from_pretrained(dst), cfg)


def test_training_refuses_to_resume_from_a_weights_only_checkpoint(tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    shutil.copy(pretrained_path("ballistic"), run_dir / checkpoint.FILENAME)
    before = (run_dir / checkpoint.FILENAME).read_bytes()
    cfg = checkpoint.load_config(run_dir)
    world, train = dataset("ballistic", cfg.train.batch_size, cfg.data.seq_len, 0)
    model = build_model(cfg.model.name, world.frame_shape, 0, **cfg.model.kwargs)
    msg = one_line_error(fit, model, cfg, run_dir, train, progress=False)
    assert "weights only" in msg and "cannot resume" in msg and "delete it" in msg
    assert (run_dir / checkpoint.FILENAME).read_bytes() == before


# ---- the documentation runs -------------------------------------------------------------------------


def python_blocks(path: Path) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", path.read_text(encoding="utf-8"), flags=re.S | re.M)


def run_block(code: str, where: Path, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("NFWM_CACHE", str(tmp_path / "cache"))
    exec(compile(code, str(where), "exec"), {"__name__": "__main__"})


API_BLOCKS = python_blocks(ROOT / "docs" / "api.md")


def test_docs_api_has_its_examples():
    assert len(API_BLOCKS) >= 9


@pytest.mark.parametrize("index", range(len(API_BLOCKS)))
def test_docs_api_block_runs(index, tmp_path, monkeypatch):
    run_block(API_BLOCKS[index], ROOT / "docs" / "api.md", tmp_path, monkeypatch)


def test_readme_python_snippet_runs(tmp_path, monkeypatch):
    readme = ROOT / "README.md"
    first = python_blocks(readme)[0]
    assert "nfwm.from_pretrained" in first and "docs/api.md" in readme.read_text()
    run_block(first, readme, tmp_path, monkeypatch)
