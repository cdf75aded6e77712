"""The report over a runs directory: the results dict in the paper's keys, its macro file, the
beyond-the-paper statistics, the findings, and missing runs shown as gaps, never filled in.

`build_runs` writes a small synthetic runs directory in the experiments' file formats
(metrics.json, rollouts.npz, world_model/metrics.jsonl) with numbers chosen so that
every expected value below can be worked out by hand; test_figures.py and
test_body_schema.py build on it.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
from pathlib import Path

import numpy as np
import pytest
import scipy.stats

from nfwm.analysis import macros, report
from nfwm.analysis.macros import MACRO_SPECS, MISSING
from nfwm.io import atomic_savez, atomic_write_json, atomic_write_jsonl
from nfwm.runs import run_dir_for

SEEDS = (0, 1, 2)
T, N_OBS = 8, 3
# Known per-seed numbers.
LOSS = {"neural_field": [1e-3, 2e-3, 3e-3], "vae_lstm": [4e-3, 5e-3, 6e-3], "conv_lstm": [1.5e-3, 2.5e-3, 3.5e-3]}
PUCK_LOSS = {"neural_field": [5e-5, 6e-5, 7e-5], "vae_lstm": [6.5e-5, 9e-5, 1e-4]}
CATCH = {"neural_field": [0.80, 0.85, 0.90], "vae_lstm": [0.40, 0.50, 0.45], "physics": [0.88, 0.90, 0.95]}
# Per seed, the selectivity of shoulder C, shoulder R, elbow C, elbow R.
SELECTIVITY = {0: [0.9, 2.0, 0.8, 1.5], 1: [1.1, 2.5, 0.7, 1.8], 2: [0.95, 3.0, 0.9, 1.4]}
ARM_LOSS = {0: 3e-3, 1: 2e-3, 2: 1e-3}


def run_dir(root: Path, exp: str, world: str, model: str, seed: int) -> Path:
    return run_dir_for(root, exp, world, model, seed)


def ball_rollouts(seed: int, model: str, H: int = 8, W: int = 8, k: int = 4) -> dict:
    """A prediction run's rollouts.npz: a ball moving right and down, and designed displacements.

    The neural field's steps are 0.5 px with one of 1.0 + 0.1 seed; the VAE-LSTM's are 0.6 px
    with one jump of 10 + seed px in sequence 1; the ConvLSTM's 0.4 px.
    """
    t = np.arange(T, dtype=np.float64)
    pos = np.stack([1 + 0.5 * t, 1 + 0.4 * t], axis=-1)[None].repeat(k, 0)  # (k, T, 2)
    pos = pos + np.arange(k)[:, None, None] * 0.3
    yy, xx = np.mgrid[0:H, 0:W]
    dx, dy = xx[None, None] - pos[..., 0, None, None], yy[None, None] - pos[..., 1, None, None]
    frames = np.exp(-(dx**2 + dy**2) / 2)
    L = T - N_OBS - 1
    if model == "neural_field":
        d = np.full((k, L), 0.5)
        d[0, 0] = 1.0 + 0.1 * seed
    elif model == "vae_lstm":
        d = np.full((k, L), 0.6)
        d[1, 2] = 10.0 + seed
    else:
        d = np.full((k, L), 0.4)
    return {
        "frames": frames.astype(np.float32),
        "preds": (0.9 * frames[:, 1:]).astype(np.float32),
        "positions": pos.astype(np.float32),
        "pred_centroids": pos[:, N_OBS:] + 0.2,
        "true_centroids": pos[:, N_OBS:],
        "displacements": d,
        "n_observed": np.int64(N_OBS),
    }


def arm_masks(k: int, H: int = 6, W: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """(k, T, H, W) arm and ball masks that move every step (so using the wrong step's mask shows).
    The arm covers 9 pixels, the ball 4, at every step."""
    arm = np.zeros((k, T, H, W), bool)
    ball = np.zeros((k, T, H, W), bool)
    for t in range(T):
        c = t % 3
        arm[:, t, 3:6, c : c + 3] = True
        ball[:, t, 0:2, 6 + t % 3 : 8 + t % 3] = True
    return arm, ball


def arm_rollouts(
    sel: list[float], k: int = 2, with_channels: bool = True, observed_sel: float | None = None, H: int = 6, W: int = 10
) -> dict:
    """A catching run's rollouts.npz whose motor channels have exactly the selectivities `sel`.

    preds[:, t] is 0.5 over the arm and 0.25 over the ball of frame t + 1 (ratio 2); motor
    channel i is 0.2 sel_i over the arm and 0.1 over the ball (ratio 2 sel_i), negative for
    elbow C (only |.| counts), zero elsewhere. observed_sel: the selectivity of every channel
    on the steps before the blind phase (t < n_observed - 1) instead, if given.
    """
    arm, ball = arm_masks(k, H, W)
    preds = 0.5 * arm[:, 1:] + 0.25 * ball[:, 1:]  # (k, T-1, H, W) aligned with frame t + 1
    chans = np.zeros((k, T - 1, 4, H, W))
    for i, s in enumerate(sel):
        sign = -1.0 if i == 2 else 1.0
        for t in range(T - 1):
            si = observed_sel if (observed_sel is not None and t < N_OBS - 1) else s
            chans[:, t, i] = sign * (0.2 * si * arm[:, t + 1] + 0.1 * ball[:, t + 1])
    out = {
        "frames": (arm | ball).astype(np.float32),
        "preds": preds.astype(np.float32),
        "masks": np.stack([arm, ball], axis=2),
        "motors": np.zeros((k, T, 4), np.float32),
        "positions": np.zeros((k, T, 2, 2), np.float32),
        "n_observed": np.int64(N_OBS),
    }
    if with_channels:
        out["motor_channels"] = chans.astype(np.float32)
    return out


def loss_curve(model: str, seed: int, scale: float) -> list[dict]:
    """world_model/metrics.jsonl lines: the VAE-LSTM logs a vae stage (no blind_mse) then its lstm stage."""
    rows = []
    stages = [("vae", None), ("lstm", scale)] if model == "vae_lstm" else [("field", scale)]
    for si, (stage, sc) in enumerate(stages):
        for step in (10, 20, 30):
            r = {"stage": stage, "stage_index": si, "step": step, "loss": 0.1 / step}
            if sc is not None:
                r["blind_mse"] = sc * (1 + seed) / step
            rows.append(r)
    return rows


def build_runs(root: Path, seeds=SEEDS, skip: tuple = (), conv_lstm: bool = False) -> Path:
    """A runs directory with every group the paper's macros need; `skip` lists groups
    "experiment/world/model" to leave out."""

    def want(group):
        return group not in skip

    pred_models = ("neural_field", "vae_lstm") + (("conv_lstm",) if conv_lstm else ())
    for world, losses in (("ballistic", LOSS), ("puck", PUCK_LOSS)):
        for model in pred_models:
            if not want(f"prediction/{world}/{model}") or model not in losses:
                continue
            for i, seed in enumerate(seeds):
                d = run_dir(root, "prediction", world, model, seed)
                atomic_savez(d / "rollouts.npz", **ball_rollouts(seed, model))
                atomic_write_jsonl(d / "world_model" / "metrics.jsonl", loss_curve(model, seed, losses[model][i]))
                per_step = [losses[model][i] * (1 + 0.1 * j) for j in range(T - N_OBS)]
                extra = (
                    {
                        "vae_reconstruction": {
                            "mse": 1e-4 * (1 + i),
                            "empty_frame_mse": 3e-3,
                            "ratio": 1e-4 * (1 + i) / 3e-3,
                        },
                        # seed i trained its VAE 600 + 300 i steps; the last one never got sharp
                        "train": {
                            "stages": {
                                "vae": {
                                    "steps": 600 + 300 * i,
                                    "goal": [{"step": 600 + 300 * i, "met": i < len(seeds) - 1}],
                                }
                            }
                        },
                    }
                    if model == "vae_lstm"
                    else {}
                )
                atomic_write_json(
                    d / "metrics.json",
                    {
                        "experiment": "prediction",
                        "world": world,
                        "model": model,
                        "seed": seed,
                        "blind_mse": losses[model][i],
                        "mse_per_blind_step": per_step,
                        "references": {"empty_frame": 3e-3, "last_observed": 5e-3},
                        "beats_references": losses[model][i] < 3e-3,
                        **extra,
                    },
                )
    for model, rates in CATCH.items():
        if not want(f"catching/arm/{model}"):
            continue
        for i, seed in enumerate(seeds):
            d = run_dir(root, "catching", "arm", model, seed)
            if model == "neural_field":
                arrays = arm_rollouts(SELECTIVITY[seed])
            else:
                arrays = arm_rollouts([1, 1, 1, 1], with_channels=False)
                if model == "physics":
                    del arrays["preds"]
            atomic_savez(d / "rollouts.npz", **arrays)
            wm = None
            if model != "physics":
                atomic_write_jsonl(d / "world_model" / "metrics.jsonl", loss_curve(model, seed, 1e-2))
                wm = {"test_blind_mse": ARM_LOSS[seed] * (2 if model == "vae_lstm" else 1)}
            curve = {
                "step": [10, 20, 30],
                "catch_value": [0.2, 0.4, 0.5 + 0.01 * i],
                "eval_step": [0, 20, 30],
                "real_catch_rate": [0.05, rates[i] / 2, rates[i]],
            }
            atomic_write_json(
                d / "metrics.json",
                {
                    "experiment": "catching",
                    "world": "arm",
                    "model": model,
                    "seed": seed,
                    "catch_rate": rates[i],
                    "n_episodes": 100,
                    "world_model": wm,
                    "policy": {"curve": curve},
                    "diagnostics": {
                        "ball_probe": None
                        if model == "physics"
                        else {"final_prob_with_ball": 0.9, "final_prob_without_ball": 0.01 * (seed + 1)},
                        "imagined_vs_real": {"final_gap": 0.1 * seed},
                    },
                },
            )
    return root


@pytest.fixture(scope="module")
def full(tmp_path_factory):
    """The report of a complete synthetic runs directory (with ConvLSTM runs)."""
    root = build_runs(tmp_path_factory.mktemp("runs"), conv_lstm=True)
    paths = report.write_report(root, figures=False, n_boot=200)
    return root, paths, json.loads(paths["results"].read_text())


def test_the_vae_reconstruction_is_reported_per_world(full):
    _, paths, doc = full
    rec = doc["beyond_paper"]["ballistic"]["vae_reconstruction"]
    assert list(rec) == ["vae_lstm"] and rec["vae_lstm"]["n"] == 3
    assert rec["vae_lstm"]["median"] == pytest.approx(2e-4 / 3e-3) and rec["vae_lstm"]["mse"] == pytest.approx(2e-4)
    assert rec["vae_lstm"]["vae_steps"] == {"0": 600.0, "1": 900.0, "2": 1200.0}  # results.json: seeds as keys
    assert rec["vae_lstm"]["sharp_on_validation"] == {"0": True, "1": True, "2": False}
    text = paths["report"].read_text()
    assert "VAE reconstructions of the held-out frames" in text
    assert "| 600, 900, 1,200 | 2 of 3 seeds |" in text


def test_the_convlstm_is_judged_on_each_benefit_of_the_field(full):
    """Ballistic: a lower loss than the VAE-LSTM's (2.5e-3 vs 5e-3) and no teleport (0.4 px steps vs a
    10 px jump): shared. The synthetic runs have no ConvLSTM on the puck or the arm: not measured."""
    _, paths, doc = full
    by = {f["benefit"].split(":")[0] + (" teleport" if "teleport" in f["benefit"] else ""): f for f in doc["spatial"]}
    assert by["Ballistic"]["status"] == by["Ballistic teleport"]["status"] == "shared"
    assert by["Ballistic"]["field_has_it"] and by["Ballistic teleport"]["field_has_it"]
    assert by["Puck"]["status"] == by["Catching"]["status"] == "not measured"
    text = paths["report"].read_text()
    assert "Do spatially structured models share the field's benefits?" in text
    macros_text = paths["macros"].read_text().lower()
    assert "conv_lstm" not in macros_text and "convlstm" not in macros_text
    worse = copy.deepcopy(doc["beyond_paper"])
    worse["ballistic"]["models"]["conv_lstm"]["median"] = 1.0  # a ConvLSTM worse than the VAE-LSTM
    assert report.judge_spatial(worse)[0]["status"] == "not shared"


def test_results_hold_the_expected_medians_and_tests(full):
    _, _, doc = full
    r = doc["results"]
    assert r["ballistic"]["neural_field"]["pred_loss"]["median"] == pytest.approx(2e-3)
    assert r["ballistic"]["vae_lstm"]["pred_loss"]["median"] == pytest.approx(5e-3)
    assert r["ballistic"]["neural_field"]["pred_loss"]["iqr_low"] == pytest.approx(1.5e-3)
    assert r["ballistic"]["neural_field"]["pred_loss"]["std"] == pytest.approx(np.std(LOSS["neural_field"]))
    # 3 vs 3 without ties, every neural field loss below every VAE-LSTM loss: exact test, p = 2/20.
    assert r["ballistic"]["nf_vs_vae"] == {"U": 0.0, "p": pytest.approx(0.1)}
    expected = scipy.stats.mannwhitneyu(PUCK_LOSS["neural_field"], PUCK_LOSS["vae_lstm"], alternative="two-sided")
    assert r["puck"]["nf_vs_vae"] == {"U": expected.statistic, "p": pytest.approx(expected.pvalue)}
    c = r["catching"]
    assert c["neural_field"]["catch_rate"]["median"] == pytest.approx(0.85)
    assert c["physics"]["catch_rate"]["median"] == pytest.approx(0.90)
    assert c["neural_field"]["transfer_efficiency"] == pytest.approx(0.85 / 0.90)
    assert c["vae_lstm"]["transfer_efficiency"] == pytest.approx(0.45 / 0.90)
    assert c["nf_vs_vae"] == {"U": 9.0, "p": pytest.approx(0.1)}
    tie = scipy.stats.mannwhitneyu(CATCH["neural_field"], CATCH["physics"], alternative="two-sided")
    assert c["nf_vs_physics"] == {"U": 1.5, "p": pytest.approx(tie.pvalue)}  # 0.90 vs 0.88 and a tie at 0.90
    assert c["n_episodes"] == 100 and r["n_seeds"] == 3


def test_failure_modes_pool_seeds_and_sequences(full):
    f = full[2]["results"]["failure"]
    assert f["neural_field"]["max"] == pytest.approx(1.2)  # seed 2's 1.0 + 0.2
    assert f["vae_lstm"]["max"] == pytest.approx(12.0)  # seed 2's 10 + 2
    assert f["max_ratio"] == pytest.approx(10.0)
    assert f["neural_field"]["teleport_rate_frame"] == 0 and f["neural_field"]["teleport_rate_sequence"] == 0
    assert f["vae_lstm"]["teleport_rate_frame"] == pytest.approx(3 / 48)  # one jump per seed, 3 x 4 x 4 steps
    assert f["vae_lstm"]["teleport_rate_sequence"] == pytest.approx(3 / 12)
    nf_max = [1.0 + 0.1 * s if i == 0 else 0.5 for s in SEEDS for i in range(4)]
    vae_max = [10.0 + s if i == 1 else 0.6 for s in SEEDS for i in range(4)]
    expected = scipy.stats.mannwhitneyu(vae_max, nf_max, alternative="two-sided")
    assert f["test"]["U"] == expected.statistic and f["test"]["p"] == pytest.approx(expected.pvalue)
    assert f["threshold_px"] == 3.0


def test_body_schema_results_in_the_macro_keys(full):
    b = full[2]["results"]["body_schema"]
    overall = [np.mean(SELECTIVITY[s]) for s in SEEDS]
    assert b["selectivity"]["median"] == pytest.approx(np.median(overall))
    assert b["selectivity"]["n"] == 3
    assert b["vs_one"]["W"] == 6.0 and b["vs_one"]["p"] == pytest.approx(0.125)  # all 3 above 1: exact 1/8
    assert b["shoulder_R"]["selectivity"]["median"] == pytest.approx(2.5)
    assert b["elbow_C"]["selectivity"]["mean"] == pytest.approx(0.8)
    assert b["elbow_C"]["vs_one"]["p"] == pytest.approx(1.0)  # every value below 1
    # Loss falls as selectivity rises over the seeds: rho = -1.
    assert b["loss_correlation"]["rho"] == pytest.approx(-1.0)


def test_results_hold_exactly_the_macro_keys_and_strict_json(full):
    _, paths, doc = full

    def leaves(d, prefix=""):
        for k, v in d.items():
            yield from leaves(v, f"{prefix}{k}.") if isinstance(v, dict) else [f"{prefix}{k}"]

    assert set(leaves(doc["results"])) == {s.key for s in MACRO_SPECS.values()}
    json.loads(paths["results"].read_text(), parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
    assert doc["scipy_version"] == scipy.__version__
    # 3 seeds of ballistic x 3 models, puck x 2, catching x 3; all finished.
    assert len(doc["runs"]) == 3 * (3 + 2 + 3) and all(r["finished"] for r in doc["runs"])


def test_macro_file_has_exactly_the_papers_names_and_our_values(full):
    text = full[1]["macros"].read_text()
    parsed = macros.parse_macros(text)
    assert list(parsed) == list(macros.paper_macros())
    assert parsed["ballisticNFPredLossMedian"] == "0.002000"
    assert parsed["ballisticNFPredLossMedianSci"] == r"2.00 \times 10^{-3}"
    assert parsed["ballisticTestU"] == "0" and parsed["ballisticTestPFormatted"] == "p = 0.10"
    assert parsed["dpmcNFCatchMedian"] == r"85.0\%" and parsed["dpmcNFTransferEfficiency"] == r"94.4\%"
    assert parsed["failureMaxDispRatio"] == "10.0" and parsed["numSeeds"] == "3"
    assert parsed["numEpisodesPerSeed"] == "100" and parsed["bodySchemaNumSeeds"] == "3"
    assert macros.missing_macros(text) == []


def test_beyond_the_paper_iqm_ci_probability_of_improvement_and_conv_lstm(full, tmp_path):
    root, _, doc = full
    b = doc["beyond_paper"]
    nf = b["ballistic"]["models"]["neural_field"]
    assert nf["iqm"] == pytest.approx(2e-3)  # n = 3: nothing trimmed, the mean
    lo, hi = nf["median_ci"]
    assert 1e-3 <= lo <= 2e-3 <= hi <= 3e-3
    comp = b["ballistic"]["comparisons"]["neural_field_vs_vae_lstm"]
    assert comp["probability_of_improvement"] == 1.0 and comp["median_difference"] == pytest.approx(-3e-3)
    assert b["catching"]["comparisons"]["neural_field_vs_vae_lstm"]["probability_of_improvement"] == 1.0
    assert b["catching"]["models"]["neural_field"]["transfer_efficiency"] == pytest.approx(0.85 / 0.9)
    conv = b["ballistic"]["models"]["conv_lstm"]
    assert conv["median"] == pytest.approx(2.5e-3) and conv["n"] == 3
    conv = b["ballistic"]["comparisons"]["neural_field_vs_conv_lstm"]
    assert conv["probability_of_improvement"] == pytest.approx(6 / 9)
    assert b["failure"]["ballistic"]["conv_lstm"]["max"] == pytest.approx(0.4)
    # A fixed bootstrap seed: the same runs give the same intervals.
    again = json.loads(report.write_report(root, tmp_path, figures=False, n_boot=200)["results"].read_text())
    assert again["beyond_paper"] == b


def test_report_md_puts_the_papers_values_beside_ours_and_judges_each_finding(full):
    md = full[1]["report"].read_text()
    for name in MACRO_SPECS:
        assert f"`{name}`" in md
    assert "| `ballisticNFPredLossMedianSci` |" in md and "| 9.33e-4 | 2.00e-3 |" in md
    assert "| 81.5% | 85.0% |" in md  # dpmcNFCatchMedian
    findings = full[2]["findings"]
    assert len(findings) == 5 and [f["status"] for f in findings] == ["reproduced"] * 5
    assert md.count("**reproduced**") == 5
    assert "ConvLSTM" in md and "## Missing" in md and "Interquartile mean" in md


def test_missing_runs_are_gaps_listed_and_never_filled(tmp_path):
    root = build_runs(tmp_path / "runs", skip=("prediction/puck/vae_lstm", "catching/arm/physics"))
    started = run_dir(root, "catching", "arm", "physics", 1)
    started.mkdir(parents=True)
    (started / "config.toml").write_text("seed = 1\n")
    paths = report.write_report(root, figures=False, n_boot=100)
    doc = json.loads(paths["results"].read_text())
    parsed = macros.parse_macros(paths["macros"].read_text())
    for name in (
        "puckVAEPredLossMedian",
        "puckTestU",
        "puckTestPFormatted",
        "dpmcPhysicsCatchMedian",
        "dpmcNFvsPhysicsTestP",
        "dpmcNFTransferEfficiency",
        "dpmcVAETransferEfficiency",
    ):
        assert parsed[name] == MISSING, name
        assert name in doc["missing"]["macros"]
    assert parsed["ballisticNFPredLossMedian"] == "0.002000" and parsed["puckNFPredLossMedian"] == "0.000060"
    assert doc["results"]["catching"]["physics"]["catch_rate"]["median"] is None
    assert "prediction/puck/vae_lstm/seed0: no run" in doc["missing"]["runs"]
    assert "catching/arm/physics/seed1: started, not finished" in doc["missing"]["runs"]
    md = paths["report"].read_text()
    missing_section = md[md.index("## Missing") : md.index("## The paper's numbers")]
    assert "`prediction/puck/vae_lstm/seed2: no run`" in missing_section
    assert "`dpmcPhysicsCatchMedian`" in missing_section
    status = {f["claim"].split(":")[0] + str(i): f["status"] for i, f in enumerate(doc["findings"])}
    assert status["Catching3"] == "not measured"  # the transfer efficiency needs the physics baseline
    assert status["Catching2"] == "reproduced"


def test_an_empty_runs_directory_gives_a_report_of_gaps(tmp_path):
    (tmp_path / "runs").mkdir()
    paths = report.write_report(tmp_path / "runs", figures=False, n_boot=10)
    doc = json.loads(paths["results"].read_text())
    assert len(doc["missing"]["macros"]) == len(MACRO_SPECS) - 1  # all but the teleport threshold
    assert {f["status"] for f in doc["findings"]} == {"not measured"}
    assert "prediction/ballistic/neural_field: no run" in doc["missing"]["runs"]


def test_command_line_entry_point(full, tmp_path, capsys):
    parser = argparse.ArgumentParser()
    report.add_arguments(parser)
    args = parser.parse_args([str(full[0]), "--out", str(tmp_path / "out"), "--no-figures", "--n-boot", "50"])
    assert report.main(args) == 0
    out = capsys.readouterr().out
    assert "report.md" in out and "0 of 107 macros missing" in out
    assert (tmp_path / "out" / "results_macros.tex").exists()


def test_plain_text_of_macro_values():
    assert report.plain(r"9.33 \times 10^{-4}") == "9.33e-4"
    assert report.plain(r"81.5\%") == "81.5%"
    assert report.plain(MISSING) == "**missing**"
    assert math.isnan(report.ratio(1.0, 0.0)) and report.ratio(12.0, 1.2) == pytest.approx(10.0)


def test_an_unreadable_metrics_file_is_named_and_its_seed_left_out(tmp_path):
    root = build_runs(tmp_path / "runs")
    (run_dir(root, "catching", "arm", "vae_lstm", 2) / "metrics.json").write_text("{not json")
    doc = json.loads(report.write_report(root, figures=False, n_boot=50)["results"].read_text())
    assert "catching/arm/vae_lstm/seed2: metrics.json unreadable" in doc["missing"]["runs"]
    assert any(n.startswith("cannot read") for n in doc["missing"]["notes"])
    assert doc["results"]["catching"]["vae_lstm"]["catch_rate"]["median"] == pytest.approx(0.45)  # seeds 0, 1
    assert doc["results"]["n_seeds"] is None  # 3 seeds in every group but this one
    wm = doc["beyond_paper"]["catching"]["world_models"]["neural_field"]
    assert wm["median"] == pytest.approx(ARM_LOSS[1]) and wm["n"] == 3


def test_training_precision_counts_every_trained_stage_of_the_finished_runs():
    bf16 = {"stages": {"field": {}}, "precision": "bfloat16"}
    metrics_by = {
        ("prediction", "ballistic", "neural_field"): {0: {"train": bf16}, 1: {"train": bf16}},
        ("prediction", "ballistic", "vae_lstm"): {0: {"train": {"stages": {"vae": {}, "lstm": {}}}}},  # before the key
        ("catching", "arm", "neural_field"): {
            0: {
                "world_model": {"train": bf16},
                "catch_predictor": {"train": bf16},
                "policy": {"train": {**bf16, "stages": {"policy": {}}}},
                "config": {"train": {"precision": "auto", "stages": 1}},
            }
        },
    }
    assert report.training_precisions(metrics_by) == {"bfloat16": 5, "float32": 2}
    assert report.training_precisions({}) == {}


def test_report_lists_the_standing_catching_diagnostics_per_seed(full):
    diag = full[2]["beyond_paper"]["catching"]["diagnostics"]
    assert diag["neural_field"]["P(catch) ball removed"] == {"0": 0.01, "1": 0.02, "2": 0.03}
    assert diag["physics"]["P(catch) ball removed"] == {}
    assert diag["vae_lstm"]["imagined - real"]["2"] == pytest.approx(0.2)
    md = full[1]["report"].read_text()
    assert "### Catching: standing diagnostics" in md
    assert "| neural field | 1 |" in md.lower() or "| Neural field | 1 |" in md


def test_catch_rate_correlations_are_scipys_spearman_over_the_seeds_with_both_values():
    from nfwm.analysis.experiments import MIN_SEEDS_FOR_P, diagnostic_correlations

    rate = {0: 0.7, 1: 0.2, 2: 0.66, 3: 0.8, 4: 0.59, 5: 0.91}
    auc = {0: 0.895, 1: 0.761, 2: 0.913, 3: 0.932, 4: 0.876, 5: float("nan")}  # seed 5 has no predictor value
    diagnostics = {
        "neural_field": {"catch rate": rate, "predictor AUC": auc, "action std policy": {s: 0.3 for s in rate}},
        "physics": {"catch rate": {0: 0.9, 1: 0.5}, "action std policy": {0: 0.3, 1: 0.2}},
    }
    corr = diagnostic_correlations(diagnostics)
    ref = scipy.stats.spearmanr([rate[s] for s in range(5)], [auc[s] for s in range(5)])
    assert MIN_SEEDS_FOR_P <= 5
    assert corr["neural_field"]["predictor AUC"] == {
        "rho": pytest.approx(ref.statistic),
        "p": pytest.approx(ref.pvalue),
        "n": 5,
    }
    assert math.isnan(corr["neural_field"]["action std policy"]["rho"])  # a constant column
    assert "P(catch) ball removed" not in corr["neural_field"]  # a column the runs lack
    two = corr["physics"]["action std policy"]  # too few seeds for rho and for p
    assert two["n"] == 2 and math.isnan(two["rho"]) and math.isnan(two["p"])


def test_report_gives_the_catch_rates_rank_correlation_with_the_diagnostics(full):
    corr = full[2]["beyond_paper"]["catching"]["diagnostic_correlations"]
    removed = corr["neural_field"]["P(catch) ball removed"]  # 0.01, 0.02, 0.03 against 0.80, 0.85, 0.90
    assert removed["n"] == 3 and removed["rho"] == pytest.approx(1.0)
    assert removed["p"] is None  # 3 seeds: no p from the t approximation (NaN, null in results.json)
    md = full[1]["report"].read_text()
    assert "### Catching: what the real catch rate tracks over seeds" in md
    assert "1, p = n/a (3)" in md


def test_the_correlated_columns_are_columns_of_the_standing_diagnostics():
    # diagnostic_correlations reads its columns by name: a renamed diagnostic must not drop out silently.
    from nfwm.analysis.experiments import CATCH_RATE_CORRELATES, DIAGNOSTICS

    assert {"catch rate", *CATCH_RATE_CORRELATES} <= {name for name, _ in DIAGNOSTICS}
