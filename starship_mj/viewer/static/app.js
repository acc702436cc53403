// starship-mj viewer: edit the scenario, see the plan re-solved and re-flown (docs/viewer.md).
// No libraries: the form is built from the scenario the server sends, the plots are <canvas>.
"use strict";

// Keys that get a slider: [min, max, step]. Every other key of the scenario gets a plain field,
// so sections and keys the library adds appear without a change here.
const SLIDERS = {
  "initial.altitude_m": [150, 1500, 5], "initial.north_m": [-300, 300, 1],
  "initial.v_up_m_s": [-200, 0, 1], "initial.v_north_m_s": [-40, 40, 0.5],
  "initial.pitch_deg": [-135, -45, 0.5], "initial.pitch_rate_deg_s": [-20, 20, 0.5],
  "vehicle.mass_kg": [100000, 300000, 1000], "vehicle.max_thrust_n": [4e6, 1.2e7, 1e5],
  "vehicle.gimbal_max_deg": [4, 25, 0.5], "vehicle.throttle_min": [0, 0.6, 0.01],
  "wind.speed_m_s": [-25, 25, 0.5], "wind.gust_m_s": [-15, 15, 0.5],
  "wind.gust_start_s": [0, 10, 0.1], "actuators.gimbal_rate_max_deg_s": [0, 40, 0.5],
  // Latency in whole MuJoCo steps (1/150 s): commands take effect at step boundaries.
  "actuators.latency_s": [0, 0.1, 1 / 150], "sensors.altitude_m": [0, 3, 0.05],
  "sensors.pitch_deg": [0, 1, 0.01],
  "wind.gust_length_s": [0.5, 10, 0.1], "actuators.gimbal_time_constant_s": [0, 0.3, 0.01],
  "actuators.throttle_rate_max_per_s": [0, 3, 0.05],
  "actuators.throttle_time_constant_s": [0, 0.5, 0.01], "sensors.north_m": [0, 3, 0.05],
  "sensors.velocity_m_s": [0, 1, 0.01], "sensors.pitch_rate_deg_s": [0, 1, 0.01],
  "mpc.replan_hz": [2, 25, 1], "mpc.budget_ms": [5, 200, 5],
};
// Sections shown open; the others are folded.
const OPEN = ["initial", "vehicle", "wind", "actuators", "sensors"];
const STATE_LABELS = ["altitude (CM), m", "north, m", "v_up, m/s", "v_north, m/s", "pitch, deg",
  "pitch rate, deg/s"];
const DEG = 180 / Math.PI;
const PLAN = "#2864c8", FLIGHT = "#e0701b", ESTIMATE = "#2a9d8f";
// An MPC's re-plans: older ones fainter; the one in effect during playback in full.
const replanColour = (k, n) => `rgba(40, 100, 200, ${(0.12 + 0.5 * (k + 1) / n).toFixed(3)})`;
// Playback: the flight's time runs this much faster than real time.
const PLAYBACK_SPEEDUP = 2;

const $ = (id) => document.getElementById(id);
const app = { options: null, scenario: null, table: null, plan: null, flight: null,
  envelope: null, playT: null, busy: false, pending: false, dropFlight: null, cycleMs: [],
  cycleParts: [] };
window.viewer = app; // for the browser test and the latency benchmark

async function main() {
  app.options = await (await fetch("/api/presets")).json();
  for (const name of app.options.presets) $("preset").add(new Option(name, name));
  for (const mode of app.options.modes) $("mode").add(new Option(mode, mode));
  $("mode").value = app.options.modes.includes("tracking") ? "tracking" : app.options.modes[0];
  $("preset").onchange = () => loadPreset($("preset").value);
  $("reset").onclick = () => loadPreset($("preset").value);
  $("mode").onchange = changed;
  $("envelope").onclick = computeEnvelope;
  $("play").onclick = play;
  $("env").onclick = envelopeClick;
  loadPreset(app.options.presets[0]);
}

function loadPreset(name) {
  app.scenario = structuredClone(app.options.scenarios[name]);
  app.table = null;
  app.envelope = null; // another scenario: its envelope is another one
  buildForm();
  changed();
}

// -- the form ---------------------------------------------------------------------------------

