// The runs comparison, #/compare?jobs=3,5,8: pick training jobs (any status) and overlay their
// learning curves, one chart per metric, one line per run, the legend naming each run. The
// fragment names the runs, so a comparison can be linked (it never carries the token). Built on
// app.js's helpers (apiJson, el, single, poll, addPage, plotLines, legendItem, metricsAfter).
"use strict";

const COMPARE_METRICS = [
  { key: "undisturbed_return", title: "Undisturbed return", get: (d) => d.undisturbed_return },
  { key: "worst_k_mean", title: "Worst-k mean", get: (d) => d.worst_k_mean },
  { key: "herd_spread", title: "Herd spread (std / |mean| of the herd's returns)",
    get: (d) => (d.herd || {}).spread },
];
const compare = { ids: [], runs: new Map() };  // job id -> {job, metrics, after, done, error}

function compareIds(hash) {
  const query = new URLSearchParams(hash.split("?")[1] || "");
  const ids = (query.get("jobs") || "").split(",").map(Number);
  return [...new Set(ids.filter((n) => Number.isInteger(n) && n > 0))];
}

function compareHash(ids) { return ids.length ? `#/compare?jobs=${ids.join(",")}` : "#/compare"; }

function runLabel(id, job) {
  const s = (job && job.spec) || {};
  const seed = s.seed === undefined ? "" : `seed ${s.seed}`;
  return [`job ${id}`, job && job.name, s.method, seed, s.env_id].filter(Boolean).join(" · ");
}

function pickRow(job) {
  const box = el("input", { type: "checkbox", "data-pick": String(job.id) });
  box.checked = compare.ids.includes(job.id);
  box.addEventListener("change", () => {
    const ids = box.checked ? [...compare.ids, job.id] : compare.ids.filter((i) => i !== job.id);
    location.hash = compareHash(ids);
  });
  const s = job.spec || {};
  return el("tr", { "data-job": String(job.id) }, el("td", {}, box),
    el("td", { text: String(job.id) }), el("td", { text: job.name || "" }),
    el("td", { text: s.method || "" }), el("td", { text: String(s.seed ?? "") }),
    el("td", { text: s.env_id || "" }),
    el("td", {}, el("span", { class: `status ${job.status}`, text: job.status })));
}

// One run's job and its new metrics; a finished (or missing) run is not asked again.
async function refreshRun(id, current) {
  const run = compare.runs.get(id);
  if (run.done) return;
  const r = await api(`/jobs/${id}`);
  if (!current()) return;
  if (!r.ok) {
    run.error = r.status === 404 ? "no such job" : `HTTP ${r.status}`;
    run.done = r.status === 404;
    return;
  }
  run.job = await r.json();
  if (run.job.kind !== "train") { run.error = "not a training job"; run.done = true; return; }
  const fresh = await metricsAfter(id, run.after, current);
  if (fresh === null) return;
  run.metrics.push(...fresh);
  if (fresh.length) run.after = fresh[fresh.length - 1].iteration;
  run.done = run.job.status !== "queued" && run.job.status !== "running";
}

function refreshCompare() {
  if (!token()) {
    banner("Paste the API token (`rolah serve` names its file: DATA_DIR/token).");
    return Promise.resolve();
  }
  return single("comparing", async (current) => {
    const listing = await apiJson("/jobs?kind=train&limit=100");
    if (!current()) return;
    await Promise.all(compare.ids.map((id) => refreshRun(id, current)));
    if (!current()) return;
    const listed = new Set(listing.items.map((j) => j.id));
    const others = compare.ids.map((id) => compare.runs.get(id).job)
      .filter((job) => job && job.kind === "train" && !listed.has(job.id));
    $("#compare-pick tbody").replaceChildren(...[...listing.items, ...others].map(pickRow));
    drawCompare();
  });
}

function drawCompare() {
  const runs = compare.ids.map((id, i) => ({ id, color: COLORS[i % COLORS.length], ...compare.runs.get(id) }));
  $("#compare-legend").replaceChildren(...runs.map((r) => {
    const item = legendItem({ color: r.color, label: runLabel(r.id, r.job) + (r.error ? ` (${r.error})` : "") });
    item.dataset.job = String(r.id);
    return item;
  }));
  const empty = runs.length ? "no metrics yet" : "pick runs in the table";
  for (const m of COMPARE_METRICS) {
    const lines = runs.map((r) => ({ key: String(r.id), label: runLabel(r.id, r.job), color: r.color,
      width: 2, points: r.metrics.map((x) => [x.iteration, m.get(x.data)]) }));
    plotLines($(`#cmp-${m.key}`), lines, { empty, expose: true });
  }
}

function enterCompare() {
  compare.ids = compareIds(location.hash);
  compare.runs = new Map(compare.ids.map((id) =>
    [id, { job: null, metrics: [], after: 0, done: false, error: "" }]));
  $("#compare-charts").replaceChildren(...COMPARE_METRICS.flatMap((m) => [
    el("h3", { text: m.title }),
    el("canvas", { id: `cmp-${m.key}`, "data-metric": m.key, width: "640", height: "260" })]));
  const link = $("#compare-link");
  link.href = compareHash(compare.ids);
  link.textContent = compare.ids.length ? `link to this comparison (${compare.ids.length} runs)` : "";
  drawCompare();
  poll(() => refreshCompare(), 3000);
}

addPage("page-compare", /^#\/compare(\?|$)/, enterCompare);
