// The studies: #/studies lists them (status, progress) beside a form that submits a study
// spec as JSON; #/studies/ID is one study: its Table 1 and cross-validation table filling in
// as jobs finish (a cell per env, row and method: mean, 95 % interval and n, marked pending
// while some of its seeds' steps are queued or running, linking to its runs), its steps and
// their jobs, the report's tests (study_tests.js), the herd gap over training
// (study_gap_curve.js), its files and figures, and a Cancel button. Built on app.js's
// helpers (api, apiJson, el, single, poll, addPage, downloadLink, blobUrl, banner, fmtTime).
//
// The study page polls like the job page: one refresh at a time (`single`), each checking
// after every await that the page is still its own (route() starts a new epoch), so a late
// answer never paints another study. It stops polling once the study has ended and its
// report counts every succeeded step. Server strings reach the page as text only.
"use strict";

const study = { id: null, reportAt: null, figures: [] };
const ACTIVE = new Set(["queued", "running"]);

// --- the list and the submit form ----------------------------------------------------------

function studyProgress(p) {
  const bar = el("div", { class: "bar" }, el("div"));
  bar.firstChild.style.width = `${p.steps ? Math.round((100 * p.done) / p.steps) : 0}%`;
  return el("span", {}, bar, " ", el("span", { class: "muted", text: `${p.done}/${p.steps}` }));
}

function kindsText(p) {
  return Object.entries(p.by_kind).map(([k, v]) => `${k} ${v.done}/${v.total}`).join(", ");
}

function studyRow(s) {
  const row = el("tr", { "data-study": String(s.id) },
    el("td", { text: String(s.id) }), el("td", { text: s.name }),
    el("td", {}, el("span", { class: `status ${s.status}`, text: s.status })),
    el("td", {}, studyProgress(s.progress)), el("td", { text: kindsText(s.progress) }),
    el("td", { text: fmtTime(s.created_at) }));
  row.addEventListener("click", () => { location.hash = `#/studies/${s.id}`; });
  return row;
}

function refreshStudies() {
  if (!token()) {
    banner("Paste the API token (`rolah serve` names its file: DATA_DIR/token).");
    return Promise.resolve();
  }
  return single("studies", async (current) => {
    const data = await apiJson("/studies?limit=100");
    if (!current()) return;
    $("#studies tbody").replaceChildren(...data.items.map(studyRow));
    $("#studies-empty").hidden = data.items.length > 0;
  });
}

// A 422's errors as "train.batch_size: message", one per line (the field's path in the spec).
function showStudyErrors(detail) {
  const list = Array.isArray(detail) ? detail : [{ loc: [], msg: String(detail) }];
  $("#study-errors").replaceChildren(...list.map((err) => {
    const loc = (err.loc || []).filter((p) => p !== "body").join(".");
    return el("li", { "data-loc": loc, text: loc ? `${loc}: ${err.msg}` : err.msg });
  }));
}

async function submitStudy(e) {
  e.preventDefault();
  $("#study-errors").replaceChildren();
  const note = $("#study-submit-state");
  let spec;
  try {
    spec = JSON.parse($("#study-spec").value);
  } catch (err) {
    note.textContent = "not sent";
    showStudyErrors(`not JSON: ${err.message}`);
    return;
  }
  note.textContent = "submitting…";
  try {
    const r = await api("/studies", { method: "POST", body: JSON.stringify(spec) });
    const data = await r.json().catch(() => ({}));
    if (r.ok) {
      note.textContent = `study ${data.id} queued (${data.progress.steps} steps)`;
      refreshStudies();
    } else {
      note.textContent = `rejected (HTTP ${r.status})`;
      showStudyErrors(data.detail);
    }
  } catch (err) {
    note.textContent = "not sent";
    banner(String(err));
  }
}

// --- the study page: its tables -------------------------------------------------------------

function methodOf(column) { return column.split(" ")[0]; }  // "rolah (ppo)" -> "rolah"

