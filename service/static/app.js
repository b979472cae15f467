// shapdrive's what-if page: scrub a recorded drive, or move the features, and see why.
// Everything it shows comes from the API (/model, /drives, /explain; a drive's crash from
// /drives/{id}/outcomes); names, units and ranges are the analysis' own. No framework, no build step, no third-party code.
"use strict";

const KEY = "shapdrive-api-key";
const STEPS_PAGE = 5000; // steps a page of /drives/{id} and its scene (the API allows 10,000)
const $ = (id) => document.getElementById(id);
const state = { model: null, drive: null, scene: null, outcomes: null, step: 0, timer: null, values: null, pending: 0 };

function fmt(v, digits = 4) {
  return Number(v).toFixed(digits);
}

// A sampled value and its standard error, "+0.123 ± 0.004": at least 3 decimals, more
// while the SE would show as 0 (at most 6).
function withSe(v, se) {
  const d = se > 0 ? Math.min(6, Math.max(3, Math.ceil(-Math.log10(se)))) : 3;
  return `${v >= 0 ? "+" : ""}${fmt(v, d)} ± ${fmt(se, d)}`;
}

async function api(path, body) {
  const headers = { "Content-Type": "application/json" };
  const key = sessionStorage.getItem(KEY);
  if (key) headers["X-API-Key"] = key;
  const r = await fetch(path, body === undefined ? { headers } : { method: "POST", headers, body: JSON.stringify(body) });
  if (r.status === 401) {
    $("keyform").hidden = false;
    throw new Error("this service needs an API key: enter it above");
  }
  if (!r.ok) throw new Error(`${path}: ${r.status} ${await r.text()}`);
  return r.json();
}

// A drive (or its scene) is served a page of steps at a time: fetch them all, in order.
async function allPages(path) {
  const first = await api(`${path}?limit=${STEPS_PAGE}`);
  while (first.next_cursor !== null && first.next_cursor !== undefined) {
    const more = await api(`${path}?limit=${STEPS_PAGE}&cursor=${first.next_cursor}`);
    first.steps.push(...more.steps);
    first.next_cursor = more.next_cursor;
  }
  return first;
}

function showError(e) {
  $("error").hidden = false;
  $("error").textContent = String(e.message || e);
}

function el(tag, attrs = {}, text) {
  const ns = ["svg", "rect", "line", "text", "g", "polygon", "title"].includes(tag) ? "http://www.w3.org/2000/svg" : null;
  const node = ns ? document.createElementNS(ns, tag) : document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, v);
  if (text !== undefined) node.textContent = text;
  return node;
}

// -- what-if sliders ----------------------------------------------------------------------

function range(spec) {
  const [lo, hi] = state.model.ranges[spec.name] || [spec.low, spec.high];
  return [lo ?? -100, hi ?? 100];
}

function unitSuffix(unit) {
  return unit && unit !== "1" ? ` ${unit}` : "";
}

function buildSliders() {
  const box = $("sliders");
  box.replaceChildren();
  const constant = state.model.constant_features || {};
  for (const spec of state.model.feature_specs) {
    const label = el("label", { title: spec.description || "" });
    const name = el("span", {}, `${spec.name}${spec.unit ? ` [${spec.unit}]` : ""}`);
    if (spec.name in constant) {
      // never varies in the recording: a slider would only show states the policy never saw
      const v = constant[spec.name];
      const input = el("input", { type: "hidden", value: v, "data-feature": spec.name });
      const note = el("output", { class: "constant", "data-feature": spec.name }, `constant in the recording: ${fmt(v, 2)}${unitSuffix(spec.unit)}`);
      label.append(name, input, note);
      box.append(label);
      continue;
    }
    const [lo, hi] = range(spec);
    const input = el("input", { type: "range", min: lo, max: hi, step: (hi - lo) / 1000, "data-feature": spec.name });
    const out = el("output", { "data-feature": spec.name });
    label.append(name, input, out);
    input.addEventListener("input", () => {
      out.textContent = fmt(input.value, 2);
      whatIf();
    });
    box.append(label);
  }
}

function setSliders(values) {
  for (const input of $("sliders").querySelectorAll("input")) {
    const f = input.dataset.feature;
    input.value = values[f];
    if (input.type === "range") input.nextElementSibling.textContent = fmt(values[f], 2);
  }
}

