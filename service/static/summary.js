// shapdrive's Analysis view (#summary), beside the drive view: the whole analysis, drawn
// from GET /summary, GET /dependence/{feature} and GET /drives. Uses app.js's api(), $()
// and loadDrive(); every number shown sits in an element with its raw value in
// data-value and its shown digits in data-digits. No framework, no third-party code.
"use strict";

const SUM = { summary: null, loading: null, drivesOffset: 0, depTicket: 0 };
const DRIVES_PAGE = 20;
const ACTION_COLORS = ["#1971c2", "#2f9e44", "#d9480f", "#7048e8", "#e8590c", "#0c8599", "#c2255c"];
const ORDER_COLORS = { shap: "#d9480f", random: "#98a2b3", forest: "#1971c2" };
// The faithfulness metrics (analyzer/faithfulness.py) in words, with a one-line meaning; a
// deletion or insertion metric's key ends in the order it ranks the features by.
const METRICS = {
  deletion_aopc: ["Deletion AOPC", "mean drop of Q(a) as the top-k features are removed; higher: more faithful"],
  insertion_aopc: ["Insertion AOPC", "mean gain of Q(a) from the base value as the top-k features are put back; higher: more faithful"],
  aim: ["AIM, accuracy with the important features removed", "share of steps whose action is unchanged with the top k removed; lower: more faithful"],
  aum: ["AUM, accuracy with the unimportant features removed", "share of steps whose action is unchanged with the bottom k removed; higher: more faithful"],
  pgi: ["PGI, prediction gap on the important features", "mean |change of Q(a)| with noise on the top k; higher: more faithful"],
  pgu: ["PGU, prediction gap on the unimportant features", "mean |change of Q(a)| with noise on the rest; lower: more faithful"],
};
const ORDERS = { shap: "SHAP order", random: "random orders", forest: "forest's order" };

// [name, meaning] of a faithfulness metric's key; an unknown key is shown as it is.
function metricWords(key) {
  const m = key.match(/^(.*)_(shap|random|forest)$/);
  const [base, order] = m && METRICS[m[1]] ? [m[1], m[2]] : [key, null];
  const known = METRICS[base];
  if (!known) return [key, ""];
  return [order ? `${known[0]} (${ORDERS[order]})` : known[0], known[1]];
}

function svgNode(tag, attrs = {}, text) {
  const node = document.createElementNS("http://www.w3.org/2000/svg", tag);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, v);
  if (text !== undefined) node.textContent = text;
  return node;
}

function shown(v, digits) {
  return v === null || v === undefined ? "–" : Number(v).toFixed(digits);
}

// A number as the view shows it: its text, and its raw value for whoever checks it.
function numAttrs(v, digits, extra = {}) {
  return { ...extra, "data-value": v === null || v === undefined ? "" : String(v), "data-digits": String(digits) };
}

function svgNumber(x, y, v, digits, attrs = {}) {
  return svgNode("text", { x, y, "font-size": 11, ...numAttrs(v, digits, attrs) }, shown(v, digits));
}

function cell(v, digits, field) {
  const td = document.createElement("td");
  for (const [k, val] of Object.entries(numAttrs(v, digits, { "data-field": field }))) td.setAttribute(k, val);
  td.textContent = shown(v, digits);
  return td;
}

function scoreOf(action) {
  return `${(SUM.summary && SUM.summary.score_label) || "Q"}(${action})`;
}

// -- switching views ------------------------------------------------------------------------

function showView() {
  const summary = location.hash === "#summary";
  $("drive-view").hidden = summary;
  $("summary-view").hidden = !summary;
  $("tab-drive").classList.toggle("active", !summary);
  $("tab-summary").classList.toggle("active", summary);
  if (summary) loadSummary();
}

function loadSummary() {
  if (!SUM.loading) {
    SUM.loading = (async () => {
      SUM.summary = await api("/summary");
      buildSummary();
      await Promise.all([drawDependence(), drawDrives()]);
      document.body.dataset.summaryReady = "1";
    })().catch((err) => {
      SUM.loading = null; // a later visit tries again (after an API key, say)
      showError(err);
    });
  }
  return SUM.loading;
}

