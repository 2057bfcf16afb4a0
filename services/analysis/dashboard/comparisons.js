// The Comparisons panel: the comparisons, Table II of a finished one as an HTML table, its
// figure, and a form that starts one.

import { clear, get, post, show, showError } from "./api.js";
import { byId, el, integerOrRaw, interval, num, pct, shortId } from "./dom.js";
import { fillJobTable, followJobs, idCell, jobRow, jobsKey, mergeJobs } from "./jobs.js";
import { fillDatasets, fillPresets } from "./studies.js";
import { on, shared } from "./shared.js";

const KINDS = ["comparison"];
const REFRESH_MS = 5000;

let comparisons = [];
let shownKey = "";
let detailId = null;
let awaited = null;

async function refresh() {
  const box = byId("comparisons-message");
  try {
    comparisons = await get("/comparisons");
    clear(box, "list");
  } catch (err) {
    showError(box, err, "list");
  }
  render();
}

function render() {
  const jobs = mergeJobs(comparisons, KINDS);
  const key = jobsKey(jobs) + detailId;
  if (key !== shownKey) {
    shownKey = key;
    const rows = jobs.map((job) =>
      jobRow(job, "comparison", [idCell(job), el("td", { text: job.request?.remapping ?? "" }), el("td", { text: job.request?.preset ?? "" })], {
        selected: job.id === detailId,
        after: [
          el(
            "td",
            {},
            job.status === "done"
              ? el("button", { type: "button", dataset: { action: "show", id: job.id }, "aria-label": `Show Table II of comparison ${shortId(job.id)}`, text: "Show Table II", onclick: () => showDetail(job.id) })
              : null,
          ),
        ],
      }),
    );
    fillJobTable(byId("comparisons-table"), rows, "no comparisons yet");
  }
  const awaitedJob = jobs.find((j) => j.id === awaited);
  if (awaitedJob && awaitedJob.status === "done" && comparisons.some((c) => c.id === awaited && c.result)) {
    awaited = null;
    showDetail(awaitedJob.id);
  }
}

function withStd(value, std, format) {
  if (value === null || value === undefined) return "–";
  return std === null || std === undefined ? format(value) : `${format(value)} \u00b1 ${format(std)}`;
}

const milli = (v) => (v * 1e3).toFixed(2);
const fixed = (digits) => (v) => v.toFixed(digits);

// Table II's columns: title, and how a row gives the cell
const COLUMNS = [
  ["model", (r) => r.model],
  ["remapping", (r) => r.remapping],
  ["train MSE (1e-3)", (r) => withStd(r.train_mse, r.train_mse_std, milli)],
  ["val MSE (1e-3)", (r) => withStd(r.val_mse, r.val_mse_std, milli)],
  ["test MSE (1e-3)", (r) => withStd(r.test_mse, r.test_mse_std, milli)],
  ["pixel accuracy", (r) => withStd(r.pixel_accuracy, r.pixel_accuracy_std, fixed(3))],
  ["mIoU", (r) => withStd(r.miou, r.miou_std, fixed(3))],
  ["in lane", (r) => withStd(r.closed_loop?.time_in_lane, r.closed_loop_std?.time_in_lane, (v) => pct(v))],
  ["RMS lateral (m)", (r) => withStd(r.closed_loop?.rms_lateral_m, r.closed_loop_std?.rms_lateral_m, fixed(2))],
  ["lane departures", (r) => withStd(r.closed_loop?.lane_departures, r.closed_loop_std?.lane_departures, fixed(1))],
  ["off-road events", (r) => withStd(r.closed_loop?.offroad_events, r.closed_loop_std?.offroad_events, fixed(1))],
  ["km driven", (r) => (r.closed_loop?.distance_km === undefined ? "–" : r.closed_loop.distance_km.toFixed(2))],
];

