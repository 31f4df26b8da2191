// ROLAH dashboard: plain JavaScript, no build step. The token is pasted once and kept in
// localStorage; every API call sends it as a bearer header. Data is inserted as text, never HTML.
// No URL ever carries the token: downloads are fetched with the header, and the live view and
// replay pages get the HttpOnly cookie that `POST /api/v1/session` sets (server/live_proxy.py).
//
// The job page polls every 2 s. One refresh runs at a time, and each navigation starts a new
// epoch: a refresh checks after every await that its epoch is still the page's, and stops
// otherwise, so a slow answer can neither duplicate points nor bring in another job's.
//
// Pages: one <section> each in index.html, routed on the URL fragment (`addPage`, at the end).
// A page in its own file (compare.js: the runs comparison; studies.js: the studies) registers
// itself the same way.
"use strict";

const API = "/api/v1";
const TOKEN_KEY = "rolah_token";
const METRICS_PAGE = 1000;
const state = {
  kind: "train", schemas: null, timer: null, jobId: null, metrics: [], after: 0,
  epoch: 0, slots: {}, again: false, session: null, sessionOk: false, media: [],
};
const $ = (sel) => document.querySelector(sel);

function token() { return localStorage.getItem(TOKEN_KEY) || ""; }

// A promise nobody awaits: its failure goes to the banner, never to "unhandled rejection".
function report(promise) { return promise.catch((err) => banner(String(err))); }

function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") node.className = v;
    else if (k === "text") node.textContent = v;
    else node.setAttribute(k, v);
  }
  for (const c of children) node.append(c);
  return node;
}

async function api(path, options = {}) {
  const headers = { ...(options.headers || {}), Authorization: `Bearer ${token()}` };
  if (options.body) headers["Content-Type"] = "application/json";
  const r = await fetch(API + path, { ...options, headers });
  if (r.status === 401) banner("The API refused the token: paste a valid one above.");
  return r;
}

async function apiJson(path) {
  const r = await api(path);
  if (!r.ok) throw new Error(`${path}: HTTP ${r.status}`);
  return r.json();
}

function banner(text) {
  const b = $("#banner");
  b.textContent = text;
  b.hidden = !text;
}

function fmtTime(t) { return t ? new Date(t * 1000).toLocaleString() : ""; }
function fmtNum(v) { return typeof v === "number" ? v.toFixed(2) : "–"; }

// --- the token -----------------------------------------------------------------------------

// The live view's and the replay's cookie, set by an authenticated POST (never a URL).
function startSession() {
  state.sessionOk = false;
  state.session = token()
    ? api("/session", { method: "POST" }).then((r) => { state.sessionOk = r.ok; return r.ok; })
      .catch(() => false)
    : Promise.resolve(false);
  return state.session;
}

// A link to a page behind the cookie: followed as is once the cookie is set, else after it is.
function sessionLink(a) {
  a.addEventListener("click", (e) => {
    if (state.sessionOk) return;
    e.preventDefault();
    report((state.session || startSession()).then((ok) => {
      if (!ok) throw new Error("The API refused the token: paste a valid one above.");
      window.open(a.href, "_blank", "noopener");
    }));
  });
}

function setupToken() {
  const input = $("#token");
  input.value = token();
  $("#token-state").textContent = token() ? "saved" : "not set";
  $("#token-form").addEventListener("submit", (e) => {
    e.preventDefault();
    localStorage.setItem(TOKEN_KEY, input.value.trim());
    $("#token-state").textContent = "saved";
    banner("");
    startSession();
    route();
  });
  if (token()) startSession();
  sessionLink($("#job-live"));
  sessionLink($("#job-replay"));
}

// --- the submit form, built from the server's OpenAPI schema --------------------------------

async function loadSchemas() {
  if (!state.schemas) {
    const r = await fetch("/openapi.json");
    state.schemas = (await r.json()).components.schemas;
  }
  return state.schemas;
}

function fieldSpecs(schemas, kind) {
  const props = (name, prefix) =>
    Object.entries(schemas[name].properties).map(([key, s]) => ({ loc: prefix + key, key, s }));
  if (kind === "train") return props("TrainSpec", "config.");
  const top = ["checkpoint_id", "cross_herd_checkpoint_id"].map((key) => ({
    loc: key, key, s: schemas.EvaluateJobCreate.properties[key],
    required: key === "checkpoint_id",
  }));
  return top.concat(props("EvalTests", "tests."));
}

