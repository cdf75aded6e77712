"""The state of one viewer connection: which world and model, the episode, and what to show.

Pure Python and torch, no server: `validate` turns a client's text into a checked message,
`Session.handle` applies it, `Session.advance` runs one step and `Session.frame_message` packs
what the page draws. The app (`nfwm.serve.app`) only moves these over the socket.

Episodes follow the experiments' observation protocol: the model sees the true frames
0 .. n_observed - 1 and predicts every later frame blind (with the motor commands, on the arm).

    ball, puck   "launch" sets the start (x, y as fractions of the field, vx, vy in px/step);
                 the episode runs the `steps` states its models were trained on.
    arm          "drop" draws a start from the world (the arm near rest, a ball about to fall);
                 before any drop the arm moves alone (the ball out of view). Episodes run until
                 the next reset or drop. mode "real": the simulator runs and the model predicts
                 beside it; "imagine": after the observed frames the real world stops and the
                 model runs alone on the commands (mental practice). driver "sliders": the
                 client's commands; "policy": a catching run's policy, reading the real frame in
                 "real" and the model's prediction in "imagine", the `hold` command first.

Frame messages are binary: a 4-byte little-endian length, a JSON header, then uint8 bytes:
truth (H*W), prediction (H*W) and, for models whose state is a stack of maps, the maps (C*H*W,
128 + 127 * h / scale with each channel's running max |h| as scale). Raw bytes: the benchmark
(bench/serve.py) measured them faster to make than PNG, and the page draws them directly.
"""

from __future__ import annotations

import json
import math
import struct
import tempfile
from collections import deque
from pathlib import Path

import numpy as np
import torch

from .catalog import Catalog

MOTOR_NAMES = ("shoulder C", "shoulder R", "elbow C", "elbow R")
"""The arm's commands, in order; the field's first 4 channels are gated by them."""
MAX_LAUNCH_SPEED = 3.0
"""Fastest launch, px/step: a step longer than TELEPORT_PX would itself be a teleport."""
TELEPORT_PX = 3.0
"""nfwm.analysis.metrics.TELEPORT_THRESHOLD_PX: a predicted centroid moving further in one step."""
SPEED_RANGE = (1.0, 60.0)
"""Updates per second a client may ask for."""
RECORD_STEPS = 120
"""Steps of an episode kept for the GIF download (the latest)."""
MAX_MESSAGE_BYTES = 4096
"""Longest client message; every valid one is far shorter."""


class MessageError(ValueError):
    """A client message that is malformed, out of range or not possible now; sent back as an error."""


def _number(lo: float, hi: float):
    def check(name, v):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise MessageError(f"field {name!r} must be a number, got {json.dumps(v)[:40]}")
        if not lo <= v <= hi:
            raise MessageError(f"field {name!r} = {v} is out of range [{lo:g}, {hi:g}]")
        return float(v)

    return check


def _choice(*values: str):
    def check(name, v):
        if v not in values:
            raise MessageError(f"field {name!r} must be one of {', '.join(values)}, got {json.dumps(v)[:40]}")
        return v

    return check


def _text(max_len: int = 64):
    def check(name, v):
        if not isinstance(v, str) or not 0 < len(v) <= max_len:
            raise MessageError(f"field {name!r} must be a string of 1 to {max_len} characters")
        return v

    return check


SPEED = _number(-MAX_LAUNCH_SPEED, MAX_LAUNCH_SPEED)
SCHEMA = {
    "select": {"world": _text(), "model": _text()},
    "launch": {"x": _number(0, 1), "y": _number(0, 1), "vx": SPEED, "vy": SPEED},
    "drop": {},
    "motor": {
        "shoulder_c": _number(0, 1),
        "shoulder_r": _number(-1, 1),
        "elbow_c": _number(0, 1),
        "elbow_r": _number(-1, 1),
    },
    "mode": {"mode": _choice("real", "imagine")},
    "driver": {"driver": _choice("sliders", "policy")},
    "play": {},
    "pause": {},
    "step": {},
    "reset": {},
    "speed": {"value": _number(*SPEED_RANGE)},
    "ack": {},
    "gif": {},
}
"""Every client message: its type and its fields, each with its check (all fields required)."""


