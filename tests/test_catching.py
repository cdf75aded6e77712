"""Experiment 2: frozen-simulator policy learning, the physics baseline, deployment and resume.

Everything runs on a tiny arm (15 x 40 frames, 8-step episodes) and tiny models, so the
gradients, the freezing, the episode protocol and the stage bookkeeping are checked
exactly without training anything to competence.
"""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
import torch

from catching_tiny import N_OBS, ROOT, SMALL, WORLD, tiny_config, tiny_preset, tiny_world
from nfwm.config import resolve
from nfwm.data import EVAL_EPISODES_SEED
from nfwm.experiments import catching
from nfwm.experiments.catching import stages
from nfwm.io import NfwmError, read_jsonl
from nfwm.models import build_model
from nfwm.models.catch_predictor import CatchPredictor
from nfwm.models.policy import PhysicsSimulator, Policy, PolicyController, PolicyTrainer, WorldModelSimulator, imagine
from nfwm.precision import can_compile, resolve_compile
from nfwm.worlds import arm, make_world
from nfwm.worlds.arm import ArmWorld


def tiny_parts(world, seed=0):
    """A tiny neural field, catch predictor and policy, and real episode starts."""
    torch.manual_seed(seed)
    field = build_model("neural_field", frame_shape=world.frame_shape, motor_dim=4, channels=4)
    predictor = CatchPredictor(world.frame_shape, **SMALL)
    policy = Policy(world.frame_shape, **SMALL)
    starts = catching.episode_starts(world, 4, seed=5, n_observed=N_OBS)
    return field, predictor, policy, starts


def trainer_for(world, field, predictor, policy, **kw):
    sim = PhysicsSimulator(world) if field is None else WorldModelSimulator(field)
    return PolicyTrainer(
        policy, sim, catching.hold_command(world.params), world.params.episode_steps, catch_predictor=predictor, **kw
    )


def snapshot(module):
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def policy_grads(trainer, starts):
    trainer.policy.zero_grad(set_to_none=True)
    loss, _ = trainer.stage_loss("policy", starts.frames, starts.states, N_OBS)
    loss.backward()
    return torch.cat([p.grad.flatten() for p in trainer.policy.parameters() if p.grad is not None])


# ---- the frozen simulator ---------------------------------------------------------------------


def test_policy_training_never_updates_the_world_model_or_the_catch_predictor(tmp_path, monkeypatch):
    world = tiny_world()
    field, predictor, policy, starts = tiny_parts(world)
    before_field, before_pred, before_policy = snapshot(field), snapshot(predictor), snapshot(policy)
    trainer = trainer_for(world, field, predictor, policy)
    optimisers = []

    class RecordingAdam(torch.optim.Adam):
        def __init__(self, params, **kw):
            super().__init__(params, **kw)
            optimisers.append(self)

    monkeypatch.setattr(torch.optim, "Adam", RecordingAdam)
    cfg = tiny_config("neural_field")
    scfg = catching.stage_config(
        cfg,
        "policy",
        dict(policy.hparams),
        steps=3,
        batch_size=2,
        lr=1e-2,
        grad_clip=1.0,
        n_train=4,
        seq_len=N_OBS + 1,
        eval_every=0,
        extra={},
        upstream="x",
    )
    stages.fit(trainer, scfg, tmp_path / "policy", starts, progress=False)

    in_optimiser = {id(p) for opt in optimisers for g in opt.param_groups for p in g["params"]}
    assert in_optimiser == {id(p) for p in policy.parameters()}
    for frozen in (field, predictor):
        assert not any(id(p) in in_optimiser for p in frozen.parameters())
        assert all(p.grad is None and not p.requires_grad for p in frozen.parameters())
        assert not frozen.training
    assert all(torch.equal(v, field.state_dict()[k]) for k, v in before_field.items())
    assert all(torch.equal(v, predictor.state_dict()[k]) for k, v in before_pred.items())
    assert any(not torch.equal(v, policy.state_dict()[k]) for k, v in before_policy.items())  # the policy did learn
    # The checkpoint holds the policy only.
    assert set(trainer.state_dict()) == {f"policy.{k}" for k in policy.state_dict()}