function baseType(s) {
  if (s.anyOf) {
    const t = s.anyOf.find((a) => a.type !== "null");
    return { ...t, nullable: true, default: s.default };
  }
  return s;
}

function hint(t) {
  const parts = [];
  if (t.minimum !== undefined) parts.push(`≥ ${t.minimum}`);
  if (t.maximum !== undefined && t.maximum < 1e15) parts.push(`≤ ${t.maximum}`);
  if (t.type === "array") parts.push("comma-separated");
  if (t.nullable) parts.push("empty: none");
  return parts.join(", ");
}

function inputFor(spec) {
  const t = baseType(spec.s);
  const id = `f-${spec.loc.replace(/\./g, "-")}`;
  let input;
  if (t.enum) {
    input = el("select", { id });
    for (const v of t.enum) input.append(el("option", { value: v, text: v }));
    input.value = t.default ?? t.enum[0];
  } else if (t.type === "boolean") {
    input = el("input", { id, type: "checkbox" });
    input.checked = Boolean(spec.s.default);
  } else {
    input = el("input", { id, type: "text", inputmode: t.type === "string" ? "text" : "decimal" });
    const d = spec.s.default;
    input.value = d === undefined || d === null ? "" : Array.isArray(d) ? d.join(", ") : String(d);
    if (spec.required) input.placeholder = "required";
  }
  input.dataset.loc = spec.loc;
  return { input, t, id };
}

async function buildForm() {
  const schemas = await loadSchemas();
  const box = $("#fields");
  box.replaceChildren();
  for (const spec of fieldSpecs(schemas, state.kind)) {
    const { input, t, id } = inputFor(spec);
    const row = el("div", { class: "field" }, el("label", { for: id, text: spec.key }), input);
    const h = hint(t);
    if (h) row.append(el("div", { class: "hint", text: h }));
    row.append(el("div", { class: "error", "data-error-for": spec.loc }));
    box.append(row);
  }
}

function parseValue(input, t) {
  const raw = input.value.trim();
  if (input.type === "checkbox") return input.checked;
  if (input.tagName === "SELECT") return raw;
  if (raw === "") return t.nullable ? null : undefined;
  const num = (x) => (/^-?(\d+\.?\d*|\.\d+)(e[-+]?\d+)?$/i.test(x) ? Number(x) : x);
  if (t.type === "array") {
    const items = raw.split(",").map((x) => x.trim()).filter((x) => x !== "");
    return t.items && t.items.type !== "string" ? items.map(num) : items;
  }
  if (t.type === "integer" || t.type === "number") return num(raw);
  return raw;
}

function setPath(obj, loc, value) {
  const parts = loc.split(".");
  let o = obj;
  for (const p of parts.slice(0, -1)) o = o[p] = o[p] || {};
  o[parts[parts.length - 1]] = value;
}

async function payload() {
  const schemas = await loadSchemas();
  const body = { kind: state.kind };
  const name = $("#f-name").value.trim();
  if (name) body.name = name;
  for (const spec of fieldSpecs(schemas, state.kind)) {
    const input = document.querySelector(`[data-loc="${spec.loc}"]`);
    const value = parseValue(input, baseType(spec.s));
    if (value !== undefined) setPath(body, spec.loc, value);
  }
  return body;
}

function clearErrors() {
  document.querySelectorAll("[data-error-for]").forEach((e) => { e.textContent = ""; });
  document.querySelectorAll(".field.invalid").forEach((f) => f.classList.remove("invalid"));
  $("#form-error").textContent = "";
}

function errorTarget(loc) {
  const parts = loc.filter((p) => p !== "body" && p !== "train" && p !== "evaluate").map(String);
  for (let n = parts.length; n > 0; n--) {
    const key = parts.slice(0, n).join(".");
    const target = document.querySelector(`[data-error-for="${key}"]`);
    if (target) return target;
  }
  return null;
}

function showErrors(detail) {
  if (!Array.isArray(detail)) {
    $("#form-error").textContent = typeof detail === "string" ? detail : JSON.stringify(detail);
    return;
  }
  for (const err of detail) {
    const target = errorTarget(err.loc || []);
    const msg = err.msg || JSON.stringify(err);
    if (target) {
      target.textContent = target.textContent ? `${target.textContent}; ${msg}` : msg;
      target.parentElement.classList.add("invalid");
    } else {
      $("#form-error").textContent += `${(err.loc || []).join(".")}: ${msg} `;
    }
  }
}