def validate(text) -> dict:
    """A client's text message as a checked dict, or a MessageError saying what is wrong."""
    if not isinstance(text, str):
        raise MessageError("binary messages are not accepted: send a JSON object as text")
    if len(text.encode()) > MAX_MESSAGE_BYTES:
        raise MessageError(f"message too large ({len(text.encode())} bytes; at most {MAX_MESSAGE_BYTES})")
    try:
        msg = json.loads(text)
    except ValueError:
        raise MessageError('message is not JSON: send an object such as {"type": "play"}') from None
    if not isinstance(msg, dict):
        raise MessageError('message must be a JSON object with a "type" field')
    kind = msg.get("type")
    if kind not in SCHEMA:
        raise MessageError(f"unknown message type {json.dumps(kind)[:40]}: expected one of {', '.join(SCHEMA)}")
    fields = SCHEMA[kind]
    extra = sorted(set(msg) - set(fields) - {"type"})
    if extra:
        raise MessageError(f"{kind} message has unexpected field {extra[0]!r}: it takes {', '.join(fields) or 'none'}")
    missing = [f for f in fields if f not in msg]
    if missing:
        raise MessageError(f"{kind} message lacks field {missing[0]!r}: it takes {', '.join(fields)}")
    return {"type": kind, **{name: check(name, msg[name]) for name, check in fields.items()}}


def pack(header: dict, *parts: bytes) -> bytes:
    """One binary message: the header's JSON length (4 bytes, little-endian), the JSON, the parts."""
    head = json.dumps(header, separators=(",", ":")).encode()
    return b"".join([struct.pack("<I", len(head)), head, *parts])


def unpack(data: bytes) -> tuple[dict, bytes]:
    """The header and the payload of a `pack`ed message."""
    (n,) = struct.unpack_from("<I", data)
    return json.loads(data[4 : 4 + n]), data[4 + n :]


def to_u8(frame: torch.Tensor) -> np.ndarray:
    """A frame (..., H, W) in [0, 1] as uint8 (..., H, W)."""
    return (frame.float().clamp(0, 1) * 255).round().to(torch.uint8).numpy()


def centroid(frame: torch.Tensor) -> list[float] | None:
    """The intensity-weighted centre (x, y) of a frame (H, W), negative values clipped; None when empty."""
    w = frame.float().clamp_min(0)  # (H, W)
    mass = float(w.sum())
    if mass <= 1e-6:
        return None
    H, W = w.shape
    x = float((w.sum(0) * torch.arange(W)).sum()) / mass
    y = float((w.sum(1) * torch.arange(H)).sum()) / mass
    return [round(x, 3), round(y, 3)]


