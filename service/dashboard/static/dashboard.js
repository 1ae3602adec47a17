// SCoTS dashboard: plain JS over the /v1 API (no build step, no external code).
// The token lives in sessionStorage only; it is sent as a Bearer header on mutations, and on reads too
// once a read has been refused without it (SCOTS_PUBLIC_READS=false).
"use strict";

const TERMINAL = new Set(["SUCCEEDED", "FAILED", "CANCELLED"]);
const view = document.getElementById("view");
let timers = [];
let readsNeedToken = false;

// --- helpers ------------------------------------------------------------------------------------------
function h(tag, attrs, ...children) {
  const el = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === null || v === undefined || v === false) continue;
    if (k.startsWith("on")) el.addEventListener(k.slice(2), v);
    else if (k === "class") el.className = v;
    else el.setAttribute(k, v === true ? "" : v);
  }
  for (const c of children.flat()) {
    if (c === null || c === undefined) continue;
    el.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return el;
}
const token = () => sessionStorage.getItem("scots-token") || "";
function authHeaders(force) {
  const t = token();
  return t && (force || readsNeedToken) ? { Authorization: "Bearer " + t } : {};
}
class ApiError extends Error {
  constructor(status, detail) {
    super(`${status}: ${detail}`);
    this.status = status;
    this.detail = detail;
  }
}
function detailText(body) {
  if (!body) return "";
  if (typeof body.detail === "string") return body.detail;
  if (Array.isArray(body.detail))
    return body.detail.map((d) => `${(d.loc || []).join(".")}: ${d.msg}`).join("\n");
  return JSON.stringify(body);
}
async function api(path, opts = {}) {
  const mutation = opts.method && opts.method !== "GET";
  const headers = { ...authHeaders(mutation), ...(opts.headers || {}) };
  let sentWith = token(); // a 401 answering an older token (a poll sent before the token was set) is stale
  let res = await fetch(path, { ...opts, headers });
  if (res.status === 401 && !mutation && !readsNeedToken) {
    readsNeedToken = true; // private reads: retry with the token
    sentWith = token();
    res = await fetch(path, { ...opts, headers: { ...authHeaders(true), ...(opts.headers || {}) } });
  }
  const text = await res.text();
  let body = text;
  try { body = JSON.parse(text); } catch (e) { /* plain text (csv, markdown, latex) */ }
  if (!res.ok) {
    if (res.status === 401 && sentWith === token()) setBanner(mutation
      ? "Refused: this action needs the bearer token (none set, or wrong). Set it at the top right."
      : "Reads need the bearer token on this server: set it at the top right.");
    throw new ApiError(res.status, detailText(body) || res.statusText);
  }
  return body;
}
function setBanner(text) {
  const b = document.getElementById("banner");
  b.textContent = text || "";
  b.hidden = !text;
}
// the API's times are UTC; SQLite returns them without an offset
function fmtTime(t) { return t ? new Date(/[zZ]|[+-]\d\d:?\d\d$/.test(t) ? t : t + "Z").toLocaleString() : ""; }
function fmtNum(v) { return typeof v === "number" ? (Number.isInteger(v) ? String(v) : v.toPrecision(4)) : String(v); }
function statusEl(s) { return h("span", { class: "status status-" + s, "data-status": s }, s); }
function every(ms, fn) { timers.push(setInterval(fn, ms)); }
function progressEl(progress) {
  return Object.entries(progress || {}).map(([stage, p]) => h("span", { class: "stage", "data-stage": stage },
    `${stage} `, h("span", { class: "bar" }, h("span", { style: `width:${p.total ? 100 * p.succeeded / p.total : 0}%` })),
    ` ${p.succeeded}/${p.total}` + (p.running ? ` (${p.running} running)` : "") + (p.failed ? ` (${p.failed} failed)` : "")));
}
function errorEl(e) { return h("div", { class: "msg error", role: "alert" }, e.message || String(e)); }
function jobLink(id) { return id ? h("a", { href: "#/jobs/" + id, class: "mono" }, id) : ""; }
function flatten(obj, prefix = "", out = {}) {
  for (const [k, v] of Object.entries(obj || {})) {
    if (v && typeof v === "object" && !Array.isArray(v)) flatten(v, prefix + k + "/", out);
    else out[prefix + k] = v;
  }
  return out;
}

// --- jobs ---------------------------------------------------------------------------------------------
// an SVG element with attributes and optional text (the lineage graph, the curves, the bar chart)
function s(tag, attrs, text) {
  const el = document.createElementNS("http://www.w3.org/2000/svg", tag);
  for (const [k, v] of Object.entries(attrs)) el.setAttribute(k, v);
  if (text !== undefined) el.textContent = text;
  return el;
}