// The steps of one cell: kind's steps of the env and method (and the herd source for cross).
// A cross table's diagonal (a method's agents against their own herds) is the evaluations'
// own_herd test, so its steps are that method's evaluations.
function cellSteps(steps, kind, env, column, source) {
  const own = kind === "cross" && source === methodOf(column);
  const wanted = own ? "evaluate" : kind;
  return steps.filter((s) => s.kind === wanted && s.env_id === env && s.method === methodOf(column)
    && (own || source === null || s.source === source));
}

// The report's columns, then a column per method whose evaluations have not reported yet.
function columnsOf(table, steps, kind) {
  const columns = table ? [...table.columns] : [];
  const labels = table ? [...table.labels] : [];
  for (const s of steps) {
    if (s.kind !== kind || columns.some((c) => methodOf(c) === s.method)) continue;
    columns.push(s.method);
    labels.push(s.method);
  }
  return { columns, labels };
}

// The report's rows, then a placeholder row for each env (and herd source) it has none for.
function rowsOf(table, steps, kind) {
  const rows = table ? [...table.rows] : [];
  for (const s of steps) {
    if (s.kind !== kind) continue;
    const key = kind === "cross" ? `cross_herd:${s.source}` : null;
    if (rows.some((r) => r.env_id === s.env_id && (key === null || r.row === key))) continue;
    rows.push({ env_id: s.env_id, row: key || "", cells: {},
      label: key ? `Cross-validation: worst of a ${s.source} herd` : "no evaluation reported yet" });
  }
  return rows;
}

const fmt3 = (v) => v.toFixed(3);

// A cell's mean, interval and n; a cell of raw values only (a herd gap without a
// normalization: `of` "raw") at one decimal, marked raw.
function cellValue(cell) {
  const pct = Math.round(100 * cell.level);
  const rawOnly = cell.of === "raw";
  const f = rawOnly ? (v) => v.toFixed(1) : fmt3;
  const interval = cell.lower === null || cell.lower === undefined
    ? cell.interval_detail || "no interval"
    : `${pct} % CI [${f(cell.lower)}, ${f(cell.upper)}]`;
  const raw = cell.raw ? `, raw ${cell.raw.mean.toFixed(1)}` : rawOnly ? ", raw" : "";
  return [el("div", { class: "mean", text: f(cell.mean) }),
    el("div", { class: "muted", text: interval }),
    el("div", { class: "muted", text: `n = ${cell.n}${raw}` })];
}

// Links to the train jobs of the cell's env and method, one per seed, and to their comparison.
function runLinks(trains) {
  const box = el("div", { class: "runs" });
  if (!trains.length) return box;
  box.append("runs: ");
  for (const t of trains) {
    box.append(el("a", { href: `#/jobs/${t.job_id}`, "data-job": String(t.job_id), text: `seed ${t.seed}` }), " ");
  }
  if (trains.length > 1) {
    box.append(el("a", { href: `#/compare?jobs=${trains.map((t) => t.job_id).join(",")}`,
      class: "compare", text: "compare" }));
  }
  return box;
}

// "pending (1/2 seeds)" while some of the cell's steps are queued or running; once they all
// ended, the seeds that never succeeded ("1/2 seeds: 1 failed or cancelled").
function seedMark(mine, done, td) {
  if (done === mine.length) return [];
  const open = mine.some((s) => ACTIVE.has(s.status));
  td.classList.add(open ? "pending" : "missing");
  const text = open ? `pending (${done}/${mine.length} seeds)`
    : `${done}/${mine.length} seeds: ${mine.length - done} failed or cancelled`;
  return [el("div", { class: "pending-mark", text })];
}

