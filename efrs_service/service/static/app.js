// EFRS live status page. Plain script, no build step, no external resources: it must work on a
// clinic laptop with no internet.
//
// Messages only update `state`; one requestAnimationFrame loop draws from the newest state, so a
// burst of messages never queues rendering work and the page cannot fall behind the stream.
"use strict";

(() => {
  const CLASSES = ["level_ground", "up_stairs", "down_stairs", "up_ramp", "down_ramp"];
  const LABELS = {
    level_ground: "Level ground",
    up_stairs: "Up stairs",
    down_stairs: "Down stairs",
    up_ramp: "Up ramp",
    down_ramp: "Down ramp",
  };
  const REASONS = {
    no_points: "No depth points",
    too_few_slab_points: "Too few points ahead",
    bad_orientation: "Camera orientation out of range",
    imu_stale: "IMU data late",
    imu_disconnected: "IMU disconnected",
    camera_stale: "Camera frames late",
    camera_disconnected: "Camera disconnected",
    replay_finished: "Replay finished",
    internal_error: "Pipeline error",
    starting: "Starting",
    stale: "Estimate too old",
    out_of_distribution: "something no terrain class describes",
    no_floor: "no floor in view",
    short_window: "too little ground in view",
    low_confidence: "filter unsure",
  };
  // Reasons that mean the data itself is missing or old, as opposed to one frame the pipeline
  // could not read (e.g. too few points when the camera looks at the sky): only these raise the banner.
  const STALE_REASONS = new Set([
    "imu_stale", "imu_disconnected", "camera_stale", "camera_disconnected",
    "replay_finished", "starting", "stale",
  ]);
  const SILENCE_MS = 300; // the server sends at least every ~50 ms, even when invalid
  const PING_AFTER_MS = 1000;
  const DEAD_AFTER_MS = 4000; // a half-open socket never fires onclose by itself
  const BACKOFF_MIN_MS = 250;
  const BACKOFF_MAX_MS = 5000;
  const TIMELINE_MS = 30000;
  const TIMELINE_DRAW_MS = 50;
  const VIEW_PERIOD_MS = 100; // the server rebuilds the view at <= 10 Hz; polling faster buys nothing
  const STATUS_PERIOD_MS = 1000;
  const FILES_PERIOD_MS = 5000;
  const VIEW_OLD_MS = 1000;
  // A one-message hole (a replay's lap seam, one late frame) would flash the banner for a single
  // frame, too short to read: once raised it stays up this long after the last problem.
  const BANNER_HOLD_MS = 1000;
  const TOKEN_KEY = "efrs.apiToken";

  const $ = (id) => document.getElementById(id);
  const el = {
    banner: $("banner"), bannerTitle: $("banner-title"), bannerDetail: $("banner-detail"),
    connection: $("connection"), serviceInfo: $("service-info"),
    mode: $("mode"), confidence: $("confidence"), slope: $("slope"),
    stairWidth: $("stair-width"), stairHeight: $("stair-height"), flightWidth: $("flight-width"),
    flightHeight: $("flight-height"), rawMode: $("raw-mode"), age: $("age"),
    nextChange: $("next-change"), countdown: $("countdown"),
    probabilities: $("probabilities"), timeline: $("timeline"), legend: $("legend"),
    sideview: $("sideview"), image: $("image"), imageInfo: $("image-info"), loopInfo: $("loop-info"),
    token: $("token"), recordName: $("record-name"), recordDuration: $("record-duration"),
    recordStart: $("record-start"), recordStop: $("record-stop"), replayToggle: $("replay-toggle"),
    recordStatus: $("record-status"), recordError: $("record-error"), recordFiles: $("record-files"),
  };
  const sensorEls = {};
  for (const name of ["camera", "imu"]) {
    sensorEls[name] = {
      state: $(`${name}-state`), rate: $(`${name}-rate`), age: $(`${name}-age`),
      reconnects: $(`${name}-reconnects`), error: $(`${name}-error`),
    };
  }

  const css = getComputedStyle(document.documentElement);
  const colour = (name) => css.getPropertyValue(`--${name}`).trim() || "#888";
  // "unknown" is a valid answer (a wall, no floor...), not an invalid frame: it gets its own colour.
  const COLOURS = Object.fromEntries([...CLASSES, "unknown"].map((c) => [c, colour(c)]));
  const INVALID_COLOUR = colour("invalid");

  const state = {
    socket: null,
    socketOpen: false,
    lastRx: 0, // any frame from the server, pongs included
    pingSent: false,
    backoffMs: BACKOFF_MIN_MS,
    reconnectAt: null,
    latest: null,
    latestAt: 0,
    dirty: true,
    wasFresh: null,
    runs: [], // timeline: {t0, t1, mode, raw}, mode/raw null when invalid
    view: null,
    viewDirty: false,
    status: null,
    statusDirty: false,
    files: null,
    busy: false,
  };

  // Skips DOM writes when nothing changed: the render loop runs at display rate.
  const shown = new WeakMap();
  function setText(node, text) {
    if (shown.get(node) !== text) {
      shown.set(node, text);
      node.textContent = text;
    }
  }
  function setClass(node, name) {
    if (node.className !== name) node.className = name;
  }

  const fmtMs = (ms) => (ms == null ? "—" : ms < 1000 ? `${Math.round(ms)} ms` : `${(ms / 1000).toFixed(1)} s`);
  const fmtPct = (p) => (p == null ? "—" : `${Math.round(p * 100)} %`);
  const fmtLength = (m) => (m == null ? "—" : m < 1 ? `${(m * 100).toFixed(1)} cm` : `${m.toFixed(2)} m`);
  // Under a stair feature, the flight's value (the median of its recent frames), which is there
  // also where this frame could not measure it.
  const fmtFlight = (m) => (m == null ? "" : `flight ${fmtLength(m)}`);
  const fmtSlope = (d) => (d == null ? "—" : `${d > 0 ? "+" : d < 0 ? "−" : ""}${Math.abs(d).toFixed(1)}°`);
  const fmtHz = (hz) => (hz == null ? "—" : `${Number(hz).toFixed(1)} Hz`);
  const label = (mode) => LABELS[mode] || (mode ? String(mode) : "—");
  const reasonText = (reason) => REASONS[reason] || (reason ? String(reason).replace(/_/g, " ") : "No estimate");

  // -- WebSocket --------------------------------------------------------------------------

  function streamUrl() {
    const scheme = location.protocol === "https:" ? "wss:" : "ws:";
    return `${scheme}//${location.host}/api/v1/stream`;
  }

  function connect() {
    state.reconnectAt = null;
    let ws;
    try {
      ws = new WebSocket(streamUrl());
    } catch (err) {
      scheduleReconnect();
      return;
    }
    state.socket = ws;
    ws.onopen = () => {
      state.socketOpen = true;
      state.lastRx = performance.now();
      state.pingSent = false;
      state.dirty = true;
    };
    ws.onmessage = (event) => {
      const now = performance.now();
      state.lastRx = now;
      state.pingSent = false;
      let msg;
      try {
        msg = JSON.parse(event.data);
      } catch (err) {
        return;
      }
      if (!msg || msg.type === "pong" || typeof msg.seq !== "number") return;
      state.latest = msg;
      state.latestAt = now;
      state.dirty = true;
      // Only a stream that delivers counts as recovered; a server that accepts then drops would
      // otherwise be hammered at the shortest delay.
      state.backoffMs = BACKOFF_MIN_MS;
      record(now, msg);
    };
    ws.onclose = () => {
      if (state.socket === ws) socketLost();
    };
    ws.onerror = () => {}; // onclose follows and handles it
  }

  function socketLost() {
    const ws = state.socket;
    state.socket = null;
    state.socketOpen = false;
    state.dirty = true;
    if (ws) {
      ws.onopen = ws.onmessage = ws.onclose = ws.onerror = null;
      try {
        ws.close();
      } catch (err) {
        // already closed
      }
    }
    scheduleReconnect();
  }

  function scheduleReconnect() {
    const jitter = 0.8 + 0.4 * Math.random(); // several open pages should not reconnect in lockstep
    const delay = state.backoffMs * jitter;
    state.backoffMs = Math.min(BACKOFF_MAX_MS, state.backoffMs * 2);
    state.reconnectAt = performance.now() + delay;
    setTimeout(connect, delay);
  }

  function watchSocket() {
    const ws = state.socket;
    if (!ws || !state.socketOpen) return;
    const quiet = performance.now() - state.lastRx;
    if (quiet > DEAD_AFTER_MS) {
      socketLost();
    } else if (quiet > PING_AFTER_MS && !state.pingSent) {
      state.pingSent = true;
      try {
        ws.send(JSON.stringify({ type: "ping" }));
      } catch (err) {
        socketLost();
      }
    }
  }

  // -- timeline data ------------------------------------------------------------------------

  function record(now, msg) {
    const mode = msg.valid ? msg.mode ?? null : null;
    const raw = msg.valid ? msg.raw_mode ?? null : null;
    const runs = state.runs;
    const last = runs[runs.length - 1];
    const contiguous = last && now - last.t1 <= SILENCE_MS;
    if (contiguous) last.t1 = now;
    if (!contiguous || last.mode !== mode || last.raw !== raw) runs.push({ t0: now, t1: now, mode, raw });
    const cutoff = now - TIMELINE_MS;
    let drop = 0;
    while (drop < runs.length - 1 && runs[drop].t1 < cutoff) drop++;
    if (drop) runs.splice(0, drop);
  }

  // -- rendering ------------------------------------------------------------------------------

  function isFresh(now) {
    return state.socketOpen && state.latest !== null && now - state.latestAt <= SILENCE_MS;
  }

  function renderMessage(now) {
    const msg = state.latest;
    const fresh = isFresh(now);
    if (!fresh || !msg || !msg.valid || !msg.mode) {
      let text;
      if (!state.socketOpen) text = "No connection";
      else if (!msg) text = "Waiting for data";
      else if (!fresh) text = "No data";
      else text = reasonText(msg.reason);
      setText(el.mode, text);
      setClass(el.mode, "mode mode-none");
      el.mode.dataset.mode = "";
      for (const node of [el.confidence, el.slope, el.stairWidth, el.stairHeight, el.rawMode, el.nextChange, el.countdown]) {
        setText(node, "—");
      }
      setText(el.flightWidth, "");
      setText(el.flightHeight, "");
    } else {
      setText(el.mode, msg.mode === "unknown" ? `Unknown: ${reasonText(msg.unknown_reason)} (holding ${label(msg.held_mode)})` : label(msg.mode));
      setClass(el.mode, `mode mode-${CLASSES.includes(msg.mode) ? msg.mode : "none"}`);
      el.mode.dataset.mode = msg.mode;
      setText(el.confidence, fmtPct(msg.confidence));
      setText(el.slope, fmtSlope(msg.slope_deg));
      setText(el.stairWidth, fmtLength(msg.stair_width_m));
      setText(el.stairHeight, fmtLength(msg.stair_height_m));
      setText(el.flightWidth, fmtFlight(msg.flight_width_m));
      setText(el.flightHeight, fmtFlight(msg.flight_height_m));
      setText(el.rawMode, label(msg.raw_mode));
      renderNextChange(msg);
    }
    // An invalid message's age is its own, not a frame's: the sensor rows show how old the data is.
    setText(el.age, msg && fresh && msg.valid ? fmtMs(msg.age_ms) : "—");
    renderProbabilities(fresh && msg && msg.valid ? msg.probabilities : null);
    renderSensors(msg && state.socketOpen ? msg.sensors : null);
  }

  // The next terrain change: where, and in how long at the walking speed. "—" is "no change in
  // view"; a distance with no time yet is a change seen before the speed has settled.
  function renderNextChange(msg) {
    const d = msg.transition_distance_m;
    if (d == null) {
      setText(el.nextChange, "—");
      setText(el.countdown, "—");
      return;
    }
    const sd = msg.transition_distance_sd_m;
    setText(el.nextChange, `${label(msg.transition_to)} in ${fmtLength(d)}${sd == null ? "" : ` ± ${fmtLength(sd)}`}`);
    const t = msg.time_to_transition_s;
    const tsd = msg.time_to_transition_sd_s;
    // Hundredths: a 45 fps camera's frame is 0.02 s, and the sd is often a few of them.
    setText(el.countdown, t == null ? "speed settling" : `${t.toFixed(2)} s${tsd == null ? "" : ` ± ${tsd.toFixed(2)} s`}`);
  }

  const probRows = {};
  function buildProbabilities() {
    for (const c of CLASSES) {
      const row = document.createElement("div");
      row.className = "prob-row";
      const name = document.createElement("span");
      name.textContent = LABELS[c];
      const bar = document.createElement("div");
      bar.className = "prob-bar";
      const fill = document.createElement("div");
      fill.className = "prob-fill";
      fill.style.background = COLOURS[c];
      bar.appendChild(fill);
      const value = document.createElement("span");
      value.className = "prob-value";
      row.append(name, bar, value);
      el.probabilities.appendChild(row);
      probRows[c] = { fill, value };
    }
  }

  function renderProbabilities(probabilities) {
    for (const c of CLASSES) {
      const p = probabilities ? probabilities[c] : null;
      const width = p == null ? "0%" : `${(p * 100).toFixed(1)}%`;
      if (probRows[c].fill.style.width !== width) probRows[c].fill.style.width = width;
      setText(probRows[c].value, fmtPct(p));
    }
  }

  function stateClass(s) {
    if (s === "streaming") return "state state-ok";
    if (s === "connecting" || s === "stale") return "state state-warn";
    return "state state-bad";
  }

  function renderSensors(sensors) {
    for (const name of ["camera", "imu"]) {
      const s = sensors ? sensors[name] : null;
      const e = sensorEls[name];
      setText(e.state, s ? s.state : "unknown");
      setClass(e.state, s ? stateClass(s.state) : "state state-bad");
      setText(e.rate, s ? fmtHz(s.rate_hz) : "—");
      setText(e.age, s ? fmtMs(s.age_ms) : "—");
      const maxAge = state.status && state.status.service ? state.status.service.max_age_ms : null;
      setClass(e.age, s && s.age_ms != null && s.age_ms > (maxAge || 100) ? "state-bad" : "");
      setText(e.error, s && s.last_error ? `last error: ${s.last_error}` : "");
    }
  }

  function problems(now) {
    if (!state.socketOpen) {
      const wait = state.reconnectAt == null ? 0 : Math.max(0, state.reconnectAt - now);
      return ["NO CONNECTION TO THE SERVICE", wait > 0 ? [`reconnecting in ${fmtMs(wait)}`] : ["connecting…"]];
    }
    const msg = state.latest;
    if (!msg) return ["NO DATA YET", ["waiting for the first estimate"]];
    const found = [];
    const silent = now - state.latestAt;
    if (silent > SILENCE_MS) found.push(`no estimate for ${fmtMs(silent)}`);
    if (!msg.valid && STALE_REASONS.has(msg.reason)) found.push(reasonText(msg.reason));
    let down = false;
    for (const name of ["camera", "imu"]) {
      const s = msg.sensors && msg.sensors[name];
      if (s && s.state !== "streaming") {
        down = down || s.state !== "stale";
        found.push(`${name === "imu" ? "IMU" : "Camera"} ${s.state}${s.last_error ? `: ${s.last_error}` : ""}`);
      }
    }
    if (!found.length) return null;
    return [down ? "SENSOR DOWN — DO NOT TRUST THE MODE" : "DATA STALE — DO NOT TRUST THE MODE", found];
  }

  let lastProblem = null;
  let holdUntil = -Infinity;
  function renderBanner(now) {
    const p = problems(now);
    if (p !== null) {
      // Before any estimate has arrived nothing was stale: no "recovered" notice follows it.
      lastProblem = state.latest !== null ? p : null;
      holdUntil = now + BANNER_HOLD_MS;
      setText(el.bannerTitle, p[0]);
      setText(el.bannerDetail, p[1].join(" · "));
      if (el.banner.hidden) el.banner.hidden = false;
    } else if (now < holdUntil && lastProblem !== null) {
      setText(el.bannerTitle, "DATA WAS STALE — recovered");
      setText(el.bannerDetail, lastProblem[1].join(" · "));
    } else if (!el.banner.hidden) {
      el.banner.hidden = true;
    }
    if (state.socketOpen) {
      setText(el.connection, "live");
      setClass(el.connection, "pill pill-up");
    } else {
      setText(el.connection, "disconnected");
      setClass(el.connection, "pill pill-down");
    }
  }

  // Canvases are drawn at device pixels; sizes come from a ResizeObserver, not a per-frame layout read.
  const canvasSize = new Map();
  const resizer = new ResizeObserver((entries) => {
    for (const entry of entries) {
      const box = entry.contentRect;
      canvasSize.set(entry.target, { w: box.width, h: box.height });
      if (entry.target === el.sideview) state.viewDirty = true;
    }
  });
  resizer.observe(el.timeline);
  resizer.observe(el.sideview);

  function prepare(canvas) {
    const size = canvasSize.get(canvas) || { w: canvas.width, h: canvas.height };
    const dpr = window.devicePixelRatio || 1;
    const w = Math.max(1, Math.round(size.w * dpr));
    const h = Math.max(1, Math.round(size.h * dpr));
    if (canvas.width !== w || canvas.height !== h) {
      canvas.width = w;
      canvas.height = h;
    }
    const ctx = canvas.getContext("2d");
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    return { ctx, w: size.w, h: size.h };
  }

  function drawTimeline(now) {
    const { ctx, w, h } = prepare(el.timeline);
    ctx.clearRect(0, 0, w, h);
    const left = 64;
    const right = 6;
    const laneH = Math.max(8, (h - 26) / 2);
    const lanes = [
      { y: 2, key: "mode", name: "filtered" },
      { y: 4 + laneH, key: "raw", name: "CNN raw" },
    ];
    const span = w - left - right;
    const x = (t) => left + span * (1 - (now - t) / TIMELINE_MS);
    ctx.font = "12px system-ui, sans-serif";
    ctx.textBaseline = "middle";
    for (const lane of lanes) {
      ctx.fillStyle = "#eef0f3";
      ctx.fillRect(left, lane.y, span, laneH);
      ctx.fillStyle = "#374151";
      ctx.textAlign = "right";
      ctx.fillText(lane.name, left - 6, lane.y + laneH / 2);
      const runs = state.runs;
      for (let i = 0; i < runs.length; i++) {
        const run = runs[i];
        const next = runs[i + 1];
        // A run lasts until the next message unless the stream went silent after it.
        const end = next && next.t0 - run.t1 <= SILENCE_MS ? next.t0 : run.t1;
        const x0 = Math.max(left, x(run.t0));
        const x1 = Math.min(left + span, x(end === run.t0 ? end + 40 : end));
        if (x1 <= left || x0 >= left + span) continue;
        const value = run[lane.key];
        ctx.fillStyle = value ? COLOURS[value] || INVALID_COLOUR : INVALID_COLOUR;
        ctx.fillRect(x0, lane.y, Math.max(1, x1 - x0), laneH);
      }
    }
    ctx.fillStyle = "#6b7280";
    ctx.strokeStyle = "#9ca3af";
    ctx.textAlign = "center";
    ctx.textBaseline = "top";
    const axisY = 6 + 2 * laneH;
    for (let s = 30; s >= 0; s -= 5) {
      const tx = left + span * (1 - s / 30);
      ctx.beginPath();
      ctx.moveTo(tx, axisY);
      ctx.lineTo(tx, axisY + 4);
      ctx.stroke();
      ctx.textAlign = s === 0 ? "right" : "center";
      ctx.fillText(s === 0 ? "now" : `−${s} s`, tx, axisY + 6);
    }
  }

  function buildLegend() {
    const items = CLASSES.map((c) => [LABELS[c], COLOURS[c]]);
    items.push(["unknown", COLOURS.unknown], ["invalid", INVALID_COLOUR], ["no data", "#eef0f3"]);
    for (const [name, fill] of items) {
      const item = document.createElement("span");
      const swatch = document.createElement("span");
      swatch.className = "swatch";
      swatch.style.background = fill;
      item.append(swatch, name);
      el.legend.appendChild(item);
    }
  }

  function decodeBits(b64, count) {
    const binary = atob(b64);
    const bytes = new Uint8Array(binary.length);
    for (let i = 0; i < binary.length; i++) bytes[i] = binary.charCodeAt(i);
    if (bytes.length * 8 < count) throw new Error(`view image: ${bytes.length} bytes for ${count} pixels`);
    return bytes;
  }

  function drawImage(view) {
    const canvas = el.image;
    const ctx = canvas.getContext("2d");
    if (!view) {
      ctx.fillStyle = "#1f2328";
      ctx.fillRect(0, 0, canvas.width, canvas.height);
      return;
    }
    const n = view.image.size;
    if (canvas.width !== n || canvas.height !== n) {
      canvas.width = n;
      canvas.height = n;
    }
    const bits = decodeBits(view.image.bits, n * n);
    const img = ctx.createImageData(n, n);
    const px = img.data;
    for (let r = 0; r < n; r++) {
      const dest = (n - 1 - r) * n; // row 0 is the lowest z: flip so z points up
      for (let c = 0; c < n; c++) {
        const i = r * n + c;
        const on = (bits[i >> 3] >> (7 - (i & 7))) & 1;
        const o = (dest + c) * 4;
        const v = on ? 255 : 31;
        px[o] = v;
        px[o + 1] = v;
        px[o + 2] = on ? 255 : 40;
        px[o + 3] = 255;
      }
    }
    ctx.putImageData(img, 0, 0);
  }

  // Fixed extents with equal scale on both axes, so slopes and step heights look as they are and
  // the picture does not rescale from frame to frame.
  const SIDE_X = [-0.1, 4.1];
  const SIDE_Z_CENTRE = -0.3;

  function drawSideView(view, old) {
    const { ctx, w, h } = prepare(el.sideview);
    ctx.clearRect(0, 0, w, h);
    const scale = w / (SIDE_X[1] - SIDE_X[0]);
    const zSpan = h / scale;
    const zMin = SIDE_Z_CENTRE - zSpan / 2;
    const px = (xm) => (xm - SIDE_X[0]) * scale;
    const pz = (zm) => h - (zm - zMin) * scale;

    ctx.lineWidth = 1;
    ctx.font = "11px system-ui, sans-serif";
    ctx.fillStyle = "#6b7280";
    for (let g = Math.ceil(SIDE_X[0] * 2) / 2; g <= SIDE_X[1]; g += 0.5) {
      ctx.strokeStyle = g === 0 ? "#9ca3af" : "#e5e7eb";
      ctx.beginPath();
      ctx.moveTo(px(g), 0);
      ctx.lineTo(px(g), h);
      ctx.stroke();
      if (Number.isInteger(g)) {
        ctx.textAlign = "center";
        ctx.textBaseline = "bottom";
        ctx.fillText(`${g} m`, px(g), h - 2);
      }
    }
    for (let g = Math.ceil(zMin * 2) / 2; g <= zMin + zSpan; g += 0.5) {
      ctx.strokeStyle = g === 0 ? "#9ca3af" : "#e5e7eb";
      ctx.beginPath();
      ctx.moveTo(0, pz(g));
      ctx.lineTo(w, pz(g));
      ctx.stroke();
      ctx.textAlign = "left";
      ctx.textBaseline = "bottom";
      ctx.fillText(`z ${g.toFixed(1)}`, 3, pz(g) - 1);
    }
    if (!view) {
      ctx.fillStyle = "#6b7280";
      ctx.textAlign = "center";
      ctx.textBaseline = "middle";
      ctx.font = "16px system-ui, sans-serif";
      ctx.fillText("no side view yet", w / 2, h / 2);
      return;
    }
    const win = view.window;
    const msg = state.latest;
    const accent = msg && msg.valid && COLOURS[msg.mode] ? COLOURS[msg.mode] : "#111827";
    ctx.fillStyle = "rgba(17, 24, 39, 0.06)";
    ctx.fillRect(px(win.x_min), pz(win.z_min + win.side_m), win.side_m * scale, win.side_m * scale);
    ctx.fillStyle = "#111827";
    for (const [xm, zm] of view.slab) ctx.fillRect(px(xm) - 1, pz(zm) - 1, 2, 2);
    ctx.strokeStyle = accent;
    ctx.lineWidth = 2;
    ctx.strokeRect(px(win.x_min), pz(win.z_min + win.side_m), win.side_m * scale, win.side_m * scale);
    if (old) {
      ctx.fillStyle = "rgba(198, 40, 40, 0.85)";
      ctx.font = "bold 20px system-ui, sans-serif";
      ctx.textAlign = "center";
      ctx.textBaseline = "top";
      ctx.fillText("OLD VIEW — not updating", w / 2, 8);
    }
  }

  function viewAgeMs() {
    const v = state.view;
    const msg = state.latest;
    // Both stamps are the server's monotonic clock, so their difference is meaningful here.
    if (!v || !msg || typeof msg.publish_host_ns !== "number") return null;
    return (msg.publish_host_ns - v.capture_host_ns) / 1e6;
  }

  let viewWasOld = false;
  function renderView(now) {
    const age = viewAgeMs();
    const old = !isFresh(now) || (age != null && age > VIEW_OLD_MS);
    if (!state.viewDirty && old === viewWasOld) return;
    state.viewDirty = false;
    viewWasOld = old;
    try {
      drawImage(state.view);
      drawSideView(state.view, old && state.view !== null);
    } catch (err) {
      console.warn("cannot draw the side view:", err);
    }
    if (!state.view) setText(el.imageInfo, "(none yet)");
    else setText(el.imageInfo, `(${state.view.image.size}×${state.view.image.size}, frame #${state.view.seq})`);
  }

  function renderStatus() {
    state.statusDirty = false;
    const s = state.status;
    if (!s) return;
    const service = s.service || {};
    setText(el.serviceInfo, [service.version && `v${service.version}`, service.source && `source: ${service.source}`]
      .filter(Boolean).join(" · "));
    for (const name of ["camera", "imu"]) {
      const sensor = s.sensors && s.sensors[name];
      setText(sensorEls[name].reconnects, sensor && sensor.reconnects != null ? String(sensor.reconnects) : "—");
      sensorEls[name].state.title = sensor && sensor.source ? String(sensor.source) : "";
    }
    const loop = s.loop || {};
    const parts = [];
    if (loop.rate_hz != null) parts.push(`loop ${fmtHz(loop.rate_hz)}`);
    for (const key of ["processed", "skipped", "errors"]) if (loop[key] != null) parts.push(`${key} ${loop[key]}`);
    if (s.clients && typeof s.clients.websocket === "number") parts.push(`stream clients ${s.clients.websocket}`);
    setText(el.loopInfo, parts.join(" · "));
    renderRecording();
  }

  function renderRecording() {
    const s = state.status;
    const current = s ? s.recording : undefined;
    if (current) {
      const elapsed = Math.max(0, Date.now() / 1000 - (current.started_unix || Date.now() / 1000));
      const mm = String(Math.floor(elapsed / 60)).padStart(2, "0");
      const ss = String(Math.floor(elapsed % 60)).padStart(2, "0");
      const limit = current.duration_s ? ` of ${Math.round(current.duration_s)} s` : "";
      const frames = typeof current.frames === "number" ? `, ${current.frames} frames` : "";
      setText(el.recordStatus, `● recording "${current.name}" — ${mm}:${ss}${limit}${frames}`);
      if (current.error) showError(`recording: ${current.error}`);
    } else if (s && s.service && s.service.token_configured === false) {
      setText(el.recordStatus, "recording control is disabled: the service has no API token configured");
    } else {
      setText(el.recordStatus, current === null ? "not recording" : "recording state unknown");
    }
    // With no status yet both stay enabled: the server's answer is the authority anyway.
    el.recordStart.disabled = state.busy || Boolean(current);
    el.recordStop.disabled = state.busy || current === null;
    const replay = s ? s.replay : null;
    el.replayToggle.hidden = !replay;
    if (replay) {
      setText(el.replayToggle, replay.paused ? "▶ Resume replay" : "❚❚ Pause replay");
      el.replayToggle.disabled = state.busy;
    }
  }

  function renderFiles() {
    const files = state.files;
    el.recordFiles.replaceChildren();
    if (!files) return;
    const newest = [...files].sort((a, b) => (b.modified_unix || 0) - (a.modified_unix || 0)).slice(0, 20);
    for (const f of newest) {
      const li = document.createElement("li");
      const mb = f.bytes != null ? `${(f.bytes / 1e6).toFixed(1)} MB` : "";
      const when = f.modified_unix ? new Date(f.modified_unix * 1000).toLocaleString() : "";
      li.textContent = [f.name, mb, when].filter(Boolean).join(" — ");
      el.recordFiles.appendChild(li);
    }
  }

  let lastTimeline = -Infinity;
  function frame(now) {
    requestAnimationFrame(frame);
    const fresh = isFresh(now);
    if (state.dirty || fresh !== state.wasFresh) {
      state.dirty = false;
      state.wasFresh = fresh;
      renderMessage(now);
    }
    renderBanner(now);
    if (now - lastTimeline >= TIMELINE_DRAW_MS) {
      lastTimeline = now;
      drawTimeline(now);
    }
    renderView(now);
    if (state.statusDirty) renderStatus();
  }

  // -- polling ----------------------------------------------------------------------------------

  async function getJson(path) {
    const response = await fetch(path, { cache: "no-store" });
    if (!response.ok) throw new Error(`${path}: HTTP ${response.status}`);
    return response.json();
  }

  // Each poll waits for its answer before the next is timed, so a slow server is never flooded.
  function poll(path, periodMs, onData) {
    const run = async () => {
      const started = performance.now();
      let ok = true;
      if (!document.hidden) {
        try {
          onData(await getJson(path));
        } catch (err) {
          ok = false;
        }
      }
      const period = ok ? periodMs : Math.max(periodMs, 1000);
      setTimeout(run, Math.max(0, period - (performance.now() - started)));
    };
    run();
  }

  function onView(v) {
    if (!v || !v.available) {
      if (state.view !== null) {
        state.view = null;
        state.viewDirty = true;
      }
      return;
    }
    if (!state.view || state.view.seq !== v.seq) {
      state.view = v;
      state.viewDirty = true;
    }
  }

  // -- recording controls -------------------------------------------------------------------------

  function errorDetail(data) {
    if (!data) return "";
    const d = data.detail;
    if (typeof d === "string") return d;
    if (Array.isArray(d)) return d.map((e) => (e && e.msg ? `${(e.loc || []).join(".")}: ${e.msg}` : String(e))).join("; ");
    return d ? JSON.stringify(d) : "";
  }

  function showError(text) {
    setText(el.recordError, text);
  }

  async function authorised(method, path, body) {
    const token = el.token.value.trim();
    if (!token) {
      showError("Enter the API token first (the service's api_token).");
      el.token.focus();
      return null;
    }
    const headers = { Authorization: `Bearer ${token}` };
    if (body !== undefined) headers["Content-Type"] = "application/json";
    state.busy = true;
    renderRecording();
    try {
      let response;
      try {
        response = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
      } catch (err) {
        showError(`The service cannot be reached: ${err.message}`);
        return null;
      }
      let data = null;
      try {
        data = await response.json();
      } catch (err) {
        data = null;
      }
      if (!response.ok) {
        const detail = errorDetail(data) || response.statusText;
        const hint = response.status === 401 ? " — check the token" : "";
        showError(`${response.status}: ${detail}${hint}`);
        return null;
      }
      showError("");
      return data || {};
    } finally {
      state.busy = false;
      refreshStatus();
      refreshFiles();
    }
  }

  async function refreshStatus() {
    try {
      state.status = await getJson("/api/v1/status");
    } catch (err) {
      return;
    }
    state.statusDirty = true;
  }

  async function refreshFiles() {
    try {
      const data = await getJson("/api/v1/recordings");
      state.files = Array.isArray(data.files) ? data.files : null;
    } catch (err) {
      state.files = null;
    }
    renderFiles();
  }

  function bindControls() {
    // Enter in a field must not reload the page (and drop the stream).
    $("record-form").addEventListener("submit", (event) => event.preventDefault());
    try {
      el.token.value = sessionStorage.getItem(TOKEN_KEY) || "";
    } catch (err) {
      // storage blocked: the token is simply asked again
    }
    el.token.addEventListener("input", () => {
      try {
        sessionStorage.setItem(TOKEN_KEY, el.token.value.trim());
      } catch (err) {
        // storage blocked
      }
    });
    el.recordStart.addEventListener("click", async () => {
      const body = {};
      const name = el.recordName.value.trim();
      if (name) body.name = name;
      const duration = parseFloat(el.recordDuration.value);
      if (Number.isFinite(duration) && duration > 0) body.duration_s = duration;
      const data = await authorised("POST", "/api/v1/recordings", body);
      if (data) setText(el.recordStatus, `● recording "${data.name || name || "…"}"`);
    });
    el.recordStop.addEventListener("click", async () => {
      await authorised("DELETE", "/api/v1/recordings/current");
    });
    el.replayToggle.addEventListener("click", async () => {
      const paused = Boolean(state.status && state.status.replay && state.status.replay.paused);
      await authorised("POST", "/api/v1/replay", { paused: !paused });
    });
  }

  // -- start ----------------------------------------------------------------------------------------

  buildProbabilities();
  buildLegend();
  bindControls();
  drawImage(null);
  state.viewDirty = true;
  connect();
  // The banner must also react while rendering is throttled (a background tab pauses rAF).
  setInterval(() => {
    watchSocket();
    renderBanner(performance.now());
  }, 100);
  poll("/api/v1/view", VIEW_PERIOD_MS, onView);
  poll("/api/v1/status", STATUS_PERIOD_MS, (s) => {
    state.status = s;
    state.statusDirty = true;
  });
  poll("/api/v1/recordings", FILES_PERIOD_MS, (data) => {
    state.files = data && Array.isArray(data.files) ? data.files : null;
    renderFiles();
  });
  requestAnimationFrame(frame);
})();