const PAGE = 50; // jobs per page, paginated on the server (keyset tokens)
function jobsView(params) {
  const f = { kind: params.get("kind") || "", status: params.get("status") || "", sweep: params.get("sweep") || "" };
  const table = h("tbody");
  const err = h("div");
  const selected = new Set();
  const tokens = [params.get("page") || ""]; // the page tokens walked so far; the last is the page shown
  const input = (name, options) => options
    ? h("select", { name }, options.map((o) => h("option", { value: o, selected: o === f[name] }, o || "(any)")))
    : h("input", { name, value: f[name], placeholder: "job id", size: 24 });
  const form = h("form", { class: "filters", onsubmit: (ev) => {
    ev.preventDefault();
    const q = new URLSearchParams([...new FormData(form)].filter(([, v]) => v));
    location.hash = "#/jobs" + (q.toString() ? "?" + q : "");
  } },
  h("label", {}, "kind", input("kind", ["", "generate", "augment", "train", "evaluate", "pipeline", "sweep"])),
  h("label", {}, "status", input("status", ["", "PENDING", "RUNNING", "SUCCEEDED", "FAILED", "CANCELLED"])),
  h("label", {}, "sweep", input("sweep")),
  h("button", { type: "submit" }, "Filter"));
  const compareBtn = h("button", { id: "compare-selected", disabled: true, onclick: () => {
    location.hash = "#/compare?ids=" + [...selected].join(",");
  } }, "Compare selected");
  const prev = h("button", { id: "prev-page", disabled: true, onclick: () => { tokens.pop(); load(); } }, "Previous page");
  const next = h("button", { id: "next-page", disabled: true }, "Next page");
  let nextToken = null;
  next.addEventListener("click", () => { if (nextToken) { tokens.push(nextToken); load(); } });
  const pageInfo = h("span", { class: "muted", id: "page-info" });
  view.append(h("h2", {}, "Jobs"), form, err,
    h("div", { class: "filters" }, compareBtn, prev, next, pageInfo),
    h("table", { id: "jobs" },
      h("thead", {}, h("tr", {}, ["", "id", "kind", "status", "progress", "message", "created", "finished"].map((c) => h("th", {}, c)))),
      table));
  let running = true;
  let last = 0;
  function pick(id, on) {
    if (on) selected.add(id); else selected.delete(id);
    compareBtn.disabled = selected.size < 1;
    compareBtn.textContent = `Compare selected (${selected.size})`;
  }
  async function load() {
    const q = new URLSearchParams({ limit: String(PAGE) });
    for (const [k, v] of Object.entries(f)) if (v) q.set(k, v);
    const tok = tokens[tokens.length - 1];
    if (tok) q.set("page_token", tok);
    try {
      const { jobs, next_page_token } = await api("/v1/jobs?" + q);
      err.replaceChildren();
      nextToken = next_page_token;
      next.disabled = !next_page_token;
      prev.disabled = tokens.length < 2;
      pageInfo.textContent = `page ${tokens.length}, ${jobs.length} jobs`;
      table.replaceChildren(...jobs.map((j) => h("tr", { "data-job": j.id },
        h("td", {}, h("input", { type: "checkbox", class: "pick", "aria-label": "select " + j.id, checked: selected.has(j.id),
          onchange: (ev) => pick(j.id, ev.target.checked) })),
        h("td", {}, jobLink(j.id)), h("td", {}, j.kind), h("td", {}, statusEl(j.status)),
        h("td", {}, progressEl(j.progress)), h("td", {}, j.message), h("td", {}, fmtTime(j.created_at)),
        h("td", {}, fmtTime(j.finished_at)))));
      running = jobs.some((j) => !TERMINAL.has(j.status));
    } catch (e) { err.replaceChildren(errorEl(e)); }
    last = Date.now();
  }
  load();
  // poll fast while jobs run, slowly otherwise (new submissions still show up)
  every(1000, () => { if (running || Date.now() - last > 5000) load(); });
}