let debounce = null;
function whatIf() {
  clearTimeout(debounce);
  stop();
  debounce = setTimeout(async () => {
    const values = {};
    for (const input of $("sliders").querySelectorAll("input")) values[input.dataset.feature] = Number(input.value);
    document.body.classList.add("whatif");
    const target = Number($("target-se").value);
    await explain({ state: values, ...($("target-se").value && target > 0 ? { target_se: target } : {}) });
  }, 150);
}

// -- explanations -------------------------------------------------------------------------

async function explain(request) {
  const contrast = $("contrast").value;
  const body = { ...request, ...(contrast ? { contrast } : {}) };
  const ticket = ++state.pending;
  try {
    const e = await api("/explain", body);
    if (ticket === state.pending) render(e); // only the latest answer is drawn
  } catch (err) {
    showError(err);
  }
}

function render(e) {
  const actions = state.model.actions;
  const S = state.model.score_label || "Q";
  $("chosen").textContent = `The ${state.model.policy || "DQN"} chooses ${e.action}.`;
  $("chosen").dataset.action = e.action;
  const q = $("q");
  q.replaceChildren();
  for (const a of actions) {
    const tr = el("tr", { class: a === e.action ? "chosen" : "", "data-action": a });
    tr.append(el("td", {}, a), el("td", { class: "q", "data-value": e.scores[a] }, fmt(e.scores[a])));
    q.append(tr);
  }
  $("shap-action").textContent = `${S}(${e.action})`;
  waterfall(e.shap[e.action], e.base_values[e.action], e.scores[e.action], e.shap_se && e.shap_se[e.action]);
  precisionNote(e);
  showRule("rule-forest", "Forest (tree 0 of the vote)", e.surrogate);
  showRule("rule-viper", "VIPER tree (this rule decides)", e.surrogate.viper);
  const cf = $("counterfactuals");
  cf.replaceChildren();
  for (const [target, c] of Object.entries(e.counterfactual || {})) {
    const text = c
      ? `${target}: ${c.feature} ${fmt(c.from_value, 2)} → ${fmt(c.to_value, 2)} (Δ ${fmt(c.delta, 2)})`
      : `${target}: no single-feature change within range`;
    cf.append(el("li", { "data-target": target }, text));
  }
  const menu = $("contrast");
  const keep = menu.value;
  menu.replaceChildren(el("option", { value: "" }, "…"));
  for (const a of actions) if (a !== e.action) menu.append(el("option", { value: a }, a));
  menu.value = [...menu.options].some((o) => o.value === keep) ? keep : "";
  if (e.contrast) {
    const top = Object.entries(e.contrast.shap).sort((x, y) => Math.abs(y[1]) - Math.abs(x[1])).slice(0, 3);
    $("contrast-text").textContent =
      `${S}(${e.contrast.action}) − ${S}(${e.contrast.other}) = ${fmt(e.contrast.q_difference)}; most of it from ` +
      top.map(([f, p]) => `${f} (${p >= 0 ? "+" : ""}${fmt(p)})`).join(", ");
  } else {
    $("contrast-text").textContent = "";
  }
  renderOutcomes(e.outcomes || null);
  state.values = e.state;
}

// How precise the bars are: exact, or sampled to a standard error (and whether it got there).
function precisionNote(e) {
  const note = $("shap-note");
  note.classList.toggle("warn", Boolean(e.warning));
  if (e.warning) note.textContent = `Not as precise as asked: ${e.warning}.`;
  else if (!e.shap_se) note.textContent = "Exact values.";
  else {
    const rounds = e.rounds === null || e.rounds === undefined ? "" : ` in ${e.rounds} rounds`;
    note.textContent = `Sampled values ± their standard errors: each at most ${fmt(e.target_se, 4)}${rounds}.`;
  }
}

// A rule as its merged intervals, with the tree's raw path behind a toggle (kept open
// across steps once opened).
function showRule(id, head, rule) {
  const box = $(id);
  if (!rule) {
    box.replaceChildren(el("span", { class: "rule-text" }, "No VIPER tree in this analysis."));
    return;
  }
  const open = box.querySelector("details")?.open;
  const raw = el("details", { class: "rule-raw" });
  raw.append(el("summary", {}, "the tree's path, test by test"), el("span", {}, rule.raw_text));
  raw.open = Boolean(open);
  box.replaceChildren(el("span", { class: "rule-text" }, `${head}: ${rule.text}`), raw);
}

