// The Studies panel: the studies and their progress, a form that starts one, cancel, and a
// finished study's ranked bars, figure and result JSON.

import { clear, get, post, show, showError } from "./api.js";
import { rankedBars } from "./bars.js";
import { byId, el, integerOrRaw, interval, num, pct, shortId, swatch } from "./dom.js";
import { ACTIVE, fillJobTable, followJobs, idCell, jobRow, jobsKey, mergeJobs } from "./jobs.js";
import { labelColor, on, shared } from "./shared.js";

const KINDS = ["label_removal", "gradcam", "retrain"];
const REFRESH_MS = 4000;
const VALUE = { label_removal: "increase", gradcam: "share", retrain: "increase" };
const HEADING = { label_removal: "label removal", gradcam: "Grad-CAM share of heat", retrain: "remove and retrain" };
const FIGURE = {
  label_removal: "Fig. 4: label removal bars, as drawn by the service",
  gradcam: "Fig. 3: Grad-CAM overlays, as drawn by the service",
  retrain: "Remove-and-retrain rank against label removal's rank, as drawn by the service",
};
const EXTRA = {
  label_removal: [["mse", "MSE", num]],
  gradcam: [["pixel_share", "share of pixels", pct], ["excess", "excess", num]],
  retrain: [
    ["mse", "MSE", num],
    ["folded_into", "folded into", String],
    ["removal_rank", "label-removal rank", String],
    ["dead_seeds", "dead", seedsNamed],
  ],
};

// the seeds whose model steers about the same on every frame (the result's dead_seeds)
function seedsNamed(seeds) {
  return Array.isArray(seeds) && seeds.length ? seeds.map((seed) => `seed ${seed}`).join(", ") : "\u2013";
}

let studies = [];
let shownKey = "";
let detailId = null; // the study whose result is shown
let awaited = null; // the study this page started: shown when it is done

async function refresh() {
  try {
    studies = await get("/studies");
    clear(byId("studies-message"), "list");
  } catch (err) {
    showError(byId("studies-message"), err, "list");
  }
  render();
}

function actions(job) {
  const buttons = [];
  if (ACTIVE.has(job.status)) {
    buttons.push(el("button", { type: "button", dataset: { action: "cancel", id: job.id }, "aria-label": `Cancel study ${shortId(job.id)}`, text: "Cancel", onclick: () => cancel(job.id) }));
  }
  if (job.status === "done") {
    buttons.push(el("button", { type: "button", dataset: { action: "show", id: job.id }, "aria-label": `Show the result of study ${shortId(job.id)}`, text: "Show result", onclick: () => showDetail(job.id) }));
  }
  return el("td", {}, el("div", { class: "actions" }, buttons));
}

function render() {
  const jobs = mergeJobs(studies, KINDS);
  const key = jobsKey(jobs) + detailId;
  if (key !== shownKey) {
    shownKey = key;
    const rows = jobs.map((job) =>
      jobRow(
        job,
        "study",
        [
          idCell(job),
          el("td", { text: job.kind + (job.request?.perturbation === "camouflage" ? " (camouflage)" : "") }),
          el("td", { text: job.request?.preset ?? "" }),
        ],
        { selected: job.id === detailId, after: [actions(job)] },
      ),
    );
    fillJobTable(byId("studies-table"), rows, "no studies yet");
  }
  const awaitedJob = jobs.find((j) => j.id === awaited);
  if (awaitedJob && awaitedJob.status === "done" && studies.some((s) => s.id === awaited && s.result)) {
    awaited = null;
    showDetail(awaitedJob.id);
  }
}

async function cancel(id) {
  const box = byId("studies-message");
  try {
    await post(`/studies/${id}/cancel`);
    show(box, "ok", `Cancelled study ${shortId(id)}.`);
  } catch (err) {
    showError(box, err);
  }
  refresh();
}

function rankingTable(job) {
  const value = VALUE[job.kind];
  const rows = job.result.labels;
  const extra = EXTRA[job.kind];
  const head = el(
    "tr",
    {},
    el("th", { scope: "col", text: "Rank" }),
    el("th", { scope: "col", text: "Label" }),
    el("th", { scope: "col", class: "num", text: value === "increase" ? "MSE increase" : "share of heat" }),
    el("th", { scope: "col", text: "95% interval" }),
    el("th", { scope: "col", text: "Rank range" }),
    ...extra.map(([, title]) => el("th", { scope: "col", class: "num", text: title })),
    el("th", { scope: "col", text: "Important" }),
  );
  const body = rows.map((row) =>
    el(
      "tr",
      { dataset: { label: row.label } },
      el("td", { class: "num", text: String(row.rank) }),
      el("td", {}, swatch(labelColor(row.label)), " ", row.label),
      el("td", { class: "num", text: num(row[value]) }),
      el("td", { text: interval(row[`${value}_ci`]) }),
      el("td", { text: Array.isArray(row.rank_range) ? `${row.rank_range[0]}\u2013${row.rank_range[1]}` : "–" }),
      ...extra.map(([key, , format]) => el("td", { class: "num", text: format(row[key]) })),
      el("td", { text: row.important ? "yes" : "no" }),
    ),
  );
  return [el("thead", {}, head), el("tbody", {}, body)];
}

