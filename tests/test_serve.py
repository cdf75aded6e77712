"""`nfwm serve`: the message schema, the per-connection session, the catalog of a source, the
command, and the server over real sockets (a load test of 20 clients is marked slow).
The page in a real browser is tested in tests/test_serve_browser.py."""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest
import torch

from nfwm.io import NfwmError
from nfwm.models import build_model
from nfwm.models.base import WorldModel
from nfwm.serve.catalog import ModelEntry, WorldEntry, load
from nfwm.serve.session import MAX_MESSAGE_BYTES, RECORD_STEPS, MessageError, Session, centroid, pack, unpack, validate
from nfwm.worlds import make_world

ROOT = Path(__file__).resolve().parents[1]
LAUNCH = {"type": "launch", "x": 0.2, "y": 0.3, "vx": 0.5, "vy": 0.0}
ARC = {"type": "launch", "x": 0.3, "y": 0.6, "vx": 0.3, "vy": -1.0}
"""A throw like those the ballistic field was trained on: up, then down."""


def msg(**fields) -> dict:
    return validate(json.dumps(fields))


# ---- the schema ------------------------------------------------------------------------


def test_valid_messages_pass_with_their_numbers_as_floats():
    assert validate(json.dumps(LAUNCH)) == {**LAUNCH, "vx": 0.5, "vy": 0.0}
    assert msg(type="motor", shoulder_c=1, shoulder_r=-1, elbow_c=0, elbow_r=0.5)["shoulder_c"] == 1.0
    assert msg(type="mode", mode="imagine") == {"type": "mode", "mode": "imagine"}
    assert msg(type="play") == {"type": "play"}


@pytest.mark.parametrize(
    "text, says",
    [
        ("{not json", "not JSON"),
        ("[1, 2]", "JSON object"),
        ('{"kind": "play"}', "unknown message type"),
        ('{"type": "fly"}', "unknown message type"),
        ('{"type": "play", "now": 1}', "unexpected field 'now'"),
        ('{"type": "launch", "x": 0.5, "y": 0.5, "vx": 0}', "lacks field 'vy'"),
        ('{"type": "launch", "x": 1.5, "y": 0.5, "vx": 0, "vy": 0}', "out of range"),
        ('{"type": "launch", "x": true, "y": 0.5, "vx": 0, "vy": 0}', "must be a number"),
        ('{"type": "launch", "x": NaN, "y": 0.5, "vx": 0, "vy": 0}', "must be a number"),
        ('{"type": "speed", "value": "fast"}', "must be a number"),
        ('{"type": "mode", "mode": "dream"}', "must be one of real, imagine"),
        ('{"type": "select", "world": "", "model": "x"}', "string of 1 to 64"),
        (json.dumps({"type": "select", "world": "x" * MAX_MESSAGE_BYTES, "model": "x"}), "too large"),
        (b"\x00\x01", "binary messages"),
    ],
)
def test_malformed_messages_are_refused_with_the_reason(text, says):
    with pytest.raises(MessageError, match=re.escape(says)):
        validate(text)


def test_pack_and_unpack_round_trip():
    header, payload = unpack(pack({"type": "frame", "t": 3}, b"ab", b"c"))
    assert header == {"type": "frame", "t": 3} and payload == b"abc"


def test_centroid_is_the_weighted_mean_and_none_for_an_empty_frame():
    frame = torch.zeros(5, 7)
    frame[1, 2], frame[3, 6] = 1.0, 3.0
    assert centroid(frame) == [5.0, 2.5]
    assert centroid(torch.zeros(5, 7)) is None and centroid(-torch.ones(5, 7)) is None


# ---- the session: ball and puck ------------------------------------------------------------


@pytest.fixture(scope="module")
def shipped():
    return load()


def test_the_shipped_catalog_has_both_fields(shipped):
    assert list(shipped) == ["ballistic", "arm"]
    assert list(shipped["ballistic"].models) == ["neural_field"] and shipped["arm"].world.action_dim == 4
    assert list(load(pretrained="arm")) == ["arm"]