function table2(rows) {
  // the model's name heads its row; the remapping is words; the rest are numbers
  const cell = (i, text) => (i === 0 ? el("th", { scope: "row", text }) : el("td", { class: i === 1 ? undefined : "num", text }));
  return [
    el("thead", {}, el("tr", {}, COLUMNS.map(([title], i) => el("th", { scope: "col", class: i > 1 ? "num" : undefined, text: title })))),
    el("tbody", {}, rows.map((row) => el("tr", { dataset: { model: row.model } }, COLUMNS.map(([, value], i) => cell(i, value(row)))))),
  ];
}

function differencesTable(differences) {
  return [
    el("thead", {}, el("tr", {}, ["metric", "all labels", "remapped \u2212 all labels", "95% interval", "verdict"].map((t, i) => el("th", { scope: "col", class: i === 1 || i === 2 ? "num" : undefined, text: t })))),
    el(
      "tbody",
      {},
      differences.map((d) =>
        el("tr", {}, el("th", { scope: "row", text: d.metric }), el("td", { class: "num", text: num(d.all_labels) }), el("td", { class: "num", text: num(d.difference) }), el("td", { text: interval(d.ci) }), el("td", { text: d.verdict })),
      ),
    ),
  ];
}

async function showDetail(id) {
  const box = byId("comparisons-message");
  let job;
  try {
    job = await get(`/comparisons/${id}`);
  } catch (err) {
    showError(box, err);
    return;
  }
  if (!job.result || !Array.isArray(job.result.rows)) {
    show(box, "error", `Comparison ${shortId(id)} has no Table II rows in its result.`);
    return;
  }
  detailId = id;
  const result = job.result;
  const section = byId("comparison-detail");
  section.hidden = false;
  section.dataset.job = id;
  byId("comparison-detail-heading").textContent = `Table II: all labels vs ${result.remapping} (comparison ${shortId(id)})`;
  byId("comparison-detail-summary").textContent = `preset ${result.preset} \u00b7 seeds ${(result.seeds || []).join(", ")} \u00b7 ${result.trained ?? 0} model(s) trained for it. MSE of control on the latents, mean \u00b1 std over seeds; closed loop on the embedded simulator.`;
  byId("comparison-table2").replaceChildren(...table2(result.rows));
  byId("comparison-differences").replaceChildren(...differencesTable(result.differences || []));
  const link = byId("comparison-json");
  link.href = `/comparisons/${id}`;
  link.download = `comparison-${id}.json`;
  const figure = byId("comparison-figure");
  figure.src = `/comparisons/${id}/figure.png`;
  figure.hidden = false;
  shownKey = "";
  render();
}

async function start(event) {
  event.preventDefault();
  const box = byId("comparison-form-message");
  const button = byId("comparison-start");
  clear(box);
  const body = {
    remapping: byId("comparison-remapping").value,
    preset: byId("comparison-preset").value,
    seed: integerOrRaw(byId("comparison-seed").value) ?? null,
  };
  const seeds = integerOrRaw(byId("comparison-seeds").value);
  if (seeds !== undefined) body.seeds = seeds;
  const dataset = byId("comparison-dataset").value;
  if (dataset) body.dataset = dataset;
  button.disabled = true;
  try {
    const job = await post("/comparisons", body);
    awaited = job.id;
    show(box, "ok", `Started comparison ${shortId(job.id)} (${job.request.remapping}, preset ${job.request.preset}): its progress is in the list, and its Table II opens below when it is done.`);
  } catch (err) {
    showError(box, err);
  } finally {
    button.disabled = false;
  }
  refresh();
}

function fillRemappings(tables) {
  const select = byId("comparison-remapping");
  const chosen = select.value || "paper";
  select.replaceChildren(...tables.map((t) => el("option", { value: t.name, text: t.name })));
  if (tables.some((t) => t.name === chosen)) select.value = chosen;
}

export function initComparisons() {
  byId("comparison-form").addEventListener("submit", start);
  on("presets", () => fillPresets(byId("comparison-preset")));
  on("datasets", () => fillDatasets(byId("comparison-dataset")));
  on("remappings", fillRemappings);
  followJobs(KINDS, refresh, render);
  refresh();
  setInterval(refresh, REFRESH_MS);
}