// --- lineage ------------------------------------------------------------------------------------------
// inputs on the left, the artefact asked about on the right; each box links to its artefact and its job
function lineageEl(graph) {
  if (!graph.nodes.length) return h("span", { class: "muted" }, "no artefacts");
  const depth = {};
  graph.roots.forEach((r) => { depth[r] = 0; });
  for (let changed = true, guard = 0; changed && guard < 100; guard++) {
    changed = false;
    for (const e of graph.edges) {
      const d = (depth[e.target] ?? 0) + 1;
      if ((depth[e.source] ?? -1) < d) { depth[e.source] = d; changed = true; }
    }
  }
  const maxD = Math.max(0, ...Object.values(depth));
  const cols = {};
  for (const n of graph.nodes) (cols[depth[n.id] ?? 0] ||= []).push(n);
  const BW = 200, BH = 54, GX = 70, GY = 16, P = 8;
  const pos = {};
  let rows = 0;
  for (const [d, list] of Object.entries(cols)) {
    list.forEach((n, i) => { pos[n.id] = { x: P + (maxD - d) * (BW + GX), y: P + i * (BH + GY) }; });
    rows = Math.max(rows, list.length);
  }
  const W = 2 * P + (maxD + 1) * BW + maxD * GX, H = 2 * P + rows * (BH + GY) - GY;
  const svg = s("svg", { class: "lineage", width: W, height: H, viewBox: `0 0 ${W} ${H}`, role: "img" });
  for (const e of graph.edges) {
    const a = pos[e.source], b = pos[e.target];
    if (!a || !b) continue;
    const x1 = a.x + BW, y1 = a.y + BH / 2, x2 = b.x, y2 = b.y + BH / 2;
    const bad = e.sha256_matches === false;
    const line = s("path", { class: "lineage-edge" + (bad ? " mismatch" : ""), "data-role": e.role, d: `M${x1},${y1} C${x1 + GX / 2},${y1} ${x2 - GX / 2},${y2} ${x2},${y2}`,
      fill: "none", stroke: bad ? "#c62828" : "#8a96a3", "stroke-dasharray": bad ? "4 3" : "" });
    line.append(s("title", {}, `${e.role}` + (e.recorded_sha256 ? `: sha256 ${e.recorded_sha256.slice(0, 12)}… when used` : ": no hash recorded")
      + (bad ? " (the input changed since)" : "")));
    svg.append(line, s("text", { x: x2 - 6, y: y2 - 4, "text-anchor": "end", class: "muted" }, e.role));
  }
  for (const n of graph.nodes) {
    const p = pos[n.id];
    const g = s("g", { class: "lineage-node", "data-artifact": n.id, "data-kind": n.kind || "missing" });
    g.append(s("rect", { x: p.x, y: p.y, width: BW, height: BH, rx: 4, fill: n.missing ? "#fdecea" : "#fff", stroke: "#8a96a3" }));
    const art = s("a", { href: "#/artifacts/" + n.id });
    art.append(s("text", { x: p.x + 6, y: p.y + 15 }, n.missing ? `missing ${n.id}` : `${n.kind}: ${n.name}`.slice(0, 32)));
    g.append(art);
    if (!n.missing) g.append(s("text", { x: p.x + 6, y: p.y + 30, class: "mono" }, "sha256 " + n.sha256.slice(0, 16) + "…"));
    if (n.job_id) {
      const job = s("a", { href: "#/jobs/" + n.job_id, class: "lineage-job" });
      job.append(s("text", { x: p.x + 6, y: p.y + 45 }, `${n.job_kind} job ${n.job_id.slice(0, 8)} (${n.job_status})`));
      g.append(job);
    } else if (!n.missing) g.append(s("text", { x: p.x + 6, y: p.y + 45, class: "muted" }, "uploaded"));
    svg.append(g);
  }
  const bad = graph.edges.filter((e) => e.sha256_matches === false).length;
  return h("div", { class: "lineage-box" }, bad ? h("div", { class: "msg error", id: "lineage-mismatch" },
    `${bad} input(s) changed since they were used (sha256 differs from the one recorded)`) : null,
  graph.truncated ? h("p", { class: "muted" }, "the graph is cut at 500 artefacts") : null, svg);
}

async function artifactView(id) {
  const head = h("div"), graph = h("div", { id: "lineage" });
  view.append(h("h2", {}, "Artefact ", h("span", { class: "mono" }, id)), head, h("h3", {}, "Lineage: what it was computed from"), graph);
  try {
    const [a, g] = await Promise.all([api("/v1/artifacts/" + encodeURIComponent(id)), api(`/v1/artifacts/${encodeURIComponent(id)}/lineage`)]);
    head.replaceChildren(artifactTable([a], true), h("pre", {}, JSON.stringify(a.meta, null, 2)));
    graph.replaceChildren(lineageEl(g));
  } catch (e) { head.replaceChildren(errorEl(e)); }
}

// --- compare ------------------------------------------------------------------------------------------
const PALETTE = ["#1565c0", "#c62828", "#2e7d32", "#6a1b9a", "#ef6c00", "#00838f", "#5d4037", "#ad1457"];
function curveChart(key, runs) {
  const W = 460, H = 220, L = 52, B = 28, T = 18, R = 10;
  const pts = runs.map((r) => r.curves[key] || []);
  const xs = pts.flat().map((p) => p[0]), ys = pts.flat().map((p) => p[1]).filter(Number.isFinite);
  if (!ys.length) return null;
  const x0 = Math.min(...xs), x1 = Math.max(...xs) || 1, y0 = Math.min(...ys), y1 = Math.max(...ys);
  const sx = (v) => L + (W - L - R) * (v - x0) / ((x1 - x0) || 1), sy = (v) => T + (H - T - B) * (y1 - v) / ((y1 - y0) || 1);
  const svg = s("svg", { class: "curve", "data-metric": key, width: W, height: H, viewBox: `0 0 ${W} ${H}`, role: "img" });
  svg.append(s("text", { x: L, y: 12 }, key), s("line", { x1: L, x2: W - R, y1: H - B, y2: H - B, stroke: "#999" }),
    s("line", { x1: L, x2: L, y1: T, y2: H - B, stroke: "#999" }),
    s("text", { x: L - 4, y: sy(y1) + 4, "text-anchor": "end" }, String(+y1.toPrecision(3))),
    s("text", { x: L - 4, y: sy(y0) + 4, "text-anchor": "end" }, String(+y0.toPrecision(3))),
    s("text", { x: W - R, y: H - 8, "text-anchor": "end" }, `step ${x1}`));
  pts.forEach((p, i) => {
    if (!p.length) return;
    svg.append(s("polyline", { class: "curve-line", "data-run": runs[i].id, fill: "none", stroke: PALETTE[i % PALETTE.length], "stroke-width": 1.5,
      points: p.filter((q) => Number.isFinite(q[1])).map((q) => `${sx(q[0])},${sy(q[1])}`).join(" ") }));
  });
  return svg;
}