// -- what would have happened (a recorded step the analysis branched) ---------------------

function renderOutcomes(o) {
  // a what-if state, or a step that was not branched: nothing was replayed from it
  $("outcomes").hidden = !o;
  const body = $("branches").querySelector("tbody");
  body.replaceChildren();
  if (o) {
    for (const a of state.model.actions) {
      const b = o.branches[a];
      if (!b) continue;
      const tr = el("tr", { "data-action": a, "data-crashed": String(b.crashed), class: b.recorded ? "recorded" : "" });
      const gap = b.min_gap === null ? "–" : fmt(b.min_gap, 2);
      tr.append(
        el("td", {}, a),
        el("td", { class: "rtg", "data-value": b.return_to_go }, fmt(b.return_to_go, 3)),
        el("td", { class: "crash", "data-step": b.crash_step ?? "" }, b.crashed ? `crash after step ${b.crash_step}` : "no crash"),
        el("td", { class: "gap", "data-value": b.min_gap ?? "" }, gap),
      );
      body.append(tr);
    }
  }
  const s = o && o.shapley;
  $("outcome-shap").hidden = !s;
  $("explain-panel").querySelector(".cols").classList.toggle("with-outcomes", Boolean(s));
  if (!s) return;
  const svg = $("outcome-bars");
  svg.replaceChildren();
  const row = 20, left = 90, width = 200;
  const players = Object.keys(s.outcome_shap);
  const groups = [["return-to-go", "outcome-phi", s.outcome_shap], ["crash (1) or not (0)", "crash-phi", s.crash_shap]];
  let y = 0;
  for (const [title, cls, values] of groups) {
    const top = Math.max(1e-12, ...players.map((p) => Math.abs(values[p])));
    svg.append(el("text", { x: 0, y: y + 14, "font-size": 12, "font-weight": 600 }, title));
    y += row;
    const ses = cls === "outcome-phi" ? s.outcome_shap_se : s.crash_shap_se;
    for (const p of players) {
      const v = values[p], half = width / 2, w = (Math.abs(v) / top) * half;
      const se = ses ? ses[p] : null;
      const g = el("g", { class: cls, "data-player": p, "data-value": v });
      g.append(el("text", { x: left - 6, y: y + 14, "text-anchor": "end", "font-size": 12 }, p));
      g.append(el("rect", { x: v >= 0 ? left + half : left + half - w, y: y + 4, width: Math.max(1, w), height: row - 8, fill: v >= 0 ? "#d9480f" : "#1971c2" }));
      const text = se === null ? `${v >= 0 ? "+" : ""}${fmt(v, 3)}` : withSe(v, se);
      g.append(el("text", { x: left + width + 6, y: y + 14, "font-size": 12 }, text), el("title", {}, `${p}: ${text}`));
      svg.append(g);
      y += row;
    }
    svg.append(el("line", { x1: left + width / 2, x2: left + width / 2, y1: y - players.length * row, y2: y, stroke: "#98a2b3", "stroke-width": 1 }));
    y += 6;
  }
  svg.setAttribute("viewBox", `0 0 ${left + width + (s.outcome_shap_se ? 130 : 70)} ${y}`);
  const none = s.action_seeing_none, all = s.action_seeing_all;
  $("outcome-sum").textContent = none && all
    ? `Seeing nothing, the ${state.model.policy || "DQN"} would choose ${none}; seeing everything, ${all}. The bars add up to ` +
      `return-to-go(${all}) − return-to-go(${none}) = ${fmt(o.branches[all].return_to_go - o.branches[none].return_to_go, 3)}.`
    : "Sampled values: they add up to the return-to-go of the action seen with every feature minus that with none.";
}

// -- the scrubber's marks: the crash, and the last decision that could have avoided it -----

