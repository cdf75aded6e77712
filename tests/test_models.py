"""World models: the neural field's equation, gating, locality and stability; the VAE-LSTM's
frozen second stage; the shared interface (shapes, protocol, validation, rebuild)."""

import pytest
import torch
from torch.nn import functional as F

from nfwm.models import MODELS, VAELSTM, NeuralField, blind_mse, build_model, count_parameters
from nfwm.models.neural_field import conv_gain_bound

BALLISTIC = dict(frame_shape=(1, 32, 32), motor_dim=0)
ARM = dict(frame_shape=(1, 45, 120), motor_dim=4)
ARM_NF = dict(channels=32)  # the paper's arm field


def sample(setting, batch=2, steps=6, seed=0):
    """Random frames (B, T, 1, H, W) in [0, 1] and, for the arm, motors (B, T, 4) with C in [0, 1], R in [-1, 1]."""
    g = torch.Generator().manual_seed(seed)
    frames = torch.rand(batch, steps, *setting["frame_shape"], generator=g)
    if not setting["motor_dim"]:
        return frames, None
    u = torch.rand(batch, steps, 4, generator=g)
    motors = torch.stack([u[..., 0], 2 * u[..., 1] - 1, u[..., 2], 2 * u[..., 3] - 1], dim=-1)  # C, R, C, R
    return frames, motors


def make(name, setting, **kwargs):
    torch.manual_seed(0)
    extra = ARM_NF if (name == "neural_field" and setting is ARM) else {}
    return build_model(name, **setting, **extra, **kwargs)


def reference_conv(x, weight):
    """Zero-padded 'same' cross-correlation written as a sum of shifted maps. x (C_in, H, W)."""
    c_out, c_in, k, _ = weight.shape
    r = k // 2
    H, W = x.shape[1:]
    padded = torch.zeros(c_in, H + 2 * r, W + 2 * r, dtype=x.dtype)
    padded[:, r : r + H, r : r + W] = x
    out = torch.zeros(c_out, H, W, dtype=x.dtype)
    for dy in range(k):
        for dx in range(k):
            shifted = padded[:, dy : dy + H, dx : dx + W]  # (C_in, H, W)
            out += torch.einsum("oi,ihw->ohw", weight[:, :, dy, dx], shifted)
    return out


# ---- the neural field's equation -------------------------------------------------------


def test_field_update_matches_hand_computed_case():
    field = NeuralField(frame_shape=(1, 3, 3), channels=1, kernel_size=3, input_kernel_size=1, dt_over_tau=0.5)
    with torch.no_grad():
        field.lateral.weight.zero_()
        field.lateral.weight[0, 0, 1, 1] = 0.5  # self-excitation
        field.lateral.weight[0, 0, 1, 2] = 1.0  # out[y, x] reads in[y, x + 1]
        field.input.weight.fill_(2.0)
        field.readout.weight.fill_(3.0)
        field.readout.bias.fill_(0.1)
    h0 = torch.zeros(1, 1, 3, 3)
    h0[0, 0, 1, 1] = 1.0
    h0[0, 0, 0, 0] = -1.0  # ReLU hides it from K; it only decays
    frame = torch.zeros(1, 1, 3, 3)
    frame[0, 0, 2, 2] = 1.0
    h1, pred = field.step(h0, frame, None)
    # h1 = h0 + 0.5 (-h0 + K * ReLU(h0) + W_in * I), by hand:
    expected = torch.tensor(
        [
            [-0.5, 0.0, 0.0],
            [0.5, 0.75, 0.0],  # [1, 0]: 0.5 * 1.0 * relu(h0)[1, 1]; [1, 1]: 1 + 0.5 (0.5 - 1)
            [0.0, 0.0, 1.0],
        ]
    )  # [2, 2]: 0.5 * 2.0 * I[2, 2]
    assert torch.allclose(h1[0, 0], expected, atol=1e-6)
    assert torch.allclose(pred[0, 0], 3.0 * expected + 0.1, atol=1e-6)