async function submit(e) {
  e.preventDefault();
  clearErrors();
  $("#submit-state").textContent = "submitting…";
  try {
    const r = await api("/jobs", { method: "POST", body: JSON.stringify(await payload()) });
    const data = await r.json().catch(() => ({}));
    if (r.ok) {
      $("#submit-state").textContent = `job ${data.id} queued`;
      refreshJobs();
    } else {
      $("#submit-state").textContent = `rejected (HTTP ${r.status})`;
      showErrors(data.detail);
    }
  } catch (err) {
    $("#submit-state").textContent = "not sent";
    banner(String(err));
  }
}

function setupForm() {
  document.querySelectorAll(".tab").forEach((tab) =>
    tab.addEventListener("click", () => {
      document.querySelectorAll(".tab").forEach((t) => t.classList.toggle("active", t === tab));
      state.kind = tab.dataset.kind;
      clearErrors();
      report(buildForm());
    }));
  $("#submit-form").addEventListener("submit", submit);
  report(buildForm());
}

// --- the job list --------------------------------------------------------------------------

function progressBar(progress) {
  const bar = el("div", { class: "bar" }, el("div"));
  bar.firstChild.style.width = `${Math.round(100 * (progress.fraction || 0))}%`;
  const label = progress.total ? `${progress.iteration}/${progress.total}` : "";
  return el("span", {}, bar, " ", el("span", { class: "muted", text: label }));
}

function jobRow(job) {
  const status = el("span", { class: `status ${job.status}`, text: job.status });
  const row = el("tr", { "data-job": String(job.id) },
    el("td", { text: String(job.id) }), el("td", { text: job.name || "" }),
    el("td", { text: job.kind }), el("td", {}, status),
    el("td", {}, progressBar(job.progress)), el("td", { text: fmtTime(job.created_at) }));
  row.addEventListener("click", () => { location.hash = `#/jobs/${job.id}`; });
  return row;
}

// Runs task(current) unless one runs in `slot` already; current() turns false once the page
// moves on (route() starts a new epoch), and the task must then stop touching the page.
function single(slot, task) {
  const slots = state.slots;
  if (slots[slot]) return slots[slot];
  const epoch = state.epoch;
  const current = () => epoch === state.epoch;
  const run = task(current)
    .catch((err) => { if (current()) banner(String(err)); })
    .finally(() => { if (slots[slot] === run) slots[slot] = null; });
  slots[slot] = run;
  return run;
}

function refreshJobs() {
  if (!token()) {
    banner("Paste the API token (`rolah serve` names its file: DATA_DIR/token).");
    return Promise.resolve();
  }
  return single("listing", async (current) => {
    const jobs = await apiJson("/jobs?limit=100");
    if (!current()) return;
    $("#jobs tbody").replaceChildren(...jobs.items.map(jobRow));
    $("#jobs-empty").hidden = jobs.items.length > 0;
  });
}

// --- the job page --------------------------------------------------------------------------

const COLORS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22"];

function seriesOf(metrics) {
  const m = Math.max(0, ...metrics.map((r) => (r.data.adversary_returns || []).length));
  const series = [
    { label: "undisturbed", color: "#000", width: 2.5, get: (d) => d.undisturbed_return },
    { label: "worst-k mean", color: "#d62728", width: 2.5, get: (d) => d.worst_k_mean },
  ];
  for (let i = 0; i < m; i++) {
    series.push({ label: `adversary ${i}`, color: COLORS[i % COLORS.length], width: 1,
      get: (d) => (d.adversary_returns || [])[i] });
  }
  return series;
}

function drawCurves(metrics) {
  const lines = seriesOf(metrics).map((s) => ({
    ...s, points: metrics.map((r) => [r.iteration, s.get(r.data)]) }));
  const canvas = $("#curves");
  canvas.dataset.iterations = metrics.map((r) => r.iteration).join(",");  // for the browser tests
  plotLines(canvas, lines);
  $("#legend").replaceChildren(...lines.map(legendItem));
}

function legendItem(line) {
  const swatch = el("i");
  swatch.style.background = line.color;
  return el("span", {}, swatch, line.label);
}