function drawMarks() {
  const svg = $("step-marks");
  svg.replaceChildren();
  if (!state.drive) return;
  const n = state.drive.steps.length;
  const w = svg.clientWidth || 600, h = 16;
  const thumb = 16; // the range thumb's width [px]: a mark sits under the thumb at its step
  const x = (k) => thumb / 2 + (n > 1 ? k / (n - 1) : 0) * (w - thumb);
  svg.setAttribute("viewBox", `0 0 ${w} ${h}`);
  const crash = state.outcomes && state.outcomes.crash;
  const marks = [];
  for (const s of state.drive.steps) if (s.collision) marks.push(["crash", s.step, `crash after step ${s.step}`]);
  if (crash && crash.critical_step !== null) {
    marks.push(["critical", crash.critical_step,
      `critical decision at step ${crash.critical_step}: ${crash.chosen_action}; ${crash.avoiding_actions.join(", ")} would avoid the crash`]);
  }
  for (const [kind, k, text] of marks) {
    const g = el("g", { class: `mark ${kind}`, "data-step": k });
    const cx = x(k);
    const shape = kind === "crash"
      ? el("polygon", { points: `${cx - 6},${h} ${cx + 6},${h} ${cx},${h - 11}`, fill: "#d92d20" })
      : el("polygon", { points: `${cx},${h - 14} ${cx + 6},${h - 7} ${cx},${h} ${cx - 6},${h - 7}`, fill: "#1d2430" });
    g.append(el("title", {}, text), shape);
    g.addEventListener("click", () => { stop(); showStep(k); });
    svg.append(g);
  }
  const note = $("crash-note");
  note.hidden = !marks.length;
  if (!crash) {
    note.textContent = marks.length ? `${marks[0][2]}; this analysis has no replay of it (analyze with --outcomes).` : "";
  } else if (crash.critical_step === null) {
    note.textContent = crash.replay_status === "exact"
      ? `Crash after step ${crash.crash_step}: no single other action at any step would have avoided it.`
      : `Crash after step ${crash.crash_step}; no outcomes: the drive's replay is ${crash.replay_status}.`;
  } else {
    note.textContent = `▲ crash after step ${crash.crash_step}. ◆ critical decision at step ${crash.critical_step}: ` +
      `${crash.chosen_action}; ${crash.avoiding_actions.join(" or ")} would have avoided the crash.`;
  }
}

// se: each feature's standard error (sampled values), or null (exact)
function waterfall(phi, base, q, se) {
  const svg = $("waterfall");
  svg.replaceChildren();
  const items = Object.entries(phi).sort((a, b) => Math.abs(b[1]) - Math.abs(a[1]));
  const row = 22, left = 110, width = 300;
  const ends = [base, q];
  let run = base;
  for (const [, p] of items) { run += p; ends.push(run); }
  const lo = Math.min(...ends), hi = Math.max(...ends);
  const x = (v) => left + ((v - lo) / (hi - lo || 1)) * width;
  svg.setAttribute("viewBox", `0 0 ${left + width + (se ? 150 : 90)} ${(items.length + 2) * row + 6}`);
  const bar = (i, from, to, label, value, cls) => {
    const g = el("g", { class: cls, "data-feature": label, "data-value": value });
    const sampled = cls === "phi" && se;
    const text = sampled ? withSe(value, se[label]) : `${value >= 0 && cls === "phi" ? "+" : ""}${fmt(value)}`;
    if (sampled) g.setAttribute("data-se", se[label]);
    g.append(el("text", { x: left - 6, y: i * row + 15, "text-anchor": "end", "font-size": 12 }, label));
    g.append(el("rect", { x: Math.min(x(from), x(to)), y: i * row + 4, width: Math.max(1, Math.abs(x(to) - x(from))), height: row - 8,
      fill: cls === "phi" ? (value >= 0 ? "#d9480f" : "#1971c2") : "#98a2b3" }));
    g.append(el("text", { x: left + width + 6, y: i * row + 15, "font-size": 12 }, text));
    g.append(el("title", {}, `${label}: ${text}${sampled ? " (value ± its standard error)" : ""}`));
    svg.append(g);
  };
  bar(0, lo, base, "base", base, "base");
  run = base;
  items.forEach(([f, p], i) => { bar(i + 1, run, run + p, f, p, "phi"); run += p; });
  bar(items.length + 1, lo, q, "Q", q, "total");
}

// -- the scene ----------------------------------------------------------------------------

// The cars' colours: a diverging scale centred on 0, the same as the Rerun timeline's
// (analyzer/colors.py, diverging): blue pushed the chosen action's score down, red up.
const ZERO = [247, 247, 247], POSITIVE = [178, 24, 43], NEGATIVE = [33, 102, 172];
const UNSEEN = "rgb(150,150,150)";

