// Session app front end: plain JS, no build step, no CDN.
// State arrives over a WebSocket at 30-60 Hz; the canvas is drawn at the screen's refresh rate,
// interpolating between the two newest samples so the cursor moves smoothly.
"use strict";

const $ = (id) => document.getElementById(id);
const canvas = $("scene");
const ctx = canvas.getContext("2d");
const token = new URLSearchParams(location.search).get("token") || "";

const view = {
  scene: null,        // {bounds:[xmin,ymin,xmax,ymax], boundary:[[x,y]], exercises:[...]}
  trial: null,        // {path:[[x,y]], channel_width, targets:[[x,y]]}
  prev: null, last: null, lastAt: 0, prevAt: 0,
  track: [], showTrack: true, showLinks: false,
  feedbackUntil: 0,
  framesSeen: 0,
};
window.rehabView = view; // for tests and debugging

let ws = null;
function connect() {
  const proto = location.protocol === "https:" ? "wss" : "ws";
  ws = new WebSocket(`${proto}://${location.host}/ws?token=${encodeURIComponent(token)}`);
  ws.onopen = () => setStatus("warn", "Connected to the session app. Waiting for the robot…");
  ws.onclose = () => {
    setStatus("bad", "Lost contact with the session app. Reconnecting…");
    // the new connection is locked on the server: ask for the PIN again
    $("specialist").hidden = true;
    $("login").hidden = false;
    setTimeout(connect, 1000);
  };
  ws.onmessage = (ev) => handle(JSON.parse(ev.data));
}

function send(msg) {
  if (ws && ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify(msg));
}

function handle(msg) {
  if (msg.type === "scene") {
    view.scene = msg;
    touch(100);
    fillExercises(msg.exercises || []);
    // (not over edits not yet saved: a reconnect sends the scene again)
    if (msg.plan_text !== undefined && !view.planEdited) $("plan-text").value = msg.plan_text;
  } else if (msg.type === "trial") {
    view.trial = msg;
    view.track = [];
    touch(100);
  } else if (msg.type === "state") {
    view.prev = view.last; view.prevAt = view.lastAt;
    view.last = msg; view.lastAt = performance.now();
    view.framesSeen += 1;
    const p = view.prev;
    if (!p || moved(p.hand, msg.hand) || moved(p.target, msg.target) || p.paused !== msg.paused) {
      touch(Math.max(40, view.lastAt - view.prevAt));
    }
    // the track keeps a point per 1.5 mm of movement (at most 1500): cheap to draw
    const tk = view.track;
    if (msg.hand && (!tk.length || Math.hypot(msg.hand[0] - tk[tk.length - 1][0],
                                              msg.hand[1] - tk[tk.length - 1][1]) > 1.5e-3)) {
      tk.push(msg.hand);
      if (tk.length > 1500) tk.splice(0, tk.length - 1500);
    }
    updatePanel(msg);
  } else if (msg.type === "event") {
    if (msg.kind === "SUCCESS") showFeedback(msg.message || "Well done!");
  } else if (msg.type === "login") {
    $("login-msg").textContent = msg.ok ? "" : msg.message;
    $("login-msg").className = "msg err";
    if (msg.ok) {
      $("login").hidden = true;
      $("specialist").hidden = false;
      if (msg.presets) view.presets = msg.presets;
      loadPreset();
    }
  } else if (msg.type === "result") {
    if (msg.target === "feedback") { showFeedback(msg.message); return; }
    const el = $(msg.target || "imp-msg");
    if (el) { el.textContent = msg.message; el.className = "msg " + (msg.ok ? "ok" : "err"); }
    if (msg.target === "plan-msg" && msg.ok) view.planEdited = false;
    if (msg.presets) view.presets = msg.presets;
  }
}

// touch the DOM only when a value changes: 50 state messages a second, few changes
function setText(id, v) { const el = $(id); v = String(v); if (el.textContent !== v) el.textContent = v; }
function setProp(id, k, v) { const el = $(id); if (el[k] !== v) el[k] = v; }

function setStatus(level, text, help) {
  setProp("status-dot", "className", "dot " + level);
  setText("status-text", text);
  setText("status-help", help || "");
}