// -- the view ---------------------------------------------------------------------------------

function buildSummary() {
  const s = SUM.summary;
  const o = s.outcomes;
  const counts = $("sum-counts");
  counts.replaceChildren(
    `${s.policy} on ${s.steps} steps of `,
    Object.assign(document.createElement("span"), { id: "count-drives" }),
    " drives: ",
    Object.assign(document.createElement("span"), { id: "count-collisions" }),
    " ended in a collision (rate ",
    Object.assign(document.createElement("span"), { id: "count-rate" }),
    "); mean return of a drive ",
    Object.assign(document.createElement("span"), { id: "count-return" }),
    ".",
  );
  for (const [id, v, d] of [["count-drives", o.drives, 0], ["count-collisions", o.collisions, 0], ["count-rate", o.collision_rate, 3], ["count-return", o.mean_return, 3]]) {
    for (const [k, val] of Object.entries(numAttrs(v, d))) $(id).setAttribute(k, val);
    $(id).textContent = shown(v, d);
  }
  const action = $("sum-action");
  action.replaceChildren(...s.actions.map((a) => new Option(a, a)));
  action.value = s.dependence.default_action;
  const feature = $("dep-feature");
  feature.replaceChildren(...s.features.map((f) => new Option(s.units[f] ? `${f} [${s.units[f]}]` : f, f)));
  const ranked = [...s.features].sort((a, b) => s.importance.mean_abs_shap[action.value][b] - s.importance.mean_abs_shap[action.value][a]);
  feature.value = ranked[0];
  action.onchange = () => { drawInteractions(); drawDependence().catch(showError); };
  feature.onchange = () => drawDependence().catch(showError);
  drawImportance();
  drawInteractions();
  drawFidelity();
  drawInfluence();
  drawFaithfulness();
  $("drives-crashed").onchange = () => { SUM.drivesOffset = 0; drawDrives().catch(showError); };
  $("drives-prev").onclick = () => { SUM.drivesOffset = Math.max(0, SUM.drivesOffset - DRIVES_PAGE); drawDrives().catch(showError); };
  $("drives-next").onclick = () => { SUM.drivesOffset += DRIVES_PAGE; drawDrives().catch(showError); };
}

function chooseFeature(f) {
  $("dep-feature").value = f;
  drawDependence().catch(showError);
}

function drawImportance() {
  const s = SUM.summary;
  const svg = $("importance");
  svg.replaceChildren();
  const imp = s.importance.mean_abs_shap;
  const bar = 11, gap = 8, left = 100, width = 420;
  const top = Math.max(1e-12, ...s.actions.flatMap((a) => s.features.map((f) => imp[a][f])));
  let y = 4;
  s.actions.forEach((a, k) => {
    svg.append(svgNode("rect", { x: left + k * 80, y, width: 10, height: 10, fill: ACTION_COLORS[k % ACTION_COLORS.length] }));
    svg.append(svgNode("text", { x: left + k * 80 + 14, y: y + 9, "font-size": 11 }, a));
  });
  y += 20;
  for (const f of s.features) {
    const label = svgNode("text", { x: left - 6, y: y + (bar * s.actions.length) / 2 + 4, "text-anchor": "end", "font-size": 12, class: "feature-label" }, f);
    label.addEventListener("click", () => chooseFeature(f));
    svg.append(label);
    s.actions.forEach((a, k) => {
      const v = imp[a][f];
      const g = svgNode("g", { class: "imp", "data-action": a, "data-feature": f });
      g.append(svgNode("title", {}, `mean |SHAP| of ${f} for ${scoreOf(a)}: ${v} (share ${shown(s.importance.share_of_action[a][f], 3)})`));
      g.append(svgNode("rect", { x: left, y, width: Math.max(1, (v / top) * width), height: bar - 2, fill: ACTION_COLORS[k % ACTION_COLORS.length] }));
      g.append(svgNumber(left + (v / top) * width + 4, y + bar - 3, v, 4, { class: "v", "font-size": 10 }));
      svg.append(g);
      y += bar;
    });
    y += gap;
  }
  svg.setAttribute("viewBox", `0 0 ${left + width + 60} ${y}`);
}