function extent(values) {
  return values.reduce(([lo, hi], v) => [Math.min(lo, v), Math.max(hi, v)], [Infinity, -Infinity]);
}

// Lines of [x, y] points on a canvas (a y that is no number breaks the line). With `expose`,
// what is drawn is also the canvas's data-series, [{key, points}] with the numeric points (for
// the browser tests; the job page's many adversary lines leave it out).
function plotLines(canvas, lines, { empty = "no metrics yet", expose = false } = {}) {
  const ctx = canvas.getContext("2d");
  const W = canvas.width, H = canvas.height, pad = 40;
  ctx.clearRect(0, 0, W, H);
  const drawn = lines.map((l) => ({
    key: l.key ?? l.label, points: l.points.filter(([, y]) => typeof y === "number") }));
  if (expose) canvas.dataset.series = JSON.stringify(drawn);
  const all = drawn.flatMap((l) => l.points);
  if (!all.length) { ctx.fillStyle = "#6b7280"; ctx.fillText(empty, pad, H / 2); return; }
  const [x0, xMax] = extent(all.map((p) => p[0]));
  const x1 = Math.max(xMax, x0 + 1);
  let [y0, y1] = extent(all.map((p) => p[1]));
  if (y1 - y0 < 1e-9) { y0 -= 1; y1 += 1; }
  const px = (x) => pad + ((x - x0) / (x1 - x0)) * (W - 2 * pad);
  const py = (y) => H - pad - ((y - y0) / (y1 - y0)) * (H - 2 * pad);
  ctx.strokeStyle = "#ccc"; ctx.strokeRect(pad, pad, W - 2 * pad, H - 2 * pad);
  ctx.fillStyle = "#6b7280";
  ctx.fillText(fmtAxis(y1), 2, pad + 4); ctx.fillText(fmtAxis(y0), 2, H - pad);
  ctx.fillText(`iteration ${x0}`, pad, H - pad + 16); ctx.fillText(String(x1), W - pad - 10, H - pad + 16);
  for (const l of [...lines].reverse()) {
    ctx.strokeStyle = l.color; ctx.lineWidth = l.width || 1.5; ctx.beginPath();
    let pen = false;
    for (const [x, y] of l.points) {
      if (typeof y !== "number") { pen = false; continue; }
      if (pen) ctx.lineTo(px(x), py(y)); else ctx.moveTo(px(x), py(y));
      pen = true;
    }
    ctx.stroke();
  }
}

function fmtAxis(v) { return Math.abs(v) >= 10 ? v.toFixed(1) : v.toPrecision(3); }

function drawRanking(metrics) {
  const last = metrics.length ? metrics[metrics.length - 1].data : {};
  const returns = last.adversary_returns || [];
  const worst = new Set(last.worst_k || []);
  const order = returns.map((_, i) => i).sort((a, b) => (returns[a] ?? Infinity) - (returns[b] ?? Infinity));
  $("#ranking tbody").replaceChildren(...order.map((i, rank) => el("tr", { class: worst.has(i) ? "worst" : "" },
    el("td", { text: String(rank + 1) }), el("td", { text: `adversary ${i}` }),
    el("td", { text: fmtNum(returns[i]) }), el("td", { text: worst.has(i) ? "★" : "" }))));
  const recent = metrics.slice(-15).reverse();
  // the herd's diagnostics beside each iteration's worst-k (docs/live-view.md)
  $("#worst-history thead").replaceChildren(el("tr", {}, ...HISTORY_COLUMNS.map((t) => el("th", { text: t }))));
  $("#worst-history tbody").replaceChildren(...recent.map((r) => el("tr", {},
    el("td", { text: String(r.iteration) }), el("td", { text: (r.data.worst_k || []).join(", ") }),
    el("td", { text: fmtNum(r.data.worst_k_mean) }), ...herdCells(r.data))));
}

const HISTORY_COLUMNS = ["iteration", "worst-k", "mean", "spread", "near min", "rank corr.", "same worst-k"];

function herdCells(d) {
  const h = d.herd || {};
  const m = (d.adversary_returns || []).length;
  const same = h.same_worst_k === true ? "yes" : h.same_worst_k === false ? "no" : "–";
  return [
    typeof h.spread === "number" ? h.spread.toFixed(3) : "–",
    typeof h.near_min === "number" ? `${h.near_min} of ${m}` : "–",
    fmtNum(h.rank_correlation),
    same,
  ].map((text) => el("td", { text }));
}

