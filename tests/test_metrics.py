"""The measures on hand-made frames whose answers are known: centroids, displacements,
teleport rates, NaN handling, blind MSE, the trivial references and selectivity."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from nfwm.analysis import metrics


def blob_sequence(xs, ys, size=16, sigma=1.0):
    """(T, H, W) Gaussian blobs at the given centres (x = column, y = row)."""
    r = np.arange(size, dtype=np.float64)
    return np.stack([np.exp(-((r[None, :] - x) ** 2 + (r[:, None] - y) ** 2) / (2 * sigma**2)) for x, y in zip(xs, ys)])


def dot_sequence(points, size=16):
    """(T, H, W) frames with one unit pixel at each (x, y); None gives an empty frame."""
    frames = np.zeros((len(points), size, size))
    for t, p in enumerate(points):
        if p is not None:
            frames[t, p[1], p[0]] = 1.0
    return frames


# ---------------------------------------------------------------- centroids


def test_centroid_of_one_bright_pixel_is_its_column_and_row():
    frame = np.zeros((8, 10))
    frame[2, 7] = 0.5  # row 2, column 7
    np.testing.assert_allclose(metrics.centroids(frame), [7.0, 2.0])


def test_centroid_of_two_pixels_is_their_weighted_mean():
    frame = np.zeros((8, 8))
    frame[1, 1] = 1.0
    frame[5, 3] = 3.0
    np.testing.assert_allclose(metrics.centroids(frame), [(1 + 3 * 3) / 4, (1 + 3 * 5) / 4])


def test_negative_values_are_clipped_before_weighting():
    frame = np.zeros((8, 8))
    frame[4, 4] = 1.0
    frame[0, 0] = -5.0  # an undershoot far away must not drag the centre
    np.testing.assert_allclose(metrics.centroids(frame), [4.0, 4.0])


def test_empty_or_all_negative_frame_has_nan_centroid():
    frames = np.stack([np.zeros((6, 6)), -np.ones((6, 6))])
    assert np.isnan(metrics.centroids(frames)).all()


def test_centroids_batched_and_torch_match_numpy():
    rng = np.random.default_rng(0)
    frames = rng.random((3, 4, 9, 7))
    c = metrics.centroids(frames)
    assert c.shape == (3, 4, 2)
    np.testing.assert_allclose(metrics.centroids(torch.from_numpy(frames)), c)
    # one frame by hand
    w = frames[1, 2]
    np.testing.assert_allclose(
        c[1, 2], [(w.sum(0) * np.arange(7)).sum() / w.sum(), (w.sum(1) * np.arange(9)).sum() / w.sum()]
    )


@settings(max_examples=25, deadline=None)
@given(st.floats(4.0, 11.0), st.floats(4.0, 11.0))
def test_centroid_of_a_centred_gaussian_is_its_centre(x, y):
    # A blob well inside the frame is symmetric enough for the mean to hit the centre.
    np.testing.assert_allclose(metrics.centroids(blob_sequence([x], [y])[0]), [x, y], atol=1e-3)


# ---------------------------------------------------------------- displacements and teleports


def test_displacement_of_a_moving_blob():
    xs = [4.0, 5.0, 6.5, 6.5]
    ys = [4.0, 4.0, 6.5, 6.5]
    frames = blob_sequence(xs, ys)[None]  # (1, 4, H, W)
    d = metrics.displacements(frames)
    assert d.shape == (1, 3)
    np.testing.assert_allclose(d[0], [1.0, math.hypot(1.5, 2.5), 0.0], atol=1e-3)
    # a channel axis is accepted
    np.testing.assert_allclose(metrics.displacements(frames[:, :, None]), d)


def test_one_jump_of_five_pixels_in_one_of_two_sequences():
    smooth = dot_sequence([(2, 2), (3, 2), (4, 2), (5, 2)])
    jumpy = dot_sequence([(2, 8), (3, 8), (8, 8), (9, 8)])  # the middle step is 5 px
    d = metrics.displacements(np.stack([smooth, jumpy]))  # (2, 3)
    np.testing.assert_allclose(d, [[1, 1, 1], [1, 5, 1]])
    fm = metrics.failure_modes(d, threshold_px=3.0)
    assert fm["teleport_rate_sequence"] == 0.5
    assert fm["teleport_rate_frame"] == pytest.approx(1 / 6)
    assert fm["max"] == 5.0 and fm["median"] == 1.0
    assert fm["mean"] == pytest.approx(10 / 6)
    assert fm["p95"] == pytest.approx(np.percentile([1, 1, 1, 1, 5, 1], 95))
    assert (fm["n_steps"], fm["n_sequences"], fm["n_excluded_steps"]) == (6, 2, 0)


def test_a_step_exactly_at_the_threshold_is_not_a_teleport():
    fm = metrics.failure_modes(np.array([[3.0, 1.0]]), threshold_px=3.0)
    assert fm["teleport_rate_frame"] == 0.0 and fm["teleport_rate_sequence"] == 0.0


def test_empty_frames_are_excluded_from_every_count():
    # sequence 0: the blob vanishes at t = 2, both steps touching it are NaN
    seq0 = dot_sequence([(2, 2), (3, 2), None, (9, 2)])
    # sequence 1: empty throughout, no step can be counted
    seq1 = dot_sequence([None, None, None, None])
    d = metrics.displacements(np.stack([seq0, seq1]))
    assert np.isnan(d[0, 1:]).all() and np.isnan(d[1]).all() and d[0, 0] == 1.0
    fm = metrics.failure_modes(d)
    # the 6 px from (3, 2) to (9, 2) across the gap is not a step and not a teleport
    assert (fm["n_steps"], fm["n_sequences"], fm["n_excluded_steps"]) == (1, 1, 5)
    assert fm["teleport_rate_frame"] == 0.0 and fm["teleport_rate_sequence"] == 0.0
    assert fm["max"] == 1.0


def test_all_nan_gives_nan_statistics_and_zero_counts():
    fm = metrics.failure_modes(np.full((2, 3), np.nan))
    assert fm["n_steps"] == 0 and fm["n_sequences"] == 0
    for k in ("mean", "median", "p95", "max", "teleport_rate_frame", "teleport_rate_sequence"):
        assert math.isnan(fm[k])


# ---------------------------------------------------------------- loss and trivial references


def test_blind_mse_and_per_step():
    pred = np.zeros((2, 3, 1, 2, 2))
    target = np.zeros_like(pred)
    target[:, 1] = 1.0  # step 1 wrong everywhere by 1
    target[0, 2, 0, 0, 0] = 2.0  # one pixel of step 2 wrong by 2: 4 / (2 * 4) per step
    np.testing.assert_allclose(metrics.mse_per_step(pred, target), [0.0, 1.0, 0.5])
    assert metrics.blind_mse(pred, target) == pytest.approx((8 * 1 + 4) / pred.size)
    assert metrics.blind_mse(torch.from_numpy(pred), torch.from_numpy(target)) == metrics.blind_mse(pred, target)
    with pytest.raises(ValueError):
        metrics.blind_mse(pred, target[:, :2])


def test_float64_measures_equal_converting_the_inputs_first_bit_for_bit():
    """The squared errors and centroid weights are formed in float64 without float64 copies of
    the float32 inputs (non-contiguous views of them, as the experiments pass): the same values as
    converting both inputs first."""
    g = torch.Generator().manual_seed(0)
    pred = (torch.rand(6, 9, 1, 11, 13, generator=g) - 0.2)[:, 2:]  # negative values, a strided view
    true = torch.rand(6, 9, 1, 11, 13, generator=g)[:, 2:]
    p64, t64 = pred.numpy().astype(np.float64), true.numpy().astype(np.float64)
    err = (p64 - t64) ** 2
    assert np.array_equal(metrics.mse_per_step(pred.numpy(), true.numpy()), err.reshape(6, 7, -1).mean(axis=(0, 2)))
    assert metrics.blind_mse(pred.numpy(), true.numpy()) == float(np.mean(err))
    w = np.clip(p64[:, :, 0], 0.0, None)
    rows, cols = np.arange(11.0), np.arange(13.0)
    mass = w.sum(axis=(-2, -1))
    expected = np.stack([(w.sum(axis=-2) * cols).sum(-1) / mass, (w.sum(axis=-1) * rows).sum(-1) / mass], -1)
    assert np.array_equal(metrics.centroids(pred.numpy()[:, :, 0]), expected)


def test_trivial_references_on_hand_made_frames():
    frames = np.zeros((1, 4, 1, 2, 2))
    frames[0, 0, 0, 0, 0] = 1.0  # observed, not scored
    frames[0, 1, 0, 0, 0] = 0.5  # the last observed frame (n_observed = 2)
    frames[0, 2, 0, 0, 0] = 0.5  # blind: same as the last observed
    frames[0, 3, 0, 1, 1] = 1.0  # blind: moved
    ref = metrics.trivial_references(frames, n_observed=2)
    # empty frame: 0.25 + 1.0 over 2 frames of 4 pixels
    assert ref["empty_frame"] == pytest.approx(1.25 / 8)
    # holding the last observed: 0 at t = 2; at t = 3, 0.25 (pixel 0,0) + 1.0 (pixel 1,1)
    assert ref["last_observed"] == pytest.approx(1.25 / 8)
    frames[0, 3] = frames[0, 1]  # nothing moves: holding is perfect
    assert metrics.trivial_references(frames, 2)["last_observed"] == 0.0
    with pytest.raises(ValueError):
        metrics.trivial_references(frames, 4)


def test_empty_frame_reference_of_a_unit_gaussian_ball_is_about_0003():
    # A unit-height Gaussian ball of sigma 1 px on 32 x 32 scores pi sigma^2 / (H W) against an empty frame
    frames = blob_sequence([10.0, 11.0, 12.0, 13.0], [15.0] * 4, size=32)[None, :, None]
    ref = metrics.trivial_references(frames, n_observed=2)
    assert ref["empty_frame"] == pytest.approx(math.pi / 1024, rel=1e-3)


# ---------------------------------------------------------------- selectivity


def arm_ball_masks(n=3, size=8):
    arm = np.zeros((n, size, size), bool)
    ball = np.zeros((n, size, size), bool)
    arm[:, 5:, 2:6] = True
    ball[:, 0:2, 0:2] = True
    ball[:, 5, 2] = True  # the ball touches the hand: this pixel is in both masks
    return arm, ball


def test_selectivity_is_one_when_the_motor_maps_copy_the_reconstruction():
    rng = np.random.default_rng(1)
    arm, ball = arm_ball_masks()
    recon = rng.random((3, 8, 8)) + 0.1
    motor = np.stack([recon, 2 * recon, -recon], axis=1)  # (N, 3, H, W): scale and sign do not matter
    np.testing.assert_allclose(metrics.selectivity(motor, recon, arm, ball), [1.0, 1.0, 1.0])


def test_motor_map_only_on_the_arm_is_more_than_one_and_matches_the_formula():
    arm, ball = arm_ball_masks()
    recon = np.ones((3, 8, 8))
    motor = np.full((3, 2, 8, 8), 0.1)
    motor[:, 0][arm] = 1.0  # channel 0 high over the arm
    motor[:, 0, 5, 2] = 100.0  # the overlap pixel must be ignored
    sel = metrics.selectivity(motor, recon, arm, ball)
    assert sel[0] > 1
    assert sel[0] == pytest.approx((1.0 / 0.1) / (1.0 / 1.0))
    assert sel[1] == pytest.approx(1.0)
    assert metrics.overall_selectivity(sel) == pytest.approx((10.0 + 1.0) / 2)


def test_selectivity_pools_pixels_and_skips_frames_with_an_empty_mask():
    arm, ball = arm_ball_masks(n=2)
    ball[1] = False  # no ball in frame 1: it adds nothing to the ball means
    recon = np.ones((2, 8, 8))
    motor = np.ones((2, 1, 8, 8))
    motor[1] = 50.0  # frame 1 is bright everywhere
    # arm: pooled over both frames (the overlap pixel only exists in frame 0)
    arm_only = arm & ~ball
    motor_arm = (np.abs(motor[:, 0]) * arm_only).sum() / arm_only.sum()
    sel = metrics.selectivity(motor, recon, arm, ball)
    assert sel[0] == pytest.approx(motor_arm / 1.0)
    np.testing.assert_allclose(metrics.selectivity(torch.from_numpy(motor), torch.from_numpy(recon), arm, ball), sel)