class Session:
    """One connection's viewer: its world and model, its episode and the controls' settings."""

    def __init__(self, catalog: Catalog, seed: int = 0):
        if not catalog:
            raise ValueError("the catalog is empty: nothing to show")
        self.catalog = catalog
        self.gen = torch.Generator().manual_seed(seed)
        self.playing, self.speed = False, 15.0
        self.mode, self.driver = "real", "sliders"
        self.motor = torch.tensor([[0.5, 0.0, 0.5, 0.0]])  # (1, 4) the sliders' commands
        world = next(iter(catalog))
        self._select(world, next(iter(catalog[world].models)))

    # ---- what the client can ask -------------------------------------------------------
    def hello(self) -> dict:
        """The first message: what this server can show, and the limits of every control."""
        worlds = {}
        for name, e in self.catalog.items():
            _, H, W = e.world.frame_shape
            worlds[name] = {
                "arm": e.world.action_dim > 0,
                "height": H,
                "width": W,
                "n_observed": e.n_observed,
                "steps": e.steps,
                "models": {m: {"policy": me.policy is not None, "source": me.source} for m, me in e.models.items()},
            }
        limits = {"launch_speed": MAX_LAUNCH_SPEED, "speed": SPEED_RANGE, "message_bytes": MAX_MESSAGE_BYTES}
        return {"type": "hello", "worlds": worlds, "motor_names": MOTOR_NAMES, "limits": limits, **self.status()}

    def status(self) -> dict:
        return {
            "world": self.entry.name,
            "model": self.model_name,
            "playing": self.playing,
            "speed": self.speed,
            "mode": self.mode,
            "driver": self.driver,
            "motor": [round(v, 4) for v in self.motor[0].tolist()],
        }

    def handle(self, msg: dict) -> list:
        """Apply a validated message; returns the replies (dicts, or bytes for a GIF)."""
        kind = msg["type"]
        if kind == "gif":
            return [self.gif()]
        if kind == "select":
            if msg["world"] not in self.catalog:
                raise MessageError(f"unknown world {msg['world']!r}: this server shows {', '.join(self.catalog)}")
            models = self.catalog[msg["world"]].models
            if msg["model"] not in models:
                raise MessageError(f"no model {msg['model']!r} for {msg['world']}: choose one of {', '.join(models)}")
            self._select(msg["world"], msg["model"])
        elif kind == "launch":
            self._need(not self.arm, "launch is for the ball and the puck: on the arm, drop a ball")
            _, H, W = self.entry.world.frame_shape
            x, y = msg["x"] * (W - 1), msg["y"] * (H - 1)
            self.start = torch.tensor([[x, y, msg["vx"], msg["vy"]]])  # (1, 4) pixels, px/step
            self.restart(play=True)
        elif kind == "drop":
            self._need(self.arm, "drop is for the arm: launch the ball by dragging on the field")
            self.start = self.entry.world.initial_state(1, self.gen)  # (1, 9)
            self.restart(play=True)
        elif kind == "motor":
            self._need(self.arm, "motor commands are for the arm")
            self.motor = torch.tensor([[msg["shoulder_c"], msg["shoulder_r"], msg["elbow_c"], msg["elbow_r"]]])
        elif kind in ("mode", "driver"):
            self._need(self.arm, f"{kind} is for the arm")
            if kind == "driver" and msg["driver"] == "policy":
                self._need(self.model.policy is not None, self.policy_note())
            setattr(self, kind, msg[kind])
            self.restart(play=self.playing)
        elif kind == "play":
            self._need(self.start is not None, "nothing to play yet: launch the ball first (drag on the field)")
            if self.done:
                self.restart()
            self.playing = True
        elif kind == "pause":
            self.playing = False
        elif kind == "step":
            self.playing = False
            self._need(self.start is not None, "nothing to step yet: launch the ball first (drag on the field)")
            self.advance()
        elif kind == "reset":
            if self.start is not None:
                self.restart()
        elif kind == "speed":
            self.speed = msg["value"]
        return [{"type": "status", **self.status()}]

    def policy_note(self) -> str:
        return (
            "no policy to drive the arm: it needs a catching run directory with a trained policy, "
            "e.g. nfwm serve runs/catching/arm/neural_field/seed0"
        )

    @staticmethod
    def _need(ok: bool, why: str) -> None:
        if not ok:
            raise MessageError(why)

    # ---- the episode ----------------------------------------------------------------------
    @property
    def arm(self) -> bool:
        return self.entry.world.action_dim > 0

    def _select(self, world: str, model: str) -> None:
        same_world = hasattr(self, "entry") and self.entry.name == world
        self.entry, self.model_name = self.catalog[world], model
        self.model = self.entry.models[model]
        self.model.model.eval()
        if self.arm:
            from ..experiments.catching.data import hold_command

            self.hold = hold_command(self.entry.world.params)[None]  # (1, 4)
            if not same_world:
                self.motor = self.hold.clone()  # the sliders start at the rest posture's command
        if self.model.policy is None:
            self.driver = "sliders"
        if same_world and self.start is not None:
            self.restart(play=self.playing)
        elif self.arm:
            self.start = self._arm_alone()
            self.restart(play=True)
        else:
            self.start = None
            self.restart()

    def _arm_alone(self) -> torch.Tensor:
        """(1, 9) the arm at its rest posture, still, and the ball far outside the field."""
        from ..experiments.catching.data import BALL_REMOVED_X_M
        from ..worlds import arm

        state = self.entry.world.initial_state(1, torch.Generator().manual_seed(0))  # (1, 9)
        state[:, arm.THETA1 : arm.THETA2 + 1] = torch.tensor(self.entry.world.params.rest_angles_rad)
        state[:, arm.BALL_X], state[:, arm.BALL_VX] = BALL_REMOVED_X_M, 0.0
        return state

    @torch.no_grad()
    def restart(self, play: bool = False) -> None:
        """Back to the start of the episode (an empty field before the first launch)."""
        world, model = self.entry.world, self.model.model
        self.t, self.done, self.playing = 0, False, play
        self.state = None if self.start is None else self.start.clone()  # (1, S)
        _, H, W = world.frame_shape
        self.frame = torch.zeros(1, 1, H, W) if self.state is None else world.render(self.state)  # (1, 1, H, W)
        self.pred = torch.zeros(1, 1, H, W)  # (1, 1, H, W) the model's last prediction
        self.view = self.frame  # (1, 1, H, W) the model's view: the real first frame, then its predictions
        self.model_state = model.init_state(1)
        maps = self._maps()
        self.map_scale = None if maps is None else torch.zeros(maps.shape[0])  # (C,) running max |h|
        self.trail_true = [] if self.state is None else [self._position()]
        self.trail_pred, self.teleports, self.blind_errors = [], [], []
        self.policy_memory = None if self.model.policy is None else self.model.policy.init_state(1)
        self.catch_memory, self.catch_value = None, None
        self.applied = None  # (1, 4) the command of the last step
        if self.model.catch_predictor is not None and self.state is not None:
            self._read_catch(self.view)
        self.record, self.record_first = deque(maxlen=RECORD_STEPS), to_u8(self.frame[0, 0])
        self.dirty = True

    @torch.no_grad()
    def advance(self) -> bool:
        """One step of the episode: the command, the model's prediction, the real world. False at its end."""
        if self.state is None or self.done:
            self.playing = False
            return False
        e, model = self.entry, self.model.model
        t, n = self.t, e.n_observed
        motor = self._command() if self.arm else None  # (1, 4) or None
        self.applied = motor
        self.model_state, pred = model.step(self.model_state, self.frame if t < n else None, motor)  # (1, 1, H, W)
        self.pred = pred.float()
        if self.mode == "real" or t + 1 < n:  # imagining: the real world stops once the model has seen enough
            self.state = e.world.step(self.state, motor)  # (1, S)
            self.frame = e.world.render(self.state)  # (1, 1, H, W)
        self.view = self.pred
        self.t = t + 1
        if self.model.catch_predictor is not None:
            self._read_catch(self.view)
        blind = self.t >= n
        if not self.arm:
            self.trail_true.append(self._position())
            c = centroid(self.pred[0, 0])
            if self.t > n and c is not None and self.trail_pred[-1] is not None:  # two blind steps in a row
                if math.dist(c, self.trail_pred[-1]) > TELEPORT_PX:
                    self.teleports.append(len(self.trail_pred))
            self.trail_pred.append(c)
        if blind and (self.mode == "real" or not self.arm):
            self.blind_errors.append(float(((self.pred - self.frame) ** 2).mean()))
        maps = self._maps()
        if maps is not None:
            self.map_scale = torch.maximum(self.map_scale, maps.abs().amax(dim=(1, 2)))  # (C,)
        if len(self.record) == self.record.maxlen:
            self.record_first = self.record[0][0]
        self.record.append((to_u8(self.frame[0, 0]), to_u8(self.pred[0, 0]), self._maps_u8(maps)))
        if not self.arm and self.t >= e.steps - 1:
            self.done, self.playing = True, False
        self.dirty = True
        return True

    def _command(self) -> torch.Tensor:
        """(1, 4): the sliders', or the policy's reading of the real frame ("real") or the model's view."""
        if self.driver != "policy":
            return self.motor
        policy = self.model.policy
        seen = self.frame if self.mode == "real" else self.view  # (1, 1, H, W)
        self.policy_memory, action = policy.step(self.policy_memory, seen)  # (1, hidden), (1, 4)
        return self.hold if self.t < self.entry.n_observed - 1 else action  # the protocol's first commands

    def _read_catch(self, view: torch.Tensor) -> None:
        """Feed one view (1, 1, H, W) to the catch predictor's LSTM: P(caught by now)."""
        cp = self.model.catch_predictor
        feats = cp.encoder(view)[:, None]  # (1, 1, F)
        out, self.catch_memory = cp.lstm(feats, self.catch_memory)  # (1, 1, hidden)
        self.catch_value = float(torch.sigmoid(cp.head(out[:, -1]))[0, 0])

    def _position(self) -> list[float]:
        return [round(v, 3) for v in self.entry.world.positions(self.state)[0, 0].tolist()]

    def _maps(self) -> torch.Tensor | None:
        """The model's state as (C, H, W) maps over the frame, or None (e.g. the VAE-LSTM's latent)."""
        s = self.model.model.analysis_state(self.model_state)
        _, H, W = self.entry.world.frame_shape
        return s[0].float() if s.dim() == 4 and tuple(s.shape[-2:]) == (H, W) else None

    def _maps_u8(self, maps: torch.Tensor | None) -> np.ndarray | None:
        if maps is None:
            return None
        scaled = maps / self.map_scale.clamp_min(1e-6)[:, None, None]  # (C, H, W) in [-1, 1]
        return (128 + 127 * scaled.clamp(-1, 1)).round().to(torch.uint8).numpy()

    # ---- what the page draws ------------------------------------------------------------
    def take_frame(self) -> bytes | None:
        """The frame message if anything changed since the last one, else None."""
        if not self.dirty:
            return None
        self.dirty = False
        return self.frame_message()

    def frame_message(self) -> bytes:
        """What the page draws now, packed (module docstring)."""
        _, H, W = self.entry.world.frame_shape
        maps = self._maps()
        maps_u8 = self._maps_u8(maps) if maps is not None and self.t > 0 else None
        header = {
            "type": "frame",
            "world": self.entry.name,
            "model": self.model_name,
            "t": self.t,
            "n_observed": self.entry.n_observed,
            "blind": self.t >= self.entry.n_observed,
            "idle": self.state is None,
            "done": self.done,
            "playing": self.playing,
            "height": H,
            "width": W,
            "channels": 0 if maps is None else int(maps.shape[0]),
            "maps": maps_u8 is not None,
            "gated": self.model.model.motor_dim if maps is not None else 0,
            "error": self.blind_errors[-1] if self.blind_errors else None,
            "mean_error": float(np.mean(self.blind_errors)) if self.blind_errors else None,
        }
        if self.arm:
            header.update(
                mode=self.mode,
                driver=self.driver,
                imagining=self.mode == "imagine" and self.t >= self.entry.n_observed,
                caught=bool(self.entry.world.caught(self.state)[0]) if self.state is not None else False,
                catch_value=self.catch_value,
                motor=[round(v, 4) for v in (self.applied if self.applied is not None else self.motor)[0].tolist()],
            )
        else:
            header.update(trail_true=self.trail_true, trail_pred=self.trail_pred, teleports=self.teleports)
        parts = [to_u8(self.frame[0, 0]).tobytes(), to_u8(self.pred[0, 0]).tobytes()]
        if maps_u8 is not None:
            parts.append(maps_u8.tobytes())
        return pack(header, *parts)

    def episode(self) -> tuple:
        """A copy of the episode so far (its last RECORD_STEPS steps), for `render_gif`: truth
        (T, H, W), predictions (T-1, H, W), maps (T-1, C, H, W) or None, n_observed, fps."""
        if not self.record:
            raise MessageError("nothing to download yet: run an episode first")
        truth = np.stack([self.record_first] + [r[0] for r in self.record]).astype(np.float32) / 255  # (T, H, W)
        preds = np.stack([r[1] for r in self.record]).astype(np.float32) / 255  # (T-1, H, W)
        maps = None
        if all(r[2] is not None for r in self.record):
            maps = (np.stack([r[2] for r in self.record]).astype(np.float32) - 128) / 127  # (T-1, C, H, W)
        shown_observed = max(0, self.entry.n_observed - (self.t - len(self.record)))
        return truth, preds, maps, shown_observed, int(min(50, max(1, round(self.speed))))

    def gif(self) -> bytes:
        """The episode so far as a packed GIF message (`render_gif` of `episode`)."""
        return render_gif(self.episode())


def render_gif(episode: tuple) -> bytes:
    """An `episode` drawn like `nfwm animate`'s frames, written by `nfwm.viz.write_animation` to a
    temporary file and packed as a binary message."""
    from .. import viz
    from ..animate import compose

    truth, preds, maps, n_observed, fps = episode
    frames = compose(truth, preds, maps, n_observed)
    with tempfile.TemporaryDirectory(prefix="nfwm-serve-") as tmp:
        data = viz.write_animation(Path(tmp) / "episode.gif", frames, fps=fps).read_bytes()
    return pack({"type": "gif", "steps": len(preds), "bytes": len(data)}, data)
