// The Datasets panel: the recorded datasets and a form that collects one from the running
// simulator, with its progress.

import { clear, get, post, show, showError } from "./api.js";
import { byId, el, integerOrRaw } from "./dom.js";
import { fillJobTable, followJobs, idCell, jobRow, jobsKey, mergeJobs } from "./jobs.js";
import { emit, on, shared } from "./shared.js";

const KINDS = ["dataset"];
const REFRESH_MS = 5000;

let shownKey = "";

export async function loadDatasets() {
  const box = byId("datasets-message");
  try {
    shared.datasets = await get("/datasets");
    clear(box, "list");
  } catch (err) {
    showError(box, err, "list");
  }
  emit("datasets", shared.datasets);
}

function weathers(job) {
  if (job.result?.weathers) return job.result.weathers.join(", ");
  const asked = job.request?.weathers;
  return Array.isArray(asked) ? asked.join(", ") : asked ?? "";
}

function render() {
  const jobs = mergeJobs(shared.datasets, KINDS);
  const key = jobsKey(jobs);
  if (key === shownKey) return;
  shownKey = key;
  const rows = jobs.map((job) =>
    jobRow(job, "dataset", [
      idCell(job, true),
      el("td", { text: (job.result?.towns || [job.request?.town ?? ""]).join(", ") }),
      el("td", { text: weathers(job) }),
      el("td", { class: "num", text: String(job.result?.frames ?? job.request?.frames ?? "") }),
      el("td", { class: "num", text: String(job.result?.episodes ?? "") }),
    ]),
  );
  fillJobTable(byId("datasets-table"), rows, "no datasets yet");
}

async function start(event) {
  event.preventDefault();
  const box = byId("dataset-form-message");
  const button = byId("dataset-start");
  clear(box);
  // fields left empty take the simulator's own settings
  const body = { frames: integerOrRaw(byId("dataset-frames").value) ?? null };
  const town = byId("dataset-town").value.trim();
  if (town) body.town = town;
  const weathers = byId("dataset-weathers").value.trim();
  if (weathers) body.weathers = weathers;
  const seed = integerOrRaw(byId("dataset-seed").value);
  if (seed !== undefined) body.seed = seed;
  const episodeFrames = integerOrRaw(byId("dataset-episode-frames").value);
  if (episodeFrames !== undefined) body.episode_frames = episodeFrames;
  button.disabled = true;
  try {
    const job = await post("/datasets", body);
    show(box, "ok", `Started collecting ${job.request.frames} frames as dataset ${job.id}; its progress is in the list.`);
  } catch (err) {
    showError(box, err);
  } finally {
    button.disabled = false;
  }
  loadDatasets();
}

export function initDatasets() {
  byId("dataset-form").addEventListener("submit", start);
  on("datasets", render);
  followJobs(KINDS, loadDatasets, render);
  setInterval(loadDatasets, REFRESH_MS);
}