def test_the_policy_weights_do_not_depend_on_how_often_its_real_catch_rate_is_measured(tmp_path):
    """extra.policy.eval_every only samples the diagnostic curve: deploying the policy in the real
    simulator during training draws no randomness and changes no weight."""
    from nfwm import checkpoint

    weights = []
    for every in (1, 3):
        cfg = tiny_config("neural_field", [f"extra.policy.eval_every={every}", "extra.policy.steps=6"])
        catching.run(cfg, tmp_path / str(every), progress=False)
        weights.append(checkpoint.read(tmp_path / str(every) / "policy" / "checkpoint.pt")["model_state"])
        curve = [r for r in read_jsonl(tmp_path / str(every) / "policy" / "metrics.jsonl") if "eval" in r]
        assert [r["step"] for r in curve] == list(range(every, 7, every))
    assert weights[0].keys() == weights[1].keys()
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])


def test_policy_gradient_is_nonzero_and_flows_through_the_world_model():
    world = tiny_world()
    field, predictor, policy, starts = tiny_parts(world)
    trainer = trainer_for(world, field, predictor, policy, action_reg=0.0)
    seen = []

    def watch(module, inputs, out):
        if out.requires_grad:  # the observed steps under the hold command do not depend on the policy
            out.register_hook(lambda g: seen.append(g.abs().sum()))

    field.readout.register_forward_hook(watch)
    grads = policy_grads(trainer, starts)
    assert grads.abs().sum() > 0
    blind_steps = world.params.episode_steps - 1 - N_OBS
    assert len(seen) >= blind_steps and sum(seen) > 0  # gradient reached the field's predictions

    # The world model's motor input is the only way from the policy to the score: cut it, and
    # (with no action regulariser) the policy gets no gradient at all.
    step = field.step
    field.step = lambda state, frame, motor: step(state, frame, motor.detach())
    cut = policy_grads(trainer, starts)
    assert cut.abs().sum() == 0


@pytest.mark.parametrize("name, kwargs", [("vae_lstm", dict(hidden_dim=16)), ("conv_lstm", dict(hidden_channels=4))])
def test_every_world_model_can_train_a_policy(name, kwargs):
    world = tiny_world()
    _, predictor, policy, starts = tiny_parts(world)
    torch.manual_seed(1)
    model = build_model(name, frame_shape=world.frame_shape, motor_dim=4, **kwargs)
    if name == "vae_lstm":
        with torch.no_grad():  # its fresh head predicts "the latent stays put", blind to the motors
            model.head.weight.normal_(std=0.1)
    before = snapshot(model)
    grads = policy_grads(trainer_for(world, model, predictor, policy, action_reg=0.0), starts)
    assert grads.abs().sum() > 0
    assert all(p.grad is None for p in model.parameters())
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in before.items())


def test_physics_gradient_flows_through_the_true_simulator():
    seen = []

    class SpyArm(ArmWorld):
        def step(self, state, action):
            out = super().step(state, action)
            if out.requires_grad:
                out.register_hook(lambda g: seen.append(g.abs().sum()))
            return out

    world = tiny_world(SpyArm, catch_line_height_m=0.85)  # the ball reaches catching range within 8 steps
    _, predictor, policy, starts = tiny_parts(world)
    for scorer in ("catch_predictor", "soft_catch"):
        seen.clear()
        trainer = PolicyTrainer(
            policy,
            PhysicsSimulator(world),
            catching.hold_command(world.params),
            world.params.episode_steps,
            catch_predictor=predictor,
            scorer=scorer,
            soft_catch_fn=world.soft_catch_score,
            action_reg=0.0,
        )
        grads = policy_grads(trainer, starts)
        assert grads.abs().sum() > 0, scorer
        # Every state after the policy's first command (t = N_OBS - 1) passes gradient back.
        assert len(seen) == world.params.episode_steps - N_OBS and sum(seen) > 0, scorer
        assert all(p.grad is None for p in predictor.parameters())