function heat(t) {
  // white to the view's orange, t in [0, 1]
  const c = (a, b) => Math.round(a + (b - a) * t);
  return `rgb(${c(255, 217)},${c(255, 72)},${c(255, 15)})`;
}

function drawInteractions() {
  const s = SUM.summary;
  const svg = $("interactions");
  svg.replaceChildren();
  const a = $("sum-action").value;
  $("int-title").textContent = scoreOf(a);
  const inter = s.interactions;
  if (!inter) {
    $("int-note").textContent = "(none: sampled values without groups have no interactions)";
    svg.setAttribute("viewBox", "0 0 300 10");
    return;
  }
  $("int-note").textContent = `(${inter.players}, over the ${inter.steps} steps of the figure sample; the diagonal: main effects)`;
  const names = inter.names, m = inter.mean_abs[a];
  const size = 46, left = 90, top = 70;
  const hi = Math.max(1e-12, ...m.flat());
  names.forEach((n, j) => svg.append(svgNode("text", { x: left + j * size + size / 2, y: top - 6, "text-anchor": "start", "font-size": 11, transform: `rotate(-35 ${left + j * size + size / 2} ${top - 6})` }, n)));
  names.forEach((ni, i) => {
    const label = svgNode("text", { x: left - 6, y: top + i * size + size / 2 + 4, "text-anchor": "end", "font-size": 11 }, ni);
    if (inter.players === "features") label.addEventListener("click", () => chooseFeature(ni));
    svg.append(label);
    names.forEach((nj, j) => {
      const v = m[i][j];
      const g = svgNode("g", { class: "cell", "data-row": ni, "data-col": nj });
      g.append(svgNode("title", {}, `mean |interaction(${ni}, ${nj})| for ${scoreOf(a)}: ${v}`));
      g.append(svgNode("rect", { x: left + j * size, y: top + i * size, width: size - 2, height: size - 2, fill: heat(v / hi) }));
      g.append(svgNumber(left + j * size + size / 2 - 1, top + i * size + size / 2 + 3, v, 3, { "text-anchor": "middle", "font-size": 10 }));
      if (inter.players === "features") g.addEventListener("click", () => chooseFeature(ni));
      svg.append(g);
    });
  });
  svg.setAttribute("viewBox", `0 0 ${left + names.length * size + 70} ${top + names.length * size + 4}`);
}

function drawInfluence() {
  const v = SUM.summary.vehicles;
  $("sum-vehicles").hidden = !v;
  if (!v) return;
  const head = document.createElement("tr");
  for (const name of ["action", "steps", ...v.classes]) head.append(Object.assign(document.createElement("th"), { textContent: name }));
  $("influence").tHead.replaceChildren(head);
  $("influence").title = v.description;
  const rows = SUM.summary.actions.filter((a) => v.most_influential[a]).map((a) => {
    const t = v.most_influential[a];
    const tr = document.createElement("tr");
    tr.dataset.action = a;
    tr.append(Object.assign(document.createElement("td"), { textContent: a }), cell(t.steps, 0, "steps"));
    for (const c of v.classes) tr.append(cell(t.shares[c], 3, c));
    return tr;
  });
  $("influence").tBodies[0].replaceChildren(...rows);
}

function drawFidelity() {
  const s = SUM.summary;
  const f = s.fidelity;
  $("fid-note").textContent = `(open loop: ${f.test_drives ?? "–"} held-out drives; closed loop: ${f.closed_loop_episodes ?? 0} episodes each)`;
  const body = $("fidelity").querySelector("tbody");
  body.replaceChildren();
  for (const r of f.rows) {
    const tr = document.createElement("tr");
    tr.dataset.policy = r.policy;
    const c = r.closed_loop || {};
    const name = document.createElement("td");
    name.textContent = r.policy;
    tr.append(name, cell(r.open_loop_accuracy, 4, "open_loop_accuracy"), cell(c.agreement, 4, "agreement"),
      cell(c.collision_rate, 3, "collision_rate"), cell(c.mean_return, 3, "mean_return"), cell(c.mean_speed, 2, "mean_speed"));
    body.append(tr);
  }
}

