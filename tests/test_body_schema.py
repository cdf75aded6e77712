"""Experiment 3: selectivity of the motor-gated channels on synthetic rollouts with a known answer,
the step alignment of predictions and masks, the statistics over seeds, and clear gaps."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.stats

from nfwm.analysis import body_schema
from nfwm.io import NfwmError, atomic_savez, atomic_write_json
from test_report import ARM_LOSS, N_OBS, SELECTIVITY, T, arm_rollouts, build_runs, run_dir

CHANNELS = ("shoulder_C", "shoulder_R", "elbow_C", "elbow_R")


def write_seed(root, seed, arrays, loss=1e-3):
    d = run_dir(root, "catching", "arm", "neural_field", seed)
    atomic_savez(d / "rollouts.npz", **arrays)
    atomic_write_json(d / "metrics.json", {"catch_rate": 0.5, "world_model": {"test_blind_mse": loss}})
    return d


def test_selectivity_of_each_channel_is_the_designed_one(tmp_path):
    d = write_seed(tmp_path, 0, arm_rollouts([1.0, 3.0, 0.5, 2.0]))
    sel = body_schema.seed_selectivity(body_schema.load_rollouts(d))
    assert [sel[c] for c in CHANNELS] == pytest.approx([1.0, 3.0, 0.5, 2.0])
    assert sel["overall"] == pytest.approx(1.625)


def test_predictions_are_scored_against_the_masks_of_the_frame_they_predict(tmp_path):
    d = write_seed(tmp_path, 0, arm_rollouts([2.0, 2.0, 2.0, 2.0]))
    r = body_schema.load_rollouts(d)
    with np.load(d / "rollouts.npz") as z:
        masks = z["masks"]  # (k, T, 2, H, W)
    # Row for preds[:, t] uses the masks of frame t + 1, which move every step.
    assert np.array_equal(r["arm"][: T - 1], masks[0, 1:, 0]) and np.array_equal(r["ball"][: T - 1], masks[0, 1:, 1])
    assert r["recon"].shape == (2 * (T - 1), 6, 10) and r["motor"].shape == (2 * (T - 1), 4, 6, 10)


def test_blind_steps_only_leave_out_the_observed_phase(tmp_path):
    # Every channel is 2.0-selective while blind and 0.5-selective on the n_observed - 1 observed steps.
    d = write_seed(tmp_path, 0, arm_rollouts([2.0] * 4, observed_sel=0.5))
    blind = body_schema.seed_selectivity(body_schema.load_rollouts(d, steps="blind"))
    assert blind["overall"] == pytest.approx(2.0)
    # Pooled over all 7 steps: mean arm activity (2 x 0.2 x 0.5 + 5 x 0.2 x 2) / 7 over ball 0.1, recon ratio 2.
    everything = body_schema.seed_selectivity(body_schema.load_rollouts(d, steps="all"))
    n_o, n_b = N_OBS - 1, T - 1 - (N_OBS - 1)
    expected = ((n_o * 0.2 * 0.5 + n_b * 0.2 * 2.0) / (T - 1) / 0.1) / 2
    assert everything["overall"] == pytest.approx(expected)


def test_analyse_over_seeds_uses_the_papers_tests(tmp_path):
    root = build_runs(tmp_path)
    out = body_schema.analyse(root)
    overall = [np.mean(SELECTIVITY[s]) for s in (0, 1, 2)]
    assert out["n_seeds"] == 3 and out["missing"] == []
    assert [out["seeds"][s]["overall"] for s in (0, 1, 2)] == pytest.approx(overall)
    assert out["selectivity"]["median"] == pytest.approx(np.median(overall))
    w = scipy.stats.wilcoxon(np.array(overall) - 1, alternative="greater")
    assert out["vs_one"]["W"] == w.statistic and out["vs_one"]["p"] == pytest.approx(w.pvalue)
    r = scipy.stats.spearmanr([ARM_LOSS[s] for s in (0, 1, 2)], overall)
    assert out["loss_correlation"]["rho"] == pytest.approx(r.statistic)
    for i, ch in enumerate(CHANNELS):
        vals = [SELECTIVITY[s][i] for s in (0, 1, 2)]
        assert out[ch]["selectivity"]["std"] == pytest.approx(np.std(vals))
    # Fig. 6 shows the seed nearest the median overall selectivity: seed 1.
    fig = out["figure"]
    assert fig["seed"] == 1 and fig["maps"].shape == (4, 6, 10)
    assert fig["ball"].any() and fig["arm"].any() and not (fig["ball"] & fig["arm"]).any()
    assert fig["blind"] and fig["step"] >= N_OBS - 1  # a blind frame is preferred


def test_a_run_without_motor_channels_is_a_clear_gap(tmp_path):
    write_seed(tmp_path, 0, arm_rollouts([2.0, 2.0, 2.0, 2.0]))
    write_seed(tmp_path, 1, arm_rollouts([2.0, 2.0, 2.0, 2.0], with_channels=False))
    out = body_schema.analyse(tmp_path)
    assert out["n_seeds"] == 1 and list(out["seeds"]) == [0]
    assert len(out["missing"]) == 1 and "seed 1" in out["missing"][0] and "motor_channels" in out["missing"][0]
    assert out["selectivity"]["median"] == pytest.approx(2.0) and out["vs_one"]["p"] == pytest.approx(0.5)  # n = 1
    with pytest.raises(NfwmError, match="motor_channels"):
        body_schema.load_rollouts(run_dir(tmp_path, "catching", "arm", "neural_field", 1))


def test_no_runs_gives_nan_statistics_and_a_note(tmp_path):
    out = body_schema.analyse(tmp_path)
    assert out["n_seeds"] == 0 and out["figure"] is None
    assert np.isnan(out["selectivity"]["median"]) and "no finished run" in out["missing"][0]