function divergingColor(v, scale) {
  const u = scale > 0 ? Math.max(-1, Math.min(1, v / scale)) : 0;
  const end = u > 0 ? POSITIVE : NEGATIVE, w = Math.abs(u);
  return `rgb(${ZERO.map((z, i) => Math.floor(z + (end[i] - z) * w + 0.5)).join(",")})`;
}

function signed(v, digits = 3) {
  return `${v >= 0 ? "+" : ""}${fmt(v, digits)}`;
}

function sceneLegend(svg, scale, action) {
  const g = el("g", { id: "scene-legend" });
  const ticks = [-1, -0.5, 0, 0.5, 1].map((u) => u * scale);
  ticks.forEach((v, i) => {
    const x = -39 + i * 5;
    g.append(el("rect", { x, y: -11.6, width: 4.6, height: 1.4, fill: divergingColor(v, scale), "data-value": v }));
    g.append(el("text", { x: x + 2.3, y: -8.6, "font-size": 1.5, "text-anchor": "middle" }, signed(v, 2)));
  });
  g.append(el("text", { x: -13.5, y: -10.4, "font-size": 1.6 }, `car colour: its SHAP value for ${action} (the chosen action); grey: fills no observation row`));
  svg.append(g);
}

function drawScene(k) {
  const svg = $("scene");
  svg.replaceChildren();
  const boxes = (state.scene && state.scene.steps[k]) || [];
  const ego = boxes.find((b) => b.role === "ego");
  if (!ego) {
    svg.append(el("text", { x: 0, y: 0, "font-size": 3 }, "no scene recorded for this env"));
    return;
  }
  const valued = state.scene.values;
  const scale = state.scene.scale || 0;
  const chosen = state.drive && state.drive.steps[k] ? state.drive.steps[k].action : "";
  const ox = ego.x, oy = ego.y; // the view follows the ego
  for (const y of [-6, -2, 2, 6]) svg.append(el("line", { x1: -40, x2: 120, y1: y, y2: y, stroke: "#c5ccd6", "stroke-width": 0.15, "stroke-dasharray": "2 2" }));
  const colors = { ego: "#2f9e44", leader: "#d9480f", other: "#667085" };
  for (const b of boxes) {
    const cx = b.x - ox, cy = b.y - oy;
    const g = el("g", { transform: `rotate(${(b.heading * 180) / Math.PI} ${cx} ${cy})`, "data-vehicle": b.vehicle, "data-role": b.role, class: "car" });
    const has = valued && b.value !== null && b.value !== undefined;
    const fill = valued ? (has ? divergingColor(b.value, scale) : UNSEEN) : colors[b.role] || colors.other;
    const rect = el("rect", { x: cx - b.length / 2, y: cy - b.width / 2, width: b.length, height: b.width, rx: 0.4, fill });
    if (valued) {
      // an outline: a value near 0 is near white; the ego's thicker, whatever its colour
      rect.setAttribute("stroke", "#1d2430");
      rect.setAttribute("stroke-width", b.role === "ego" ? 0.45 : 0.15);
    }
    if (has) g.setAttribute("data-value", b.value);
    const others = has ? Object.entries(b.values).filter(([a]) => a !== chosen).map(([a, v]) => `${a} ${signed(v)}`).join(", ") : "";
    const hover = has
      ? `${b.vehicle} (${b.role}, row ${b.row}): SHAP for ${chosen} ${signed(b.value)}${others ? `; ${others}` : ""}; ${fmt(b.speed, 1)} m/s`
      : `${b.vehicle} (${b.role})${valued ? ": fills no observation row" : ""}; ${fmt(b.speed, 1)} m/s`;
    g.append(rect, el("title", {}, hover));
    svg.append(g);
    const below = b.role === "ego"; // the ego's label under it, the others' above: no overlap
    const ty = below ? cy + b.width / 2 + 2.2 : cy - b.width / 2 - 0.6;
    const label = has ? `${b.vehicle} ${signed(b.value)}` : valued ? b.vehicle : `${b.role} ${fmt(b.speed, 1)} m/s`;
    svg.append(el("text", { x: cx, y: ty, "font-size": 1.8, "text-anchor": "middle" }, label));
  }
  if (valued) sceneLegend(svg, scale, chosen);
  const ahead = boxes.filter((b) => b.role !== "ego" && Math.abs(b.y - ego.y) < 2 && b.x > ego.x).sort((a, b) => a.x - b.x)[0];
  if (ahead) {
    const gap = ahead.x - ahead.length / 2 - (ego.x + ego.length / 2);
    const x0 = ego.length / 2, x1 = ahead.x - ox - ahead.length / 2;
    svg.append(el("line", { x1: x0, x2: x1, y1: 5.2, y2: 5.2, stroke: "#1d2430", "stroke-width": 0.2 }));
    svg.append(el("text", { id: "gap", x: Math.max((x0 + x1) / 2, x0 + 6), y: 7.6, "font-size": 2, "text-anchor": "middle", "data-value": gap }, `gap ${fmt(gap, 1)} m`));
  }
}