def test_field_update_matches_equation_with_random_weights_and_gating():
    torch.manual_seed(1)
    field = NeuralField(frame_shape=(1, 9, 11), motor_dim=2, channels=3, dt_over_tau=0.3).double()
    h = torch.randn(1, 3, 9, 11, dtype=torch.float64)
    frame = torch.rand(1, 1, 9, 11, dtype=torch.float64)
    motor = torch.tensor([[0.5, -2.0]], dtype=torch.float64)
    h1, pred = field.step(h, frame, motor)
    K, W_in = field.lateral.weight, field.input.weight
    tilde = h[0] + 0.3 * (-h[0] + reference_conv(F.relu(h[0]), K) + reference_conv(frame[0], W_in))
    expected = tilde * torch.tensor([0.5, -2.0, 1.0], dtype=torch.float64)[:, None, None]
    assert torch.allclose(h1[0], expected, atol=1e-10)
    W_out, b_out = field.readout.weight[0, :, 0, 0], field.readout.bias[0]
    assert torch.allclose(pred[0, 0], torch.einsum("c,chw->hw", W_out, expected) + b_out, atol=1e-10)


def test_gating_multiplies_exactly_the_first_M_channels():
    torch.manual_seed(2)
    gated = NeuralField(frame_shape=(1, 12, 12), motor_dim=3, channels=6)
    plain = NeuralField(frame_shape=(1, 12, 12), motor_dim=0, channels=6)
    plain.load_state_dict(gated.state_dict())
    h = torch.randn(4, 6, 12, 12)
    frame = torch.rand(4, 1, 12, 12)
    motor = torch.randn(4, 3)
    for f in (frame, None):
        hg, _ = gated.step(h, f, motor)
        hp, _ = plain.step(h, f, None)
        assert torch.equal(hg[:, 3:], hp[:, 3:])
        assert torch.allclose(hg[:, :3], motor[:, :, None, None] * hp[:, :3], rtol=1e-6, atol=0)
        assert not torch.allclose(hg[:, :3], hp[:, :3])


@pytest.mark.parametrize("steps", [1, 2, 4])
def test_information_moves_at_most_half_the_kernel_per_step(steps):
    torch.manual_seed(3)
    # A strong random kernel (gain 3) so the perturbation's influence is nowhere small by accident.
    field = NeuralField(frame_shape=(1, 33, 33), channels=4, kernel_init="random", init_gain=3.0).double()
    h0 = torch.rand(1, 4, 33, 33, dtype=torch.float64)
    bumped = h0.clone()
    bumped[0, 1, 16, 16] += 1.0
    a, b = h0, bumped
    for _ in range(steps):
        a, _ = field.step(a, None, None)
        b, _ = field.step(b, None, None)
    diff = (a - b).abs().amax(dim=1)[0]  # (H, W)
    ys, xs = torch.meshgrid(torch.arange(33), torch.arange(33), indexing="ij")
    reach = torch.maximum((ys - 16).abs(), (xs - 16).abs())  # Chebyshev distance, px
    assert diff[reach > 3 * steps].max() == 0.0
    assert diff[reach == 3 * steps].max() > 0.0  # and it does get that far


def test_conv_gain_bound_bounds_the_operator_norm():
    torch.manual_seed(4)
    weight = torch.randn(5, 5, 7, 7)
    bound = conv_gain_bound(weight, 16, 20)
    x = torch.randn(64, 5, 16, 20)
    ratio = F.conv2d(x, weight, padding=3).flatten(1).norm(dim=1) / x.flatten(1).norm(dim=1)
    assert ratio.max() <= bound
    # Power iteration on K^T K gets close to the bound: it is tight, not loose.
    v = torch.randn(1, 5, 16, 20)
    for _ in range(200):
        v = F.conv_transpose2d(F.conv2d(v, weight, padding=3), weight, padding=3)
        v = v / v.norm()
    assert F.conv2d(v, weight, padding=3).norm() > 0.9 * bound