def test_loss_is_minus_the_mean_predicted_catch_probability_plus_the_action_regulariser():
    world = tiny_world()
    field, predictor, policy, starts = tiny_parts(world)
    trainer = trainer_for(world, field, predictor, policy, action_reg=0.5)
    torch.manual_seed(0)
    loss, logs = trainer.stage_loss("policy", starts.frames, starts.states, N_OBS)
    out = trainer.rollout(starts.frames, starts.states, N_OBS)
    prob = torch.sigmoid(predictor(out["views"]))  # (B, T)
    reg = out["raw"][:, N_OBS - 1 :].pow(2).mean()
    assert torch.allclose(loss, -prob.mean() + 0.5 * reg)
    assert logs["catch_value"] == pytest.approx(prob.mean().item())
    # The hold command drives the steps whose frames the world model observes.
    hold = catching.hold_command(world.params)
    assert torch.equal(out["actions"][:, : N_OBS - 1], hold.expand(len(starts.frames), N_OBS - 1, 4))
    assert out["views"].shape == (4, world.params.episode_steps, *world.frame_shape)


def test_smoothness_term_is_the_mean_squared_change_of_the_driven_commands():
    world = tiny_world()
    field, predictor, policy, starts = tiny_parts(world)
    plain = trainer_for(world, field, predictor, policy, action_reg=0.5)
    smooth = trainer_for(world, field, predictor, policy, action_reg=0.5, smoothness_reg=2.0)
    base, _ = plain.stage_loss("policy", starts.frames, starts.states, N_OBS)
    loss, logs = smooth.stage_loss("policy", starts.frames, starts.states, N_OBS)
    a = smooth.rollout(starts.frames, starts.states, N_OBS)["actions"][:, N_OBS - 1 :]  # driven steps only
    jerk = (a[:, 1:] - a[:, :-1]).pow(2).mean()
    assert torch.allclose(loss, base + 2.0 * jerk) and logs["smoothness"] == pytest.approx(jerk.item())
    with pytest.raises(ValueError, match="smoothness_reg"):
        trainer_for(world, field, predictor, policy, smoothness_reg=-1.0)


def test_time_checkpointing_gives_the_same_gradient():
    world = tiny_world()
    field, predictor, policy, starts = tiny_parts(world)
    plain = policy_grads(trainer_for(world, field, predictor, policy), starts)
    segmented = policy_grads(trainer_for(world, field, predictor, policy, segment_steps=2), starts)
    assert torch.allclose(plain, segmented, atol=1e-6, rtol=1e-5)


def test_imagined_physics_episode_replays_the_real_one():
    """The physics simulator from a real start under the policy is the deployment episode, frame for frame."""
    world = tiny_world()
    _, _, policy, starts = tiny_parts(world)
    hold = catching.hold_command(world.params)
    with torch.no_grad():
        out = imagine(
            policy, PhysicsSimulator(world), starts.frames, starts.states, hold, N_OBS, world.params.episode_steps
        )
    real = catching.deploy(world, PolicyController(policy, hold, N_OBS), starts.states[:, 0])
    assert torch.allclose(out["views"], real.frames, atol=1e-6)
    assert torch.allclose(out["actions"], real.motors[:, :-1], atol=1e-6)
    assert torch.allclose(out["views"][:, :N_OBS], starts.frames[:, :N_OBS], atol=1e-6)


@pytest.mark.parametrize("simulator", ["physics", "neural_field", "vae_lstm"])
def test_a_bfloat16_policy_step_keeps_the_simulators_in_float32(simulator):
    """Under train.precision = "bfloat16" the policy's layers run in bfloat16, but every simulator
    takes float32 commands and the true physics integrates in float32."""
    world = tiny_world()
    field, predictor, policy, starts = tiny_parts(world)
    model = (
        None
        if simulator == "physics"
        else field
        if simulator == "neural_field"
        else build_model("vae_lstm", frame_shape=world.frame_shape, motor_dim=4, hidden_dim=16)
    )
    trainer = trainer_for(world, model, predictor, policy)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = trainer.rollout(starts.frames, starts.states, N_OBS)
        loss, _ = trainer.stage_loss("policy", starts.frames, starts.states, N_OBS)
    assert out["actions"].dtype == torch.float32 and torch.isfinite(loss)
    loss.backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in policy.parameters())
    if simulator == "physics":
        assert out["states"].dtype == torch.float32
        with torch.no_grad():  # the same commands in float32 give the same states to float32 rounding
            replay = world.simulate(
                len(starts.states),
                world.params.episode_steps,
                torch.Generator(),
                actions=torch.cat([out["actions"], out["actions"][:, -1:]], dim=1),
                state=starts.states[:, 0],
            )
        torch.testing.assert_close(out["states"], replay.states, rtol=1e-5, atol=1e-6)