function buildForm() {
  const root = $("controls");
  root.replaceChildren();
  const sections = Object.keys(app.scenario).filter((k) => typeof app.scenario[k] === "object");
  const rank = (k) => (OPEN.includes(k) ? OPEN.indexOf(k) : OPEN.length);
  for (const section of sections.sort((a, b) => rank(a) - rank(b))) {
    const values = app.scenario[section];
    const box = document.createElement("details");
    box.open = OPEN.includes(section);
    box.innerHTML = `<summary><b>${section}</b></summary>`;
    const keys = Object.keys(values).sort((a, b) =>
      (`${section}.${b}` in SLIDERS) - (`${section}.${a}` in SLIDERS));
    for (const key of keys) box.append(field(section, key, values[key]));
    if (section === "aero") box.append(tableField());
    root.append(box);
  }
}

function field(section, key, value) {
  const id = `${section}.${key}`;
  const div = document.createElement("div");
  div.className = "field";
  div.innerHTML = `<label for="f-${id}">${key}</label>`;
  const set = (v) => { app.scenario[section][key] = v; changed(); };
  const choices = app.options.choices[id];
  let input;
  if (choices) {
    input = document.createElement("select");
    for (const c of choices) input.add(new Option(c, c));
    input.value = value;
    input.onchange = () => set(input.value);
  } else if (typeof value === "boolean") {
    input = Object.assign(document.createElement("input"), { type: "checkbox", checked: value });
    input.onchange = () => set(input.checked);
  } else if (typeof value === "number" || value === null) {
    input = numberInput(id, value, set, div);
  } else {
    input = Object.assign(document.createElement("input"), { type: "text", value });
    input.disabled = id === "aero.table"; // the server reads no file: see the table field
    input.onchange = () => set(input.value);
  }
  input.id = input.id || `f-${id}`;
  div.append(input);
  return div;
}

function numberInput(id, value, set, div) {
  const box = Object.assign(document.createElement("input"),
    { type: "number", step: "any", value: value ?? "" });
  box.onchange = () => set(box.value === "" ? null : Number(box.value));
  const range = SLIDERS[id];
  if (!range) return box;
  const [lo, hi, step] = range;
  const slider = Object.assign(document.createElement("input"), { type: "range", id: `f-${id}`,
    min: Math.min(lo, value), max: Math.max(hi, value), step, value });
  slider.oninput = () => { box.value = slider.value; set(Number(slider.value)); };
  box.onchange = () => { slider.value = box.value; set(Number(box.value)); };
  box.id = `n-${id}`;
  div.append(slider);
  return box;
}

function tableField() {
  const div = document.createElement("div");
  div.className = "field";
  div.innerHTML = `<label for="f-aero.table_csv">own table (CSV alpha_deg,cx,cz,cm)</label>`;
  const input = Object.assign(document.createElement("input"),
    { type: "file", id: "f-aero.table_csv", accept: ".csv,text/csv" });
  input.onchange = async () => {
    app.table = input.files.length ? await input.files[0].text() : null;
    changed();
  };
  div.append(input);
  return div;
}

// -- requests: one cycle (solve, then fly) at a time; changes meanwhile coalesce into one -------

// A change during a cycle waits for it to end, then one more cycle runs with the latest values;
// if the plan has not arrived yet, the cycle's flight is dropped (the server skips a request
// whose client hung up before it ran), so a drag redraws plans and flies only where it rests.
function changed() {
  if (app.busy) { app.pending = true; if (app.dropFlight) app.dropFlight(); return; }
  cycle();
}

function requestScenario() {
  const s = structuredClone(app.scenario);
  if (app.table !== null) s.aero = { ...s.aero, table_csv: app.table };
  return s;
}

// One API call; the answer gets `timing`: when its headers arrived and how long parsing took
// (ms, page clock), and the server's encoding time (its Server-Timing header).
async function post(route, body, signal = undefined) {
  const r = await fetch(route, { method: "POST", headers: { "Content-Type": "application/json" },
    body: JSON.stringify(body), signal });
  const t0 = performance.now(), text = await r.text(), t1 = performance.now();
  const doc = JSON.parse(text), t2 = performance.now();
  const encode = /encode;dur=([0-9.]+)/.exec(r.headers.get("Server-Timing") || "");
  doc.timing = { arrived: t0, read_ms: t1 - t0, parse_ms: t2 - t1, bytes: text.length,
    encode_ms: encode ? Number(encode[1]) : null };
  if (!r.ok) throw Object.assign(new Error(doc.error), { status: r.status, doc });
  return doc;
}