@pytest.mark.parametrize("kernel_init", ["identity", "random"])
@pytest.mark.parametrize("setting", [BALLISTIC, ARM], ids=["ballistic", "arm"])
def test_fresh_field_activity_stays_bounded_over_a_40_step_blind_rollout(setting, kernel_init):
    model = make("neural_field", setting, kernel_init=kernel_init)
    frames, motors = sample(setting, batch=3, steps=44)
    _, states = model.rollout(frames, motors, n_observed=3, return_states=True)  # (B, 43, C, H, W)
    norms = states.flatten(2).norm(dim=2)  # (B, 43)
    blind = norms[:, 2:]  # after the last observed frame: 41 states
    assert torch.isfinite(states).all()
    assert (blind[:, 1:] <= blind[:, :-1] * (1 + 1e-5)).all()  # never grows
    assert (blind[:, -1] < blind[:, 0]).all()


# ---- VAE-LSTM stages ---------------------------------------------------------------------


@pytest.mark.parametrize("name", ["vae_lstm", "vae_lstm_pixel"])
@pytest.mark.parametrize("setting", [BALLISTIC, ARM], ids=["ballistic", "arm"])
def test_lstm_stage_leaves_the_vae_bit_identical(setting, name):
    model = make(name, setting)
    frames, motors = sample(setting, batch=2, steps=6)
    vae = {k: v.clone() for k, v in model.state_dict().items() if k.startswith(("encoder.", "decoder."))}
    lstm = {k: v.clone() for k, v in model.state_dict().items() if k.startswith(("lstm.", "head."))}
    opt = torch.optim.Adam(model.stage_parameters("lstm"), lr=1e-2)
    loss, logs = model.stage_loss("lstm", frames, motors, n_observed=3)
    opt.zero_grad()
    loss.backward()
    opt.step()
    after = model.state_dict()
    assert all(torch.equal(after[k], v) for k, v in vae.items())
    assert all(p.grad is None for p in list(model.encoder.parameters()) + list(model.decoder.parameters()))
    assert any(not torch.equal(after[k], v) for k, v in lstm.items())
    assert set(logs) == ({"latent_mse"} if name == "vae_lstm" else {"blind_mse"})


@pytest.mark.parametrize("setting", [BALLISTIC, ARM], ids=["ballistic", "arm"])
def test_default_lstm_stage_is_teacher_forced_next_latent_mse(setting):
    """The paper's LSTM stage: it reads the encoder's mean of every true frame and is scored on
    the next one's; decoding nothing, its loss does not depend on the decoder at all."""
    model = make("vae_lstm", setting)
    assert model.hparams["lstm_loss"] == "latent"
    with torch.no_grad():
        model.head.weight.normal_(0, 0.1)  # a head that moves the latent, so the LSTM's output shows
    frames, motors = sample(setting, batch=2, steps=6)
    loss, logs = model.stage_loss("lstm", frames, motors, n_observed=3)
    with torch.no_grad():
        z = model.encode(frames.flatten(0, 1)).unflatten(0, frames.shape[:2])  # (B, T, Z)
        state, z_hat = model.init_state(2), []
        for t in range(frames.shape[1] - 1):  # teacher forcing: the true latent at every step
            state = model.lstm_step(state, z[:, t], motors[:, t] if motors is not None else None)
            z_hat.append(state[2])
        expected = ((torch.stack(z_hat, 1) - z[:, 1:]) ** 2).mean()
    assert logs["latent_mse"] == pytest.approx(float(expected), rel=1e-5)
    assert loss.item() == pytest.approx(float(expected), rel=1e-5)
    with torch.no_grad():
        model.decoder.fc.weight.add_(1.0)  # the frozen decoder plays no part in the latent loss
    assert model.stage_loss("lstm", frames, motors, n_observed=3)[0].item() == pytest.approx(float(expected), rel=1e-5)
    with pytest.raises(ValueError, match="lstm_loss"):
        make("vae_lstm", setting, lstm_loss="frames")


