// The console page: a snapshot of the dome on connecting, then its events; calls are the socket API's methods.
"use strict";

const state = { ws: null, nextId: 1, pending: new Map(), lamps: [], session: null, backoff: 500, warnings: [] };
const $ = (sel) => document.querySelector(sel);

function show(page) {
  document.querySelectorAll(".page").forEach((p) => p.classList.toggle("active", p.id === `page-${page}`));
  document.querySelectorAll("nav .tab").forEach((b) => b.classList.toggle("active", b.dataset.page === page));
  location.hash = page;
}

function problem(text) {
  const box = $("#problem");
  box.textContent = text || "";
  box.hidden = !text;
}

// ------------------------------------------------------------------ the link
function connect() {
  const ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`);
  state.ws = ws;
  ws.onopen = () => { state.backoff = 500; };
  ws.onmessage = (m) => receive(JSON.parse(m.data));
  ws.onclose = () => {
    $("#link").textContent = "reconnecting…";
    $("#link").className = "link down";
    for (const { reject } of state.pending.values()) reject(new Error("the connection to domed was lost"));
    state.pending.clear();
    setTimeout(connect, state.backoff);          // (the next snapshot resynchronises the page)
    state.backoff = Math.min(state.backoff * 2, 8000);
  };
}

function call(method, params = {}) {
  return new Promise((resolve, reject) => {
    if (!state.ws || state.ws.readyState !== WebSocket.OPEN) {
      reject(new Error("not connected to domed"));
      return;
    }
    const id = state.nextId++;
    state.pending.set(id, { resolve, reject });
    state.ws.send(JSON.stringify({ jsonrpc: "2.0", id, method, params }));
  });
}

function receive(msg) {
  if (msg.method === "snapshot") return applySnapshot(msg.params);
  if (msg.method === "event") return onEvent(msg.params);
  const waiting = state.pending.get(msg.id);
  if (!waiting) return;
  state.pending.delete(msg.id);
  if (msg.error) waiting.reject(new Error(msg.error.message));
  else waiting.resolve(msg.result);
}

// ------------------------------------------------------------------ what is shown
function applySnapshot(s) {
  // Each part on its own: one that fails to show is said, and the others are still shown (the session first).
  const problems = [...(s.problems || [])];
  const part = (what, fn) => { try { fn(); } catch (err) { problems.push(`showing ${what}: ${err.message}`); } };
  part("the lamp map", () => renderLampMap(s.lamps));
  // (while idle, the session shot last: a page opened after a capture shows its result, and a stop's reason)
  if (s.session) part("the session being shot", () => {
    const m = s.session.manifest;
    beginSession(m.id, m.object);
    sessionState(m.state);
    if (!s.status.session && m.state === "needs_attention") showStop(m.reason);
    for (const row of s.session.verification) {
      if (row.status === "ok") verified(row.lamp, true, row.shift_px, row.reason);
      else if (row.status === "failed") verified(row.lamp, false, row.shift_px, row.reason);
    }
    for (const lamp of Object.keys(s.session.manifest.brackets || {})) lampClass(Number(lamp), "bracketed", true);
    for (const c of s.session.check_shots) checkShot(c);
  });
  part("the dome's status", () => renderStatus(s.status));
  part("the sessions", () => renderSessions(s.sessions));
  $("#link").textContent = "connected";
  $("#link").className = "link up";
  if (problems.length) problem(problems.join("; "));
  refreshCalibrations();
  if (!s.status.session) {          // (the camera and controller are the session's while it captures)
    refreshCamera();
    call("modlight.get").then((m) => { $("#modlight").textContent = m.level ? `${m.level} %` : "off"; }).catch(() => {});
  }
}

function renderStatus(st) {
  const c = st.controller || {};
  const rows = [
    ["state", st.session ? `capturing ${st.session.object} (${st.session.id})` : st.state],
    ["controller", c.fw_major !== undefined ? `firmware ${c.fw_major}.${c.fw_minor}.${c.fw_patch}, board ${c.board_id}` : "—"],
    ["interlock", st.host_lines && st.host_lines.dome_closed === false ? "OPEN" : "closed"],
    ["camera", !st.camera ? "—" : st.camera.problem ? `cannot be read: ${st.camera.problem}`
      : Object.entries(st.camera).map(([k, v]) => `${k} ${v}`).join(", ")],
    ["calibration", st.calibration ? `${st.calibration.id} (${st.calibration.lamps} lamps)` : "none in force"],
    ["queue", st.queue.length ? st.queue.map((j) => j.object).join(", ") : "empty"],
    ["sessions", st.sessions_dir + (st.disk ? ` — ${(st.disk.free_bytes / 1e9).toFixed(1)} GB free of ${(st.disk.total_bytes / 1e9).toFixed(0)} GB` : "")],
  ];
  const dl = $("#dome-status");
  dl.replaceChildren();
  for (const [k, v] of rows) {
    const dt = document.createElement("dt"); dt.textContent = k;
    const dd = document.createElement("dd"); dd.textContent = v; dd.dataset.key = k;
    dl.append(dt, dd);
  }
}

function renderLampMap(lamps) {
  state.lamps = lamps;
  const svg = $("#lamp-map");
  svg.replaceChildren();
  for (const l of lamps) {
    const r = 100 * (90 - l.elevation_deg) / 90, a = l.azimuth_deg * Math.PI / 180;
    const c = document.createElementNS("http://www.w3.org/2000/svg", "circle");
    c.setAttribute("cx", (r * Math.cos(a)).toFixed(2));
    c.setAttribute("cy", (-r * Math.sin(a)).toFixed(2));       // image top is up
    c.setAttribute("r", "6");
    c.setAttribute("class", "lamp pending");
    c.id = `lamp-${l.lamp}`;
    const t = document.createElementNS("http://www.w3.org/2000/svg", "title");
    t.textContent = `lamp ${l.lamp}: azimuth ${l.azimuth_deg}°, elevation ${l.elevation_deg}°`;
    c.append(t);
    svg.append(c);
  }
}

function lampState(lamp, cls) {
  const c = document.getElementById(`lamp-${lamp}`);
  if (!c) return;
  for (const k of ["pending", "fired", "verified", "failed", "reshot"]) c.classList.remove(k);
  c.classList.add(cls);
}

function lampClass(lamp, cls, on) {
  const c = document.getElementById(`lamp-${lamp}`);
  if (c) c.classList.toggle(cls, on);
}

function beginSession(id, object) {
  if (state.session === id) return;
  state.session = id;
  state.object = object;
  $("#session-line").textContent = `session ${id}: ${object}`;
  $("#session-line").dataset.session = id;
  $("#stop-reason").hidden = true;
  $("#resume").hidden = true;
  $("#thumbs").replaceChildren();
  $("#frames tbody").replaceChildren();
  $("#checks tbody").replaceChildren();
  for (const l of state.lamps) lampState(l.lamp, "pending");
  document.querySelectorAll("#lamp-map circle").forEach((c) => c.classList.remove("bracketed"));
}

// The session line's state (capturing, done, needs_attention ...), from the snapshot or the session's end.
function sessionState(st) {
  $("#session-line").textContent = `session ${state.session}: ${state.object} (${st})`;
}

// A session that stopped for the operator: why, and the button that resumes it.
function showStop(reason) {
  $("#stop-reason").textContent = `stopped: ${reason}`;
  $("#stop-reason").hidden = false;
  $("#resume").hidden = false;
}

function verified(lamp, ok, shift, reason) {
  lampState(lamp, ok ? "verified" : "failed");
  const id = `frame-${lamp}`;
  let tr = document.getElementById(id);
  if (!tr) {
    tr = document.createElement("tr");
    tr.id = id;
    $("#frames tbody").append(tr);
  }
  const shiftText = shift === null || shift === undefined ? "–" : Number(shift).toFixed(3);
  tr.replaceChildren(...[lamp, ok ? "ok" : "failed", shiftText, reason || ""].map((v) => {
    const td = document.createElement("td"); td.textContent = v; return td;
  }));
  tr.dataset.shift = shiftText;
  if (ok && state.session && !document.getElementById(`thumb-${lamp}`)) {
    const img = document.createElement("img");
    img.id = `thumb-${lamp}`;
    img.alt = `lamp ${lamp}`;
    img.src = `/thumb/${encodeURIComponent(state.session)}/${lamp}.jpg`;
    $("#thumbs").append(img);
  }
}

function row(cells) {
  const tr = document.createElement("tr");
  for (const v of cells) { const td = document.createElement("td"); td.textContent = v; tr.append(td); }
  return tr;
}

function checkShot(c) {
  const shift = c.shift_px === null || c.shift_px === undefined ? "–" : Number(c.shift_px).toFixed(3);
  $("#checks tbody").append(row([`lamp ${c.lamp} again`, c.status, shift, c.reason || ""]));
}

// A session's frames and verification, thumbnails, and its fit report and exports.
async function showSession(id) {
  const s = await call("session.get", { session_id: id });
  $("#session-detail").hidden = false;
  $("#detail-title").textContent = `${id}: ${s.manifest.object}`;
  $("#detail-line").textContent = `${s.manifest.state}${s.manifest.reason ? ": " + s.manifest.reason : ""}; ` +
    `${s.verification.filter((r) => r.status === "ok").length} of ${s.verification.length} frames verified, ` +
    `${s.check_shots.length} check shots`;
  const thumbs = $("#detail-thumbs"), body = $("#detail-frames tbody");
  thumbs.replaceChildren(); body.replaceChildren();
  for (const r of s.verification) {
    const shift = r.shift_px === null || r.shift_px === undefined ? "–" : Number(r.shift_px).toFixed(3);
    body.append(row([r.lamp, r.status, shift, r.reason || ""]));
    if (r.status === "ok") {
      const img = document.createElement("img");
      img.alt = `lamp ${r.lamp}`; img.loading = "lazy";
      img.src = `/thumb/${encodeURIComponent(id)}/${r.lamp}.jpg`;
      thumbs.append(img);
    }
  }
  const list = $("#detail-exports");
  list.replaceChildren();
  for (const [href, text] of [[`fit/index.html`, "the fit's report"], ["export/dirs.lp", "dirs.lp (RTIBuilder, relight)"],
                              ["export/lights.dome", "lights.dome (relight)"]]) {
    const li = document.createElement("li"), a = document.createElement("a");
    a.href = `/files/${encodeURIComponent(id)}/${href}`; a.textContent = text;
    li.append(a); list.append(li);
  }
}

function renderSessions(rows) {
  const body = $("#sessions tbody");
  body.replaceChildren();
  for (const r of rows) {
    const tr = document.createElement("tr");
    for (const v of [r.id, r.object, r.state + (r.reason ? `: ${r.reason}` : ""), `${r.frames}/${r.lamps}`, r.created]) {
      const td = document.createElement("td"); td.textContent = v; tr.append(td);
    }
    const report = document.createElement("a");
    report.href = `/files/${encodeURIComponent(r.id)}/fit/index.html`;
    report.textContent = "fit report";
    report.target = "_blank";
    const td0 = document.createElement("td"); td0.append(report); tr.append(td0);
    const open = document.createElement("button");
    open.textContent = "frames";
    open.addEventListener("click", () => showSession(r.id).catch((err) => problem(err.message)));
    const tdo = document.createElement("td"); tdo.append(open); tr.append(tdo);
    const view = document.createElement("button");
    view.textContent = "view";
    view.addEventListener("click", () => {
      document.getElementById("viewer-session").value = r.id;
      show("viewer");
      window.viewer.open(r.id).catch((err) => problem(`the viewer: ${err.message}`));
    });
    const td = document.createElement("td"); td.append(view); tr.append(td);
    body.append(tr);
  }
}

function renderCalibrations(rows) {
  const body = $("#calibrations tbody");
  body.replaceChildren();
  for (const r of rows.slice().reverse()) {
    const tr = document.createElement("tr");
    tr.dataset.id = r.id;
    for (const v of [r.id, r.date, r.lamps, r.outputs, r.active ? "yes" : ""]) {
      const td = document.createElement("td"); td.textContent = v; tr.append(td);
    }
    const report = document.createElement("a");
    report.href = `/calibration/${encodeURIComponent(r.id)}/report.html`;
    report.textContent = "report";
    report.target = "_blank";
    const act = document.createElement("button");
    act.textContent = "put in force";
    act.disabled = r.active;
    act.addEventListener("click", () => call("calibration.activate", { id: r.id })
      .then(refreshCalibrations).catch((err) => problem(`could not activate ${r.id}: ${err.message}`)));
    for (const el of [report, act]) { const td = document.createElement("td"); td.append(el); tr.append(td); }
    body.append(tr);
  }
}

function refreshCalibrations() {
  return call("calibration.list").then(renderCalibrations).catch((err) => problem(err.message));
}

// ------------------------------------------------------------------ setting up the shot
function showPreview(p) {
  if (p.jpeg) $("#preview-image").src = `data:image/jpeg;base64,${p.jpeg}`;
  $("#focus").value = p.best > 0 ? p.sharpness / p.best : 0;
  $("#focus-figure").textContent = `${p.sharpness} (best ${p.best})`;
}

function refreshCamera() {
  call("camera.config.get").then((settings) => {
    const body = $("#camera-settings tbody");
    body.replaceChildren();
    for (const st of settings) {
      const tr = document.createElement("tr");
      const name = document.createElement("td"); name.textContent = st.label || st.name;
      const cell = document.createElement("td");
      if (st.choices && st.choices.length && !st.readonly) {
        const sel = document.createElement("select");
        sel.dataset.setting = st.name;
        for (const c of st.choices) { const o = document.createElement("option"); o.textContent = c; o.selected = c === st.value; sel.append(o); }
        sel.addEventListener("change", () => call("camera.config.set", { values: { [st.name]: sel.value } })
          .then(refreshCamera).catch((err) => { problem(`the camera: ${err.message}`); refreshCamera(); }));
        cell.append(sel);
      } else cell.textContent = st.value;
      tr.append(name, cell);
      body.append(tr);
    }
  }).catch((err) => problem(`the camera: ${err.message}`));
  call("camera.presets").then((presets) => {
    const sel = $("#presets");
    sel.replaceChildren();
    for (const name of Object.keys(presets)) { const o = document.createElement("option"); o.textContent = name; sel.append(o); }
  }).catch(() => {});
}

function showExposure(ev) {
  const lamps = ev.lamps.map((l) => `lamp ${l.lamp}: ${l.verdict} (clipped ${(100 * l.clipped).toFixed(2)} %)`);
  $("#exposure-result").textContent = `${ev.passed ? "passed" : "not passed"}: ${ev.recommendation} — ${lamps.join("; ")}`;
  $("#exposure-picture").src = `/files/${encodeURIComponent(ev.session)}/exposure.png`;
}

function wireSetup() {
  document.querySelectorAll("[data-light]").forEach((b) => b.addEventListener("click", () =>
    call("modlight.set", { level: Number(b.dataset.light) }).catch((err) => problem(`the modelling light: ${err.message}`))));
  $("#preview").addEventListener("click", () => call("camera.preview").then(showPreview)
    .catch((err) => problem(`the preview: ${err.message}`)));
  $("#liveview").addEventListener("click", () => call("camera.liveview.start").catch((err) => problem(`the live view: ${err.message}`)));
  $("#liveview-stop").addEventListener("click", () => call("camera.liveview.stop").catch(() => {}));
  $("#preset-apply").addEventListener("click", () => call("camera.preset.apply", { preset: $("#presets").value })
    .then(refreshCamera).catch((err) => problem(`the preset: ${err.message}`)));
  $("#exposure-check").addEventListener("click", () => call("exposure.check")
    .then(() => { $("#exposure-result").textContent = "checking: the lowest, highest and brightest lamps are shot…"; })
    .catch((err) => problem(`the exposure check: ${err.message}`)));
}

function onEvent(ev) {
  switch (ev.ev) {
    case "modlight": $("#modlight").textContent = ev.level ? `${ev.level} %` : "off"; break;
    case "preview": case "focus": showPreview(ev); break;
    case "exposure_checked": showExposure(ev); break;
    case "calibration_finished":
      $("#calibration-line").textContent = `calibration ${ev.id}: ${ev.lamps} lamps` + (ev.active ? ", now in force" : "")
        + (ev.problems && ev.problems.length ? ` — ${ev.problems.join("; ")}` : "");
      refreshCalibrations();
      break;
    case "calibration_failed": $("#calibration-line").textContent = `the calibration failed: ${ev.reason}`; break;
    case "session_started": beginSession(ev.session, ev.object); break;
    case "frame_captured": lampState(ev.lamp, ev.status === "OK" ? "fired" : "failed"); break;
    case "retry": lampState(ev.lamp, "reshot"); break;
    case "check_shot_verified": checkShot(ev); break;
    case "frame_verified": verified(ev.lamp, ev.ok, ev.shift_px, ev.reason || ev.note); break;
    case "frame_bracketed": lampClass(ev.lamp, "bracketed", true); break;
    case "state":
      if (ev.state === "needs_attention") showStop(ev.reason);
      break;
    case "session_finished":
      if (ev.session === state.session) sessionState(ev.state);
      call("sessions.list").then(renderSessions).catch(() => {}); refreshCamera(); break;
    case "warning": case "fault":       // (a fault: the controller or camera lost, a job that failed)
      state.warnings.push(ev.reason || ev.what);
      { const li = document.createElement("li"); li.textContent = `${ev.what}: ${ev.reason || ""}`; li.className = ev.ev; $("#warnings").append(li); }
      if (ev.what === "job_failed") problem(`job ${ev.job} failed: ${ev.reason}`);
      break;
    default: break;
  }
}

// "0-3,7" -> [0, 1, 2, 3, 7]; "" -> [] (every lamp); null when it is not such a list (the daemon checks the rest)
function lampList(text) {
  const out = [];
  for (const part of String(text || "").split(",").map((x) => x.trim()).filter(Boolean)) {
    const m = part.match(/^(\d+)(?:-(\d+))?$/);
    if (!m) return null;
    for (let k = Number(m[1]); k <= Number(m[2] ?? m[1]); k++) out.push(k);
  }
  return out;
}

// ------------------------------------------------------------------ the operator's actions
function wire() {
  document.querySelectorAll("nav .tab").forEach((b) => b.addEventListener("click", () => show(b.dataset.page)));
  $("#start-form").addEventListener("submit", (e) => {
    e.preventDefault();
    const f = new FormData(e.target);
    const params = { object: f.get("object") };
    if (f.get("operator")) params.operator = f.get("operator");
    if (f.get("notes")) params.notes = f.get("notes");
    const lamps = lampList(f.get("lamps"));
    if (lamps === null) { problem("lamps: give numbers and ranges, e.g. 0-31,40"); return; }
    if (lamps.length) params.lamps = lamps;
    problem("");
    call("session.start", params).catch((err) => problem(`could not start: ${err.message}`));
  });
  $("#calibrate-form").addEventListener("submit", (e) => {
    e.preventDefault();
    const f = new FormData(e.target);
    const params = { target: f.get("target") };
    if (params.target === "spheres") params.sphere_diameter_mm = Number(f.get("sphere_diameter_mm"));
    const lamps = String(f.get("lamps") || "").split(",").map((x) => x.trim()).filter(Boolean);
    if (lamps.length) params.lamps = lamps.map(Number);
    problem("");
    call("calibration.run", params)
      .then((job) => { $("#calibration-line").textContent = `calibration (${job.target}) queued as job ${job.job}`; })
      .catch((err) => problem(`could not calibrate: ${err.message}`));
  });
  $("#abort").addEventListener("click", () => call("session.abort").catch((err) => problem(err.message)));
  $("#resume").addEventListener("click", () => {
    call("session.resume", { session_id: state.session }).then(() => { $("#resume").hidden = true; })
      .catch((err) => problem(`could not resume: ${err.message}`));
  });
  wireSetup();
  show((location.hash || "#capture").slice(1));
  connect();
}

document.addEventListener("DOMContentLoaded", wire);