def test_a_launch_runs_the_episode_and_the_field_predicts_the_fall(shipped):
    s = Session(shipped)
    assert s.frame_message() and not s.advance()  # nothing launched yet: an empty field
    with pytest.raises(MessageError, match="launch the ball first"):
        s.handle(msg(type="play"))
    s.handle(validate(json.dumps(ARC)))
    assert s.playing and s.t == 0
    while s.advance():
        pass
    steps = shipped["ballistic"].steps
    assert s.done and not s.playing and s.t == steps - 1
    assert len(s.trail_true) == steps and len(s.trail_pred) == steps - 1
    assert len(s.blind_errors) == steps - shipped["ballistic"].n_observed
    # The ball rises and falls: so does the field's prediction of it, blind (y points down).
    ys = [p[1] for p in s.trail_pred]
    assert ys[20] < ys[2] - 5 and ys[44] > ys[20] + 5  # the predictions of frames 3, 21 and 45
    header, payload = unpack(s.take_frame())
    assert header["done"] and header["blind"] and header["channels"] == 16 and header["gated"] == 0
    assert len(payload) == (2 + 16) * 32 * 32 and s.take_frame() is None  # nothing new since
    s.handle(msg(type="reset"))
    assert s.t == 0 and not s.done and len(s.trail_true) == 1


class Jumper(WorldModel):
    """A stub world model whose prediction jumps 10 px sideways every step (a teleporter)."""

    def __init__(self):
        super().__init__((1, 32, 32), 0)
        self.w = torch.nn.Parameter(torch.zeros(1))
        self.hparams = {}

    def init_state(self, batch, device=None):
        return torch.zeros(batch, 1)

    def analysis_state(self, state):
        return state

    def step(self, state, frame, motor):
        pred = torch.zeros(state.shape[0], 1, 32, 32)
        pred[:, 0, 16, 5 if int(state[0, 0]) % 2 == 0 else 15] = 1.0
        return state + 1, pred


def test_teleports_are_blind_steps_whose_predicted_centroid_moves_over_3_px():
    world = make_world("ballistic")
    catalog = {"ballistic": WorldEntry("ballistic", world, 3, 10, {"jumper": ModelEntry(Jumper(), "stub")})}
    s = Session(catalog)
    s.handle(validate(json.dumps(LAUNCH)))
    while s.advance():
        pass
    # predictions 1..9; the blind ones are those of frames 3..9, and each jumps 10 px.
    assert s.teleports == [3, 4, 5, 6, 7, 8]
    header, payload = unpack(s.frame_message())
    assert header["channels"] == 0 and not header["maps"] and len(payload) == 2 * 32 * 32


def test_the_puck_launches_like_the_ball_and_the_arm_refuses_a_launch():
    puck = make_world("puck")
    model = build_model("neural_field", frame_shape=(1, 32, 32), channels=4)
    s = Session({"puck": WorldEntry("puck", puck, 3, 8, {"neural_field": ModelEntry(model, "test")})})
    s.handle(validate(json.dumps(LAUNCH)))
    while s.advance():
        pass
    assert s.t == 7 and s.trail_true[1][0] > s.trail_true[0][0]
    with pytest.raises(MessageError, match="for the arm"):
        s.handle(msg(type="drop"))


# ---- the session: the arm -------------------------------------------------------------------


def select_arm(s: Session) -> None:
    s.handle(msg(type="select", world="arm", model="neural_field"))


def test_the_arm_moves_alone_at_first_and_its_commands_move_the_real_frame(shipped):
    s = Session(shipped)
    select_arm(s)
    assert s.playing and s.arm and s.motor.tolist() == s.hold.tolist()
    for _ in range(10):
        s.advance()
    rest = s.frame.clone()
    s.handle(msg(type="motor", shoulder_c=1, shoulder_r=0.9, elbow_c=1, elbow_r=0.9))
    for _ in range(10):
        s.advance()
    assert (s.frame - rest).abs().max() > 0.5
    header, payload = unpack(s.take_frame())
    assert header["gated"] == 4 and header["channels"] == 32 and header["motor"] == [1.0, 0.9, 1.0, 0.9]
    assert header["catch_value"] is None and not header["caught"]
    with pytest.raises(MessageError, match="catching run directory with a trained policy"):
        s.handle(msg(type="driver", driver="policy"))
    with pytest.raises(MessageError, match="drop a ball"):
        s.handle(validate(json.dumps(LAUNCH)))


