// The built-in dashboard (served at / of --metrics-listen): one self-contained page, no build
// step and nothing loaded from elsewhere. It polls /api/stats (GetStats as JSON) every few
// seconds and keeps the history of the figures in the page for its plots. Elements carry
// data-* attributes that the browser test (tests/browser/) reads.
#include "http/http_endpoint.h"

namespace srdh::service {

const std::string& DashboardPage() {
  static const std::string kPage = R"HTML(<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>srdh dashboard</title>
<link rel="icon" href="data:,">
<style>
:root { color-scheme: light dark;
        --bg: #fafafa; --fg: #1d1d1f; --muted: #6b6b70; --card: #ffffff; --line: #d9d9de; --accent: #1f6feb;
        --good: #1a7f37; --bad: #cf222e; --c0: #1f6feb; --c1: #d4710c; --c2: #1a7f37; --c3: #8250df; }
@media (prefers-color-scheme: dark) {
  :root { --bg: #0d1117; --fg: #e6edf3; --muted: #8b949e; --card: #161b22; --line: #30363d; --accent: #58a6ff;
          --good: #3fb950; --bad: #f85149; --c0: #58a6ff; --c1: #f0883e; --c2: #3fb950; --c3: #bc8cff; }
}
* { box-sizing: border-box; }
body { margin: 0; font: 14px/1.45 system-ui, -apple-system, "Segoe UI", sans-serif; background: var(--bg); color: var(--fg); }
header { display: flex; gap: 1em; align-items: baseline; flex-wrap: wrap; padding: 12px 20px; border-bottom: 1px solid var(--line); }
header h1 { font-size: 18px; margin: 0; }
header .muted { color: var(--muted); }
main { padding: 16px 20px; display: grid; gap: 16px; max-width: 1400px; }
main > * { min-width: 0; }
.card { background: var(--card); border: 1px solid var(--line); border-radius: 8px; padding: 14px 16px; }
.card h2 { font-size: 16px; margin: 0 0 4px; }
.id { font-family: ui-monospace, monospace; font-size: 12px; color: var(--muted); word-break: break-all; }
/* Two columns at most (a 420 px minimum gave three at 1400 px, too narrow for the tables), one
   on a narrow window; min-width: 0 keeps a wide child from stretching its column over the
   next, and a table wider than its column scrolls sideways in its own box (.scroll). */
.grid { display: grid; grid-template-columns: repeat(auto-fit, minmax(min(100%, 560px), 1fr)); gap: 12px 20px; margin-top: 10px; }
.grid > * { min-width: 0; }
.scroll { overflow-x: auto; max-width: 100%; }
table { border-collapse: collapse; width: 100%; font-variant-numeric: tabular-nums; }
th, td { text-align: right; padding: 3px 8px; border-bottom: 1px solid var(--line); white-space: nowrap; }
th:first-child, td:first-child { text-align: left; }
th { color: var(--muted); font-weight: 600; font-size: 12px; }
tr.answering td:first-child::after { content: " \2190 answers"; color: var(--accent); font-size: 12px; }
.na { color: var(--muted); }
.bar { height: 10px; border-radius: 5px; background: var(--line); overflow: hidden; width: 100%; max-width: 320px; }
.bar > div { height: 100%; background: var(--accent); }
.plot { width: 100%; height: 180px; }
.plot text { fill: var(--muted); font-size: 11px; }
.plot .axis { stroke: var(--line); }
.legend span { margin-right: 12px; font-size: 12px; }
.legend i { display: inline-block; width: 10px; height: 10px; border-radius: 2px; margin-right: 4px; vertical-align: -1px; }
.error { color: var(--bad); }
h3 { font-size: 13px; margin: 8px 0 4px; color: var(--muted); font-weight: 600; }
</style>
</head>
<body>
<header>
  <h1>srdh</h1>
  <span class="muted" id="status" data-field="status">loading...</span>
  <span class="muted" id="simd"></span>
</header>
<main id="scenes"><p class="muted">Waiting for the first statistics...</p></main>
<script>
"use strict";
const POLL_MS = 2000, KEEP = 300;  // a point per poll, the last 10 minutes
const token = new URLSearchParams(location.search).get("token");
const history = {};  // scene id -> tree -> [{t, steps, mrays}]
const colours = ["var(--c0)", "var(--c1)", "var(--c2)", "var(--c3)"];
const PHASES = {PHASE_QUEUED: "queued", PHASE_ALL_HITS: "all-hits pass", PHASE_BUILDING: "building",
                PHASE_EVALUATING: "evaluating", PHASE_DONE: "done", PHASE_FAILED: "failed", PHASE_CANCELLED: "cancelled"};

function el(tag, attrs, ...kids) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (k === "class") e.className = v; else e.setAttribute(k, v);
  }
  for (const k of kids) e.append(k instanceof Node ? k : document.createTextNode(String(k)));
  return e;
}
const num = (v) => Number(v || 0);
function fmt(v, digits) { return Number.isFinite(v) ? v.toLocaleString(undefined, {maximumFractionDigits: digits, minimumFractionDigits: digits}) : "n/a"; }
function na() { return el("span", {class: "na"}, "n/a"); }
function cell(field, value) { return el("td", {"data-field": field}, value); }
// A table in a box of its own that scrolls sideways when the table is wider than its column.
function scroll(table) { return el("div", {class: "scroll"}, table); }

// Steps are counted on our binary trees only: Embree, and rays answered on the wide layout
// without exact statistics, have none. Unknown is "n/a", never 0.
function stepsPerRay(t) { return num(t.counted_rays) > 0 ? num(t.steps_per_ray) : NaN; }

function latestPerTree(scene) {
  const out = {};
  for (const t of scene.trees || []) if (!out[t.tree] || num(t.version) > num(out[t.tree].version)) out[t.tree] = t;
  return out;
}

function record(scene, now) {
  const h = history[scene.scene_id] = history[scene.scene_id] || {};
  for (const [tree, t] of Object.entries(latestPerTree(scene))) {
    const pts = h[tree] = h[tree] || [];
    pts.push({t: now, steps: stepsPerRay(t), mrays: num(t.rays_per_second) / 1e6});
    if (pts.length > KEEP) pts.shift();
  }
}

function plot(name, series, key, unit) {
  const W = 520, H = 180, L = 52, R = 10, T = 10, B = 28;
  const svg = document.createElementNS("http://www.w3.org/2000/svg", "svg");
  svg.setAttribute("viewBox", `0 0 ${W} ${H}`);
  svg.setAttribute("class", "plot");
  svg.setAttribute("data-plot", name);
  let t0 = Infinity, t1 = -Infinity, y1 = 0, points = 0;
  for (const pts of Object.values(series)) for (const p of pts) if (Number.isFinite(p[key])) {
    t0 = Math.min(t0, p.t); t1 = Math.max(t1, p.t); y1 = Math.max(y1, p[key]);
  }
  const ns = (tag, attrs) => { const e = document.createElementNS("http://www.w3.org/2000/svg", tag); for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v); return e; };
  if (!(t1 >= t0)) { t0 = 0; t1 = 1; }
  if (t1 === t0) t1 = t0 + 1;
  y1 = y1 > 0 ? y1 * 1.1 : 1;
  const x = (t) => L + (W - L - R) * (t - t0) / (t1 - t0), y = (v) => H - B - (H - T - B) * v / y1;
  svg.append(ns("line", {x1: L, y1: H - B, x2: W - R, y2: H - B, class: "axis"}), ns("line", {x1: L, y1: T, x2: L, y2: H - B, class: "axis"}));
  for (const f of [0, 0.5, 1]) {
    const lab = ns("text", {x: L - 6, y: y(f * y1 / 1.1) + 4, "text-anchor": "end"}); lab.textContent = fmt(f * y1 / 1.1, 1); svg.append(lab);
  }
  const xl = ns("text", {x: W - R, y: H - 6, "text-anchor": "end"}); xl.textContent = `time (last ${Math.round((t1 - t0) / 1000)} s)`; svg.append(xl);
  let i = 0;
  for (const [tree, pts] of Object.entries(series)) {
    const good = pts.filter((p) => Number.isFinite(p[key]));
    const c = colours[i++ % colours.length];
    if (good.length) {
      svg.append(ns("polyline", {points: good.map((p) => `${x(p.t)},${y(p[key])}`).join(" "), fill: "none", stroke: c, "stroke-width": 2, "data-tree": tree}));
      for (const p of good.slice(-1)) svg.append(ns("circle", {cx: x(p.t), cy: y(p[key]), r: 3, fill: c}));
    }
    points += good.length;
  }
  svg.setAttribute("data-points", points);
  return svg;
}

function legend(series) {
  const d = el("div", {class: "legend"});
  Object.keys(series).forEach((tree, i) => d.append(el("span", {}, el("i", {style: `background:${colours[i % colours.length]}`}), tree)));
  return d;
}

function treeTable(scene) {
  const tbody = el("tbody");
  for (const t of scene.trees || []) {
    const steps = stepsPerRay(t);
    const row = el("tr", {"data-tree": t.tree, "data-version": t.version},
      cell("tree", `${t.tree} v${t.version}`), cell("queries", num(t.queries).toLocaleString()), cell("rays", num(t.rays).toLocaleString()),
      cell("occluded", fmt(100 * num(t.occluded_fraction), 1) + " %"),
      cell("steps_per_ray", Number.isFinite(steps) ? fmt(steps, 2) : na()),
      cell("mrays", fmt(num(t.rays_per_second) / 1e6, 2)),
      cell("p50", fmt(num(t.latency && t.latency.p50_ms), 3)), cell("p99", fmt(num(t.latency && t.latency.p99_ms), 3)));
    if (t.tree === scene.auto_tree) row.classList.add("answering");
    tbody.append(row);
  }
  return scroll(el("table", {"data-table": "trees"},
    el("thead", {}, el("tr", {}, ...["tree", "queries", "rays", "occluded", "steps/ray", "Mrays/s", "p50 ms", "p99 ms"].map((h) => el("th", {}, h)))), tbody));
}

// The kinds TREE_AUTO timed after the last rebuild, one row per tree and layout; the row it
// answers on (auto_tree and auto_layout) is marked.
function timingTable(scene) {
  const tbody = el("tbody");
  for (const t of scene.timings || []) {
    const row = el("tr", {"data-tree": t.tree, "data-layout": t.layout || ""},
      cell("tree", t.tree), cell("layout", t.layout || "embree's"), cell("mrays", fmt(num(t.rays_per_second) / 1e6, 2)),
      cell("sample_rays", num(t.sample_rays).toLocaleString()));
    if (t.tree === scene.auto_tree && (t.layout || "") === (scene.auto_layout || "")) row.classList.add("answering");
    tbody.append(row);
  }
  return scroll(el("table", {"data-table": "timings"},
    el("thead", {}, el("tr", {}, ...["tree", "layout", "Mrays/s", "sample rays"].map((h) => el("th", {}, h)))), tbody));
}

function batchTable(scene) {
  const tbody = el("tbody");
  for (const [tree, t] of Object.entries(latestPerTree(scene)))
    for (const b of t.by_batch || [])
      tbody.append(el("tr", {"data-tree": tree}, el("td", {}, tree), el("td", {}, num(b.max_rays) ? `<= ${num(b.max_rays).toLocaleString()}` : "> 65,536"),
        el("td", {}, num(b.batches).toLocaleString()), el("td", {}, fmt(num(b.latency.p50_ms), 3)), el("td", {}, fmt(num(b.latency.p99_ms), 3))));
  return scroll(el("table", {"data-table": "batches"},
    el("thead", {}, el("tr", {}, ...["tree", "batch rays", "batches", "p50 ms", "p99 ms"].map((h) => el("th", {}, h)))), tbody));
}

function rebuildBox(scene) {
  const r = scene.rebuild;
  if (!r || !r.job_id) return el("p", {"data-field": "rebuild-phase", "data-phase": "none"}, "No rebuild yet: submit rays (srdh rays submit) and rebuild (srdh rebuild).");
  const phase = PHASES[r.phase] || r.phase;
  const eta = num(r.eta_seconds) >= 0 && !["done", "failed", "cancelled"].includes(phase) ? `, about ${fmt(num(r.eta_seconds), 1)} s left` : "";
  return el("div", {},
    el("p", {"data-field": "rebuild-phase", "data-phase": phase}, `Rebuild ${r.job_id}: ${phase}, ${fmt(100 * num(r.progress), 0)} %${eta}` +
      (r.error ? ` (${r.error})` : "")),
    el("div", {class: "bar"}, el("div", {style: `width:${100 * num(r.progress)}%`, "data-field": "rebuild-progress", "data-progress": num(r.progress)})));
}

function historyTable(scene) {
  const tbody = el("tbody");
  for (const r of scene.rebuilds || []) {
    const observed = num(r.observed_rays) > 0 ? fmt(100 * num(r.observed_step_reduction), 1) + " %" : na();
    tbody.append(el("tr", {"data-version": r.version},
      el("td", {}, r.job_id), el("td", {}, `v${r.version}`), el("td", {}, PHASES[r.phase] || r.phase), el("td", {}, num(r.ray_set_size).toLocaleString()),
      el("td", {}, fmt(num(r.build_ms), 0)), el("td", {"data-field": "predicted"}, fmt(100 * num(r.predicted_step_reduction), 1) + " %"),
      el("td", {"data-field": "observed"}, observed)));
  }
  return scroll(el("table", {"data-table": "rebuilds"},
    el("thead", {}, el("tr", {}, ...["job", "version", "phase", "ray set", "build ms", "predicted", "observed"].map((h) => el("th", {}, h)))), tbody));
}

function render(data) {
  const now = Date.now();
  const root = document.getElementById("scenes");
  root.replaceChildren();
  const scenes = data.scenes || [];
  if (!scenes.length) root.append(el("p", {class: "muted"}, "No scenes yet: upload one (srdh upload SCENE)."));
  for (const s of scenes) {
    record(s, now);
    const growth = num(s.ray_set_size) ? fmt(100 * num(s.rays_since_rebuild) / num(s.ray_set_size), 0) + " %" : "n/a";
    const series = history[s.scene_id] || {};
    root.append(el("section", {class: "card", "data-scene-id": s.scene_id},
      el("h2", {}, s.name || "scene"), el("div", {class: "id"}, s.scene_id),
      el("p", {"data-field": "auto"}, "Answering now (tree auto): ", el("b", {"data-field": "auto-tree"}, s.auto_tree),
        s.auto_layout ? " " : "", el("span", {"data-field": "auto-layout"}, s.auto_layout || ""), ". Why: ", s.auto_reason),
      el("p", {}, "Ray set: ", el("b", {"data-field": "ray-set-size"}, num(s.ray_set_size).toLocaleString()), " rays, ",
        el("span", {"data-field": "rays-since-rebuild"}, num(s.rays_since_rebuild).toLocaleString()), ` added since this version was built (${growth}).`),
      el("p", {}, "Attached clients: ", el("b", {"data-field": "attached-watchers"}, num((s.attached || {}).watchers).toLocaleString()),
        " watching the trees; ", el("b", {"data-field": "attached-rays"}, num((s.attached || {}).rays_answered).toLocaleString()),
        " rays answered on their own copy, ", el("span", {"data-field": "attached-sampled"}, num((s.attached || {}).rays_sampled).toLocaleString()),
        " of them sampled into the ray set."),
      el("div", {class: "grid"},
        el("div", {}, el("h3", {}, "Trees"), treeTable(s)),
        (s.timings || []).length ? el("div", {}, el("h3", {}, "Measured on the ray set (one thread): what auto chose by"), timingTable(s)) : "",
        el("div", {}, el("h3", {}, "Latency by batch size"), batchTable(s)),
        el("div", {}, el("h3", {}, "Steps per ray (counted trees; Embree n/a)"), plot("steps", series, "steps", "steps/ray"), legend(series)),
        el("div", {}, el("h3", {}, "Rays per second"), plot("mrays", series, "mrays", "Mrays/s"), legend(series)),
        el("div", {}, el("h3", {}, "Rebuild"), rebuildBox(s)),
        el("div", {}, el("h3", {}, "Rebuild history"), historyTable(s)))));
  }
  document.getElementById("simd").textContent = scenes.length ? `SIMD ${scenes[0].simd}` : "";
}

async function poll() {
  const status = document.getElementById("status");
  try {
    const r = await fetch("/api/stats", {headers: token ? {Authorization: "Bearer " + token} : {}, cache: "no-store"});
    if (!r.ok) throw new Error(`${r.status}: ${(await r.text()).trim()}`);
    render(await r.json());
    status.textContent = `updated ${new Date().toLocaleTimeString()}, every ${POLL_MS / 1000} s`;
    status.className = "muted";
    status.dataset.polls = String(num(status.dataset.polls) + 1);
  } catch (e) {
    status.textContent = `cannot read the statistics: ${e.message}`;
    status.className = "error";
  }
}
poll();
setInterval(poll, POLL_MS);
</script>
</body>
</html>
)HTML";
  return kPage;
}

}  // namespace srdh::service