function updatePanel(s) {
  const st = s.status || {};
  setStatus(st.level || "warn", st.text || "", st.action || "");
  setText("exercise", s.exercise_label || "–");
  setText("task", s.running ? (s.task || "") : "");
  setText("reps", s.reps ?? 0);
  setText("reps-total", s.reps_total ?? "–");
  setText("time-left", s.time_left_s == null ? "–" : fmtTime(s.time_left_s));
  const frac = s.progress ?? 0;
  const w = `${Math.round(100 * Math.min(1, Math.max(0, frac)))}%`;
  if ($("bar-fill").style.width !== w) $("bar-fill").style.width = w;
  setProp("start", "disabled", !!s.running);
  setProp("pause", "disabled", !s.running);
  setText("pause", s.paused ? "Continue" : "Pause");
}

function fmtTime(sec) {
  sec = Math.max(0, Math.round(sec));
  return `${Math.floor(sec / 60)}:${String(sec % 60).padStart(2, "0")}`;
}

function showFeedback(text) {
  $("feedback").textContent = text;
  view.feedbackUntil = performance.now() + 1200;
}

// ---- drawing -------------------------------------------------------------------------------
function toPx(p) {
  const b = (view.scene && view.scene.bounds) || [-0.35, 0.05, 0.35, 0.6];
  const sx = canvas.width / (b[2] - b[0]);
  const sy = canvas.height / (b[3] - b[1]);
  const s = Math.min(sx, sy);
  const ox = (canvas.width - s * (b[2] - b[0])) / 2;
  const oy = (canvas.height - s * (b[3] - b[1])) / 2;
  return [ox + (p[0] - b[0]) * s, canvas.height - (oy + (p[1] - b[1]) * s)];
}
function scale() {
  const b = (view.scene && view.scene.bounds) || [-0.35, 0.05, 0.35, 0.6];
  return Math.min(canvas.width / (b[2] - b[0]), canvas.height / (b[3] - b[1]));
}
function poly(points, close) {
  if (!points || points.length < 2) return;
  ctx.beginPath();
  const p0 = toPx(points[0]);
  ctx.moveTo(p0[0], p0[1]);
  for (let i = 1; i < points.length; i++) { const p = toPx(points[i]); ctx.lineTo(p[0], p[1]); }
  if (close) ctx.closePath();
  ctx.stroke();
}
function lerp(a, b, t) { return [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t]; }

// redraw only when something changed or the cursor is still gliding between two samples:
// an idle page costs the machine (and the control loop next to it) nothing
let dirtyUntil = 0;
function touch(ms) { dirtyUntil = Math.max(dirtyUntil, performance.now() + (ms || 0)); }

function draw() {
  if (performance.now() > view.feedbackUntil && $("feedback").textContent) {
    $("feedback").textContent = "";
  }
  if (performance.now() > dirtyUntil + 50 || document.hidden) {
    requestAnimationFrame(draw);
    return;
  }
  paint();
  requestAnimationFrame(draw);
}

function paint() {
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  if (view.scene && view.scene.boundary) {
    ctx.strokeStyle = "#ccc"; ctx.lineWidth = 3; ctx.setLineDash([10, 8]);
    poly(view.scene.boundary, true); ctx.setLineDash([]);
  }
  const tr = view.trial;
  if (tr && tr.path && tr.path.length > 1) {
    if (tr.channel_width) {
      ctx.strokeStyle = "rgba(86,180,233,0.35)"; ctx.lineCap = "round"; ctx.lineJoin = "round";
      ctx.lineWidth = Math.max(4, tr.channel_width * scale());
      poly(tr.path, false);
    }
    ctx.strokeStyle = "#999"; ctx.lineWidth = 3; poly(tr.path, false);
  }
  const s = view.last;
  if (!s) return;
  // interpolate between the two newest samples over one sample interval
  let hand = s.hand;
  if (view.prev && view.prev.hand && s.hand) {
    const dt = Math.max(1, view.lastAt - view.prevAt);
    const a = Math.min(1, (performance.now() - view.lastAt) / dt);
    hand = lerp(view.prev.hand, s.hand, a);
  }
  if (view.showTrack && view.track.length > 1) {
    ctx.strokeStyle = "rgba(0,114,178,0.45)"; ctx.lineWidth = 3; poly(view.track, false);
  }
  if (view.showLinks && s.links) {
    ctx.strokeStyle = "#444"; ctx.lineWidth = 8; ctx.lineCap = "round"; poly(s.links, false);
  }
  if (s.target) {
    const t = toPx(s.target);
    ctx.fillStyle = "#e69f00"; ctx.beginPath();
    ctx.arc(t[0], t[1], Math.max(18, (s.target_radius || 0.015) * scale()), 0, 2 * Math.PI);
    ctx.fill();
  }
  if (hand) {
    const h = toPx(hand);
    ctx.fillStyle = "#0072b2"; ctx.strokeStyle = "#fff"; ctx.lineWidth = 4;
    ctx.beginPath(); ctx.arc(h[0], h[1], 14, 0, 2 * Math.PI); ctx.fill(); ctx.stroke();
  }
}