async function showDetail(id) {
  const box = byId("studies-message");
  let job;
  try {
    job = await get(`/studies/${id}`);
  } catch (err) {
    showError(box, err);
    return;
  }
  if (!job.result || !Array.isArray(job.result.labels)) {
    show(box, "error", `Study ${shortId(id)} has no ranked labels in its result.`);
    return;
  }
  detailId = id;
  const result = job.result;
  const value = VALUE[job.kind];
  const section = byId("study-detail");
  section.hidden = false;
  section.dataset.job = id;
  byId("study-detail-heading").textContent = `Study ${shortId(id)}: ${HEADING[job.kind]}`;
  const words = [
    `preset ${job.request.preset}`,
    job.request.perturbation && job.kind !== "gradcam" ? `perturbation ${job.request.perturbation}` : null,
    `seeds ${(result.seeds || []).join(", ")}`,
    `measured on ${result.split} (${result.model?.frames?.eval ?? "?"} frames)`,
    result.baseline_mse !== undefined ? `baseline MSE ${num(result.baseline_mse)} ${interval(result.baseline_mse_ci)}` : null,
    typeof result.kendall_tau === "number" ? `Kendall \u03c4 between seeds ${num(result.kendall_tau, 2)}` : null,
    result.dead_seeds?.length ? `dead models (steer about constant, counted in the means): ${seedsNamed(result.dead_seeds)}` : null,
  ].filter(Boolean);
  byId("study-detail-summary").textContent = `${words.join(" \u00b7 ")}. ${result.rule ?? ""}`;
  const verb = job.request.perturbation === "camouflage" ? "folded into another" : "removed";
  const title = value === "increase"
    ? `steering MSE increase when a label is ${verb}${job.kind === "retrain" ? " and the model retrained" : ""} (95% intervals; hatched: not important)`
    : "share of |steer| heat per label (95% intervals; hatched: no more heat than pixels)";
  const axisTitle = value === "increase" ? "MSE increase" : "share of heat";
  byId("study-bars").replaceChildren(rankedBars(result.labels, value, title, axisTitle));
  byId("study-ranking").replaceChildren(...rankingTable(job));
  const link = byId("study-json");
  link.href = `/studies/${id}`;
  link.download = `study-${id}.json`;
  const figure = byId("study-figure");
  figure.alt = FIGURE[job.kind];
  figure.src = `/studies/${id}/figure.png`;
  figure.hidden = false;
  byId("study-figure-caption").textContent = { label_removal: "Fig. 4", gradcam: "Fig. 3", retrain: "Retrain rank against label removal's" }[job.kind] + " as the service draws it";
  shownKey = "";
  render();
}

function requestFromForm() {
  const body = {
    kind: byId("study-kind").value,
    perturbation: byId("study-perturbation").value,
    preset: byId("study-preset").value,
    split: byId("study-split").value,
    seed: integerOrRaw(byId("study-seed").value) ?? null,
  };
  const seeds = integerOrRaw(byId("study-seeds").value);
  if (seeds !== undefined) body.seeds = seeds;
  const dataset = byId("study-dataset").value;
  if (dataset) body.dataset = dataset;
  return body;
}

async function start(event) {
  event.preventDefault();
  const box = byId("study-form-message");
  const button = byId("study-start");
  clear(box);
  button.disabled = true;
  try {
    const job = await post("/studies", requestFromForm());
    awaited = job.id;
    show(box, "ok", `Started study ${shortId(job.id)} (${job.kind}, preset ${job.request.preset}): its progress is in the list, and its result opens below when it is done.`);
  } catch (err) {
    showError(box, err);
  } finally {
    button.disabled = false;
  }
  refresh();
}

export function fillPresets(select) {
  const chosen = select.value || shared.defaultPreset;
  select.replaceChildren(...shared.presets.map((name) => el("option", { value: name, text: name })));
  if (shared.presets.includes(chosen)) select.value = chosen;
}

export function fillDatasets(select) {
  const chosen = select.value;
  const done = shared.datasets.filter((d) => d.status === "done");
  select.replaceChildren(
    el("option", { value: "", text: "none: simulate the preset's data" }),
    ...done.map((d) => el("option", { value: d.id, text: `${shortId(d.id)} (${d.result?.frames ?? "?"} frames, ${(d.result?.towns || []).join("+")})` })),
  );
  if (done.some((d) => d.id === chosen)) select.value = chosen;
}

export function initStudies() {
  byId("study-form").addEventListener("submit", start);
  on("presets", () => fillPresets(byId("study-preset")));
  on("datasets", () => fillDatasets(byId("study-dataset")));
  followJobs(KINDS, refresh, render);
  refresh();
  setInterval(refresh, REFRESH_MS);
}