async function compareView(params) {
  const ids = (params.get("ids") || "").split(",").filter(Boolean);
  const out = h("div");
  view.append(h("h2", {}, `Compare ${ids.length} runs`), out);
  if (!ids.length) { out.append(h("p", { class: "muted" }, "select runs in the jobs list, or click a cell of a results table")); return; }
  let c;
  try { c = await api("/v1/results/compare?ids=" + encodeURIComponent(ids.join(","))); } catch (e) { out.append(errorEl(e)); return; }
  const runHead = c.runs.map((r, i) => h("th", {}, h("span", { style: `color:${PALETTE[i % PALETTE.length]}` }, "■ "), jobLink(r.id),
    h("br"), h("span", { class: "muted" }, `${r.kind}` + (r.seed != null ? ` · seed ${r.seed}` : ""))));
  const diffKeys = Object.keys(c.config_diff);
  const configs = diffKeys.length
    ? h("table", { id: "compare-config" }, h("thead", {}, h("tr", {}, h("th", {}, "config field"), runHead)),
      h("tbody", {}, diffKeys.map((k) => h("tr", { "data-key": k }, h("td", { class: "mono" }, k),
        c.config_diff[k].map((v) => h("td", { class: "mono" }, v === undefined || v === null ? "—" : JSON.stringify(v)))))))
    : h("p", { class: "muted", id: "compare-config" }, "the configs are identical");
  const tasks = Object.keys(c.tasks);
  const mean = (vs) => { const f = vs.filter((v) => v != null); return f.length ? f.reduce((a, b) => a + b, 0) / f.length : null; };
  const success = tasks.length
    ? h("table", { id: "compare-tasks" }, h("thead", {}, h("tr", {}, h("th", {}, "task"), runHead, h("th", {}, "mean"))),
      h("tbody", {},
        tasks.map((t) => h("tr", { "data-task": t }, h("td", {}, "task " + t), c.tasks[t].map((v) => h("td", { class: "num" }, v == null ? "" : fmtNum(v))),
          h("td", { class: "num" }, fmtNum(mean(c.tasks[t]) ?? "")))),
        h("tr", { class: "overall" }, h("td", {}, h("b", {}, "overall")), c.runs.map((r) => h("td", { class: "num" }, r.success == null ? "" : fmtNum(r.success))),
          h("td", { class: "num" }, fmtNum(mean(c.runs.map((r) => r.success)) ?? "")))))
    : h("p", { class: "muted", id: "compare-tasks" }, "no per-task success (not evaluation runs)");
  const keys = [...new Set(c.runs.flatMap((r) => Object.keys(r.curves)))].sort();
  const charts = keys.map((k) => curveChart(k, c.runs)).filter(Boolean);
  const fpRuns = c.runs.filter((r) => r.fingerprint);
  const fields = fpRuns.length ? Object.keys(fpRuns[0].fingerprint) : [];
  const fingerprints = fpRuns.length
    ? h("div", {}, h("p", { id: "fingerprint-summary", class: c.fingerprint_differs.length ? "msg error" : "muted" },
      c.fingerprint_differs.length ? `Measured under different protocols: they differ in ${c.fingerprint_differs.join(", ")}` : "One protocol fingerprint for all of them"),
    h("table", { id: "compare-fingerprints" }, h("thead", {}, h("tr", {}, h("th", {}, "fingerprint field"), runHead)),
      h("tbody", {}, fields.map((k) => h("tr", { class: c.fingerprint_differs.includes(k) ? "differs" : "", "data-field": k }, h("td", { class: "mono" }, k),
        c.runs.map((r) => h("td", { class: "mono" }, r.fingerprint ? JSON.stringify(r.fingerprint[k]) : "")))))))
    : h("p", { class: "muted", id: "compare-fingerprints" }, "no evaluation fingerprints");
  out.append(h("h3", {}, "Config: the fields that differ"), configs, h("h3", {}, "Success per task"), success,
    h("h3", {}, "Training curves"), charts.length ? h("div", { class: "curves", id: "compare-curves" }, charts) : h("p", { class: "muted", id: "compare-curves" }, "no training curves"),
    h("h3", {}, "Evaluation fingerprints"), fingerprints);
}