async function cycle() {
  app.busy = true;
  app.pending = false;
  const t0 = performance.now();
  const scenario = requestScenario();
  status("solving…");
  // Both requests at once: the server runs one job at a time, and the flight waits for the plan
  // (then finds it solved), so the plan's answer travels and is drawn while the flight runs.
  const solving = post("/api/solve", scenario);
  const stale = new AbortController();
  app.dropFlight = () => stale.abort();
  const flying = post("/api/fly", { scenario, mode: $("mode").value, world: {} }, stale.signal);
  flying.catch(() => {}); // its error, if any, is reported below, after the plan's
  try {
    app.plan = await solving;
    app.dropFlight = null; // from here on the flight is drawn, whatever changes meanwhile
    app.flight = null;
    const tPlan = performance.now();
    draw();
    const planDrawMs = performance.now() - tPlan;
    if (stale.signal.aborted) throw Object.assign(new Error("flight dropped"), { dropped: true });
    status("flying…");
    app.flight = await flying;
    const tFlight = performance.now();
    draw();
    const ms = performance.now() - t0;
    app.cycleMs.push(ms);
    // Where the cycle's time went (bench/viewer_latency.py prints the medians).
    const pt = app.plan.timing, ft = app.flight.timing;
    app.cycleParts.push({ plan_answer_ms: pt.arrived - t0, plan_draw_ms: planDrawMs,
      flight_answer_ms: ft.arrived - t0, read_ms: pt.read_ms + ft.read_ms,
      parse_ms: pt.parse_ms + ft.parse_ms, encode_ms: (pt.encode_ms || 0) + (ft.encode_ms || 0),
      flight_draw_ms: performance.now() - tFlight, flight_bytes: ft.bytes, total_ms: ms });
    // The plan was solved by whichever request the server took first: report that one's time.
    const pv = app.plan.viewer, fv = app.flight.viewer, cached = pv.cached && fv.cached;
    const how = cached ? " (cached)" : pv.warm_started || fv.warm_started ? " (warm)" : " (cold)";
    status(`solve ${fmt((pv.solve_s + fv.solve_s) * 1e3, 0)} ms${how} · ` +
      `fly ${fmt(fv.fly_s * 1e3, 0)} ms · change to drawn ${fmt(ms, 0)} ms`);
  } catch (err) {
    if (err.status === 422) { app.plan = null; app.flight = null; draw(); }
    if (err.dropped) status("plan drawn; its flight dropped: the start changed");
    else status(err.message, true);
  }
  app.dropFlight = null;
  document.body.dataset.cycles = String(Number(document.body.dataset.cycles) + 1);
  document.body.dataset.state = "ready";
  app.busy = false;
  if (app.pending) cycle();
}

function status(text, error = false) {
  $("status").textContent = text.replace(/\s+/g, " ");
  $("status").className = error ? "error" : "";
}

const fmt = (v, digits = 2) => (v === null || v === undefined ? "–" : Number(v).toFixed(digits));

// -- drawing ----------------------------------------------------------------------------------

function draw() {
  drawVerdict();
  drawPath($("path"));
  drawSeries($("series"));
  drawEnvelope(); // the start's mark follows the fields
}

function drawVerdict() {
  const p = app.plan, f = app.flight, box = $("verdict");
  if (!p) { box.innerHTML = `<span class="outcome bad">no plan</span>`; return; }
  const items = [`<span>t<sub>f</sub> <b id="tf">${fmt(p.t_final_s, 4)}</b> s</span>`,
    `<span>cost <b id="cost">${fmt(p.cost, 5)}</b></span>`,
    `<span>IPOPT ${p.iterations} it, ${fmt(p.solve_time_s * 1e3, 0)} ms</span>`];
  if (f) {
    const td = f.touchdown_state || {}, c = f.criteria || {};
    const mark = (k) => (c[k] === false ? "bad" : "ok");
    items.unshift(`<span class="outcome ${f.landed ? "ok" : "bad"}" id="outcome">${f.outcome}</span>`);
    items.push(`<span>touchdown ${fmt(f.touchdown_time_s)} s:</span>`,
      `<span class="${mark("v_up")}">v_up ${fmt(td.v_up_m_s)} m/s</span>`,
      `<span class="${mark("v_north")}">v_north ${fmt(td.v_north_m_s)} m/s</span>`,
      `<span class="${mark("pitch")}">pitch ${fmt(td.pitch_deg)}°</span>`,
      `<span class="${mark("pitch_rate")}">rate ${fmt(td.pitch_rate_deg_s)}°/s</span>`,
      `<span class="${mark("north_miss")}">north ${fmt(td.north_m)} m</span>`,
      `<span>flight ${fmt(f.viewer.fly_s * 1e3, 0)} ms (${f.mode})</span>`);
    if (f.replan) {
      const r = f.replan;
      items.push(`<span id="replans">${r.adopted}/${r.count} re-plans adopted, ` +
        `solve p50 ${fmt(r.solve_ms_p50, 0)} ms, max ${fmt(r.solve_ms_max, 0)} ms</span>`);
    }
  }
  box.innerHTML = items.join("");
}