def test_imagining_stops_the_real_world_once_the_field_has_seen_its_frames(shipped):
    s = Session(shipped)
    select_arm(s)
    s.handle(msg(type="drop"))
    s.handle(msg(type="mode", mode="imagine"))
    n = shipped["arm"].n_observed
    frames = []
    for _ in range(8):
        s.advance()
        frames.append(s.frame.clone())
    assert not torch.equal(frames[0], frames[n - 2])  # the real world ran while the field observed
    assert all(torch.equal(f, frames[n - 2]) for f in frames[n - 1 :])  # then it stopped
    header, _ = unpack(s.take_frame())
    assert header["imagining"] and header["error"] is None
    s.handle(msg(type="mode", mode="real"))
    assert s.t == 0 and s.mode == "real"  # a new mode starts the episode again


@pytest.fixture(scope="module")
def catching_catalog():
    """The arm of tests/catching_tiny.py with an untrained field, policy and catch predictor."""
    sys.path.insert(0, str(ROOT / "tests"))
    from catching_tiny import WORLD
    from nfwm.models.catch_predictor import CatchPredictor
    from nfwm.models.policy import Policy

    torch.manual_seed(0)
    world = make_world("arm", **WORLD)
    shape = world.frame_shape
    entry = ModelEntry(
        build_model("neural_field", frame_shape=shape, motor_dim=4, channels=4),
        "test",
        Policy(shape, channels=(4, 4), feature_dim=8, hidden_dim=8),
        CatchPredictor(shape, channels=(4, 4), feature_dim=8, hidden_dim=8),
    )
    return {"arm": WorldEntry("arm", world, 3, 6, {"neural_field": entry})}


@pytest.mark.parametrize("mode", ["real", "imagine"])
def test_the_policy_drives_after_the_hold_and_the_catch_predictor_reads_the_fields_views(catching_catalog, mode):
    s = Session(catching_catalog)
    s.handle(msg(type="drop"))
    s.handle(msg(type="mode", mode=mode))
    s.handle(msg(type="driver", driver="policy"))
    views, commands = [s.view.clone()], []
    for _ in range(6):
        s.advance()
        views.append(s.view.clone())
        commands.append(s.applied.clone())
    assert torch.equal(commands[0], s.hold) and torch.equal(commands[1], s.hold)  # t < n_observed - 1
    assert not torch.equal(commands[2], s.hold)
    assert not torch.equal(commands[3], commands[4])  # the policy reads a changing view
    with torch.no_grad():
        whole = torch.sigmoid(s.model.catch_predictor(torch.stack(views, dim=1)))[0, -1]  # (B, T) -> last
    assert math.isclose(s.catch_value, float(whole), rel_tol=1e-5)
    header, _ = unpack(s.take_frame())
    assert header["driver"] == "policy" and header["catch_value"] == s.catch_value


def test_the_gif_holds_the_latest_steps_of_the_episode(shipped):
    s = Session(shipped)
    with pytest.raises(MessageError, match="nothing to download"):
        s.handle(msg(type="gif"))
    s.handle(validate(json.dumps(LAUNCH)))
    for _ in range(5):
        s.advance()
    header, data = unpack(s.handle(msg(type="gif"))[0])
    assert data[:6] == b"GIF89a" and header["steps"] == 5 and header["bytes"] == len(data)
    select_arm(s)
    for _ in range(RECORD_STEPS + 7):
        s.advance()
    truth, preds, maps, n_observed, fps = s.episode()
    assert len(preds) == RECORD_STEPS and len(truth) == RECORD_STEPS + 1 and maps.shape[:2] == (RECORD_STEPS, 32)
    assert n_observed == 0 and fps == 15


def test_select_refuses_an_unknown_world_or_model_and_keeps_the_session(shipped):
    s = Session(shipped)
    for world, model, says in (("moon", "neural_field", "unknown world"), ("arm", "vae_lstm", "no model")):
        with pytest.raises(MessageError, match=says):
            s.handle(msg(type="select", world=world, model=model))
    assert s.entry.name == "ballistic"


