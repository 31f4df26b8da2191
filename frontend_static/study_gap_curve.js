// The study page's herd gap over training: report.json's `herd_gap_curve`
// (worker/rl/gap_curve.py), per env a table with a row per iteration and a column per method,
// each cell the mean over seeds of the gap, its interval and n (studies.js's cellValue:
// normalized where the report could, raw where not), and below it the report's sentences on
// the points not measured (`missing_notes`). The panel stays hidden for a study without the
// curve. Server strings reach the page as text only. studies.js calls drawGapCurve with each
// report it reads.
"use strict";

function gapCell(cell, column, at) {
  const td = el("td", { "data-method": column, "data-iteration": String(at) });
  if (!cell) {
    td.append(el("span", { class: "muted", text: "–" }));
    return td;
  }
  for (const k of ["mean", "lower", "upper", "n"]) td.dataset[k] = String(cell[k]);
  td.dataset.of = cell.of;
  td.append(...cellValue(cell));
  return td;
}

function gapCurveEnv(curve, row) {
  const head = el("tr", {}, el("th", { text: "iteration" }),
    ...curve.columns.map((c, i) => el("th", { "data-method": c, text: curve.labels[i] })));
  const body = row.iterations.map((at) => el("tr", { "data-iteration": String(at) },
    el("th", { text: String(at) }),
    ...curve.columns.map((c) => gapCell(row.cells[c][String(at)], c, at))));
  const table = el("table", { class: "grid study-table", "data-env": row.env_id },
    el("thead", {}, head), el("tbody", {}, ...body));
  const notes = (row.missing_notes || []).map((t) => el("li", { class: "muted", text: t }));
  return el("div", { class: "gap-curve-env", "data-env": row.env_id },
    el("h4", { text: row.env_id }), row.iterations.length ? table
      : el("p", { class: "muted", text: "No point measured." }), el("ul", { class: "gap-missing" }, ...notes));
}

function drawGapCurve(rep) {
  const curve = rep && rep.herd_gap_curve;
  const rows = curve ? curve.rows : [];
  $("#study-gap-curve-panel").hidden = !rows.length;
  if (!rows.length) {
    $("#study-gap-curve").replaceChildren();
    $("#study-gap-curve-note").textContent = "";
    return;
  }
  const definition = curve.definition.charAt(0).toUpperCase() + curve.definition.slice(1);
  $("#study-gap-curve-note").textContent = [`${definition}.`, curve.last_point].filter(Boolean).join(" ");
  $("#study-gap-curve").replaceChildren(...rows.map((row) => gapCurveEnv(curve, row)));
}