// A linear map of [lo, hi] onto [a, b].
const lin = (lo, hi, a, b) => (v) => a + ((v - lo) / (hi - lo || 1)) * (b - a);

function extent(arrays, pad = 0.05) {
  let lo = Infinity, hi = -Infinity;
  for (const a of arrays) for (const v of a) { if (v < lo) lo = v; if (v > hi) hi = v; }
  if (!isFinite(lo)) return [0, 1];
  const d = (hi - lo || Math.abs(hi) || 1) * pad;
  return [lo - d, hi + d];
}

function line(ctx, xs, ys, color, width = 1.6) {
  ctx.strokeStyle = color;
  ctx.lineWidth = width;
  ctx.beginPath();
  xs.forEach((x, i) => (i ? ctx.lineTo(x, ys[i]) : ctx.moveTo(x, ys[i])));
  ctx.stroke();
}

function dots(ctx, xs, ys, color) {
  ctx.fillStyle = color;
  xs.forEach((x, i) => ctx.fillRect(x - 1.5, ys[i] - 1.5, 3, 3));
}

// States of the plan and of the flight (powered part and settling), as columns.
const column = (rows, i) => rows.map((r) => r[i]);

function drawPath(canvas) {
  const ctx = canvas.getContext("2d"), W = canvas.width, H = canvas.height, m = 40;
  ctx.clearRect(0, 0, W, H);
  const v = app.scenario.vehicle, runs = [];
  if (app.plan) runs.push([app.plan.time_s, app.plan.state, PLAN]);
  if (app.flight) runs.push([app.flight.time_s, app.flight.state, FLIGHT]);
  let [n0, n1] = extent(runs.map((r) => column(r[1], 1)).concat([[-v.length_m, v.length_m]]));
  let [u0, u1] = extent(runs.map((r) => column(r[1], 0)).concat([[0]]));
  // Equal scales: widen whichever range is short for the canvas's aspect.
  const k = Math.max((n1 - n0) / (W - 2 * m), (u1 - u0) / (H - 2 * m));
  const nc = (n0 + n1) / 2, uc = (u0 + u1) / 2;
  [n0, n1] = [nc - (k * (W - 2 * m)) / 2, nc + (k * (W - 2 * m)) / 2];
  [u0, u1] = [uc - (k * (H - 2 * m)) / 2, uc + (k * (H - 2 * m)) / 2];
  const X = lin(n0, n1, m, W - m), Y = lin(u0, u1, H - m, m);
  axes(ctx, X, Y, [n0, n1], [u0, u1], "north, m", "altitude, m", W, H, m);
  ctx.fillStyle = "#8a6d3b";
  ctx.fillRect(m, Y(0), W - 2 * m, 2); // the ground
  const replans = inEffect(), now = app.playT;
  replans.forEach((r, j) =>
    line(ctx, column(r.state, 1).map(X), column(r.state, 0).map(Y),
      now !== null && j === replans.length - 1 ? PLAN : replanColour(j, replans.length), 1));
  for (const [t, x, color] of runs) {
    // During playback the flight is drawn up to the playback time.
    const n = now === null || color !== FLIGHT ? t.length : t.findIndex((ti) => ti > now);
    const shown = n < 0 ? x : x.slice(0, Math.max(n, 1));
    line(ctx, column(shown, 1).map(X), column(shown, 0).map(Y), color);
    if (now !== null && color === FLIGHT) { hull(ctx, X, Y, shown[shown.length - 1], v, color); continue; }
    // The hull at every 0.8 s of the path: its attitude along it.
    let next = 0;
    t.forEach((ti, i) => {
      if (ti + 1e-9 < next) return;
      next = ti + 0.8;
      hull(ctx, X, Y, x[i], v, color);
    });
  }
  if (app.plan) dots(ctx, column(app.plan.state, 1).map(X), column(app.plan.state, 0).map(Y), PLAN);
}

