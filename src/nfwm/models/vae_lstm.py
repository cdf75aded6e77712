"""The VAE-LSTM baseline (Ha and Schmidhuber's World Models): a latent-vector world model.

    encoder:  frame (1, H, W) -> three 4x4 stride-2 convs (32, 64, 144 maps) -> dense -> mu, log var (32)
    LSTM:     [z_t, m_t] -> hidden (240) -> z^_{t+1} = z_t + dense(hidden)
    decoder:  z (32) -> dense -> three 4x4 stride-2 transposed convs -> frame (1, H, W), linear

Trained in two stages, as in the paper: first the VAE on single frames, then the
LSTM with the VAE frozen. The LSTM stage has two losses (`lstm_loss`):

    "latent"  the paper's (World Models'): teacher-forced next-latent MSE. The LSTM reads
              the encoder's mean latent of every true frame and predicts the next one,
              MSE(z^_{t+1}, mu(frame_{t+1})); no frame is decoded while training.
    "pixel"   the blind rollout's frame MSE through the frozen decoder (the `vae_lstm_pixel`
              variant): the LSTM feeds back its own latents and is scored on the decoded frames.

Stage "vae" has a goal (`stage_goal`): its reconstructions of held-out validation frames
must be sharp, an MSE at most `sharp_ratio` (0.1) times the empty frame's on the same frames.
A VAE that decodes the empty frame for every input (ratio 1) leaves the LSTM nothing to
predict, and on a small ball it does so for hundreds of steps on some seeds; the training
loop trains the stage on until it meets the goal (`train.goal_extend_steps`).

Either way a rollout reads the encoder's mean latent of the true frame while the model
observes (t < n_observed), then its own previous prediction, and decodes every predicted
latent with the frozen decoder: a blind rollout never touches a frame.

The dense layers between the flattened conv features and the latent are where
most parameters sit (about 850K at 32 x 32, 1.7M at 45 x 120): the contrast the
paper draws with the neural field's 13K-50K.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.func import functional_call
from torch.nn import functional as F

from .base import WorldModel, blind_mse

CONV_CHANNELS = (32, 64, 144)
LSTM_LOSSES = ("latent", "pixel")
"""The losses of the LSTM stage (see the module docstring)."""


def _conv_out(size: int) -> int:
    """Side after one 4x4, stride-2, padding-1 conv."""
    return (size + 2 - 4) // 2 + 1


class Encoder(nn.Module):
    def __init__(self, frame_shape: tuple[int, int, int], latent_dim: int):
        super().__init__()
        layers, c_in = [], frame_shape[0]
        for c in CONV_CHANNELS:
            layers += [nn.Conv2d(c_in, c, 4, stride=2, padding=1), nn.ReLU()]
            c_in = c
        # Filters in channels-last layout, as the frame encoder's (nfwm.models.catch_predictor):
        # oneDNN's NHWC kernels run the VAE's training steps faster on the CPU
        # (docs/performance.md); the function is the same.
        self.convs = nn.Sequential(*layers).to(memory_format=torch.channels_last)
        self.sizes = [tuple(frame_shape[1:])]  # (H, W) before each conv, then the final one
        for _ in CONV_CHANNELS:
            h, w = self.sizes[-1]
            self.sizes.append((_conv_out(h), _conv_out(w)))
        h, w = self.sizes[-1]
        if min(h, w) < 1:
            raise ValueError(
                f"frames of shape {frame_shape} are too small for the VAE's 3 stride-2 convs (need H, W >= 8)"
            )
        self.flat = c_in * h * w
        self.mu = nn.Linear(self.flat, latent_dim)
        self.log_var = nn.Linear(self.flat, latent_dim)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        f = self.convs(x).flatten(1)  # (N, flat)
        return self.mu(f), self.log_var(f)  # (N, Z), (N, Z)


class Decoder(nn.Module):
    def __init__(self, encoder: Encoder, latent_dim: int):
        super().__init__()
        self.sizes = encoder.sizes
        self.fc = nn.Linear(latent_dim, encoder.flat)
        chans = list(CONV_CHANNELS[::-1]) + [1]  # 144 -> 64 -> 32 -> 1
        deconvs = (nn.ConvTranspose2d(a, b, 4, stride=2, padding=1) for a, b in zip(chans, chans[1:]))
        self.deconvs = nn.ModuleList(deconvs).to(memory_format=torch.channels_last)  # as the encoder's

    def forward(self, z: Tensor) -> Tensor:
        h, w = self.sizes[-1]
        x = F.relu(self.fc(z)).view(z.shape[0], CONV_CHANNELS[-1], h, w)  # (N, 144, h, w)
        for i, deconv in enumerate(self.deconvs):
            # output_size undoes the encoder's floor division exactly (45 -> 22 -> 11 -> 5 -> 11 -> 22 -> 45).
            x = deconv(x, output_size=self.sizes[-2 - i])
            if i < len(self.deconvs) - 1:
                x = F.relu(x)
        # A linear output (like the neural field's readout): a sigmoid saturates on the
        # empty background and its vanishing gradient left the decoder stuck at the empty frame.
        return x  # (N, 1, H, W)


class VAELSTM(WorldModel):
    """Conv VAE to a `latent_dim` latent, an LSTM over latents (and motors), decoder back to frames."""

    name = "vae_lstm"

    def __init__(
        self,
        frame_shape: tuple[int, int, int] = (1, 32, 32),
        motor_dim: int = 0,
        latent_dim: int = 32,
        hidden_dim: int = 240,
        beta: float = 1e-3,
        lstm_loss: str = "latent",
        vae_frames_per_sequence: int = 4,
        sharp_ratio: float = 0.1,
    ):
        """
        frame_shape: (1, H, W) of the frames (H, W >= 8).
        motor_dim: M, motor commands fed to the LSTM beside the latent.
        latent_dim: size of the VAE latent (32 in the paper).
        hidden_dim: LSTM hidden size.
        beta: stage "vae" loss = MSE per pixel + beta * KL(q(z|x) || N(0, I)) / (H W),
            i.e. beta weighs KL nats per pixel against squared error per pixel.
        lstm_loss: stage "lstm": "latent" (teacher-forced next-latent MSE, the paper's) or "pixel"
            (the blind rollout's frame MSE through the frozen decoder).
        vae_frames_per_sequence: stage "vae" trains on this many frames drawn at random from each
            sequence (0: every frame). Frames of one sequence are nearly alike, so a few per
            sequence cost a fraction of the time for the same reconstruction.
        sharp_ratio: the goal of stage "vae": held-out reconstruction MSE at most this times the
            empty frame's (0: no goal, the stage runs train.steps).
        """
        super().__init__(frame_shape, motor_dim)
        for name, v in (("latent_dim", latent_dim), ("hidden_dim", hidden_dim)):
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        if not beta >= 0:
            raise ValueError(f"beta must be >= 0, got {beta!r}")
        if lstm_loss not in LSTM_LOSSES:
            raise ValueError(f"lstm_loss must be one of {LSTM_LOSSES}, got {lstm_loss!r}")
        if not isinstance(vae_frames_per_sequence, int) or vae_frames_per_sequence < 0:
            raise ValueError(f"vae_frames_per_sequence must be an integer >= 0, got {vae_frames_per_sequence!r}")
        if not 0 <= sharp_ratio < 1:
            raise ValueError(f"sharp_ratio must be in [0, 1), got {sharp_ratio!r}")
        self.hparams = dict(
            frame_shape=self.frame_shape,
            motor_dim=motor_dim,
            latent_dim=latent_dim,
            hidden_dim=hidden_dim,
            beta=beta,
            lstm_loss=lstm_loss,
            vae_frames_per_sequence=vae_frames_per_sequence,
            sharp_ratio=sharp_ratio,
        )
        self.latent_dim, self.hidden_dim, self.beta, self.lstm_loss = latent_dim, hidden_dim, float(beta), lstm_loss
        self.vae_frames_per_sequence, self.sharp_ratio = vae_frames_per_sequence, float(sharp_ratio)
        self.encoder = Encoder(self.frame_shape, latent_dim)
        self.decoder = Decoder(self.encoder, latent_dim)
        self.lstm = nn.LSTMCell(latent_dim + motor_dim, hidden_dim)
        self.head = nn.Linear(hidden_dim, latent_dim)
        # Start as "the latent stays put": the LSTM only has to learn the change.
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    # ---- VAE -------------------------------------------------------------------------
    def encode(self, frames: Tensor) -> Tensor:
        """Mean latent of frames (N, 1, H, W) -> (N, Z)."""
        return self.encoder(frames)[0]

    def decode(self, z: Tensor) -> Tensor:
        """Frames (N, 1, H, W) from latents (N, Z)."""
        return self.decoder(z)

    @torch.no_grad()
    def reconstruction(self, frames: Tensor, batch: int = 512) -> dict:
        """Held-out reconstruction of frames (N, T, 1, H, W): the MSE of decode(encode(frame)) over
        every frame, the empty frame's MSE on the same frames, and their ratio (small: sharp; 1: the
        VAE draws nothing). Runs in eval mode, in the weights' precision, and restores the mode."""
        was_training = self.training
        self.eval()
        flat = frames.flatten(0, 1)  # (N T, 1, H, W)
        device, sq = next(self.parameters()).device, 0.0
        for i in range(0, len(flat), batch):
            x = flat[i : i + batch].to(device)
            sq += float(((self.decode(self.encode(x)).float() - x) ** 2).sum())
        self.train(was_training)
        mse, empty = sq / flat.numel(), float((flat**2).mean())
        return {"mse": mse, "empty_frame_mse": empty, "ratio": mse / empty if empty > 0 else float("nan")}

    def vae_loss(self, frames: Tensor) -> tuple[Tensor, dict]:
        """Per-frame reconstruction MSE + beta * KL / (H W) over frames (N, 1, H, W)."""
        mu, log_var = self.encoder(frames)  # (N, Z)
        z = mu + torch.randn_like(mu) * (0.5 * log_var).exp()  # reparameterised sample
        recon = F.mse_loss(self.decoder(z), frames)
        kl = 0.5 * (mu.pow(2) + log_var.exp() - 1.0 - log_var).sum(1).mean()  # nats per frame
        _, H, W = self.frame_shape
        loss = recon + self.beta * kl / (H * W)
        return loss, {"recon_mse": recon.item(), "kl": kl.item()}

    # ---- the interface -----------------------------------------------------------------
    def init_state(self, batch: int, device=None):
        zeros = torch.zeros(batch, self.hidden_dim, device=device, dtype=self._dtype())
        # (LSTM h, LSTM c, the latent predicted for the next step)
        return zeros, zeros.clone(), torch.zeros(batch, self.latent_dim, device=device, dtype=self._dtype())

    def analysis_state(self, state) -> Tensor:
        return state[2]  # (B, Z): the predicted next latent

    def lstm_step(self, state, z: Tensor, motor: Tensor | None):
        """Advance the LSTM on latent z (B, Z); returns the new state (its [2] is z^_{t+1})."""
        h, c, _ = state
        x = z if not self.motor_dim else torch.cat([z, motor], dim=1)  # (B, Z + M)
        h, c = self.lstm(x, (h, c))
        return h, c, z + self.head(h)

    def step(self, state, frame: Tensor | None, motor: Tensor | None):
        B = state[0].shape[0]
        self.check_frame(frame, B)
        self.check_motor(motor, B)
        z = self.encode(frame) if frame is not None else state[2]  # (B, Z)
        state = self.lstm_step(state, z, motor)
        return state, self.decode(state[2])  # (B, 1, H, W)

    def latent_rollout(self, frames: Tensor, motors: Tensor | None, n_observed: int) -> tuple[Tensor, Tensor]:
        """(latents (B, n, Z) of the n = min(n_observed, T-1) observed frames, predicted latents (B, T-1, Z));
        z^[:, t] predicts the latent of frames[:, t+1].

        Only the observed frames are encoded: the blind steps feed back their own prediction,
        so the later frames are never needed (encoding all 50 of them, as this did before,
        cost the LSTM stage 0.324 -> 0.288 s per step, docs/performance.md). The encoder runs
        under no_grad: nothing here trains the VAE.
        """
        B, T = frames.shape[:2]
        n_in = min(n_observed, T - 1)
        with torch.no_grad():
            z_seen = self.encode(frames[:, :n_in].flatten(0, 1)).unflatten(0, (B, n_in))  # (B, n_in, Z)
        state = self.init_state(B, frames.device)
        z_hat = []
        for t in range(T - 1):
            z = z_seen[:, t] if t < n_in else state[2]  # observe, then feed back
            state = self.lstm_step(state, z, motors[:, t] if self.motor_dim else None)
            z_hat.append(state[2])
        return z_seen, torch.stack(z_hat, dim=1)  # (B, n_in, Z), (B, T-1, Z)

    def rollout(self, frames: Tensor, motors: Tensor | None = None, n_observed: int = 3, return_states: bool = False):
        # WorldModel.rollout's protocol, with encoder and decoder batched over time.
        B, T = self.check_inputs(frames, motors, n_observed)
        _, z_hat = self.latent_rollout(frames, motors, n_observed)
        preds = self.decode(z_hat.flatten(0, 1)).unflatten(0, (B, T - 1))  # (B, T-1, 1, H, W)
        return (preds, z_hat) if return_states else preds

    # ---- two-stage training --------------------------------------------------------------
    def stages(self) -> list[str]:
        return ["vae", "lstm"]

    def stage_parameters(self, stage: str) -> list[nn.Parameter]:
        self._check_stage(stage)
        if stage == "vae":
            return list(self.encoder.parameters()) + list(self.decoder.parameters())
        return list(self.lstm.parameters()) + list(self.head.parameters())

    def stage_goal(self, stage: str, frames: Tensor) -> dict | None:
        """Stage "vae": sharp reconstructions of the validation frames (N, T, 1, H, W), ratio <= sharp_ratio."""
        self._check_stage(stage)
        if stage != "vae" or self.sharp_ratio == 0:
            return None
        ratio = self.reconstruction(frames)["ratio"]
        return {
            "measure": "reconstruction_ratio",
            "value": ratio,
            "target": self.sharp_ratio,
            "met": ratio <= self.sharp_ratio,
        }

    def shared_stage(self, stage: str) -> dict | None:
        """Stage "vae" is the same in both LSTM losses (`lstm_loss` decides the LSTM stage only, and
        the model is built the same way): the latent and pixel variants share it."""
        self._check_stage(stage)
        if stage != "vae":
            return None
        return {"model": "vae_lstm", "hparams": {k: v for k, v in self.hparams.items() if k != "lstm_loss"}}

    def stage_loss(self, stage: str, frames: Tensor, motors: Tensor | None, n_observed: int):
        """Stage "vae": the VAE loss over frames drawn from each sequence. Stage "lstm", the VAE frozen:
        the teacher-forced next-latent MSE ("latent") or the blind rollout's frame MSE ("pixel")."""
        self._check_stage(stage)
        B, T = self.check_inputs(frames, motors, n_observed)
        if stage == "vae":
            k = self.vae_frames_per_sequence
            if 0 < k < T:
                pick = torch.rand(B, T, device=frames.device).argsort(dim=1)[:, :k]  # (B, k) distinct steps
                frames = frames[torch.arange(B, device=frames.device)[:, None], pick]  # (B, k, 1, H, W)
            return self.vae_loss(frames.flatten(0, 1))
        if self.lstm_loss == "latent":
            latent = self.teacher_forced_latent_mse(frames, motors)
            return latent, {"latent_mse": latent.item()}
        _, z_hat = self.latent_rollout(frames, motors, n_observed)
        # The frame loss flows back through the decoder to the LSTM, but with the
        # decoder's weights detached: they receive no gradient and stay frozen.
        frozen = {k: v.detach() for k, v in self.decoder.named_parameters()}
        preds = functional_call(self.decoder, frozen, (z_hat.flatten(0, 1),)).unflatten(0, (B, T - 1))
        frame = blind_mse(preds, frames, n_observed)
        return frame, {"blind_mse": frame.item()}

    def teacher_forced_latent_mse(self, frames: Tensor, motors: Tensor | None) -> Tensor:
        """MSE(z^_{t+1}, mu(frame_{t+1})) over t < T-1, the LSTM reading mu(frame_t) at every step."""
        B, T = frames.shape[:2]
        with torch.no_grad():  # the frozen encoder: the targets and inputs carry no gradient
            z_true = self.encode(frames.flatten(0, 1)).unflatten(0, (B, T))  # (B, T, Z)
        state = self.init_state(B, frames.device)
        z_hat = []
        for t in range(T - 1):
            state = self.lstm_step(state, z_true[:, t], motors[:, t] if self.motor_dim else None)
            z_hat.append(state[2])
        return F.mse_loss(torch.stack(z_hat, dim=1), z_true[:, 1:].to(state[2].dtype))  # (B, T-1, Z) each


class VAELSTMPixel(VAELSTM):
    """The VAE-LSTM with the pixel-loss LSTM stage (`lstm_loss="pixel"`): the LSTM is trained on
    the blind rollout's decoded frames, the loss the paper reports for its models."""

    name = "vae_lstm_pixel"
    first_stage_of = "vae_lstm"
    """The model whose runs train this model's first stage bit for bit (`shared_stage`): a sweep
    runs this model's runs after the others, so that each can take its VAE from the stage cache."""

    def __init__(self, *args, lstm_loss: str = "pixel", **kwargs):
        super().__init__(*args, lstm_loss=lstm_loss, **kwargs)