async function jobView(id) {
  const head = h("div"), prog = h("div"), chunks = h("div"), logs = h("pre", { id: "log" }), kids = h("div");
  const arts = h("div", { id: "artifacts" }), result = h("div"), spec = h("pre", { id: "spec" });
  const lineage = h("div", { id: "lineage" }, h("span", { class: "muted" }, "no artefacts yet"));
  const cancelMsg = h("div");
  view.append(h("h2", {}, "Job ", h("span", { class: "mono" }, id)), head, cancelMsg,
    h("h3", {}, "Progress"), prog, h("h3", {}, "Result"), result, h("h3", {}, "Artefacts"), arts, h("h3", {}, "Lineage: what its artefacts were computed from"), lineage,
    h("h3", {}, "Children"), kids, h("h3", {}, "Chunks"), chunks, h("h3", {}, "Log"), logs,
    h("h3", {}, "Spec"), spec);
  let offset = 0, done = false, artsShown = -1;
  async function cancel() {
    try {
      await api(`/v1/jobs/${id}/cancel`, { method: "POST" });
      cancelMsg.replaceChildren(h("div", { class: "msg ok" }, "cancel requested"));
      refresh();
    } catch (e) { cancelMsg.replaceChildren(errorEl(e)); }
  }
  async function refresh() {
    let job;
    try { job = await api("/v1/jobs/" + id); } catch (e) { head.replaceChildren(errorEl(e)); done = true; return; }
    done = TERMINAL.has(job.status);
    head.replaceChildren(h("p", {}, h("b", {}, job.kind), " ", statusEl(job.status), " — ", job.message),
      h("p", { class: "muted" }, `created ${fmtTime(job.created_at)} · started ${fmtTime(job.started_at)} · finished ${fmtTime(job.finished_at)}`,
        job.parent_id ? [" · parent ", jobLink(job.parent_id)] : ""),
      done ? "" : h("button", { id: "cancel", onclick: cancel }, "Cancel job"));
    spec.textContent = JSON.stringify(job.spec, null, 2);
    result.replaceChildren(job.result ? h("pre", {}, JSON.stringify(job.result, null, 2)) : h("span", { class: "muted" }, "none yet"));
    try {
      const cs = await api(`/v1/jobs/${id}/chunks`);
      // stages in the order they were planned (their first chunk), not alphabetically
      const order = [...new Set(cs.map((c) => c.stage))];
      const staged = Object.fromEntries(Object.entries(job.progress).sort(([a], [b]) => order.indexOf(a) - order.indexOf(b)));
      prog.replaceChildren(...(order.length ? progressEl(staged) : [h("span", { class: "muted" }, "no chunks yet")]));
      chunks.replaceChildren(h("table", { id: "chunks" },
        h("thead", {}, h("tr", {}, ["stage", "index", "status", "attempts", "node", "run time (s)", "error"].map((c) => h("th", {}, c)))),
        h("tbody", {}, cs.map((c) => h("tr", {}, h("td", {}, c.stage), h("td", { class: "num" }, c.index),
          h("td", {}, statusEl(c.status)), h("td", { class: "num" }, c.attempts), h("td", { class: "mono" }, c.node || ""),
          h("td", { class: "num" }, c.seconds == null ? "" : c.seconds.toFixed(2)), h("td", {}, c.error || ""))))));
    } catch (e) { chunks.replaceChildren(errorEl(e)); }
    try {
      const { lines, next_offset } = await api(`/v1/jobs/${id}/logs?offset=${offset}`);
      for (const ln of lines) logs.textContent += `${ln.time} ${ln.level} ${ln.message}\n`;
      offset = next_offset;
      if (lines.length) logs.scrollTop = logs.scrollHeight;
    } catch (e) { /* the next tick retries */ }
    if (job.kind === "sweep" || job.kind === "pipeline") {
      try {
        const byId = Object.fromEntries((job.kind === "sweep"
          ? (await api(`/v1/jobs?sweep=${id}&limit=500`)).jobs
          : await Promise.all(job.children.slice(0, 200).map((c) => api("/v1/jobs/" + c)))).map((j) => [j.id, j]));
        const list = job.children.map((c) => byId[c]).filter(Boolean); // a sweep's cells in grid order
        const reused = new Set(job.reused || []);
        const sweep = job.kind === "sweep";
        kids.replaceChildren(sweep && reused.size ? h("p", { id: "reuse-summary" },
          `${reused.size} of ${job.children.length} cells reused from earlier succeeded jobs; ${job.children.length - reused.size} run by this sweep`) : "",
        h("table", { id: "children" }, h("thead", {}, h("tr", {}, [...(sweep ? ["cell"] : []), "id", "kind", "status", ...(sweep ? ["source"] : []), "progress"].map((c) => h("th", {}, c)))),
          h("tbody", {}, list.map((j, i) => h("tr", { "data-child": j.id, "data-reused": sweep ? String(reused.has(j.id)) : null },
            sweep ? h("td", { class: "num" }, i) : null, h("td", {}, jobLink(j.id)), h("td", {}, j.kind), h("td", {}, statusEl(j.status)),
            sweep ? h("td", { class: "source" }, reused.has(j.id) ? ["reused: job of ", jobLink(j.parent_id) || "a single submission"] : "run by this sweep") : null,
            h("td", {}, progressEl(j.progress)))))));
      } catch (e) { kids.replaceChildren(errorEl(e)); }
    } else kids.replaceChildren(h("span", { class: "muted" }, "none"));
    try {
      const list = await api("/v1/artifacts?job_id=" + encodeURIComponent(id));
      if (list.length !== artsShown) {
        artsShown = list.length;
        arts.replaceChildren(artifactTable(list, true));
        if (list.length) lineage.replaceChildren(lineageEl(await api(`/v1/jobs/${encodeURIComponent(id)}/lineage`)));
      }
    } catch (e) { arts.replaceChildren(errorEl(e)); }
  }
  await refresh();
  every(1000, () => { if (!done) refresh(); });
}