// The MPC's re-plans that took effect by the playback time (all of them when not playing).
function inEffect() {
  const all = (app.flight && app.flight.replans) || [];
  return app.playT === null ? all : all.filter((r) => r.effect_s <= app.playT);
}

// Playback: the flight and, for an MPC, the plan in effect, drawn as time runs.
function play() {
  if (!app.flight || app.playT !== null) return; // nothing to play, or playing already
  const t0 = performance.now(), tEnd = app.flight.time_s[app.flight.time_s.length - 1];
  const frame = () => {
    app.playT = ((performance.now() - t0) / 1e3) * PLAYBACK_SPEEDUP;
    if (app.playT >= tEnd || !app.flight) app.playT = null;
    drawPath($("path"));
    if (app.playT !== null) requestAnimationFrame(frame);
  };
  requestAnimationFrame(frame);
}

// The hull as a rectangle: from the gimbal (cm_to_gimbal_m aft of the CM) to the nose.
function hull(ctx, X, Y, s, v, color) {
  const [up, north, , , phi] = s, ax = [Math.sin(phi), Math.cos(phi)], side = [ax[1], -ax[0]];
  const aft = -v.cm_to_gimbal_m, fore = v.length_m - v.cm_to_gimbal_m, r = v.diameter_m / 2;
  const pts = [[aft, -r], [fore, -r], [fore, r], [aft, r]].map(([a, b]) =>
    [X(north + a * ax[0] + b * side[0]), Y(up + a * ax[1] + b * side[1])]);
  ctx.strokeStyle = color;
  ctx.lineWidth = 1;
  ctx.beginPath();
  pts.forEach(([px, py], i) => (i ? ctx.lineTo(px, py) : ctx.moveTo(px, py)));
  ctx.closePath();
  ctx.stroke();
}

function axes(ctx, X, Y, xr, yr, xl, yl, W, H, m) {
  ctx.strokeStyle = "#cfd5dc";
  ctx.fillStyle = "#556";
  ctx.lineWidth = 1;
  ctx.font = "11px system-ui";
  ctx.strokeRect(X(xr[0]), Y(yr[1]), X(xr[1]) - X(xr[0]), Y(yr[0]) - Y(yr[1]));
  ctx.fillText(`${xl}: ${fmt(xr[0], 0)} … ${fmt(xr[1], 0)}`, X(xr[0]), Y(yr[0]) + 14);
  ctx.fillText(`${yl}: ${fmt(yr[0], 0)} … ${fmt(yr[1], 0)}`, X(xr[0]), Y(yr[1]) - 5);
}