async function blobUrl(url) {
  const r = await fetch(url, { headers: { Authorization: `Bearer ${token()}` } });
  if (!r.ok) throw new Error(`${url}: HTTP ${r.status}`);
  return URL.createObjectURL(await r.blob());
}

function downloadLink(label, url, filename) {
  const a = el("a", { href: "#", text: label });
  a.addEventListener("click", (e) => {
    e.preventDefault();
    report(blobUrl(url).then((href) => {
      const link = el("a", { href, download: filename });
      document.body.append(link); link.click(); link.remove();
      setTimeout(() => URL.revokeObjectURL(href), 60_000);  // the download has its copy by then
    }));
  });
  return a;
}

// The video and images of the job page: their blob URLs are revoked when they are replaced.
function clearMedia() {
  for (const url of state.media) URL.revokeObjectURL(url);
  state.media = [];
  $("#media").replaceChildren();
  $("#media").dataset.key = "";
}

function kvTable(obj, depth = 0) {
  const table = el("table", { class: "grid kv" });
  for (const [k, v] of Object.entries(obj || {})) {
    let cell;
    if (v && typeof v === "object" && !Array.isArray(v) && depth < 2) cell = kvTable(v, depth + 1);
    else if (Array.isArray(v) && v.length > 12) cell = document.createTextNode(`[${v.length} values]`);
    else cell = document.createTextNode(typeof v === "number" ? String(Math.round(v * 1000) / 1000) : JSON.stringify(v));
    table.append(el("tr", {}, el("td", { text: k }), el("td", {}, cell)));
  }
  return table;
}

async function showFiles(job, current) {
  const [checkpoints, artifacts] = await Promise.all([
    apiJson(`/jobs/${job.id}/checkpoints`), apiJson(`/jobs/${job.id}/artifacts`)]);
  if (!current()) return;
  $("#checkpoints").replaceChildren(...checkpoints.map((c) => el("li", {},
    downloadLink(`iteration ${c.iteration}`, c.download_url, `job-${job.id}-iter-${c.iteration}.pt`),
    el("span", { class: "muted", text: ` id ${c.id}, ${(c.size / 1024).toFixed(0)} KiB` }))));
  $("#artifacts").replaceChildren(...artifacts.map((a) => el("li", {},
    downloadLink(a.name, a.download_url, `job-${job.id}-${a.name}`),
    el("span", { class: "muted", text: ` ${a.content_type}` }))));
  const replay = $("#job-replay");
  replay.hidden = !artifacts.some((a) => a.name === "rollout.viser");
  replay.href = `/jobs/${job.id}/replay/`;  // the cookie carries the token (startSession)
  const key = artifacts.map((a) => a.id).join(",");
  if ($("#media").dataset.key === key) return;
  clearMedia();
  $("#media").dataset.key = key;
  for (const a of artifacts) {
    if (a.content_type !== "video/mp4" && a.content_type !== "image/png") continue;
    const src = await blobUrl(a.download_url);
    if (!current()) { URL.revokeObjectURL(src); return; }
    state.media.push(src);
    const node = a.content_type === "video/mp4"
      ? el("video", { controls: "", loop: "", muted: "", src })
      : el("img", { alt: a.name, src });
    $("#media").append(el("p", { class: "muted", text: a.name }), node);
  }
}

async function showHead(job, current) {
  $("#job-title").textContent = `Job ${job.id}${job.name ? `: ${job.name}` : ""} (${job.kind})`;
  const status = $("#job-status");
  status.textContent = job.cancel_requested && job.status === "running" ? "cancelling" : job.status;
  status.className = `status ${job.status}`;
  $("#job-bar").style.width = `${Math.round(100 * (job.progress.fraction || 0))}%`;
  $("#job-progress").textContent = job.progress.total
    ? `iteration ${job.progress.iteration} of ${job.progress.total}` : "";
  const active = job.status === "queued" || job.status === "running";
  $("#job-cancel").hidden = !active || job.cancel_requested;
  $("#job-error").textContent = job.error || "";
  $("#result").replaceChildren(job.result ? kvTable(job.result) : "");
  const live = job.kind === "train" && job.status === "running";
  const [rows, info] = await Promise.all([
    apiJson(`/jobs/${job.id}/events`), live ? apiJson(`/jobs/${job.id}/live`) : { available: false }]);
  if (!current()) return;
  $("#events").replaceChildren(...rows.map((e) =>
    el("li", { text: `${fmtTime(e.at)}: ${e.from_status || "–"} → ${e.to_status}${e.message ? ` (${e.message})` : ""}` })));
  const link = $("#job-live");
  link.hidden = !info.available;
  if (info.available) link.href = info.url;  // the cookie carries the token (startSession)
}