def test_vae_stage_trains_only_the_vae():
    model = make("vae_lstm", BALLISTIC)
    frames, _ = sample(BALLISTIC, batch=2, steps=4)
    lstm = {k: v.clone() for k, v in model.state_dict().items() if k.startswith(("lstm.", "head."))}
    params = model.stage_parameters("vae")
    assert {id(p) for p in params} == {id(p) for p in [*model.encoder.parameters(), *model.decoder.parameters()]}
    before = [p.detach().clone() for p in params]
    opt = torch.optim.Adam(params, lr=1e-3)
    loss, logs = model.stage_loss("vae", frames, None, n_observed=3)
    opt.zero_grad()
    loss.backward()
    opt.step()
    assert all(torch.equal(model.state_dict()[k], v) for k, v in lstm.items())
    assert any(not torch.equal(p, b) for p, b in zip(params, before))
    assert logs["recon_mse"] > 0 and logs["kl"] >= 0


def test_stages_and_stage_parameters_partition_the_vae_lstm():
    model = make("vae_lstm", BALLISTIC)
    assert model.stages() == ["vae", "lstm"]
    vae, lstm = (set(map(id, model.stage_parameters(s))) for s in model.stages())
    assert not vae & lstm and vae | lstm == set(map(id, model.parameters()))
    with pytest.raises(ValueError, match="unknown stage"):
        model.stage_parameters("field")


# ---- the shared interface ------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(MODELS))
@pytest.mark.parametrize("setting", [BALLISTIC, ARM], ids=["ballistic", "arm"])
def test_step_and_rollout_shapes(name, setting):
    model = make(name, setting)
    _, H, W = setting["frame_shape"]
    frames, motors = sample(setting, batch=2, steps=5)
    state = model.init_state(2)
    state, pred = model.step(state, frames[:, 0], None if motors is None else motors[:, 0])
    assert pred.shape == (2, 1, H, W)
    state, pred = model.step(state, None, None if motors is None else motors[:, 1])  # blind
    assert pred.shape == (2, 1, H, W)
    preds = model.rollout(frames, motors, n_observed=3)
    assert preds.shape == (2, 4, 1, H, W) and torch.isfinite(preds).all()
    again, states = model.rollout(frames, motors, n_observed=3, return_states=True)
    assert torch.allclose(again, preds)
    assert states.shape[:2] == (2, 4)
    if name == "neural_field":
        assert states.shape == (2, 4, model.channels, H, W)


@pytest.mark.parametrize("name", sorted(MODELS))
@pytest.mark.parametrize("setting", [BALLISTIC, ARM], ids=["ballistic", "arm"])
def test_rollout_equals_stepping_and_never_looks_at_blind_frames(name, setting):
    model = make(name, setting)
    frames, motors = sample(setting, batch=2, steps=6)
    preds = model.rollout(frames, motors, n_observed=3)
    # Stepping by hand gives the same predictions.
    state, stepped = model.init_state(2), []
    for t in range(5):
        state, pred = model.step(state, frames[:, t] if t < 3 else None, None if motors is None else motors[:, t])
        stepped.append(pred)
    assert torch.allclose(torch.stack(stepped, 1), preds, atol=1e-5)
    # Frames from n_observed on never reach the model.
    changed = frames.clone()
    changed[:, 3:] = torch.rand_like(changed[:, 3:])
    assert torch.equal(model.rollout(changed, motors, n_observed=3), preds)
    # The first-step prediction depends on the first frame.
    changed = frames.clone()
    changed[:, 0] = 0.0
    assert not torch.allclose(model.rollout(changed, motors, n_observed=3)[:, 0], preds[:, 0])