// ---- controls ------------------------------------------------------------------------------
$("start").onclick = () => send({ cmd: "start" });
$("pause").onclick = () => send({ cmd: view.last && view.last.paused ? "resume" : "pause" });
// STOP first, before anything else: the page's clock goes along so the app can tell the delay
const stop = () => send({ cmd: "stop", sent_at: Date.now() });
$("stop").onclick = stop;
document.addEventListener("keydown", (e) => { if (e.key === "Escape") stop(); });
$("show-track").onchange = (e) => { view.showTrack = e.target.checked; touch(100); };
$("show-links").onchange = (e) => { view.showLinks = e.target.checked; touch(100); };
window.addEventListener("resize", () => touch(100));

// more than half a millimetre (under a pixel) counts as a move
function moved(a, b) {
  if (!a || !b) return a !== b;
  return Math.hypot(a[0] - b[0], a[1] - b[1]) > 5e-4;
}

function selectTab(which) {
  const patient = which === "patient";
  $("tab-patient").setAttribute("aria-selected", String(patient));
  $("tab-specialist").setAttribute("aria-selected", String(!patient));
  $("view-patient").hidden = !patient;
  $("view-specialist").hidden = patient;
}
$("tab-patient").onclick = () => selectTab("patient");
$("tab-specialist").onclick = () => selectTab("specialist");

$("login").onsubmit = (e) => { e.preventDefault(); send({ cmd: "login", pin: $("pin").value }); };
$("choose").onsubmit = (e) => {
  e.preventDefault();
  send({ cmd: "select", exercise: $("sel-exercise").value, level: +$("sel-level").value,
         seconds: +$("sel-seconds").value });
};
function loadPreset() {
  const p = view.presets && view.presets[$("imp-exercise").value];
  const lv = p && p[$("imp-level").value];
  if (lv) { $("imp-stiffness").value = lv.stiffness; $("imp-damping").value = lv.damping; }
}
$("imp-exercise").onchange = loadPreset;
$("imp-level").onchange = loadPreset;
$("impedance").onsubmit = (e) => {
  e.preventDefault();
  send({ cmd: "set_preset", exercise: $("imp-exercise").value, level: +$("imp-level").value,
         stiffness: +$("imp-stiffness").value, damping: +$("imp-damping").value,
         who: $("imp-who").value });
};
$("plan-text").addEventListener("input", () => { view.planEdited = true; });
// a connection that is open but brings no state (the app stalled): say so, not the last status
setInterval(() => {
  if (ws && ws.readyState === WebSocket.OPEN && view.lastAt &&
      performance.now() - view.lastAt > 2000) {
    setStatus("bad", "No live data from the session app.", "If this lasts, press STOP.");
  }
}, 500);
$("plan").onsubmit = (e) => { e.preventDefault(); send({ cmd: "set_plan", text: $("plan-text").value }); };

function fillExercises(list) {
  for (const id of ["sel-exercise", "imp-exercise"]) {
    const sel = $(id);
    if (sel.options.length) continue;
    for (const ex of list) {
      const o = document.createElement("option");
      o.value = ex.name; o.textContent = ex.label || ex.name; sel.appendChild(o);
    }
  }
}

connect();
requestAnimationFrame(draw);
