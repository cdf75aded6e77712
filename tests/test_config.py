"""The typed config: strict keys and types, ranges, overrides, layering, TOML round trip, presets."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nfwm import config as C
from nfwm.io import NfwmError

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

REPO = Path(__file__).resolve().parents[1]
COMBOS = [("prediction", w, m) for w in ("ballistic", "puck") for m in ("neural_field", "vae_lstm", "conv_lstm")] + [
    ("catching", "arm", m) for m in ("neural_field", "vae_lstm")
]


def quick(*overrides, world="ballistic", model="neural_field"):
    return C.resolve("quick", "prediction", world, model, seed=0, overrides=list(overrides))


def one_line_error(fn, *args, **kwargs) -> str:
    with pytest.raises(NfwmError) as err:
        fn(*args, **kwargs)
    msg = str(err.value)
    assert "\n" not in msg
    return msg


# ---------------------------------------------------------------------------
# Unknown keys, wrong types, out-of-range values.


def test_unknown_override_key_names_the_key_and_the_allowed_ones():
    msg = one_line_error(quick, "train.lrr=1e-3")
    assert "'train.lrr'" in msg and "train.lr," in msg and "train.batch_size" in msg and "override" in msg
    msg = one_line_error(quick, "trian.lr=1e-3")
    assert "'trian'" in msg and "data, extra, model, train" in msg
    assert "model.kwargs" in one_line_error(quick, "model.channels=8")


def test_unknown_key_in_a_preset_file_names_the_table(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text("[prediction.train]\nsteps = 5\n[prediction.ballistic.vae_lstm.train]\nlrr = 1.0\n")
    msg = one_line_error(C.resolve, path, "prediction", "ballistic", "neural_field")
    assert "[prediction.ballistic.vae_lstm]" in msg and "'train.lrr'" in msg  # even in an unselected table
    path.write_text("[predictoin.train]\nsteps = 5\n")
    msg = one_line_error(C.resolve, path, "prediction", "ballistic", "neural_field")
    assert "'predictoin'" in msg and "prediction" in msg and "catching" in msg
    path.write_text("[prediction.ballistic.neural_field.oops]\nx = 1\n")
    assert "'prediction.ballistic.neural_field.oops'" in one_line_error(
        C.resolve, path, "prediction", "ballistic", "neural_field"
    )


@pytest.mark.parametrize(
    "override, expected",
    [
        ("train.lr=abc", "train.lr must be a number, got str 'abc'"),
        ('train.lr="0.1"', "train.lr must be a number, got str '0.1'"),
        ("train.steps=1.5", "train.steps must be an integer, got float 1.5"),
        ("train.steps=true", "train.steps must be an integer, got bool True"),
        ("train.lr_schedule=linear", "train.lr_schedule must be one of 'constant', 'cosine'"),
        ("train.device=tpu", "train.device must be one of 'auto', 'cpu', 'cuda'"),
        ("train.precision=half", "train.precision must be one of 'auto', 'float32', 'bfloat16'"),
        ("data.world=3", "data.world must be a table, got int 3"),
        ("extra=3", "extra must be a table"),
    ],
)
def test_wrong_type_names_the_key_and_the_expected_type(override, expected):
    assert expected in one_line_error(quick, override)


def test_wrong_type_in_a_preset_file(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text("[prediction.train]\nsteps = 1e4\n")
    msg = one_line_error(C.resolve, path, "prediction", "ballistic", "neural_field")
    assert "[prediction]" in msg and "train.steps must be an integer" in msg


@pytest.mark.parametrize(
    "override, key",
    [
        ("data.n_train=-1", "data.n_train=-1"),
        ("data.n_test=0", "data.n_test=0"),
        ("data.n_observed=50", "data.n_observed=50"),
        ("data.n_observed=0", "data.n_observed=0"),
        ("train.steps=0", "train.steps=0"),
        ("train.lr=0", "train.lr=0.0"),
        ("train.lr=-1e-3", "train.lr=-0.001"),
        ("train.lr=inf", "train.lr=inf"),
        ("train.batch_size=100000", "train.batch_size=100000"),
        ("train.grad_clip=-1", "train.grad_clip=-1.0"),
        ("train.warmup_steps=100000", "train.warmup_steps=100000"),
        ("train.horizon_start=48", "train.horizon_start=48"),
        ("train.log_every=0", "train.log_every=0"),
        ("train.threads=-2", "train.threads=-2"),
    ],
)
def test_out_of_range_values_are_refused(override, key):
    msg = one_line_error(quick, override)
    assert msg.startswith(key) and "out of range" in msg


def test_arguments_are_checked():
    assert "unknown experiment" in one_line_error(C.resolve, "quick", "dreaming", "ballistic", "neural_field")
    assert "seed" in one_line_error(C.resolve, "quick", "prediction", "ballistic", "neural_field", seed=-1)
    assert "world" in one_line_error(C.resolve, "quick", "prediction", "train", "neural_field")
    assert "own arguments" in one_line_error(quick, "seed=3")
    assert "own arguments" in one_line_error(quick, "model.name=vae_lstm")
    assert "no [catching] table" in one_line_error(C.resolve, {"prediction": {}}, "catching", "arm", "neural_field")


# ---------------------------------------------------------------------------
# Overrides and layering.


@pytest.mark.parametrize(
    "text, value",
    [
        ("train.lr=1e-3", {"train": {"lr": 1e-3}}),
        ('train.lr_schedule="cosine"', {"train": {"lr_schedule": "cosine"}}),
        ("train.device=cuda", {"train": {"device": "cuda"}}),
        ("model.kwargs.channels=8", {"model": {"kwargs": {"channels": 8}}}),
        ("extra.flag=true", {"extra": {"flag": True}}),
        ("extra.sizes=[1, 2, 3]", {"extra": {"sizes": [1, 2, 3]}}),
        ("data.world={gravity_px_per_step2 = 0.1}", {"data": {"world": {"gravity_px_per_step2": 0.1}}}),
        (" train.steps = 7 ", {"train": {"steps": 7}}),
    ],
)
def test_override_values_parse_as_toml_literals(text, value):
    assert C.parse_override(text) == value


@pytest.mark.parametrize("text", ["train.lr", "=3", "train.lr=", "train..lr=1", "extra.name=two words"])
def test_malformed_overrides_are_refused(text):
    assert "override" in one_line_error(C.parse_override, text)


def test_overrides_apply_and_nest():
    cfg = quick("train.lr=3e-4", "train.lr_schedule=constant", "model.kwargs.channels=8", "extra.a.b=1")
    assert cfg.train.lr == 3e-4 and cfg.train.lr_schedule == "constant"
    # The override joins the preset's model kwargs (the field's recipe) instead of replacing them.
    assert cfg.model.kwargs["channels"] == 8 and cfg.model.kwargs["kernel_init"] == "identity"
    assert cfg.extra == {"a": {"b": 1}}
    assert quick("train.lr=1e-3", "train.lr=5e-4").train.lr == 5e-4  # later overrides win


def test_layering_order():
    preset = {
        "prediction": {
            "train": {"lr": 0.1, "steps": 11, "batch_size": 2},
            "data": {"world": {"g": 1, "h": 1}},
            "ballistic": {
                "train": {"lr": 0.2, "steps": 22},
                "data": {"world": {"g": 2}},
                "vae_lstm": {"train": {"lr": 0.4}, "model": {"kwargs": {"latent": 16}}},
            },
            "vae_lstm": {"train": {"lr": 0.3, "warmup_steps": 3}, "model": {"kwargs": {"latent": 8, "hidden": 64}}},
            "puck": {"train": {"lr": 9.0, "batch_size": 9}},
        }
    }
    cfg = C.resolve(preset, "prediction", "ballistic", "vae_lstm", seed=4)
    assert cfg.train.lr == 0.4  # [prediction.ballistic.vae_lstm] beats every other table
    assert cfg.train.warmup_steps == 3  # [prediction.vae_lstm] beats [prediction.ballistic]
    assert cfg.train.steps == 22  # [prediction.ballistic] beats [prediction]
    assert cfg.train.batch_size == 2  # [prediction], and [prediction.puck] is not applied
    assert cfg.data.world == {"g": 2, "h": 1}  # tables merge key by key
    assert cfg.model.kwargs == {"latent": 16, "hidden": 64}
    assert cfg.train.log_every == C.TrainConfig().log_every  # dataclass default under everything
    assert (cfg.model.name, cfg.world, cfg.seed, cfg.preset) == ("vae_lstm", "ballistic", 4, "<dict>")
    assert C.resolve(preset, "prediction", "ballistic", "vae_lstm", overrides=["train.lr=0.5"]).train.lr == 0.5
    other = C.resolve(preset, "prediction", "ballistic", "neural_field")
    assert other.train.lr == 0.2 and other.model.kwargs == {}


# ---------------------------------------------------------------------------
# TOML, hashing, files.


@pytest.mark.parametrize("experiment, world, model", COMBOS)
def test_toml_round_trip_of_every_shipped_combination(experiment, world, model):
    for preset in ("quick", "paper"):
        cfg = C.resolve(preset, experiment, world, model, seed=3)
        assert C.from_dict(tomllib.loads(C.to_toml(cfg))) == cfg


keys = st.text(st.characters(codec="utf-8", exclude_categories=("Cs",)), min_size=1, max_size=8)
scalars = st.one_of(
    st.booleans(),
    st.integers(-(2**63), 2**63 - 1),
    st.floats(allow_nan=False),
    st.text(st.characters(codec="utf-8", exclude_categories=("Cs",)), max_size=12),
)
values = st.recursive(
    scalars, lambda inner: st.lists(inner, max_size=3) | st.dictionaries(keys, inner, max_size=3), max_leaves=8
)


@settings(max_examples=60, deadline=None)
@given(extra=st.dictionaries(keys, values, max_size=4), kwargs=st.dictionaries(keys, values, max_size=3))
def test_toml_round_trip_of_free_tables(extra, kwargs):
    cfg = C.RunConfig(extra=extra, model=C.ModelConfig(name="conv_lstm", kwargs=kwargs))
    assert C.from_dict(tomllib.loads(C.to_toml(cfg))) == cfg


def test_to_toml_writes_special_floats_and_refuses_none():
    cfg = C.RunConfig(extra={"big": math.inf, "small": -math.inf, "tiny": 1e-300})
    assert C.from_dict(tomllib.loads(C.to_toml(cfg))).extra == cfg.extra
    assert "extra.x" in one_line_error(C.to_toml, C.RunConfig(extra={"x": None}))


def test_config_hash_covers_what_determines_the_weights():
    base = C.config_hash(quick())
    for same in (
        "train.device=cpu",
        "train.threads=3",
        "train.log_every=1",
        "train.eval_every=7",
        "train.checkpoint_every=3",
    ):
        assert C.config_hash(quick(same)) == base, same
    assert C.config_hash(C.resolve("configs/quick.toml", "prediction", "ballistic", "neural_field")) == base
    for other in ("train.lr=2e-3", "data.n_train=100", "model.kwargs.channels=8", "extra.x=1", "train.steps=700"):
        assert C.config_hash(quick(other)) != base, other
    assert C.config_hash(C.resolve("quick", "prediction", "ballistic", "neural_field", seed=1)) != base
    assert C.diff_keys(quick(), quick("train.lr=2e-3", "train.device=cpu")) == ["train.lr"]


def test_save_and_load_config(tmp_path):
    cfg = quick("model.kwargs.channels=8", 'extra.note="a \\"quoted\\" word"')
    C.save_config(cfg, tmp_path / "config.toml")
    assert C.load_config(tmp_path / "config.toml") == cfg
    (tmp_path / "bad.toml").write_text("[train]\nlrr = 1\n")
    assert "'train.lrr'" in one_line_error(C.load_config, tmp_path / "bad.toml")


def test_from_dict_rejects_unknown_top_level_keys():
    assert "'seeds'" in one_line_error(C.from_dict, {"seeds": 3})


# ---------------------------------------------------------------------------
# The shipped presets.


def test_missing_preset_lists_the_shipped_ones(tmp_path):
    assert C.shipped_presets() == ["paper", "quick"]
    msg = one_line_error(C.load_preset, "laptop")
    assert "'laptop'" in msg and "paper, quick" in msg
    assert "no preset file" in one_line_error(C.load_preset, tmp_path / "missing.toml")
    (tmp_path / "broken.toml").write_text("[prediction\n")
    assert "not valid TOML" in one_line_error(C.load_preset, tmp_path / "broken.toml")


def test_repo_configs_link_to_the_package_presets():
    for name in ("quick", "paper"):
        link = REPO / "configs" / f"{name}.toml"
        assert link.is_symlink() and C.load_preset(link) == C.load_preset(name)


def test_presets_have_the_documented_tables_and_scales():
    for name, seeds in (("quick", 3), ("paper", 10)):
        p = C.load_preset(name)
        assert p["sweep"]["seeds"] == seeds
        for table in ("ballistic", "puck", "neural_field", "vae_lstm", "conv_lstm"):
            assert table in p["prediction"], (name, table)
        assert "catching" in p
    paper = C.resolve("paper", "prediction", "ballistic", "neural_field")
    assert paper.train.steps == 10_000 and paper.data.n_observed == 3
    assert C.resolve("paper", "catching", "arm", "neural_field").extra["eval_episodes"] == 100
    q = quick()
    assert q.data.seq_len == paper.data.seq_len and q.train.steps < paper.train.steps


# ---------------------------------------------------------------------------
# Fewer steps than the preset's curriculum.


def test_fewer_steps_than_the_curriculum_scale_it_with_a_note():
    notes: list[str] = []
    cfg = C.resolve("quick", "prediction", "ballistic", "neural_field", overrides=["train.steps=4"], notes=notes)
    # quick: 400 steps, warmup 20, horizon ramp 240
    assert (cfg.train.steps, cfg.train.warmup_steps, cfg.train.horizon_ramp_steps) == (4, 20 * 4 // 400, 240 * 4 // 400)
    assert len(notes) == 1 and "\n" not in notes[0]
    assert "train.warmup_steps 20 -> 0" in notes[0] and "train.horizon_ramp_steps 240 -> 2" in notes[0]
    # The scaled values are the config itself, as config.toml saves it.
    saved = tomllib.loads(C.to_toml(cfg))["train"]
    assert (saved["warmup_steps"], saved["horizon_ramp_steps"]) == (0, 2)
    # Scaled by the steps of the layers the run selects (the VAE-LSTM's 600).
    cfg = quick("train.steps=60", model="vae_lstm")
    assert (cfg.train.warmup_steps, cfg.train.horizon_ramp_steps) == (3, 36)


def test_steps_the_curriculum_still_fits_change_nothing():
    notes: list[str] = []
    cfg = C.resolve("quick", "prediction", "ballistic", "neural_field", overrides=["train.steps=300"], notes=notes)
    assert (cfg.train.warmup_steps, cfg.train.horizon_ramp_steps) == (20, 240) and notes == []
    assert quick("train.steps=1000").train.horizon_ramp_steps == 240


def test_a_curriculum_length_the_user_sets_is_kept():
    cfg = quick("train.steps=10", "train.warmup_steps=2")
    assert (cfg.train.warmup_steps, cfg.train.horizon_ramp_steps) == (2, 240 * 10 // 400)
    msg = one_line_error(quick, "train.warmup_steps=50", "train.steps=10")
    assert msg.startswith("train.warmup_steps=50 is out of range") and "train.steps (10)" in msg


def test_a_preset_with_more_warmup_than_steps_is_refused(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text("[prediction.train]\nsteps = 5\nwarmup_steps = 10\n")
    msg = one_line_error(C.resolve, path, "prediction", "ballistic", "neural_field")
    assert msg.startswith("train.warmup_steps=10 is out of range")


def test_paper_preset_takes_the_quick_presets_experiment_2_recipe():
    """The paper leaves the catch predictor's and the policy's training open: the paper preset
    trains them with the recipe chosen on the quick preset's validation episodes, not with the
    package defaults (the first recipe, whose policies went blind)."""
    from nfwm.experiments.catching import settings

    for model in ("neural_field", "vae_lstm", "conv_lstm", "physics"):
        q = C.resolve("quick", "catching", "arm", model)
        paper = C.resolve("paper", "catching", "arm", model)
        sq, sp = settings(q), settings(paper)
        assert sp.catch_predictor == sq.catch_predictor, model
        assert sp.policy == sq.policy, model
        assert paper.data.world["soft_catch_sigma_m"] == q.data.world["soft_catch_sigma_m"] == 0.3
        assert paper.data.world.get("height") is None  # the paper's 120 x 45 arm (the world's defaults)
    assert settings(C.resolve("paper", "catching", "arm", "physics")).policy.frame_skip is True
    # The world models' restarts end at a plateau, the physics baselines' never
    # (docs/decisions.md, "Ending a restart at a plateau").
    for preset in ("quick", "paper"):
        plateau = {
            m: settings(C.resolve(preset, "catching", "arm", m)).policy.plateau_every
            for m in ("neural_field", "vae_lstm", "conv_lstm", "physics", "physics_predictor")
        }
        assert plateau == {"neural_field": 100, "vae_lstm": 100, "conv_lstm": 100, "physics": 0, "physics_predictor": 0}
