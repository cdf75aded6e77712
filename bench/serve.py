"""Updates per second of the `nfwm serve` viewer on one CPU thread, printed as one JSON object.

    python bench/serve.py [--steps 200] [--repeat 5] [--threads 1]

One update is what the server does for each step of a playing viewer: `Session.advance` (the
world's step and render, the model's step, the centroids, the record for the GIF) and
`Session.frame_message` (the frame packed as raw bytes). Measured on:

    ballistic        the shipped ballistic field (32 x 32, 16 channels), a launch replayed
    arm              the shipped arm field (60 x 23, 32 channels), the arm driven by the sliders
    arm_paper        a paper-size arm field (120 x 45, 32 channels; untrained: its weights do not
                     change its time) on the default 120 x 45 arm world, a ball dropped

`encoding` compares the payload as raw bytes (what the server sends) with PNG (Pillow) for the
largest frame, per frame. Each number is the median over `--repeat` runs of `--steps` updates.
"""

from __future__ import annotations

import argparse
import base64
import io
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import cpu_model
from nfwm.models import build_model
from nfwm.serve.catalog import ModelEntry, WorldEntry, load
from nfwm.serve.session import Session, unpack, validate
from nfwm.worlds import make_world

ARC = '{"type": "launch", "x": 0.3, "y": 0.6, "vx": 0.3, "vy": -1.0}'


def paper_arm() -> dict:
    world = make_world("arm")  # the default arm: 120 x 45, as in the paper
    model = build_model("neural_field", frame_shape=world.frame_shape, motor_dim=4, channels=32)
    return {"arm": WorldEntry("arm", world, 3, world.params.episode_steps, {"neural_field": ModelEntry(model, "")})}


def session(config: str) -> Session:
    if config == "ballistic":
        s = Session(load(pretrained="ballistic"))
        s.handle(validate(ARC))
    else:
        s = Session(load(pretrained="arm") if config == "arm" else paper_arm())
        s.handle(validate('{"type": "drop"}'))
        s.handle(validate('{"type": "motor", "shoulder_c": 0.8, "shoulder_r": 0.4, "elbow_c": 0.8, "elbow_r": -0.3}'))
    return s


def time_updates(config: str, steps: int) -> tuple[float, float, bytes]:
    """Median ms of advance and of frame_message over `steps` updates, and the last message."""
    s = session(config)
    advance, encode = [], []
    for _ in range(steps):
        if s.done:
            s.handle(validate('{"type": "reset"}'))
        t0 = time.perf_counter()
        s.advance()
        t1 = time.perf_counter()
        message = s.frame_message()
        t2 = time.perf_counter()
        advance.append(t1 - t0)
        encode.append(t2 - t1)
    return 1e3 * statistics.median(advance), 1e3 * statistics.median(encode), message


def png_encoding(message: bytes, repeat: int) -> dict:
    """The same frame's three panels as PNG (Pillow, levels 1 and 6) vs raw bytes: ms and bytes."""
    from PIL import Image

    header, payload = unpack(message)
    H, W, C = header["height"], header["width"], header["channels"]
    u8 = np.frombuffer(payload, np.uint8)
    panels = [u8[: H * W].reshape(H, W), u8[H * W : 2 * H * W].reshape(H, W), u8[2 * H * W :].reshape(C * H, W)]
    out = {"raw": {"bytes": len(payload)}}
    for level in (1, 6):
        times, size = [], 0
        for _ in range(repeat):
            t0 = time.perf_counter()
            size = 0
            for p in panels:
                buf = io.BytesIO()
                Image.fromarray(p).save(buf, format="PNG", compress_level=level)
                size += len(base64.b64encode(buf.getvalue()))
            times.append(time.perf_counter() - t0)
        out[f"png{level}_base64"] = {"ms": round(1e3 * statistics.median(times), 3), "bytes": size}
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        b"".join(p.tobytes() for p in panels)
        times.append(time.perf_counter() - t0)
    out["raw"]["ms"] = round(1e3 * statistics.median(times), 3)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    result = {
        "benchmark": "serve",
        "cpu": cpu_model(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "threads": args.threads,
        "steps": args.steps,
        "repeat": args.repeat,
    }
    for config in ("ballistic", "arm", "arm_paper"):
        runs = [time_updates(config, args.steps) for _ in range(args.repeat)]
        advance = statistics.median(r[0] for r in runs)
        encode = statistics.median(r[1] for r in runs)
        header, payload = unpack(runs[-1][2])
        result[config] = {
            "frame": f"{header['width']}x{header['height']}",
            "channels": header["channels"],
            "advance_ms": round(advance, 3),
            "encode_ms": round(encode, 3),
            "updates_per_s": round(1e3 / (advance + encode), 1),
            "message_bytes": len(runs[-1][2]),
        }
        if config == "arm_paper":
            result["encoding"] = png_encoding(runs[-1][2], max(20, args.repeat))
    print(json.dumps(result))


if __name__ == "__main__":
    main()
