// The study page's tests: report.json's comparisons of the reference method (ROLAH) with each
// other method, as tables of a row per env and disturbance and a column per method. Three
// families, each shown only where the report has it: per env (`comparisons`, Welch over
// seeds, Holm over the env's tests), across envs (`across_envs`, the mean over envs of the
// env differences, Holm over its own tests) and the held-out herds (`cross_validation.
// heldout`, paired over seeds). A cell is the difference (reference minus method), its
// interval, the report's verdict ("not significant (p_adj = 1.000)") and the seeds behind
// it; a significant cell is marked. Server strings reach the page as text only. Built on
// app.js's el and studies.js's methodOf; studies.js calls drawStudyTests with each report
// it reads.
"use strict";

const signed3 = (v) => `${v >= 0 ? "+" : ""}${v.toFixed(3)}`;

function testInterval(t) {
  if (t.diff_lower === null || t.diff_lower === undefined) return "no interval";
  const level = Math.round(100 * (1 - t.alpha));
  return `${level} % CI [${signed3(t.diff_lower)}, ${signed3(t.diff_upper)}]`;
}

// The seeds behind a test: n a side in one env, or each entered env's n (and those left out).
function testSeeds(t) {
  if (!t.envs) return `n = ${t.n_reference} vs ${t.n_method}`;
  const side = (e) => `${e.env_id} ${e.n_reference} vs ${e.n_method}`;
  const entered = t.envs.map(side).join(", ") || "no env";
  return t.left_out.length ? `${entered}; left out: ${t.left_out.map(side).join(", ")}` : entered;
}

function testCell(t) {
  const verdict = t.significant === true ? "significant" : t.significant === false ? "not" : "untested";
  const td = el("td", { "data-env": t.env_id || "", "data-row": t.row, "data-method": t.method,
    "data-diff": String(t.diff), "data-lower": String(t.diff_lower), "data-upper": String(t.diff_upper),
    "data-p-adj": String(t.p_adj), "data-verdict": verdict });
  if (t.significant) td.classList.add("significant");
  td.append(el("div", { class: "mean", text: signed3(t.diff) }),
    el("div", { class: "muted", text: testInterval(t) }),
    el("div", { class: "verdict", text: t.label }),
    el("div", { class: "muted", text: testSeeds(t) }));
  return td;
}

// A table of tests: a row per (env, row label), a column per method in the report's order.
function drawTests(node, tests, label, reference, rowName) {
  const methods = [...new Set(tests.map((t) => t.method))];
  const rows = new Map();
  for (const t of tests) {
    const key = `${rowName(t)}\u0000${t.row_label}`;
    if (!rows.has(key)) rows.set(key, { name: `${rowName(t)} (${t.row_label})`, tests: new Map() });
    rows.get(key).tests.set(t.method, t);
  }
  const head = el("tr", {}, el("th", { text: "env (disturbance)" }),
    ...methods.map((m) => el("th", { "data-method": m, text: `${label(reference)} − ${label(m)}` })));
  const body = [...rows.values()].map((r) => el("tr", {}, el("th", { text: r.name }),
    ...methods.map((m) => (r.tests.has(m) ? testCell(r.tests.get(m))
      : el("td", {}, el("span", { class: "muted", text: "–" }))))));
  node.replaceChildren(el("thead", {}, head), el("tbody", {}, ...body));
}

// One family's panel: hidden while the report has no tests of it.
function showTests(panel, family, label, rowName) {
  const tests = family ? family.tests : [];
  $(`${panel}-panel`).hidden = !tests.length;
  if (!tests.length) { $(panel).replaceChildren(); $(`${panel}-note`).textContent = ""; return; }
  const how = family.definition || [family.test, family.correction].filter(Boolean).join("; ");
  $(`${panel}-note`).textContent = how.charAt(0).toUpperCase() + how.slice(1);
  drawTests($(panel), tests, label, family.reference, rowName);
}

// A method's name as Table 1's column label has it ("rarl" -> "RARL (1 adv)").
function methodLabels(table) {
  const labels = new Map();
  if (table) table.columns.forEach((c, i) => labels.set(methodOf(c), table.labels[i]));
  return (m) => labels.get(m) || m;
}

function drawStudyTests(rep) {
  const label = methodLabels(rep && rep.table);
  showTests("#study-tests", rep && rep.comparisons, label, (t) => t.env_id);
  const across = rep && rep.across_envs;
  showTests("#study-across", across, label, () => `over ${across.envs.join(", ")}`);
  showTests("#study-heldout", rep && rep.cross_validation && rep.cross_validation.heldout,
    label, (t) => t.env_id);
}