# ---- deployment -------------------------------------------------------------------------------


def test_evaluation_episodes_are_fixed_and_shared():
    world = tiny_world()
    a = catching.evaluation_starts(world, 10)
    b = catching.evaluation_starts(make_world("arm", **WORLD), 10)
    assert torch.equal(a, b)
    assert torch.equal(a, arm.initial_state(world.params, 10, torch.Generator().manual_seed(EVAL_EPISODES_SEED)))
    assert not torch.equal(a, catching.evaluation_starts(world, 10, seed=0))


def test_scripted_controller_rate_in_the_deployment_path_matches_the_calibration():
    spec = importlib.util.spec_from_file_location("calibrate_catching", ROOT / "bench" / "calibrate_catching.py")
    calib = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(calib)
    world = make_world("arm", height=23, width=60)  # the paper's physics and episode length; a small render
    n = 24
    expected = calib.calibrate(n, EVAL_EPISODES_SEED, world.params)["scripted_catch_rate"]
    rollout = catching.deploy(world, arm.scripted_catch_controller(world.params), catching.evaluation_starts(world, n))
    assert catching.catch_rate(rollout) == expected
    assert expected > 0.5  # the comparison is not trivially 0 == 0


def test_exploratory_data_has_catches_and_misses():
    world = make_world("arm", height=23, width=60, dt_s=0.02, episode_steps=24, substeps=1)
    r = catching.exploratory_episodes(world, 48, seed=3, n_observed=N_OBS, s=catching.CatchPredictorSettings())
    rate = catching.catch_rate(r)
    assert 0.15 < rate < 0.7
    hold = catching.hold_command(world.params)
    assert torch.equal(r.motors[:, : N_OBS - 1], hold.expand(48, N_OBS - 1, 4))
    again = catching.exploratory_episodes(world, 48, seed=3, n_observed=N_OBS, s=catching.CatchPredictorSettings())
    assert torch.equal(r.states, again.states)


def test_settings_are_checked():
    with pytest.raises(NfwmError, match="extra.policy.stepz"):
        catching.settings(tiny_config("physics", ["extra.policy.stepz=3"]))
    with pytest.raises(NfwmError, match="extra.physics_scorer"):
        catching.settings(tiny_config("physics", ['extra.physics_scorer="oracle"']))
    with pytest.raises(NfwmError, match="arm world"):
        catching.check_config(resolve(tiny_preset(), "catching", "ballistic", "neural_field"))


def test_auc_equals_mann_whitney_u_over_pairs():
    from scipy.stats import mannwhitneyu

    g = torch.Generator().manual_seed(0)
    scores = torch.randn(40, generator=g).round(decimals=1)  # ties included
    positive = torch.rand(40, generator=g) < 0.4
    u = mannwhitneyu(scores[positive].numpy(), scores[~positive].numpy()).statistic
    assert catching.auc(scores, positive) == pytest.approx(u / (positive.sum().item() * (~positive).sum().item()))
    assert np.isnan(catching.auc(scores, torch.zeros(40, dtype=torch.bool)))


def test_catch_targets_are_caught_by_t_or_the_soft_catch_trace():
    world = tiny_world()
    s = catching.CatchPredictorSettings(mix_babble=0.0, mix_scripted=1.0, mix_offset=0.0, mix_hold=0.0)
    episodes = catching.exploratory_episodes(world, 8, 0, N_OBS, s)
    assert torch.equal(catching.catch_targets(world, episodes, "caught"), episodes.caught.float())
    soft = catching.catch_targets(world, episodes, "soft_catch")
    assert torch.equal(soft, world.soft_catch_trace(episodes.states))
    assert (soft[episodes.caught] == 1).all() and (soft >= episodes.caught.float()).all()
    cfg = resolve("quick", "catching", "arm", "neural_field", overrides=['extra.catch_predictor.target="soft"'])
    with pytest.raises(NfwmError, match="target must be one of"):
        catching.settings(cfg)