function drawSeries(canvas) {
  const ctx = canvas.getContext("2d"), W = canvas.width, H = canvas.height;
  ctx.clearRect(0, 0, W, H);
  const unit = (i) => (y) => (i >= 4 ? y * DEG : y);
  const est = app.flight && app.flight.estimate;
  const panels = [0, 2, 3, 4, 5].map((i) => ({ label: STATE_LABELS[i],
    plan: app.plan && [app.plan.time_s, column(app.plan.state, i).map(unit(i))],
    flight: app.flight && [app.flight.time_s, column(app.flight.state, i).map(unit(i))],
    estimate: est && [app.flight.time_s, column(est, i).map(unit(i))],
    replans: inEffect().map((r) => [r.time_s, column(r.state, i).map(unit(i))]) }));
  panels.push({ label: "throttle", plan: app.plan && [app.plan.control_time_s,
    column(app.plan.control, 0)], flight: app.flight && [app.flight.time_s, app.flight.throttle] });
  panels.push({ label: "gimbal, deg", plan: app.plan && [app.plan.control_time_s,
    column(app.plan.control, 1).map((y) => y * DEG)],
    flight: app.flight && [app.flight.time_s, app.flight.gimbal_rad.map((y) => y * DEG)] });
  if (app.flight && app.flight.wind_m_s) {
    panels.push({ label: "wind (air toward north), m/s", plan: null,
      flight: [app.flight.time_s, column(app.flight.wind_m_s, 1)] });
  }
  if (est) { // what the filter believed, against the truth
    const err = (i) => est.map((e, j) => e[i] - app.flight.state[j][i]);
    panels.push({ label: "estimate − truth, m: altitude (orange), north (teal)", plan: null,
      flight: [app.flight.time_s, err(0)], estimate: [app.flight.time_s, err(1)] });
  }
  const cols = 2, rows = Math.ceil(panels.length / cols), pw = W / cols, ph = H / rows;
  const tEnd = Math.max(app.plan ? app.plan.t_final_s : 1,
    app.flight && app.flight.touchdown_time_s ? app.flight.touchdown_time_s + 0.5 : 0);
  panels.forEach((p, j) => {
    const x0 = (j % cols) * pw + 36, y0 = Math.floor(j / cols) * ph + 14;
    const w = pw - 48, h = ph - 30;
    const sel = (s) => s && [s[0].filter((t) => t <= tEnd), s[1].filter((_, i) => s[0][i] <= tEnd)];
    const plan = sel(p.plan), flight = sel(p.flight), estimate = sel(p.estimate);
    const [lo, hi] = extent([plan, flight, estimate].filter(Boolean).map((s) => s[1]));
    const X = lin(0, tEnd, x0, x0 + w), Y = lin(lo, hi, y0 + h, y0);
    axes(ctx, X, Y, [0, tEnd], [lo, hi], "t, s", p.label, W, H, 0);
    const clip = (yv) => Math.min(y0 + h, Math.max(y0, yv)); // re-plans may leave the range
    (p.replans || []).forEach((r, k, all) =>
      line(ctx, r[0].map(X), r[1].map((y) => clip(Y(y))), replanColour(k, all.length), 0.8));
    if (flight) line(ctx, flight[0].map(X), flight[1].map(Y), FLIGHT, 1.3);
    if (estimate) line(ctx, estimate[0].map(X), estimate[1].map(Y), ESTIMATE, 0.9);
    if (plan) { line(ctx, plan[0].map(X), plan[1].map(Y), PLAN, 1); dots(ctx, plan[0].map(X), plan[1].map(Y), PLAN); }
  });
}

// -- the envelope: a coarse grid of starts solved and flown on demand (POST /api/envelope) ------

// Cell colours: the plan panel by verdict, a mode's panel by its flight's outcome.
const CELL = { feasible: "#9fc3ea", infeasible: "#c9cdd2", unsolved: "#f1c8c4",
  landed: "#3fa66b", crashed: "#f0a35a", noplan: "#e6e8eb" };

async function computeEnvelope() {
  const text = (id) => $(id).value.trim();
  const body = { scenario: requestScenario(),
    modes: text("env-modes").split(",").map((m) => m.trim()).filter(Boolean) };
  if (text("env-x")) body.x = text("env-x");
  if (text("env-y")) body.y = text("env-y");
  $("envelope").disabled = true;
  envStatus("computing… (a solve and a flight per point and mode)");
  try {
    app.envelope = await post("/api/envelope", body);
    const e = app.envelope, c = e.counts;
    const landed = Object.entries(c.landed).map(([m, n]) => `${m} ${n}`).join(", ");
    envStatus(`${c.feasible}/${c.points} starts with a plan; landed: ${landed || "–"} · ` +
      `${fmt(e.viewer.envelope_s, 1)} s · click a cell to start there`);
  } catch (err) {
    envStatus(err.message, true);
  }
  $("envelope").disabled = false;
  document.body.dataset.envelopes = String(Number(document.body.dataset.envelopes || 0) + 1);
  drawEnvelope();
}

function envStatus(text, error = false) {
  $("env-status").textContent = text.replace(/\s+/g, " ");
  $("env-status").className = error ? "error" : "";
}

// The panels (plan, then one per mode) and their cells, in canvas pixels.
function envelopeLayout(canvas) {
  const e = app.envelope, W = canvas.width, H = canvas.height;
  const names = ["plan", ...Object.keys(e.landed)];
  const nx = e.x.values.length, ny = e.y.values.length, gap = 14, top = 16, bottom = 30;
  const left = 54, pw = (W - left - gap * (names.length - 1)) / names.length;
  const cw = Math.min(pw / nx, (H - top - bottom) / ny), ch = cw;
  return names.map((name, k) => ({ name, x0: left + k * (pw + gap), y0: top, cw, ch, nx, ny }));
}

