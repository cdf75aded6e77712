// The nfwm viewer: one WebSocket to the server, three canvases, the controls.
// Frames arrive as binary messages (a 4-byte length, a JSON header, then uint8 pixels:
// truth H*W, prediction H*W, field maps C*H*W centred on 128); each is acknowledged once
// drawn, and the server sends only the latest frame after an acknowledgement.
"use strict";

const $ = (id) => document.getElementById(id);
const DRAG_PX_PER_STEP = 8; // dragging 8 field pixels launches at 1 px per step
const COLOURS = { truth: "#4aa3ff", pred: "#ff6a3d", teleport: "#ffe14a" };

let hello = null; // what the server shows, from its first message
let status = null; // the session's settings, from every status message
let last = null; // the last frame's header
let drag = null; // a launch being dragged: {x0, y0, x1, y1} in field pixels

const socket = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`);
socket.binaryType = "arraybuffer";
window.nfwmViewer = { socket }; // for the browser tests and the console

function send(msg) {
  if (socket.readyState === WebSocket.OPEN) socket.send(JSON.stringify(msg));
}

function say(text, isError = false) {
  const m = $("message");
  m.textContent = text;
  m.classList.toggle("error", isError);
}

socket.addEventListener("open", () => setConnection("connected", true));
socket.addEventListener("close", () => setConnection("disconnected: reload the page", false));
socket.addEventListener("message", (event) => {
  if (typeof event.data === "string") onJson(JSON.parse(event.data));
  else onBinary(event.data);
});

function setConnection(text, ok) {
  $("connection").textContent = text;
  $("connection").classList.toggle("bad", !ok);
}

function onJson(msg) {
  if (msg.type === "hello") {
    hello = msg;
    fillSelect($("world"), Object.keys(msg.worlds), msg.world);
    applyStatus(msg);
  } else if (msg.type === "status") {
    applyStatus(msg);
  } else if (msg.type === "error") {
    say(msg.message, true);
  }
}

function onBinary(buffer) {
  const n = new DataView(buffer).getUint32(0, true);
  const header = JSON.parse(new TextDecoder().decode(new Uint8Array(buffer, 4, n)));
  const payload = new Uint8Array(buffer, 4 + n);
  if (header.type === "frame") {
    drawFrame(header, payload);
    send({ type: "ack" });
  } else if (header.type === "gif") {
    const url = URL.createObjectURL(new Blob([payload], { type: "image/gif" }));
    const a = document.createElement("a");
    a.href = url;
    a.download = `nfwm-${status.world}-${status.model}.gif`;
    a.click();
    setTimeout(() => URL.revokeObjectURL(url), 10000);
    say(`episode GIF: ${header.steps} steps, ${Math.round(header.bytes / 1024)} KB`);
  }
}

function fillSelect(select, names, chosen) {
  select.replaceChildren(...names.map((name) => new Option(name, name, false, name === chosen)));
}

function world() {
  return hello.worlds[status.world];
}

function applyStatus(msg) {
  const changedWorld = !status || status.world !== msg.world;
  status = msg;
  const w = world();
  $("world").value = msg.world;
  fillSelect($("model"), Object.keys(w.models), msg.model);
  $("world").disabled = Object.keys(hello.worlds).length < 2;
  $("model").disabled = Object.keys(w.models).length < 2;
  $("point-panel").hidden = w.arm;
  $("arm-panel").hidden = !w.arm;
  document.querySelectorAll(".n-observed").forEach((e) => (e.textContent = w.n_observed));
  $("play").textContent = msg.playing ? "pause" : "play";
  $("speed").value = msg.speed;
  $("speed-out").textContent = Math.round(msg.speed);
  document.querySelector(`input[name=mode][value=${msg.mode}]`).checked = true;
  document.querySelector(`input[name=driver][value=${msg.driver}]`).checked = true;
  const policy = w.models[msg.model].policy;
  $("driver-policy").disabled = !policy;
  $("policy-note").hidden = policy;
  $("policy-note").textContent = policy
    ? ""
    : "No policy: start the viewer on a catching run directory with a trained policy, " +
      "e.g. nfwm serve runs/catching/arm/neural_field/seed0.";
  if (msg.driver !== "policy") setSliders(msg.motor);
  setSlidersEnabled(msg.driver !== "policy");
  if (changedWorld) sizeCanvases();
}

// ---- drawing ---------------------------------------------------------------------------

function scale(w) {
  return Math.max(2, Math.floor((w.arm ? 384 : 320) / Math.max(w.width, w.arm ? 0 : w.height)));
}

function sizeCanvases() {
  const w = world();
  const s = scale(w);
  for (const id of ["truth", "truth-overlay", "pred", "pred-overlay"]) {
    $(id).width = w.width * s;
    $(id).height = w.height * s;
  }
}

const scratch = document.createElement("canvas");

// Draw H x W pixels (RGBA bytes) onto a canvas, scaled up without smoothing.
function blit(canvas, rgba, w, h, x = 0, y = 0, s = canvas.width / w) {
  scratch.width = w;
  scratch.height = h;
  scratch.getContext("2d").putImageData(new ImageData(rgba, w, h), 0, 0);
  const ctx = canvas.getContext("2d");
  ctx.imageSmoothingEnabled = false;
  ctx.drawImage(scratch, x, y, w * s, h * s);
}

function grayRGBA(bytes) {
  const out = new Uint8ClampedArray(bytes.length * 4);
  for (let i = 0; i < bytes.length; i++) {
    out[4 * i] = out[4 * i + 1] = out[4 * i + 2] = bytes[i];
    out[4 * i + 3] = 255;
  }
  return out;
}

// Orange for positive activity, green for negative (as nfwm animate and the paper's Fig. 6).
function signedRGBA(bytes) {
  const out = new Uint8ClampedArray(bytes.length * 4);
  for (let i = 0; i < bytes.length; i++) {
    const v = (bytes[i] - 128) / 127;
    out[4 * i] = v > 0 ? 255 * v : 0;
    out[4 * i + 1] = v > 0 ? 140 * v : -160 * v;
    out[4 * i + 2] = v > 0 ? 0 : -80 * v;
    out[4 * i + 3] = 255;
  }
  return out;
}

function drawFrame(h, payload) {
  last = h;
  const hw = h.height * h.width;
  if ($("truth").width !== h.width * scale(world())) sizeCanvases();
  blit($("truth"), grayRGBA(payload.subarray(0, hw)), h.width, h.height);
  blit($("pred"), grayRGBA(payload.subarray(hw, 2 * hw)), h.width, h.height);
  drawMaps(h, h.maps ? payload.subarray(2 * hw) : null);
  drawOverlays(h);
  showStats(h);
  $("play").textContent = h.playing ? "pause" : "play";
  document.body.dataset.t = h.t;
}

function drawMaps(h, bytes) {
  const canvas = $("maps");
  $("no-maps").hidden = h.channels > 0;
  canvas.hidden = h.channels === 0;
  if (!h.channels) return;
  const cols = Math.max(1, Math.ceil(Math.sqrt((h.channels * h.height) / h.width)));
  const rows = Math.ceil(h.channels / cols);
  const s = Math.max(1, Math.floor(Math.min(520 / (cols * (h.width + 1)), 400 / (rows * (h.height + 1)))));
  const cw = (h.width + 1) * s;
  const ch = (h.height + 1) * s;
  if (canvas.width !== cols * cw || canvas.height !== rows * ch) {
    canvas.width = cols * cw;
    canvas.height = rows * ch;
  }
  const ctx = canvas.getContext("2d");
  ctx.fillStyle = "#1e1e1e";
  ctx.fillRect(0, 0, canvas.width, canvas.height);
  const hw = h.height * h.width;
  for (let c = 0; c < h.channels; c++) {
    const x = (c % cols) * cw;
    const y = Math.floor(c / cols) * ch;
    if (bytes) blit(canvas, signedRGBA(bytes.subarray(c * hw, (c + 1) * hw)), h.width, h.height, x, y, s);
    if (c < h.gated) {
      const name = hello.motor_names[c] || `motor ${c}`;
      ctx.strokeStyle = "#7fd7ff";
      ctx.lineWidth = 2;
      ctx.strokeRect(x + 1, y + 1, h.width * s - 2, h.height * s - 2);
      ctx.font = "11px sans-serif";
      ctx.fillStyle = "rgba(0, 0, 0, 0.6)";
      ctx.fillRect(x + 2, y + 2, ctx.measureText(name).width + 6, 14);
      ctx.fillStyle = "#7fd7ff";
      ctx.fillText(`${name}`, x + 5, y + 13);
    }
  }
}

function drawOverlays(h) {
  for (const id of ["truth-overlay", "pred-overlay"]) {
    const canvas = $(id);
    const ctx = canvas.getContext("2d");
    ctx.clearRect(0, 0, canvas.width, canvas.height);
    if (h.trail_true) {
      const s = canvas.width / h.width;
      trail(ctx, h.trail_true, s, COLOURS.truth);
      trail(ctx, h.trail_pred, s, COLOURS.pred);
      for (const i of h.teleports) {
        const p = h.trail_pred[i];
        if (!p) continue;
        ctx.strokeStyle = COLOURS.teleport;
        ctx.lineWidth = 2;
        ctx.beginPath();
        ctx.arc((p[0] + 0.5) * s, (p[1] + 0.5) * s, 9, 0, 2 * Math.PI);
        ctx.stroke();
        ctx.fillStyle = COLOURS.teleport;
        ctx.font = "11px sans-serif";
        ctx.fillText("teleport", (p[0] + 0.5) * s + 11, (p[1] + 0.5) * s - 6);
      }
    }
    if (h.imagining && id === "truth-overlay") {
      ctx.fillStyle = "rgba(20, 20, 40, 0.55)";
      ctx.fillRect(0, 0, canvas.width, canvas.height);
      ctx.fillStyle = "#ddd";
      ctx.font = "14px sans-serif";
      ctx.fillText("imagining: the real world is stopped", 10, 20);
    }
  }
  drawDrag();
}

function trail(ctx, points, s, colour) {
  ctx.strokeStyle = colour;
  ctx.fillStyle = colour;
  ctx.lineWidth = 1.5;
  ctx.beginPath();
  let pen = false;
  for (const p of points) {
    if (!p) {
      pen = false;
      continue;
    }
    const x = (p[0] + 0.5) * s;
    const y = (p[1] + 0.5) * s;
    if (pen) ctx.lineTo(x, y);
    else ctx.moveTo(x, y);
    pen = true;
  }
  ctx.stroke();
  for (const p of points) if (p) ctx.fillRect((p[0] + 0.5) * s - 1.5, (p[1] + 0.5) * s - 1.5, 3, 3);
}

function fmt(v, digits = 4) {
  return v === null || v === undefined ? "-" : v.toFixed(digits);
}

function showStats(h) {
  const phase = h.idle ? "idle" : h.t < h.n_observed ? `observing ${h.t + 1}/${h.n_observed}` : h.imagining ? "imagining" : "blind";
  $("phase").textContent = phase;
  $("phase").className = `pill ${h.idle ? "" : h.t < h.n_observed ? "observed" : "blind"}`;
  if (h.trail_true) {
    $("p-step").textContent = h.idle ? "-" : `${h.t} / ${world().steps - 1}${h.done ? " (done)" : ""}`;
    $("p-error").textContent = fmt(h.error);
    $("p-mean").textContent = fmt(h.mean_error);
    const p = h.trail_pred[h.trail_pred.length - 1];
    const q = h.trail_true[h.trail_true.length - 1];
    $("p-centroid").textContent = h.blind && p && q ? `${Math.hypot(p[0] - q[0], p[1] - q[1]).toFixed(2)} px` : "-";
    $("p-teleports").textContent = h.idle ? "-" : `${h.teleports.length}`;
  } else {
    $("a-step").textContent = `${h.t} (${h.mode}, ${h.driver})`;
    $("a-error").textContent = fmt(h.error);
    $("a-caught").textContent = h.caught ? "yes" : "no";
    $("a-value").textContent = h.catch_value === null ? "no catch predictor in this run" : fmt(h.catch_value, 3);
    if (h.driver === "policy") setSliders(h.motor);
  }
}

// ---- launching (ball, puck) ------------------------------------------------------------

function fieldPoint(event) {
  const canvas = $("truth-overlay");
  const rect = canvas.getBoundingClientRect();
  const w = world();
  return [((event.clientX - rect.left) / rect.width) * w.width - 0.5, ((event.clientY - rect.top) / rect.height) * w.height - 0.5];
}

function launchVelocity() {
  let vx = (drag.x1 - drag.x0) / DRAG_PX_PER_STEP;
  let vy = (drag.y1 - drag.y0) / DRAG_PX_PER_STEP;
  const max = hello.limits.launch_speed;
  const speed = Math.hypot(vx, vy);
  if (speed > max) [vx, vy] = [(vx * max) / speed, (vy * max) / speed];
  return [vx, vy];
}

function drawDrag() {
  if (!drag) return;
  const canvas = $("truth-overlay");
  const ctx = canvas.getContext("2d");
  const s = canvas.width / world().width;
  const [vx, vy] = launchVelocity();
  const [x0, y0] = [(drag.x0 + 0.5) * s, (drag.y0 + 0.5) * s];
  const [x1, y1] = [x0 + vx * DRAG_PX_PER_STEP * s, y0 + vy * DRAG_PX_PER_STEP * s];
  ctx.strokeStyle = "#fff";
  ctx.lineWidth = 2;
  ctx.beginPath();
  ctx.arc(x0, y0, 5, 0, 2 * Math.PI);
  ctx.moveTo(x0, y0);
  ctx.lineTo(x1, y1);
  ctx.stroke();
  ctx.fillStyle = "#fff";
  ctx.font = "12px sans-serif";
  ctx.fillText(`${Math.hypot(vx, vy).toFixed(2)} px/step`, x1 + 6, y1);
}

$("truth-stack").addEventListener("pointerdown", (event) => {
  if (!hello || world().arm) return;
  const [x, y] = fieldPoint(event);
  drag = { x0: x, y0: y, x1: x, y1: y };
  $("truth-stack").setPointerCapture(event.pointerId);
  if (last) drawOverlays(last);
});
$("truth-stack").addEventListener("pointermove", (event) => {
  if (!drag) return;
  [drag.x1, drag.y1] = fieldPoint(event);
  if (last) drawOverlays(last);
});
$("truth-stack").addEventListener("pointerup", () => {
  if (!drag) return;
  const w = world();
  const [vx, vy] = launchVelocity();
  const clamp = (v) => Math.min(1, Math.max(0, v));
  send({ type: "launch", x: clamp(drag.x0 / (w.width - 1)), y: clamp(drag.y0 / (w.height - 1)), vx, vy });
  drag = null;
  say("");
});

// ---- the arm -----------------------------------------------------------------------------

const MOTOR_FIELDS = ["shoulder_c", "shoulder_r", "elbow_c", "elbow_r"];

function setSliders(values) {
  values.forEach((v, i) => {
    $(`m${i}`).value = v;
    $(`m${i}-out`).textContent = Number(v).toFixed(2);
  });
}

function setSlidersEnabled(on) {
  for (let i = 0; i < 4; i++) $(`m${i}`).disabled = !on;
}

function sendMotor() {
  const msg = { type: "motor" };
  MOTOR_FIELDS.forEach((f, i) => {
    msg[f] = Number($(`m${i}`).value);
    $(`m${i}-out`).textContent = msg[f].toFixed(2);
  });
  send(msg);
}

for (let i = 0; i < 4; i++) $(`m${i}`).addEventListener("input", sendMotor);
$("drop").addEventListener("click", () => send({ type: "drop" }));
document.querySelectorAll("input[name=mode]").forEach((r) => r.addEventListener("change", () => send({ type: "mode", mode: r.value })));
document.querySelectorAll("input[name=driver]").forEach((r) => r.addEventListener("change", () => send({ type: "driver", driver: r.value })));

const KEYS = { q: [0, 1], a: [0, -1], w: [1, 1], s: [1, -1], e: [2, 1], d: [2, -1], r: [3, 1], f: [3, -1] };
document.addEventListener("keydown", (event) => {
  if (!hello || event.target.tagName === "SELECT" || event.ctrlKey || event.metaKey || event.altKey) return;
  const key = event.key.toLowerCase();
  if (key === " ") {
    event.preventDefault();
    $("play").click();
  } else if (key === "n") {
    send({ type: "step" });
  } else if (world().arm && key === "b") {
    send({ type: "drop" });
  } else if (world().arm && KEYS[key] && status.driver !== "policy") {
    const [i, sign] = KEYS[key];
    const slider = $(`m${i}`);
    slider.value = Number(slider.value) + sign * 0.05 * (Number(slider.max) - Number(slider.min));
    sendMotor();
  }
});

// ---- playback and selection -------------------------------------------------------------

$("play").addEventListener("click", () => send({ type: last && last.playing ? "pause" : "play" }));
$("step").addEventListener("click", () => send({ type: "step" }));
$("reset").addEventListener("click", () => send({ type: "reset" }));
$("speed").addEventListener("input", () => {
  $("speed-out").textContent = $("speed").value;
  send({ type: "speed", value: Number($("speed").value) });
});
$("gif").addEventListener("click", () => {
  say("making the GIF...");
  send({ type: "gif" });
});
$("world").addEventListener("change", () => {
  const name = $("world").value;
  send({ type: "select", world: name, model: Object.keys(hello.worlds[name].models)[0] });
});
$("model").addEventListener("change", () => send({ type: "select", world: status.world, model: $("model").value }));