# ---- the catch predictor must look at the ball ------------------------------------------------


def test_counterfactual_and_ball_removed_replays_keep_the_motion_and_change_the_ball():
    world = make_world("arm", height=23, width=60, dt_s=0.02, episode_steps=24, substeps=1)
    s = catching.CatchPredictorSettings(counterfactual_balls=1, ball_removed_fraction=0.5)
    n = 16
    r = catching.predictor_episodes(world, n, seed=3, n_observed=N_OBS, s=s)
    base = catching.exploratory_episodes(world, n, seed=3, n_observed=N_OBS, s=s)
    assert len(r.frames) == n + n + n // 2
    assert torch.equal(r.states[:n], base.states)
    replay, removed = r[n : 2 * n], r[2 * n :]
    # The same commands and (the ball being massless) the same arm motion, another ball.
    assert torch.equal(replay.motors, base.motors) and torch.equal(removed.motors, base.motors[: n // 2])
    assert torch.allclose(replay.states[..., :4], base.states[..., :4])
    assert not torch.allclose(replay.states[:, 0, arm.BALL_X], base.states[:, 0, arm.BALL_X])
    # A removed ball is never caught, never drawn, and its soft target is 0.
    assert not removed.caught.any()
    assert float(removed.masks[:, :, 1].float().sum()) == 0.0
    assert float(catching.catch_targets(world, removed, "soft_catch").max()) < 1e-6
    # Deterministic given the seed.
    assert torch.equal(catching.predictor_episodes(world, n, seed=3, n_observed=N_OBS, s=s).states, r.states)


def test_a_smaller_target_sigma_scores_near_misses_lower():
    world = make_world("arm", height=23, width=60, dt_s=0.02, episode_steps=24, substeps=1, soft_catch_sigma_m=0.3)
    r = catching.exploratory_episodes(world, 32, seed=4, n_observed=N_OBS, s=catching.CatchPredictorSettings())
    wide, sharp = (catching.catch_targets(world, r, "soft_catch", sigma) for sigma in (0.0, 0.1))
    assert torch.equal(wide, catching.catch_targets(world, r, "soft_catch", 0.3))
    assert (sharp <= wide + 1e-6).all() and (sharp < wide - 1e-3).any()
    assert torch.equal(sharp[r.caught], wide[r.caught])  # a catch is 1 whatever sigma
    blend = catching.catch_targets(world, r, "soft_catch", 0.3, catch_weight=0.5)
    assert torch.allclose(blend, 0.5 * wide + 0.5 * r.caught.float())
    assert (blend[~r.caught] <= 0.5).all() and (blend[r.caught] == 1).all()


class _TimeOnly(torch.nn.Module):
    """A constructed predictor that ignores the frames: the same logits for any scene."""

    def forward(self, frames):
        B, T = frames.shape[:2]
        return torch.linspace(-2, 2, T).expand(B, T)


class _Brightness(torch.nn.Module):
    """A constructed predictor that reads the frames: the more there is drawn, the likelier a catch."""

    def forward(self, frames):
        return 0.2 * frames.flatten(2).sum(-1) - 4.0  # (B, T)


def test_ball_probe_detects_a_predictor_that_ignores_the_ball():
    world = tiny_world()
    episodes = catching.exploratory_episodes(world, 6, seed=1, n_observed=N_OBS, s=catching.CatchPredictorSettings())
    ignores = catching.ball_probe(_TimeOnly(), world, None, episodes, N_OBS, "cpu")
    assert ignores["final_prob_without_ball"] == pytest.approx(ignores["final_prob_with_ball"])
    assert ignores["final_prob_ratio"] == pytest.approx(1.0)
    looks = catching.ball_probe(_Brightness(), world, None, episodes, N_OBS, "cpu")
    assert looks["final_prob_without_ball"] < looks["final_prob_with_ball"]
    assert looks["value_without_ball"] < looks["value_with_ball"] and looks["final_prob_ratio"] < 0.99
    # Through a world model the probe compares its reconstructions of the two versions.
    field, *_ = tiny_parts(world)
    through = catching.ball_probe(_TimeOnly(), world, field.eval(), episodes, N_OBS, "cpu")
    assert through["final_prob_ratio"] == pytest.approx(1.0)


def test_views_in_bfloat16_are_float32_and_close_to_the_float32_views():
    """The catch predictor's data replays the world model in the training precision: bfloat16
    autocast changes the reconstructions by rounding only, and they are stored as float32."""
    world = tiny_world()
    episodes = catching.exploratory_episodes(world, 6, seed=1, n_observed=N_OBS, s=catching.CatchPredictorSettings())
    field, *_ = tiny_parts(world)
    field.eval().requires_grad_(False)
    exact = catching.views_of(field, episodes, N_OBS, "cpu")
    rounded = catching.views_of(field, episodes, N_OBS, "cpu", "bfloat16")
    assert rounded.dtype == exact.dtype == torch.float32 and rounded.shape == exact.shape
    assert torch.equal(rounded[:, 0], episodes.frames[:, 0])  # v_0 is the real frame in both
    assert not torch.equal(rounded, exact)  # bfloat16 did run
    assert ((rounded - exact) ** 2).mean() <= 1e-3 * (exact**2).mean()
    # The real frames of the physics baseline are the same in any precision.
    assert torch.equal(catching.views_of(None, episodes, N_OBS, "cpu", "bfloat16"), episodes.frames)


def test_action_diversity_is_zero_for_one_stereotyped_motion():
    motors = torch.rand(1, 10, 4).expand(5, 10, 4)
    assert catching.action_diversity(motors, N_OBS) == 0.0
    assert catching.action_diversity(torch.rand(5, 10, 4), N_OBS) > 0.05


def test_log_soft_catch_score_is_the_log_of_the_score_and_keeps_its_gradient_far_away():
    world = make_world("arm", height=23, width=60, dt_s=0.02, episode_steps=24, substeps=1, soft_catch_sigma_m=0.1)
    r = catching.exploratory_episodes(world, 32, seed=4, n_observed=N_OBS, s=catching.CatchPredictorSettings())
    score, log_score = world.soft_catch_score(r.states), world.soft_catch_log_score(r.states)
    near = score > 1e-30
    assert torch.allclose(torch.log(score[near]), log_score[near], atol=1e-4)
    assert (log_score[r.caught[:, -1]] == 0).all()
    # Far from the ball the score's gradient underflows; the log score's does not.
    states = r.states.clone().requires_grad_(True)
    far = states.clone()
    far_states = torch.cat([far[..., :4], far[..., 4:5] + 5.0, far[..., 5:]], dim=-1)  # every ball 5 m to the side
    (g_log,) = torch.autograd.grad(world.soft_catch_log_score(far_states).sum(), states)
    (g,) = torch.autograd.grad(world.soft_catch_score(far_states).sum(), states)
    assert float(g.abs().sum()) == 0.0 and float(g_log[..., :2].abs().sum()) > 0


def test_the_physics_policy_can_maximise_the_log_soft_score():
    world = tiny_world()
    _, _, policy, starts = tiny_parts(world)
    hold = catching.hold_command(world.params)
    trainer = PolicyTrainer(
        policy,
        PhysicsSimulator(world),
        hold,
        world.params.episode_steps,
        scorer="soft_catch",
        soft_catch_fn=world.soft_catch_score,
        soft_catch_log_fn=world.soft_catch_log_score,
        objective="final_log_prob",
        action_reg=0.0,
    )
    loss, logs = trainer.stage_loss("policy", starts.frames, starts.states, N_OBS)
    out = trainer.rollout(starts.frames, starts.states, N_OBS)
    assert torch.allclose(loss, -world.soft_catch_log_score(out["states"]).mean())
    assert logs["catch_value"] == pytest.approx(world.soft_catch_score(out["states"]).mean().item())
    with pytest.raises(ValueError, match="soft_catch_log_fn"):
        PolicyTrainer(
            policy,
            PhysicsSimulator(world),
            hold,
            8,
            scorer="soft_catch",
            soft_catch_fn=world.soft_catch_score,
            objective="mean_log_prob",
        )


def test_frame_skip_gives_the_head_the_frame_features_and_is_a_checked_setting():
    world = tiny_world()
    torch.manual_seed(0)
    policy = Policy(world.frame_shape, **SMALL, frame_skip=True)
    assert policy.head.in_features == SMALL["hidden_dim"] + SMALL["feature_dim"] and policy.hparams["frame_skip"]
    frames = torch.rand(3, *world.frame_shape)
    state, raw = policy.step_raw(policy.init_state(3), frames)
    features = policy.encoder(frames)
    assert torch.allclose(raw, policy.head(torch.cat([state, features], -1)))
    # Even with a GRU state that ignores the frame, the commands still depend on it.
    with torch.no_grad():
        policy.gru.weight_ih.zero_()
    _, raw = policy.step_raw(policy.init_state(3), frames)
    assert raw.std(0).sum() > 0
    assert catching.settings(tiny_config("physics", ["extra.policy.frame_skip=true"])).policy.frame_skip is True
    with pytest.raises(NfwmError, match="frame_skip must be true or false"):
        catching.settings(tiny_config("physics", ["extra.policy.frame_skip=1"]))


def test_a_leaky_encoder_still_passes_a_gradient_when_every_unit_is_pushed_below_zero():
    world = tiny_world()
    frames = torch.rand(4, *world.frame_shape)
    for slope, alive in ((0.0, False), (0.1, True)):
        torch.manual_seed(0)
        policy = Policy(world.frame_shape, **SMALL, negative_slope=slope)
        with torch.no_grad():
            policy.encoder.convs[0].bias.fill_(-100.0)  # the first layer dead for every frame
        _, raw = policy.step_raw(policy.init_state(4), frames)
        raw.sum().backward()
        assert (float(policy.encoder.convs[0].weight.grad.abs().sum()) > 0) == alive
    assert isinstance(Policy(world.frame_shape, **SMALL, negative_slope=0.1).encoder.convs[1], torch.nn.LeakyReLU)
    with pytest.raises(NfwmError, match="negative_slope"):
        catching.settings(tiny_config("physics", ["extra.policy.negative_slope=1.5"]))


@pytest.mark.slow
@pytest.mark.skipif(not can_compile(torch.device("cpu")), reason="torch.compile needs a C++ compiler")
def test_the_compiled_physics_simulator_matches_the_eager_one():
    """extra.policy.compile_physics: the compiled step and renderer give the eager frames, states and
    policy gradients up to rounding, gradients only where they are on, and evaluations stay eager."""
    world = tiny_world(catch_line_height_m=0.85)
    _, predictor, policy, starts = tiny_parts(world)
    eager, compiled = PhysicsSimulator(world), PhysicsSimulator(world, compile=True)
    assert eager.compiled is None and compiled.compiled is not None
    for scorer in ("catch_predictor", "soft_catch"):
        grads, rollouts = [], []
        for sim in (eager, compiled):
            trainer = PolicyTrainer(
                policy,
                sim,
                catching.hold_command(world.params),
                world.params.episode_steps,
                catch_predictor=predictor,
                scorer=scorer,
                soft_catch_fn=world.soft_catch_score,
            )
            grads.append(policy_grads(trainer, starts))
            rollouts.append(trainer.rollout(starts.frames, starts.states, N_OBS))
        assert grads[0].abs().sum() > 0
        assert torch.allclose(grads[1], grads[0], rtol=1e-4, atol=1e-6 * grads[0].abs().max()), scorer
        for key in ("views", "states"):
            assert torch.allclose(rollouts[1][key], rollouts[0][key], atol=1e-5), (scorer, key)
    calls = []
    compiled.compiled = lambda *a: calls.append(1) or compiled._advance(*a)
    with torch.no_grad():
        compiled.step(starts.states[:, 0], N_OBS, torch.zeros(len(starts.states), 4), N_OBS)
    assert calls == []  # without gradients: eager
    compiled.step(starts.states[:, 0], N_OBS, torch.zeros(len(starts.states), 4), N_OBS)
    assert calls == [1]


def test_compile_physics_resolves_auto_by_what_torch_can_compile_and_rejects_other_values(monkeypatch):
    cpu = torch.device("cpu")
    assert resolve_compile("on", cpu, "k") is True and resolve_compile("off", cpu, "k") is False
    monkeypatch.setenv("CXX", "/nonexistent/c++")
    assert can_compile(cpu) is False and resolve_compile("auto", cpu, "k") is False
    monkeypatch.setenv("CXX", "sh")  # any program on the PATH counts as the compiler
    assert can_compile(cpu) is True and resolve_compile("auto", cpu, "k") is True
    with pytest.raises(NfwmError, match="extra.policy.compile_physics='yes' is invalid"):
        resolve_compile("yes", cpu, "extra.policy.compile_physics")
    with pytest.raises(NfwmError, match="extra.policy.compile_physics"):
        catching.check_config(tiny_config("physics", ["extra.policy.compile_physics=yes"]))
    # The presets run the eager simulator: their reported numbers are its (docs/performance.md).
    for preset in ("quick", "paper"):
        for model in ("physics", "physics_predictor"):
            assert catching.check_config(resolve(preset, "catching", "arm", model)).policy.compile_physics == "off"


def _open_loop(policy: Policy, command: float) -> Policy:
    """The policy made to ignore its frames: the same command logits at every step of every episode."""
    with torch.no_grad():
        policy.head.weight.zero_()
        policy.head.bias.fill_(command)
    return policy


def test_transfer_gap_replays_the_imagined_plan_and_deploys_the_policy():
    world = tiny_world(catch_line_height_m=0.85)
    field, predictor, policy, _ = tiny_parts(world)
    field.eval().requires_grad_(False), predictor.eval().requires_grad_(False), policy.eval()
    starts = catching.evaluation_starts(world, 12, seed=3)
    reference = catching.exploratory_episodes(world, 6, seed=1, n_observed=N_OBS, s=catching.CatchPredictorSettings())
    out = catching.diagnostics.transfer_gap(world, field, predictor, policy, starts, N_OBS, reference)
    plan, real = out["rollouts"]["plan"], out["rollouts"]["real"]
    hold = catching.hold_command(world.params)
    assert torch.equal(plan.states[:, 0], starts) and torch.equal(real.states[:, 0], starts)
    assert torch.equal(plan.motors[:, : N_OBS - 1], hold.expand(12, N_OBS - 1, 4))
    # "real" is the deployment the run reports; the imagination is the world model's replay of the plan.
    deployed = catching.deploy(world, PolicyController(policy, hold, N_OBS), starts)
    assert torch.equal(real.caught, deployed.caught) and out["real_catch_rate"] == catching.catch_rate(deployed)
    imagined = torch.sigmoid(predictor(catching.views_of(field, plan, N_OBS, "cpu"))[:, -1])
    assert torch.allclose(imagined, out["per_episode"]["imagined_final_prob"], atol=1e-6)
    assert out["plan_catch_rate"] == catching.catch_rate(plan)
    for key in ("imagined_final_prob", "replayed_final_prob", "plan_blind_mse", "plan_blind_mse_on_ball_before_catch"):
        assert 0 <= out[key] <= 1, key
    assert 0 < out["reference_blind_mse_on_ball"] <= 1 and out["command_gap"] > 0
    assert 0 < out["reference_blind_mse_on_ball_before_catch"] <= 1
    assert 0 < out["plan_blind_mse_on_arm"] <= 1 and 0 < out["reference_blind_mse_on_arm"] <= 1


def test_transfer_gap_of_a_policy_that_ignores_its_frames_has_no_plan_real_difference():
    """An open-loop policy does in the world exactly what it planned in imagination: the whole gap
    between its imagined and real catches is then the world model's."""
    world = tiny_world(catch_line_height_m=0.85)
    field, predictor, policy, _ = tiny_parts(world)
    field.eval().requires_grad_(False), predictor.eval().requires_grad_(False)
    starts = catching.evaluation_starts(world, 12, seed=3)
    out = catching.diagnostics.transfer_gap(world, field, predictor, _open_loop(policy.eval(), 0.8), starts, N_OBS)
    plan, real = out["rollouts"]["plan"], out["rollouts"]["real"]
    assert torch.equal(plan.states, real.states) and out["command_gap"] == 0
    assert out["plan_catch_rate"] == out["real_catch_rate"]
    assert out["plan_caught_real_missed"] == out["plan_missed_real_caught"] == 0
    assert "reference_blind_mse_on_ball" not in out