function cellColour(name, i, j) {
  const e = app.envelope;
  if (name === "plan") return CELL[e.verdict[j][i]] || CELL.unsolved;
  if (!e.feasible[j][i]) return CELL.noplan;
  return e.landed[name][j][i] ? CELL.landed : CELL.crashed;
}

function drawEnvelope() {
  const canvas = $("env"), ctx = canvas.getContext("2d");
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  const e = app.envelope;
  if (!e || !e.x) return;
  const xs = e.x.values, ys = e.y.values;
  ctx.font = "11px system-ui";
  for (const p of envelopeLayout(canvas)) {
    ctx.fillStyle = "#1d232a";
    ctx.fillText(p.name === "plan" ? "plan (blue: solved)" : `${p.name} (green: landed)`,
      p.x0, p.y0 - 4);
    for (let j = 0; j < p.ny; j++) {
      for (let i = 0; i < p.nx; i++) {
        // Row 0 (the lowest y) at the bottom.
        const cx = p.x0 + i * p.cw, cy = p.y0 + (p.ny - 1 - j) * p.ch;
        ctx.fillStyle = cellColour(p.name, i, j);
        ctx.fillRect(cx + 1, cy + 1, p.cw - 2, p.ch - 2);
      }
    }
    ctx.fillStyle = "#556";
    ctx.fillText(`${e.x.key}: ${fmt(xs[0], 0)} … ${fmt(xs[xs.length - 1], 0)}`,
      p.x0, p.y0 + p.ny * p.ch + 13);
    if (p.name === "plan") {
      ctx.save();
      ctx.translate(p.x0 - 6, p.y0 + p.ny * p.ch);
      ctx.rotate(-Math.PI / 2);
      ctx.fillText(`${e.y.key}: ${fmt(ys[0], 0)} … ${fmt(ys[ys.length - 1], 0)}`, 0, 0);
      ctx.restore();
    }
    startMark(ctx, p, xs, ys);
  }
}

// Where a value falls on an axis, in cells (the centre of cell k is k + 0.5).
function cellCoord(values, v) {
  const n = values.length;
  if (n === 1) return 0.5;
  return 0.5 + ((v - values[0]) / (values[n - 1] - values[0])) * (n - 1);
}

// The page's current start, as a ring on every panel.
function startMark(ctx, p, xs, ys) {
  const s = app.scenario.initial, e = app.envelope;
  const u = cellCoord(xs, s[e.x.key]), w = cellCoord(ys, s[e.y.key]);
  const px = p.x0 + u * p.cw, py = p.y0 + (p.ny - w) * p.ch;
  ctx.strokeStyle = "#1d232a";
  ctx.lineWidth = 2;
  ctx.beginPath();
  ctx.arc(px, py, Math.max(4, p.cw * 0.18), 0, 2 * Math.PI);
  ctx.stroke();
}

// A click on a cell of any panel moves the start there (and re-solves, as a slider would).
function envelopeClick(event) {
  const e = app.envelope, canvas = $("env");
  if (!e || !e.x) return;
  const r = canvas.getBoundingClientRect();
  const mx = ((event.clientX - r.left) * canvas.width) / r.width;
  const my = ((event.clientY - r.top) * canvas.height) / r.height;
  for (const p of envelopeLayout(canvas)) {
    const i = Math.floor((mx - p.x0) / p.cw), row = Math.floor((my - p.y0) / p.ch);
    if (i < 0 || i >= p.nx || row < 0 || row >= p.ny) continue;
    const j = p.ny - 1 - row;
    setField("initial", e.x.key, e.x.values[i]);
    setField("initial", e.y.key, e.y.values[j]);
    changed();
    return;
  }
}

// Set a scenario value and show it in its field (and slider) without firing their events.
function setField(section, key, value) {
  app.scenario[section][key] = value;
  const slider = $(`f-${section}.${key}`), box = $(`n-${section}.${key}`);
  if (slider && slider.type === "range") {
    slider.min = Math.min(Number(slider.min), value);
    slider.max = Math.max(Number(slider.max), value);
  }
  for (const el of [slider, box]) if (el) el.value = value;
}

main().catch((err) => status(`cannot start: ${err.message}`, true));