function cellNode(row, column, steps, kind) {
  const source = kind === "cross" ? row.row.slice("cross_herd:".length) : null;
  const mine = cellSteps(steps, kind, row.env_id, column, source);
  const done = mine.filter((s) => s.status === "succeeded").length;
  const cell = row.cells[column] || null;
  const td = el("td", { "data-env": row.env_id, "data-row": row.row, "data-column": column,
    "data-done": String(done), "data-total": String(mine.length) });
  if (cell) {
    Object.assign(td.dataset, { mean: String(cell.mean), n: String(cell.n),
      lower: String(cell.lower), upper: String(cell.upper) });
    td.append(...cellValue(cell));
  } else if (!mine.length) {
    td.append(el("span", { class: "muted", text: "–" }));
  }
  td.append(...seedMark(mine, done, td));
  if (mine.length) {  // no steps: a cell nothing tests
    const trains = cellSteps(steps, "train", row.env_id, column, null).sort((a, b) => a.seed - b.seed);
    td.append(runLinks(trains));
  }
  return td;
}

function drawTable(node, table, steps, kind) {
  const { columns, labels } = columnsOf(table, steps, kind);
  const head = el("tr", {}, el("th", { text: "env (disturbance)" }),
    ...columns.map((c, i) => el("th", { "data-column": c, text: labels[i] })));
  const body = rowsOf(table, steps, kind).map((row) => el("tr", {},
    el("th", { text: `${row.env_id} (${row.label})` }),
    ...columns.map((c) => cellNode(row, c, steps, kind))));
  node.replaceChildren(el("thead", {}, head), el("tbody", {}, ...body));
}

function stepRow(s) {
  const job = el("a", { href: `#/jobs/${s.job_id}`, text: `job ${s.job_id}` });
  return el("tr", { "data-step": s.id },
    el("td", { text: s.id }), el("td", { text: s.kind }),
    el("td", {}, el("span", { class: `status ${s.status}`, text: s.status })),
    el("td", { text: String(s.attempt) }), el("td", {}, job),
    el("td", { text: fmtTime(s.finished_at) }));
}

// --- the study page: head, files, figures, refresh ------------------------------------------

function showStudyHead(s) {
  $("#study-title").textContent = `Study ${s.id}: ${s.name}`;
  const status = $("#study-status");
  status.textContent = s.cancel_requested && ACTIVE.has(s.status) ? "cancelling" : s.status;
  status.className = `status ${s.status}`;
  const p = s.progress;
  $("#study-bar").style.width = `${p.steps ? Math.round((100 * p.done) / p.steps) : 0}%`;
  $("#study-progress").textContent = `${p.done} of ${p.steps} steps done (${kindsText(p)})`;
  $("#study-cancel").hidden = !ACTIVE.has(s.status) || s.cancel_requested;
}

function showReportState(s, report) {
  $("#study-report-state").textContent = report
    ? `report of ${s.report_steps} succeeded steps, updated ${fmtTime(report.updated_at)}`
    : "no report yet: it appears once the first evaluation finished";
}

// What each of the report's figures shows (its alt text); a PNG not named here is shown too.
const FIGURES = {
  "heatmaps.png": "heatmaps of the mean return over the mass x friction grid",
  "histograms.png": "histograms of the return per disturbance",
  "learning_curves.png": "learning curves, mean and band over seeds",
  "herd_gap.png": "the herd gap of each run: its own herd's worst minus the fresh worst",
  "herd_diagnostics.png": "the herd's ranking over training",
  "herd_gap_curve.png": "the herd gap over training, at earlier checkpoints",
};

// The report's PNGs as blob URLs (fetched with the bearer header), each a figure with its
// file name; null where the page was left meanwhile, and an error where a fetch failed
// (the URLs fetched are revoked in both cases).
async function figureNodes(report, current) {
  const names = Object.keys(report.files).filter((n) => n.endsWith(".png"));
  const got = await Promise.allSettled(names.map((n) => blobUrl(report.files[n])));
  const srcs = got.filter((g) => g.status === "fulfilled").map((g) => g.value);
  const failed = got.find((g) => g.status === "rejected");
  if (failed || !current()) {  // a failed fetch: none drawn, tried again on the next refresh
    srcs.forEach((u) => URL.revokeObjectURL(u));
    if (failed) throw failed.reason;
    return null;
  }
  const nodes = names.map((n, i) => el("figure", { "data-file": n },
    el("img", { id: `study-${n.replace(".png", "").replaceAll("_", "-")}`, alt: FIGURES[n] || n, src: srcs[i] }),
    el("figcaption", { class: "muted", text: n })));
  for (const u of study.figures) URL.revokeObjectURL(u);
  state.media = state.media.filter((u) => !study.figures.includes(u));
  study.figures = srcs;
  state.media.push(...srcs);  // route() revokes them when the page is left
  return nodes;
}