def test_field_state_layout_is_channels_last_on_the_cpu_but_nchw_on_avx2_and_cuda(monkeypatch):
    from nfwm.models.neural_field import state_memory_format

    for capability, layout in [("AVX512", torch.channels_last), ("AVX2", torch.contiguous_format)]:
        monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda c=capability: c)
        assert state_memory_format(torch.device("cpu")) == layout, capability
        assert state_memory_format(torch.device("cuda")) == torch.contiguous_format


@pytest.mark.parametrize("setting", [BALLISTIC, ARM], ids=["ballistic", "arm"])
def test_field_state_stays_channels_last_on_the_cpu_and_the_layout_changes_nothing(setting, monkeypatch):
    # On a CPU that keeps the state channels_last (faster oneDNN convolutions there; this one is
    # told it is such a CPU), every update must keep that layout (a silent conversion would cost a
    # copy per step), and the predictions, states and gradients must be those of the plain
    # contiguous layout.
    monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: "AVX512")
    model = make("neural_field", setting)
    frames, motors = sample(setting, batch=2, steps=6)
    state = model.init_state(2)
    assert state.is_contiguous(memory_format=torch.channels_last)
    for t in range(5):
        state, _ = model.step(state, frames[:, t] if t < 3 else None, None if motors is None else motors[:, t])
        assert state.is_contiguous(memory_format=torch.channels_last), t
    preds, states = model.rollout(frames, motors, n_observed=3, return_states=True)
    loss = blind_mse(preds, frames, 3)
    grads = torch.autograd.grad(loss, list(model.parameters()))

    plain = make("neural_field", setting)
    init_state = plain.init_state
    plain.init_state = lambda batch, device=None: init_state(batch, device).contiguous()
    preds_c, states_c = plain.rollout(frames, motors, n_observed=3, return_states=True)
    assert plain.init_state(2).is_contiguous()
    grads_c = torch.autograd.grad(blind_mse(preds_c, frames, 3), list(plain.parameters()))
    assert torch.allclose(preds, preds_c, atol=1e-6) and torch.allclose(states, states_c, atol=1e-6)
    for g, g_c in zip(grads, grads_c):
        assert torch.allclose(g, g_c, rtol=1e-4, atol=1e-7)


@pytest.mark.parametrize("name", sorted(MODELS))
def test_motors_reach_the_prediction(name):
    model = make(name, ARM)
    frames, motors = sample(ARM, batch=2, steps=5)
    if name.startswith("vae_lstm"):  # its head starts at zero: give it weights so the LSTM's output shows
        torch.nn.init.normal_(model.head.weight, std=0.1)
    a = model.rollout(frames, motors, n_observed=2)
    b = model.rollout(frames, motors * 0.5, n_observed=2)
    assert not torch.allclose(a[:, 1:], b[:, 1:])


@pytest.mark.parametrize("name", sorted(set(MODELS) - {"vae_lstm"}))  # its last stage is on latents
def test_last_stage_loss_is_the_blind_mse_at_any_length(name):
    model = make(name, BALLISTIC)
    for steps in (4, 9):  # a curriculum may shorten the sequences
        frames, _ = sample(BALLISTIC, batch=2, steps=steps)
        stage = model.stages()[-1]
        loss, logs = model.stage_loss(stage, frames, None, n_observed=3)
        expected = blind_mse(model.rollout(frames, None, n_observed=3), frames, 3)
        assert loss.dim() == 0 and torch.isfinite(loss)
        assert logs["blind_mse"] == pytest.approx(expected.item(), rel=1e-5)
        assert expected.item() == pytest.approx(F.mse_loss(model.rollout(frames, None, 3)[:, 2:], frames[:, 3:]).item())