function drawFaithfulness() {
  const s = SUM.summary;
  const faith = s.faithfulness;
  const svg = $("faith-curves");
  svg.replaceChildren();
  const means = $("faith-means").querySelector("tbody");
  means.replaceChildren();
  if (!faith) {
    $("faith-note").textContent = "(not measured in this analysis)";
    return;
  }
  $("faith-note").textContent = `(mean over ${faith.steps_evaluated} of ${faith.steps_total} steps, a = the ${s.policy}'s action)`;
  const kinds = ["deletion", "insertion"];
  const orders = Object.keys(faith.curves);
  const all = orders.flatMap((o) => kinds.flatMap((k) => faith.curves[o][k]));
  const lo = Math.min(0, ...all), hi = Math.max(1e-12, ...all);
  const pw = 220, ph = 140, left = 46, top = 24, gap = 40;
  kinds.forEach((kind, p) => {
    const x0 = left + p * (pw + gap);
    svg.append(svgNode("text", { x: x0, y: 14, "font-size": 12, "font-weight": 600 }, kind === "deletion" ? "deletion: drop of Q(a)" : "insertion: gain of Q(a)"));
    svg.append(svgNode("line", { x1: x0, x2: x0 + pw, y1: top + ph, y2: top + ph, stroke: "#98a2b3" }));
    svg.append(svgNode("line", { x1: x0, x2: x0, y1: top, y2: top + ph, stroke: "#98a2b3" }));
    svg.append(svgNode("text", { x: x0 - 4, y: top + 4, "text-anchor": "end", "font-size": 10 }, shown(hi, 3)));
    svg.append(svgNode("text", { x: x0 - 4, y: top + ph, "text-anchor": "end", "font-size": 10 }, shown(lo, 3)));
    svg.append(svgNode("text", { x: x0 + pw / 2, y: top + ph + 26, "text-anchor": "middle", "font-size": 10 }, kind === "deletion" ? "k features removed" : "k features put back"));
    for (const o of orders) {
      const ys = faith.curves[o][kind];
      const px = (k) => x0 + (ys.length > 1 ? (k / (ys.length - 1)) * pw : 0);
      const py = (v) => top + ph - ((v - lo) / (hi - lo)) * ph;
      svg.append(svgNode("polyline", { points: ys.map((v, k) => `${px(k)},${py(v)}`).join(" "), fill: "none", stroke: ORDER_COLORS[o] || "#1d2430", "stroke-width": 1.5 }));
      ys.forEach((v, k) => {
        const dot = svgNode("circle", { cx: px(k), cy: py(v), r: 3, fill: ORDER_COLORS[o] || "#1d2430", class: "faith", "data-order": o, "data-kind": kind, "data-k": k, "data-value": String(v) });
        dot.append(svgNode("title", {}, `${o} order, ${kind}, k = ${k}: ${v}`));
        svg.append(dot);
      });
    }
    orders.forEach((o, i) => {
      svg.append(svgNode("rect", { x: x0 + 6, y: top + 4 + i * 14, width: 10, height: 3, fill: ORDER_COLORS[o] || "#1d2430" }));
      svg.append(svgNode("text", { x: x0 + 20, y: top + 9 + i * 14, "font-size": 10 }, o));
    });
  });
  svg.setAttribute("viewBox", `0 0 ${left + 2 * pw + gap + 10} ${top + ph + 34}`);
  for (const [metric, m] of Object.entries(faith.means)) {
    const tr = document.createElement("tr");
    tr.dataset.metric = metric;
    const [words, meaning] = metricWords(metric);
    const name = document.createElement("th");
    name.textContent = words;
    const read = faith.how_to_read || {};
    name.title = read[metric.replace(/_(shap|random|forest)$/, "")] || read[metric] || "";
    const what = document.createElement("td");
    what.className = "meaning";
    what.textContent = meaning;
    tr.append(name, cell(m.mean, 4, "mean"), cell(m.se, 4, "se"), what);
    means.append(tr);
  }
}