// A job's metric records with iteration > after, every page of them; null once the page moved on.
async function metricsAfter(id, after, current) {
  const out = [];
  for (;;) {
    const page = await apiJson(`/jobs/${id}/metrics?after=${after}&limit=${METRICS_PAGE}`);
    if (!current()) return null;
    const fresh = page.items.filter((r) => r.iteration > after);
    out.push(...fresh);
    if (fresh.length) after = fresh[fresh.length - 1].iteration;
    if (page.next_after === null || page.items.length < METRICS_PAGE) return out;
  }
}

// New metrics only: one refresh at a time per page, so `after` and `metrics` are this job's.
async function showMetrics(id, current) {
  const fresh = await metricsAfter(id, state.after, current);
  if (fresh === null) return;
  state.metrics.push(...fresh);
  if (fresh.length) state.after = fresh[fresh.length - 1].iteration;
  drawCurves(state.metrics);
  drawRanking(state.metrics);
}

// One refresh of the job page at a time; `again` (after a cancel) asks for one more at its end.
function refreshJob(again = false) {
  if (state.slots.inflight && again) state.again = true;
  return single("inflight", async (current) => {
    const id = state.jobId;
    const job = await apiJson(`/jobs/${id}`);
    if (!current()) return;
    await Promise.all([showHead(job, current), showMetrics(id, current)]);
    if (!current()) return;
    await showFiles(job, current);
  }).then(() => {
    if (state.again && !state.slots.inflight) { state.again = false; return refreshJob(); }
    return undefined;
  });
}

async function cancelJob() {
  try {
    const r = await api(`/jobs/${state.jobId}/cancel`, { method: "POST" });
    if (!r.ok) banner(`cancel: HTTP ${r.status}`);
  } catch (err) { banner(String(err)); }
  return refreshJob(true);
}

// --- routing: a page per URL fragment --------------------------------------------------

const PAGES = [];

// A page: its <section>, a pattern on location.hash, enter(match) (after the page shows), and
// the nav entry it lights (its own section's by default).
function addPage(section, pattern, enter, nav = section) { PAGES.push({ section, pattern, enter, nav }); }

// refresh() now and every `ms` while the page stays (route() clears the timer).
function poll(refresh, ms = 2000) {
  refresh();
  state.timer = setInterval(refresh, ms);
}

function enterJob(match) {
  state.jobId = Number(match[1]);
  drawCurves(state.metrics); drawRanking(state.metrics);
  $("#checkpoints").replaceChildren(); $("#artifacts").replaceChildren(); $("#events").replaceChildren();
  $("#job-live").hidden = true; $("#job-replay").hidden = true;
  poll(() => refreshJob());
}

const LIST_PAGE = { section: "page-list", nav: "page-list", pattern: /^/, enter: () => poll(() => refreshJobs()) };
addPage("page-job", /^#\/jobs\/(\d+)/, enterJob, "page-list");

function route() {
  clearInterval(state.timer);
  state.epoch += 1;  // whatever is in flight for the previous page stops at its next await
  state.slots = {}; state.again = false;
  state.metrics = []; state.after = 0; state.jobId = null;
  clearMedia();
  const hash = location.hash;
  const page = PAGES.find((p) => p.pattern.test(hash)) || LIST_PAGE;
  for (const p of [...PAGES, LIST_PAGE]) $(`#${p.section}`).hidden = p !== page;
  document.querySelectorAll("nav a[data-page]").forEach((a) =>
    a.classList.toggle("active", a.dataset.page === page.nav));
  page.enter(hash.match(page.pattern));
}

// After every script of index.html ran, so pages from other files (compare.js, studies.js) are added.
document.addEventListener("DOMContentLoaded", () => {
  setupToken();
  setupForm();
  $("#job-cancel").addEventListener("click", () => { cancelJob(); });
  window.addEventListener("hashchange", route);
  route();
});