# ---- the catalog of a runs directory ----------------------------------------------------


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A runs root of tiny finished runs: Exp. 1's field and VAE-LSTM (seed 0, and a copy as seed 3),
    and a tiny catching run with its policy and catch predictor."""
    sys.path.insert(0, str(ROOT / "tests"))
    from catching_tiny import tiny_config
    from nfwm.config import resolve
    from nfwm.experiments import run_experiment

    root = tmp_path_factory.mktemp("serve") / "runs"
    tiny = ["train.steps=2", "train.warmup_steps=0", "train.horizon_ramp_steps=0", "train.batch_size=4"]
    tiny += ["data.n_train=8", "data.n_test=4", "data.seq_len=10", "train.goal_max_extensions=0"]
    for model in ("vae_lstm", "neural_field"):
        run_experiment(resolve("quick", "prediction", "ballistic", model, 0, tiny), root, progress=False)
    shutil.copytree(root / "prediction/ballistic/neural_field/seed0", root / "prediction/ballistic/neural_field/seed3")
    run_experiment(tiny_config("neural_field"), root, progress=False)
    return root


def test_a_runs_root_gives_seed_0_of_every_model_field_first(runs):
    catalog = load(runs)
    assert list(catalog) == ["ballistic", "arm"]
    models = catalog["ballistic"].models
    assert list(models) == ["neural_field", "vae_lstm"]
    assert models["neural_field"].source.endswith("neural_field/seed0") and catalog["ballistic"].steps == 10
    arm = catalog["arm"].models["neural_field"]
    assert arm.policy is not None and arm.catch_predictor is not None and catalog["arm"].has_policy
    assert list(load(runs / "prediction" / "ballistic")) == ["ballistic"]


def test_one_run_directory_gives_its_model_and_its_policy(runs):
    catalog = load(runs / "catching/arm/neural_field/seed0")
    s = Session(catalog)
    s.handle(msg(type="driver", driver="policy"))
    s.handle(msg(type="drop"))
    s.advance()
    assert s.driver == "policy" and s.catch_value is not None


def test_a_source_without_models_is_a_one_line_error(tmp_path):
    with pytest.raises(NfwmError, match="no run directory"):
        load(tmp_path / "missing")
    with pytest.raises(NfwmError, match="holds no finished world model"):
        load(tmp_path)


# ---- the command ---------------------------------------------------------------------------


def nfwm(*args, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "nfwm", *args], capture_output=True, text=True, **kwargs)


def test_serve_help_imports_neither_torch_nor_the_web_libraries():
    probe = (
        "import sys, runpy; sys.argv = ['nfwm', 'serve', '--help']\n"
        "try:\n    runpy.run_module('nfwm', run_name='__main__')\n"
        "except SystemExit as exc:\n"
        "    print(exc.code, *(m in sys.modules for m in ('torch', 'scipy', 'starlette', 'uvicorn')))"
    )
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True).stdout
    assert "--pretrained" in out and out.split()[-5:] == ["0", "False", "False", "False", "False"]


def test_a_missing_extra_is_a_one_line_error(monkeypatch, capsys):
    from nfwm import cli

    monkeypatch.setitem(sys.modules, "uvicorn", None)  # import uvicorn now raises ImportError
    assert cli.main(["serve", "--pretrained", "ballistic"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.endswith("pip install nfwm[serve]") and "\n" not in err


def test_bad_arguments_are_one_line_errors(tmp_path):
    for args, says in (
        (["serve", str(tmp_path), "--pretrained", "arm"], "not both"),
        (["serve", "--port", "70000"], "--port"),
        (["serve", str(tmp_path / "nope")], "no run directory"),
    ):
        r = nfwm(*args)
        assert r.returncode == 2 and says in r.stderr and r.stderr.count("\n") == 1, (args, r.stderr)


# ---- the server ------------------------------------------------------------------------


def serve_process(*args: str, log: Path | None = None) -> tuple[subprocess.Popen, str]:
    """`nfwm serve --port 0 ARGS` in a subprocess, and its URL once it has printed it."""
    err = open(log, "w") if log else subprocess.DEVNULL  # noqa: SIM115 - the process keeps it
    proc = subprocess.Popen(
        [sys.executable, "-m", "nfwm", "serve", "--port", "0", *args], stdout=subprocess.PIPE, stderr=err, text=True
    )
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        found = re.search(r"http://\S+/", line)
        if found:
            threading.Thread(target=proc.stdout.read, daemon=True).start()  # keep stdout drained
            return proc, found.group(0)
        if not line and proc.poll() is not None:
            break
    proc.kill()
    raise AssertionError(f"nfwm serve did not print its URL (exit {proc.poll()})")


def stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


@pytest.fixture(scope="module")
def server():
    proc, url = serve_process()
    yield url
    stop(proc)


def ws_connect(url: str):
    from websockets.sync.client import connect

    return connect(url.replace("http://", "ws://") + "ws", open_timeout=30, max_size=2**24)


def recv(ws, timeout: float = 20.0):
    """The next message: a dict (JSON) or (header, payload) (binary)."""
    data = ws.recv(timeout=timeout)
    return json.loads(data) if isinstance(data, str) else unpack(data)


def recv_until(ws, kind: str, timeout: float = 20.0):
    deadline = time.monotonic() + timeout
    while True:
        m = recv(ws, max(0.1, deadline - time.monotonic()))
        if (m.get("type") if isinstance(m, dict) else m[0]["type"]) == kind:
            return m


def test_the_page_is_served_whole_from_here_and_nothing_else_is(server):
    with urllib.request.urlopen(server) as r:
        html = r.read().decode()
        assert "default-src 'self'" in r.headers["Content-Security-Policy"]
    for name in ("app.js", "style.css"):
        with urllib.request.urlopen(server + name) as r:
            text = r.read().decode()
            assert "http://" not in text and "https://" not in text, name
    assert 'src="/app.js"' in html and "https://" not in html
    for path in ("static/app.js", "../pyproject.toml", "ws/../app.js"):
        with pytest.raises(urllib.error.HTTPError, match="404"):
            urllib.request.urlopen(server + path)


def test_a_socket_gets_hello_frames_after_acks_and_errors_for_bad_messages(server):
    with ws_connect(server) as ws:
        hello = recv(ws)
        assert hello["type"] == "hello" and set(hello["worlds"]) == {"ballistic", "arm"}
        header, _ = recv(ws)
        assert header["type"] == "frame" and header["idle"]
        ws.send(json.dumps(LAUNCH))
        assert recv_until(ws, "status")["playing"]
        # No frame is sent until the client acknowledges the last one (an idle frame, then none).
        with pytest.raises(TimeoutError):
            while True:
                m = recv(ws, timeout=0.8)
                assert isinstance(m, dict)
        ws.send('{"type": "ack"}')
        header, payload = recv_until(ws, "frame")
        assert header["t"] > 1 and len(payload) == 18 * 32 * 32  # the latest step: the ones between dropped
        for bad, says in (
            ("{oops", "not JSON"),
            ('{"type": "launch", "x": 3, "y": 0, "vx": 0, "vy": 0}', "out of range"),
            ("x" * 20_000, "too large"),
            (b"\x00" * 10, "binary"),
        ):
            ws.send(bad)
            error = recv_until(ws, "error")
            assert says in error["message"]
        ws.send('{"type": "pause"}')
        assert recv_until(ws, "status")["playing"] is False


def test_connections_have_their_own_sessions(server):
    with ws_connect(server) as a, ws_connect(server) as b:
        for ws in (a, b):
            recv_until(ws, "frame")
        a.send(json.dumps({"type": "select", "world": "arm", "model": "neural_field"}))
        assert recv_until(a, "status")["world"] == "arm"
        b.send('{"type": "speed", "value": 7}')
        status = recv_until(b, "status")
        assert status["world"] == "ballistic" and status["speed"] == 7


def test_a_gif_comes_back_over_the_socket(server):
    with ws_connect(server) as ws:
        recv_until(ws, "frame")
        ws.send(json.dumps(LAUNCH))
        ws.send('{"type": "pause"}')
        ws.send('{"type": "step"}')
        ws.send('{"type": "gif"}')
        header, data = recv_until(ws, "gif")
        assert data[:6] == b"GIF89a" and header["steps"] >= 1


def test_a_host_other_than_loopback_is_warned_about(tmp_path):
    proc, url = serve_process("--pretrained", "ballistic", "--host", "0.0.0.0", log=tmp_path / "err")
    stop(proc)
    assert "warning: serving on 0.0.0.0" in (tmp_path / "err").read_text() and url.startswith("http://0.0.0.0:")


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads the server's RSS from /proc")
def test_20_clients_for_20_s_bounded_memory_and_no_error(tmp_path):
    """18 clients launch, drive and acknowledge; 2 are slow (one never acknowledges, one never
    reads), in rounds of 20 s (two; NFWM_SERVE_LOAD_ROUNDS sets more, a soak) after a first round
    of 20 clients whose sessions each reached their largest (an episode record of RECORD_STEPS
    steps). A leak grows the server's RSS in every round; the allocator can still settle in the
    first (it grew 41 MB once in the full suite on the 2-core machine, 0-12 MB a round run
    alone), so the bound is on the rounds after it."""
    proc, url = serve_process(log=tmp_path / "err")
    MOTOR = json.dumps({"type": "motor", "shoulder_c": 1, "shoulder_r": 0.5, "elbow_c": 1, "elbow_r": -0.5})
    results: dict[int, dict] = {}
    # The first round sends every session's RECORD_STEPS + 10 steps at once, about 2,300 model
    # steps for the one event loop: on a 2-core AMD EPYC a client waited up to 11.9 s for its next
    # frame there (the measured rounds at most 0.25 s), so that round waits longer than the others.
    burst_s = 60

    def client(k: int, seconds: float, kind: str, fill: bool) -> None:
        counts = {"frames": 0, "errors": 0, "failed": None}
        try:
            with ws_connect(url) as ws:
                recv_until(ws, "hello")
                if k % 2:
                    ws.send(json.dumps({"type": "select", "world": "arm", "model": "neural_field"}))
                    ws.send('{"type": "drop"}')
                ws.send(json.dumps({**LAUNCH, "x": 0.1 + 0.02 * k}) if k % 2 == 0 else '{"type": "speed", "value": 10}')
                if fill and kind == "normal":  # as many steps as the GIF keeps, at once
                    for _ in range(RECORD_STEPS + 10):
                        ws.send('{"type": "step"}' if k % 2 else json.dumps(LAUNCH))
                    ws.send('{"type": "play"}')
                end = time.monotonic() + seconds
                while time.monotonic() < end:
                    if kind == "deaf":  # never reads: the server must not buffer for it
                        ws.send('{"type": "speed", "value": 20}')
                        time.sleep(0.01)
                        continue
                    try:
                        m = recv(ws, timeout=1 if kind == "lazy" else burst_s if fill else 5)
                    except TimeoutError:
                        if kind == "lazy":  # it asked for nothing more: nothing more comes
                            continue
                        raise
                    if isinstance(m, dict):
                        counts["errors"] += m["type"] == "error"
                        continue
                    counts["frames"] += 1
                    if m[0]["done"]:
                        ws.send(json.dumps(LAUNCH))
                    if kind == "normal":
                        ws.send('{"type": "ack"}')
                        if counts["frames"] % 20 == 0 and k % 2:
                            ws.send(MOTOR)
                        elif counts["frames"] % 20 == 0:
                            ws.send('{"type": "reset"}')  # back to the start, paused
                            ws.send('{"type": "play"}')
                    elif kind == "lazy":  # never acknowledges: gets one frame, the rest are dropped
                        continue
        except Exception as exc:  # noqa: BLE001 - reported below
            counts["failed"] = repr(exc)
        results[k] = counts

    def round_of(seconds: float, fill: bool = False) -> None:
        kinds = ["lazy", "deaf"] + ["normal"] * 18
        threads = [threading.Thread(target=client, args=(k, seconds, kind, fill)) for k, kind in enumerate(kinds)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(seconds + 60)
        # Every round is checked, not only the last: no well-formed client failed or got an error,
        # the acknowledging ones were served, the one that never acknowledges got no more than it asked.
        bad = {k: r for k, r in results.items() if k >= 2 and (r["failed"] is not None or r["errors"])}
        assert not bad, bad
        if not fill:
            assert all(results[k]["frames"] > 10 for k in range(2, 20)), results
            assert results[0]["frames"] <= 2, results[0]
        results.clear()

    try:
        round_of(5, fill=True)  # every session at its largest at once: the measured rounds can only reuse
        time.sleep(1)
        rss = [rss_mb(proc.pid)]  # after the warm round, then after each measured one
        for _ in range(max(2, int(os.environ.get("NFWM_SERVE_LOAD_ROUNDS", "2")))):
            round_of(20)
            time.sleep(1)
            rss.append(rss_mb(proc.pid))
        assert proc.poll() is None, "the server died"
    finally:
        stop(proc)
    print(f"server RSS {rss[0]:.0f} MB after the warm round, then after each round of 20 clients x 20 s (MB):")
    print(" ".join(f"{r:.0f}" for r in rss[1:]))
    assert max(rss[2:]) - rss[1] < 40, rss