function ramp(t) {
  // blue (low) to orange (high), t in [0, 1]: the colour feature's value
  const c = (a, b) => Math.round(a + (b - a) * t);
  return `rgb(${c(25, 217)},${c(113, 72)},${c(194, 15)})`;
}

function ticks(lo, hi, n = 4) {
  return Array.from({ length: n + 1 }, (_, i) => lo + ((hi - lo) * i) / n);
}

async function drawDependence() {
  const s = SUM.summary;
  const feature = $("dep-feature").value, action = $("sum-action").value;
  const ticket = ++SUM.depTicket;
  const d = await api(`/dependence/${encodeURIComponent(feature)}?action=${encodeURIComponent(action)}`);
  if (ticket !== SUM.depTicket) return; // a later choice is being drawn
  const svg = $("dependence");
  svg.replaceChildren();
  delete svg.dataset.ready;
  const unit = d.unit ? ` [${d.unit}]` : "";
  $("dep-title").textContent = `${feature} for ${scoreOf(action)}`;
  $("dep-note").textContent = `(${d.points} of the ${d.of} steps the analysis' dependence figure draws` +
    (d.colour_feature ? `; colour: ${d.colour_feature}, its strongest interaction, low blue to high orange)` : "; no interaction to colour by)");
  const W = 720, H = 340, left = 64, right = 130, top = 10, bottom = 40;
  const xs = d.value, ys = d.shap;
  const span = (v) => { const lo = Math.min(...v), hi = Math.max(...v); return lo === hi ? [lo - 1, hi + 1] : [lo, hi]; };
  const [x0, x1] = span(xs), [y0, y1] = span([...ys, 0]);
  const px = (v) => left + ((v - x0) / (x1 - x0)) * (W - left - right);
  const py = (v) => top + (1 - (v - y0) / (y1 - y0)) * (H - top - bottom);
  svg.setAttribute("viewBox", `0 0 ${W} ${H}`);
  svg.append(svgNode("line", { x1: left, x2: W - right, y1: py(0), y2: py(0), stroke: "#c5ccd6" }));
  for (const t of ticks(x0, x1)) svg.append(svgNode("text", { x: px(t), y: H - bottom + 14, "text-anchor": "middle", "font-size": 10 }, shown(t, 2)));
  for (const t of ticks(y0, y1)) svg.append(svgNode("text", { x: left - 4, y: py(t) + 3, "text-anchor": "end", "font-size": 10 }, shown(t, 3)));
  svg.append(svgNode("text", { x: (left + W - right) / 2, y: H - 6, "text-anchor": "middle", "font-size": 12 }, `${feature}${unit}`));
  svg.append(svgNode("text", { x: 12, y: (top + H - bottom) / 2, "text-anchor": "middle", "font-size": 12, transform: `rotate(-90 12 ${(top + H - bottom) / 2})` }, `SHAP of ${feature} for ${scoreOf(action)}`));
  const cv = d.colour_value;
  const [c0, c1] = cv ? span(cv) : [0, 1];
  const cunit = d.colour_feature && s.units[d.colour_feature] ? ` ${s.units[d.colour_feature]}` : "";
  for (let i = 0; i < xs.length; i++) {
    const fill = cv ? ramp((cv[i] - c0) / (c1 - c0)) : "#1971c2";
    const dot = svgNode("circle", { cx: px(xs[i]), cy: py(ys[i]), r: 2.6, fill, "fill-opacity": 0.8, class: "point",
      "data-value": String(xs[i]), "data-shap": String(ys[i]), "data-drive": d.drive[i], "data-step": d.step[i] });
    if (cv) dot.dataset.colour = String(cv[i]);
    dot.append(svgNode("title", {}, `${feature} = ${shown(xs[i], 3)}${unit}, SHAP ${shown(ys[i], 4)}` +
      (cv ? `, ${d.colour_feature} = ${shown(cv[i], 3)}${cunit}` : "") + ` (drive ${d.drive[i]}, step ${d.step[i]}; click to open)`));
    dot.addEventListener("click", () => openDrive(d.drive[i], d.step[i]));
    svg.append(dot);
  }
  if (cv) {
    const lx = W - right + 24;
    for (let k = 0; k < 10; k++) svg.append(svgNode("rect", { x: lx, y: top + 200 - (k + 1) * 20, width: 12, height: 20, fill: ramp(k / 9) }));
    svg.append(svgNode("text", { x: lx + 16, y: top + 12, "font-size": 10 }, `${shown(c1, 2)}${cunit}`));
    svg.append(svgNode("text", { x: lx + 16, y: top + 200, "font-size": 10 }, `${shown(c0, 2)}${cunit}`));
    svg.append(svgNode("text", { x: lx, y: top + 218, "font-size": 11 }, d.colour_feature));
  }
  svg.dataset.feature = feature;
  svg.dataset.action = action;
  svg.dataset.colour = d.colour_feature || "";
  svg.dataset.ready = "1";
}