function artifactTable(list, inline) {
  if (!list.length) return h("span", { class: "muted" }, "none");
  const rows = list.map((a) => {
    const url = `/v1/artifacts/${a.id}/download`;
    const shapes = a.meta && a.meta.shapes
      ? Object.entries(a.meta.shapes).map(([k, s]) => `${k} ${JSON.stringify(s)}`).join(", ") : "";
    return h("tr", { "data-artifact": a.id }, h("td", {}, h("a", { href: "#/artifacts/" + a.id, class: "mono" }, a.id)), h("td", {}, a.kind),
      h("td", {}, h("a", { href: url, download: a.name }, a.name)), h("td", { class: "num" }, a.size_bytes),
      h("td", { class: "mono", title: a.sha256 }, a.sha256.slice(0, 16) + "…"), h("td", { class: "mono" }, shapes),
      h("td", {}, jobLink(a.job_id)), h("td", {}, fmtTime(a.created_at)));
  });
  const table = h("table", {}, h("thead", {}, h("tr", {}, ["id", "kind", "file", "bytes", "sha256", "shapes", "job", "created"].map((c) => h("th", {}, c)))),
    h("tbody", {}, rows));
  const pngs = inline ? list.filter((a) => a.name.toLowerCase().endsWith(".png")) : [];
  return h("div", {}, table, pngs.map((a) => h("figure", {},
    h("img", { class: "artifact", src: `/v1/artifacts/${a.id}/download`, alt: a.name }), h("figcaption", { class: "muted" }, a.name))));
}

// --- datasets and artefacts ---------------------------------------------------------------------------
async function datasetMetrics(art) {
  if (!art.job_id) return {};
  const job = await api("/v1/jobs/" + art.job_id);
  return flatten((job.result || {}).metrics || {});
}

async function datasetsView(params) {
  const err = h("div"), dsBox = h("div"), allBox = h("div"), cmp = h("div", { id: "compare" });
  view.append(h("h2", {}, "Datasets"), err, dsBox, h("h3", {}, "Metrics (from the producing job)"), cmp,
    h("h3", {}, "All artefacts"), allBox);
  let datasets = [], all = [];
  try {
    [datasets, all] = await Promise.all([api("/v1/datasets"), api("/v1/artifacts")]);
  } catch (e) { err.append(errorEl(e)); return; }
  dsBox.append(artifactTable(datasets, false));
  allBox.append(artifactTable(all, false));
  const sel = (name) => h("select", { name }, h("option", { value: "" }, "(none)"),
    datasets.filter((d) => d.kind === "dataset").map((d) => h("option", { value: d.id, selected: params.get(name) === d.id }, `${d.name} (${d.id})`)));
  const a = sel("a"), b = sel("b");
  const out = h("div");
  async function show() {
    const chosen = [a.value, b.value].filter(Boolean).map((id) => datasets.find((d) => d.id === id));
    if (!chosen.length) { out.replaceChildren(h("span", { class: "muted" }, "pick one or two datasets")); return; }
    try {
      const ms = await Promise.all(chosen.map(datasetMetrics));
      const keys = [...new Set(ms.flatMap((m) => Object.keys(m)))].sort();
      if (!keys.length) { out.replaceChildren(h("span", { class: "muted" }, "no metrics recorded (an uploaded dataset has none)")); return; }
      out.replaceChildren(h("table", { id: "metrics" }, h("thead", {}, h("tr", {}, h("th", {}, "metric"), chosen.map((d) => h("th", {}, d.name, h("br"), h("span", { class: "mono muted" }, d.id))))),
        h("tbody", {}, keys.map((k) => h("tr", {}, h("td", { class: "mono" }, k), ms.map((m) => h("td", { class: "num" }, k in m ? fmtNum(m[k]) : "")))))));
    } catch (e) { out.replaceChildren(errorEl(e)); }
  }
  a.addEventListener("change", show); b.addEventListener("change", show);
  cmp.append(h("div", { class: "filters" }, h("label", {}, "dataset", a), h("label", {}, "compare with", b)), out);
  show();
}