// -- the drive ----------------------------------------------------------------------------

async function loadDrive(id) {
  stop();
  state.drive = await allPages(`/drives/${encodeURIComponent(id)}`);
  state.scene = await allPages(`/drives/${encodeURIComponent(id)}/scene`);
  state.outcomes = await api(`/drives/${encodeURIComponent(id)}/outcomes`);
  $("step").max = state.drive.steps.length - 1;
  drawMarks();
  const viewer = viewerPort(new URLSearchParams(location.search).get("viewer"));
  const rrd = `${location.origin}/drives/${encodeURIComponent(id)}/timeline.rrd`;
  $("rerun-link").href = `http://127.0.0.1:${viewer}/?url=${encodeURIComponent(rrd)}`;
  await showStep(0);
}

// The web viewer's port from ?viewer=: a port number only, so the link stays on 127.0.0.1
// (`?viewer=@evil.example` would make it another host's); else Rerun's default, 9090.
function viewerPort(asked) {
  const port = /^[0-9]{1,5}$/.test(asked || "") ? Number(asked) : 0;
  return port >= 1 && port <= 65535 ? String(port) : "9090";
}

async function showStep(k) {
  state.step = k;
  $("step").value = k;
  $("step-label").textContent = `${k} / ${state.drive.steps.length - 1}`;
  document.body.classList.remove("whatif");
  drawScene(k);
  const rec = state.drive.steps[k];
  setSliders(rec.state);
  await explain({ drive: state.drive.id, step: rec.step });
}

function stop() {
  if (state.timer) clearInterval(state.timer);
  state.timer = null;
  $("play").textContent = "Play";
}

function play() {
  if (state.timer) return stop();
  $("play").textContent = "Pause";
  state.timer = setInterval(() => {
    const next = state.step + 1;
    if (next >= state.drive.steps.length) return stop();
    showStep(next);
  }, 300);
}

async function main() {
  try {
    state.model = await api("/model");
    const S = state.model.score_label || "Q";
    $("scores-title").textContent = S === "Q" ? "Q-values" : "logits";
    for (const n of document.querySelectorAll(".score-label")) n.textContent = S;
    for (const n of document.querySelectorAll(".policy-label")) n.textContent = state.model.policy || "DQN";
    $("label").textContent = `${state.model.env_id}: ${state.model.features.length} features, ${state.model.actions.join(" / ")}`;
    buildSliders();
    // a what-if's precision: sampled analyses only (exact values have none to choose)
    $("precision").hidden = !state.model.shap || state.model.shap.method === "exact";
    $("target-se").onchange = whatIf;
    const drives = await api("/drives");
    const menu = $("drive");
    menu.replaceChildren(...drives.map((d) => el("option", { value: d.id }, `${d.id} (${d.steps} steps${d.collision ? ", collision" : ""})`)));
    menu.onchange = () => loadDrive(menu.value).catch(showError);
    $("step").oninput = () => { stop(); showStep(Number($("step").value)); };
    $("play").onclick = play;
    window.addEventListener("resize", drawMarks);
    $("reset").onclick = () => showStep(state.step);
    $("contrast").onchange = () => (document.body.classList.contains("whatif") ? whatIf() : showStep(state.step));
    if (drives.length) await loadDrive(drives[0].id);
    document.body.dataset.ready = "1";
  } catch (err) {
    showError(err);
  }
}

document.addEventListener("DOMContentLoaded", () => {
  $("keyform").addEventListener("submit", (ev) => {
    ev.preventDefault();
    sessionStorage.setItem(KEY, $("key").value);
    $("keyform").hidden = true;
    $("error").hidden = true;
    main();
  });
  main();
});