@pytest.mark.parametrize(
    "name, setting, low, high",
    [
        ("neural_field", BALLISTIC, 12_000, 14_500),  # paper: about 13K
        ("neural_field", ARM, 48_000, 54_000),  # paper: about 50K
        ("vae_lstm", BALLISTIC, 800_000, 900_000),  # paper: about 850K
        ("vae_lstm", ARM, 1_600_000, 1_800_000),  # paper: about 1.7M
        ("conv_lstm", BALLISTIC, 10_000, 60_000),  # tens of K
        ("conv_lstm", ARM, 10_000, 60_000),
    ],
)
def test_parameter_counts(name, setting, low, high):
    assert low <= count_parameters(make(name, setting)) <= high


@pytest.mark.parametrize("name", sorted(MODELS))
def test_rebuild_from_hparams(name):
    model = make(name, ARM)
    frames, motors = sample(ARM, batch=1, steps=4)
    clone = build_model(name, **model.hparams)
    clone.load_state_dict(model.state_dict())
    assert clone.hparams == model.hparams
    assert torch.equal(clone.rollout(frames, motors, 2), model.rollout(frames, motors, 2))


def test_unknown_model_name():
    with pytest.raises(ValueError, match="unknown model"):
        build_model("transformer")


@pytest.mark.parametrize("name", sorted(MODELS))
def test_bad_inputs_raise_value_error_naming_the_shape(name):
    model = make(name, ARM)
    frames, motors = sample(ARM, batch=2, steps=5)
    with pytest.raises(ValueError, match=r"\(B, T, 1, 45, 120\)"):
        model.rollout(frames[..., :100], motors, 3)  # wrong width
    with pytest.raises(ValueError, match=r"\(B, T, 1, 45, 120\)"):
        model.rollout(frames[:, 0], motors, 3)  # no time axis
    with pytest.raises(ValueError, match=r"\(B, T, 1, 45, 120\)"):
        model.rollout(frames.double(), motors, 3)  # wrong dtype
    with pytest.raises(ValueError, match=r"\(B=2, T=5, 4\)"):
        model.rollout(frames, motors[..., :3], 3)
    with pytest.raises(ValueError, match=r"\(B=2, T=5, 4\)"):
        model.rollout(frames, None, 3)  # the arm needs motors
    with pytest.raises(ValueError, match="n_observed"):
        model.rollout(frames, motors, 0)
    with pytest.raises(ValueError, match=r"\(B, 1, 45, 120\)"):
        model.step(model.init_state(2), frames[:, 0, :, :40], motors[:, 0])
    ballistic = make(name, BALLISTIC)
    with pytest.raises(ValueError, match="motor_dim=0"):
        ballistic.rollout(torch.rand(2, 5, 1, 32, 32), torch.rand(2, 5, 4), 3)


def test_identity_init_holds_activity_in_place():
    field = NeuralField(
        frame_shape=(1, 16, 16), channels=4, kernel_init="identity", init_noise=0.0, init_gain=0.99, dt_over_tau=1.0
    )
    h = torch.rand(1, 4, 16, 16)
    h1, _ = field.step(h, None, None)
    assert torch.allclose(h1, 0.99 * h, atol=1e-5)  # dt/tau = 1: h1 = K * ReLU(h) = 0.99 h
    assert conv_gain_bound(field.lateral.weight, 16, 16).item() == pytest.approx(0.99, rel=1e-4)


def test_bad_hyperparameters_raise_value_error():
    with pytest.raises(ValueError, match="kernel_size"):
        NeuralField(kernel_size=6)
    with pytest.raises(ValueError, match="dt_over_tau"):
        NeuralField(dt_over_tau=1.5)
    with pytest.raises(ValueError, match="kernel_init"):
        NeuralField(kernel_init="orthogonal")
    with pytest.raises(ValueError, match="channels"):
        NeuralField(motor_dim=4, channels=3)
    with pytest.raises(ValueError, match="frame_shape"):
        NeuralField(frame_shape=(3, 32, 32))
    with pytest.raises(ValueError, match="too small"):
        VAELSTM(frame_shape=(1, 4, 4))