// --- results ------------------------------------------------------------------------------------------
function barChart(rows, keys) {
  const W = 640, H = 280, L = 56, B = 60, T = 12, R = 12;
  const hi = Math.max(0, ...rows.map((r) => r.mean + (r.std || 0)));
  const lo = Math.min(0, ...rows.map((r) => r.mean - (r.std || 0)));
  const span = hi - lo || 1;
  const y = (v) => T + (H - T - B) * (hi - v) / span;
  const svg = s("svg", { id: "chart", width: W, height: H, viewBox: `0 0 ${W} ${H}`, role: "img" });
  svg.append(s("line", { x1: L, x2: W - R, y1: y(0), y2: y(0), stroke: "#999" }));
  for (let i = 0; i <= 4; i++) {
    const v = lo + span * i / 4;
    svg.append(s("text", { x: L - 6, y: y(v) + 4, "text-anchor": "end" }, String(+v.toPrecision(3))),
      s("line", { x1: L - 3, x2: L, y1: y(v), y2: y(v), stroke: "#999" }));
  }
  const slot = (W - L - R) / Math.max(rows.length, 1);
  rows.forEach((r, i) => {
    const x = L + i * slot, bw = slot * 0.6, cx = x + slot / 2;
    const top = y(Math.max(r.mean, 0)), bottom = y(Math.min(r.mean, 0));
    const bar = s("rect", { class: "chart-bar", x: cx - bw / 2, y: top, width: bw, height: Math.max(bottom - top, 1), fill: "#5b8def" });
    bar.append(s("title", {}, `${r.mean} ± ${r.std} (n=${r.n})`));
    svg.append(bar);
    if (r.std) {
      const y1 = y(r.mean + r.std), y2 = y(r.mean - r.std);
      svg.append(s("line", { class: "errorbar", x1: cx, x2: cx, y1, y2, stroke: "#222" }),
        s("line", { x1: cx - 6, x2: cx + 6, y1, y2: y1, stroke: "#222" }), s("line", { x1: cx - 6, x2: cx + 6, y1: y2, y2, stroke: "#222" }));
    }
    const label = keys.map((k) => JSON.stringify(r[k])).join(", ") || "all";
    svg.append(s("text", { x: cx, y: H - B + 14, "text-anchor": "middle" }, label), s("text", { x: cx, y: H - B + 28, "text-anchor": "middle", class: "muted" }, `n=${r.n}`));
  });
  return svg;
}

function resultsView(params) {
  const field = (name, placeholder, size) => h("input", { name, value: params.get(name) || "", placeholder, size });
  const reduce = h("select", { name: "reduce" }, ["last", "best", "mean"].map((v) => h("option", { value: v, selected: params.get("reduce") === v }, v)));
  const kind = h("select", { name: "kind" }, ["", "generate", "augment", "train", "evaluate"].map((v) => h("option", { value: v, selected: (params.get("kind") || "") === v }, v || "(any)")));
  const out = h("div", { id: "table-out" });
  const form = h("form", { class: "builder", onsubmit: (ev) => {
    ev.preventDefault();
    const q = new URLSearchParams([...new FormData(form)].filter(([, v]) => v));
    location.hash = "#/results?" + q;
  } },
  h("label", {}, "metric", field("metric", "e.g. data/coverage", 28)),
  h("label", {}, "group by", field("group_by", "e.g. augment.stitch.beta,augment.seed", 32)),
  h("label", {}, "filter", field("filter", "key=value,key!=value", 28)),
  h("label", {}, "reduce", reduce), h("label", {}, "kind", kind),
  h("button", { type: "submit" }, "Build table"));
  view.append(h("h2", {}, "Results"), form, out);
  if (params.get("metric")) buildTable(params, out);
}

async function buildTable(params, out) {
  const q = new URLSearchParams();
  for (const k of ["metric", "group_by", "filter", "reduce", "kind"]) if (params.get(k)) q.set(k, params.get(k));
  const keys = (params.get("group_by") || "").split(",").map((s) => s.trim()).filter(Boolean);
  try {
    const rows = await api("/v1/results/table?" + q);
    if (!rows.length) { out.replaceChildren(h("p", { class: "muted" }, "no succeeded runs have this metric")); return; }
    const exports = ["csv", "markdown", "latex", "json"].map((f) => {
      const e = new URLSearchParams(q); e.set("format", f);
      return h("a", { href: "/v1/results/table?" + e, target: "_blank", class: "export", "data-format": f, style: "margin-right:1em" }, f.toUpperCase());
    });
    // rows measured under different protocol fingerprints are never averaged together (service/jobs/results.py):
    // where a group holds several, a column tells them apart and a note names the fields that differ
    const fps = new Set(rows.map((r) => r["eval.fingerprint"]).filter((f) => f != null));
    const showFp = rows.some((r) => r.fingerprint_differs) && !keys.includes("eval.fingerprint");
    const differs = [...new Set(rows.flatMap((r) => r.fingerprint_differs || []))];
    const fpCell = (r) => h("td", { class: "mono fingerprint" }, String(r["eval.fingerprint"]).slice(0, 8),
      r.fingerprint_values ? h("span", { class: "muted" }, " " + Object.entries(r.fingerprint_values).map(([k, v]) => `${k}=${JSON.stringify(v)}`).join(", ")) : null);
    const note = showFp ? h("p", { class: "msg", id: "fingerprint-note" },
      `Runs measured under ${fps.size} protocol fingerprints are kept in separate rows` + (differs.length ? `; they differ in ${differs.join(", ")}` : "") + ".") : null;
    const cols = [...keys, ...(showFp ? ["fingerprint"] : []), "mean", "std", "n", "seeds"];
    out.replaceChildren(
      h("p", {}, "Export: ", exports), note,
      h("table", { id: "results" }, h("thead", {}, h("tr", {}, cols.map((c) => h("th", {}, c)))),
        h("tbody", {}, rows.map((r) => h("tr", {}, keys.map((k) => h("td", {}, JSON.stringify(r[k]))),
          showFp ? fpCell(r) : null,
          h("td", { class: "num" }, h("a", { href: "#", class: "compare-cell", title: "compare this cell's runs",
            onclick: (ev) => { ev.preventDefault(); compareCell(params, keys, r); } }, fmtNum(r.mean))),
          h("td", { class: "num" }, fmtNum(r.std)), h("td", { class: "num" }, r.n),
          h("td", {}, (r.seeds || []).join(" ")))))),
      h("h3", {}, `${rows[0].metric}: mean ± std`), barChart(showFp ? rows.map((r) => ({ ...r, fingerprint: String(r["eval.fingerprint"]).slice(0, 8) })) : rows, showFp ? [...keys, "fingerprint"] : keys));
  } catch (e) { out.replaceChildren(errorEl(e)); }
}

