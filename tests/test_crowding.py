"""Experiment 4 (crowding): the two-ball world's sampling, the two-blob decomposition, the swap and merge
detectors on constructed tracks, a tiny run through the command line, and the report on its runs."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from cli_argv import NFWM, train_args
from nfwm.analysis import crowding as C
from nfwm.analysis import macros
from nfwm.config import resolve
from nfwm.experiments import check_buildable
from nfwm.io import NfwmError
from nfwm.presets import load_preset
from nfwm.sweep import grid
from nfwm.worlds import balls, make_world, render

TINY = [
    "train.steps=4",
    "data.n_train=8",
    "data.n_test=12",
    "data.seq_len=20",
    "data.world.episode_steps=20",
    "train.batch_size=4",
    "train.checkpoint_every=2",
    "train.horizon_ramp_steps=0",
    "train.warmup_steps=0",
]


# ---------------------------------------------------------------- the world


@pytest.mark.parametrize("share", [0.5, 0.25])
def test_the_world_hits_its_share_of_close_approaches(share):
    world = make_world("balls", close_share=share)
    p = world.params
    state = world.initial_state(512, torch.Generator().manual_seed(0))  # (512, 8)
    d = balls.distances(state, p)  # (512, T)
    close = (d[:, p.first_blind_step :] < p.close_px).any(dim=1)
    assert abs(close.float().mean().item() - share) <= 0.01
    assert (d[:, : p.first_blind_step] >= p.close_px).all(), "the balls are apart while observed"
    # A close approach falls inside its window, and the far sequences never come close.
    step = d.argmin(dim=1)
    lo, hi = p.first_blind_step + p.approach_margin_steps, p.episode_steps - 1 - p.approach_margin_steps
    assert ((step[close] >= lo) & (step[close] <= hi)).all()
    assert (d[~close] >= p.close_px).all()
    # The close ones are spread over [0, close_px), not stacked at one distance.
    dmin = d[close].min(dim=1).values
    assert dmin.min() < 0.5 and dmin.max() > 2.5
    assert torch.equal(balls.is_close(state, p), close)


def test_the_simulator_records_both_balls_and_their_closest_approach():
    world = make_world("balls")
    r = world.simulate(16, 50, torch.Generator().manual_seed(1))
    assert r.frames.shape == (16, 50, 1, 32, 32) and r.positions.shape == (16, 50, 2, 2)
    assert r.masks.shape == (16, 50, 2, 32, 32)
    dmin, step = balls.closest_approach(r.positions, 3)
    d = balls.distances(r.states[:, 0], world.params)[:, 3:]
    assert torch.allclose(dmin, d.min(dim=1).values, atol=1e-4) and (step >= 3).all()


def test_the_ballistic_world_is_unchanged():
    """Each ball of the two-ball world steps as the ballistic ball does."""
    from nfwm.worlds import ballistic

    s = make_world("balls").initial_state(8, torch.Generator().manual_seed(2))
    one = make_world("ballistic")
    nxt = balls.step(s, None, make_world("balls").params)
    assert torch.equal(nxt[:, :4], one.step(s[:, :4])) and torch.equal(nxt[:, 4:], one.step(s[:, 4:]))
    assert make_world("ballistic").params == ballistic.BallisticParams()


def test_bad_balls_parameters_are_named():
    from nfwm.worlds import ParamError

    with pytest.raises(ParamError, match="close_share"):
        make_world("balls", close_share=1.5)
    with pytest.raises(ParamError, match="approach_margin_steps"):
        make_world("balls", episode_steps=10, approach_margin_steps=5)


# ---------------------------------------------------------------- the measures


def frames_of(centres) -> np.ndarray:
    """Frames (..., 32, 32) of two balls at centres (..., 2, 2), drawn as the world draws them."""
    t = torch.as_tensor(np.asarray(centres), dtype=torch.float32)
    return render.union(render.points(t, 1.0, 32, 32), dim=-3).numpy()


def test_two_blobs_are_recovered_within_half_a_pixel_and_one_blob_is_a_merge():
    known = np.array([[[8.3, 10.7], [20.6, 18.2]], [[25.1, 5.4], [6.8, 24.9]], [[12.2, 14.6], [16.9, 13.1]]])
    pos, peaks, count = C.blobs(frames_of(known))
    assert (count == 2).all()
    for k in range(len(known)):  # the blobs in either order
        err = min(np.abs(pos[k] - known[k]).max(), np.abs(pos[k, ::-1] - known[k]).max())
        assert err < 0.5
    single = frames_of(np.array([[[15.2, 15.1], [15.6, 15.4]]]))  # two balls 0.5 px apart: one blob
    pos, peaks, count = C.blobs(single)
    assert count[0] == 1 and np.allclose(pos[0, 0], pos[0, 1]) and peaks[0, 1] == 0
    faint = frames_of(np.array([[[8.0, 8.0], [24.0, 24.0]]]))
    faint[0, 16:] *= 0.2  # the second ball at a fifth of the first: below MERGE_PEAK_FRACTION
    assert C.blobs(faint)[2][0] == 1
    assert C.blobs(np.zeros((1, 32, 32)))[2][0] == 0


def crossing(L: int = 21, bounce: bool = False, merge: bool = False):
    """Two balls passing head-on 2.5 px apart at step 10 (ball 0 from the left on row 15, ball 1 from the
    right on row 17.5), steps -1 (the last observed frame) to L - 1, and blobs (L, 2, 2) that follow them
    through, or bounce back at the approach (each blob returns the way it came), or are merged into one
    for the 3 steps around it. Returns truth (L + 1, 2, 2), blobs, counts (L,)."""
    t = np.arange(-1, L, dtype=float)
    truth = np.stack([np.c_[6 + t, 15 + 0 * t], np.c_[26 - t, 17.5 + 0 * t]], axis=1)  # (L + 1, 2, 2)
    blob = truth[1:].copy()
    if bounce:
        back = np.abs(t[1:] - 10)
        blob = np.stack([np.c_[16 - back, 15 + 0 * back], np.c_[16 + back, 17.5 + 0 * back]], axis=1)
    count = np.full(L, 2)
    if merge:
        count[9:12] = 1
        blob[9:12] = blob[9:12].mean(axis=1, keepdims=True)
    return truth, blob[:, ::-1].copy() if bounce else blob, count  # blobs come in no particular order


@pytest.mark.parametrize("bounce, merge", [(False, False), (True, False), (False, True)])
def test_the_swap_detector_on_constructed_tracks(bounce, merge):
    truth, blob, count = crossing(bounce=bounce, merge=merge)
    start, vel = truth[0][None], (truth[1] - truth[0])[None]
    tracks = C.track(blob[None], count[None], start, vel, close_px=3.0)
    follow = C.follows(tracks, truth[None, 1:], close_px=3.0)
    closest = np.array([10])
    assert (follow[0, :9] == 0).all(), "before the approach each track is on its own ball"
    assert follow[0, 10] == -1, "undefined while the true balls are under 3 px apart"
    assert (follow[0, 12:] == (1 if bounce else 0)).all()
    assert C.swaps(follow, closest)[0] == (1.0 if bounce else 0.0)
    # No defined step after the approach: no swap value.
    assert np.isnan(C.swaps(np.where(np.arange(21) > 10, -1, follow), closest))[0]


def test_sequence_measures_of_perfect_bouncing_and_merged_predictions():
    truth, _, _ = crossing(L=20)
    first = truth[:1] - [[[1, 0], [-1, 0]]]
    positions = np.concatenate([first - [[[1, 0], [-1, 0]]], first, truth], axis=0)  # (T = 23, 2, 2)
    frames = frames_of(positions)[None, :, None]  # (1, T, 1, 32, 32)
    perfect = C.sequence_measures(frames[:, 1:], frames, positions[None], 3, 3.0)
    assert perfect["blind_mse"][0] == 0 and perfect["swap"][0] == 0 and perfect["merge_rate"][0] == 0
    assert perfect["min_distance"][0] == pytest.approx(2.5) and perfect["closest_step"][0] == 13
    _, bounced, _ = crossing(L=20, bounce=True)
    pred = frames_of(np.concatenate([positions[1:3], bounced], axis=0))[None, :, None]  # (1, T - 1, 1, 32, 32)
    m = C.sequence_measures(pred, frames, positions[None], 3, 3.0)
    assert m["swap"][0] == 1 and m["merge_rate"][0] == 0
    one = frames_of(positions.mean(axis=1, keepdims=True).repeat(2, 1))[None, 1:, None]  # both balls on one spot
    assert C.sequence_measures(one, frames, positions[None], 3, 3.0)["merge_rate"][0] == 1


def test_binned_means_follow_the_documented_bins():
    d = np.array([0.5, 1.5, 2.5, 4.0, 7.0, 20.0, 0.2])
    v = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0, np.nan])
    means, counts = C.binned(v, d)
    assert means == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0] and counts == [1, 1, 1, 1, 1, 1]
    assert C.bin_labels() == ["[0, 1)", "[1, 2)", "[2, 3)", "[3, 6)", "[6, 12)", ">= 12"]


# ---------------------------------------------------------------- config, grid, pairing


def test_the_quick_grid_runs_crowding_with_experiment_1s_settings():
    quick = load_preset("quick")
    specs = grid(quick, experiments=["crowding"])
    assert {s.key for s in specs} == {f"crowding/balls/{m}/seed{k}" for m in C.CROWDING_MODELS for k in range(3)}
    assert not [s for s in grid({}) if s.experiment == "crowding"], "a preset without crowding_models runs none"
    for model in C.CROWDING_MODELS:
        a, b = resolve("quick", "crowding", "balls", model), resolve("quick", "prediction", "ballistic", model)
        assert (a.train, a.model, a.data.n_train, a.data.n_test) == (b.train, b.model, b.data.n_train, b.data.n_test)
        check_buildable(a)


def test_crowding_runs_only_on_the_balls_world():
    with pytest.raises(NfwmError, match="crowding experiment does not run on the ballistic world"):
        check_buildable(resolve("quick", "crowding", "ballistic", "neural_field"))


# ---------------------------------------------------------------- a tiny run and its report


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory):
    """Tiny crowding runs of the field (seeds 0 and 1) and the VAE-LSTM, through the command line."""
    root = tmp_path_factory.mktemp("crowding")
    env = {**os.environ, "NFWM_CACHE": str(root / "cache"), "OMP_NUM_THREADS": "1"}
    runs = root / "runs"
    for model, seed in (("neural_field", 0), ("neural_field", 1), ("vae_lstm", 0)):
        argv = train_args(runs, experiment="crowding", model=model, seed=seed, sets=TINY + ["train.threads=1"])
        proc = subprocess.run([*NFWM, *argv], capture_output=True, text=True, env=env, timeout=600)
        assert proc.returncode == 0, proc.stderr
    return runs, env


def test_a_tiny_crowding_run_through_the_command_line(tiny_runs):
    runs, env = tiny_runs
    run = runs / "crowding" / "balls" / "neural_field" / "seed0"
    m = json.loads((run / "metrics.json").read_text())
    assert m["experiment"] == "crowding" and m["world"] == "balls" and m["n_test"] == 12
    c = m["crowding"]
    assert c["bins_px"][:-1] == list(C.DISTANCE_BINS_PX[:-1]) and c["close"]["n"] + c["far"]["n"] == 12
    assert c["close"]["n"] == 6, "half of the test sequences pass close"
    with np.load(run / "crowding.npz") as z:
        assert z["min_distance"].shape == (12,) and set(C.MEASURES) <= set(z.files)
    with np.load(run / "rollouts.npz") as z:
        assert z["positions"].shape[2:] == (2, 2)
    # The world's episode must be the data's: one line naming the fix, nothing written.
    argv = train_args(runs / "bad", experiment="crowding", sets=[s for s in TINY if "episode_steps" not in s])
    proc = subprocess.run([*NFWM, *argv], capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 2 and "data.world.episode_steps=20" in proc.stderr
    assert proc.stderr.count("\n") == 1 and not (runs / "bad").exists()


def test_the_report_on_crowding_runs(tiny_runs, tmp_path):
    from nfwm.analysis import report

    runs, _ = tiny_runs
    paths = report.write_report(runs, tmp_path / "report", n_boot=50)
    doc = json.loads(paths["results"].read_text())
    crowd = doc["crowding"]
    assert list(crowd["models"]) == ["neural_field", "vae_lstm"]
    assert crowd["models"]["neural_field"]["seeds"] == [0, 1]
    assert {"truth", "pretrained_ballistic"} <= set(crowd["references"])
    assert crowd["references"]["truth"]["close"]["rel_mse"]["median"] == 0
    assert crowd["line"].startswith("Crowding: the neural field's blind error")
    ours = macros.parse_macros(paths["crowding_macros"].read_text())
    assert ours and all(n.startswith("crowding") and n not in macros.MACRO_SPECS for n in ours)
    assert "crowdingNFInterferenceMedian" in ours and "crowdingPretrainedNFCloseSwapRateMedian" in ours
    assert list(macros.parse_macros(paths["macros"].read_text())) == list(macros.MACRO_SPECS), "the paper's 107 alone"
    md = paths["report"].read_text()
    assert "## Crowding (Experiment 4, beyond the paper)" in md and crowd["line"] in md
    assert (tmp_path / "report" / "figures" / "crowding.png").exists()


def test_our_macro_writer_refuses_the_papers_names():
    with pytest.raises(KeyError):
        macros.render_own_macros({"ballisticNFPredLossMedian": ("loss", 0.1)})
    with pytest.raises(KeyError):
        macros.render_own_macros({"notOurs": ("loss", 0.1)})
    text = macros.render_own_macros({"crowdingA": ("percent", 0.5), "crowdingB": ("rate", None)})
    assert macros.parse_macros(text) == {"crowdingA": r"50.0\%", "crowdingB": macros.MISSING}


if __name__ == "__main__":
    sys.exit(pytest.main([__file__]))