def test_frame_encoder_channels_last_filters_compute_the_contiguous_function():
    """The encoder keeps its filters channels-last (a faster oneDNN kernel on the CPU): the same
    function and gradients as contiguous filters, and a state_dict that loads either way."""
    from nfwm.models.catch_predictor import CatchPredictor

    torch.manual_seed(0)
    fast = CatchPredictor((1, 23, 60))
    assert all(
        m.weight.is_contiguous(memory_format=torch.channels_last)
        for m in fast.encoder.convs
        if isinstance(m, torch.nn.Conv2d)
    )
    plain = CatchPredictor((1, 23, 60))
    plain.load_state_dict(fast.state_dict())
    plain.encoder.convs.to(memory_format=torch.contiguous_format)
    frames = torch.rand(3, 5, 1, 23, 60)  # (B, T, 1, H, W)
    labels = (torch.rand(3, 5) > 0.5).float()
    for m in (fast, plain):
        m.stage_loss("catch", frames, labels)[0].backward()
    torch.testing.assert_close(fast(frames), plain(frames), rtol=1e-5, atol=1e-6)
    for a, b in zip(fast.parameters(), plain.parameters()):
        torch.testing.assert_close(a.grad, b.grad, rtol=1e-4, atol=1e-6)
    again = CatchPredictor((1, 23, 60))
    again.load_state_dict(plain.state_dict())  # contiguous tensors into channels-last filters
    torch.testing.assert_close(again(frames), fast(frames))


def test_vae_channels_last_filters_compute_the_contiguous_function():
    """The VAE's encoder and decoder keep their filters channels-last (faster oneDNN kernels on
    the CPU): both stages' losses and gradients are those of contiguous filters, and a state_dict
    written with either layout loads into the other."""
    torch.manual_seed(0)
    fast = VAELSTM(frame_shape=(1, 23, 60), motor_dim=2, latent_dim=8, hidden_dim=16)
    layers = [*fast.encoder.convs, *fast.decoder.deconvs]
    convs = [m for m in layers if isinstance(m, (torch.nn.Conv2d, torch.nn.ConvTranspose2d))]
    assert len(convs) == 6
    assert all(m.weight.is_contiguous(memory_format=torch.channels_last) for m in convs)
    plain = VAELSTM(frame_shape=(1, 23, 60), motor_dim=2, latent_dim=8, hidden_dim=16)
    plain.load_state_dict(fast.state_dict())
    plain.encoder.convs.to(memory_format=torch.contiguous_format)
    plain.decoder.deconvs.to(memory_format=torch.contiguous_format)
    assert not plain.decoder.deconvs[0].weight.is_contiguous(memory_format=torch.channels_last)
    frames, motors = torch.rand(3, 6, 1, 23, 60), torch.rand(3, 6, 2)  # (B, T, 1, H, W), (B, T, M)
    for stage in fast.stages():
        for m in (fast, plain):
            m.zero_grad(set_to_none=True)
            torch.manual_seed(1)  # the VAE stage samples frames and the posterior
            m.stage_loss(stage, frames, motors, 3)[0].backward()
        for a, b in zip(fast.parameters(), plain.parameters()):
            if a.grad is not None:
                torch.testing.assert_close(a.grad, b.grad, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(fast.rollout(frames, motors, 3), plain.rollout(frames, motors, 3), rtol=1e-5, atol=1e-6)
    again = VAELSTM(frame_shape=(1, 23, 60), motor_dim=2, latent_dim=8, hidden_dim=16)
    again.load_state_dict(plain.state_dict())  # contiguous tensors into channels-last filters
    assert again.decoder.deconvs[0].weight.is_contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(again.rollout(frames, motors, 3), fast.rollout(frames, motors, 3))