// a table cell's runs: the table's filter plus the cell's group values (and its fingerprint), then compare them
async function compareCell(params, keys, row) {
  const terms = (params.get("filter") || "").split(",").map((t) => t.trim()).filter(Boolean);
  for (const k of keys) terms.push(`${k}=${JSON.stringify(row[k])}`);
  if (row["eval.fingerprint"] != null && !keys.includes("eval.fingerprint")) terms.push(`eval.fingerprint=${JSON.stringify(row["eval.fingerprint"])}`);
  const q = new URLSearchParams({ filter: terms.join(","), metric: row.metric, limit: "50" });
  if (params.get("kind")) q.set("kind", params.get("kind"));
  try {
    const { runs } = await api("/v1/results?" + q);
    location.hash = "#/compare?ids=" + runs.map((r) => r.id).join(",");
  } catch (e) { setBanner("compare: " + e.message); }
}

// --- submit -------------------------------------------------------------------------------------------
function submitView() {
  const text = h("textarea", { id: "spec-text", spellcheck: "false", placeholder: "kind: generate\ndataset: pointmaze-medium-stitch-v0\nepisodes: 12\nseed: 0" });
  const file = h("input", { type: "file", accept: ".yaml,.yml,.json", onchange: async () => { if (file.files[0]) text.value = await file.files[0].text(); } });
  const key = h("input", { id: "idem-key", placeholder: "default: kind + config hash", size: 32 });
  const out = h("div", { id: "submit-out" });
  async function submit(ev) {
    ev.preventDefault();
    out.replaceChildren();
    try {
      const body = await api("/dashboard/spec", { method: "POST", headers: { "Content-Type": "text/plain" }, body: text.value });
      const headers = { "Content-Type": "application/json" };
      if (key.value.trim()) headers["Idempotency-Key"] = key.value.trim();
      const job = await api("/v1/jobs", { method: "POST", headers, body: JSON.stringify(body) });
      out.replaceChildren(h("div", { class: "msg ok" }, `job ${job.id} (${job.kind}): ${job.status} — `, jobLink(job.id)));
    } catch (e) {
      const why = e.status === 401 ? "Refused without a valid token: " : e.status === 422 ? "The server rejected the spec (422): " : "";
      out.replaceChildren(h("div", { class: "msg error", role: "alert" }, why + (e.detail || e.message)));
    }
  }
  view.append(h("h2", {}, "Submit a job"),
    h("p", { class: "muted" }, "A YAML or JSON spec (kind: generate | augment | train | evaluate | pipeline | sweep), as for scots-client submit."),
    h("form", { onsubmit: submit }, text, h("div", { class: "filters" }, h("label", {}, "or a file", file),
      h("label", {}, "Idempotency-Key", key), h("button", { type: "submit", id: "submit" }, "Submit"))), out);
}

// --- routing ------------------------------------------------------------------------------------------
function route() {
  timers.forEach(clearInterval);
  timers = [];
  view.replaceChildren();
  const [path, query] = (location.hash.slice(1) || "/jobs").split("?");
  const params = new URLSearchParams(query || "");
  const parts = path.split("/").filter(Boolean);
  document.querySelectorAll("nav a").forEach((a) => a.classList.toggle("active", a.dataset.nav === parts[0]));
  if (parts[0] === "jobs" && parts[1]) jobView(decodeURIComponent(parts[1]));
  else if (parts[0] === "artifacts" && parts[1]) artifactView(decodeURIComponent(parts[1]));
  else if (parts[0] === "compare") compareView(params);
  else if (parts[0] === "datasets") datasetsView(params);
  else if (parts[0] === "results") resultsView(params);
  else if (parts[0] === "submit") submitView();
  else jobsView(params);
}

function showTokenState() {
  document.getElementById("token-state").textContent = token() ? "token set (this tab only)" : "no token";
}
document.getElementById("token-form").addEventListener("submit", (ev) => {
  ev.preventDefault();
  const input = document.getElementById("token");
  if (input.value) sessionStorage.setItem("scots-token", input.value);
  input.value = "";
  setBanner("");
  showTokenState();
  route();
});
document.getElementById("token-clear").addEventListener("click", () => {
  sessionStorage.removeItem("scots-token");
  showTokenState();
});
window.addEventListener("hashchange", route);
showTokenState();
route();