// The report's files (downloaded with the bearer header, never a token in a URL) and its
// figures inline; both only redrawn when the report changed.
async function showReportFiles(report, current) {
  if (!report || report.updated_at === study.reportAt) return;
  $("#study-files").replaceChildren(...Object.entries(report.files).map(([name, url]) =>
    el("li", { "data-file": name }, downloadLink(name, url, `study-${study.id}-${name}`))));
  const nodes = await figureNodes(report, current);
  if (nodes === null) return;
  $("#study-figures").replaceChildren(...nodes);
  study.reportAt = report.updated_at;  // only now: a failed fetch is tried again next time
}

async function studyReport(id) {
  const r = await api(`/studies/${id}/report`);
  if (r.status === 404) return null;
  if (!r.ok) throw new Error(`/studies/${id}/report: HTTP ${r.status}`);
  return r.json();
}

function refreshStudy() {
  return single("study", async (current) => {
    const id = study.id;
    // The study before its report: a report read after a study that says it counts every
    // succeeded step is the final one (workers write the report, then mark it).
    const s = await apiJson(`/studies/${id}`);
    if (!current()) return;
    const report = await studyReport(id);
    if (!current()) return;
    showStudyHead(s);
    showReportState(s, report);
    const rep = report && report.report;
    drawTable($("#study-table"), rep && rep.table, s.steps, "evaluate");
    const cross = s.steps.some((x) => x.kind === "cross");
    $("#study-cross-panel").hidden = !cross;
    if (cross) drawTable($("#study-cross"), rep && rep.cross_validation && rep.cross_validation.table, s.steps, "cross");
    drawStudyTests(rep);
    drawGapCurve(rep);
    $("#study-steps tbody").replaceChildren(...s.steps.map(stepRow));
    await showReportFiles(report, current);
    if (current() && !ACTIVE.has(s.status) && s.report_steps >= s.progress.done) {
      clearInterval(state.timer);  // ended and fully reported: nothing changes any more
    }
  });
}

async function cancelStudy() {
  try {
    const r = await api(`/studies/${study.id}/cancel`, { method: "POST" });
    if (!r.ok) banner(`cancel: HTTP ${r.status}`);
  } catch (err) { banner(String(err)); }
  await state.slots.study;  // a refresh sent before the cancel: then one that sees it
  return refreshStudy();
}

function enterStudy(match) {
  study.id = Number(match[1]);
  study.reportAt = null;
  study.figures = [];
  for (const sel of ["#study-table", "#study-cross", "#study-steps tbody", "#study-files", "#study-figures"]) {
    $(sel).replaceChildren();
  }
  drawStudyTests(null);
  drawGapCurve(null);
  $("#study-title").textContent = `Study ${study.id}`;
  $("#study-report-state").textContent = "";
  $("#study-cancel").hidden = true;
  if (!token()) {
    banner("Paste the API token (`rolah serve` names its file: DATA_DIR/token).");
    return;
  }
  poll(() => refreshStudy());
}

document.addEventListener("DOMContentLoaded", () => {
  $("#study-form").addEventListener("submit", submitStudy);
  $("#study-cancel").addEventListener("click", () => { cancelStudy(); });
});

addPage("page-study", /^#\/studies\/(\d+)/, enterStudy, "page-studies");
addPage("page-studies", /^#\/studies\/?$/, () => poll(() => refreshStudies()));