async function drawDrives() {
  const s = SUM.summary;
  const crashed = $("drives-crashed").checked;
  const total = crashed ? s.outcomes.collisions : s.outcomes.drives;
  SUM.drivesOffset = Math.min(SUM.drivesOffset, Math.max(0, total - 1));
  const offset = SUM.drivesOffset;
  const rows = await api(`/drives?offset=${offset}&limit=${DRIVES_PAGE}${crashed ? "&collision=true" : ""}`);
  const body = $("drive-list").querySelector("tbody");
  body.replaceChildren();
  for (const d of rows) {
    const tr = document.createElement("tr");
    tr.dataset.id = d.id;
    tr.dataset.collision = String(d.collision);
    tr.className = d.collision ? "collision" : "";
    const id = document.createElement("td");
    id.textContent = d.id;
    const outcome = document.createElement("td");
    outcome.className = "outcome";
    outcome.textContent = d.collision ? "collision" : "no collision";
    tr.append(id, cell(d.steps, 0, "steps"), outcome, cell(d.return, 3, "return"), cell(d.surrogate_agreement, 3, "surrogate_agreement"));
    tr.addEventListener("click", () => openDrive(d.id, 0));
    body.append(tr);
  }
  $("drives-page").textContent = total ? `${offset + 1}–${offset + rows.length} of ${total}` : "none";
  $("drives-prev").disabled = offset === 0;
  $("drives-next").disabled = offset + rows.length >= total;
}

function driveViewReady() {
  // app.js's first load (the drive menu, the first drive) is over: a drive opened now is
  // not replaced by it
  if (document.body.dataset.ready === "1") return Promise.resolve();
  return new Promise((resolve) => {
    const seen = new MutationObserver(() => {
      if (document.body.dataset.ready === "1") { seen.disconnect(); resolve(); }
    });
    seen.observe(document.body, { attributes: true, attributeFilter: ["data-ready"] });
  });
}

async function openDrive(id, step) {
  await driveViewReady();
  const menu = $("drive");
  if (![...menu.options].some((o) => o.value === id)) menu.append(new Option(id, id));
  menu.value = id;
  location.hash = "#drive";
  showView(); // now, not when the hashchange event comes
  try {
    await loadDrive(id);
    const k = state.drive.steps.findIndex((s) => s.step === step);
    if (k > 0) await showStep(k);
  } catch (err) {
    showError(err);
  }
}

document.addEventListener("DOMContentLoaded", () => {
  window.addEventListener("hashchange", showView);
  $("keyform").addEventListener("submit", () => { if (location.hash === "#summary") loadSummary(); });
  showView();
});
